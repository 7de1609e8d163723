"""MoDE: the MoDeDiT mixture-of-denoising-experts transformer in its EDM GCDenoiser
(reference model + adapter)."""

from .adapter import MoDEAdapter
from .convert import to_reference
from .model import GCDenoiser, MoDeDiT

__all__ = ["GCDenoiser", "MoDEAdapter", "MoDeDiT", "to_reference"]
