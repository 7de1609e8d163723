"""MDT-V: the MDTVTransformer score network in its EDM GCDenoiser (reference model + adapter)."""

from .adapter import MDTVAdapter
from .model import GCDenoiser, MDTVTransformer

__all__ = ["GCDenoiser", "MDTVAdapter", "MDTVTransformer"]
