"""The generic fallback adapter for transformer policies no bundled adapter knows.

:class:`GenericAdapter` finds the blocks of a model by structure: in every ``nn.ModuleList`` /
``nn.Sequential`` (``nn.TransformerEncoder.layers`` included), each run of two or more
consecutive children of one class that bear attention (:func:`is_attention_block`). A run is a
block group named by the container's module path (``"decoder.layers"``), or, when it covers
part of the container, by the path and the slice (``"stack[1:5]"``); the root module's own
children form the group ``"root"``. Scores read every ``nn.Linear`` weight of a block (packed
or fused q/k/v sliced apart). A denoiser call is ``policy(sample, t, *cond.values())``.

Input shapes cannot be guessed from weights, so the fallback has no :meth:`example_inputs`:
pass ``example_inputs=`` where an API needs them, or subclass it (docs/adapters.md).

Example:
    >>> import torch
    >>> from torch import nn
    >>> class Tiny(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.blocks = nn.ModuleList(
    ...             nn.TransformerEncoderLayer(16, 2, 32, batch_first=True) for _ in range(2))
    >>> [g.name for g in GenericAdapter().block_groups(Tiny())]
    ['blocks']
"""

from __future__ import annotations

import inspect
import weakref
from collections.abc import Mapping
from dataclasses import dataclass

from torch import Tensor, nn

from .adapter import (
    Adapter,
    Block,
    BlockGroup,
    Conditioning,
    as_units,
    attention_matrices,
    check_uniform_blocks,
    get_submodule,
)

ROOT_GROUP = "root"


def _fused_qkv(module: nn.Module) -> bool:
    return isinstance(module, nn.Linear) and module.out_features == 3 * module.in_features


def _qkv_siblings(module: nn.Module) -> bool:
    # Three or more direct Linear children projecting to one width, one of them square (the
    # query reads the stream; keys and values may read a context of another width).
    linears = [c for c in module.children() if isinstance(c, nn.Linear)]
    by_width: dict[int, list[nn.Linear]] = {}
    for lin in linears:
        by_width.setdefault(lin.out_features, []).append(lin)
    return any(
        len(group) >= 3 and any(lin.in_features == width for lin in group)
        for width, group in by_width.items()
    )


_SDPA_CALLERS: weakref.WeakKeyDictionary[type, bool] = weakref.WeakKeyDictionary()


def _calls_sdpa(cls: type) -> bool:
    # A static look at the class's own forward: no inputs are needed (none are known here).
    if cls not in _SDPA_CALLERS:
        forward = cls.__dict__.get("forward")
        try:
            source = inspect.getsource(forward) if forward is not None else ""
        except (OSError, TypeError):  # no source (compiled, interactive)
            source = ""
        _SDPA_CALLERS[cls] = "scaled_dot_product_attention" in source
    return _SDPA_CALLERS[cls]


def _attention_name(module: nn.Module) -> bool:
    name = type(module).__name__.lower()
    return "attn" in name or "attention" in name


def is_attention_module(module: nn.Module) -> bool:
    """True for ``nn.MultiheadAttention`` and for modules that look like attention by
    structure: a fused q/k/v projection (``Linear(D, 3D)``), three sibling projections to one
    width (q, k, v), or a forward that calls ``F.scaled_dot_product_attention``; the class
    name (``*Attention*``, ``*Attn*``) is one more signal.

    >>> is_attention_module(nn.MultiheadAttention(8, 2)), is_attention_module(nn.Linear(8, 24))
    (True, True)
    >>> is_attention_module(nn.Linear(8, 32))
    False
    """
    return (
        isinstance(module, nn.MultiheadAttention)
        or _fused_qkv(module)
        or _qkv_siblings(module)
        or _calls_sdpa(type(module))
        or _attention_name(module)
    )


def is_attention_block(block: nn.Module) -> bool:
    """True when ``block`` holds ``nn.MultiheadAttention``, or holds at least two
    ``nn.Linear`` layers and some submodule that :func:`is_attention_module` recognises.

    >>> is_attention_block(nn.TransformerEncoderLayer(8, 2, 16))
    True
    >>> is_attention_block(nn.Sequential(nn.Linear(8, 16), nn.GELU(), nn.Linear(16, 8)))
    False
    """
    modules = list(block.modules())
    if any(isinstance(m, nn.MultiheadAttention) for m in modules):
        return True
    if sum(isinstance(m, nn.Linear) for m in modules) < 2:
        return False
    return any(is_attention_module(m) for m in modules)


@dataclass(frozen=True)
class BlockRun:
    """A run of same-class attention blocks: children ``start..stop-1`` of ``container``.

    >>> BlockRun("decoder.layers", 0, 4, 4).name, BlockRun("stack", 1, 3, 5).name
    ('decoder.layers', 'stack[1:3]')
    """

    container: str
    start: int
    stop: int
    size: int  # the container's length

    @property
    def name(self) -> str:
        """The block group name: the container path, plus the slice for part of a list."""
        base = self.container or ROOT_GROUP
        return base if (self.start, self.stop) == (0, self.size) else f"{base}[{self.start}:{self.stop}]"


