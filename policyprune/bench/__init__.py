"""Params, FLOPs and per-backend latency, in the layout of LightDP's Table 1.

* :func:`analyze` / :func:`compare` -- measure a :class:`PolicySpec` (or two, same run);
* :class:`PolicySpec` / :class:`Component` -- what to measure (presets return one);
* :func:`count_flops` (2 x MACs), :func:`count_params`, :func:`params_read`;
* backends :class:`TorchBackend`, :class:`OnnxRuntimeBackend`, :class:`CoreMLBackend`.

Example:
    >>> from policyprune.bench import PolicySpec, analyze
    >>> callable(analyze) and hasattr(PolicySpec, "from_policy")
    True

    then ``analyze(PolicySpec.from_policy(model), backends="torch,onnxruntime").to_json()``
    (it times every component, so it is not run here).
"""

from __future__ import annotations

from .analysis import Analysis, Comparison, ComponentResult, analyze, compare, machine_info
from .flops import FLOPS_NOTE, FlopCount, count_flops
from .latency import (
    BACKENDS,
    Backend,
    CoreMLBackend,
    LatencyStats,
    OnnxRuntimeBackend,
    TorchBackend,
    get_backend,
    parse_backends,
)
from .params import ParamCount, count_params, params_read
from .spec import Component, PolicySpec, build_sampler

__all__ = [
    "BACKENDS",
    "FLOPS_NOTE",
    "Analysis",
    "Backend",
    "Comparison",
    "Component",
    "ComponentResult",
    "CoreMLBackend",
    "FlopCount",
    "LatencyStats",
    "OnnxRuntimeBackend",
    "ParamCount",
    "PolicySpec",
    "TorchBackend",
    "analyze",
    "build_sampler",
    "compare",
    "count_flops",
    "count_params",
    "get_backend",
    "machine_info",
    "params_read",
    "parse_backends",
]
