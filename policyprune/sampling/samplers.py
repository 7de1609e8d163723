"""Samplers as ``nn.Module`` s with one interface, so export can wrap any of them.

``sampler(noise, cond, step_noise=None) -> actions``:

* ``noise``: (B, *action_shape) initial noise (scaled by the schedule: x1 for DDPM, sigma_max
  for EDM);
* ``cond``: the adapter's conditioning dict; :meth:`Adapter.prepare_condition` runs once per
  call, :meth:`Adapter.denoise_prepared` once per network evaluation;
* ``step_noise``: (nfe - 1, B, *action_shape) fresh noise for the stochastic steps
  (consistency re-noising, DDPM ancestral noise); ``None`` draws it with ``torch.randn``.
  Deterministic samplers (``needs_step_noise = False``) ignore it.

Every time value and coefficient is a python float fixed at construction and the step loop is
unrolled over a fixed list, so ``torch.export`` / ONNX (dynamo) trace one straight graph. Put the
policy in eval mode before sampling or exporting.

Classes: :class:`ConsistencySampler` (multistep consistency sampling of a distilled student),
:class:`DDIMSampler` (eta 0: deterministic; eta > 0: stochastic), :class:`DDPMSampler` (discrete
teachers), :class:`DPMSolverSampler` (DPM-Solver++(2M), either kind), :class:`EDMSampler` (EDM
teachers, Euler or Heun), :class:`FlowSampler` (flow-matching teachers, Euler or Heun on an
NFE-step grid). ``clipped_eps=True`` (DDIM, DPM-Solver++) re-derives epsilon from the
clipped x0 (diffusers' ``use_clipped_model_output=True``).

Example:
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune import get_adapter
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> s = DDIMSampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=4)
    >>> s.sample({"cond": torch.zeros(3, 2, 4)}).shape
    torch.Size([3, 8, 2])
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ..adapter import Adapter, Conditioning, check_denoiser_output
from ..errors import InvalidType, InvalidValue, check_int, check_real, is_int
from .flow import FlowSchedule
from .schedules import DiscreteSchedule, EDMSchedule, Schedule
from .solvers import (
    DDIMSolver,
    DPMSolverPP2M,
    EulerSolver,
    HeunSolver,
    ODESolver,
    default_skip,
)


def check_kinds(adapter: Adapter, schedule: Schedule) -> None:
    """Raise when the adapter's time kind and the schedule's kind differ.

    >>> from policyprune.adapters.dpt import DPTAdapter
    >>> check_kinds(DPTAdapter(), DiscreteSchedule.make(100))
    """
    if adapter.time_kind != schedule.kind:
        raise ValueError(
            f"schedule: adapter {adapter.name!r} takes time_kind={adapter.time_kind!r}, "
            f"expected a {adapter.time_kind} schedule, got {type(schedule).__name__} "
            f"(kind {schedule.kind!r})"
        )


class Sampler(nn.Module):
    """Base class: holds the policy, adapter, schedule and the fixed step list."""

    #: number of solver steps (network evaluations, except Heun: see ``network_calls``).
    nfe: int
    #: whether ``forward`` consumes ``step_noise``.
    needs_step_noise: bool = False

    def __init__(self, policy: nn.Module, adapter: Adapter, schedule: Schedule, nfe: int) -> None:
        super().__init__()
        check_kinds(adapter, schedule)
        self.policy = policy
        self.adapter = adapter
        self.schedule = schedule
        self.nfe = nfe
        # Adapters draw random example inputs to read the shape; keep the caller's RNG intact.
        with torch.random.fork_rng(devices=[]):
            self.action_shape: tuple[int, ...] = tuple(adapter.action_shape(policy))
        self._long_time = schedule.kind == "discrete"

    @property
    def network_calls(self) -> int:
        """Denoiser evaluations per call of :meth:`forward`."""
        return self.nfe

    def step_noise_shape(self, batch: int) -> tuple[int, ...]:
        """``(nfe - 1, batch, *action_shape)``; ``(0, batch, ...)`` when no step noise is used.

        For example ``(0, 2, 8, 2)`` for a deterministic DDIM sampler of a policy whose
        actions are (8, 2), at batch 2 (see :class:`DDIMSampler` for one that uses noise).
        """
        k = self.nfe - 1 if self.needs_step_noise else 0
        return (k, batch, *self.action_shape)

    def _time(self, noise: Tensor, value: float) -> Tensor:
        # A (B,) constant: an int64 DDPM timestep or a float sigma in the sample's dtype.
        if self._long_time:
            return noise.new_full((noise.shape[0],), int(value), dtype=torch.long)
        return noise.new_full((noise.shape[0],), float(value))

    def _denoise(self, x: Tensor, value: float, prepared: Conditioning) -> Tensor:
        out = self.adapter.denoise_prepared(self.policy, x, self._time(x, value), prepared)
        return check_denoiser_output(x, out, type(self).__name__ + " policy")  # (B, *A)

    def _check_noise(self, noise: Tensor, step_noise: Tensor | None) -> None:
        if tuple(noise.shape[1:]) != self.action_shape:
            raise ValueError(
                f"noise: expected shape (B, {', '.join(map(str, self.action_shape))}), "
                f"got {tuple(noise.shape)}"
            )
        if step_noise is not None and self.needs_step_noise:
            want = (self.nfe - 1, *self.action_shape)
            got = (step_noise.shape[0], *step_noise.shape[2:])
            if step_noise.ndim != len(self.action_shape) + 2 or tuple(got) != want:
                raise ValueError(
                    f"step_noise: expected shape ({self.nfe - 1}, B, "
                    f"{', '.join(map(str, self.action_shape))}), got {tuple(step_noise.shape)}"
                )

    def _step_noise(self, step_noise: Tensor | None, i: int, like: Tensor) -> Tensor:
        return torch.randn_like(like) if step_noise is None else step_noise[i]  # (B, *A)

    def forward(
        self, noise: Tensor, cond: Conditioning, step_noise: Tensor | None = None
    ) -> Tensor:
        """Actions (B, *action_shape) from initial ``noise`` (B, *action_shape)."""
        raise NotImplementedError

    @torch.no_grad()
    def sample(
        self,
        cond: Conditioning,
        generator: torch.Generator | None = None,
        batch: int | None = None,
    ) -> Tensor:
        """Draw noise (and step noise) and run :meth:`forward`; ``batch`` defaults to the
        first tensor entry of ``cond``."""
        if batch is None:
            tensors = [v for v in cond.values() if isinstance(v, Tensor)]
            if not tensors:
                raise ValueError("batch: cond has no tensor entry; pass batch=")
            batch = int(tensors[0].shape[0])
        param = next(iter(self.policy.parameters()), None)
        device = param.device if param is not None else torch.device("cpu")
        dtype = param.dtype if param is not None else torch.float32

        def randn(shape: tuple[int, ...]) -> Tensor:
            gdev = generator.device if generator is not None else device
            return torch.randn(shape, generator=generator, device=gdev, dtype=dtype).to(device)

        noise = randn((batch, *self.action_shape))
        step_noise = randn(self.step_noise_shape(batch)) if self.needs_step_noise else None
        return self(noise, cond, step_noise)

    def extra_repr(self) -> str:
        return f"nfe={self.nfe}, schedule={self.schedule!r}"

    # ---- loop form: one step applied K times (policyprune.deploy.loop exports it as a graph
    # loop, so export time and graph size do not grow with the steps) ----------------------
    @property
    def loop_init_scale(self) -> float:
        """The factor on the initial noise before the first step."""
        return float(getattr(self, "_init_scale", 1.0))

    def loop_table(self) -> Tensor:
        """``(nfe, C)`` float64 per-step constants: row ``k`` is what :meth:`loop_step` needs
        at step ``k``. Raises ``NotImplementedError`` for a sampler with no loop form."""
        raise NotImplementedError(
            f"{type(self).__name__} has no loop form (loop_table / loop_step); export it "
            "unrolled (loop=False)"
        )

    def loop_step(
        self,
        x: Tensor,
        row: Tensor,
        noise: Tensor | None,
        denoise: Callable[[Tensor, Tensor], Tensor],
    ) -> Tensor:
        """Step ``k``: ``x`` (B, *A) -> the next state; ``row`` = ``loop_table()[k]`` (C,),
        ``noise`` the step's fresh noise (zeros at the last step; ``None`` for a sampler
        without step noise), ``denoise(x, t)`` the network at model times ``t`` (B,).
        ``nfe`` steps from ``noise * loop_init_scale`` give :meth:`forward`'s output."""
        raise NotImplementedError(f"{type(self).__name__} has no loop form")

    def _loop_time(self, value: Tensor, like: Tensor) -> Tensor:
        # a (B,) model time from a table entry: int64 DDPM timesteps, else the sample's dtype
        t = value.expand(like.shape[0])
        return t.long() if self._long_time else t.to(like.dtype)


