"""Params, FLOPs and per-backend latency."""
