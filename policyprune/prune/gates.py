"""Learnable N:M depth gates: Gumbel-softmax over each run's C(M, N) keep-masks.

For every N:M run (see :mod:`policyprune.prune.scheme`) the :class:`GateSet` holds one logit per
keep-mask. A block's output becomes ``x + m * (block(x) - x)``: with ``m = 0`` the block is the
identity. Gates are applied with forward hooks on the blocks the adapter names, so the user's
model is not forked. The :class:`GateSet` is one submodule, ``policy.prune_gates``: its logits
are in ``policy.parameters()`` (the optimizer, DDP) and in ``policy.state_dict()`` under
``prune_gates.*`` while gates are attached; the model's own keys are unchanged, and
:func:`remove_gates` removes the submodule and the hooks again.

* training: ``F.gumbel_softmax(logits * scaling, tau, hard=True)``, one draw per sample of the
  batch and per denoiser call; straight-through, so the logits get gradients;
* eval: the argmax mask, deterministically, so evaluating the gated model in eval mode is
  evaluating the model :func:`policyprune.finalize` will keep.

Initialisation (the sign convention): with p_i the normalised importance of block i inside its
run, the logit of mask c is ``sum_{i kept by c} p_i``. A more important block therefore raises the
logit of every mask that keeps it.

Example:
    >>> import torch
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
    ...     cond_dim=10, n_layer=4, n_head=2, n_emb=32, obs_as_cond=True, causal_attn=True)
    >>> gates = insert_gates(m, PruneConfig(scheme="2:4"))
    >>> [tuple(l.shape) for l in gates.logits]
    [(6,)]
    >>> opt = torch.optim.AdamW(gates.param_groups(lr=1e-4))
    >>> _ = remove_gates(m)
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..adapter import (
    Adapter,
    DenoiserInputs,
    check_uniform_blocks,
    get_adapter,
    get_submodule,
)
from ..errors import (
    InvalidType,
    InvalidValue,
    ValidationError,
    check_choice,
    check_int,
    check_real,
    check_type,
)
from ..inputs import check_example_inputs
from .scheme import NMRun, SchemeLike, parse_runs, plan_scheme
from .scoring import METHODS, normalize_scores, score_blocks

GATES_ATTR = "prune_gates"


@dataclass(frozen=True)
class PruneConfig:
    """How to prune: the N:M scheme and the gate schedule.

    Args:
        scheme: ``"2:8"``, ``"D4/2-4"``, ``[(1, 4), (1, 4)]`` or a dict per block group.
        groups: block groups to prune (default: all, or the keys of a dict scheme).
        score_method: importance used to initialise the gates (``svd`` by default).
        tau: Gumbel-softmax temperature annealed from ``tau[0]`` to ``tau[1]``.
        scaling: logit multiplier annealed from ``scaling[0]`` to ``scaling[1]`` (constant by
            default: 100, sharpening the score-initialised prior).
        gate_lr_mult: gate learning rate relative to the base rate.
        anneal: ``"linear"`` or ``"cosine"`` interpolation of tau and scaling over progress.

    >>> PruneConfig(scheme="5:4")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: scheme '5:4': N must be <= M, got N=5, M=4
    >>> PruneConfig(tau=(float("inf"), 0.1))
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: tau: expected (start, end) of finite floats > 0, got (inf, 0.1)
    """

    scheme: SchemeLike = "2:4"
    groups: Sequence[str] | None = None
    score_method: str = "svd"
    tau: tuple[float, float] = (4.0, 0.1)
    scaling: tuple[float, float] = (100.0, 100.0)
    gate_lr_mult: float = 10.0
    anneal: str = "linear"
    score_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        scheme = self.scheme
        check_type("scheme", scheme, (str, list, tuple, Mapping), "a scheme like '2:8'")
        specs = scheme.items() if isinstance(scheme, Mapping) else [(None, scheme)]
        for group, spec in specs:
            name = "scheme" if group is None else f"scheme[{group!r}]"
            if group is not None:
                check_type("scheme", group, str, "block group names (str) as keys")
            if isinstance(spec, (list, tuple)):
                for pair in spec:
                    if isinstance(pair, (list, tuple)) and len(pair) == 2:
                        check_int(f"{name} N", pair[0], low=1)
                        check_int(f"{name} M", pair[1], low=1)
            try:
                parse_runs(spec)
            except ValidationError:
                raise
            except ValueError as err:
                raise InvalidValue(name, "an N:M scheme", repr(spec), message=str(err)) from None
            except TypeError as err:
                raise InvalidType(name, "an N:M scheme", repr(spec), message=str(err)) from None
        if self.groups is not None:
            check_type("groups", self.groups, (list, tuple), "a list of block group names")
            for g in self.groups:
                check_type("groups", g, str, "block group names (str)")
        check_choice("score_method", self.score_method, METHODS)
        for name in ("tau", "scaling"):
            pair, expected = getattr(self, name), "(start, end) of finite floats > 0"
            check_type(name, pair, (list, tuple), expected)
            if len(pair) != 2:
                raise InvalidValue(name, expected, repr(pair))
            for v in pair:
                try:
                    check_real(name, v, low=0, low_open=True)
                except InvalidType:
                    raise InvalidType(name, expected, repr(pair)) from None
                except InvalidValue:
                    raise InvalidValue(name, expected, repr(pair)) from None
        check_real("gate_lr_mult", self.gate_lr_mult, low=0, low_open=True)
        check_choice("anneal", self.anneal, ("linear", "cosine"))
        check_type("score_kwargs", self.score_kwargs, Mapping, "a dict of keyword arguments")


def _interp(start: float, end: float, progress: float, kind: str) -> float:
    w = progress if kind == "linear" else 0.5 * (1.0 - math.cos(math.pi * progress))
    return start + (end - start) * w


class GateSet(nn.Module):
    """The learnable gates of one policy; attached to it as the submodule ``prune_gates``.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> _ = torch.manual_seed(0)  # the SVD-initialised argmax below depends on the weights
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> gates = insert_gates(m, PruneConfig(scheme="2:4"))
    >>> gates.step(0.5); round(gates.tau, 3)
    2.05
    >>> [mask.tolist() for mask in gates.best_masks()]  # SVD-initialised argmax
    [[0.0, 1.0, 1.0, 0.0]]
    """

    def __init__(
        self,
        runs: Sequence[NMRun],
        block_paths: Mapping[tuple[str, int], str],
        init_logits: Sequence[Tensor],
        config: PruneConfig,
        adapter_name: str,
        scores: Mapping[str, float],
    ) -> None:
        super().__init__()
        self.runs = list(runs)
        self.block_paths = dict(block_paths)
        self.config = config
        self.adapter_name = adapter_name
        self.scores = dict(scores)
        self.logits = nn.ParameterList([nn.Parameter(lg.clone().float()) for lg in init_logits])
        for i, run in enumerate(self.runs):
            self.register_buffer(f"masks_{i}", run.masks(), persistent=False)  # (C, M)
        # Progress is state: a resumed run continues the anneal where it stopped.
        self.register_buffer("progress", torch.zeros(()))
        self._override: list[Tensor] | None = None
        # Per run: the masks (B, M) of the pass in flight (None: draw at the run's next block)
        # and the position of the run's block entered last. Entering a position <= that one
        # starts a new pass through the run, so masks are redrawn per pass whichever module the
        # model calls first (see _enter_hook).
        self._current: list[Tensor | None] = [None] * len(self.runs)
        self._last: list[int] = [-1] * len(self.runs)
        self._fired: set[tuple[int, int]] = set()  # (run, position) of blocks whose hook ran
        self._handles: list[Any] = []
        self._check_handles: list[Any] = []
        self._checking = False
        self._policy_ref: weakref.ReferenceType[nn.Module] | None = None
        #: The adapter the hooks were attached with (set by :meth:`attach`).
        self.adapter: Adapter | None = None
        #: The example inputs given to :func:`insert_gates` (``None`` when none were given).
        self.example_inputs: DenoiserInputs | None = None

    # ---- schedule -------------------------------------------------------------------------
    @property
    def tau(self) -> float:
        """Current Gumbel-softmax temperature."""
        return _interp(*self.config.tau, float(self.progress), self.config.anneal)

    @property
    def scaling(self) -> float:
        """Current logit multiplier."""
        return _interp(*self.config.scaling, float(self.progress), self.config.anneal)

    def step(self, progress: float) -> None:
        """Set training progress in [0, 1]; tau and scaling follow it."""
        if not 0.0 <= progress <= 1.0:
            raise ValueError(f"progress: expected a value in [0, 1], got {progress}")
        self.progress.fill_(progress)

    def mask_table(self, i: int) -> Tensor:
        """The (C, M) keep-mask table of run ``i``."""
        return getattr(self, f"masks_{i}")

    # ---- masks ----------------------------------------------------------------------------
    def best_choice(self) -> list[int]:
        """Index of the highest-logit mask of each run."""
        return [int(lg.detach().argmax()) for lg in self.logits]

    def best_masks(self) -> list[Tensor]:
        """The argmax keep-mask (M,) of each run."""
        return [self.mask_table(i)[c] for i, c in enumerate(self.best_choice())]

    def probabilities(self) -> list[Tensor]:
        """Softmax over masks of ``logits * scaling / tau`` at the current progress."""
        return [torch.softmax(lg.detach() * self.scaling / self.tau, dim=0) for lg in self.logits]

    def draw_run(self, i: int, batch: int) -> Tensor:
        """Per-sample block masks (B, M) of run ``i`` for one pass: the forced masks, a
        Gumbel-softmax draw (training) or the argmax mask (eval).

        Runs are drawn independently, so drawing them one at a time (as the hooks do, each at
        its run's first block) has the same distribution as drawing them together.
        """
        if self._override is not None:
            return self._override[i].expand(batch, -1)
        logit = self.logits[i]
        table = self.mask_table(i).to(logit.dtype)  # (C, M)
        if self.training:
            scaled = (logit * self.scaling).expand(batch, -1)  # (B, C)
            onehot = F.gumbel_softmax(scaled, tau=self.tau, hard=True)  # (B, C)
        else:
            onehot = F.one_hot(logit.detach().argmax(), table.shape[0]).to(table.dtype)
            onehot = onehot.expand(batch, -1)  # (B, C)
        return onehot @ table  # (B, M), straight-through gradient to the logits

    def sample_masks(self, batch: int) -> list[Tensor]:
        """Per-sample block masks (B, M) of every run for one denoiser call."""
        return [self.draw_run(i, batch) for i in range(len(self.runs))]

    @contextmanager
    def forced(self, masks: str | Sequence[Tensor | Sequence[float]]) -> Iterator[None]:
        """Force masks: ``"all"`` keeps every block; or one (M,) 0/1 mask per run."""
        if masks == "all":
            forced = [torch.ones(run.m) for run in self.runs]
        else:
            if isinstance(masks, str) or len(masks) != len(self.runs):
                raise ValueError(
                    f"masks: expected 'all' or {len(self.runs)} masks (one per run), got {masks!r}"
                )
            forced = [torch.as_tensor(m, dtype=torch.float32) for m in masks]
            for run, m in zip(self.runs, forced):
                if m.shape != (run.m,):
                    raise ValueError(
                        f"mask for {run.key}: expected shape ({run.m},), got {tuple(m.shape)}"
                    )
        previous, self._override = self._override, forced
        self._reset_passes()  # the next block uses the forced masks, not a draw in flight
        try:
            yield
        finally:
            self._override = previous
            self._reset_passes()

    # ---- hooks ----------------------------------------------------------------------------
    def _reset_passes(self, *_: Any) -> None:
        # Every run draws afresh at its next block (called when the denoiser module is entered).
        self._current = [None] * len(self.runs)
        self._last = [-1] * len(self.runs)

    def _enter_hook(self, run_index: int, position: int):
        # The redraw does not hang on the denoiser module's forward (upstream MoDE's loss calls
        # `inner_model` directly, pi0 calls `expert.model.forward(...)`): re-entering a run at or
        # before its last position means a new pass through it, so its masks are drawn again.
        def hook(module: nn.Module, args: tuple) -> None:
            self._fired.add((run_index, position))
            if position <= self._last[run_index]:
                self._current[run_index] = None
            self._last[run_index] = position

        return hook

    def _gate_hook(self, run_index: int, position: int, adapter: Adapter, path: str):
        def hook(module: nn.Module, args: tuple, kwargs: dict, out: Any) -> Any:
            x = adapter.block_identity(args, kwargs)
            y = out[0] if isinstance(out, tuple) else out
            if isinstance(x, Tensor) and isinstance(y, Tensor) and y.shape != x.shape:
                raise InvalidValue(
                    path,
                    "a block whose output has its input's shape (a gated block is bypassed by "
                    "returning its input)",
                    f"input {tuple(x.shape)} -> output {tuple(y.shape)}",
                    "gate only blocks that map the residual stream to itself",
                )
            masks = self._current[run_index]
            if masks is None or masks.shape[0] != x.shape[0]:
                masks = self._current[run_index] = self.draw_run(run_index, x.shape[0])
            m = masks[:, position].to(x.device)  # (B,)
            if isinstance(out, tuple):
                return (adapter.apply_block_mask(x, y, m), *out[1:])
            return adapter.apply_block_mask(x, out, m)

        return hook

    def gated_paths(self) -> list[str]:
        """Module paths of the gated blocks, run by run."""
        return [self.block_paths[(run.group, idx)] for run in self.runs for idx in run.indices]

    def check_blocks_called(self, policy: nn.Module, during: str) -> None:
        """Raise when a gated block's hooks did not fire since the last reset of the record.

        A forward that never calls a block's own ``__call__`` (a fused layer loop calling the
        blocks' submodules, or ``block.forward(...)`` called directly) would make gating it a
        silent no-op.
        """
        missing = [
            self.block_paths[(run.group, idx)]
            for i, run in enumerate(self.runs)
            for pos, idx in enumerate(run.indices)
            if (i, pos) not in self._fired
        ]
        if not missing:
            return
        name = type(policy).__name__
        raise InvalidValue(
            "policy",
            "a model whose forward calls every gated block through the block's own __call__",
            f"{during} ran without calling {missing}",
            message=(
                f"policy: gating {name}'s blocks would have no effect: {during} ran without "
                f"calling {missing} (their forward hooks did not fire: the model calls the "
                "blocks' submodules or `.forward` directly, e.g. a fused layer loop). Gates act "
                "through forward hooks on the blocks the adapter names: point the adapter's "
                "block_groups at modules the forward calls, or pass check=False to "
                "insert_gates if these blocks are skipped on purpose"
            ),
        )

    def _arm_call_check(self, policy: nn.Module) -> None:
        # The first training-mode call of the policy checks that every gated block ran. Each
        # DDP rank runs the same model code, so every rank decides alike without a collective.
        def pre(module: nn.Module, args: tuple) -> None:
            if module.training:
                self._fired.clear()
                self._checking = True

        def post(module: nn.Module, args: tuple, out: Any) -> None:
            if not self._checking:
                return
            self._checking = False
            self.check_blocks_called(
                policy, f"the first training-mode forward of {type(policy).__name__}"
            )
            for h in self._check_handles:  # passed: the check costs nothing from here on
                h.remove()
            self._check_handles.clear()

        self._check_handles += [
            policy.register_forward_pre_hook(pre),
            policy.register_forward_hook(post),
        ]

    def attach(
        self, policy: nn.Module, adapter: Adapter, *, check_first_training_call: bool = False
    ) -> None:
        """Register the hooks on ``policy``'s blocks (called by :func:`insert_gates`).

        Masks are redrawn at each call of ``adapter.denoiser_module(policy)`` and whenever a
        run's blocks are entered again (a new pass), so a model that bypasses the denoiser
        module's ``__call__`` still gets fresh masks per pass.
        """
        self._policy_ref = weakref.ref(policy)
        self.adapter = adapter
        denoiser = adapter.denoiser_module(policy)
        self._handles.append(denoiser.register_forward_pre_hook(self._reset_passes))
        # The tied blocks of a pruning unit (Adapter.pruning_unit) share their unit's gate.
        members = {
            (g.name, b.index): b.paths for g in adapter.block_groups(policy) for b in g.blocks
        }
        for i, run in enumerate(self.runs):
            for pos, idx in enumerate(run.indices):
                path = self.block_paths[(run.group, idx)]
                block = get_submodule(policy, path)
                self._handles.append(block.register_forward_pre_hook(self._enter_hook(i, pos)))
                for member in members.get((run.group, idx), (path,)):
                    self._handles.append(
                        get_submodule(policy, member).register_forward_hook(
                            self._gate_hook(i, pos, adapter, member), with_kwargs=True
                        )
                    )
        if check_first_training_call:
            self._arm_call_check(policy)

    def detach_hooks(self) -> None:
        """Remove every hook this gate set registered."""
        for h in [*self._handles, *self._check_handles]:
            h.remove()
        self._handles.clear()
        self._check_handles.clear()
        self._checking = False
        self._reset_passes()

    # ---- optimisation ---------------------------------------------------------------------
    def param_groups(
        self,
        lr: float,
        weight_decay: float = 0.0,
        model_params: Sequence[nn.Parameter] | None = None,
    ) -> list[dict[str, Any]]:
        """Optimizer groups: the model's parameters, then the gates' (lr x ``gate_lr_mult``,
        no weight decay). Build the optimizer from these *after* :func:`insert_gates`."""
        gate_ids = {id(p) for p in self.parameters()}
        if model_params is None:
            policy = self._policy_ref() if self._policy_ref is not None else None
            model_params = [] if policy is None else list(policy.parameters())
        rest = [p for p in model_params if id(p) not in gate_ids and p.requires_grad]
        groups: list[dict[str, Any]] = []
        if rest:
            groups.append({"params": rest, "lr": lr, "weight_decay": weight_decay})
        groups.append(
            {
                "params": list(self.parameters()),
                "lr": lr * self.config.gate_lr_mult,
                "weight_decay": 0.0,
                "name": "prune_gates",
            }
        )
        return groups


def init_logits(
    runs: Sequence[NMRun], paths: Mapping[tuple[str, int], str], scores: Mapping[str, float]
) -> list[Tensor]:
    """Logit of each mask = sum of the normalised scores of the blocks it keeps (per run)."""
    logits = []
    for run in runs:
        run_paths = [paths[(run.group, i)] for i in run.indices]
        p = torch.tensor(normalize_scores(scores, run_paths), dtype=torch.float64)  # (M,)
        logits.append((run.masks().double() @ p).float())  # (C,)
    return logits


def _known_inputs(adapter: Adapter, policy: nn.Module) -> DenoiserInputs | None:
    # The adapter's example inputs, or None when it cannot build them (the generic fallback).
    try:
        with torch.random.fork_rng(devices=[]):
            return adapter.example_inputs(
                policy, batch=1, generator=torch.Generator().manual_seed(0)
            )
    except NotImplementedError:
        return None


def _check_forward(
    policy: nn.Module, adapter: Adapter, gates: GateSet, inputs: DenoiserInputs
) -> None:
    # One eval-mode, no-grad denoiser call with every block kept: the hooks of every gated
    # block must fire. Modes and the caller's RNG are restored, so nothing observable changes.
    modes = {m: m.training for m in policy.modules()}
    gates._fired.clear()
    try:
        policy.eval()
        with torch.no_grad(), torch.random.fork_rng(devices=[]), gates.forced("all"):
            adapter.denoise(policy, inputs.sample, inputs.t, inputs.cond)
    finally:
        for module, training in modes.items():
            module.training = training
        gates._reset_passes()
    gates.check_blocks_called(policy, f"a forward of {type(policy).__name__} on example inputs")


def insert_gates(
    policy: nn.Module,
    config: PruneConfig,
    adapter: Adapter | str | None = None,
    scores: Mapping[str, float] | None = None,
    *,
    example_inputs: DenoiserInputs | None = None,
    check: bool = True,
) -> GateSet:
    """Attach a :class:`GateSet` to ``policy`` (as ``policy.prune_gates``) and return it.

    Scores default to ``score_blocks(policy, adapter, config.score_method)``; unknown block
    paths in a given ``scores`` are an error. Blocks of one group must share their widths
    (:func:`policyprune.adapter.check_uniform_blocks`).

    With ``check`` (the default), gating is verified to reach the blocks: when inputs are known
    (``example_inputs``, else the adapter's own) one eval-mode forward runs now and raises if a
    gated block's hooks did not fire (a forward that calls the blocks' submodules or
    ``.forward`` directly would make gating a silent no-op); the first training-mode call of
    ``policy`` checks the same again. On any error the policy is left without gates.

    Args:
        example_inputs: one denoiser call's inputs (:class:`policyprune.DenoiserInputs`), for
            models whose adapter cannot build them (the generic fallback); kept as
            ``gates.example_inputs``.
        check: set False to skip the forward checks (blocks skipped on purpose, LayerDrop).

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> gates = insert_gates(m, PruneConfig(scheme="1:2"))
    >>> m.prune_gates is gates, len(gates.runs)
    (True, 2)
    """
    if not isinstance(config, PruneConfig):
        raise TypeError(f"config: expected a PruneConfig, got {type(config).__name__}")
    if example_inputs is not None:
        example_inputs = check_example_inputs(example_inputs)
    check_type("check", check, bool, "True or False")
    if isinstance(getattr(policy, GATES_ATTR, None), GateSet):
        raise ValueError(
            f"{type(policy).__name__} already has gates (policy.{GATES_ATTR}); call "
            "remove_gates(policy) or finalize(policy) first"
        )
    adapter = adapter if isinstance(adapter, Adapter) else get_adapter(adapter or policy)
    groups = adapter.block_groups(policy)
    runs = plan_scheme(config.scheme, groups, config.groups)
    gated = {r.group for r in runs}
    for group in groups:  # a stack whose widths change cannot have a block bypassed
        if group.name in gated:
            check_uniform_blocks(policy, group, adapter)
    paths = {(g.name, b.index): b.path for g in groups for b in g.blocks}
    if scores is None:
        scores = score_blocks(
            policy,
            adapter,
            config.score_method,
            groups=sorted(gated),
            **dict(config.score_kwargs),
        )
    else:
        unknown = sorted(set(scores) - set(paths.values()))
        if unknown:
            raise ValueError(
                f"scores: unknown block paths {unknown}; this model's blocks are "
                f"{sorted(paths.values())}"
            )
    gates = GateSet(runs, paths, init_logits(runs, paths, scores), config, adapter.name, scores)
    gates.example_inputs = example_inputs
    device = next(iter(policy.parameters()), torch.zeros(())).device
    gates.to(device)
    gates.train(policy.training)
    policy.add_module(GATES_ATTR, gates)
    gates.attach(policy, adapter, check_first_training_call=check)
    if check:
        try:
            inputs = (
                example_inputs if example_inputs is not None else _known_inputs(adapter, policy)
            )
            if inputs is not None:
                _check_forward(policy, adapter, gates, inputs)
        except BaseException:
            remove_gates(policy)  # an error leaves the policy as it was
            raise
    return gates


def get_gates(policy: nn.Module) -> GateSet:
    """The policy's :class:`GateSet`, or a clear error when it has none."""
    gates = getattr(policy, GATES_ATTR, None)
    if not isinstance(gates, GateSet):
        raise ValueError(
            f"{type(policy).__name__} has no gates (expected policy.{GATES_ATTR}, a GateSet); "
            "call insert_gates first (finalize also removes them, so it cannot run twice)"
        )
    return gates


def remove_gates(policy: nn.Module) -> GateSet:
    """Detach the hooks and the submodule: the policy is exactly the original module again.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> keys = list(m.state_dict())
    >>> _ = insert_gates(m, PruneConfig(scheme="1:2"))
    >>> _ = remove_gates(m)
    >>> list(m.state_dict()) == keys
    True
    """
    gates = get_gates(policy)
    gates.detach_hooks()
    delattr(policy, GATES_ATTR)
    return gates
