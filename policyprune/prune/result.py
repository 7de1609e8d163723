"""What a pruning keeps: :class:`PruneResult` (kept block indices per group, gate
probabilities, scores, scheme), read off learned gates (:func:`gate_result`) or chosen by scores
alone (:func:`selection_result`, the SVD-only and first-N baselines).

Example:
    >>> r = PruneResult(adapter="dpt", scheme="1:2", kept={"decoder": [1, 2]},
    ...                 original_depth={"decoder": 4})
    >>> r.depth()
    {'decoder': 2}
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from torch import nn

from ..adapter import Adapter, get_adapter
from ..errors import check_type
from .gates import GateSet, get_gates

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


def gate_result(
    policy: nn.Module, gates: GateSet | None = None, *, adapter: Adapter | None = None
) -> PruneResult:
    """The :class:`PruneResult` the gates currently select (nothing is changed).

    The block groups come from the adapter the gates were attached with (``gates.adapter``, an
    instance: unregistered adapters and the generic fallback work too), or from ``adapter``.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.prune import PruneConfig, insert_gates, remove_gates
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> gates = insert_gates(m, PruneConfig(scheme="2:4"))
    >>> gate_result(m).depth(), gate_result(m).adapter
    ({'decoder': 2}, 'dpt')
    >>> _ = remove_gates(m)
    """
    gates = gates if gates is not None else get_gates(policy)
    adapter = adapter if adapter is not None else gates.adapter
    check_type(
        "adapter", adapter, Adapter, "an Adapter instance (gates.adapter, set by insert_gates)"
    )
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
        adapter=adapter.name,
        scheme=_json_scheme(gates.config.scheme),
        kept={g: sorted(k) for g, k in kept.items()},
        original_depth=depth,
        probabilities=probs,
        scores={k: float(v) for k, v in gates.scores.items()},
        selection="learned-gates",
    )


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


__all__ = ["FORMAT_VERSION", "PruneResult", "gate_result", "selection_result"]
