"""Finalize learned gates into a physically shorter model, and save/load pruned models.

:func:`finalize` reads the argmax mask of every N:M run, removes the gates (the input policy is
the original module again, with its trained weights) and returns a pruned *copy* plus a
:class:`PruneResult`: kept block indices per group, final gate probabilities, scores, scheme. A
pruned model is stored as ``model.safetensors`` + ``prune.json`` (no pickle) and rebuilt from an
unpruned model of the same architecture with :func:`apply_prune`.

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
import json
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from torch import nn

from .adapter import Adapter, get_adapter
from .atomic import atomic_path
from .gates import GateSet, get_gates, remove_gates

FORMAT_VERSION = 1


@dataclass(frozen=True)
class PruneResult:
    """What was kept. ``kept`` maps a block group to its kept block indices (original numbering).

    >>> r = PruneResult(adapter="dpt", scheme="1:2", kept={"decoder": [1, 2]},
    ...                 original_depth={"decoder": 4})
    >>> PruneResult.from_json(r.to_json()) == r
    True
    """

    adapter: str
    scheme: Any
    kept: dict[str, list[int]]
    original_depth: dict[str, int]
    probabilities: dict[str, list[float]] = field(default_factory=dict)
    scores: dict[str, float] = field(default_factory=dict)
    selection: str = "learned-gates"
    version: int = FORMAT_VERSION

    def depth(self) -> dict[str, int]:
        """Depth of each block group after pruning."""
        return {g: len(k) for g, k in self.kept.items()}

    def to_json(self) -> str:
        """Stable JSON (sorted keys, fixed indentation)."""
        return json.dumps(asdict(self), sort_keys=True, indent=2)

    @classmethod
    def from_json(cls, text: str) -> PruneResult:
        """Parse :meth:`to_json` output, checking the fields."""
        data = json.loads(text)
        if not isinstance(data, dict) or data.get("version") != FORMAT_VERSION:
            raise ValueError(
                f"prune result: expected a JSON object with version {FORMAT_VERSION}, "
                f"got version {data.get('version') if isinstance(data, dict) else type(data)}"
            )
        scheme = data["scheme"]
        if isinstance(scheme, list):  # JSON turned (N, M) tuples into lists
            scheme = [tuple(p) for p in scheme]
        elif isinstance(scheme, dict):
            scheme = {
                k: [tuple(p) for p in v] if isinstance(v, list) else v for k, v in scheme.items()
            }
        data["scheme"] = scheme
        return cls(**data)


def _json_scheme(scheme: Any) -> Any:
    if isinstance(scheme, Mapping):
        return {k: _json_scheme(v) for k, v in scheme.items()}
    if isinstance(scheme, str):
        return scheme
    return [tuple(int(x) for x in p) for p in scheme]


def gate_result(policy: nn.Module, gates: GateSet | None = None) -> PruneResult:
    """The :class:`PruneResult` the gates currently select (nothing is changed)."""
    gates = gates or get_gates(policy)
    adapter = get_adapter(gates.adapter_name)
    depth = {g.name: len(g) for g in adapter.block_groups(policy)}
    kept: dict[str, list[int]] = {g: list(range(d)) for g, d in depth.items()}
    pruned_groups = {run.group for run in gates.runs}
    for g in pruned_groups:
        kept[g] = []
    probs: dict[str, list[float]] = {}
    for run, mask, p in zip(gates.runs, gates.best_masks(), gates.probabilities()):
        kept[run.group] += [run.start + i for i, v in enumerate(mask.tolist()) if v > 0.5]
        probs[run.key] = [round(float(x), 6) for x in p]
    return PruneResult(
        adapter=gates.adapter_name,
        scheme=_json_scheme(gates.config.scheme),
        kept={g: sorted(k) for g, k in kept.items()},
        original_depth=depth,
        probabilities=probs,
        scores={k: float(v) for k, v in gates.scores.items()},
        selection="learned-gates",
    )


def apply_prune(
    policy: nn.Module, result: PruneResult, adapter: Adapter | None = None
) -> nn.Module:
    """Cut ``policy`` (unpruned, same architecture) in place to ``result.kept``; returns it.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> r = PruneResult(adapter="dpt", scheme="2:4", kept={"decoder": [1, 3]},
    ...                 original_depth={"decoder": 4})
    >>> len(apply_prune(m, r).decoder.layers)
    2
    """
    adapter = adapter or get_adapter(result.adapter)
    groups = {g.name: g for g in adapter.block_groups(policy)}
    for name, keep in result.kept.items():
        if name not in groups:
            raise ValueError(
                f"prune result: block group {name!r} is not in {type(policy).__name__} "
                f"(it has {sorted(groups)})"
            )
        want = result.original_depth.get(name)
        if want is not None and len(groups[name]) != want:
            raise ValueError(
                f"prune result: block group {name!r} should have {want} blocks before pruning, "
                f"the model has {len(groups[name])} (already pruned?)"
            )
        if len(keep) < len(groups[name]):
            adapter.remove_blocks(policy, groups[name], list(keep))
    return policy


def finalize(policy: nn.Module, gates: GateSet | None = None) -> tuple[nn.Module, PruneResult]:
    """Turn the learned gates into a physically pruned copy of ``policy``.

    The gates are removed from ``policy`` (so a second call is an error); ``policy`` keeps its
    full depth and trained weights and can serve as the distillation teacher.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> from policyprune import PruneConfig, insert_gates
    >>> _ = insert_gates(m, PruneConfig(scheme="2:4"))
    >>> pruned, result = finalize(m)
    >>> len(pruned.decoder.layers), len(m.decoder.layers)
    (2, 4)
    """
    gates = gates or get_gates(policy)
    if getattr(policy, "prune_gates", None) is not gates:
        raise ValueError("gates: this GateSet is not attached to the given policy")
    result = gate_result(policy, gates)
    remove_gates(policy)
    pruned = copy.deepcopy(policy)
    apply_prune(pruned, result, get_adapter(result.adapter))
    return pruned, result


def selection_result(
    policy: nn.Module,
    scheme: Any,
    method: str = "svd",
    adapter: Adapter | str | None = None,
    **score_kwargs: Any,
) -> PruneResult:
    """Score-only selection (no learning): each run keeps its N highest-scoring blocks.

    With ``method="first"`` this is first-N truncation. Used by ablations and what-if latency.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> selection_result(m, "1:2", method="first").kept
    {'decoder': [0, 2]}
    """
    from .scheme import plan_scheme
    from .scoring import score_blocks

    adapter = adapter if isinstance(adapter, Adapter) else get_adapter(adapter or policy)
    groups = adapter.block_groups(policy)
    runs = plan_scheme(scheme, groups)
    scores = score_blocks(
        policy, adapter, method, groups=sorted({r.group for r in runs}), **score_kwargs
    )
    paths = {(g.name, b.index): b.path for g in groups for b in g.blocks}
    kept: dict[str, list[int]] = {g.name: list(range(len(g))) for g in groups}
    for g in {r.group for r in runs}:
        kept[g] = []
    for run in runs:
        ranked = sorted(run.indices, key=lambda i: (-scores[paths[(run.group, i)]], i))
        kept[run.group] += sorted(ranked[: run.n])
    return PruneResult(
        adapter=adapter.name,
        scheme=_json_scheme(scheme),
        kept={g: sorted(k) for g, k in kept.items()},
        original_depth={g.name: len(g) for g in groups},
        scores=scores,
        selection=f"{method}-scores",
    )


def save_pruned(model: nn.Module, result: PruneResult, directory: str | os.PathLike) -> Path:
    """Write ``model.safetensors`` and ``prune.json`` into ``directory`` (created if missing),
    each atomically (temp file + rename), so an interrupted save leaves the old files intact.

    >>> # save_pruned(pruned, result, "pruned-dpt")  -> pruned-dpt/{model.safetensors,prune.json}
    """
    from safetensors.torch import save_file

    out = Path(directory)
    if not out.parent.exists():
        raise ValueError(f"directory: parent {out.parent} does not exist")
    out.mkdir(exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    with atomic_path(out / "model.safetensors", "model file") as tmp:
        save_file(state, str(tmp))
    with atomic_path(out / "prune.json", "prune result") as tmp:
        tmp.write_text(result.to_json())
    return out


def load_pruned(unpruned: nn.Module, directory: str | os.PathLike) -> tuple[nn.Module, PruneResult]:
    """Rebuild a pruned model from an unpruned one of the same architecture + a saved directory.

    ``unpruned`` is cut in place and loaded strictly from ``model.safetensors``.

    >>> # pruned, result = load_pruned(TransformerForDiffusion(**same_kwargs), "pruned-dpt")
    """
    from safetensors.torch import load_file

    src = Path(directory)
    for name in ("model.safetensors", "prune.json"):
        if not (src / name).is_file():
            raise ValueError(f"directory {src}: expected file {name!r}, not found")
    result = PruneResult.from_json((src / "prune.json").read_text())
    apply_prune(unpruned, result)
    unpruned.load_state_dict(load_file(str(src / "model.safetensors")), strict=True)
    return unpruned, result


def count_parameters(model: nn.Module) -> int:
    """Number of parameters (every ``nn.Parameter``, unused ones included)."""
    return sum(p.numel() for p in model.parameters())


__all__ = [
    "PruneResult",
    "apply_prune",
    "count_parameters",
    "finalize",
    "gate_result",
    "load_pruned",
    "save_pruned",
    "selection_result",
]
