"""Consistency distillation of a (pruned) student from a diffusion teacher (LightDP Sec. 4.4).

Per training example (the user keeps the loop: ``loss.backward(); opt.step();
distiller.update_target()``):

1. draw a solver-grid interval ``n -> n + k`` uniformly and noise the action to ``x_{n+k}``;
2. ``x̂_n``: one deterministic teacher ODE step from ``n + k`` to ``n`` (DDIM for DDPM teachers,
   Heun/Euler for EDM teachers; teacher in eval mode, no grad; optional classifier-free guidance);
3. target ``f_target(x̂_n, n)`` with the EMA target network (eval mode, no grad); at ``n = 0``
   (the clean action) the boundary makes it ``x̂_0`` itself;
4. loss ``d(f_student(x_{n+k}, n + k), target)``, L2 or pseudo-Huber.

Optional x0 warm-up (``warmup_steps=W``): the first ``W`` optimizer steps train ``f`` to denoise
instead, ``||f_student(x_n, n) - x0||^2`` at noisy grid positions ``n``, and the EMA target copies
the student (decay 0); consistency distillation then starts from ``f ~ E[x0 | x_n]``. This is
for the usual case of a student initialised from an **epsilon** teacher, whose raw output is not
yet an x0 prediction (see ``F`` below): without it, the early targets are that mismatched
output and the boundary's information has to climb the grid one interval at a time.

The consistency function is ``f(x, n) = c_skip(n) x + c_out(n) F(x, t_model(n))`` with LCM's
boundary scalings ``c_skip = sd^2 / (tau^2 + sd^2)``, ``c_out = tau / sqrt(tau^2 + sd^2)`` at the
scaled time ``tau = time_scale * u(n)`` (``c_skip = 1``, ``c_out = 0`` exactly at ``n = 0``):

* ``F`` is the student's raw output, read as an **x0 prediction** (the paper distils the x0
  prediction). A DP-T student initialised from an epsilon teacher therefore relearns its output
  head (``warmup_steps`` does that first); in exchange no ``1 / sqrt(alpha_bar)`` amplification
  is applied at the noisiest timestep (``alpha_bar ~ 2e-7`` for DP-T's cosine schedule). ``F``
  gets the same time input as the teacher (the DDPM timestep / the EDM sigma).
* discrete schedules: ``u(n) = n``, the number of DDPM steps from clean data (timestep + 1), and
  ``time_scale = 10`` as LCM; EDM: ``u(n) = sigma_n``, ``time_scale = 10`` too, so that ``c_out``
  is ~1 above sigma ~0.3 and an x0-predicting EDM wrapper starts close to ``f``; flow schedules:
  ``u(n) = sigma_n`` in [0, 1].
* flow-matching teachers with ``parameterization="velocity"``: ``F`` is read as the flow
  velocity and ``f = x - sigma_n dx/dsigma`` (``c_skip = 1``, ``c_out = -sigma_n`` up to the
  convention's sign), the flow's exact x0, so a student copied from the teacher starts as its
  one-step Euler sampler (``docs/method.md``, "Flow-matching teachers").

EMA target: a deep copy of the (unwrapped) student made at construction, ``requires_grad=False``,
eval mode. ``update_target()`` does ``target = mu * target + (1 - mu) * student`` with
``mu = ema_start + (ema_end - ema_start) * p`` (``ema_schedule="linear"``, default) or
``ema_end - (ema_end - ema_start) * (1 + cos(pi p)) / 2`` (``"cosine"``), where ``p`` is
:attr:`ConsistencyDistiller.progress` (set it, or give ``total_steps`` to count it; warm-up steps
do not count). Paper: 0.95 -> 0.999.

Randomness (grid indices and noise) comes from a generator re-seeded on every ``loss`` call from
``(seed, rank, call count)``: resuming from :meth:`~ConsistencyDistiller.save` is bit-identical
(student dropout uses the global RNG, as usual) and DDP ranks draw different noise.

Example:
    >>> import torch, copy
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> teacher = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> student = copy.deepcopy(teacher)
    >>> d = ConsistencyDistiller(teacher, student, DiscreteSchedule.make(100))
    >>> loss = d.loss({"action": torch.randn(4, 8, 2), "cond": {"cond": torch.randn(4, 2, 4)}})
    >>> loss.backward(); d.update_target()
    0.95
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from ..adapter import Adapter, Conditioning, check_denoiser_output, get_adapter
from ..checkpoint import load_state, read_extra, save_state
from ..errors import InvalidType, InvalidValue, check_int
from ..errors import is_real as _is_real
from ..sampling import ConsistencySampler, check_kinds
from ..sampling.schedules import Schedule
from ..sampling.solvers import get_solver
from ..train import UNSET, fit, resume_path
from .common import SeededGenerators, check_uncond, eval_mode, teacher_denoiser, unwrap
from .config import DistillConfig

FORMAT = "policyprune.distill/1"


class _ForwardThrough:
    """Looks like the wrapped module to an adapter, but calling it runs the wrapper.

    Adapters read attributes of the policy (``policy.cond_obs_emb``) that a DDP wrapper hides;
    the forward itself must go through the wrapper so DDP syncs gradients.
    """

    def __init__(self, wrapper: nn.Module) -> None:
        self._wrapper = wrapper
        self._module = unwrap(wrapper)
        self.called = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        self.called = True
        return self._wrapper(*args, **kwargs)


#: ConsistencyDistiller's odd multipliers of :func:`~policyprune.distill.common.mix_seed`
SEED_MULTIPLIERS = (0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB)


def noise_levels(schedule: Schedule, positions: list[int]) -> list[float]:
    """The EDM-equivalent noise level ``sigma = b / a`` of ``x = a x0 + b eps`` at each
    position (DDPM: ``sqrt((1 - abar) / abar)``; EDM: sigma itself; 0 at the clean position;
    ``inf`` where ``a = 0``, a flow schedule's pure-noise end).

    >>> from policyprune.sampling.schedules import EDMSchedule
    >>> noise_levels(EDMSchedule([0.5, 2.0]), [0, 1, 2])
    [0.0, 0.5, 2.0]
    """
    out = []
    for n in positions:
        a, b = schedule.noise_values(n)
        out.append(b / a if a > 0 else math.inf)
    return out


def interval_distribution(
    schedule: Schedule, grid: list[int], config: DistillConfig
) -> tuple[Tensor, Tensor]:
    """``(probs, weights)`` (J,) float64 of the ``J = len(grid) - 1`` grid intervals.

    ``probs``: uniform, or (``interval_sampling="lognormal"``) the mass a lognormal
    ``log sigma ~ N(mean, std^2)`` puts on ``[sigma_j, sigma_{j+1}]`` (renormalised over the
    grid). ``weights``: 1, or (``loss_weighting="inverse_dt"``) ``1 / (sigma_{j+1} - sigma_j)``
    scaled so that ``sum(probs * weights) = 1`` (the loss keeps its scale).

    >>> from policyprune.sampling.schedules import EDMSchedule
    >>> p, w = interval_distribution(EDMSchedule([0.5, 2.0]), [0, 1, 2],
    ...     DistillConfig(loss_weighting="inverse_dt"))
    >>> p.tolist(), w.tolist()
    ([0.5, 0.5], [1.5, 0.5])
    """
    sig = torch.tensor(noise_levels(schedule, grid), dtype=torch.float64)  # (J + 1,)
    j = len(grid) - 1
    if config.interval_sampling == "uniform":
        probs = torch.full((j,), 1.0 / j, dtype=torch.float64)
    else:
        normal = torch.distributions.Normal(
            torch.tensor(config.lognormal_mean, dtype=torch.float64),
            torch.tensor(config.lognormal_std, dtype=torch.float64),
        )
        logs = torch.where(sig > 0, sig.clamp(min=1e-300).log(), torch.full_like(sig, -math.inf))
        cdf = normal.cdf(logs)  # (J + 1,), 0 at the clean position
        mass = (cdf[1:] - cdf[:-1]).clamp(min=0)
        if not float(mass.sum()) > 0:
            raise ValueError(
                f"interval_sampling='lognormal': the lognormal (mean {config.lognormal_mean}, "
                f"std {config.lognormal_std}) puts no mass on the grid's noise levels "
                f"[{float(sig[1]):.3g}, {float(sig[-1]):.3g}]"
            )
        probs = mass / mass.sum()
    if config.loss_weighting == "uniform":
        weights = torch.ones(j, dtype=torch.float64)
    else:
        weights = 1.0 / (sig[1:] - sig[:-1])
        weights = weights / (probs * weights).sum()
    return probs, weights


def _to(value: Any, device: torch.device) -> Any:
    if isinstance(value, Tensor):
        return value.to(device)
    if isinstance(value, Mapping):
        return {k: _to(v, device) for k, v in value.items()}
    return value


def check_same_io(adapter: Adapter, teacher: nn.Module, student: nn.Module) -> None:
    """Refuse a student whose action shape (action dim, horizon) differs from the teacher's, or
    that cannot take the teacher's inputs: the adapter's action shapes, then one student
    forward on the teacher's example inputs (batch 1, eval mode, no grad, global RNG restored;
    the teacher is not called), instead of an error from inside the model at the first loss.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> make = lambda out: TransformerForDiffusion(2, out, horizon=8, n_obs_steps=2,
    ...     cond_dim=4, n_layer=2, n_head=2, n_emb=16, causal_attn=True)
    >>> check_same_io(get_adapter(make(2)), make(2), make(3))
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: student: expected the teacher's output shape (1, 8, 2), got (1, 8, 3); teacher and student must share action dim and horizon
    """
    hint = "teacher and student must share action dim and horizon"
    cuda = sorted({p.device.index or 0 for p in student.parameters() if p.device.type == "cuda"})
    device = next((p.device for p in student.parameters()), torch.device("cpu"))
    with torch.random.fork_rng(devices=cuda), torch.no_grad():
        try:
            inputs = adapter.example_inputs(teacher, 1)
            shapes = adapter.action_shape(teacher), adapter.action_shape(student)
        except (NotImplementedError, InvalidValue):
            return  # an adapter that cannot build example inputs: shapes meet at the first loss
        if tuple(shapes[0]) != tuple(shapes[1]):  # the student's sampler would draw these
            raise InvalidValue(
                "student",
                f"the teacher's action shape {tuple(shapes[0])}",
                str(tuple(shapes[1])),
                hint,
            )
        with eval_mode(student):
            try:
                out = adapter.denoise(
                    student,
                    _to(inputs.sample, device),
                    _to(inputs.t, device),
                    _to(inputs.cond, device),
                )
            except (RuntimeError, ValueError, TypeError, IndexError) as err:
                first = (str(err).strip().splitlines() or [type(err).__name__])[0]
                raise InvalidValue(
                    "student",
                    f"a network taking the teacher's inputs (sample {tuple(inputs.sample.shape)})",
                    f"{type(err).__name__}: {first}",
                    hint,
                ) from None
    # a denoiser returns one value per sample entry: the teacher's output has the sample's shape
    if tuple(out.shape) != tuple(inputs.sample.shape):
        raise InvalidValue(
            "student",
            f"the teacher's output shape {tuple(inputs.sample.shape)}",
            str(tuple(out.shape)),
            hint,
        )


class ConsistencyDistiller:
    """Consistency distillation of ``student`` from ``teacher`` (see the module docstring).

    Args:
        teacher: the frozen diffusion policy (put in eval mode during each teacher call).
        student: the network to train (initialised from the teacher, possibly pruned), plain or
            wrapped in ``DistributedDataParallel`` (its forward then runs through the wrapper;
            the adapter must call ``policy(...)``, checked; DP-T's unused upstream
            ``_dummy_variable`` needs ``find_unused_parameters=True``).
        schedule: the teacher's :class:`~policyprune.sampling.schedules.Schedule`.
        adapter: the family adapter; ``None``: looked up from the teacher.
        config: :class:`DistillConfig`.
        uncond: with ``guidance_scale``: ``uncond(cond) -> cond`` building the unconditional
            conditioning of the teacher.

    Batches are ``{"action": x0 (B, *action_shape), "cond": {...}}``. Build the distiller after
    the student is on its device and pruned: the EMA target copies it here.

    Example (the user's loop; see also :func:`distill`):
        >>> from policyprune.adapters.dpt import TransformerForDiffusion
        >>> from policyprune.sampling.schedules import DiscreteSchedule
        >>> teacher = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4,
        ...     n_layer=2, n_head=2, n_emb=16, causal_attn=True)
        >>> d = ConsistencyDistiller(teacher, copy.deepcopy(teacher), DiscreteSchedule.make(100))
        >>> opt = torch.optim.Adam(d.student.parameters(), lr=1e-4)
        >>> loader = [{"action": torch.zeros(4, 8, 2), "cond": {"cond": torch.zeros(4, 2, 4)}}]
        >>> for batch in loader:
        ...     opt.zero_grad(); d.loss(batch).backward(); opt.step(); mu = d.update_target()
        >>> mu, d.sampler(nfe=4).sample({"cond": torch.zeros(1, 2, 4)}).shape  # EMA decay used
        (0.95, torch.Size([1, 8, 2]))

        ``d.save("distill.safetensors", opt)`` checkpoints it (see :meth:`save`).
    """

    def __init__(
        self,
        teacher: nn.Module,
        student: nn.Module,
        schedule: Schedule,
        adapter: Adapter | None = None,
        config: DistillConfig | None = None,
        *,
        uncond: Callable[[Conditioning], Conditioning] | None = None,
    ) -> None:
        if isinstance(adapter, DistillConfig):  # the 4th positional slot is the adapter
            raise InvalidType(
                "adapter", "an Adapter or None", "a DistillConfig", "pass it as config=..."
            )
        if adapter is not None and not isinstance(adapter, Adapter):
            raise InvalidType("adapter", "an Adapter or None", type(adapter).__name__)
        config = DistillConfig() if config is None else config
        if not isinstance(config, DistillConfig):
            raise TypeError(f"config: expected a DistillConfig, got {type(config).__name__}")
        if not isinstance(schedule, Schedule):
            raise TypeError(f"schedule: expected a Schedule, got {type(schedule).__name__}")
        if unwrap(student) is teacher:
            raise ValueError(
                "student: expected a separate copy of the teacher (copy.deepcopy(teacher)), "
                "got the teacher itself"
            )
        self.adapter = get_adapter(teacher) if adapter is None else adapter
        check_kinds(self.adapter, schedule)
        check_same_io(self.adapter, teacher, unwrap(student))
        check_uncond(config.guidance_scale, uncond)
        self.user_config = config
        self.config = config.resolve(schedule)
        self.teacher = teacher
        self.student = student
        self.schedule = schedule
        self.uncond = uncond
        self.solver = get_solver(self.config.solver, schedule, clipped_eps=self.config.clipped_eps)
        self.grid = schedule.grid(self.config.skip)
        # (J,) probability and loss weight of each grid interval grid[j] -> grid[j + 1]
        self.interval_probs, self.interval_weights = interval_distribution(
            schedule, self.grid, self.config
        )
        self.target = copy.deepcopy(unwrap(student))
        self.target.requires_grad_(False)
        self.target.eval()
        self.step = 0  # update_target() calls
        self.draws = 0  # loss() calls
        self._progress: float | None = None
        self._seeds = SeededGenerators(SEED_MULTIPLIERS)

    # ---- properties --------------------------------------------------------------------------
    @property
    def skip(self) -> int:
        """The resolved skip interval ``k``."""
        return int(self.config.skip)  # type: ignore[arg-type]

    @property
    def student_module(self) -> nn.Module:
        """The student without its DDP wrapper."""
        return unwrap(self.student)

    @property
    def in_warmup(self) -> bool:
        """Whether the next :meth:`loss` is an x0 warm-up loss (``step < warmup_steps``)."""
        return self.step < self.config.warmup_steps

    @property
    def progress(self) -> float:
        """Distillation progress in [0, 1]: the value set, else the distillation steps done over
        those planned (``total_steps`` minus the warm-up), else 0."""
        if self._progress is not None:
            return self._progress
        if self.config.total_steps:
            w = self.config.warmup_steps
            return min(max(self.step - w, 0) / (self.config.total_steps - w), 1.0)
        return 0.0

    @progress.setter
    def progress(self, value: float | None) -> None:
        if value is not None and not (_is_real(value) and 0 <= value <= 1):
            raise ValueError(f"progress: expected None or a float in [0, 1], got {value!r}")
        self._progress = None if value is None else float(value)

    @property
    def ema_decay(self) -> float:
        """The EMA decay the next :meth:`update_target` uses (0 during the warm-up: a copy)."""
        return 0.0 if self.in_warmup else self.config.ema_decay(self.progress)

    # ---- the consistency function ------------------------------------------------------------
    def _time(self, n: Tensor, like: Tensor) -> Tensor:
        return self.schedule.t_model(n, device=like.device, dtype=like.dtype)  # (B,)

    def consistency(
        self, net: nn.Module, x: Tensor, n: Tensor, cond: Conditioning, who: str = "student"
    ) -> Tensor:
        """``f(x, n) = c_skip x + c_out F(x, t_model(n))`` for (B,) positions ``n``: (B, ...).

        ``net`` may be DDP-wrapped: attributes are read from the inner module, the forward
        runs through the wrapper.
        """
        inner = unwrap(net)
        call: Any = _ForwardThrough(net) if inner is not net else net
        prepared = self.adapter.prepare_condition(inner, cond)
        raw = self.adapter.denoise_prepared(call, x, self._time(n, x), prepared)  # (B, ...)
        if isinstance(call, _ForwardThrough) and not call.called:
            raise RuntimeError(
                f"adapter {self.adapter.name!r}: denoise_prepared did not call the policy "
                "itself, so a DDP-wrapped student would not sync gradients; call `policy(...)` "
                "in the adapter"
            )
        check_denoiser_output(x, raw, who)
        if self.config.parameterization == "epsilon":
            raw = self.eps_to_x0(raw, x, n)  # (B, ...)
        elif self.config.parameterization == "velocity":
            # the flow's exact x0 from (x, v): c_skip = 1, c_out = -sigma (dx/dsigma = F);
            # at the clean position f = x whatever F is there (a network singular at t = 0)
            n = n.to(x.device)
            clean = (n == 0).reshape((-1,) + (1,) * (x.ndim - 1))
            return torch.where(clean, x, self.schedule.to_x0(raw, x, n))  # (B, ...)
        sigma_data = float(self.config.sigma_data)  # type: ignore[arg-type]
        c_skip, c_out = self.schedule.boundary_scalings(
            n.to(x.device), sigma_data, self.config.time_scale, dtype=x.dtype
        )
        shape = (-1,) + (1,) * (x.ndim - 1)
        c_skip, c_out = c_skip.reshape(shape), c_out.reshape(shape)  # (B, 1, ..) each
        return c_skip * x + c_out * raw  # (B, ...)

    def eps_to_x0(self, eps: Tensor, x: Tensor, n: Tensor) -> Tensor:
        """``parameterization="epsilon"``: the x0 of an epsilon output at (B,) positions ``n``,
        ``clip((x - sqrt(1 - abar) eps) / max(sqrt(abar), eps_alpha_min))`` with the teacher's
        clipping; position 0 (never used: ``c_out = 0``) maps to ``x``.

        The clip is straight-through for gradients (forward values are the teacher's): a hard
        clamp has zero gradient wherever it binds, so a student whose estimates all clip would
        get no signal back (seen on the toy with an online target: every sample stuck at the
        clip box's corners)."""
        schedule = self.schedule
        a, b = schedule._noise_coeffs(n.to(x.device), x)  # (B, 1, ..) each
        if self.config.eps_alpha_min is not None:
            a = a.clamp(min=self.config.eps_alpha_min)
        raw = (x - b * eps) / a  # (B, ...)
        return raw + (schedule.clip(raw) - raw).detach()  # type: ignore[attr-defined]

    def _teacher_denoiser(self, cond: Conditioning) -> Callable[[Tensor, Any], Tensor]:
        return teacher_denoiser(
            self.adapter, self.schedule, self.teacher, cond, self.config.guidance_scale, self.uncond
        )

    def _generator(self, device: torch.device) -> torch.Generator:
        gen = self._seeds(device, self.config.seed, self.draws)
        self.draws += 1
        return gen

    # ---- the loss ----------------------------------------------------------------------------
    def loss(self, batch: Mapping[str, Any]) -> Tensor:
        """Consistency-distillation loss of one batch ``{"action": (B, ...), "cond": {...}}``
        (during the warm-up, :meth:`warmup_loss` instead)."""
        if self.in_warmup:
            return self.warmup_loss(batch)
        x0, cond, n, n_up, x_up = self._draw(batch)
        pred = self.consistency(self.student, x_up, n_up, cond, "student")  # (B, ...)
        with torch.no_grad():
            with eval_mode(self.teacher):
                x_hat = self.solver.solve(
                    self._teacher_denoiser(cond), self.schedule, x_up, self._teacher_path(n, n_up)
                )  # (B, ...)
            self.target.eval()
            target = self.consistency(self.target, x_hat, n, cond, "target")  # (B, ...)
        weight = None
        if self.config.loss_weighting != "uniform":
            weight = self.interval_weights.to(pred.device, pred.dtype)[n // self.skip]  # (B,)
        return self.distance(pred, target, weight)

    def _teacher_path(self, n: Tensor, n_up: Tensor) -> list[Tensor]:
        """Positions the teacher steps through from ``n_up`` to ``n``: ``teacher_substeps``
        equal steps (one step by default)."""
        s = self.config.teacher_substeps
        h = self.skip // s
        return [n_up - i * h for i in range(s)] + [n]

    def warmup_loss(self, batch: Mapping[str, Any]) -> Tensor:
        """x0 warm-up loss: mean squared error of ``f_student(x_n, n)`` to the clean action.

        ``n`` is a noisy grid position drawn as in :meth:`loss`, so ``f`` learns the posterior
        mean ``E[x0 | x_n]`` exactly where distillation and sampling evaluate it.
        """
        x0, cond, _, n_up, x_up = self._draw(batch)
        pred = self.consistency(self.student, x_up, n_up, cond, "student")  # (B, ...)
        return (pred - x0).pow(2).mean()

    def _draw(
        self, batch: Mapping[str, Any]
    ) -> tuple[Tensor, Conditioning, Tensor, Tensor, Tensor]:
        """Checks ``batch``; draws interval ``n -> n + k`` and noise; returns the noisy sample."""
        if not isinstance(batch, Mapping) or "action" not in batch or "cond" not in batch:
            got = sorted(batch) if isinstance(batch, Mapping) else type(batch).__name__
            raise ValueError(f"batch: expected a dict with keys 'action' and 'cond', got {got}")
        x0, cond = batch["action"], batch["cond"]
        if not isinstance(x0, Tensor) or x0.ndim < 2 or not x0.is_floating_point():
            raise ValueError(
                "batch['action']: expected a float tensor (B, *action_shape), got "
                f"{tuple(x0.shape) if isinstance(x0, Tensor) else type(x0).__name__}"
            )
        if not isinstance(cond, Mapping):
            raise TypeError(f"batch['cond']: expected a dict, got {type(cond).__name__}")
        b, k = x0.shape[0], self.skip
        gen = self._generator(x0.device)
        if self.config.interval_sampling == "uniform":
            j = torch.randint(0, len(self.grid) - 1, (b,), generator=gen, device=x0.device)
        else:
            probs = self.interval_probs.to(x0.device)
            j = torch.multinomial(probs, b, replacement=True, generator=gen)  # (B,)
        n, n_up = j * k, (j + 1) * k  # (B,) positions
        noise = torch.randn(x0.shape, generator=gen, device=x0.device, dtype=x0.dtype)
        x_up = self.schedule.add_noise(x0, noise, n_up)  # (B, ...)
        return x0, cond, n, n_up, x_up

    def distance(self, pred: Tensor, target: Tensor, weight: Tensor | None = None) -> Tensor:
        """The configured distance, averaged over the batch (a scalar); ``weight`` (B,)
        weights each example (``loss_weighting``)."""
        diff = (pred - target.detach()).flatten(1)  # (B, D)
        if self.config.loss == "l2":
            if weight is None:
                return diff.pow(2).mean()
            return (diff.pow(2).mean(1) * weight).mean()
        c = self.config.huber_c
        if c is None:
            c = 0.00054 * math.sqrt(diff.shape[1])
        per = torch.sqrt(diff.pow(2).sum(1) + c * c) - c  # (B,)
        return (per if weight is None else per * weight).mean()

    # ---- EMA -----------------------------------------------------------------------------------
    @torch.no_grad()
    def update_target(self) -> float:
        """``target = mu target + (1 - mu) student`` (buffers copied); returns ``mu``."""
        mu = self.ema_decay  # 0 in the warm-up: lerp with weight 1 is an exact copy
        tgt = dict(self.target.named_parameters())
        src = dict(self.student_module.named_parameters())
        if tgt.keys() != src.keys() or any(tgt[k].shape != v.shape for k, v in src.items()):
            raise RuntimeError(
                "target: its parameters no longer match the student's (was the student pruned "
                "after the distiller was built?); build the distiller after pruning"
            )
        for name, p in src.items():
            tgt[name].lerp_(p.detach(), 1.0 - mu)
        tbuf = dict(self.target.named_buffers())
        for name, buf in self.student_module.named_buffers():
            if name in tbuf:
                tbuf[name].copy_(buf)
        self.step += 1
        return mu

    # ---- sampling ----------------------------------------------------------------------------
    def sampler(
        self,
        nfe: int | None = None,
        use_target: bool = True,
        *,
        positions: list[int] | None = None,
        noise_scale: float = 1.0,
    ) -> ConsistencySampler:
        """A :class:`~policyprune.sampling.ConsistencySampler` on the EMA target (or student).

        ``positions``: explicit start and re-noise positions (strictly decreasing schedule
        positions; default: ``nfe`` evenly spread points of the training grid);
        ``noise_scale``: factor on the initial noise. The student's parameterization is kept.

        >>> from policyprune.adapters.dpt import TransformerForDiffusion
        >>> from policyprune.sampling.schedules import DiscreteSchedule
        >>> teacher = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4,
        ...     n_layer=2, n_head=2, n_emb=16, causal_attn=True)
        >>> d = ConsistencyDistiller(teacher, copy.deepcopy(teacher), DiscreteSchedule.make(100))
        >>> d.sampler(nfe=4).positions, d.sampler(positions=[100, 60, 20]).positions
        ([100, 80, 50, 30], [100, 60, 20])
        """
        policy = self.target if use_target else self.student_module
        return ConsistencySampler(
            policy,
            self.adapter,
            self.schedule,
            nfe,
            skip=self.skip,
            sigma_data=self.config.sigma_data,
            time_scale=self.config.time_scale,
            positions=positions,
            noise_scale=noise_scale,
            parameterization=self.config.parameterization,
            eps_alpha_min=self.config.eps_alpha_min,
        )

    # ---- state -------------------------------------------------------------------------------
    def _meta(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "step": self.step,
            "draws": self.draws,
            "progress": self._progress,
            "config": self.user_config.to_dict(),
        }

    def state_dict(self) -> dict[str, Any]:
        """``{"student": ..., "target": ..., "meta": {step, draws, progress, config}}``."""
        return {
            "student": self.student_module.state_dict(),
            "target": self.target.state_dict(),
            "meta": self._meta(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output (strict for both networks)."""
        missing = [k for k in ("student", "target", "meta") if k not in state]
        if missing:
            raise ValueError(f"state: missing keys {missing}, got {sorted(state)}")
        meta = state["meta"]
        if meta.get("format") != FORMAT:
            raise ValueError(
                f"state['meta']['format']: expected {FORMAT!r}, got {meta.get('format')!r}"
            )
        saved = meta.get("config", {})
        if saved != self.user_config.to_dict():
            diff = sorted(k for k in saved if saved.get(k) != self.user_config.to_dict().get(k))
            warnings.warn(
                f"loading a distiller state saved with a different config (fields {diff})",
                stacklevel=2,
            )
        self.student_module.load_state_dict(state["student"])
        self.target.load_state_dict(state["target"])
        self.step = int(meta["step"])
        self.draws = int(meta["draws"])
        self._progress = meta.get("progress")

    @property
    def progress_is_set(self) -> bool:
        """Whether :attr:`progress` holds a value set by hand (else it is counted)."""
        return self._progress is not None

    def save(self, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Write student, target, counters, config (and optionally the optimizer state) to the
        checkpoint directory ``path`` (:func:`policyprune.checkpoint.save_state`: atomic, no
        pickle). The global random states are not saved: :func:`distill` does that."""
        objects: dict[str, Any] = {"distiller": self}
        if optimizer is not None:
            objects["optimizer"] = optimizer
        save_state(path, objects, rng=False)

    def load(self, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Restore :meth:`save`'s directory, or the distiller in a :func:`distill` checkpoint
        (and the optimizer state, when saved and given); the global random states are kept."""
        objects: dict[str, Any] = {"distiller": self}
        if optimizer is not None:
            objects["optimizer"] = optimizer
        load_state(path, objects, rng=False, strict=False)


# ---- reference driver ----------------------------------------------------------------------------


def distill(
    distiller: ConsistencyDistiller,
    batches: Iterable[Mapping[str, Any]],
    steps: int,
    optimizer: torch.optim.Optimizer,
    *,
    lr_scheduler: Any | None = None,
    clip_grad_norm: float | None = None,
    device: torch.device | str | None = None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int | None = None,
    resume: str | os.PathLike | bool | None = None,
    check_finite: bool = True,
    progress: bool = True,
    callback: Callable[[int, float], None] | None = None,
    grad_clip: Any = UNSET,
) -> list[float]:
    """Reference loop: ``steps`` optimizer steps of ``loss -> backward -> step -> update_target``
    through :func:`policyprune.train.fit`.

    Batches are re-iterated as needed. Without ``total_steps`` in the config and no progress set
    by hand, progress is counted over this run's ``steps`` (after the warm-up steps still to
    run). ``checkpoint`` (a directory: distiller, optimizer, scheduler, data position, random
    states) is written every ``checkpoint_every`` steps and at the end; ``resume`` continues
    from one bit-identically (``resume=True``: from ``checkpoint`` when it exists). A rich
    progress bar shows loss and EMA decay (rank 0 only). Returns the per-step losses.
    ``grad_clip`` is the deprecated name of ``clip_grad_norm``.

    >>> import torch
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> teacher = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> d = ConsistencyDistiller(teacher, copy.deepcopy(teacher), DiscreteSchedule.make(100))
    >>> data = [{"action": torch.randn(4, 8, 2), "cond": {"cond": torch.randn(4, 2, 4)}}]
    >>> opt = torch.optim.AdamW(d.student.parameters(), 1e-4)
    >>> losses = distill(d, data, 3, opt, progress=False)
    >>> len(losses), d.step
    (3, 3)
    """
    check_int("steps", steps, low=1)
    if grad_clip is not UNSET:
        if clip_grad_norm is not None:
            raise ValueError("grad_clip: deprecated alias of clip_grad_norm; pass only one")
        warnings.warn(
            "distill(grad_clip=...) is deprecated; use clip_grad_norm=", DeprecationWarning, 2
        )
        clip_grad_norm = grad_clip
    source = resume_path(resume, checkpoint)
    if source is not None:
        plan = read_extra(source)["distill"]  # how the interrupted run counted its progress
    else:
        plan = {
            "count_progress": distiller.config.total_steps is None
            and not distiller.progress_is_set,
            "warmup_left": max(distiller.config.warmup_steps - distiller.step, 0),
        }
    warm = int(plan["warmup_left"])
    ema = {"mu": 0.0}

    def count_progress(i: int) -> None:
        distiller.progress = max(i - warm, 0) / max(steps - warm, 1)

    def update_target(_: int) -> None:
        ema["mu"] = distiller.update_target()

    return fit(
        [p for g in optimizer.param_groups for p in g["params"]],
        distiller.loss,
        batches,
        optimizer,
        steps,
        lr_scheduler=lr_scheduler,
        clip_grad_norm=clip_grad_norm,
        before_step=[count_progress] if plan["count_progress"] else [],
        after_step=[update_target],
        callbacks=[] if callback is None else [lambda _, value: callback(distiller.step, value)],
        state={"distiller": distiller},
        extra={"distill": plan},
        checkpoint=checkpoint,
        checkpoint_every=checkpoint_every,
        resume=source,
        check_finite=check_finite,
        device=device,
        label="distill",
        progress=progress,
        fields={"ema": lambda: ema["mu"]},
    )


__all__ = [
    "ConsistencyDistiller",
    "DistillConfig",
    "distill",
    "unwrap",
]
