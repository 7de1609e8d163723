"""Deterministic ODE steps from grid position ``n_from`` down to ``n_to`` (teacher solvers).

* ``ddim`` (eta = 0) for discrete DDPM schedules;
* ``dpmpp_2m`` (DPM-Solver++(2M): multistep, 2nd order, data prediction) for both kinds;
* ``euler`` and ``heun`` (2nd order; Euler on the last step into sigma = 0, as EDM) for EDM
  sigma schedules and flow-matching schedules (:class:`~policyprune.sampling.flow.FlowSchedule`:
  the ODE ``dx/dsigma`` is the network's velocity, up to the convention's sign).

``clipped_eps`` (DDIM, DPM-Solver++): where the schedule clips x0, re-derive epsilon from the
clipped x0 instead of keeping the network's (see
:meth:`~policyprune.sampling.schedules.DiscreteSchedule.predict`).

:meth:`ODESolver.step` is one step; :meth:`ODESolver.solve` walks a list of positions (a
multistep solver reuses its earlier x0 estimates there; its first step is first order, and for
DPM-Solver++ that first-order step is DDIM with the same ``clipped_eps``).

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

import math
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import torch
from torch import Tensor

from ..errors import InvalidType, InvalidValue
from .flow import FlowSchedule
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
    """One deterministic step of the probability-flow ODE between two grid positions.

    Args:
        clipped_eps: re-derive epsilon from the clipped x0 (solvers that have an epsilon:
            DDIM, DPM-Solver++); EDM solvers only accept ``False``.
    """

    name: ClassVar[str]
    kinds: ClassVar[tuple[str, ...]]
    #: denoiser calls per step (Heun: 2, except into sigma = 0).
    calls: ClassVar[int] = 1
    #: whether the solver has an epsilon that ``clipped_eps`` can re-derive.
    has_eps: ClassVar[bool] = False

    def __init__(self, clipped_eps: bool = False) -> None:
        if not isinstance(clipped_eps, bool):
            raise InvalidType(
                "clipped_eps", "a bool", f"{type(clipped_eps).__name__} {clipped_eps!r}"
            )
        if clipped_eps and not self.has_eps:
            raise InvalidValue(
                "clipped_eps",
                f"False for solver {self.name!r} (it steps an EDM teacher's x0, which is not "
                "clipped)",
                clipped_eps,
            )
        self.clipped_eps = clipped_eps

    def check(self, schedule: Schedule) -> None:
        """Raise :class:`~policyprune.errors.InvalidType` unless this solver can step
        ``schedule``'s kind.

        >>> DDIMSolver().check(EDMSchedule([1.0]))
        Traceback (most recent call last):
        ...
        policyprune.errors.InvalidType: schedule: solver 'ddim' steps a discrete schedule, \
expected a DiscreteSchedule, got EDMSchedule (kind 'sigma')
        """
        if schedule.kind not in self.kinds:
            want = " or ".join(_KIND_CLASS[k] for k in self.kinds)
            raise InvalidType(
                "schedule",
                want,
                type(schedule).__name__,
                message=f"schedule: solver {self.name!r} steps a "
                f"{' or '.join(k + ' schedule' for k in self.kinds)}, expected a {want}, got "
                f"{type(schedule).__name__} "
                f"(kind {schedule.kind!r})",
            )

    def step(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        """``x`` at ``n_from`` -> the solver's estimate at ``n_to < n_from``: (B, ...)."""
        raise NotImplementedError

    def solve(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, path: Sequence[Positions]
    ) -> Tensor:
        """``x`` at ``path[0]`` stepped through ``path[1:]`` (decreasing positions): (B, ...).

        One-step solvers chain :meth:`step`; multistep solvers override this.

        >>> s = DiscreteSchedule.make(10, prediction_type="sample")
        >>> DDIMSolver().solve(lambda x, n: torch.ones_like(x), s, torch.zeros(1), [10, 5, 0])
        tensor([1.])
        """
        return self.solve_states(denoise, schedule, x, path)[-1]

    def solve_states(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, path: Sequence[Positions]
    ) -> list[Tensor]:
        """Like :meth:`solve`, but every state: ``len(path) - 1`` tensors, the one after each
        step (trajectory distillation records the teacher's path with it).

        >>> s = DiscreteSchedule.make(10, prediction_type="sample")
        >>> len(DDIMSolver().solve_states(lambda x, n: x, s, torch.zeros(1), [10, 5, 0]))
        2
        """
        states = []
        for n_from, n_to in zip(path[:-1], path[1:]):
            x = self.step(denoise, schedule, x, n_from, n_to)  # (B, ...)
            states.append(x)
        return states

    def __repr__(self) -> str:
        extra = "clipped_eps=True" if self.clipped_eps else ""
        return f"{type(self).__name__}({extra})"


