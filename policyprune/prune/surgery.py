"""The physical cut: :func:`finalize` turns learned gates into a shorter model, and
:func:`apply_prune` cuts an unpruned model to a saved :class:`~policyprune.prune.PruneResult`.

:func:`finalize` reads the argmax mask of every N:M run and builds a pruned *copy*; it then
checks the copy against the hard-gated policy (the eval-mode argmax masks) on example inputs,
and only when both agree removes the gates, so the input policy is the original module again
(with its trained weights). It is transactional: on any error the policy is left exactly as it
was, gates attached. The copy never deep-copies autograd state: tensors that models cache as
attributes during a training forward (graph tensors) are copied detached.

Example:
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune import PruneConfig, insert_gates, finalize
    >>> m = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
    ...     cond_dim=10, n_layer=4, n_head=2, n_emb=32, obs_as_cond=True, causal_attn=True)
    >>> _ = insert_gates(m, PruneConfig(scheme="1:2"))
    >>> pruned, result = finalize(m)
    >>> len(pruned.decoder.layers), result.depth()
    (2, {'decoder': 2})
"""

from __future__ import annotations

import copy
import warnings
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.overrides import TorchFunctionMode

from ..adapter import Adapter, BlockGroup, DenoiserInputs, get_adapter, get_submodule
from ..errors import InvalidValue, check_type
from .gates import GATES_ATTR, GateSet, get_gates, remove_gates
from .result import PruneResult, gate_result
from .scoring import preserved_modes

#: The self-check's tolerance: max |cut - gated| <= ATOL + RTOL * max |gated|, per output.
#: Both models run the same kernels on the same inputs, so they agree to rounding.
CHECK_ATOL = 1e-5
CHECK_RTOL = 1e-5
#: The batch size of the adapter's example inputs used by the self-check.
CHECK_BATCH = 2


class CutMismatch(InvalidValue):
    """:func:`finalize`'s self-check failed: the cut model differs from the hard-gated one.

    ``output`` names the output with the largest difference, ``max_diff`` is that difference
    (``inf`` when the cut model's forward raised: ``failure`` is then that error), and
    ``readers`` lists the reads of removed blocks from outside their own forward (each an
    :class:`OutsideRead`) found by tracing the gated model.

    >>> err = CutMismatch("output", 0.4, [OutsideRead("blocks.0", "blocks.0.norm.emb", "")])
    >>> err.readers[0].block, isinstance(err, ValueError)
    ('blocks.0', True)
    """

    def __init__(
        self,
        output: str,
        max_diff: float,
        readers: list[OutsideRead],
        failure: BaseException | None = None,
    ) -> None:
        self.output, self.max_diff, self.readers = output, max_diff, list(readers)
        self.failure = failure
        if readers:
            found = "; ".join(r.describe() for r in readers[:5])
            blocks = ", ".join(dict.fromkeys(r.block for r in readers))
            why = (
                f"removed blocks are read from outside their own forward: {found}. Keep "
                f"{blocks} (e.g. a scheme whose run keeps it alone: [(1, 1), (N, M), ...]) or "
                "use an adapter whose block groups leave it out"
            )
        else:
            why = (
                "no removed block is read from outside the block loop; when a block's role "
                "depends on its index (e.g. cross- and self-attention alternating), declare "
                "Adapter.pruning_unit so tied blocks are kept or dropped together; when the "
                "forward counts its blocks itself (a stored depth), the adapter's "
                "on_depth_changed must update that count"
            )
        if failure is not None:
            what = (
                "the cut model's forward fails where the hard-gated one runs "
                f"({type(failure).__name__}: {failure})"
            )
        else:
            what = (
                "the cut model differs from the hard-gated one: max |diff| "
                f"{max_diff:.3g} at {output}"
            )
        message = (
            f"finalize: {what}; {why}. The policy is unchanged (gates attached); "
            "finalize(..., check=False) skips this check"
        )
        super().__init__(
            "finalize", "a cut model equal to the hard-gated one", f"{max_diff:.3g}",
            message=message,
        )


