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
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from torch import nn

from ..adapter import Adapter, get_adapter
from ..errors import InvalidValue, check_int, check_real, check_type, is_real
from .gates import GateSet, get_gates

#: prune.json format: 1 = the fields below; 2 = plus ``digest`` (the weights' sha256, written by
#: :func:`~policyprune.prune.save_pruned`); 3 = plus the ``model`` / ``schedule`` / ``sampler``
#: block of a self-describing save (read by :mod:`policyprune.prune.storage`, not a field of
#: :class:`PruneResult`). A result without a digest is written as version 1, byte-compatible
#: with the previous loader.
FORMAT_VERSION = 3
_FIELDS = ("adapter", "scheme", "kept", "original_depth", "probabilities", "scores", "selection")
#: the self-describing block of version 3 (see :func:`policyprune.prune.read_prune_meta`)
META_FIELDS = ("model", "schedule", "sampler")


def _check_kept(kept: Any, original_depth: Any) -> tuple[dict[str, list[int]], dict[str, int]]:
    check_type("kept", kept, Mapping, "a dict {block group: [kept block indices]}")
    check_type("original_depth", original_depth, Mapping, "a dict {block group: depth}")
    depth: dict[str, int] = {}
    for g, d in original_depth.items():
        check_type("original_depth", g, str, "block group names (str)")
        depth[g] = check_int(f"original_depth[{g!r}]", d, low=1)  # type: ignore[assignment]
    out: dict[str, list[int]] = {}
    for g, idx in kept.items():
        check_type("kept", g, str, "block group names (str)")
        check_type(f"kept[{g!r}]", idx, (list, tuple), "a list of block indices")
        indices = [check_int(f"kept[{g!r}]", i, low=0) for i in idx]
        high = depth.get(g)
        if not indices or len(set(indices)) != len(indices):
            raise InvalidValue(f"kept[{g!r}]", "distinct block indices, at least one", list(idx))
        if high is not None and max(indices) >= high:  # type: ignore[type-var]
            raise InvalidValue(
                f"kept[{g!r}]", f"indices in [0, {high}) (original_depth)", list(idx)
            )
        out[g] = [int(i) for i in indices]  # type: ignore[arg-type]
    return out, depth


@dataclass(frozen=True)
class PruneResult:
    """What was kept. ``kept`` maps a block group to its kept block indices (original numbering).

    ``digest`` (``"sha256:<hex>"`` of the saved ``model.safetensors``) is set by
    :func:`~policyprune.prune.save_pruned` and checked by ``load_pruned``; it and ``version``
    are not compared by ``==`` (the same pruning, saved or not, is the same result).

    >>> r = PruneResult(adapter="dpt", scheme="1:2", kept={"decoder": [1, 2]},
    ...                 original_depth={"decoder": 4})
    >>> PruneResult.from_json(r.to_json()) == r
    True
    >>> PruneResult(adapter="dpt", scheme="1:2", kept={"decoder": "12"}, original_depth={})
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidType: kept['decoder']: expected a list of block indices, got str '12'
    """

    adapter: str
    scheme: Any
    kept: dict[str, list[int]]
    original_depth: dict[str, int]
    probabilities: dict[str, list[float]] = field(default_factory=dict)
    scores: dict[str, float] = field(default_factory=dict)
    selection: str = "learned-gates"
    version: int = field(default=FORMAT_VERSION, compare=False)
    digest: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        check_type("adapter", self.adapter, str, "an adapter name (str)")
        check_type("selection", self.selection, str, "a selection name (str)")
        kept, depth = _check_kept(self.kept, self.original_depth)
        check_type("probabilities", self.probabilities, Mapping, "a dict {run: [probability]}")
        for k, ps in self.probabilities.items():
            check_type(f"probabilities[{k!r}]", ps, (list, tuple), "a list of probabilities")
            for p in ps:
                if not is_real(p) or not 0 <= p <= 1:
                    raise InvalidValue(
                        f"probabilities[{k!r}]",
                        "finite probabilities in [0, 1]",
                        list(ps),
                        "the gates diverged: check the learning rates and the loss",
                    )
        check_type("scores", self.scores, Mapping, "a dict {block path: score}")
        for k, v in self.scores.items():
            check_real(f"scores[{k!r}]", v)
        check_int("version", self.version, low=1, high=FORMAT_VERSION)
        if self.digest is not None and not (
            isinstance(self.digest, str) and re.fullmatch(r"sha256:[0-9a-f]{64}", self.digest)
        ):
            raise InvalidValue("digest", "None or 'sha256:<64 hex digits>'", repr(self.digest))
        # Normalised (tuples -> lists, numpy ints -> int) so == and the JSON are stable.
        object.__setattr__(self, "kept", kept)
        object.__setattr__(self, "original_depth", depth)

    def depth(self) -> dict[str, int]:
        """Depth of each block group after pruning."""
        return {g: len(k) for g, k in self.kept.items()}

    def to_json(self) -> str:
        """Stable JSON (sorted keys, fixed indentation); version 1 unless it has a digest."""
        data = asdict(self)
        if self.digest is None:
            del data["digest"]
        data["version"] = 2 if self.digest is not None else 1
        return json.dumps(data, sort_keys=True, indent=2)

    @classmethod
    def from_json(cls, text: str) -> PruneResult:
        """Parse :meth:`to_json` output (format version 1, 2 or 3), checking every field; the
        version-3 ``model`` / ``schedule`` / ``sampler`` block is left to the storage layer.

        >>> PruneResult.from_json('{"version": 4}')
        Traceback (most recent call last):
        ...
        policyprune.errors.InvalidValue: prune result: expected a JSON object with version 1, 2 or 3, got version 4
        """
        expected = "a JSON object with version 1, 2 or 3"
        try:
            data = json.loads(text)
        except ValueError as err:  # JSONDecodeError, or bytes that are not UTF-8
            raise InvalidValue("prune result", expected, f"text that is not JSON ({err})") from None
        if not isinstance(data, dict):
            raise InvalidValue("prune result", expected, f"JSON {type(data).__name__}")
        version = data.get("version")
        if version not in (1, 2, 3) or isinstance(version, bool):
            raise InvalidValue("prune result", expected, f"version {version!r}")
        allowed = set(_FIELDS) | {"version"} | ({"digest"} if version >= 2 else set())
        if version == 3:
            allowed |= set(META_FIELDS)
            for key in META_FIELDS:
                data.pop(key, None)
        unknown = sorted(set(data) - allowed)
        missing = sorted({"adapter", "scheme", "kept", "original_depth"} - set(data))
        if unknown or missing:
            raise InvalidValue(
                "prune result",
                f"the fields of version {version}",
                f"unknown {unknown}, missing {missing}",
            )
        scheme = data["scheme"]
        if isinstance(scheme, list):  # JSON turned (N, M) tuples into lists
            scheme = [tuple(p) if isinstance(p, list) else p for p in scheme]
        elif isinstance(scheme, dict):
            scheme = {
                k: [tuple(p) if isinstance(p, list) else p for p in v] if isinstance(v, list) else v
                for k, v in scheme.items()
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


__all__ = ["FORMAT_VERSION", "META_FIELDS", "PruneResult", "gate_result", "selection_result"]