class ConsistencySampler(Sampler):
    """Multistep consistency sampling: ``x0 = f(x_t, t)``, re-noise to the next time, repeat.

    ``f = c_skip(t) x + c_out(t) F(x, t)`` with ``F`` the policy's raw output read as an x0
    prediction (see :mod:`policyprune.distill`). Times are ``nfe`` points of the training grid
    (skip ``skip``), the largest first, evenly spread. The last step returns ``x0`` itself (the
    authors' released code returned the re-noised sample instead).

    Args:
        policy: the distilled network (the EMA target or the student).
        adapter: its adapter.
        schedule: the distillation schedule.
        nfe: network evaluations, in ``[1, num_steps / skip]`` (``None`` with ``positions``).
        skip: the distillation skip interval (default as :func:`policyprune.sampling.solvers.default_skip`).
        sigma_data, time_scale: the boundary scalings' parameters (as in ``DistillConfig``).
        positions: explicit schedule positions, strictly decreasing in ``[1, num_steps]``: the
            first is where sampling starts, the others are the re-noise times (any position,
            not only the training grid's); ``None``: ``nfe`` evenly spread grid points.
        noise_scale: factor on the initial noise (1: the schedule's own scale; < 1 starts from
            a narrower noise, as some consistency samplers do).
        parameterization: ``"sample"`` (``F`` read as x0), ``"epsilon"`` (``F`` read as
            epsilon, x0 derived with the schedule's clipping) or ``"velocity"`` (flow
            schedules: ``F`` read as the flow velocity, ``f = x - sigma dx/dsigma``, the exact
            boundary without ``sigma_data`` / ``time_scale``), as ``DistillConfig``.
        eps_alpha_min: with ``"epsilon"``: lower clamp of the ``sqrt(abar)`` denominator.

    A distiller builds one on its EMA target (``distiller.sampler(nfe=4)``); built directly:

    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> s = ConsistencySampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=4)
    >>> s.positions, s.sample({"cond": torch.zeros(3, 2, 4)}).shape
    ([100, 80, 50, 30], torch.Size([3, 8, 2]))
    """

    needs_step_noise = True

    def __init__(
        self,
        policy: nn.Module,
        adapter: Adapter,
        schedule: Schedule,
        nfe: int | None,
        *,
        skip: int | None = None,
        sigma_data: float | None = None,
        time_scale: float | None = None,
        positions: Sequence[int] | None = None,
        noise_scale: float = 1.0,
        parameterization: str = "sample",
        eps_alpha_min: float | None = None,
    ) -> None:
        if positions is not None:
            positions = _check_positions(positions, schedule)
            if nfe is not None and nfe != len(positions):
                raise InvalidValue("nfe", f"None or len(positions) = {len(positions)}", repr(nfe))
            nfe = len(positions)
        elif nfe is None:
            raise InvalidValue("nfe", "an int >= 1 (or positions=)", "None")
        scale = check_real("noise_scale", noise_scale, low=0, low_open=True)
        check_real("eps_alpha_min", eps_alpha_min, low=0, low_open=True, optional=True)
        if parameterization not in ("sample", "epsilon", "velocity"):
            raise InvalidValue(
                "parameterization",
                "one of ['sample', 'epsilon', 'velocity']",
                repr(parameterization),
            )
        if parameterization == "velocity" and not isinstance(schedule, FlowSchedule):
            raise InvalidType(
                "schedule",
                "a FlowSchedule (parameterization='velocity')",
                type(schedule).__name__,
            )
        if parameterization == "epsilon" and not isinstance(schedule, DiscreteSchedule):
            raise InvalidType(
                "schedule",
                "a DiscreteSchedule (parameterization='epsilon')",
                type(schedule).__name__,
            )
        super().__init__(policy, adapter, schedule, nfe)
        self.skip = default_skip(schedule) if skip is None else skip
        sd = schedule.default_sigma_data if sigma_data is None else sigma_data
        if positions is None:
            positions = schedule.sampling_positions(nfe, self.skip)
        self.positions: list[int] = list(positions)
        self.noise_scale = float(scale)  # type: ignore[arg-type]
        self.parameterization = parameterization
        self._init_scale = schedule.init_noise_scale(self.positions[0]) * self.noise_scale
        # epsilon parameterization: x0 = clip(x / a_eps + b_eps * F) per step (python floats)
        self._eps_coeffs: list[tuple[float, float]] = []
        if parameterization == "epsilon":
            for n in self.positions:
                a, b = schedule.noise_values(n)
                a = a if eps_alpha_min is None else max(a, eps_alpha_min)
                self._eps_coeffs.append((1.0 / a, -b / a))
        # (t, c_skip, c_out, a_next, b_next) per step, python floats.
        self._steps: list[tuple[Any, float, float, float, float]] = []
        for i, n in enumerate(self.positions):
            if parameterization == "velocity":
                c_skip, c_out = schedule.x0_coeffs(n)  # type: ignore[attr-defined]
            else:
                c_skip, c_out = schedule.boundary_values(n, sd, time_scale)
            nxt = self.positions[i + 1] if i + 1 < nfe else 0
            a, b = schedule.noise_values(nxt)
            self._steps.append((schedule.t_value(n), c_skip, c_out, a, b))

    def forward(
        self, noise: Tensor, cond: Conditioning, step_noise: Tensor | None = None
    ) -> Tensor:
        self._check_noise(noise, step_noise)
        prepared = self.adapter.prepare_condition(self.policy, cond)
        x = noise * self._init_scale  # (B, *A)
        last = len(self._steps) - 1
        for i, (t, c_skip, c_out, a, b) in enumerate(self._steps):
            raw = self._denoise(x, t, prepared)  # (B, *A)
            if self._eps_coeffs:
                ca, cb = self._eps_coeffs[i]
                raw = self.schedule.clip(ca * x + cb * raw)  # type: ignore[attr-defined]
            x0 = c_skip * x + c_out * raw  # (B, *A)
            if i == last:
                return x0  # the clean estimate, not a re-noised sample
            x = a * x0 + b * self._step_noise(step_noise, i, x0)  # (B, *A) at the next time
        raise AssertionError("unreachable")

    def loop_table(self) -> Tensor:
        """Rows ``(t, c_skip, c_out, a_next, b_next, eps_a, eps_b)``; the last step's
        ``(a_next, b_next) = (1, 0)`` returns x0 itself."""
        rows = []
        for i, (t, c_skip, c_out, a, b) in enumerate(self._steps):
            ea, eb = self._eps_coeffs[i] if self._eps_coeffs else (0.0, 1.0)
            rows.append([float(t), c_skip, c_out, a, b, ea, eb])
        rows[-1][3:5] = [1.0, 0.0]
        return torch.tensor(rows, dtype=torch.float64)

    def loop_step(
        self,
        x: Tensor,
        row: Tensor,
        noise: Tensor | None,
        denoise: Callable[[Tensor, Tensor], Tensor],
    ) -> Tensor:
        raw = denoise(x, self._loop_time(row[0], x))  # (B, *A)
        if self._eps_coeffs:
            raw = self.schedule.clip(row[5] * x + row[6] * raw)  # type: ignore[attr-defined]
        x0 = row[1] * x + row[2] * raw  # (B, *A)
        return x0 * row[3] + row[4] * (noise if noise is not None else torch.zeros_like(x0))


