"""policyprune: make transformer diffusion policies small and fast (LightDP, ICCV 2025).

The public API is about ten names; heavy optional dependencies (onnx, onnxruntime, coremltools,
gym) are imported only by the functions that need them, so ``import policyprune`` stays light.

Example:
    >>> import policyprune as pp
    >>> pp.PruneConfig(scheme="2:8").scheme
    '2:8'
"""

from __future__ import annotations

import importlib
from typing import Any

from . import _compat
from .adapter import (
    Adapter,
    Block,
    BlockGroup,
    DenoiserInputs,
    available_adapters,
    get_adapter,
    register_adapter,
)
from .prune import (
    GateSet,
    PruneConfig,
    PruneResult,
    apply_prune,
    finalize,
    insert_gates,
    load_pruned,
    plan_scheme,
    read_prune_meta,
    remove_gates,
    save_pruned,
    score_blocks,
    selection_result,
)

_compat.install()

__version__ = "0.1.0"

# name -> module, imported on first use (they pull in onnx / onnxruntime / coremltools).
_LAZY = {
    "ConsistencyDistiller": "policyprune.distill",
    "DistillConfig": "policyprune.distill",
    "DistributionMatchingDistiller": "policyprune.distill",
    "export": "policyprune.deploy",
    "analyze": "policyprune.bench",
    "prune_and_finetune": "policyprune.prune.finetune",
    "load_diffusion_policy": "policyprune.adapters.dpt.checkpoint",
    "write_diffusion_policy": "policyprune.adapters.dpt.checkpoint",
    "DistributionMatchingConfig": "policyprune.distill",
    "TrajectoryConfig": "policyprune.distill",
    "TrajectoryDistiller": "policyprune.distill",
    "fit": "policyprune.train",
    "GenericAdapter": "policyprune.generic",
    "with_example_inputs": "policyprune.inputs",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if f"{__name__}.{name}" in _compat.MOVED:  # ``policyprune.prune.gates`` as an attribute
        return _compat.warn_moved(f"{__name__}.{name}")
    raise AttributeError(f"module 'policyprune' has no attribute {name!r}")


__all__ = [
    "Adapter",
    "Block",
    "BlockGroup",
    "DenoiserInputs",
    "GateSet",
    "PruneConfig",
    "PruneResult",
    "apply_prune",
    "available_adapters",
    "finalize",
    "get_adapter",
    "insert_gates",
    "load_pruned",
    "plan_scheme",
    "read_prune_meta",
    "register_adapter",
    "remove_gates",
    "save_pruned",
    "score_blocks",
    "selection_result",
    *_LAZY,
]
