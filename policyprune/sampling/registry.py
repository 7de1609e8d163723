"""The sampler registry: sampler kind (the CLI name) -> sampler class, and the teacher defaults.

One typed table (:data:`SAMPLER_CLASSES`) maps each kind to its class; :func:`build_sampler`
makes a sampler from a kind, :func:`sampler_kind` goes back from a sampler to its kind, and
:data:`TEACHERS` / :func:`default_schedule` say what a policy gets when nothing is named.
Solver names live once, in :data:`policyprune.sampling.solvers.SOLVERS`.

Example:
    >>> from policyprune.adapters.dpt import TransformerForDiffusion, DPTAdapter
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> s = build_sampler(m, DPTAdapter(), "dpmpp_2m", 10, clipped_eps=True)
    >>> sampler_kind(s), s.nfe, s.solver.clipped_eps
    ('dpmpp_2m', 10, True)
"""

from __future__ import annotations

from typing import Any

from torch import nn

from ..adapter import Adapter
from ..errors import InvalidValue, check_int
from .flow import FlowSchedule
from .samplers import (
    ConsistencySampler,
    DDIMSampler,
    DDPMSampler,
    DPMSolverSampler,
    EDMSampler,
    FlowSampler,
    Sampler,
)
from .schedules import DiscreteSchedule, EDMSchedule, Schedule
from .solvers import default_skip

#: Sampler kinds (CLI names) and their classes.
SAMPLER_CLASSES: dict[str, type[Sampler]] = {
    "ddpm": DDPMSampler,
    "ddim": DDIMSampler,
    "dpmpp_2m": DPMSolverSampler,
    "edm": EDMSampler,
    "consistency": ConsistencySampler,
    "flow": FlowSampler,
}
#: The kinds, in the table's order.
SAMPLERS: tuple[str, ...] = tuple(SAMPLER_CLASSES)
#: Kinds that sample the teacher itself: asked for more steps than the default grid has, they
#: get a grid with that many steps.
TEACHER_KINDS: tuple[str, ...] = ("ddpm", "ddim", "dpmpp_2m", "edm", "flow")
#: The teacher sampler and NFE used when none is named, by the adapter's time kind:
#: DDPM-style discrete teachers run 100 steps (DP-T), EDM teachers 10 (MDT-V, MoDE), flow
#: teachers 10 Euler steps (pi0, SmolVLA).
TEACHERS: dict[str, tuple[str, int]] = {
    "discrete": ("ddpm", 100),
    "sigma": ("edm", 10),
    "flow": ("flow", 10),
}


def default_schedule(adapter: Adapter, num_steps: int | None = None) -> Schedule:
    """The schedule a sampler gets when none is given: 100-step cosine DDPM (DP-T's) for
    discrete adapters, a 10-point exponential EDM grid for sigma adapters, a 10-step uniform
    :class:`~policyprune.sampling.flow.FlowSchedule` (``noise_at_1``, time scale 1) for flow
    adapters.

    >>> from policyprune.adapters.dpt import DPTAdapter
    >>> default_schedule(DPTAdapter()).num_steps
    100
    """
    if adapter.time_kind == "sigma":
        return EDMSchedule.exponential(num_steps or TEACHERS["sigma"][1])
    if adapter.time_kind == "flow":
        return FlowSchedule(num_steps or TEACHERS["flow"][1])
    return DiscreteSchedule.make(num_steps or TEACHERS["discrete"][1], clip_sample=1.0)


def build_sampler(
    policy: nn.Module,
    adapter: Adapter,
    kind: str | None = None,
    nfe: int | None = None,
    schedule: Schedule | None = None,
    **options: Any,
) -> Sampler:
    """A sampler of ``kind`` (one of :data:`SAMPLERS`) with ``nfe`` steps.

    Defaults come from :data:`TEACHERS` by the adapter's time kind, unless the adapter reads
    the policy's own schedule (:meth:`~policyprune.adapter.Adapter.policy_schedule`): then a
    teacher kind runs its whole grid and every kind uses it. For ``consistency`` the
    distillation skip is the schedule's default when ``nfe`` fits its grid, else 1.
    ``options`` go to the sampler class (``eta=``, ``clipped_eps=`` for DDIM, ...).

    >>> from policyprune.adapters.dpt import TransformerForDiffusion, DPTAdapter
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> build_sampler(m, DPTAdapter(), "consistency", 4).nfe
    4
    >>> build_sampler(m, DPTAdapter(), "rk4")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: sampler: expected one of ['ddpm', 'ddim', 'dpmpp_2m', \
'edm', 'consistency', 'flow'], got 'rk4'
    """
    teacher_kind, teacher_nfe = TEACHERS[adapter.time_kind]
    if kind is not None and not isinstance(kind, str):
        raise InvalidValue("sampler", f"one of {list(SAMPLERS)}", repr(kind))
    kind = (kind or teacher_kind).lower()
    if kind not in SAMPLER_CLASSES:
        raise InvalidValue("sampler", f"one of {list(SAMPLERS)}", repr(kind))
    check_int("nfe", nfe, low=1, optional=True)
    own = adapter.policy_schedule(policy) if schedule is None else None
    if own is not None and kind in TEACHER_KINDS and nfe is None:
        nfe = own.num_steps  # the teacher on the grid it was trained with
    nfe = nfe or (teacher_nfe if kind != "consistency" else 4)
    if own is not None and (kind not in TEACHER_KINDS or nfe <= own.num_steps):
        schedule = own  # the policy's own schedule (grid, time convention) over the default
    if schedule is None:
        # A teacher at NFE above the default grid gets a grid with that many steps.
        grow = kind in TEACHER_KINDS and nfe > teacher_nfe
        schedule = default_schedule(adapter, nfe if grow else None)
    cls = SAMPLER_CLASSES[kind]
    if cls is ConsistencySampler and "skip" not in options and "positions" not in options:
        skip = default_skip(schedule)
        if nfe > schedule.num_steps // skip:
            skip = 1
        options = {**options, "skip": skip}
    return cls(policy, adapter, schedule, nfe, **options)


def sampler_kind(sampler: nn.Module) -> str:
    """The kind (CLI name) of a sampler's class; ``""`` for a sampler not in the table.

    >>> sampler_kind(nn.Linear(1, 1))
    ''
    """
    for kind, cls in SAMPLER_CLASSES.items():
        if type(sampler) is cls:
            return kind
    return ""


__all__ = [
    "SAMPLERS",
    "SAMPLER_CLASSES",
    "TEACHERS",
    "TEACHER_KINDS",
    "build_sampler",
    "default_schedule",
    "sampler_kind",
]