@dataclass(frozen=True)
class OutsideRead:
    """``reader`` (a module path, ``""`` the policy itself; its class ``reader_type``) used
    ``accessed`` (a submodule or parameter of the removed block ``block``) while ``block``
    itself was not running.

    >>> OutsideRead("blocks.0", "blocks.0.norm1.emb", "", "DiT").describe()
    'blocks.0.norm1.emb (in removed block blocks.0) is called by DiT.forward (the policy)'
    """

    block: str
    accessed: str
    reader: str
    reader_type: str = ""

    def describe(self) -> str:
        """One line for error messages."""
        where = f"{self.reader_type}.forward" if self.reader_type else "forward"
        by = f"{where} (the policy)" if not self.reader else f"{where} (module {self.reader!r})"
        return f"{self.accessed} (in removed block {self.block}) is called by {by}"


# ---- apply_prune ----------------------------------------------------------------------------
def apply_prune(
    policy: nn.Module, result: PruneResult, adapter: Adapter | str | None = None
) -> nn.Module:
    """Cut ``policy`` (unpruned, same architecture) in place to ``result.kept``; returns it.

    ``adapter`` is an instance (any adapter, registered or not), a registered name, or ``None``:
    then ``result.adapter`` is looked up by name (the bundled families), or, for an adapter
    without a registered name (the generic fallback), by structure, and must carry that name.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> r = PruneResult(adapter="dpt", scheme="2:4", kept={"decoder": [1, 3]},
    ...                 original_depth={"decoder": 4})
    >>> len(apply_prune(m, r).decoder.layers)
    2
    """
    check_type("result", result, PruneResult, "a PruneResult")
    adapter = resolve_adapter(policy, result.adapter, adapter)
    groups = {g.name: g for g in adapter.block_groups(policy)}
    for name in result.kept:
        if name not in groups:
            raise InvalidValue(
                f"prune result block group {name!r}",
                f"one of {type(policy).__name__}'s groups {sorted(groups)}", repr(name),
            )
        want = result.original_depth.get(name)
        if want is not None and len(groups[name]) != want:
            raise InvalidValue(
                f"prune result block group {name!r}",
                f"{want} blocks before pruning",
                f"a model with {len(groups[name])} (already pruned?)",
            )
    # Groups sharing a container (each covering part of a list) are cut last block first, so
    # the positions of the blocks still to cut do not move.
    for name in sorted(result.kept, key=lambda g: _cut_order(groups[g])):
        keep = list(result.kept[name])
        if len(keep) < len(groups[name]):
            adapter.remove_blocks(policy, groups[name], keep)
    return policy


def _cut_order(group: BlockGroup) -> tuple[str, int]:
    tail = group.blocks[0].path.rpartition(".")[2] if group.blocks else ""
    return group.container, -int(tail) if tail.isdigit() else 0


def resolve_adapter(
    policy: nn.Module, name: str, adapter: Adapter | str | None = None
) -> Adapter:
    """The adapter a saved result named: ``adapter`` itself, or looked up (see
    :func:`apply_prune`); an instance or a name that disagrees with ``name`` is an error.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> resolve_adapter(m, "dpt").name
    'dpt'
    """
    from ..adapter import available_adapters

    if isinstance(adapter, str):
        adapter = get_adapter(adapter)
    if adapter is None:
        if name in available_adapters():
            adapter = get_adapter(name)
        else:  # an adapter with no lookup name (the generic fallback): find it by structure
            adapter = get_adapter(policy)
    check_type("adapter", adapter, Adapter, "an Adapter instance, a registered name or None")
    if adapter.name != name:
        raise InvalidValue(
            "adapter", f"the adapter the result was made with ({name!r})", repr(adapter.name),
            "pass adapter= the instance that pruned the model",
        )
    return adapter


