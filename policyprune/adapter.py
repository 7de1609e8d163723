"""The adapter layer: what the generic code needs to know about one model family.

An :class:`Adapter` answers four questions about a policy, structurally (attribute names, types,
shapes) so that an upstream instance of the same architecture matches without importing its code:

a. where the repeated transformer blocks are (ordered :class:`BlockGroup` s of :class:`Block` s)
   and how a block is bypassed (the identity: its residual-stream input);
b. which weight matrices of a block an importance score reads (packed q/k/v sliced apart);
c. how one denoiser call is made from ``(noisy_action, t_or_sigma, conditioning)`` and how to
   build example inputs of the right shapes;
d. how blocks are removed physically while keeping the module consistent;
e. whether blocks are tied in units that must be kept or dropped together
   (:meth:`Adapter.pruning_unit`, e.g. pairs when roles alternate with the block index).

Conditioning is always a ``dict`` of named entries: tensors (batch first) and static Python values
(e.g. MDT-V's ``modality`` string). Export flattens the tensor entries and bakes the static ones.

Example:
    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> model = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
    ...     cond_dim=10, n_layer=2, n_head=2, n_emb=32, obs_as_cond=True, causal_attn=True)
    >>> adapter = get_adapter(model)
    >>> adapter.name, [g.name for g in adapter.block_groups(model)]
    ('dpt', ['decoder'])
"""

from __future__ import annotations

import functools
import importlib.metadata
import itertools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor, nn

from .errors import InvalidType, InvalidValue, check_int

Conditioning = dict[str, Any]
TimeKind = Literal["discrete", "sigma", "flow"]


@dataclass(frozen=True)
class Block:
    """One pruning unit: a repeated block (its module path and its index inside its group), or
    several tied blocks kept or dropped together (``members``: every module path of the unit,
    the first being ``path``; empty for a single block).

    >>> Block("decoder.layers.3", 3).index
    3
    >>> Block("blocks.2", 1, ("blocks.2", "blocks.3")).paths
    ('blocks.2', 'blocks.3')
    """

    path: str
    index: int
    members: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.members and self.members[0] != self.path:
            raise InvalidValue(
                f"block {self.path!r} members", f"a tuple starting with {self.path!r}",
                repr(self.members),
            )

    @property
    def paths(self) -> tuple[str, ...]:
        """Module paths of the blocks this unit gates and removes."""
        return self.members or (self.path,)


@dataclass(frozen=True)
class BlockGroup:
    """An ordered run of pruning units held by one container (``nn.ModuleList``).

    ``name`` is the key schemes and results use (``"decoder"``); ``container`` is the module path
    of the list itself (``"decoder.layers"``); ``unit`` is the number of consecutive blocks in
    each entry of ``blocks`` (1 unless the adapter declares a :meth:`Adapter.pruning_unit`).

    >>> g = BlockGroup("decoder", "decoder.layers", (Block("decoder.layers.0", 0),))
    >>> len(g), g.blocks[0].path, g.unit
    (1, 'decoder.layers.0', 1)
    """

    name: str
    container: str
    blocks: tuple[Block, ...]
    unit: int = 1

    def __len__(self) -> int:
        return len(self.blocks)