def find_block_runs(policy: nn.Module) -> list[BlockRun]:
    """Every run of >= 2 consecutive same-class attention blocks in a ``ModuleList`` /
    ``Sequential``, outermost first (containers inside a found block belong to that block).

    >>> stack = nn.Sequential(nn.Linear(8, 8), *(nn.TransformerEncoderLayer(8, 2, 16) for _ in "ab"))
    >>> [(r.name, r.start, r.stop) for r in find_block_runs(nn.ModuleDict({"s": stack}))]
    [('s[1:3]', 1, 3)]
    """
    runs: list[BlockRun] = []
    blocks: list[str] = []
    for path, module in policy.named_modules():
        if not isinstance(module, (nn.ModuleList, nn.Sequential)) or len(module) < 2:
            continue
        if any(path.startswith(b + ".") for b in blocks):
            continue
        children = list(module)
        attention = [is_attention_block(c) for c in children]
        i = 0
        while i < len(children):
            j = i
            while j < len(children) and attention[j] and type(children[j]) is type(children[i]):
                j += 1
            if j - i >= 2:
                runs.append(BlockRun(path, i, j, len(children)))
                keys = list(module._modules)
                blocks += [f"{path}.{k}" if path else k for k in keys[i:j]]
            i = max(j, i + 1)
    return runs


def find_block_containers(policy: nn.Module) -> list[str]:
    """Module paths of the containers holding block runs, outermost first.

    >>> find_block_containers(nn.TransformerEncoder(
    ...     nn.TransformerEncoderLayer(8, 2, 16, batch_first=True), 3))
    ['layers']
    """
    return list(dict.fromkeys(r.container for r in find_block_runs(policy)))


class GenericAdapter(Adapter):
    """Best-effort adapter: discovers block runs structurally (see the module docstring).

    Subclass it to add what structure cannot tell: :meth:`example_inputs` (shapes), a
    :meth:`match` that claims only your model (register the subclass), a
    :meth:`~policyprune.adapter.Adapter.pruning_unit` for tied blocks.

    >>> m = nn.TransformerEncoder(nn.TransformerEncoderLayer(8, 2, 16, batch_first=True), 4)
    >>> [(g.name, len(g)) for g in GenericAdapter().block_groups(m)]
    [('layers', 4)]
    """

    name = "generic"

    def match(self, policy: nn.Module) -> str | None:
        if not find_block_runs(policy):
            return (
                "found no nn.ModuleList/nn.Sequential holding >= 2 consecutive same-class "
                "blocks with attention (nn.MultiheadAttention, a fused qkv Linear(D, 3D), q/k/v "
                "sibling projections or a forward calling scaled_dot_product_attention)"
            )
        return None

    def block_groups(self, policy: nn.Module) -> list[BlockGroup]:
        groups = []
        for run in find_block_runs(policy):
            container = get_submodule(policy, run.container)
            keys = list(container._modules)[run.start : run.stop]
            prefix = f"{run.container}." if run.container else ""
            blocks = tuple(Block(f"{prefix}{k}", i) for i, k in enumerate(keys))
            group = BlockGroup(run.name, run.container, blocks)
            group = as_units(group, self.pruning_unit(policy, group))
            # Widths that change inside a run would crash the first gated forward naming no
            # block: refuse here, naming the blocks and the shapes.
            check_uniform_blocks(policy, group, self)
            groups.append(group)
        return groups

    def score_matrices(self, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        module = get_submodule(policy, block.path)
        out: dict[str, Tensor] = {}
        inside_mha: list[str] = []
        for name, sub in module.named_modules():
            if any(name.startswith(p + ".") for p in inside_mha):
                continue
            if isinstance(sub, nn.MultiheadAttention):
                out.update(attention_matrices(sub, name))
                inside_mha.append(name)
            elif isinstance(sub, nn.Linear) and not name.endswith("out_proj"):
                if _fused_qkv(sub):  # slice fused q/k/v apart, as for a packed in_proj
                    q, k, v = sub.weight.chunk(3, dim=0)
                    out.update({f"{name}.q": q, f"{name}.k": k, f"{name}.v": v})
                else:
                    out[name] = sub.weight
        return out

    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        """``policy(sample, t, *cond.values())``; a tuple or a diffusers-style output object
        (``.sample`` first) gives its first element."""
        out = policy(sample, t, *cond.values())
        if isinstance(out, Mapping) and out:
            return next(iter(out.values()))
        if isinstance(out, (tuple, list)) and out:
            return out[0]
        return out

    def example_inputs(self, policy, batch=1, generator=None):
        raise NotImplementedError(
            f"the generic adapter cannot infer the input shapes of {type(policy).__name__}; "
            "pass example_inputs=DenoiserInputs(sample, t, cond) to the call that needs them, "
            "or subclass GenericAdapter with an example_inputs method (docs/adapters.md, "
            "'Bring your own policy')"
        )


__all__ = [
    "GenericAdapter",
    "find_block_containers",
    "find_block_runs",
    "is_attention_block",
    "is_attention_module",
]