def _check_positions(positions: Sequence[int], schedule: Schedule) -> list[int]:
    """``positions`` as a list of ints, strictly decreasing, in ``[1, num_steps]``."""
    if isinstance(positions, (str, bytes)) or not isinstance(positions, Sequence):
        raise InvalidType("positions", "a sequence of ints", type(positions).__name__)
    out = list(positions)
    m = schedule.num_steps
    ok = bool(out) and all(is_int(n) and 1 <= n <= m for n in out)
    if not ok or any(b >= a for a, b in zip(out, out[1:])):
        raise InvalidValue(
            "positions",
            f"a non-empty, strictly decreasing list of ints in [1, {m}] "
            f"({schedule.steps_name}={m})",
            repr(out),
        )
    return [int(n) for n in out]


def _euler_or_heun(solver: str) -> type[ODESolver]:
    """The EDM / flow samplers' solver class by name (``InvalidValue`` otherwise)."""
    solvers: dict[str, type[ODESolver]] = {"euler": EulerSolver, "heun": HeunSolver}
    if solver not in solvers:
        raise InvalidValue("solver", f"one of {sorted(solvers)}", repr(solver))
    return solvers[solver]


class _ODESampler(Sampler):
    """Shared loop of the deterministic teacher samplers."""

    solver: ODESolver

    def __init__(
        self,
        policy: nn.Module,
        adapter: Adapter,
        schedule: Schedule,
        nfe: int,
        positions: Sequence[int] | None = None,
    ) -> None:
        if positions is not None:
            # explicit positions (a trajectory-distilled student's own): they set the step count
            positions = _check_positions(positions, schedule)
            if nfe != len(positions):
                raise InvalidValue(
                    "nfe", f"len(positions) = {len(positions)} when positions are given", nfe
                )
        super().__init__(policy, adapter, schedule, nfe)
        self.positions = positions or schedule.sampling_positions(nfe, 1)
        self._path = [*self.positions, 0]
        self._init_scale = schedule.init_noise_scale(self.positions[0])

    def forward(
        self, noise: Tensor, cond: Conditioning, step_noise: Tensor | None = None
    ) -> Tensor:
        self._check_noise(noise, step_noise)
        prepared = self.adapter.prepare_condition(self.policy, cond)
        schedule = self.schedule

        def denoise(x: Tensor, n: int) -> Tensor:
            return self._denoise(x, schedule.t_value(n), prepared)  # (B, *A)

        x = noise * self._init_scale  # (B, *A)
        return self.solver.solve(denoise, schedule, x, self._path)  # (B, *A)

    @property
    def network_calls(self) -> int:
        """``nfe`` steps of ``solver.calls`` each, but the last (Heun's is an Euler step)."""
        return self.nfe * self.solver.calls - (self.solver.calls - 1)

    def loop_table(self) -> Tensor:
        """Rows ``(n_from, n_to)``: the solver's step between two path positions. Multistep
        solvers (DPM-Solver++(2M) carries the previous x0) have no loop form."""
        kind = type(self.solver)
        if kind.solve is not ODESolver.solve or kind.solve_states is not ODESolver.solve_states:
            return super().loop_table()
        return torch.tensor(list(zip(self._path[:-1], self._path[1:])), dtype=torch.float64)

    def loop_step(
        self,
        x: Tensor,
        row: Tensor,
        noise: Tensor | None,
        denoise: Callable[[Tensor, Tensor], Tensor],
    ) -> Tensor:
        schedule, b = self.schedule, x.shape[0]

        def at(x: Tensor, n: Tensor) -> Tensor:
            t = schedule.t_model(n, device=x.device, dtype=x.dtype)
            return denoise(x, t if t.dtype == torch.long else t.to(x.dtype))

        n_from, n_to = row[0].long().expand(b), row[1].long().expand(b)
        return self.solver.step(at, schedule, x, n_from, n_to)  # (B, *A)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", solver={self.solver!r}"


