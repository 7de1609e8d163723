"""Sampling from a diffusion policy: noise schedules, ODE solvers and the exportable samplers.

Modules: :mod:`.schedules` (DDPM :class:`DiscreteSchedule`, :class:`EDMSchedule`),
:mod:`.solvers` (one deterministic step between two schedule positions: DDIM, Euler, Heun),
:mod:`.samplers` (``nn.Module`` samplers that export as one graph).

Example:
    >>> from policyprune.sampling import DiscreteSchedule
    >>> DiscreteSchedule.make(100).num_train_timesteps
    100
"""

from __future__ import annotations

from .samplers import (
    ConsistencySampler,
    DDIMSampler,
    DDPMSampler,
    EDMSampler,
    Sampler,
    check_kinds,
)
from .schedules import DiscreteSchedule, EDMSchedule, Schedule

__all__ = [
    "ConsistencySampler",
    "DDIMSampler",
    "DDPMSampler",
    "DiscreteSchedule",
    "EDMSchedule",
    "EDMSampler",
    "Sampler",
    "Schedule",
    "check_kinds",
]
