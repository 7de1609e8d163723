"""Sampling from a diffusion policy: noise schedules, ODE solvers and the exportable samplers.

Modules: :mod:`.schedules` (DDPM :class:`DiscreteSchedule`, :class:`EDMSchedule`),
:mod:`.flow` (flow-matching :class:`FlowSchedule`),
:mod:`.solvers` (deterministic steps between schedule positions: DDIM, DPM-Solver++(2M),
Euler, Heun), :mod:`.samplers` (``nn.Module`` samplers that export as one graph),
:mod:`.registry` (sampler kind -> class, :func:`build_sampler`, the teacher defaults).

Example:
    >>> from policyprune.sampling import DiscreteSchedule
    >>> DiscreteSchedule.make(100).num_train_timesteps
    100
"""

from __future__ import annotations

from .flow import FlowSchedule
from .registry import SAMPLER_CLASSES, SAMPLERS, TEACHERS, build_sampler, sampler_kind
from .samplers import (
    ConsistencySampler,
    DDIMSampler,
    DDPMSampler,
    DPMSolverSampler,
    EDMSampler,
    FlowSampler,
    Sampler,
    check_kinds,
)
from .schedules import DiscreteSchedule, EDMSchedule, Schedule

__all__ = [
    "SAMPLERS",
    "SAMPLER_CLASSES",
    "TEACHERS",
    "ConsistencySampler",
    "DDIMSampler",
    "DDPMSampler",
    "DPMSolverSampler",
    "DiscreteSchedule",
    "EDMSchedule",
    "EDMSampler",
    "FlowSampler",
    "FlowSchedule",
    "Sampler",
    "Schedule",
    "build_sampler",
    "check_kinds",
    "sampler_kind",
]
