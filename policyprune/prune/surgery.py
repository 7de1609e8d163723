"""The physical cut: :func:`finalize` turns learned gates into a shorter model, and
:func:`apply_prune` cuts an unpruned model to a saved :class:`~policyprune.prune.PruneResult`.

:func:`finalize` reads the argmax mask of every N:M run, removes the gates (the input policy is
the original module again, with its trained weights) and returns a pruned *copy* plus the
:class:`PruneResult`: kept block indices per group, final gate probabilities, scores, scheme.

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

from torch import nn

from ..adapter import Adapter, get_adapter
from .gates import GateSet, get_gates, remove_gates
from .result import PruneResult, gate_result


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


def count_parameters(model: nn.Module) -> int:
    """Number of parameters (every ``nn.Parameter``, unused ones included)."""
    return sum(p.numel() for p in model.parameters())


__all__ = ["apply_prune", "count_parameters", "finalize"]
