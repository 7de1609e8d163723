"""Distribution-matching distillation (DMD; OneDP / SDM-Policy): a 1-2 step generator.

Three networks (the user keeps the loop: ``opt.zero_grad(); d.loss(batch).backward();
opt.step()``, with ``opt`` built on :meth:`DistributionMatchingDistiller.param_groups`):

* the **generator** ``G``: the (pruned) student used as an x0 predictor at the noisiest position
  ``N``: ``G(z) = clip(x0(student(z, N)))``, the teacher's parameterisation and clipping. With
  ``nfe=2`` it re-noises that estimate to a middle position ``m`` with fresh noise and predicts x0
  once more, so at initialisation ``G`` *is* the student's own 1- or 2-step DDPM-style sampler;
* the **fake score** network: a trainable deep copy of the teacher made at construction, trained
  with the teacher's own denoising loss (epsilon / x0 / v target; EDM: weighted x0) on the
  generator's samples, detached: it tracks the score of the generator's distribution;
* the frozen **teacher** (the "real" score, eval mode, no grad, optional classifier-free guidance).

Generator loss (DMD, Yin et al. 2024): at a random position ``n`` in ``[t_low N, t_high N]``,
``x_n = add_noise(G(z), eps, n)`` and, with the x0 estimates of both networks there,
``grad = w(n) * (x0_fake(x_n) - x0_teacher(x_n))``. ``weighting="eps"`` (default):
``w = sqrt(abar) / sqrt(1 - abar)``, so for an epsilon teacher ``grad = eps_teacher - eps_fake``,
the score difference in epsilon units (EDM: ``w = 1 / sigma``); ``weighting="dmd"``: DMD's
``w = 1 / mean|G(z) - x0_teacher(x_n)|`` per sample. The x0 estimates here are **not** clipped:
clipping would cut the score difference exactly where it is large. The surrogate
``0.5 * mean((G(z) - stopgrad(G(z) - grad))^2)`` has gradient ``grad / numel`` with respect to
``G(z)``: it moves the samples toward the teacher's distribution and away from the generator's.
Optional anchor (``anchor_weight > 0``): ``anchor="teacher"`` adds the mean squared error of
``G(z)`` to the teacher's deterministic ODE sample from the same noise ``z`` (DMD's regression
loss); ``anchor="data"`` adds the student's x0 regression on the batch's actions noised to the
generator's first position (its minimiser is the posterior mean, so keep the weight small).

Gradient routing in the ONE scalar :meth:`~DistributionMatchingDistiller.loss` returns: the
fake loss sees the generator's sample detached, so it reaches only the fake network; the
generator loss evaluates the fake and the teacher under ``no_grad``, so it reaches only the
generator. ``fake_steps=K`` makes only every ``K``-th call add the generator loss (the other
calls train the fake network alone: DMD2's two-time-scale update); the generator's parameters then
get no gradient at all (``grad is None``), so ``zero_grad(set_to_none=True)`` optimizers skip them.

The clip of ``G(z)`` is straight-through (clamped value, identity gradient): with a hard clamp a
sample pinned at the boundary would never receive a gradient again.

Randomness (noise, positions) comes from a generator re-seeded on every ``loss`` call from
``(seed, rank, call count)``, so resuming from :meth:`~DistributionMatchingDistiller.state_dict`
is bit-identical. Single process only for now (the fake net's gradients are not all-reduced).

Example:
    >>> import copy, torch
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> teacher = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> d = DistributionMatchingDistiller(teacher, copy.deepcopy(teacher),
    ...     DiscreteSchedule.make(100, clip_sample=1.0))
    >>> opt = torch.optim.Adam(d.param_groups(1e-5, 1e-4), betas=(0.0, 0.999))
    >>> loss = d.loss({"action": torch.randn(4, 8, 2), "cond": {"cond": torch.randn(4, 2, 4)}})
    >>> loss.backward(); opt.step()
    >>> d.sampler().sample({"cond": torch.randn(3, 2, 4)}).shape
    torch.Size([3, 8, 2])
    >>> import tempfile
    >>> path = tempfile.mkdtemp() + "/dmd"
    >>> d.save(path, opt); d.load(path, opt); d.draws
    1
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import os
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..adapter import Adapter, Conditioning, get_adapter
from ..errors import (
    InvalidType,
    InvalidValue,
    check_choice,
    check_int,
    check_real,
    check_type,
)
from ..sampling.samplers import DDIMSampler, EDMSampler, Sampler, check_kinds
from ..sampling.schedules import DiscreteSchedule, EDMSchedule, Schedule
from .common import (
    ConfigDict,
    SeededGenerators,
    check_batch,
    check_positions,
    check_uncond,
    eval_mode,
    load_distiller,
    network_denoiser,
    save_distiller,
    teacher_denoiser,
    world_size,
)
from .config import DistillConfig

FORMAT = "policyprune.distribution_matching/1"
ANCHORS = ("teacher", "data")
WEIGHTINGS = ("eps", "dmd")


# ---- config ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class DistributionMatchingConfig(ConfigDict):
    """Hyper-parameters of distribution-matching distillation (validated on construction).

    Args:
        nfe: generator steps (network calls per sample): 1 or 2.
        positions: the generator's schedule positions, largest first (``nfe`` of them); ``None``:
            ``schedule.sampling_positions(nfe)``, i.e. ``[N]`` or ``[N, N/2]``.
        t_low, t_high: the DMD noise position is drawn uniformly from the integers in
            ``[max(1, ceil(t_low N)), max(that, floor(t_high N))]`` (DMD: 0.02, 0.98); the fake
            network trains on the same range.
        guidance_scale: classifier-free guidance weight of the teacher (real score), or ``None``.
        anchor_weight: weight of the regression anchor; 0: none.
        anchor: ``"teacher"`` (the teacher's ODE sample from the same noise) or ``"data"`` (x0
            regression on the batch's actions at the generator's first position).
        anchor_nfe: steps of the teacher's ODE (DDIM / EDM Euler) for ``anchor="teacher"``.
        fake_steps: fake-network updates per generator update (DMD2: 5).
        weighting: how the x0-space difference is scaled per sample: ``"eps"`` (by
            ``sqrt(abar) / sqrt(1 - abar)``: the epsilon difference; EDM: by ``1 / sigma``) or
            ``"dmd"`` (by ``1 / mean|x - x0_teacher|``, DMD's normalisation). On the 2-D toy,
            ``"dmd"``'s ratio of two noisy 2-D quantities is heavy-tailed and trains worse
            (docs/method.md); for image latents (thousands of numbers) it is stable.
        seed: seed of the noise and position draws.

    >>> DistributionMatchingConfig(nfe=2).nfe
    2
    >>> DistributionMatchingConfig(nfe=3)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: nfe: expected one of [1, 2], got 3
    """

    nfe: int = 1
    positions: tuple[int, ...] | None = None
    t_low: float = 0.02
    t_high: float = 0.98
    guidance_scale: float | None = None
    anchor_weight: float = 0.0
    anchor: str = "teacher"
    anchor_nfe: int = 10
    fake_steps: int = 1
    weighting: str = "eps"
    seed: int = 0

    def __post_init__(self) -> None:
        check_int("nfe", self.nfe, low=1)
        check_choice("nfe", self.nfe, (1, 2))
        check_positions(self)
        check_real("t_low", self.t_low, low=0, high=1)
        check_real("t_high", self.t_high, low=0, high=1)
        if self.t_low >= self.t_high:
            raise InvalidValue("t_low", f"a float < t_high={self.t_high}", repr(self.t_low))
        check_real("guidance_scale", self.guidance_scale, optional=True)
        check_real("anchor_weight", self.anchor_weight, low=0)
        check_choice("anchor", self.anchor, ANCHORS)
        check_int("anchor_nfe", self.anchor_nfe, low=1)
        check_int("fake_steps", self.fake_steps, low=1)
        check_choice("weighting", self.weighting, WEIGHTINGS)
        check_int("seed", self.seed, low=0)
        if self.guidance_scale is not None and self.anchor == "teacher" and self.anchor_weight:
            # the teacher's ODE samplers take no guidance: the anchor would ignore it
            raise InvalidValue(
                "anchor",
                "'data' or anchor_weight=0 when guidance_scale is set",
                repr(self.anchor),
            )

    def resolve(self, schedule: Schedule) -> DistributionMatchingConfig:
        """A copy with ``positions`` filled in for ``schedule``; checks them against it.

        >>> from policyprune.sampling.schedules import DiscreteSchedule
        >>> DistributionMatchingConfig(nfe=2).resolve(DiscreteSchedule.make(100)).positions
        (100, 50)
        """
        positions = self.positions
        if positions is None:
            positions = tuple(schedule.sampling_positions(self.nfe, 1))
        if positions[0] > schedule.num_steps:
            raise InvalidValue(
                "positions",
                f"positions in [1, {schedule.num_steps}] ({schedule.steps_name})",
                repr(positions),
            )
        return dataclasses.replace(self, positions=positions)

    def position_range(self, schedule: Schedule) -> tuple[int, int]:
        """``(lo, hi)``: the inclusive range of DMD / fake-loss noise positions.

        >>> from policyprune.sampling.schedules import DiscreteSchedule
        >>> DistributionMatchingConfig().position_range(DiscreteSchedule.make(100))
        (2, 98)
        """
        n = schedule.num_steps
        lo = max(1, math.ceil(self.t_low * n))
        return lo, min(n, max(lo, math.floor(self.t_high * n)))


# ---- helpers ---------------------------------------------------------------------------------
#: the odd multipliers of :func:`~policyprune.distill.common.mix_seed`; they differ from
#: ConsistencyDistiller's on purpose: no shared streams.
SEED_MULTIPLIERS = (0xD1B54A32D192ED03, 0xABC98388FB8FAC03, 0x8CB92BA72F3D8DD7)


class _ClampStraightThrough(torch.autograd.Function):
    """``x.clamp(-lim, lim)`` forward, identity backward (see the module docstring)."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, lim: float) -> Tensor:  # type: ignore[override]
        return x.clamp(-lim, lim)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None]:  # type: ignore[override]
        return grad, None