class DDIMSampler(_ODESampler):
    """DDIM over ``nfe`` evenly spread timesteps, the last into x0.

    ``eta = 0`` (default) is the deterministic ODE sampler. ``eta > 0`` adds fresh noise of std
    ``eta * sqrt((1 - abar_prev) / (1 - abar_t)) * sqrt(1 - abar_t / abar_prev)`` at each step
    but the last and shrinks the epsilon term to keep the marginal variance (Song et al.,
    DDIM eq. 12); ``eta = 1`` has DDPM's posterior variance (with ``clipped_eps=True`` it *is*
    :class:`DDPMSampler` on the same grid). Stochastic DDIM takes ``step_noise`` like DDPM.

    ``clipped_eps=True`` re-derives epsilon from the clipped x0 (see the module docstring).
    ``positions``: explicit grid positions, largest first, instead of the even spread (``nfe``
    must equal their count): a trajectory-distilled student's own.

    With ``nfe = num_train_timesteps`` it visits every timestep; the ``trailing`` spacing
    (timesteps 99, 74, 49, 24 for ``nfe = 4`` of 100) starts at the noisiest one.

    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> s = DDIMSampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=10, eta=0.5)
    >>> s.step_noise_shape(3)  # eta > 0: fresh noise for the 9 steps before the last
    (9, 3, 8, 2)
    """

    def __init__(
        self,
        policy: nn.Module,
        adapter: Adapter,
        schedule: Schedule,
        nfe: int,
        *,
        eta: float = 0.0,
        clipped_eps: bool = False,
        positions: Sequence[int] | None = None,
    ) -> None:
        if not isinstance(schedule, DiscreteSchedule):
            raise TypeError(f"schedule: expected a DiscreteSchedule, got {type(schedule).__name__}")
        eta = float(check_real("eta", eta, low=0))  # type: ignore[arg-type]
        super().__init__(policy, adapter, schedule, nfe, positions)
        self.eta = eta
        self.solver = DDIMSolver(clipped_eps=clipped_eps)
        self.clipped_eps = clipped_eps
        self.needs_step_noise = self.eta > 0
        # eta > 0: (t, a_prev, c_eps, std) per step, python floats
        self._steps: list[tuple[int, float, float, float]] = []
        for n, nxt in zip(self._path[:-1], self._path[1:]):
            ab_t, ab_prev = schedule.alpha_bar(n), schedule.alpha_bar(nxt)
            var = (1.0 - ab_prev) / (1.0 - ab_t) * (1.0 - ab_t / ab_prev)
            std = self.eta * math.sqrt(max(var, 0.0))
            c_eps = math.sqrt(max(1.0 - ab_prev - std * std, 0.0))
            self._steps.append((schedule.t_value(n), math.sqrt(ab_prev), c_eps, std))

    def forward(
        self, noise: Tensor, cond: Conditioning, step_noise: Tensor | None = None
    ) -> Tensor:
        if not self.needs_step_noise:
            return super().forward(noise, cond, step_noise)  # the ODE path, unchanged
        self._check_noise(noise, step_noise)
        prepared = self.adapter.prepare_condition(self.policy, cond)
        schedule = self.schedule
        assert isinstance(schedule, DiscreteSchedule)
        x = noise * self._init_scale  # (B, *A)
        last = len(self._steps) - 1
        for i, (t, a_prev, c_eps, std) in enumerate(self._steps):
            n = self.positions[i]
            x0, eps = schedule.predict(
                self._denoise(x, t, prepared), x, n, clipped_eps=self.clipped_eps
            )  # (B, *A) each
            x = a_prev * x0 + c_eps * eps  # (B, *A)
            if i < last:
                x = x + std * self._step_noise(step_noise, i, x)  # (B, *A)
        return x

    def loop_table(self) -> Tensor:
        """ODE rows ``(n_from, n_to)``; with ``eta > 0`` rows ``(t, n, a_prev, c_eps, std)``
        (the last step's std is unused: its noise is zeros)."""
        if not self.needs_step_noise:
            return super().loop_table()
        rows = [
            [float(t), float(n), a, c, sd] for (t, a, c, sd), n in zip(self._steps, self.positions)
        ]
        return torch.tensor(rows, dtype=torch.float64)

    def loop_step(
        self,
        x: Tensor,
        row: Tensor,
        noise: Tensor | None,
        denoise: Callable[[Tensor, Tensor], Tensor],
    ) -> Tensor:
        if not self.needs_step_noise:
            return super().loop_step(x, row, noise, denoise)
        assert isinstance(self.schedule, DiscreteSchedule) and noise is not None
        n = row[1].long().expand(x.shape[0])
        x0, eps = self.schedule.predict(
            denoise(x, self._loop_time(row[0], x)), x, n, clipped_eps=self.clipped_eps
        )  # (B, *A) each
        return row[2] * x0 + row[3] * eps + row[4] * noise  # (B, *A)

    def extra_repr(self) -> str:
        return super().extra_repr() + (f", eta={self.eta}" if self.eta else "")


