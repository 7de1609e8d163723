"""DP-T: Diffusion Policy's transformer denoiser (reference architecture + adapter)."""

from .adapter import DPTAdapter
from .model import TransformerForDiffusion

__all__ = ["DPTAdapter", "TransformerForDiffusion"]
