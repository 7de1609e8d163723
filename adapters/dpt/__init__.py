"""DP-T: Diffusion Policy's transformer denoiser (reference architecture + adapter)."""

from .adapter import DPTAdapter
from .checkpoint import load_checkpoint
from .model import TransformerForDiffusion

__all__ = ["DPTAdapter", "TransformerForDiffusion", "load_checkpoint"]