class DPMSolverSampler(_ODESampler):
    """Deterministic DPM-Solver++(2M) over ``nfe`` evenly spread positions, the last into x0
    (first order there, as diffusers' ``lower_order_final``), for DDPM and EDM teachers.

    Its first step is DDIM's; every later step reuses the previous x0 estimate (2nd order, one
    network call per step). ``clipped_eps`` as :class:`DDIMSampler` (DDPM teachers only).

    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> s = DPMSolverSampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=10)
    >>> s.network_calls, s.sample({"cond": torch.zeros(3, 2, 4)}).shape
    (10, torch.Size([3, 8, 2]))
    """

    def __init__(
        self,
        policy: nn.Module,
        adapter: Adapter,
        schedule: Schedule,
        nfe: int,
        *,
        clipped_eps: bool = False,
    ) -> None:
        if not isinstance(schedule, Schedule):
            raise InvalidType("schedule", "a Schedule", type(schedule).__name__)
        solver = DPMSolverPP2M(clipped_eps=clipped_eps)
        solver.check(schedule)
        super().__init__(policy, adapter, schedule, nfe)
        self.solver = solver


class EDMSampler(_ODESampler):
    """EDM's deterministic sampler on the schedule's sigma grid, then a last step into sigma 0.

    ``solver="heun"`` makes 2 network calls per step except the last (``network_calls``).

    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT
    >>> from policyprune.adapters.mode.presets import SMALL
    >>> from policyprune.sampling.schedules import EDMSchedule
    >>> m = GCDenoiser(MoDeDiT(**SMALL), sigma_data=0.5).eval()  # an EDM (sigma) denoiser
    >>> [EDMSampler(m, get_adapter(m), EDMSchedule.exponential(10), nfe=10, solver=name)
    ...  .network_calls for name in ("euler", "heun")]
    [10, 19]
    """

    def __init__(
        self,
        policy: nn.Module,
        adapter: Adapter,
        schedule: Schedule,
        nfe: int,
        solver: str = "euler",
    ) -> None:
        if not isinstance(schedule, EDMSchedule):
            raise TypeError(f"schedule: expected an EDMSchedule, got {type(schedule).__name__}")
        cls = _euler_or_heun(solver)
        super().__init__(policy, adapter, schedule, nfe)
        self.solver = cls()


