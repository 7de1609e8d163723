"""Bundled family adapters and reference architectures (DP-T, MDT-V, MoDE, LeRobot stand-ins)."""