def as_units(group: BlockGroup, unit: int) -> BlockGroup:
    """``group`` with every ``unit`` consecutive blocks tied into one :class:`Block`.

    >>> g = BlockGroup("b", "b", tuple(Block(f"b.{i}", i) for i in range(4)))
    >>> [b.paths for b in as_units(g, 2).blocks]
    [('b.0', 'b.1'), ('b.2', 'b.3')]
    """
    check_int(f"pruning unit of block group {group.name!r}", unit, low=1)
    if unit == group.unit:
        return group
    if group.unit != 1:
        raise InvalidValue(
            f"pruning unit of block group {group.name!r}",
            f"the unit it already has ({group.unit})", unit,
        )
    if len(group) % unit:
        raise InvalidValue(
            f"pruning unit of block group {group.name!r}",
            f"a divisor of its {len(group)} blocks", unit,
        )
    units = tuple(
        Block(
            group.blocks[i * unit].path,
            i,
            tuple(b.path for b in group.blocks[i * unit : (i + 1) * unit]),
        )
        for i in range(len(group) // unit)
    )
    return BlockGroup(group.name, group.container, units, unit)


@dataclass
class DenoiserInputs:
    """The arguments of one denoiser call: ``sample`` (B, ...), ``t`` (B,), ``cond`` (a dict).

    >>> inp = DenoiserInputs(torch.zeros(2, 8, 2), torch.tensor([0, 99]), {"cond": torch.zeros(2, 2, 4)})
    >>> inp.sample.shape[0] == inp.t.shape[0]
    True
    """

    sample: Tensor
    t: Tensor
    cond: Conditioning


def get_submodule(root: nn.Module, path: str) -> nn.Module:
    """``root.get_submodule(path)`` with an error that names the missing part."""
    if path == "":
        return root
    try:
        return root.get_submodule(path)
    except AttributeError as err:
        raise ValueError(
            f"module path {path!r}: not found in {type(root).__name__} ({err})"
        ) from None


def split_packed_qkv(weight: Tensor, prefix: str) -> dict[str, Tensor]:
    """Split an ``in_proj_weight`` (3D, D) into its q, k, v row blocks.

    >>> w = torch.arange(12.).reshape(6, 2)
    >>> {k: v.shape for k, v in split_packed_qkv(w, "attn").items()}
    {'attn.q': torch.Size([2, 2]), 'attn.k': torch.Size([2, 2]), 'attn.v': torch.Size([2, 2])}
    """
    if weight.ndim != 2 or weight.shape[0] % 3:
        raise ValueError(
            f"{prefix}.in_proj_weight: expected shape (3*D, D), got {tuple(weight.shape)}"
        )
    q, k, v = weight.chunk(3, dim=0)
    return {f"{prefix}.q": q, f"{prefix}.k": k, f"{prefix}.v": v}


def attention_matrices(attn: nn.Module, prefix: str) -> dict[str, Tensor]:
    """The q/k/v matrices of an attention module, packed (``nn.MultiheadAttention``) or not."""
    if isinstance(attn, nn.MultiheadAttention):
        if attn.in_proj_weight is not None:
            return split_packed_qkv(attn.in_proj_weight, prefix)
        return {
            f"{prefix}.q": attn.q_proj_weight,
            f"{prefix}.k": attn.k_proj_weight,
            f"{prefix}.v": attn.v_proj_weight,
        }
    out: dict[str, Tensor] = {}
    for name, mod in attn.named_children():
        if isinstance(mod, nn.Linear):
            out[f"{prefix}.{name}"] = mod.weight
    return out


def _unit_aware_groups(fn: Callable) -> Callable:
    # Applies the adapter's declared pruning unit to whatever block_groups returns, so every
    # caller (scheme, gates, scores, finalize) sees units without knowing about them.
    @functools.wraps(fn)
    def block_groups(self: Adapter, policy: nn.Module) -> list[BlockGroup]:
        return [as_units(g, self.pruning_unit(policy, g)) for g in fn(self, policy)]

    block_groups._unit_aware = True  # type: ignore[attr-defined]
    return block_groups


def _members(block: Block) -> list[tuple[int, Block]]:
    # (position in the unit, one block of the unit as its own Block, indexed in the raw list)
    n = len(block.paths)
    return [(k, Block(path, block.index * n + k)) for k, path in enumerate(block.paths)]


def _unit_aware_matrices(fn: Callable) -> Callable:
    # A unit's matrices are its members', named "<position>.<name>".
    @functools.wraps(fn)
    def score_matrices(self: Adapter, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        if len(block.paths) == 1:
            return fn(self, policy, block)
        return {
            f"{k}.{name}": w
            for k, member in _members(block)
            for name, w in fn(self, policy, member).items()
        }

    score_matrices._unit_aware = True  # type: ignore[attr-defined]
    return score_matrices


def _unit_aware_weights(fn: Callable) -> Callable:
    @functools.wraps(fn)
    def matrix_weights(
        self: Adapter, policy: nn.Module, block: Block, names: list[str]
    ) -> dict[str, float] | None:
        if len(block.paths) == 1:
            return fn(self, policy, block, names)
        out: dict[str, float] = {}
        for k, member in _members(block):
            own = [n.partition(".")[2] for n in names if n.startswith(f"{k}.")]
            weights = fn(self, policy, member, own) or {}
            out.update({f"{k}.{n}": float(weights.get(n, 1.0)) for n in own})
        return out

    matrix_weights._unit_aware = True  # type: ignore[attr-defined]
    return matrix_weights


def _unit_aware_pairs(fn: Callable) -> Callable:
    @functools.wraps(fn)
    def mlp_pairs(self: Adapter, policy: nn.Module, block: Block) -> list:
        if len(block.paths) == 1:
            return fn(self, policy, block)
        return [pair for _, member in _members(block) for pair in fn(self, policy, member)]

    mlp_pairs._unit_aware = True  # type: ignore[attr-defined]
    return mlp_pairs


_UNIT_AWARE = {
    "block_groups": _unit_aware_groups,
    "score_matrices": _unit_aware_matrices,
    "matrix_weights": _unit_aware_weights,
    "mlp_pairs": _unit_aware_pairs,
}


class Adapter:
    """Base class of family adapters; subclass it and :func:`register_adapter` the subclass.

    This class is the whole contract between the generic code and a model family: the generic
    code calls nothing on an adapter that is not a method or attribute documented here.

    Required: :attr:`name`, :meth:`match`, :meth:`block_groups`, :meth:`score_matrices`,
    :meth:`denoise`. Needed for sampling, export, analysis and the :func:`~policyprune.finalize`
    self-check (or pass ``example_inputs=`` there): :meth:`example_inputs`. The rest have
    defaults that fit any block list whose blocks take the residual stream as their first
    positional argument:

    ====================  ====================================================================
    ``block_identity``    what a bypassed block returns (default: its first positional input)
    ``apply_block_mask``  ``x + m * (out - x)``, batch first
    ``denoiser_module``   the module called once per denoiser call (default: the policy)
    ``pruning_unit``      how many consecutive blocks are kept or dropped together (1)
    ``matrix_weights``    per-matrix weights of the score sum (none)
    ``mlp_pairs``         (up, down) pairs for the optional width stage (none)
    ``prepare_condition`` work done once per action chunk (none); ``denoise_prepared``
    ``action_shape``      from :meth:`example_inputs`
    ``remove_blocks``     rebuild the container without the dropped blocks
    ``on_depth_changed``  update a ``num_layers`` int on the container's parent
    ``active_parameters`` parameters one call reads when fewer than all (MoE; default ``None``)
    ``presets``           named model factories for ``policyprune analyze`` (none)
    ``model_spec``        constructor arguments a save records (none); ``build_model``
    ====================  ====================================================================

    When :meth:`pruning_unit` is more than 1, :meth:`block_groups` returns units (each
    :class:`Block` lists its ``members``), and :meth:`score_matrices`, :meth:`matrix_weights`
    and :meth:`mlp_pairs` are called per member and merged: subclasses write them for one
    block and this class applies the unit.

    >>> class Mine(Adapter):
    ...     name = "mine"
    ...     def match(self, policy): return None if hasattr(policy, "blocks") else "no `blocks`"
    >>> Mine().match(torch.nn.Linear(2, 2))
    'no `blocks`'
    >>> Mine().pruning_unit(torch.nn.Linear(2, 2), None), Mine().presets()
    (1, {})
    """

    name: ClassVar[str] = ""
    #: "discrete" (integer DDPM step index, as DP-T), "sigma" (continuous EDM noise level) or
    #: "flow" (a flow-matching time, float).
    time_kind: ClassVar[TimeKind] = "discrete"

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for attr, wrap in _UNIT_AWARE.items():
            own = cls.__dict__.get(attr)
            if callable(own) and not getattr(own, "_unit_aware", False):
                setattr(cls, attr, wrap(own))

    # ---- (a) discovery -------------------------------------------------------------------
    def match(self, policy: nn.Module) -> str | None:
        """``None`` when the adapter handles ``policy``, else the reason it does not."""
        raise NotImplementedError

    def matches(self, policy: nn.Module) -> bool:
        """True when :meth:`match` finds no reason to refuse ``policy``."""
        return self.match(policy) is None

    def block_groups(self, policy: nn.Module) -> list[BlockGroup]:
        """Ordered groups of repeated blocks (tied into units by :meth:`pruning_unit`)."""
        raise NotImplementedError

    def pruning_unit(self, policy: nn.Module, group: BlockGroup) -> int:
        """How many consecutive blocks of ``group`` are kept or dropped together (default 1).

        Declare more when a block's role depends on its index, e.g. 2 when even blocks
        cross-attend and odd ones self-attend (GR00T's action head): the N:M scheme, the gates
        and the cut then work on pairs, so the survivors keep their parity.
        """
        return 1

    def denoiser_module(self, policy: nn.Module) -> nn.Module:
        """The module whose every call is one denoiser call (gates resample per call)."""
        return policy

    def block_identity(self, args: tuple, kwargs: Mapping[str, Any]) -> Tensor:
        """The tensor a bypassed block returns: by default its first positional argument."""
        if args:
            return args[0]
        return next(iter(kwargs.values()))

    def apply_block_mask(self, x: Tensor, out: Tensor, mask: Tensor) -> Tensor:
        """``x + m * (out - x)`` for a binary per-sample mask ``m`` (B,), broadcast batch-first.

        Written as ``where(m, out, x) + (m - m.detach()) * (out - x)``: the same value and the
        same gradients (the straight-through estimator reaches ``m``), but a kept block returns
        its output bit for bit, so "all gates on" is exactly the original model.
        """
        m = mask.to(out.dtype).reshape((-1,) + (1,) * (out.ndim - 1))  # (B, 1, 1)
        return torch.where(m > 0.5, out, x) + (m - m.detach()) * (out - x)

    # ---- (b) what scores read ------------------------------------------------------------
    def score_matrices(self, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        """Named 2-D weight matrices of ``block`` read by the importance score."""
        raise NotImplementedError

    def matrix_weights(
        self, policy: nn.Module, block: Block, names: list[str]
    ) -> dict[str, float] | None:
        """Optional per-matrix weights of the score sum (MoE: expert selection frequency)."""
        return None

    def mlp_pairs(self, policy: nn.Module, block: Block) -> list[tuple[nn.Linear, nn.Linear]]:
        """(up, down) linear pairs whose hidden width the optional width stage may shrink."""
        return []

    # ---- (c) one denoiser call -----------------------------------------------------------
    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        """One denoiser call; returns the raw network output, shaped like ``sample``."""
        raise NotImplementedError

    def prepare_condition(self, policy: nn.Module, cond: Conditioning) -> Conditioning:
        """Work that depends only on the conditioning, done once per action chunk.

        Samplers call it once and pass its result to :meth:`denoise_prepared` every step. The
        default does nothing (DP-T's condition encoder sees the timestep, so it cannot be hoisted).
        """
        return cond

    def denoise_prepared(
        self, policy: nn.Module, sample: Tensor, t: Tensor, prepared: Conditioning
    ) -> Tensor:
        """:meth:`denoise` on the output of :meth:`prepare_condition`."""
        return self.denoise(policy, sample, t, prepared)

    def example_inputs(
        self, policy: nn.Module, batch: int = 1, generator: torch.Generator | None = None
    ) -> DenoiserInputs:
        """Random inputs of the right shapes for one denoiser call.

        Raises ``NotImplementedError`` when the adapter cannot know the shapes; the APIs that
        need them then take ``example_inputs=`` (a :class:`DenoiserInputs`) instead.
        """
        raise NotImplementedError(
            f"adapter {self.name!r} cannot build example inputs for {type(policy).__name__}; "
            "pass example_inputs=DenoiserInputs(sample, t, cond) or give the adapter an "
            "example_inputs method (docs/adapters.md)"
        )

    def action_shape(self, policy: nn.Module) -> tuple[int, ...]:
        """Shape of one sample's action chunk, e.g. ``(horizon, action_dim)``."""
        return tuple(self.example_inputs(policy, batch=1).sample.shape[1:])

    def policy_schedule(self, policy: nn.Module) -> Any | None:
        """The noise / flow schedule ``policy`` was trained with, when the adapter can read it
        off the model (a scheduler attribute, a config's step count and time convention), else
        ``None`` (default): samplers built without a schedule then use it instead of the time
        kind's generic default, which may have another grid or time convention."""
        return None

    # ---- (d) physical removal ------------------------------------------------------------
    def remove_blocks(self, policy: nn.Module, group: BlockGroup, keep: list[int]) -> None:
        """Keep only the units ``keep`` (indices into ``group.blocks``); every module path of a
        dropped unit is removed from the list that holds it.

        Children of a list that are not in the group (a group covering part of a list) stay
        where they are, and the order of what remains is unchanged. A unit's members may sit in
        different lists (layer i of two towers walked in lock step).
        """
        if (
            not isinstance(keep, (list, tuple))
            or not keep
            or len(set(keep)) != len(keep)
            or not all(isinstance(i, int) and 0 <= i < len(group) for i in keep)
        ):
            raise InvalidValue(
                f"keep for group {group.name!r}",
                f"distinct indices in [0, {len(group)}), at least one", keep,
            )
        dropped: dict[str, set[str]] = {}  # list path -> keys of its children to drop
        for i, block in enumerate(group.blocks):
            if i not in keep:
                for path in block.paths:
                    parent, _, key = path.rpartition(".")
                    dropped.setdefault(parent, set()).add(key)
        for parent, keys in dropped.items():
            _drop_children(policy, parent, keys, group)
        self.on_depth_changed(policy, group, len(get_submodule(policy, group.container)))

    def on_depth_changed(self, policy: nn.Module, group: BlockGroup, depth: int) -> None:
        """Keep depth attributes consistent after removal (by default a ``num_layers`` int on
        the container's parent, as ``nn.TransformerEncoder``/``Decoder`` have). ``depth`` is the
        container's new length. Only an instance attribute is updated: config-backed properties
        (diffusers' ``config.num_layers``) describe the model as built and are left alone."""
        parent = get_submodule(policy, group.container.rpartition(".")[0])
        if isinstance(vars(parent).get("num_layers"), int):
            parent.num_layers = depth

    # ---- (e) analysis and the CLI ----------------------------------------------------------
    def active_parameters(self, policy: nn.Module) -> int | None:
        """Parameters one denoiser call reads, when fewer than all (a mixture of experts reads
        its top-k experts only); ``None`` (the default) means every parameter."""
        return None

    def presets(self) -> dict[str, Callable[..., Any]]:
        """Named model factories (``policyprune analyze --model NAME``); none by default."""
        return {}

    # ---- (f) self-describing saves ---------------------------------------------------------
    def model_spec(
        self, policy: nn.Module, depth: Mapping[str, int] | None = None
    ) -> dict[str, Any] | None:
        """A JSON-ready description from which :meth:`build_model` rebuilds ``policy``'s
        unpruned architecture (constructor arguments), or ``None`` when unknown (the default:
        then a saved model needs its architecture passed to ``load_pruned``).

        ``depth`` (block group -> number of blocks) is the depth to rebuild: ``save_pruned``
        passes the result's ``original_depth``, since ``policy`` itself is already cut.

        >>> Adapter().model_spec(torch.nn.Linear(2, 2)) is None
        True
        """
        return None

    def build_model(self, spec: Mapping[str, Any]) -> nn.Module:
        """A fresh, unpruned model from a :meth:`model_spec` description (random weights).

        >>> Adapter().build_model({})
        Traceback (most recent call last):
        ...
        NotImplementedError: adapter '' cannot rebuild a model from a description; pass the unpruned model: load_pruned(model, dir)
        """
        raise NotImplementedError(
            f"adapter {self.name!r} cannot rebuild a model from a description; pass the "
            "unpruned model: load_pruned(model, dir)"
        )


def _drop_children(policy: nn.Module, path: str, keys: set[str], group: BlockGroup) -> None:
    # In place, so the list keeps its class and attributes and the root module itself can be
    # the list; a ModuleList's (or an unnamed Sequential's) keys are renumbered.
    container = get_submodule(policy, path)
    if not isinstance(container, (nn.ModuleList, nn.Sequential)):
        raise InvalidType(
            f"parent {path or '<root>'!r} of blocks in group {group.name!r}",
            "nn.ModuleList or nn.Sequential", type(container).__name__,
            "override Adapter.remove_blocks for other layouts",
        )
    missing = sorted(keys - set(container._modules))
    if missing:
        raise InvalidValue(
            f"blocks of group {group.name!r}",
            f"children of {path or '<root>'!r} (keys {list(container._modules)})",
            repr(missing),
        )
    kept = [(k, child) for k, child in container._modules.items() if k not in keys]
    renumber = all(k.isdigit() for k, _ in kept)
    container._modules.clear()
    for i, (k, child) in enumerate(kept):
        container._modules[str(i) if renumber else k] = child


def check_uniform_blocks(
    policy: nn.Module, group: BlockGroup, adapter: Adapter | None = None
) -> None:
    """Raise naming the blocks and shapes when the units of ``group`` differ in parameter
    shapes (a stack whose widths change cannot have a unit bypassed or removed).

    Parameters of the same name are compared across the units (for a unit of tied blocks,
    member by member). With ``adapter``, the hidden widths of its :meth:`Adapter.mlp_pairs`
    may differ (the width stage shrinks them per block); their outer widths must agree.

    >>> stack = nn.ModuleDict({"s": nn.Sequential(nn.Linear(4, 4), nn.Linear(4, 8))})
    >>> group = BlockGroup("s", "s", (Block("s.0", 0), Block("s.1", 1)))
    >>> try:
    ...     check_uniform_blocks(stack, group)
    ... except ValueError as err:
    ...     print(err.got)
    parameter 'weight' shaped s.0 [4, 4], s.1 [8, 4]
    """
    shapes: dict[str, dict[str, list[int]]] = {}  # parameter -> unit -> shape
    for block in group.blocks:
        for name, shape in _unit_signature(policy, block, adapter):
            shapes.setdefault(name, {})[_unit_name(block)] = shape
    for name, by_unit in shapes.items():
        if len(by_unit) == len(group) and len({tuple(v) for v in by_unit.values()}) == 1:
            continue
        listing = ", ".join(
            f"{unit} {by_unit[unit] if unit in by_unit else '(none)'}"
            for unit in map(_unit_name, group.blocks)
        )
        hint = (
            "gate only the blocks of one width (PruneConfig(groups=...)) or write an adapter "
            "whose block_groups split the stack where the width changes"
        )
        if group.unit == 1:
            hint += (
                "; when roles alternate with the index (e.g. cross/self attention), declare "
                "Adapter.pruning_unit"
            )
        raise InvalidValue(
            f"block group {group.name!r}",
            "blocks of one width (a gated block is bypassed by returning its input, so each "
            "block must map the residual stream to itself)",
            f"parameter {name!r} shaped {listing}",
            hint,
        )


def _unit_signature(
    policy: nn.Module, block: Block, adapter: Adapter | None
) -> list[tuple[str, list[int]]]:
    # (parameter name, shape) of every member; a unit's names carry the member's position.
    sig: list[tuple[str, list[int]]] = []
    for k, member in _members(block):
        own = "" if len(block.paths) == 1 else f"[member {k}] "
        module = get_submodule(policy, member.path)
        free: set[int] = set()
        if adapter is not None:
            for j, (up, down) in enumerate(adapter.mlp_pairs(policy, member)):
                free |= {id(p) for p in (*up.parameters(), *down.parameters())}
                sig += [(f"{own}<mlp {j} input width>", [up.in_features])]
                sig += [(f"{own}<mlp {j} output width>", [down.out_features])]
        sig += [
            (f"{own}{n}", list(p.shape)) for n, p in module.named_parameters() if id(p) not in free
        ]
    return sig


def _unit_name(block: Block) -> str:
    return block.path if len(block.paths) == 1 else "+".join(block.paths)


# ---- registry -------------------------------------------------------------------------------
_REGISTRY: dict[str, Adapter] = {}
# name -> lookup key: higher priority first; on a tie, entry-point adapters (the bundled ones
# and plug-ins) before those registered at run time, then registration order. So a user's
# catch-all subclass registered before the first lookup cannot shadow a bundled family.
_ORDER: dict[str, tuple[int, int, int]] = {}
_SEQUENCE = itertools.count()
_ENTRY_POINTS_LOADED = False
_LOAD_FAILURES: dict[str, str] = {}
ENTRY_POINT_GROUP = "policyprune.adapters"


class NoAdapterMatches(InvalidValue):
    """No registered adapter (nor the generic fallback) handles a policy.

    ``reasons`` maps every adapter tried to why it refused; the first line of the message
    already lists them, so a one-line report (the CLI's) keeps them.

    >>> err = NoAdapterMatches("my.Net", {"dpt": "no `input_emb`"})
    >>> str(err).splitlines()[0]
    'no adapter matches my.Net (dpt: no `input_emb`)'
    >>> isinstance(err, ValueError), err.reasons
    (True, {'dpt': 'no `input_emb`'})
    """

    def __init__(self, policy_type: str, reasons: Mapping[str, str]) -> None:
        self.reasons = dict(reasons)
        summary = "; ".join(f"{name}: {why}" for name, why in self.reasons.items())
        message = (
            f"no adapter matches {policy_type} ({summary})\n"
            "Adapters tried:\n"
            + "\n".join(f"  - {name}: {why}" for name, why in self.reasons.items())
            + "\nWrite an Adapter subclass, or a GenericAdapter subclass when the fallback almost "
            "fits (see docs/adapters.md), and call policyprune.register_adapter(MyAdapter), or "
            f"declare it in the {ENTRY_POINT_GROUP!r} entry-point group."
        )
        super().__init__("policy", "a model some adapter matches", policy_type, message=message)


def register_adapter(
    adapter: Adapter | type[Adapter], *, override: bool = False, priority: int = 0
) -> Adapter:
    """Register an adapter (class or instance) under its ``name``; returns the instance.

    :func:`get_adapter` asks adapters by descending ``priority``; on a tie the bundled ones
    (and plug-ins declared in the ``policyprune.adapters`` entry-point group) come before
    those registered here, so a catch-all adapter (e.g. a subclass of
    :class:`~policyprune.generic.GenericAdapter`) never shadows a bundled family unless
    ``priority`` is raised.

    >>> class MyAdapter(Adapter):
    ...     name = "my-policy"
    ...     def match(self, policy): return "never"
    >>> _ = register_adapter(MyAdapter, override=True)
    >>> available_adapters()[-1]
    'my-policy'
    >>> _ = register_adapter(MyAdapter, override=True, priority=1)
    >>> available_adapters()[0]
    'my-policy'
    >>> unregister_adapter("my-policy")
    """
    return _register(adapter, override=override, priority=priority, source=1)


def _register(
    adapter: Adapter | type[Adapter], *, override: bool, priority: int, source: int
) -> Adapter:
    inst = adapter() if isinstance(adapter, type) else adapter
    if not isinstance(inst, Adapter):
        raise InvalidType("adapter", "an Adapter subclass or instance", repr(type(inst)))
    if not isinstance(inst.name, str) or not inst.name:
        raise InvalidValue(
            f"adapter {type(inst).__name__} name", "a non-empty string", repr(inst.name)
        )
    check_int("priority", priority)
    if inst.name in _REGISTRY and not override and type(_REGISTRY[inst.name]) is not type(inst):
        raise InvalidValue(
            f"adapter name {inst.name!r}",
            "a name no other adapter class uses",
            f"{inst.name!r}, already registered by {type(_REGISTRY[inst.name]).__name__}",
            "pass override=True to replace it",
        )
    _REGISTRY[inst.name] = inst
    _ORDER[inst.name] = (-priority, source, next(_SEQUENCE))
    return inst


def unregister_adapter(name: str) -> None:
    """Forget a registered adapter (unknown names are an error).

    >>> unregister_adapter("nope")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: adapter name: expected a registered adapter, got 'nope'
    """
    if name not in _REGISTRY:
        raise InvalidValue("adapter name", "a registered adapter", repr(name))
    del _REGISTRY[name]
    _ORDER.pop(name, None)


def _load_entry_points() -> None:
    # Bundled families are declared as entry points too, so the generic code never names them.
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in _REGISTRY:  # the user registered their own under that name: theirs wins
            continue
        try:
            _register(ep.load(), override=False, priority=0, source=0)
        except Exception as err:  # a broken plug-in must not take the others down
            _LOAD_FAILURES[ep.name] = f"{ep.value}: {type(err).__name__}: {err}"


def _lookup_order() -> list[str]:
    return sorted(_REGISTRY, key=lambda name: _ORDER.get(name, (0, 1, 0)))


def available_adapters() -> list[str]:
    """Names of every registered adapter, bundled and user-registered, in lookup order.

    >>> {"dpt", "mdtv", "mode"} <= set(available_adapters())
    True
    """
    _load_entry_points()
    return _lookup_order()


def get_adapter(policy_or_name: nn.Module | str, *, fallback: bool = True) -> Adapter:
    """The adapter for a policy (structural match) or by name.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> get_adapter(TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)).name
    'dpt'
    >>> get_adapter("mdtv").time_kind
    'sigma'

    Adapters are asked in :func:`available_adapters` order (see :func:`register_adapter`);
    when none matches, the generic fallback (:class:`~policyprune.generic.GenericAdapter`: a
    container of >= 2 same-class attention blocks) is tried unless ``fallback=False``. When
    that fails too, :class:`NoAdapterMatches` lists every adapter's reason.
    """
    _load_entry_points()
    if isinstance(policy_or_name, str):
        if policy_or_name not in _REGISTRY:
            raise InvalidValue(
                "adapter name", f"one of {sorted(_REGISTRY)}", repr(policy_or_name),
                "the generic fallback and unregistered adapters have no lookup name: pass the "
                "adapter instance instead",
            )
        return _REGISTRY[policy_or_name]
    if not isinstance(policy_or_name, nn.Module):
        raise InvalidType(
            "policy", "an nn.Module or an adapter name", repr(type(policy_or_name))
        )
    reasons: dict[str, str] = {}
    for name in _lookup_order():
        why = _REGISTRY[name].match(policy_or_name)
        if why is None:
            return _REGISTRY[name]
        reasons[name] = why
    reasons.update({name: f"failed to load ({why})" for name, why in _LOAD_FAILURES.items()})
    if fallback:
        from .generic import GenericAdapter

        generic = GenericAdapter()
        why = generic.match(policy_or_name)
        if why is None:
            return generic
        reasons["generic fallback"] = why
    cls = type(policy_or_name)
    raise NoAdapterMatches(f"{cls.__module__}.{cls.__name__}", reasons)


def check_tensor_entries(cond: Any, wanted: Mapping[str, str], expected: str) -> None:
    """Raise naming the entry when ``cond`` is not a dict holding a tensor under each key of
    ``wanted`` (key -> shape description); ``expected`` describes the dict for the type error.

    >>> check_tensor_entries({"goal": 1}, {"goal": "(B, 1, D)"}, "a dict with 'goal'")
    Traceback (most recent call last):
    ...
    TypeError: cond['goal']: expected a tensor (B, 1, D), got int
    """
    if not isinstance(cond, Mapping):
        raise TypeError(f"cond: expected {expected}, got {type(cond).__name__}")
    for key, want in wanted.items():
        if key not in cond:
            raise ValueError(
                f"cond['{key}']: missing (expected a {want} tensor); got keys "
                f"{sorted(map(str, cond))}"
            )
        if not isinstance(cond[key], Tensor):
            raise TypeError(
                f"cond['{key}']: expected a tensor {want}, got {type(cond[key]).__name__}"
            )


def check_denoiser_output(sample: Tensor, out: Tensor, who: str) -> Tensor:
    """Raise when a denoiser's output does not have the sample's shape."""
    if out.shape != sample.shape:
        raise ValueError(
            f"{who} output: expected shape {tuple(sample.shape)} (the sample's), "
            f"got {tuple(out.shape)}"
        )
    return out


def as_time_tensor(t: Tensor | float | int, batch: int, device: torch.device) -> Tensor:
    """Broadcast a scalar / 0-d / (B,) time to a (B,) tensor."""
    t = torch.as_tensor(t, device=device)
    if t.ndim == 0:
        t = t.expand(batch)
    if t.shape != (batch,):
        raise ValueError(f"t: expected a scalar or shape ({batch},), got {tuple(t.shape)}")
    return t


DenoiseFn = Callable[[Tensor, Tensor], Tensor]