# ---- finalize -------------------------------------------------------------------------------
def finalize(
    policy: nn.Module,
    gates: GateSet | None = None,
    *,
    adapter: Adapter | None = None,
    check: bool = True,
    example_inputs: DenoiserInputs | None = None,
) -> tuple[nn.Module, PruneResult]:
    """Turn the learned gates into a physically pruned copy of ``policy``, checked.

    Args:
        gates: the policy's :class:`GateSet` (default ``policy.prune_gates``).
        adapter: the adapter to cut with (default: the one the gates were attached with).
        check: compare the cut copy with the hard-gated policy (eval mode, argmax masks) on
            example inputs and raise :class:`CutMismatch` naming the largest difference and
            any module outside the blocks that reads a removed block. Without inputs (neither
            ``example_inputs``, nor the ones given to ``insert_gates``, nor the adapter's) it
            warns and skips.
        example_inputs: one denoiser call's inputs (:class:`~policyprune.DenoiserInputs`).

    On success the gates are removed from ``policy`` (so a second call is an error): it keeps
    its full depth and trained weights and can serve as the distillation teacher. On any error
    ``policy`` is left exactly as it was (gates attached, modes and attributes unchanged).

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> from policyprune import PruneConfig, insert_gates
    >>> _ = insert_gates(m, PruneConfig(scheme="2:4"))
    >>> pruned, result = finalize(m)
    >>> len(pruned.decoder.layers), len(m.decoder.layers), hasattr(m, "prune_gates")
    (2, 4, False)
    """
    gates = gates if gates is not None else get_gates(policy)
    check_type("gates", gates, GateSet, "a GateSet (from insert_gates) or None")
    if policy._modules.get(GATES_ATTR) is not gates:
        raise InvalidValue(
            "gates", f"the GateSet attached to this policy (policy.{GATES_ATTR})",
            "a GateSet attached to another module",
        )
    adapter = adapter if adapter is not None else gates.adapter
    check_type("adapter", adapter, Adapter, "an Adapter instance or None")
    check_type("check", check, bool, "True or False")
    if example_inputs is not None:
        check_type("example_inputs", example_inputs, DenoiserInputs, "a DenoiserInputs or None")
    result = gate_result(policy, gates, adapter=adapter)
    with kept_state(policy):
        pruned = cut_copy(policy, gates)
        apply_prune(pruned, result, adapter)
        if check:
            inputs = _check_inputs(policy, adapter, gates, example_inputs)
            if inputs is not None:
                self_check(policy, pruned, adapter, result, inputs)
    remove_gates(policy)
    return pruned, result


def _check_inputs(
    policy: nn.Module, adapter: Adapter, gates: GateSet, given: DenoiserInputs | None
) -> DenoiserInputs | None:
    if given is not None:
        return given
    if gates.example_inputs is not None:
        return gates.example_inputs
    try:
        with torch.random.fork_rng(devices=[]):
            return adapter.example_inputs(
                policy, batch=CHECK_BATCH, generator=torch.Generator().manual_seed(0)
            )
    except NotImplementedError as err:
        warnings.warn(
            f"finalize: the cut model was not checked against the gated one ({err}); pass "
            "finalize(..., example_inputs=DenoiserInputs(...)) to check it",
            stacklevel=3,
        )
        return None


# ---- state kept across the check --------------------------------------------------------------
_TORCH_ATTRS = frozenset(nn.Module().__dict__)  # parameters, buffers, submodules, hook dicts


@contextmanager
def kept_state(policy: nn.Module) -> Iterator[None]:
    """Restore, on exit, every module's ``training`` flag and its plain attributes (rebound
    ones, new ones, and the contents of plain list/dict/set attributes), and the CPU RNG.

    A check forward may overwrite what a model caches on itself (MDT-V's last encoder output);
    this puts the policy back as it was, whether the check passed or not.

    >>> m = nn.Linear(2, 2)
    >>> with kept_state(m):
    ...     m.cache = 1; _ = m.eval()
    >>> hasattr(m, "cache"), m.training
    (False, True)
    """
    saved = []
    for module in policy.modules():
        attrs = {k: v for k, v in module.__dict__.items() if k not in _TORCH_ATTRS}
        contents = {k: _shallow(v) for k, v in attrs.items() if _shallow(v) is not None}
        saved.append((module, module.training, attrs, contents))
    rng = torch.random.get_rng_state()
    try:
        yield
    finally:
        torch.random.set_rng_state(rng)
        for module, training, attrs, contents in saved:
            for k in [k for k in module.__dict__ if k not in _TORCH_ATTRS and k not in attrs]:
                del module.__dict__[k]
            module.__dict__.update(attrs)
            module.__dict__["training"] = training
            for k, value in contents.items():
                _restore(attrs[k], value)


def _shallow(value: Any) -> Any:
    if type(value) in (list, dict, set):
        return copy.copy(value)
    return None


def _restore(target: Any, saved: Any) -> None:
    if isinstance(target, list):
        target[:] = saved
    else:  # dict or set
        target.clear()
        target.update(saved)


