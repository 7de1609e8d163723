"""ExecuTorch (XNNPACK) fp32 / int8 vs ONNX Runtime on the dp-t D2 x 4 sampler (issue #18 item 4).

The ``dp-t`` preset pruned to 2 of 8 layers (``"2:8"``) with a 4-step consistency sampler, as one
whole-sampler graph at batch 1: exported to ONNX (ONNX Runtime CPU, 1 intra-op thread) and to
ExecuTorch with the XNNPACK delegate in fp32 and int8 (PT2E, calibrated on random example
inputs; ExecuTorch threadpool of 1 thread), plus eager torch (1 thread) for reference. All are
timed round-robin in one process (``time_interleaved``: a slowdown of the shared machine falls on
every runtime alike). Weights are random (latency does not depend on them).

Usage:
    python benchmarks/latency/executorch_probe.py              # ~10 minutes on 2 loaded cores
    python benchmarks/latency/executorch_probe.py --rounds 3   # shorter timing

Example (the row summary of per-call times):
    >>> _stats([0.002, 0.001, 0.003])
    {'median_ms': 2.0, 'min_ms': 1.0, 'n': 3}
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent


def _stats(times: list[float]) -> dict[str, float]:
    a = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(a)), "min_ms": float(a.min()), "n": int(a.size)}


def probe(rounds: int, per_round: int, work: Path) -> dict[str, Any]:
    """Export the D2 x 4 sampler to every runtime, then time them round-robin."""
    import torch

    from policyprune.adapters.dpt.presets import PRESETS
    from policyprune.bench.latency import time_interleaved
    from policyprune.deploy.executorch import export_executorch, load_executorch
    from policyprune.deploy.onnx import export_onnx, ort_session, to_numpy_feeds
    from policyprune.deploy.parity import check_parity
    from policyprune.deploy.tracing import traceable

    spec = PRESETS["dp-t"]().pruned("2:8").with_sampler("consistency", 4)
    graph = spec.sampler_graph()
    inputs = graph.example_inputs(batch=1, generator=torch.Generator().manual_seed(0))
    out: dict[str, Any] = {
        "model": "dp-t preset, 2:8 (D2), consistency x 4, whole-sampler graph, batch 1",
        "inputs": {k: list(v.shape) for k, v in inputs.items()},
        "params": sum(p.numel() for p in spec.policy.parameters()),
        "exports": {},
    }
    t0 = time.perf_counter()
    onnx_spec = export_onnx(graph, work / "d2x4.onnx")
    session = ort_session(work / "d2x4.onnx", threads=1)
    ort_parity = check_parity(graph, lambda f: session.run(None, to_numpy_feeds(f)), draws=2)
    out["exports"]["onnxruntime"] = {
        "export_s": time.perf_counter() - t0,
        "bytes": onnx_spec.size_bytes,
        "parity_max_abs_err": ort_parity.max_abs_err,
    }
    programs = {}
    for precision in ("fp32", "int8"):
        path = work / f"d2x4.{precision}.pte"
        t0 = time.perf_counter()
        et = export_executorch(graph, path, precision)
        out["exports"][f"executorch-{precision}"] = {
            "export_s": time.perf_counter() - t0,
            "bytes": et.size_bytes,
            "parity_max_abs_err": et.parity.max_abs_err,
            "parity_mean_abs_err": et.parity.mean_abs_err,
            "n_delegates": et.n_delegates,
            "non_delegated_ops": sum(
                n for k, n in et.ops.items() if k not in ("executorch_call_delegate", "getitem")
            ),
            "ops": et.ops,
        }
        programs[precision] = load_executorch(path, threads=1)
        print(json.dumps({precision: out["exports"][f"executorch-{precision}"]["export_s"]}))
    out["executorch_threadpool"] = programs["fp32"].pool_threads
    torch.set_num_threads(1)
    feeds = to_numpy_feeds(inputs)
    tensors = [v.contiguous() for v in inputs.values()]

    def eager() -> Any:
        with torch.inference_mode():
            return graph(*tensors)

    calls = {
        "onnxruntime": lambda: session.run(None, feeds),
        "executorch-fp32": lambda: programs["fp32"](tensors),
        "executorch-int8": lambda: programs["int8"](tensors),
        "torch": eager,
    }
    with traceable(graph):
        times = time_interleaved(calls, rounds=rounds, per_round=per_round, warmup=3)
    out["latency"] = {k: _stats(v) for k, v in times.items()}
    ort = out["latency"]["onnxruntime"]
    for row in out["latency"].values():
        row["vs_onnxruntime_median"] = row["median_ms"] / ort["median_ms"]
        row["vs_onnxruntime_min"] = row["min_ms"] / ort["min_ms"]
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the probe and write ``results/executorch_probe.json`` (atomically)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--per-round", type=int, default=5)
    p.add_argument("--out", type=Path, default=HERE / "results" / "executorch_probe.json")
    a = p.parse_args(argv)
    from policyprune.atomic import atomic_path
    from policyprune.bench import machine_info
    from policyprune.deploy.executorch import executorch_version

    command = "python benchmarks/latency/executorch_probe.py " + " ".join(
        map(shlex.quote, sys.argv[1:] if argv is None else argv)
    )
    started = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    load = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        result = probe(a.rounds, a.per_round, Path(tmp))
    import torchao

    data = {
        "command": command.strip(),
        "started": started,
        "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "load_avg": {"start": list(load), "end": list(os.getloadavg())},
        "machine": machine_info(threads=1),
        "versions": {"executorch": executorch_version(), "torchao": torchao.__version__},
        "timing": (
            f"time_interleaved: {a.rounds} rounds x {a.per_round} calls per runtime, warmup 3; "
            "onnxruntime intra-op 1 thread, ExecuTorch threadpool 1 thread, torch 1 thread"
        ),
        **result,
    }
    with atomic_path(a.out) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2) + "\n")
    print(json.dumps(data["latency"], indent=2))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
