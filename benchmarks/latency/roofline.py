"""How close the D2 x 4 sampler graph gets to ONNX Runtime's own matmul speed (issue #18 item 3).

In one process at one thread, timed round-robin (``time_interleaved``): the ``dp-t`` preset's
D2 (2:8) x 4-step consistency sampler exported unrolled under ONNX Runtime's graph-optimisation
levels (basic / extended / all) and as the loop graph, and a *roofline* graph made of exactly the
sampler's matrix products (every ``mm`` / ``addmm`` / ``bmm`` one sampler call runs, recorded
with a torch dispatch mode, as ONNX ``MatMul`` nodes of the same shapes with weights as
initializers). The sampler's achieved GFLOP/s (``policyprune.bench.flops``: 2 x MACs of its
matmuls) over the roofline graph's is the fraction of the matmul speed the whole graph keeps;
the issue's target is >= 67 %. Also tried: onnxruntime's transformer optimiser (attention
fusion); the result says whether it fused anything.

Usage:
    python benchmarks/latency/roofline.py          # ~2 minutes
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from policyprune.adapters.dpt.presets import PRESETS
from policyprune.atomic import atomic_path
from policyprune.bench import machine_info
from policyprune.bench.flops import count_flops
from policyprune.bench.latency import time_interleaved
from policyprune.deploy import export
from policyprune.deploy.onnx import to_numpy_feeds

HERE = Path(__file__).resolve().parent
aten = torch.ops.aten


class MatmulShapes(TorchDispatchMode):
    """Records ``(batch, m, k, n)`` of every matrix product run under it."""

    def __init__(self) -> None:
        super().__init__()
        self.shapes: list[tuple[int, int, int, int]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001
        out = func(*args, **(kwargs or {}))
        if func in (aten.mm.default, aten.addmm.default):
            a, b = (args[1], args[2]) if func is aten.addmm.default else (args[0], args[1])
            self.shapes.append((1, a.shape[0], a.shape[1], b.shape[1]))
        elif func in (aten.bmm.default, aten.baddbmm.default):
            a, b = (args[1], args[2]) if func is aten.baddbmm.default else (args[0], args[1])
            self.shapes.append((a.shape[0], a.shape[1], a.shape[2], b.shape[2]))
        return out


def roofline_model(shapes: list[tuple[int, int, int, int]]) -> Any:
    """One MatMul per recorded product: activations as inputs, weights as initializers."""
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    nodes, inputs, outputs, inits = [], [], [], []
    for i, (b, m, k, n) in enumerate(shapes):
        a_shape = [m, k] if b == 1 else [b, m, k]
        w_shape = [k, n] if b == 1 else [b, k, n]
        inputs.append(helper.make_tensor_value_info(f"a{i}", TensorProto.FLOAT, a_shape))
        inits.append(numpy_helper.from_array(rng.standard_normal(w_shape, np.float32), f"w{i}"))
        nodes.append(helper.make_node("MatMul", [f"a{i}", f"w{i}"], [f"y{i}"]))
        outputs.append(helper.make_tensor_value_info(f"y{i}", TensorProto.FLOAT, None))
    graph = helper.make_graph(nodes, "roofline", inputs, outputs, initializer=inits)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def session(path: Path, level: str = "all") -> Any:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    opts.graph_optimization_level = {
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[level]
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def transformer_optimized(src: Path, dst: Path, spec: Any) -> dict[str, Any]:
    """onnxruntime's transformer optimiser on the sampler graph; which fusions it found."""
    try:
        from onnxruntime.transformers.optimizer import optimize_model

        policy = spec.policy
        opt = optimize_model(
            str(src),
            model_type="bert",
            num_heads=int(policy.decoder.layers[0].self_attn.num_heads),
            hidden_size=int(policy.decoder.layers[0].self_attn.embed_dim),
            opt_level=1,
        )
        opt.save_model_to_file(str(dst))
        return {
            "ok": True,
            "fused": {k: v for k, v in opt.get_fused_operator_statistics().items() if v},
        }
    except Exception as err:  # the optimiser raises many kinds; report, do not fail the run
        return {"ok": False, "error": f"{type(err).__name__}: {err}"[:300]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    command = "python benchmarks/latency/roofline.py " + " ".join(
        map(shlex.quote, sys.argv[1:] if argv is None else argv)
    )
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    spec = PRESETS["dp-t"]().pruned("2:8").with_sampler("consistency", 4)
    graph = spec.sampler_graph()
    inputs = graph.example_inputs(batch=1)
    flops = count_flops(graph, *inputs.values()).flops
    rec = MatmulShapes()
    with torch.no_grad(), rec:
        graph(*inputs.values())
    roof_flops = sum(2 * b * m * k * n for b, m, k, n in rec.shapes)
    with tempfile.TemporaryDirectory() as tmp:
        w = Path(tmp)
        export(spec.sampler, w / "unrolled.onnx", cond=spec.condition(), parity_draws=2)
        export(spec.sampler, w / "loop.onnx", cond=spec.condition(), loop=True, parity_draws=2)
        import onnx

        onnx.save(roofline_model(rec.shapes), str(w / "roofline.onnx"))
        fusion = transformer_optimized(w / "unrolled.onnx", w / "fused.onnx", spec)
        feeds = to_numpy_feeds(inputs)
        rng = np.random.default_rng(1)
        roof_feeds = {
            f"a{i}": rng.standard_normal([m, k] if b == 1 else [b, m, k]).astype(np.float32)
            for i, (b, m, k, n) in enumerate(rec.shapes)
        }
        sessions = {
            f"unrolled-{lv}": session(w / "unrolled.onnx", lv)
            for lv in ("basic", "extended", "all")
        }
        sessions["loop-all"] = session(w / "loop.onnx")
        if fusion["ok"]:
            sessions["fused-all"] = session(w / "fused.onnx")
        calls = {k: (lambda s=s: s.run(None, feeds)) for k, s in sessions.items()}
        roof = session(w / "roofline.onnx")
        calls["roofline"] = lambda: roof.run(None, roof_feeds)
        times = time_interleaved(calls, rounds=a.rounds, per_round=5, warmup=3)
    stats = {}
    for k, ts in times.items():
        t = np.asarray(ts)
        f = roof_flops if k == "roofline" else flops
        stats[k] = {
            "median_ms": float(np.median(t) * 1e3),
            "min_ms": float(t.min() * 1e3),
            "gflops_per_s_median": f / np.median(t) / 1e9,
            "gflops_per_s_best": f / t.min() / 1e9,
        }
    roof_med, roof_best = (
        stats["roofline"]["gflops_per_s_median"],
        stats["roofline"]["gflops_per_s_best"],
    )
    for s in stats.values():
        s["fraction_of_roofline_median"] = s["gflops_per_s_median"] / roof_med
        s["fraction_of_roofline_best"] = s["gflops_per_s_best"] / roof_best
    data = {
        "command": command,
        "started": started,
        "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "load_avg_1m": {"start": load0[0], "end": os.getloadavg()[0]},
        "machine": machine_info(),
        "sampler": "dp-t preset, D2 (2:8), consistency x 4, batch 1, ONNX Runtime CPU, 1 thread",
        "sampler_gflops": flops / 1e9,
        "roofline_gflops": roof_flops / 1e9,
        "matmuls": len(rec.shapes),
        "transformer_optimizer": fusion,
        "rows": stats,
        "target": "sampler >= 67 % of the roofline (issue #18)",
    }
    lines = [
        "# Roofline: the D2 x 4 sampler vs ONNX Runtime matmuls of its own shapes",
        "",
        f"- **command**: `{command}`",
        f"- **measured (UTC)**: {started} to {data['finished']}; load average (1 min) "
        f"{load0[0]:.2f} / {data['load_avg_1m']['end']:.2f} (start / end): a shared machine, "
        "read the fractions (timed round-robin in one run)",
        f"- **sampler**: {data['sampler']}; {flops / 1e9:.4f} GFLOPs per call (2 x MACs of its "
        f"matmuls); the roofline graph runs its {len(rec.shapes)} products "
        f"({roof_flops / 1e9:.4f} GFLOPs)",
        f"- **transformer optimiser**: {json.dumps(fusion)}",
        "",
        "| graph | median ms | best ms | GFLOP/s (median) | of roofline (median) | of roofline (best) |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for k, s in stats.items():
        lines.append(
            f"| {k} | {s['median_ms']:.3f} | {s['min_ms']:.3f} | {s['gflops_per_s_median']:.1f} | "
            f"{s['fraction_of_roofline_median']:.0%} | {s['fraction_of_roofline_best']:.0%} |"
        )
    best = max((s["fraction_of_roofline_median"], k) for k, s in stats.items() if k != "roofline")
    met = "met" if best[0] >= 0.67 else f"**missed** by {67 - 100 * best[0]:.0f} points"
    lines += ["", f"Target >= 67 % of the roofline: best graph `{best[1]}` {best[0]:.0%} ({met})."]
    a.out.mkdir(parents=True, exist_ok=True)
    for name, text in (
        ("roofline.json", json.dumps(data, indent=2)),
        ("roofline.md", "\n".join(lines) + "\n"),
    ):
        with atomic_path(a.out / name) as tmp:
            Path(tmp).write_text(text)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
