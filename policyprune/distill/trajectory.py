"""Trajectory distillation: a K-step deterministic student regressed onto the teacher's ODE.

The teacher's probability-flow ODE (a fine deterministic solver, e.g. DPM-Solver++(2M) over 20
steps with epsilon re-derived from the clipped x0: the Push-T audit's best sampler, which keeps
the teacher's DDPM-100 score) maps each noise ``z`` to an action chunk. This distiller trains the
student so that its own K-step DDIM sampler, from the same ``z`` and observation, lands on the
teacher's states at its K positions and on the teacher's endpoint (Luhman & Luhman 2021's
knowledge distillation, generalised to K steps, with TRACT-style per-interval targets). Unlike
consistency distillation it does not bootstrap from its own (EMA) target, so nothing has to
propagate from the clean end of the grid: every step has a fixed, correct regression target
from the first update on; the price is one full teacher trajectory per example. For a small
policy teacher that is cheap, and :meth:`TrajectoryDistiller.trajectories` lets the caller
compute the trajectories once (a bank reused over epochs, e.g. saved with safetensors).

Two modes (``TrajectoryConfig.mode``):

* ``"rollout"`` (default): the student runs its K steps from the noise with gradients through
  the whole chain; the loss is the endpoint's x0 error plus ``step_weight`` times the error of
  each intermediate state, both in x0 units (the state error divided by the step's x0
  coefficient ``a_to - b_to a_from / b_from``). It trains the sampler the user will run, so
  the student's own errors at early steps are what later steps learn to correct.
* ``"teacher_forced"``: one interval per example, drawn uniformly, started from the teacher's
  state there: one student call per example (K times cheaper per step), but the student never
  sees its own intermediate states.

The student step is DDIM (eta 0) with the teacher's parameterisation and clipping; with
``clipped_eps`` the epsilon is re-derived from the clipped x0, as in the teacher solver. In
training the clamp keeps its true gradient (zero where it binds) unless ``straight_through``. :meth:`TrajectoryDistiller.sampler` is the same chain as an
exportable :class:`~policyprune.sampling.samplers.DDIMSampler` at the student's positions.

A student trained at positions ``P`` is a sampler at those positions only; the trajectory is
recorded at every point of the teacher's grid, so one bank serves students at any positions on
that grid (``[100, 75, 50, 25]``, ``[100, 50]`` and ``[100]`` on the default 20-point grid of a
100-step schedule).

Randomness (the noise, the teacher-forced intervals) comes from a generator re-seeded on every
call from ``(seed, rank, call count)``, so resuming from :meth:`~TrajectoryDistiller.state_dict`
is bit-identical.

Example:
    >>> import copy, torch
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> teacher = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> d = TrajectoryDistiller(teacher, copy.deepcopy(teacher),
    ...     DiscreteSchedule.make(100, clip_sample=1.0), config=TrajectoryConfig(nfe=2))
    >>> batch = {"action": torch.randn(4, 8, 2), "cond": {"cond": torch.randn(4, 2, 4)}}
    >>> bank = d.trajectories(batch)          # the teacher's ODE from fresh noise
    >>> bank["trajectory"].shape               # (B, grid points + the endpoint, *action)
    torch.Size([4, 21, 8, 2])
    >>> opt = torch.optim.Adam(d.student.parameters(), 1e-4)
    >>> d.loss(bank).backward(); opt.step()
    >>> d.sampler().positions, d.sampler().sample({"cond": torch.randn(3, 2, 4)}).shape
    ([95, 45], torch.Size([3, 8, 2]))
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..adapter import Adapter, Conditioning, get_adapter
from ..errors import InvalidType, InvalidValue, check_choice, check_int, check_real, check_type
from ..sampling.samplers import DDIMSampler, check_kinds
from ..sampling.schedules import DiscreteSchedule, Schedule
from ..sampling.solvers import SOLVERS, STOCHASTIC, get_solver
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
from .distribution_matching import DistributionMatchingConfig, _ClampStraightThrough

FORMAT = "policyprune.trajectory/1"
MODES = ("rollout", "teacher_forced")
#: the odd multipliers of :func:`~policyprune.distill.common.mix_seed` (no stream shared with
#: the other distillers)
SEED_MULTIPLIERS = (0x9FB21C651E98DF25, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9)


def default_positions(grid: list[int], nfe: int, schedule: Schedule) -> list[int]:
    """The student's default positions on the teacher's ``grid`` (largest first): every
    ``len(grid) // nfe``-th point from the grid's second. At the first point of a cosine DDPM
    schedule ``sqrt(abar)`` is ~5e-4, so an epsilon network's x0 estimate there is clamp noise
    and its gradient is ~2000x amplified; one grid step later it is well conditioned (on Push-T
    it gave the lower endpoint error from the first update on; docs/method.md). Grids too
    coarse for that fall back to ``schedule.sampling_positions(nfe)``.

    >>> s = DiscreteSchedule.make(100)
    >>> grid = s.sampling_positions(20)
    >>> default_positions(grid, 4, s), default_positions(grid, 2, s), default_positions(grid, 1, s)
    ([95, 70, 45, 20], [95, 45], [95])
    """
    step = len(grid) // nfe if nfe <= len(grid) else 0
    if step == 0 or 1 + (nfe - 1) * step >= len(grid):
        return list(schedule.sampling_positions(nfe, 1))
    return [grid[1 + i * step] for i in range(nfe)]


@dataclass(frozen=True)
class TrajectoryConfig(ConfigDict):
    """Hyper-parameters of trajectory distillation (validated on construction).

    Args:
        nfe: student steps (network calls per sample).
        positions: the student's positions, largest first (``nfe`` of them, each on the
            teacher's grid); ``None``: :func:`default_positions`, evenly spread from the grid's
            *second* point (95, 70, 45, 20 for ``nfe=4`` on the default 20-point grid of 100).
        solver: the teacher's deterministic ODE solver (``"dpmpp_2m"`` or ``"ddim"``).
        teacher_nfe: steps of the teacher's solve, evenly spread (its grid:
            ``schedule.sampling_positions(teacher_nfe)``).
        clipped_eps: re-derive epsilon from the clipped x0, in the teacher's solve and in the
            student's steps.
        mode: ``"rollout"`` or ``"teacher_forced"`` (module docstring).
        step_weight: weight of each intermediate state's error relative to the endpoint's
            (rollout; 0, the default: the endpoint only).
        straight_through: clip x0 with an identity gradient in training (``False``: the
            clamp's true gradient, zero where it binds). At the noisiest position of a cosine
            schedule ``dx0/deps = -b/a`` is ~2000, so a straight-through clip there turns the
            clamped garbage x0 into exploding gradients (seen on Push-T).
        guidance_scale: classifier-free guidance weight of the teacher, or ``None``.
        seed: seed of the noise and interval draws.

    >>> TrajectoryConfig(nfe=2).teacher_nfe
    20
    >>> TrajectoryConfig(mode="ode")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: mode: expected one of ['rollout', 'teacher_forced'], got 'ode'
    """

    nfe: int = 4
    positions: tuple[int, ...] | None = None
    solver: str = "dpmpp_2m"
    teacher_nfe: int = 20
    clipped_eps: bool = True
    mode: str = "rollout"
    step_weight: float = 0.0
    straight_through: bool = False
    guidance_scale: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        check_int("nfe", self.nfe, low=1)
        check_positions(self)
        if self.solver in STOCHASTIC:
            raise InvalidValue(
                "solver", f"a deterministic ODE solver among {sorted(SOLVERS)}", repr(self.solver)
            )
        check_choice("solver", self.solver, ("dpmpp_2m", "ddim"))
        check_int("teacher_nfe", self.teacher_nfe, low=1)
        if not isinstance(self.clipped_eps, bool):
            raise InvalidType("clipped_eps", "a bool", type(self.clipped_eps).__name__)
        check_choice("mode", self.mode, MODES)
        check_real("step_weight", self.step_weight, low=0)
        if not isinstance(self.straight_through, bool):
            raise InvalidType("straight_through", "a bool", type(self.straight_through).__name__)
        check_real("guidance_scale", self.guidance_scale, optional=True)
        check_int("seed", self.seed, low=0)

    def grid(self, schedule: Schedule) -> list[int]:
        """The teacher's solve positions, largest first (the endpoint 0 not included).

        >>> TrajectoryConfig(teacher_nfe=4).grid(DiscreteSchedule.make(100))
        [100, 75, 50, 25]
        """
        return list(schedule.sampling_positions(min(self.teacher_nfe, schedule.num_steps), 1))

    def resolve(self, schedule: Schedule) -> TrajectoryConfig:
        """A copy with ``positions`` filled in; checks that they lie on the teacher's grid.

        >>> TrajectoryConfig(nfe=3, positions=(100, 67, 34)).resolve(DiscreteSchedule.make(100))
        Traceback (most recent call last):
        ...
        policyprune.errors.InvalidValue: positions: expected positions on the teacher's grid \
(teacher_nfe=20: 100, 95, ..., 5), got (100, 67, 34)
        """
        positions = self.positions
        grid = self.grid(schedule)
        if positions is None:
            positions = tuple(default_positions(grid, self.nfe, schedule))
        if any(p not in grid for p in positions):
            shown = ", ".join(map(str, grid[:2])) + (f", ..., {grid[-1]}" if len(grid) > 2 else "")
            raise InvalidValue(
                "positions",
                f"positions on the teacher's grid (teacher_nfe={self.teacher_nfe}: {shown})",
                repr(tuple(positions)),
            )
        return dataclasses.replace(self, positions=tuple(positions))


class TrajectoryDistiller:
    """Trajectory distillation of a K-step DDIM ``student`` (module docstring).

    Args:
        teacher: the frozen diffusion policy (eval mode during its calls, no gradients).
        student: the network to train (the pruned student, initialised from the teacher).
        schedule: the teacher's :class:`DiscreteSchedule`.
        adapter: the family adapter; ``None``: looked up from the teacher.
        config: :class:`TrajectoryConfig`.
        uncond: with ``guidance_scale``: ``uncond(cond) -> cond``, the unconditional cond.

    Batches are ``{"action": (B, *action_shape), "cond": {...}}`` (the actions give only the
    shape, device and dtype), optionally with ``"noise"`` and ``"trajectory"`` from
    :meth:`trajectories`; without them :meth:`loss` solves the teacher's ODE itself.

    The user's loop::

        d = TrajectoryDistiller(teacher, student, schedule, config=TrajectoryConfig(nfe=4))
        opt = torch.optim.AdamW(student.parameters(), 1e-4)
        for batch in loader:            # or batches of a bank made with d.trajectories
            opt.zero_grad(); d.loss(batch).backward(); opt.step()
        d.save("runs/traj", opt); actions = d.sampler().sample(cond)

    >>> import copy
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> t = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> TrajectoryDistiller(t, copy.deepcopy(t), DiscreteSchedule.make(100)).sampler().positions
    [95, 70, 45, 20]
    """

    def __init__(
        self,
        teacher: nn.Module,
        student: nn.Module,
        schedule: Schedule,
        adapter: Adapter | None = None,
        config: TrajectoryConfig | None = None,
        *,
        uncond: Callable[[Conditioning], Conditioning] | None = None,
    ) -> None:
        if isinstance(adapter, (TrajectoryConfig, DistillConfig, DistributionMatchingConfig)):
            raise InvalidType(
                "adapter",
                "an Adapter or None (pass the config as config=...)",
                type(adapter).__name__,
            )
        config = TrajectoryConfig() if config is None else config
        check_type("config", config, TrajectoryConfig, "a TrajectoryConfig")
        if not isinstance(schedule, DiscreteSchedule):
            raise InvalidType(
                "schedule",
                "a DiscreteSchedule",
                type(schedule).__name__,
                "trajectory distillation steps the student with DDIM (discrete DDPM schedules "
                "only for now; EDM / flow teachers: ConsistencyDistiller)",
            )
        check_type("teacher", teacher, nn.Module, "an nn.Module")
        check_type("student", student, nn.Module, "an nn.Module")
        if student is teacher:
            raise InvalidValue(
                "student",
                "a separate copy of the teacher (copy.deepcopy(teacher))",
                "the teacher itself",
            )
        if world_size() > 1 and not isinstance(student, nn.parallel.DistributedDataParallel):
            warnings.warn(
                "TrajectoryDistiller: several processes but the student is not wrapped in "
                "DistributedDataParallel: its gradients will not be averaged",
                stacklevel=2,
            )
        self.adapter = get_adapter(teacher) if adapter is None else adapter
        check_kinds(self.adapter, schedule)
        check_uncond(config.guidance_scale, uncond)
        self.user_config = config
        self.config = config.resolve(schedule)
        self.teacher, self.student, self.schedule, self.uncond = teacher, student, schedule, uncond
        self.solver = get_solver(config.solver, schedule, clipped_eps=config.clipped_eps)
        self.grid = config.grid(schedule)
        self._path = [*self.grid, 0]
        #: index in the trajectory of each student position, then of the endpoint
        self._index = [self._path.index(p) for p in (*self.config.positions, 0)]  # type: ignore[misc]
        self.draws = 0  # loss() / trajectories() calls: the random stream's counter
        #: detached parts of the last :meth:`loss`: ``endpoint`` and (rollout) ``steps``
        self.last: dict[str, Tensor] = {}
        self._seeds = SeededGenerators(SEED_MULTIPLIERS)

    # ---- helpers -----------------------------------------------------------------------------
    def _rng(self, device: torch.device) -> torch.Generator:
        gen = self._seeds(device, self.config.seed, self.draws)
        self.draws += 1
        return gen

    def sampler(self) -> DDIMSampler:
        """The student's deterministic DDIM sampler at its positions (exportable)."""
        return DDIMSampler(
            self.student,
            self.adapter,
            self.schedule,
            self.config.nfe,
            clipped_eps=self.config.clipped_eps,
            positions=list(self.config.positions),  # type: ignore[arg-type]
        )

    # ---- the teacher's trajectories ----------------------------------------------------------
    @torch.no_grad()
    def trajectories(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """``batch`` with ``"noise"`` (B, *A) drawn here and ``"trajectory"``
        (B, len(grid) + 1, *A): the teacher's ODE states at every grid position, from the
        scaled noise at the first to the sample at the last (no gradients)."""
        x_data, cond = check_batch(batch)
        rng = self._rng(x_data.device)
        z = torch.randn(x_data.shape, generator=rng, device=x_data.device, dtype=x_data.dtype)
        fn = teacher_denoiser(
            self.adapter, self.schedule, self.teacher, cond, self.config.guidance_scale, self.uncond
        )
        x = z * self.schedule.init_noise_scale(self.grid[0])
        states = [x]
        with eval_mode(self.teacher):
            states += self.solver.solve_states(fn, self.schedule, x, self._path)
        return {**batch, "noise": z, "trajectory": torch.stack(states, 1)}

    # ---- the loss ----------------------------------------------------------------------------
    def _student_step(
        self, x: Tensor, n_from: Any, n_to: Any, denoise: Callable[..., Tensor]
    ) -> tuple[Tensor, Tensor | float]:
        """One DDIM step of the student (clamp as configured) and its x0 coefficient
        ``c = a_to - b_to a_from / b_from`` (the state's sensitivity to the x0 estimate)."""
        s = self.schedule
        clip = None
        if self.config.straight_through and s.clip_sample is not None:
            lim = s.clip_sample
            clip = lambda v: _ClampStraightThrough.apply(v, lim)  # noqa: E731
        x0, eps = s.predict(denoise(x, n_from), x, n_from, self.config.clipped_eps, clip=clip)
        sa, sb = s._noise_coeffs(n_from, x)
        a, b = s._noise_coeffs(n_to, x)
        return a * x0 + b * eps, a - b * sa / sb

    def loss(self, batch: Mapping[str, Any]) -> Tensor:
        """The regression loss onto the teacher's trajectory (one scalar, student graph only)."""
        x_data, cond = check_batch(batch)
        if "trajectory" not in batch:
            batch = self.trajectories(batch)
        traj = batch["trajectory"]
        want = (x_data.shape[0], len(self._path), *x_data.shape[1:])
        if not isinstance(traj, Tensor) or tuple(traj.shape) != want:
            got = tuple(traj.shape) if isinstance(traj, Tensor) else type(traj).__name__
            raise InvalidValue(
                "batch['trajectory']",
                f"shape {want} (the teacher's states on this distiller's {len(self.grid)}-point "
                f"grid: make it with the same teacher_nfe)",
                repr(got),
            )
        rng = self._rng(x_data.device)
        denoise = network_denoiser(self.adapter, self.schedule, self.student, cond, "student")
        idx, pos = self._index, [*self.config.positions, 0]  # type: ignore[misc]
        dims = tuple(range(1, x_data.ndim))
        if self.config.mode == "teacher_forced":
            b = x_data.shape[0]
            k = torch.randint(0, len(idx) - 1, (b,), generator=rng, device=x_data.device)
            src = torch.as_tensor(idx, device=x_data.device)[k]
            dst = torch.as_tensor(idx, device=x_data.device)[k + 1]
            ar = torch.arange(b, device=x_data.device)
            n_from = torch.as_tensor(pos, device=x_data.device)[k]
            n_to = torch.as_tensor(pos, device=x_data.device)[k + 1]
            x_next, c = self._student_step(traj[ar, src], n_from, n_to, denoise)
            err = ((x_next - traj[ar, dst]) / c).pow(2).mean(dim=dims)  # (B,)
            total = err.mean()
            self.last = {"endpoint": total.detach()}
            return total
        # the sampler's own start: the noise scaled for its first position (which need not be
        # the grid's first: the endpoint target is a function of the noise either way)
        x = (
            batch["noise"] * self.schedule.init_noise_scale(pos[0])
            if "noise" in batch
            else traj[:, 0]
        )
        steps: list[Tensor] = []
        for i in range(len(idx) - 1):
            x, c = self._student_step(x, pos[i], pos[i + 1], denoise)
            steps.append(((x - traj[:, idx[i + 1]]) / c).pow(2).mean())
        endpoint, inner = steps[-1], steps[:-1]
        w = self.config.step_weight
        total = endpoint
        if inner and w > 0:
            total = (endpoint + w * torch.stack(inner).sum()) / (1 + w * len(inner))
        self.last = {"endpoint": endpoint.detach()}
        if inner:
            self.last["steps"] = torch.stack(inner).detach()
        return total

    # ---- state -------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """``{"student": ..., "meta": {format, draws, config}}`` (tensors and plain JSON)."""
        return {
            "student": self.student.state_dict(),
            "meta": {"format": FORMAT, "draws": self.draws, "config": self.user_config.to_dict()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output (strict for the student)."""
        missing = [k for k in ("student", "meta") if k not in state]
        if missing:
            raise InvalidValue("state", f"keys {missing} present", repr(sorted(state)))
        meta = state["meta"]
        if meta.get("format") != FORMAT:
            raise InvalidValue("state['meta']['format']", repr(FORMAT), repr(meta.get("format")))
        if meta.get("config") != self.user_config.to_dict():
            warnings.warn("loading a trajectory state saved with a different config", stacklevel=2)
        draws = check_int("state['meta']['draws']", meta.get("draws"), low=0)
        self.student.load_state_dict(state["student"])
        self.draws = int(draws)  # type: ignore[arg-type]

    def save(self, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Write the student, counter and config (and the optimizer) to the checkpoint
        directory ``path`` (atomic, no pickle)."""
        save_distiller(self, path, optimizer)

    def load(self, path: str | os.PathLike, optimizer: torch.optim.Optimizer | None = None) -> None:
        """Restore :meth:`save`'s directory (or a ``fit`` checkpoint with
        ``state={"distiller": d}``)."""
        load_distiller(self, path, optimizer)


__all__ = ["MODES", "TrajectoryConfig", "TrajectoryDistiller", "default_positions"]