_KIND_CLASS = {"discrete": "DiscreteSchedule", "sigma": "EDMSchedule", "flow": "FlowSchedule"}


class DDIMSolver(ODESolver):
    """DDIM with eta = 0: ``x_to = sqrt(abar_to) x0 + sqrt(1 - abar_to) eps``.

    >>> s = DiscreteSchedule.make(10)
    >>> DDIMSolver().step(lambda x, n: torch.zeros_like(x), s, torch.ones(1, 2), 10, 0).shape
    torch.Size([1, 2])
    """

    name = "ddim"
    kinds = ("discrete",)
    has_eps = True

    def step(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        _expect(schedule, DiscreteSchedule, self.name)
        x0, eps = schedule.predict(
            denoise(x, n_from), x, n_from, clipped_eps=self.clipped_eps
        )  # (B, ...) each
        a, b = schedule._noise_coeffs(n_to, x)
        return a * x0 + b * eps  # (B, ...)


def _log(v: Tensor | float) -> Tensor | float:
    return torch.log(v) if isinstance(v, Tensor) else math.log(v)


class DPMSolverPP2M(ODESolver):
    """DPM-Solver++(2M): the multistep 2nd-order solver of the data-prediction ODE.

    With ``x = a x0 + b eps`` (DDPM: ``a = sqrt(abar)``, ``b = sqrt(1 - abar)``; EDM: ``a = 1``,
    ``b = sigma``) and ``lambda = log(a / b)``, a step from ``s`` to ``t`` (``h = lambda_t -
    lambda_s``) is ``x_t = (b_t / b_s) x_s + (a_t - a_s b_t / b_s) D`` with ``D = x0_s`` (first
    order: exactly DDIM) or, given the previous estimate ``x0_p`` at ``lambda_p``,
    ``D = x0_s + (x0_s - x0_p) / (2 r)``, ``r = (lambda_s - lambda_p) / h`` (Lu et al. 2022).
    A step into the clean position (``b_t = 0``) is first order: it returns ``x0_s``.

    ``clipped_eps=False`` (default) replaces ``x_s`` by ``a_s x0_s + b_s eps_s`` with the
    network's own epsilon (today's DDIM at first order); ``True`` keeps ``x_s`` itself, which is
    the solver as published and as diffusers' ``DPMSolverMultistepScheduler`` with
    thresholding. Where clipping does not bind the two are equal.

    >>> s = DiscreteSchedule.make(10, prediction_type="sample")
    >>> DPMSolverPP2M().solve(lambda x, n: torch.ones_like(x), s, torch.zeros(1), [10, 6, 3, 0])
    tensor([1.])
    """

    name = "dpmpp_2m"
    kinds = ("discrete", "sigma")
    has_eps = True

    def _data(
        self, schedule: Schedule, out: Tensor, x: Tensor, n: Positions, a: Any, b: Any
    ) -> tuple[Tensor, Tensor]:
        # (clipped x0, the x_s the update starts from)
        if isinstance(schedule, DiscreteSchedule):
            x0, eps = schedule.predict(out, x, n, clipped_eps=self.clipped_eps)
            if self.clipped_eps or schedule.clip_sample is None:
                return x0, x
            return x0, a * x0 + b * eps  # (B, ...) rebuilt with the network's epsilon
        return schedule.to_x0(out, x, n), x

    def _coeffs(self, schedule: Schedule, n: Positions, like: Tensor) -> tuple[Any, Any]:
        return schedule._noise_coeffs(n, like)

    def solve_states(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, path: Sequence[Positions]
    ) -> list[Tensor]:
        self.check(schedule)
        prev: tuple[Tensor, Any] | None = None  # (x0, lambda) of the previous step
        states = []
        for n_from, n_to in zip(path[:-1], path[1:]):
            a_s, b_s = self._coeffs(schedule, n_from, x)
            a_t, b_t = self._coeffs(schedule, n_to, x)
            x0, x_s = self._data(schedule, denoise(x, n_from), x, n_from, a_s, b_s)
            lam_s = _log(a_s / b_s)
            d = x0 if prev is None else self._second_order(x0, lam_s, prev, a_t, b_t)
            x = (b_t / b_s) * x_s + (a_t - a_s * b_t / b_s) * d  # (B, ...)
            prev = (x0, lam_s)
            states.append(x)
        return states

    @staticmethod
    def _second_order(x0: Tensor, lam_s: Any, prev: tuple[Tensor, Any], a_t: Any, b_t: Any) -> Any:
        x0_p, lam_p = prev
        if not isinstance(b_t, Tensor):
            if b_t == 0:
                return x0  # into the clean point: first order (lambda_t = inf)
            r = (lam_s - lam_p) / (math.log(a_t / b_t) - lam_s)
            return x0 + (x0 - x0_p) / (2 * r)
        clean = b_t <= 0
        safe_b = torch.where(clean, torch.ones_like(b_t), b_t)
        r = (lam_s - lam_p) / (torch.log(a_t / safe_b) - lam_s)
        r = torch.where(clean, torch.ones_like(r), r)
        return torch.where(clean, x0, x0 + (x0 - x0_p) / (2 * r))  # (B, ...)

    def step(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        """One step without history: first order (DDIM with the same ``clipped_eps``)."""
        return self.solve(denoise, schedule, x, [n_from, n_to])


def _flow_derivative(denoise: Denoiser, schedule: FlowSchedule, x: Tensor, n: Positions) -> Tensor:
    return schedule.derivative(denoise(x, n))  # (B, ...) dx/dsigma of the teacher's velocity


class EulerSolver(ODESolver):
    """Euler on ``dx/dsigma = (x - D(x, sigma)) / sigma`` (EDM) or on the velocity (flow:
    ``x_to = x + (sigma_to - sigma) dx/dsigma``, exact on straight paths).

    >>> s = EDMSchedule([1.0, 2.0])
    >>> EulerSolver().step(lambda x, n: torch.zeros_like(x), s, torch.ones(1), 2, 1).item()
    0.5
    >>> from policyprune.sampling.flow import FlowSchedule
    >>> f = FlowSchedule(2)  # velocity noise - x0 = 1 everywhere: x0 = x - sigma
    >>> EulerSolver().step(lambda x, n: torch.ones_like(x), f, torch.ones(1), 2, 0).item()
    0.0
    """

    name = "euler"
    kinds = ("sigma", "flow")

    def step(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        if isinstance(schedule, FlowSchedule):
            ds = schedule.sigma(n_to, x) - schedule.sigma(n_from, x)
            return x + ds * _flow_derivative(denoise, schedule, x, n_from)  # (B, ...)
        _expect(schedule, EDMSchedule, self.name)
        s, s_to = schedule.sigma(n_from, x), schedule.sigma(n_to, x)
        d = (x - schedule.to_x0(denoise(x, n_from), x, n_from)) / s  # (B, ...) dx/dsigma
        return x + (s_to - s) * d  # (B, ...)


class HeunSolver(ODESolver):
    """Heun (EDM's 2nd-order corrector); a step into sigma = 0 is an Euler step.

    The same for flow schedules, on the velocity: the network is never evaluated at the clean
    position (flow policies are trained on ``t`` away from the data end, pi0 on ``t >= 0.001``).

    >>> s = EDMSchedule([1.0, 2.0])
    >>> HeunSolver().step(lambda x, n: torch.zeros_like(x), s, torch.ones(1), 2, 1).item()
    0.5
    """

    name = "heun"
    kinds = ("sigma", "flow")
    calls = 2

    def step(
        self, denoise: Denoiser, schedule: Schedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        if isinstance(schedule, FlowSchedule):
            return self._flow_step(denoise, schedule, x, n_from, n_to)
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

    @staticmethod
    def _flow_step(
        denoise: Denoiser, schedule: FlowSchedule, x: Tensor, n_from: Positions, n_to: Positions
    ) -> Tensor:
        s, s_to = schedule.sigma(n_from, x), schedule.sigma(n_to, x)
        d = _flow_derivative(denoise, schedule, x, n_from)  # (B, ...)
        x_euler = x + (s_to - s) * d  # (B, ...)
        if isinstance(n_to, int):
            if n_to == 0:
                return x_euler
            d2 = _flow_derivative(denoise, schedule, x_euler, n_to)
            return x + (s_to - s) * (d + d2) / 2  # (B, ...)
        # per-sample positions, as the EDM branch: the denoiser sees positions >= 1 only
        d2 = _flow_derivative(denoise, schedule, x_euler, n_to.clamp(min=1))
        x_heun = x + (s_to - s) * (d + d2) / 2  # (B, ...)
        return torch.where(s_to > 0, x_heun, x_euler)  # (B, ...)


#: The ODE solvers by name: the one list of solver names (configs and samplers read it).
SOLVERS: dict[str, type[ODESolver]] = {
    c.name: c for c in (DDIMSolver, DPMSolverPP2M, EulerSolver, HeunSolver)
}


def default_solver(schedule: Schedule) -> str:
    """``"ddim"`` for discrete schedules, ``"heun"`` for EDM sigma schedules, ``"euler"`` for
    flow schedules (the 10-step Euler sampler flow policies are trained for and sampled with).

    >>> default_solver(EDMSchedule([1.0])), default_solver(FlowSchedule(10))
    ('heun', 'euler')
    """
    if schedule.kind == "flow":
        return "euler"
    return "ddim" if schedule.kind == "discrete" else "heun"


def default_skip(schedule: Schedule) -> int:
    """``num_steps // 10`` when 10 divides ``num_steps`` (a 10-point grid), else 1.

    >>> default_skip(DiscreteSchedule.make(100)), default_skip(EDMSchedule.exponential(10))
    (10, 1)
    """
    n = schedule.num_steps
    return n // 10 if n % 10 == 0 else 1


def get_solver(name: str | None, schedule: Schedule, *, clipped_eps: bool = False) -> ODESolver:
    """The ODE solver called ``name`` for ``schedule``'s kind (``None``: the default).

    An unknown or stochastic name is a ``ValueError``; a known solver that cannot step this
    schedule's kind (``euler`` on a DDPM teacher) is a ``TypeError``.

    >>> get_solver(None, DiscreteSchedule.make(100)).name
    'ddim'
    >>> get_solver("ddpm", DiscreteSchedule.make(100))
    Traceback (most recent call last):
    ...
    ValueError: solver='ddpm': a stochastic sampler, not an ODE solver; consistency distillation \
needs a deterministic step. Expected one of ['ddim', 'dpmpp_2m'] for a discrete schedule, got 'ddpm'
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
    if name not in SOLVERS:
        raise InvalidValue(
            "solver",
            f"one of {allowed} for a {schedule.kind} schedule",
            repr(name),
        )
    solver = SOLVERS[name](clipped_eps=clipped_eps)
    solver.check(schedule)
    return solver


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
    "DPMSolverPP2M",
    "Denoiser",
    "EulerSolver",
    "HeunSolver",
    "ODESolver",
    "default_skip",
    "default_solver",
    "get_solver",
    "guided",
]
