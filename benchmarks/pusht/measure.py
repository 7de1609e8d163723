"""Parameters, FLOPs and ONNX Runtime latency of a whole sampler.

* **params**: every parameter of the denoiser (``policyprune.bench.count_params``);
* **GFLOPs**: ``policyprune.bench.count_flops`` of one batch-1 denoiser call (2 x MACs, attention
  included) times the sampler's network calls (NFE);
* **latency**: the whole sampler (every step unrolled, weights shared) as one ONNX graph from
  ``policyprune.deploy.export`` (parity-checked against torch), timed in ONNX Runtime on the CPU,
  batch 1, one intra-op thread, median of ``repeats`` runs after warm-up. Numbers are only
  comparable within one measuring run.

Example:
    >>> import torch
    >>> from policyprune import get_adapter
    >>> from policyprune.sampling import DDIMSampler
    >>> from benchmarks.pusht.policy import ModelConfig
    >>> cfg = ModelConfig(n_layer=1, n_emb=16, n_head=2); m = cfg.build().eval()
    >>> s = DDIMSampler(m, get_adapter(m), cfg.schedule(), nfe=2)
    >>> gflops(s, cfg) > 0
    True
"""

from __future__ import annotations

import os
import statistics
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .policy import ModelConfig, write_json


def params_m(model: nn.Module) -> float:
    """Parameters in millions."""
    from policyprune.bench import count_params

    return count_params(model).millions


def gflops(sampler: nn.Module, cfg: ModelConfig) -> float:
    """GFLOPs of one batch-1 call of the whole sampler: one denoiser call times the sampler's
    network calls (the solver's elementwise updates are not counted, as for any layer)."""
    from policyprune.bench import count_flops

    adapter, policy = sampler.adapter, sampler.policy
    inputs = adapter.example_inputs(policy, batch=1)
    was = policy.training
    policy.eval()
    try:
        per_call = count_flops(
            lambda: adapter.denoise(policy, inputs.sample, inputs.t, inputs.cond)
        )
    finally:
        policy.train(was)
    return per_call.flops * sampler.network_calls / 1e9


#: calls of one row per round-robin round of the latency timing (:func:`ort_latency_ms`).
LATENCY_PER_ROUND = 5
#: max |ONNX Runtime - torch| accepted for an exported sampler, in normalised action units.
PARITY_TOL = 1e-3


def sampler_fingerprint(sampler: nn.Module) -> str:
    """SHA-256 of the sampler's class, step count and every weight: what its graph depends on.

    >>> import torch
    >>> a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    >>> sampler_fingerprint(a) == sampler_fingerprint(a), sampler_fingerprint(a) == sampler_fingerprint(b)
    (True, False)
    """
    from policyprune.checkpoint import state_digest

    return state_digest(sampler, f"{type(sampler).__name__}:{getattr(sampler, 'nfe', None)}")


def export_sampler(sampler: nn.Module, path: str | os.PathLike) -> dict[str, Any]:
    """The whole sampler as one parity-checked ONNX graph at ``path``
    (``policyprune.deploy.export``). A file already there is reused only when its sidecar
    records the same :func:`sampler_fingerprint` (a retrained cell is re-exported). Returns
    how it was made."""
    import json

    from policyprune.deploy import export

    path = Path(path)
    sidecar = path.with_suffix(".json")  # how the file was made, for cached reuse
    fingerprint = sampler_fingerprint(sampler)
    if path.exists() and sidecar.exists():
        info = json.loads(sidecar.read_text())
        if info.get("fingerprint") == fingerprint:
            return info
    path.parent.mkdir(parents=True, exist_ok=True)
    # An epsilon teacher's first DDIM/DDPM step divides by sqrt(alpha_bar) ~ 5e-4, so float
    # rounding differences between torch and ONNX Runtime (~1e-7) reach ~2e-4 in the actions of
    # an unconverged model; 1e-3 in [-1, 1] action units is 0.26 px of the 512-px workspace.
    result = export(sampler, path, "onnx", tol=PARITY_TOL)
    info = {
        "path": str(path),
        "exporter": "policyprune.deploy",
        "parity_max_abs_err": result.parity.max_abs_err if result.parity else None,
        "fingerprint": fingerprint,
    }
    write_json(sidecar, info)
    return info


def ort_latency_ms(
    paths: dict[str, str | os.PathLike],
    rounds: int = 10,
    warmup: int = 5,
    threads: int = 1,
    per_round: int = LATENCY_PER_ROUND,
) -> dict[str, dict[str, float]]:
    """Median / p10 / p90 wall time (ms) of one batch-1 ONNX Runtime CPU call of every graph.

    All graphs are loaded first and timed round-robin
    (:func:`policyprune.bench.latency.time_interleaved`, ``rounds x per_round`` calls each), so
    a slowdown of the shared machine during the measurement hits every row alike.
    """
    import onnxruntime as ort

    from policyprune.bench.latency import time_interleaved

    calls = {}
    for name, path in paths.items():
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        rng = np.random.default_rng(0)
        feeds = {}
        for inp in sess.get_inputs():  # a symbolic (dynamic) axis is the batch: 1
            shape = [d if isinstance(d, int) else 1 for d in inp.shape]
            feeds[inp.name] = rng.standard_normal(shape).astype(np.float32)
        calls[name] = lambda sess=sess, feeds=feeds: sess.run(None, feeds)
    times = time_interleaved(calls, rounds=rounds, per_round=per_round, warmup=warmup)
    out = {}
    for name, ts in times.items():
        ms = [t * 1e3 for t in ts]
        q = np.percentile(ms, [10, 90])
        out[name] = {
            "median_ms": statistics.median(ms),
            "p10_ms": float(q[0]),
            "p90_ms": float(q[1]),
            "repeats": len(ms),
            "threads": threads,
            "timing": f"interleaved: {rounds} round-robin rounds x {per_round} calls",
        }
    return out


def machine_info() -> dict[str, Any]:
    """CPU model, core count, library versions (for the results file)."""
    import platform

    import onnxruntime as ort

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "onnxruntime": ort.__version__,
        "load_avg_1m": os.getloadavg()[0],
    }
