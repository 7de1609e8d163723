"""From a trained policy to a deployed few-step student in one call (``policyprune compress``).

Modules: :mod:`.pipeline` (:func:`compress`, :class:`CompressConfig`), :mod:`.windows`
(training windows from a replay buffer), :mod:`.fidelity` (the open-loop report).

Example:
    >>> from policyprune.compress import CompressConfig
    >>> CompressConfig(scheme="2:8", nfe=1).nfe
    1
"""

from __future__ import annotations

from .pipeline import CompressConfig, CompressResult, compress, denoising_loss, student_positions
from .windows import ObsKey, WindowBatches, Windows, parse_obs_keys

__all__ = [
    "CompressConfig",
    "CompressResult",
    "ObsKey",
    "WindowBatches",
    "Windows",
    "compress",
    "denoising_loss",
    "parse_obs_keys",
    "student_positions",
]