def _check_schedule(schedule: Any) -> Schedule:
    if not isinstance(schedule, (DiscreteSchedule, EDMSchedule)):
        raise InvalidType(
            "schedule",
            "a DiscreteSchedule or an EDMSchedule",
            type(schedule).__name__,
            "distribution matching needs the teacher's x0 / denoising-target parameterisation",
        )
    return schedule


# ---- the exportable sampler ------------------------------------------------------------------
class GeneratorSampler(Sampler):
    """The distribution-matching generator as a sampler: x0 at each of its positions.

    ``x = noise * init_scale``; per position ``n``: ``x0 = clip(a x + b F(x, t(n)))`` (the
    teacher's parameterisation: ``x0_coeffs`` and ``clip_sample`` of a :class:`DiscreteSchedule`;
    the identity for EDM), then, except after the last, ``x = add_noise(x0, step_noise[i], n')``
    at the next position ``n'``. Coefficients are python floats (one straight exported graph).

    Args:
        policy: the generator network.
        adapter: its adapter.
        schedule: the teacher's schedule.
        positions: the generator's positions, largest first (1 or 2 of them).

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune import get_adapter
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> s = GeneratorSampler(m, get_adapter(m), DiscreteSchedule.make(100), [100, 50])
    >>> s.step_noise_shape(3), s.sample({"cond": torch.zeros(3, 2, 4)}).shape
    ((1, 3, 8, 2), torch.Size([3, 8, 2]))
    """

    def __init__(
        self,
        policy: nn.Module,
        adapter: Adapter,
        schedule: Schedule,
        positions: tuple[int, ...] | list[int],
    ) -> None:
        _check_schedule(schedule)
        check_type("positions", positions, (tuple, list), "a list of positions, largest first")
        positions = tuple(positions)
        for i, p in enumerate(positions):
            check_int(f"positions[{i}]", p, low=1, high=schedule.num_steps)
        if not positions or any(b >= a for a, b in zip(positions, positions[1:])):
            raise InvalidValue("positions", "strictly decreasing positions", repr(positions))
        self.needs_step_noise = len(positions) > 1
        super().__init__(policy, adapter, schedule, len(positions))
        self.positions = positions
        self._init_scale = schedule.init_noise_scale(positions[0])
        self._clip = schedule.clip_sample if isinstance(schedule, DiscreteSchedule) else None
        # (t, x0 coeff of x, x0 coeff of out, noise coeffs at the next position) per step
        self._steps: list[tuple[Any, float, float, float, float]] = []
        for i, n in enumerate(positions):
            if isinstance(schedule, DiscreteSchedule):
                xa, xb = schedule.x0_coeffs(n)
            else:
                xa, xb = 0.0, 1.0  # the EDM wrapper outputs x0
            a, b = schedule.noise_values(positions[i + 1]) if i + 1 < len(positions) else (0, 0)
            self._steps.append((schedule.t_value(n), xa, xb, float(a), float(b)))

    def chain(
        self,
        noise: Tensor,
        prepared: Conditioning,
        step_noise: Tensor | None,
        straight_through: bool = False,
    ) -> Tensor:
        """The generator's output (B, *A) from unit-variance ``noise`` (scaled here) and the
        prepared cond; ``straight_through``: clip with an identity gradient (training)."""
        x = noise * self._init_scale  # (B, *A)
        last = len(self._steps) - 1
        for i, (t, xa, xb, a, b) in enumerate(self._steps):
            x0 = xa * x + xb * self._denoise(x, t, prepared)  # (B, *A)
            if self._clip is not None:
                if straight_through:
                    x0 = _ClampStraightThrough.apply(x0, self._clip)
                else:
                    x0 = x0.clamp(-self._clip, self._clip)
            if i == last:
                return x0
            x = a * x0 + b * self._step_noise(step_noise, i, x0)  # (B, *A)
        raise AssertionError("unreachable")

    def forward(
        self, noise: Tensor, cond: Conditioning, step_noise: Tensor | None = None
    ) -> Tensor:
        self._check_noise(noise, step_noise)
        prepared = self.adapter.prepare_condition(self.policy, cond)
        return self.chain(noise, prepared, step_noise)

    def extra_repr(self) -> str:
        return f"positions={list(self.positions)}, schedule={self.schedule!r}"


