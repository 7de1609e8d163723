"""Parameters, FLOPs and ONNX Runtime latency of a whole sampler.

* **params**: every parameter of the denoiser (``policyprune.bench.count_params``);
* **GFLOPs**: ``policyprune.bench.count_flops`` of one batch-1 denoiser call (2 x MACs, attention
  included) times the sampler's network calls (NFE);
* **latency**: the whole sampler (every step unrolled, weights shared) as one ONNX graph, timed in
  ONNX Runtime on the CPU, batch 1, one intra-op thread, median of ``repeats`` runs after warm-up.
  The graph comes from ``policyprune.deploy.export`` (parity-checked) when that works on this
  sampler, else from the local TorchScript exporter below (recorded in ``exporter``). Numbers are
  only comparable within one measuring run.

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
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .policy import ModelConfig


class FlatSampler(nn.Module):
    """``(noise, cond[, step_noise]) -> actions``: a sampler with plain tensor inputs."""

    def __init__(self, sampler: nn.Module) -> None:
        super().__init__()
        self.sampler = sampler
        self.uses_step_noise = bool(getattr(sampler, "needs_step_noise", False)) and sampler.nfe > 1

    def forward(
        self, noise: torch.Tensor, cond: torch.Tensor, step_noise: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.sampler(noise, {"cond": cond}, step_noise if self.uses_step_noise else None)

    def example_inputs(self, cfg: ModelConfig, batch: int = 1) -> tuple[torch.Tensor, ...]:
        g = torch.Generator().manual_seed(0)
        noise = torch.randn(batch, cfg.horizon, cfg.action_dim, generator=g)
        cond = torch.randn(batch, cfg.n_obs_steps, cfg.obs_dim, generator=g)
        if not self.uses_step_noise:
            return noise, cond
        return noise, cond, torch.randn(self.sampler.step_noise_shape(batch), generator=g)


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


#: why ``policyprune.deploy`` was not used in this process (tried once, then skipped).
_LIBRARY_EXPORT_FAILED: list[str] = []


def export_sampler(sampler: nn.Module, cfg: ModelConfig, path: str | os.PathLike) -> dict[str, Any]:
    """The whole sampler as ONNX at ``path`` (reused when present): ``policyprune.deploy``
    first, the local TorchScript exporter if that fails. Returns what was used."""
    import json

    path = Path(path)
    sidecar = path.with_suffix(".json")  # how the file was made, for cached reuse
    if path.exists() and sidecar.exists():
        return json.loads(sidecar.read_text())
    path.parent.mkdir(parents=True, exist_ok=True)
    info: dict[str, Any] | None = None
    if not _LIBRARY_EXPORT_FAILED:
        try:
            from policyprune.deploy import export

            r = export(sampler, path, "onnx")
            info = {
                "path": str(path),
                "exporter": "policyprune.deploy",
                "parity_max_abs_err": r.parity.max_abs_err if r.parity else None,
            }
        except Exception as err:  # the library exporter is new; the benchmark must not stop
            _LIBRARY_EXPORT_FAILED.append(f"{type(err).__name__}: {str(err)[:300]}")
    if info is None:
        export_onnx(sampler, cfg, path)
        info = {
            "path": str(path),
            "exporter": "local torch.onnx (TorchScript)",
            "parity_max_abs_err": onnx_matches(sampler, cfg, path),
            "library_export_error": _LIBRARY_EXPORT_FAILED[0],
        }
    sidecar.write_text(json.dumps(info))
    return info


def export_onnx(sampler: nn.Module, cfg: ModelConfig, path: str | os.PathLike) -> Path:
    """Write the whole sampler as one ONNX graph with the TorchScript exporter (reused when
    the file exists); inputs ``noise``, ``cond`` and, when used, ``step_noise``."""
    path = Path(path)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = FlatSampler(sampler).eval()
    args = flat.example_inputs(cfg)
    names = ["noise", "cond", "step_noise"][: len(args)]
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # TorchScript tracer warnings on python-float steps
        torch.onnx.export(
            flat,
            args,
            str(tmp),
            input_names=names,
            output_names=["action"],
            dynamo=False,
            opset_version=17,
        )
    os.replace(tmp, path)
    return path


def ort_latency_ms(
    path: str | os.PathLike, cfg: ModelConfig, repeats: int = 50, warmup: int = 5, threads: int = 1
) -> dict[str, float]:
    """Median / p10 / p90 wall time (ms) of one batch-1 ONNX Runtime CPU call."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feeds = {}
    for inp in sess.get_inputs():  # a symbolic (dynamic) axis is the batch: 1
        shape = [d if isinstance(d, int) else 1 for d in inp.shape]
        feeds[inp.name] = rng.standard_normal(shape).astype(np.float32)
    for _ in range(warmup):
        sess.run(None, feeds)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        sess.run(None, feeds)
        times.append((time.perf_counter() - t) * 1e3)
    q = np.percentile(times, [10, 90])
    return {
        "median_ms": statistics.median(times),
        "p10_ms": float(q[0]),
        "p90_ms": float(q[1]),
        "repeats": repeats,
        "threads": threads,
    }


@torch.no_grad()
def onnx_matches(
    sampler: nn.Module, cfg: ModelConfig, path: str | os.PathLike, atol: float = 1e-4
) -> float:
    """Max |torch - onnxruntime| on the export inputs (raises above ``atol``)."""
    import onnxruntime as ort

    flat = FlatSampler(sampler).eval()
    args = flat.example_inputs(cfg)
    ref = flat(*args).numpy()
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {i.name: a.numpy() for i, a in zip(sess.get_inputs(), args)}
    err = float(np.abs(sess.run(None, feeds)[0] - ref).max())
    if err > atol:
        raise AssertionError(f"{path}: ONNX Runtime differs from torch by {err:.3g} > {atol}")
    return err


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
