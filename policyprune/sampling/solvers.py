"""Deterministic ODE steps from grid position ``n_from`` down to ``n_to`` (teacher solvers).

* ``ddim`` (eta = 0) for discrete DDPM schedules;
* ``euler`` and ``heun`` (2nd order; Euler on the last step into sigma = 0, as EDM) for EDM
  sigma schedules.

A step takes a ``denoise(x, n)`` callable that returns the teacher's raw output at positions ``n``
(the caller maps positions to network times and applies guidance, see :func:`guided`). Positions
are python ints (samplers: every coefficient is a python float, so graphs export) or (B,) integer
tensors (distillation: one position per sample).

Default skip interval (:func:`default_skip`): ``num_steps // 10`` when 10 divides it (a 10-point
grid: ``k = 10`` for DP-T's 100-step DDPM), else 1; an EDM teacher sampled in 10 steps gets
``k = 1``: the distillation grid is the teacher's own sampling grid.

Example:
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> s = DiscreteSchedule.make(100, prediction_type="sample")
    >>> x0 = torch.ones(2, 3)
    >>> xt = s.add_noise(x0, torch.zeros(2, 3), 50)
    >>> get_solver("ddim", s).step(lambda x, n: x0, s, xt, 50, 0).tolist()[0]
    [1.0, 1.0, 1.0]
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import torch
from torch import Tensor

from .schedules import DiscreteSchedule, EDMSchedule, Positions, Schedule

#: ``denoise(x, n) -> raw teacher output`` shaped like ``x``.
Denoiser = Callable[[Tensor, Positions], Tensor]

#: Names of stochastic samplers that must not be used as the distillation ODE solver.
STOCHASTIC = ("ddpm", "ancestral", "euler_ancestral", "dpmpp_sde", "dpmpp_2m_sde", "sde")


def _expect(schedule: Schedule, kind: type[Schedule], solver: str) -> None:
    if not isinstance(schedule, kind):
        raise TypeError(
            f"solver {solver!r}: expected a {kind.__name__}, got {type(schedule).__name__}"
        )


class ODESolver:
    """One deterministic step of the probability-flow ODE between two grid positions."""

    name: ClassVar[str]
    kinds: ClassVar[tuple[str, ...]]
    #: denoiser calls per step (Heun: 2, except into sigma = 0).
    calls: ClassVar[int] = 1

    def step(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        """``x`` at ``n_from`` -> the solver's estimate at ``n_to < n_from``: (B, ...)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class DDIMSolver(ODESolver):
    """DDIM with eta = 0: ``x_to = sqrt(abar_to) x0 + sqrt(1 - abar_to) eps``.

    >>> s = DiscreteSchedule.make(10)
    >>> DDIMSolver().step(lambda x, n: torch.zeros_like(x), s, torch.ones(1, 2), 10, 0).shape
    torch.Size([1, 2])
    """

    name = "ddim"
    kinds = ("discrete",)

    def step(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        _expect(schedule, DiscreteSchedule, self.name)
        x0, eps = schedule.predict(denoise(x, n_from), x, n_from)  # (B, ...) each
        a, b = schedule._noise_coeffs(n_to, x)
        return a * x0 + b * eps  # (B, ...)


class EulerSolver(ODESolver):
    """Euler on ``dx/dsigma = (x - D(x, sigma)) / sigma``.

    >>> s = EDMSchedule([1.0, 2.0])
    >>> EulerSolver().step(lambda x, n: torch.zeros_like(x), s, torch.ones(1), 2, 1).item()
    0.5
    """

    name = "euler"
    kinds = ("sigma",)

    def step(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        _expect(schedule, EDMSchedule, self.name)
        s, s_to = schedule.sigma(n_from, x), schedule.sigma(n_to, x)
        d = (x - schedule.to_x0(denoise(x, n_from), x, n_from)) / s  # (B, ...) dx/dsigma
        return x + (s_to - s) * d  # (B, ...)


class HeunSolver(ODESolver):
    """Heun (EDM's 2nd-order corrector); a step into sigma = 0 is an Euler step.

    >>> s = EDMSchedule([1.0, 2.0])
    >>> HeunSolver().step(lambda x, n: torch.zeros_like(x), s, torch.ones(1), 2, 1).item()
    0.5
    """

    name = "heun"
    kinds = ("sigma",)
    calls = 2

    def step(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        _expect(schedule, EDMSchedule, self.name)
        s, s_to = schedule.sigma(n_from, x), schedule.sigma(n_to, x)
        d = (x - schedule.to_x0(denoise(x, n_from), x, n_from)) / s  # (B, ...)
        x_euler = x + (s_to - s) * d  # (B, ...)
        if isinstance(n_to, int):
            if n_to == 0:
                return x_euler
            d2 = (x_euler - schedule.to_x0(denoise(x_euler, n_to), x_euler, n_to)) / s_to
            return x + (s_to - s) * (d + d2) / 2  # (B, ...)
        # Per-sample positions: samples heading into sigma = 0 keep the Euler step; the others
        # are corrected. The denoiser sees a safe position (>= 1) everywhere.
        safe_to = n_to.clamp(min=1)
        s_safe = schedule.sigma(safe_to, x)
        d2 = (x_euler - schedule.to_x0(denoise(x_euler, safe_to), x_euler, safe_to)) / s_safe
        x_heun = x + (s_to - s) * (d + d2) / 2  # (B, ...)
        return torch.where(s_to > 0, x_heun, x_euler)  # (B, ...)


SOLVERS: dict[str, type[ODESolver]] = {c.name: c for c in (DDIMSolver, EulerSolver, HeunSolver)}


def default_solver(schedule: Schedule) -> str:
    """``"ddim"`` for discrete schedules, ``"heun"`` for EDM sigma schedules.

    >>> default_solver(EDMSchedule([1.0]))
    'heun'
    """
    return "ddim" if schedule.kind == "discrete" else "heun"


def default_skip(schedule: Schedule) -> int:
    """``num_steps // 10`` when 10 divides ``num_steps`` (a 10-point grid), else 1.

    >>> default_skip(DiscreteSchedule.make(100)), default_skip(EDMSchedule.exponential(10))
    (10, 1)
    """
    n = schedule.num_steps
    return n // 10 if n % 10 == 0 else 1


def get_solver(name: str | None, schedule: Schedule) -> ODESolver:
    """The ODE solver called ``name`` for ``schedule``'s kind (``None``: the default).

    >>> get_solver(None, DiscreteSchedule.make(100)).name
    'ddim'
    >>> get_solver("ddpm", DiscreteSchedule.make(100))
    Traceback (most recent call last):
    ...
    ValueError: solver='ddpm': a stochastic sampler, not an ODE solver; consistency distillation \
needs a deterministic step. Expected one of ['ddim'] for a discrete schedule, got 'ddpm'
    """
    if name is None:
        name = default_solver(schedule)
    allowed = [n for n, c in SOLVERS.items() if schedule.kind in c.kinds]
    if isinstance(name, str) and name.lower() in STOCHASTIC:
        raise ValueError(
            f"solver={name!r}: a stochastic sampler, not an ODE solver; consistency "
            f"distillation needs a deterministic step. Expected one of {allowed} for a "
            f"{schedule.kind} schedule, got {name!r}"
        )
    if name not in allowed:
        raise ValueError(
            f"solver: expected one of {allowed} for a {schedule.kind} schedule, got {name!r}"
        )
    return SOLVERS[name]()


def guided(denoise_cond: Denoiser, denoise_uncond: Denoiser, w: float) -> Denoiser:
    """Classifier-free guidance: ``uncond + w * (cond - uncond)`` on raw teacher outputs.

    The x0 / eps conversions are affine in the output, so guiding outputs guides them too.

    >>> f = guided(lambda x, n: x + 1, lambda x, n: x, 2.0)
    >>> f(torch.zeros(1), 1).item()
    2.0
    """

    def denoise(x: Tensor, n: Positions) -> Tensor:
        out_u = denoise_uncond(x, n)  # (B, ...)
        return out_u + w * (denoise_cond(x, n) - out_u)  # (B, ...)

    return denoise


__all__ = [
    "SOLVERS",
    "STOCHASTIC",
    "DDIMSolver",
    "Denoiser",
    "EulerSolver",
    "HeunSolver",
    "ODESolver",
    "default_skip",
    "default_solver",
    "get_solver",
    "guided",
]