# ---- the cut copy ---------------------------------------------------------------------------
_HOOK_DICTS = (
    "_forward_pre_hooks",
    "_forward_hooks",
    "_backward_hooks",
    "_backward_pre_hooks",
    "_state_dict_hooks",
    "_state_dict_pre_hooks",
    "_load_state_dict_pre_hooks",
    "_load_state_dict_post_hooks",
)
_HOOK_ID_DICTS = ("_forward_pre_hooks_with_kwargs", "_forward_hooks_with_kwargs",
                  "_forward_hooks_always_called")


def cut_copy(policy: nn.Module, gates: GateSet | None) -> nn.Module:
    """A deep copy of ``policy`` without its gates (submodule and hooks), with tensors that are
    not graph leaves (autograd state cached as attributes) copied detached.

    ``copy.deepcopy`` refuses non-leaf tensors, which MDT-V and MoDE keep on their modules
    after a training-mode forward (``latent_encoder_emb``, router ``logits``).

    >>> lin = nn.Linear(2, 2)
    >>> lin.cache = lin(torch.ones(1, 2))   # a graph tensor kept as an attribute
    >>> copy_ = cut_copy(lin, None)
    >>> copy_.cache.requires_grad, torch.equal(copy_.cache, lin.cache)
    (False, True)
    """
    memo: dict[int, Any] = {}
    for tensor in _graph_tensors(policy, gates):
        memo[id(tensor)] = tensor.detach().clone()
    removed_ids: set[int] = set()
    if gates is not None:
        memo[id(gates)] = None
        for module in policy.modules():
            for attr in _HOOK_DICTS:
                hooks = module.__dict__.get(attr)
                if not hooks:
                    continue
                ours = {k for k, fn in hooks.items() if _refers_to(fn, gates)}
                if ours:
                    removed_ids |= ours
                    memo[id(hooks)] = OrderedDict(
                        (k, fn) for k, fn in hooks.items() if k not in ours
                    )
        for module in policy.modules():
            for attr in _HOOK_ID_DICTS:
                ids = module.__dict__.get(attr)
                if ids and removed_ids & set(ids):
                    memo[id(ids)] = type(ids)((k, v) for k, v in ids.items() if k not in removed_ids)
    try:
        pruned = copy.deepcopy(policy, memo)
    except RuntimeError as err:
        if "deepcopy protocol" not in str(err):
            raise
        # A graph tensor hidden deeper than the search goes: say what to do, not torch's words.
        raise RuntimeError(
            "finalize: the policy holds a tensor with autograd history deeper inside an "
            f"attribute than the copy looks ({_GRAPH_SEARCH_DEPTH} levels of lists / dicts / "
            "objects); run one forward under torch.no_grad() before finalize, or store the "
            f"cache closer to the module ({err})"
        ) from err
    if gates is not None:
        pruned._modules.pop(GATES_ATTR, None)
        left = [
            path
            for path, module in pruned.named_modules()
            for attr in _HOOK_DICTS
            if any(_refers_to(fn, gates) for fn in module.__dict__.get(attr, {}).values())
        ]
        if left:  # a bug in the hook bookkeeping, not bad input
            raise RuntimeError(f"finalize: gate hooks left on the cut copy at {left}")
    return pruned


def _refers_to(fn: Any, gates: GateSet) -> bool:
    # A gate hook is a bound method of the GateSet or a closure over it (one level deep).
    if getattr(fn, "__self__", None) is gates:
        return True
    for cell in getattr(fn, "__closure__", None) or ():
        try:
            value = cell.cell_contents
        except ValueError:  # an empty cell
            continue
        if value is gates or getattr(value, "__self__", None) is gates:
            return True
    return False


_GRAPH_SEARCH_DEPTH = 6


