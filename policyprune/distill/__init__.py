"""Stage 2, step distillation: a few-step student trained against the user's teacher.

Modules: :mod:`.config` (:class:`DistillConfig`), :mod:`.consistency`
(:class:`ConsistencyDistiller`), :mod:`.distribution_matching` (:class:`DistributionMatchingDistiller`),
:mod:`.trajectory` (:class:`TrajectoryDistiller`). Schedules and ODE solvers live in :mod:`policyprune.sampling`,
which samplers share.

Example:
    >>> from policyprune.distill import DistillConfig
    >>> DistillConfig(skip=10).ema_start
    0.95
"""

from __future__ import annotations

from .config import DistillConfig
from .consistency import ConsistencyDistiller, distill, unwrap
from .distribution_matching import DistributionMatchingConfig, DistributionMatchingDistiller
from .trajectory import TrajectoryConfig, TrajectoryDistiller

__all__ = ["ConsistencyDistiller", "DistillConfig", "distill", "unwrap"]
__all__ += ["DistributionMatchingConfig", "DistributionMatchingDistiller"]
__all__ += ["TrajectoryConfig", "TrajectoryDistiller"]