class FlowSampler(_ODESampler):
    """A flow-matching teacher's ODE sampler: ``nfe`` Euler (or Heun) steps from pure noise.

    The steps are the ``nfe``-step grid of ``schedule``'s family
    (:meth:`~policyprune.sampling.flow.FlowSchedule.with_steps`: same time convention, time
    scale and shift), so any NFE works; with ``nfe = schedule.num_steps`` it is the
    schedule's own grid. ``solver="heun"`` makes 2 network calls per step except the last,
    which is an Euler step into the clean position (the network is not evaluated there).

    >>> from policyprune.adapter import Adapter
    >>> from policyprune.sampling.flow import FlowSchedule
    >>> class Flow(Adapter):  # a stand-in whose velocity is noise - x0 for x0 = 0
    ...     name, time_kind = "flow-demo", "flow"
    ...     def denoise(self, policy, x, t, cond): return x / t[:, None]
    ...     def action_shape(self, policy): return (2,)
    >>> s = FlowSampler(torch.nn.Identity(), Flow(), FlowSchedule(10), nfe=3)
    >>> s.schedule.num_steps, s.network_calls, s(torch.ones(4, 2), {}).abs().max().item()
    (3, 3, 0.0)
    """

    def __init__(
        self,
        policy: nn.Module,
        adapter: Adapter,
        schedule: Schedule,
        nfe: int,
        solver: str = "euler",
    ) -> None:
        if not isinstance(schedule, FlowSchedule):
            raise InvalidType("schedule", "a FlowSchedule", type(schedule).__name__)
        cls = _euler_or_heun(solver)
        nfe = int(check_int("nfe", nfe, low=1))  # type: ignore[arg-type]
        super().__init__(policy, adapter, schedule.with_steps(nfe), nfe)
        self.solver = cls()