def _graph_tensors(policy: nn.Module, gates: GateSet | None) -> list[Tensor]:
    # Tensors reachable from the modules' attributes that are not graph leaves. Plain
    # containers and plain objects are searched a few levels deep; parameters are leaves.
    found: list[Tensor] = []
    seen: set[int] = set() if gates is None else {id(gates)}

    def visit(obj: Any, depth: int) -> None:
        if id(obj) in seen or depth > _GRAPH_SEARCH_DEPTH:
            return
        seen.add(id(obj))
        if isinstance(obj, Tensor):
            if not obj.is_leaf:
                found.append(obj)
            elif obj.grad is not None and not obj.grad.is_leaf:
                found.append(obj.grad)
            return
        if isinstance(obj, nn.Module):
            for value in obj.__dict__.values():
                visit(value, 0)
        elif isinstance(obj, (list, tuple, set, frozenset)):
            for value in obj:
                visit(value, depth + 1)
        elif isinstance(obj, dict):
            for value in obj.values():
                visit(value, depth + 1)
        elif hasattr(obj, "__dict__") and not isinstance(obj, type) and not callable(obj):
            for value in vars(obj).values():
                visit(value, depth + 1)

    visit(policy, 0)
    return found


# ---- the self-check -------------------------------------------------------------------------
def self_check(
    gated: nn.Module,
    pruned: nn.Module,
    adapter: Adapter,
    result: PruneResult,
    inputs: DenoiserInputs,
) -> None:
    """Raise :class:`CutMismatch` unless ``pruned`` computes what the hard-gated ``gated``
    computes on ``inputs`` (both in eval mode, without gradients; modes are restored)."""
    reference = _run(gated, adapter, inputs)
    try:
        output = _run(pruned, adapter, inputs)
    except Exception as err:  # noqa: BLE001 - the gated model ran: the cut broke the model
        removed = _removed_paths(gated, adapter, result)
        readers = find_outside_reads(gated, adapter, removed, inputs)
        raise CutMismatch("the cut model's forward", float("inf"), readers, err) from err
    worst = _largest_difference(reference, output)
    if worst is None:
        return
    name, diff = worst
    removed = _removed_paths(gated, adapter, result)
    readers = find_outside_reads(gated, adapter, removed, inputs)
    raise CutMismatch(name, diff, readers)


def _run(model: nn.Module, adapter: Adapter, inputs: DenoiserInputs) -> Any:
    with preserved_modes(model), torch.no_grad(), torch.random.fork_rng(devices=[]):
        model.eval()
        return adapter.denoise(model, *_cloned(inputs))


def _cloned(inputs: DenoiserInputs) -> tuple[Tensor, Tensor, dict[str, Any]]:
    # Each run gets its own copies, so a forward that writes into its inputs cannot leak.
    def c(v: Any) -> Any:
        return v.clone() if isinstance(v, Tensor) else v

    return c(inputs.sample), c(inputs.t), {k: c(v) for k, v in inputs.cond.items()}


def _leaves(out: Any, name: str = "output") -> Iterator[tuple[str, Any]]:
    if isinstance(out, Tensor):
        yield name, out
    elif isinstance(out, (list, tuple)):
        for i, v in enumerate(out):
            yield from _leaves(v, f"{name}[{i}]")
    elif isinstance(out, dict):
        for k, v in out.items():
            yield from _leaves(v, f"{name}[{k!r}]")


def _largest_difference(reference: Any, output: Any) -> tuple[str, float] | None:
    ref, out = dict(_leaves(reference)), dict(_leaves(output))
    if ref.keys() != out.keys():
        return f"the outputs' structure ({sorted(ref)} vs {sorted(out)})", float("inf")
    worst: tuple[str, float] | None = None
    for name, a in ref.items():
        b = out[name]
        if a.shape != b.shape:
            return f"{name} (shape {tuple(a.shape)} vs {tuple(b.shape)})", float("inf")
        if not a.is_floating_point():
            diff = float((a != b).sum())
            bound = 0.0
        else:
            a64, b64 = a.double(), b.double()
            same = (a64 == b64) | (a64.isnan() & b64.isnan())
            d = torch.where(same, torch.zeros_like(a64), (a64 - b64).abs())
            diff = float(d.max()) if d.numel() else 0.0
            finite = a64[a64.isfinite()]
            bound = CHECK_ATOL + CHECK_RTOL * (float(finite.abs().max()) if finite.numel() else 0)
        if (diff > bound or diff != diff) and (worst is None or diff > worst[1]):
            worst = (name, diff)
    return worst