# ---- the distiller ---------------------------------------------------------------------------
class DistributionMatchingDistiller:
    """Distribution-matching distillation of a 1-2 step ``generator`` (module docstring).

    Args:
        teacher: the frozen diffusion policy (the real score; eval mode during its calls).
        generator: the network to train (the pruned student; initialised from the teacher).
        schedule: the teacher's :class:`DiscreteSchedule` or :class:`EDMSchedule`.
        adapter: the family adapter; ``None``: looked up from the teacher.
        config: :class:`DistributionMatchingConfig`.
        fake: the fake score network; ``None``: ``copy.deepcopy(teacher)`` (the usual choice).
        uncond: with ``guidance_scale``: ``uncond(cond) -> cond``, the unconditional cond.

    Batches are ``{"action": x0 (B, *action_shape), "cond": {...}}``; the actions are used only
    by ``anchor="data"`` (and for the batch size and device).

    The user's loop (runnable example in the module docstring)::

        d = DistributionMatchingDistiller(teacher, student, schedule)
        opt = torch.optim.Adam(d.param_groups(1e-5, 1e-4), betas=(0.0, 0.999))
        for batch in loader:
            opt.zero_grad(set_to_none=True); d.loss(batch).backward(); opt.step()
        d.save("runs/dmd", opt); actions = d.sampler().sample(cond)

    >>> import copy
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> t = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> DistributionMatchingDistiller(t, copy.deepcopy(t), DiscreteSchedule.make(100)).sampler().nfe
    1
    """

    def __init__(
        self,
        teacher: nn.Module,
        generator: nn.Module,
        schedule: Schedule,
        adapter: Adapter | None = None,
        config: DistributionMatchingConfig | None = None,
        *,
        fake: nn.Module | None = None,
        uncond: Callable[[Conditioning], Conditioning] | None = None,
    ) -> None:
        if isinstance(adapter, (DistributionMatchingConfig, DistillConfig)):
            raise InvalidType(
                "adapter",
                "an Adapter or None (pass the config as config=...)",
                type(adapter).__name__,
            )
        config = DistributionMatchingConfig() if config is None else config
        check_type("config", config, DistributionMatchingConfig, "a DistributionMatchingConfig")
        _check_schedule(schedule)
        check_type("teacher", teacher, nn.Module, "an nn.Module")
        check_type("generator", generator, nn.Module, "an nn.Module")
        if generator is teacher:
            raise InvalidValue(
                "generator",
                "a separate copy of the teacher (copy.deepcopy(teacher))",
                "the teacher itself",
            )
        if fake is not None:
            check_type("fake", fake, nn.Module, "None or an nn.Module")
            if fake is teacher or fake is generator:
                raise InvalidValue(
                    "fake",
                    "a separate network (None: a deep copy of the teacher)",
                    "the teacher itself" if fake is teacher else "the generator itself",
                )
        if isinstance(generator, (nn.parallel.DistributedDataParallel, nn.DataParallel)):
            raise InvalidType(
                "generator",
                "a plain nn.Module (DDP is not supported yet)",
                type(generator).__name__,
            )
        if world_size() > 1:
            raise NotImplementedError(
                "DistributionMatchingDistiller: single process only for now (the fake network's "
                "gradients would not be all-reduced across ranks)"
            )
        self.adapter = get_adapter(teacher) if adapter is None else adapter
        check_kinds(self.adapter, schedule)
        check_uncond(config.guidance_scale, uncond)
        self.user_config = config
        self.config = config.resolve(schedule)
        self.teacher = teacher
        self.generator = generator
        self.schedule = schedule
        self.uncond = uncond
        self.fake = copy.deepcopy(teacher) if fake is None else fake
        self.fake.requires_grad_(True)
        self.fake.train()
        self._gen_sampler = GeneratorSampler(
            generator,
            self.adapter,
            schedule,
            self.config.positions,  # type: ignore[arg-type]
        )
        self._first_step: GeneratorSampler | None = None  # anchor="data"
        self.draws = 0  # loss() calls (the random stream and the fake/generator alternation)
        #: detached parts of the last :meth:`loss`: ``fake``, and on generator steps
        #: ``generator`` (the DMD surrogate) and ``anchor``.
        self.last: dict[str, Tensor] = {}
        self._seeds = SeededGenerators(SEED_MULTIPLIERS)

    # ---- public helpers ----------------------------------------------------------------------
    def param_groups(self, lr_generator: float, lr_fake: float) -> list[dict[str, Any]]:
        """Optimizer groups ``[generator, fake]`` with their learning rates (OneDP: Adam,
        ``betas=(0, 0.999)``, a generator lr several times smaller than the fake's).
        """
        check_real("lr_generator", lr_generator, low=0, low_open=True)
        check_real("lr_fake", lr_fake, low=0, low_open=True)
        gen = [p for p in self.generator.parameters() if p.requires_grad]
        fake = [p for p in self.fake.parameters() if p.requires_grad]
        return [
            {"params": gen, "lr": float(lr_generator), "name": "generator"},
            {"params": fake, "lr": float(lr_fake), "name": "fake"},
        ]

    @property
    def is_generator_step(self) -> bool:
        """Whether the next :meth:`loss` includes the generator loss (every ``fake_steps``-th)."""
        k = self.config.fake_steps
        return self.draws % k == k - 1

    def sampler(self, nfe: int | None = None) -> GeneratorSampler:
        """The generator as an exportable :class:`GeneratorSampler` (``nfe``: the config's)."""
        if nfe is not None and nfe != self.config.nfe:
            raise InvalidValue(
                "nfe",
                f"None or {self.config.nfe} (the generator was trained as a "
                f"{self.config.nfe}-step chain)",
                repr(nfe),
            )
        return GeneratorSampler(
            self.generator,
            self.adapter,
            self.schedule,
            self.config.positions,  # type: ignore[arg-type]
        )

    # ---- network calls -----------------------------------------------------------------------
    def _denoiser(
        self, net: nn.Module, cond: Conditioning, who: str
    ) -> Callable[[Tensor, Tensor], Tensor]:
        return network_denoiser(self.adapter, self.schedule, net, cond, who)

    def _teacher_denoiser(self, cond: Conditioning) -> Callable[[Tensor, Tensor], Tensor]:
        return teacher_denoiser(
            self.adapter, self.schedule, self.teacher, cond, self.config.guidance_scale, self.uncond
        )

    def _x0(self, out: Tensor, x_t: Tensor, n: Tensor) -> Tensor:
        """Unclipped x0 implied by a raw output at positions ``n`` (B,)."""
        s = self.schedule
        if isinstance(s, EDMSchedule):
            return out
        assert isinstance(s, DiscreteSchedule)
        sa, sb = s._noise_coeffs(n, x_t)
        if s.prediction_type == "epsilon":
            return (x_t - sb * out) / sa
        if s.prediction_type == "sample":
            return out
        return sa * x_t - sb * out  # v_prediction

    def _denoising_loss(self, out: Tensor, x0: Tensor, eps: Tensor, n: Tensor) -> Tensor:
        """The teacher's own training loss of a raw output (epsilon / x0 / v; EDM: weighted)."""
        s = self.schedule
        if isinstance(s, EDMSchedule):
            sigma = s.sigma(n, x0)
            sd2 = s.sigma_data**2
            weight = (sigma**2 + sd2) / (sigma**2 * sd2)  # EDM's lambda(sigma)
            return (weight * (out - x0).pow(2)).mean()
        assert isinstance(s, DiscreteSchedule)
        sa, sb = s._noise_coeffs(n, x0)
        target = {"epsilon": eps, "sample": x0}.get(s.prediction_type)
        if target is None:
            target = sa * eps - sb * x0  # v
        return (out - target).pow(2).mean()

    def _generator_rng(self, device: torch.device) -> torch.Generator:
        return self._seeds(device, self.config.seed, self.draws)

    def generate(
        self, cond: Conditioning, noise: Tensor, step_noise: Tensor | None = None
    ) -> Tensor:
        """The generator's sample (B, *A) from unscaled ``noise``, with gradients (training
        form: straight-through clip).
        """
        prepared = self.adapter.prepare_condition(self.generator, cond)
        return self._gen_sampler.chain(noise, prepared, step_noise, straight_through=True)

    # ---- the loss ----------------------------------------------------------------------------
    def loss(self, batch: Mapping[str, Any]) -> Tensor:
        """One scalar: the fake network's denoising loss on the generator's (detached) samples,
        plus, on every ``fake_steps``-th call, the generator's DMD loss (and weighted anchor)."""
        parts = self.losses(batch)
        total = parts["fake"]
        if "generator" in parts:
            total = total + parts["generator"]
        if "anchor" in parts:
            total = total + self.config.anchor_weight * parts["anchor"]
        return total

    def losses(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        """The parts of :meth:`loss` (each with its graph; one call, one step of the random
        stream): ``fake`` always; ``generator`` and (``anchor_weight > 0``) the unweighted
        ``anchor`` on generator steps. :attr:`last` keeps them detached."""
        x_data, cond = check_batch(batch)
        gen_step = self.is_generator_step
        rng = self._generator_rng(x_data.device)
        self.draws += 1
        b, shape, dev, dt = x_data.shape[0], x_data.shape, x_data.device, x_data.dtype

        def randn() -> Tensor:
            return torch.randn(shape, generator=rng, device=dev, dtype=dt)

        lo, hi = self.config.position_range(self.schedule)
        # every draw happens on every call, in one order: the stream never depends on the branch
        z = randn()
        z_step = randn()[None] if self.config.nfe > 1 else None  # (1, B, *A)
        n_dmd = torch.randint(lo, hi + 1, (b,), generator=rng, device=dev)  # (B,)
        eps_dmd = randn()
        n_fake = torch.randint(lo, hi + 1, (b,), generator=rng, device=dev)  # (B,)
        eps_fake = randn()
        eps_anchor = randn()

        # fake-only steps need no generator graph
        with contextlib.nullcontext() if gen_step else torch.no_grad():
            x = self.generate(cond, z, z_step)  # (B, *A)

        # fake score: the teacher's denoising loss on the generator's samples (detached)
        x_sg = x.detach()
        x_t = self.schedule.add_noise(x_sg, eps_fake, n_fake)
        out = self._denoiser(self.fake, cond, "fake")(x_t, n_fake)
        parts = {"fake": self._denoising_loss(out, x_sg, eps_fake, n_fake)}
        if gen_step:
            parts["generator"] = self._dmd_loss(x, cond, n_dmd, eps_dmd)
            if self.config.anchor_weight > 0:
                parts["anchor"] = self._anchor_loss(x, x_data, cond, z, eps_anchor)
        self.last = {k: v.detach() for k, v in parts.items()}
        return parts

    def dmd_gradient(self, x: Tensor, cond: Conditioning, n: Tensor, eps: Tensor) -> Tensor:
        """The weighted distribution-matching gradient (B, *A) at samples ``x`` (no grad).

        With ``x_n = add_noise(x, eps, n)`` and unclipped x0 estimates of both networks there:
        ``weighting="eps"``: ``(x0_fake - x0_teacher) * sqrt(abar) / sqrt(1 - abar)``, which
        for an epsilon teacher is ``eps_teacher - eps_fake`` (EDM: divided by sigma instead);
        ``weighting="dmd"``: ``(x0_fake - x0_teacher) / mean|x - x0_teacher|`` per sample.
        Exactly zero when the fake network equals the teacher.
        """
        with torch.no_grad():
            x = x.detach()
            x_t = self.schedule.add_noise(x, eps, n)  # (B, *A)
            with eval_mode(self.teacher):
                x0_real = self._x0(self._teacher_denoiser(cond)(x_t, n), x_t, n)
            with eval_mode(self.fake):
                x0_fake = self._x0(self._denoiser(self.fake, cond, "fake")(x_t, n), x_t, n)
            if self.config.weighting == "dmd":
                dims = tuple(range(1, x.ndim))
                weight = (x - x0_real).abs().mean(dim=dims, keepdim=True).clamp_min(1e-12)
            else:
                a, b = self.schedule._noise_coeffs(n, x)  # x_n = a x0 + b noise
                weight = b / a  # type: ignore[operator]
            return torch.nan_to_num((x0_fake - x0_real) / weight)

    def _dmd_loss(self, x: Tensor, cond: Conditioning, n: Tensor, eps: Tensor) -> Tensor:
        grad = self.dmd_gradient(x, cond, n, eps)
        # d/dx of 0.5 * mean((x - sg(x - grad))^2) = grad / numel
        return 0.5 * (x - (x - grad).detach()).pow(2).mean()

    def _anchor_loss(
        self, x: Tensor, x_data: Tensor, cond: Conditioning, z: Tensor, eps: Tensor
    ) -> Tensor:
        if self.config.anchor == "teacher":
            target = self._teacher_ode(cond, z)
            return (x - target).pow(2).mean()
        # "data": the generator's first step as a denoiser of the batch's actions
        n0 = self.config.positions[0]  # type: ignore[index]
        if self._first_step is None:
            self._first_step = GeneratorSampler(self.generator, self.adapter, self.schedule, (n0,))
        first = self._first_step
        x_n = self.schedule.add_noise(x_data, eps, n0) / first._init_scale
        prepared = self.adapter.prepare_condition(self.generator, cond)
        pred = first.chain(x_n, prepared, None, straight_through=True)
        return (pred - x_data).pow(2).mean()

    def _teacher_ode(self, cond: Conditioning, z: Tensor) -> Tensor:
        """The teacher's deterministic sample from noise ``z`` (DDIM / EDM Euler, no grad)."""
        nfe = min(self.config.anchor_nfe, self.schedule.num_steps)
        if isinstance(self.schedule, DiscreteSchedule):
            ode: Sampler = DDIMSampler(self.teacher, self.adapter, self.schedule, nfe)
        else:
            ode = EDMSampler(self.teacher, self.adapter, self.schedule, nfe, solver="euler")
        with torch.no_grad(), eval_mode(self.teacher):
            return ode(z, cond)

    # ---- state -------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """``{"generator": ..., "fake": ..., "meta": {format, draws, config}}``: tensors and a
        JSON-ready ``meta`` (no pickle needed to store it)."""
        return {
            "generator": self.generator.state_dict(),
            "fake": self.fake.state_dict(),
            "meta": {
                "format": FORMAT,
                "draws": self.draws,
                "config": self.user_config.to_dict(),
            },
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output (strict for both networks)."""
        missing = [k for k in ("generator", "fake", "meta") if k not in state]
        if missing:
            raise InvalidValue("state", f"keys {missing} present", repr(sorted(state)))
        meta = state["meta"]
        if meta.get("format") != FORMAT:
            raise InvalidValue("state['meta']['format']", repr(FORMAT), repr(meta.get("format")))
        saved, mine = meta.get("config", {}), self.user_config.to_dict()
        if saved != mine:
            diff = sorted(k for k in set(saved) | set(mine) if saved.get(k) != mine.get(k))
            warnings.warn(
                f"loading a distribution-matching state saved with a different config "
                f"(fields {diff})",
                stacklevel=2,
            )
        draws = check_int("state['meta']['draws']", meta.get("draws"), low=0)
        self.generator.load_state_dict(state["generator"])
        self.fake.load_state_dict(state["fake"])
        self.draws = int(draws)  # type: ignore[arg-type]

    def save(self, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Write generator, fake network, counters, config (and optionally the optimizer state)
        to the checkpoint directory ``path`` (:func:`policyprune.checkpoint.save_state`: atomic,
        no pickle). The global random states are not saved (:func:`policyprune.train.fit` does)."""
        save_distiller(self, path, optimizer)

    def load(self, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Restore :meth:`save`'s directory, or the distiller in a :func:`~policyprune.train.fit`
        checkpoint saved with ``state={"distiller": d}`` (and the optimizer state, when given)."""
        load_distiller(self, path, optimizer)


__all__ = [
    "ANCHORS",
    "WEIGHTINGS",
    "DistributionMatchingConfig",
    "DistributionMatchingDistiller",
    "GeneratorSampler",
]