class DDPMSampler(Sampler):
    """Ancestral DDPM sampling (diffusers' ``DDPMScheduler``, ``fixed_small`` variance) over
    ``nfe`` evenly spread timesteps; uses ``step_noise`` for the ``nfe - 1`` noisy steps.

    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> s = DDPMSampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=100)
    >>> s.step_noise_shape(1)  # fresh noise for every step but the last
    (99, 1, 8, 2)
    """

    needs_step_noise = True

    def __init__(self, policy: nn.Module, adapter: Adapter, schedule: Schedule, nfe: int) -> None:
        if not isinstance(schedule, DiscreteSchedule):
            raise TypeError(f"schedule: expected a DiscreteSchedule, got {type(schedule).__name__}")
        super().__init__(policy, adapter, schedule, nfe)
        self.positions = schedule.sampling_positions(nfe, 1)
        # (t, x0 coeffs, mean coeffs, std) per step, python floats.
        self._steps: list[tuple[int, tuple[float, float], float, float, float]] = []
        for i, n in enumerate(self.positions):
            nxt = self.positions[i + 1] if i + 1 < nfe else 0
            ab_t, ab_prev = schedule.alpha_bar(n), schedule.alpha_bar(nxt)
            alpha_t = ab_t / ab_prev
            beta_t = 1.0 - alpha_t
            c_x0 = ab_prev**0.5 * beta_t / (1.0 - ab_t)
            c_xt = alpha_t**0.5 * (1.0 - ab_prev) / (1.0 - ab_t)
            var = max((1.0 - ab_prev) / (1.0 - ab_t) * beta_t, 1e-20) if nxt > 0 else 0.0
            self._steps.append((schedule.t_value(n), schedule.x0_coeffs(n), c_x0, c_xt, var**0.5))

    def forward(
        self, noise: Tensor, cond: Conditioning, step_noise: Tensor | None = None
    ) -> Tensor:
        self._check_noise(noise, step_noise)
        prepared = self.adapter.prepare_condition(self.policy, cond)
        schedule = self.schedule
        assert isinstance(schedule, DiscreteSchedule)
        x = noise  # (B, *A)
        last = len(self._steps) - 1
        for i, (t, (a, b), c_x0, c_xt, std) in enumerate(self._steps):
            x0 = schedule.clip(a * x + b * self._denoise(x, t, prepared))  # (B, *A)
            x = c_x0 * x0 + c_xt * x  # (B, *A) posterior mean
            if i < last:
                x = x + std * self._step_noise(step_noise, i, x)  # (B, *A)
        return x

    def loop_table(self) -> Tensor:
        """Rows ``(t, a, b, c_x0, c_xt, std)`` (the last std is 0)."""
        rows = [[float(t), a, b, c0, ct, sd] for t, (a, b), c0, ct, sd in self._steps]
        return torch.tensor(rows, dtype=torch.float64)

    def loop_step(
        self,
        x: Tensor,
        row: Tensor,
        noise: Tensor | None,
        denoise: Callable[[Tensor, Tensor], Tensor],
    ) -> Tensor:
        assert isinstance(self.schedule, DiscreteSchedule) and noise is not None
        raw = denoise(x, self._loop_time(row[0], x))  # (B, *A)
        x0 = self.schedule.clip(row[1] * x + row[2] * raw)  # (B, *A)
        return row[3] * x0 + row[4] * x + row[5] * noise  # (B, *A)


__all__ = [
    "ConsistencySampler",
    "DDIMSampler",
    "DDPMSampler",
    "DPMSolverSampler",
    "EDMSampler",
    "FlowSampler",
    "Sampler",
    "check_kinds",
]