def _removed_paths(policy: nn.Module, adapter: Adapter, result: PruneResult) -> list[str]:
    groups: dict[str, BlockGroup] = {g.name: g for g in adapter.block_groups(policy)}
    return [
        path
        for name, keep in result.kept.items()
        for i, block in enumerate(groups[name].blocks)
        if i not in keep
        for path in block.paths
    ]


class _ParamUse(TorchFunctionMode):
    # Records torch calls whose arguments include a watched parameter.
    def __init__(self, watched: dict[int, str], on_use: Any) -> None:
        super().__init__()
        self.watched, self.on_use = watched, on_use

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        for value in (*args, *kwargs.values()):
            for v in value if isinstance(value, (list, tuple)) else (value,):
                if isinstance(v, Tensor) and id(v) in self.watched:
                    self.on_use(self.watched[id(v)])
        return func(*args, **kwargs)


def find_outside_reads(
    policy: nn.Module, adapter: Adapter, removed: list[str], inputs: DenoiserInputs
) -> list[OutsideRead]:
    """Trace one eval-mode denoiser call and list where a submodule or parameter of a block in
    ``removed`` (module paths) is used while that block is not running (e.g. diffusers' DiT
    head calls ``transformer_blocks[0].norm1.emb`` after the block loop).

    >>> lin = nn.Sequential(nn.Linear(2, 2), nn.Linear(2, 2))
    >>> class Ad(Adapter):
    ...     def denoise(self, p, s, t, c): return p[1](s) + p[0].weight.sum()
    >>> inp = DenoiserInputs(torch.ones(1, 2), torch.zeros(1), {})
    >>> [r.accessed for r in find_outside_reads(lin, Ad(), ["0"], inp)]
    ['0.weight']
    """
    blocks = {path: get_submodule(policy, path) for path in removed}
    active = dict.fromkeys(blocks, 0)
    stack: list[str] = []
    found: dict[tuple[str, str], OutsideRead] = {}
    owners: dict[int, str] = {}  # id(submodule) -> its path, for the submodules of removed blocks
    params: dict[int, str] = {}
    block_of: dict[str, str] = {}
    for bpath, block in blocks.items():
        for sub, module in block.named_modules():
            full = f"{bpath}.{sub}" if sub else bpath
            owners[id(module)] = full
            block_of[full] = bpath
        for pname, p in block.named_parameters():
            params[id(p)] = f"{bpath}.{pname}"
            block_of[f"{bpath}.{pname}"] = bpath

    types = {path: type(m).__name__ for path, m in policy.named_modules()}

    def use(accessed: str) -> None:
        block = block_of[accessed]
        # Inside a removed block's submodule that is itself an outside read, uses are that
        # read's own (its parameters, its children): report the outermost one only.
        if active[block] == 0 and not any(s in block_of for s in stack):
            reader = next((s for s in reversed(stack) if s not in block_of), "")
            found.setdefault(
                (block, accessed), OutsideRead(block, accessed, reader, types.get(reader, ""))
            )

    handles = []

    def enter(path: str):
        def pre(module: nn.Module, args: tuple) -> None:
            if path in active:
                active[path] += 1
            elif path in block_of:
                use(path)
            stack.append(path)

        return pre

    def leave(path: str):
        def post(module: nn.Module, args: tuple, out: Any) -> None:
            if stack and stack[-1] == path:
                stack.pop()
            if path in active:
                active[path] -= 1

        return post

    for path, module in policy.named_modules():
        if path == GATES_ATTR or path.startswith(GATES_ATTR + "."):
            continue
        handles.append(module.register_forward_pre_hook(enter(path)))
        handles.append(module.register_forward_hook(leave(path)))
    try:
        with _ParamUse(params, use):
            _run(policy, adapter, inputs)
    except Exception:  # noqa: BLE001 - the trace explains a mismatch; it must not replace it
        pass
    finally:
        for h in handles:
            h.remove()
    return sorted(found.values(), key=lambda r: (r.block, r.accessed))


def count_parameters(model: nn.Module) -> int:
    """Number of parameters (every ``nn.Parameter``, unused ones included).

    >>> count_parameters(nn.Linear(3, 2))
    8
    """
    return sum(p.numel() for p in model.parameters())


__all__ = [
    "CutMismatch",
    "OutsideRead",
    "apply_prune",
    "count_parameters",
    "cut_copy",
    "finalize",
    "find_outside_reads",
    "resolve_adapter",
]
