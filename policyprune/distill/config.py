"""Hyper-parameters of consistency distillation: :class:`DistillConfig` (frozen, validated).

Example:
    >>> DistillConfig(skip=10).skip
    10
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..errors import InvalidType, InvalidValue, check_choice, check_int, check_real, is_int, is_real
from ..sampling.schedules import Schedule
from ..sampling.solvers import SOLVERS, STOCHASTIC, default_skip, get_solver

LOSSES = ("l2", "huber")
EMA_SCHEDULES = ("linear", "cosine")
#: How the student's raw output ``F`` is read: as x0 (``sample``), as epsilon, or as a flow
#: velocity (flow-matching teachers).
PARAMETERIZATIONS = ("sample", "epsilon", "velocity")
#: How the grid interval ``n -> n + k`` of each example is drawn.
INTERVAL_SAMPLINGS = ("uniform", "lognormal")
#: Per-interval loss weights: none, or ``1 / (sigma_{n+k} - sigma_n)`` (iCT).
LOSS_WEIGHTINGS = ("uniform", "inverse_dt")


def _bad(field: str, expected: str, value: Any) -> InvalidValue:
    return InvalidValue(
        field,
        expected,
        repr(value),
        message=f"`{field}={value!r}`: expected {expected}, got {value!r}",
    )


_is_int, _is_real = is_int, is_real


@dataclass(frozen=True)
class DistillConfig:
    """Hyper-parameters of consistency distillation (validated on construction).

    Args:
        skip: solver skip interval ``k`` in schedule positions; must divide the schedule's step
            count. ``None``: ``num_steps // 10`` when 10 divides it (DP-T: 10), else 1 (EDM).
        solver: ``"ddim"`` (discrete) or ``"euler"`` / ``"heun"`` (EDM, flow); ``None``: ddim
            / heun / euler (flow).
        loss: ``"l2"`` (mean squared error) or ``"huber"`` (pseudo-Huber per sample,
            ``sqrt(|d|^2 + c^2) - c``).
        huber_c: pseudo-Huber ``c``; ``None``: ``0.00054 * sqrt(numel per sample)`` (iCT).
        sigma_data: boundary scalings' ``sigma_data``; ``None``: the schedule's (0.5).
        time_scale: boundary scalings' time scale; ``None``: 10 (LCM).
        ema_start, ema_end: EMA decay at progress 0 and 1 (paper: 0.95 -> 0.999).
        ema_schedule: ``"linear"`` or ``"cosine"`` ramp between them.
        total_steps: optimizer steps of the run, warm-up included; progress =
            (steps - warmup_steps) / (total_steps - warmup_steps) when set.
        warmup_steps: x0 warm-up steps before distillation (module docstring); 0: none.
        guidance_scale: classifier-free guidance weight ``w`` of the teacher, or ``None``.
        seed: seed of the grid-index / noise draws.
        clipped_eps: the teacher solver re-derives epsilon from the clipped x0 (diffusers'
            ``use_clipped_model_output=True``); ``False``: the network's epsilon, as diffusers'
            DDIM default. DDIM / DPM-Solver++ on DDPM teachers only.
        teacher_substeps: the teacher's step ``n + k -> n`` is taken as this many equal solver
            steps (must divide ``skip``): the target follows the finer ODE of grid
            ``k / substeps`` while the student still bootstraps over ``k`` (costs that many
            teacher calls). With ``solver="dpmpp_2m"`` the substeps are 2nd order (multistep);
            one DPM-Solver++ step alone is first order, i.e. DDIM.
        parameterization: ``"sample"`` (``F`` read as x0, the paper's) or ``"epsilon"`` (``F``
            read as epsilon and turned into x0 with the teacher's conversion and clipping, so a
            student copied from an epsilon teacher starts as its denoiser); DDPM teachers only.
            ``"velocity"`` (flow teachers only): ``F`` read as the flow velocity,
            ``f = x - sigma dx/dsigma`` (the exact boundary: ``sigma_data`` and ``time_scale``
            are not used), so a student copied from the teacher starts as its one-step Euler
            x0 estimate.
        eps_alpha_min: with ``parameterization="epsilon"``: the denominator ``sqrt(abar)`` of
            ``x0 = (x - sqrt(1 - abar) eps) / sqrt(abar)`` clamped from below to this value;
            ``None``: no clamp (exactly the teacher's conversion).
        interval_sampling: ``"uniform"`` over the grid intervals, or ``"lognormal"``: interval
            ``[sigma_n, sigma_{n+k}]`` with the probability a lognormal
            ``log sigma ~ N(lognormal_mean, lognormal_std^2)`` gives it (iCT), on the
            EDM-equivalent noise level ``sigma = sqrt(1 - abar) / sqrt(abar)`` (EDM: sigma).
        lognormal_mean, lognormal_std: its parameters (iCT: -1.1, 2.0).
        loss_weighting: ``"uniform"`` or ``"inverse_dt"``: each example's distance weighted by
            ``1 / (sigma_{n+k} - sigma_n)``, normalised to mean 1 under the interval draw.

    >>> round(DistillConfig(skip=10).ema_decay(0.5), 6)
    0.9745
    >>> DistillConfig(loss="l1")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: `loss='l1'`: expected one of ['l2', 'huber'], got 'l1'
    """

    skip: int | None = None
    solver: str | None = None
    loss: str = "l2"
    huber_c: float | None = None
    sigma_data: float | None = None
    time_scale: float | None = None
    ema_start: float = 0.95
    ema_end: float = 0.999
    ema_schedule: str = "linear"
    total_steps: int | None = None
    warmup_steps: int = 0
    guidance_scale: float | None = None
    seed: int = 0
    clipped_eps: bool = False
    teacher_substeps: int = 1
    parameterization: str = "sample"
    eps_alpha_min: float | None = None
    interval_sampling: str = "uniform"
    lognormal_mean: float = -1.1
    lognormal_std: float = 2.0
    loss_weighting: str = "uniform"

    def __post_init__(self) -> None:
        if self.skip is not None and not (_is_int(self.skip) and self.skip >= 1):
            raise _bad("skip", "None or an int >= 1", self.skip)
        if self.solver is not None:
            if not isinstance(self.solver, str):
                raise _bad("solver", "None or a solver name", self.solver)
            if self.solver.lower() in STOCHASTIC:
                raise ValueError(
                    f"`solver={self.solver!r}`: a stochastic sampler, not an ODE solver; "
                    f"expected one of {list(SOLVERS)}, got {self.solver!r}"
                )
            if self.solver not in SOLVERS:
                raise _bad("solver", f"one of {list(SOLVERS)}", self.solver)
        if self.loss not in LOSSES:
            raise _bad("loss", f"one of {list(LOSSES)}", self.loss)
        for name in ("huber_c", "sigma_data", "time_scale"):
            v = getattr(self, name)
            if v is not None and not (_is_real(v) and v > 0):
                raise _bad(name, "None or a float > 0", v)
        for name in ("ema_start", "ema_end"):
            v = getattr(self, name)
            if not (_is_real(v) and 0 <= v < 1):
                raise _bad(name, "a float in [0, 1)", v)
        if self.ema_start > self.ema_end:
            raise ValueError(
                f"`ema_start={self.ema_start}`: expected <= ema_end={self.ema_end}, "
                f"got {self.ema_start}"
            )
        if self.ema_schedule not in EMA_SCHEDULES:
            raise _bad("ema_schedule", f"one of {list(EMA_SCHEDULES)}", self.ema_schedule)
        if self.total_steps is not None and not (
            _is_int(self.total_steps) and self.total_steps >= 1
        ):
            raise _bad("total_steps", "None or an int >= 1", self.total_steps)
        if not (_is_int(self.warmup_steps) and self.warmup_steps >= 0):
            raise _bad("warmup_steps", "an int >= 0", self.warmup_steps)
        if self.total_steps is not None and self.warmup_steps >= self.total_steps:
            raise ValueError(
                f"`warmup_steps={self.warmup_steps}`: expected < total_steps={self.total_steps} "
                f"(some steps must distil), got {self.warmup_steps}"
            )
        if self.guidance_scale is not None and not _is_real(self.guidance_scale):
            raise _bad("guidance_scale", "None or a finite float", self.guidance_scale)
        if not (_is_int(self.seed) and self.seed >= 0):
            raise _bad("seed", "an int >= 0", self.seed)
        if not isinstance(self.clipped_eps, bool):
            raise InvalidType("clipped_eps", "a bool", repr(self.clipped_eps))
        check_int("teacher_substeps", self.teacher_substeps, low=1)
        check_choice("parameterization", self.parameterization, PARAMETERIZATIONS)
        check_real("eps_alpha_min", self.eps_alpha_min, low=0, low_open=True, optional=True)
        check_choice("interval_sampling", self.interval_sampling, INTERVAL_SAMPLINGS)
        check_real("lognormal_mean", self.lognormal_mean)
        check_real("lognormal_std", self.lognormal_std, low=0, low_open=True)
        check_choice("loss_weighting", self.loss_weighting, LOSS_WEIGHTINGS)

    def ema_decay(self, progress: float) -> float:
        """EMA decay ``mu`` at training progress ``p`` in [0, 1] (clipped).

        >>> c = DistillConfig()
        >>> c.ema_decay(0.0), c.ema_decay(1.0)
        (0.95, 0.999)
        """
        p = min(max(float(progress), 0.0), 1.0)
        lo, hi = self.ema_start, self.ema_end
        if self.ema_schedule == "linear":
            return lo + (hi - lo) * p
        return hi - (hi - lo) * (1.0 + math.cos(math.pi * p)) / 2.0

    def resolve(self, schedule: Schedule) -> DistillConfig:
        """A copy with every ``None`` default filled in for ``schedule``; checks ``skip``.

        >>> from policyprune.sampling.schedules import DiscreteSchedule
        >>> DistillConfig(skip=7).resolve(DiscreteSchedule.make(100))
        Traceback (most recent call last):
        ...
        ValueError: `skip=7`: must divide num_train_timesteps=100, got 7
        """
        skip = default_skip(schedule) if self.skip is None else self.skip
        schedule.check_skip(skip)
        solver = get_solver(self.solver, schedule, clipped_eps=self.clipped_eps).name
        if skip % self.teacher_substeps:
            raise InvalidValue(
                "teacher_substeps",
                f"a divisor of skip={skip}",
                self.teacher_substeps,
            )
        if self.parameterization == "epsilon" and schedule.kind != "discrete":
            raise InvalidType(
                "schedule",
                "a DiscreteSchedule for parameterization='epsilon' (an EDM teacher already "
                "outputs x0: use 'sample'; a flow teacher outputs a velocity: use 'velocity')",
                type(schedule).__name__,
            )
        if self.parameterization == "velocity" and schedule.kind != "flow":
            raise InvalidType(
                "schedule",
                "a FlowSchedule for parameterization='velocity'",
                type(schedule).__name__,
            )
        if self.loss_weighting == "inverse_dt" and schedule.kind == "flow":
            raise InvalidValue(
                "loss_weighting",
                "'uniform' for a FlowSchedule (its top interval ends at pure noise, an "
                "infinite EDM-equivalent sigma, so 'inverse_dt' would give it weight 0)",
                repr(self.loss_weighting),
            )
        return dataclasses.replace(
            self,
            skip=skip,
            solver=solver,
            sigma_data=schedule.default_sigma_data if self.sigma_data is None else self.sigma_data,
            time_scale=schedule.default_time_scale if self.time_scale is None else self.time_scale,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict.

        >>> DistillConfig().to_dict()["loss"]
        'l2'
        """
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DistillConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error.

        >>> DistillConfig.from_dict({"skip": 5}).skip
        5
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"DistillConfig: unknown fields {unknown}; expected {sorted(names)}")
        return cls(**data)


__all__ = [
    "EMA_SCHEDULES",
    "INTERVAL_SAMPLINGS",
    "LOSSES",
    "LOSS_WEIGHTINGS",
    "PARAMETERIZATIONS",
    "DistillConfig",
]
