"""Quantised ONNX Runtime samplers vs the fp32 teacher (issue #18 item 4, the ORT part).

On the ``dp-t`` preset (image config, 256 wide; random weights: latency does not depend on
them), ONNX Runtime CPU, one thread, batch 1, timed round-robin in one run: the D4 and D2 (N:8)
x 4-step consistency samplers exported fp32 and quantised by
:func:`policyprune.deploy.quantize.quantize_onnx` (fp16, int8 dynamic, int8 static QDQ
calibrated on 64 random condition windows), against the fp32 teacher's denoiser call x 100 (the
8-layer DDPM-100 sampler). Each quantised graph's error vs its fp32 graph on random feeds is
reported, not bounded; closed-loop scores of quantised students are not in this file.

Usage:
    python benchmarks/latency/quantized.py        # ~4 minutes on 2 loaded cores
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

import numpy as np
import torch

from policyprune.adapters.dpt.presets import PRESETS
from policyprune.atomic import atomic_path
from policyprune.bench import machine_info
from policyprune.bench.latency import time_interleaved
from policyprune.deploy import export, export_onnx, ort_session
from policyprune.deploy.onnx import to_numpy_feeds
from policyprune.deploy.quantize import calibration_feeds, quantize_onnx

HERE = Path(__file__).resolve().parent
PRECISIONS = ("fp16", "int8-dynamic", "int8-static")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    command = "python benchmarks/latency/quantized.py " + " ".join(
        map(shlex.quote, sys.argv[1:] if argv is None else argv)
    )
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    rows, calls = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        w = Path(tmp)
        teacher = PRESETS["dp-t"]()
        den = teacher.denoiser().graph
        export_onnx(den, w / "teacher-call.onnx")
        s_call = ort_session(w / "teacher-call.onnx", threads=1)
        f_call = to_numpy_feeds(den.example_inputs(batch=1))
        calls["teacher-call-fp32"] = lambda: s_call.run(None, f_call)
        for name, scheme in (("D4", "4:8"), ("D2", "2:8")):
            spec = teacher.pruned(scheme).with_sampler("consistency", 4)
            src = w / f"{name}.onnx"
            export(spec.sampler, src, cond=spec.condition(), parity_draws=2)
            feeds = to_numpy_feeds(spec.sampler_graph().example_inputs(batch=1))
            paths = {"fp32": src}
            g = torch.Generator().manual_seed(0)
            cond = spec.sampler_graph().example_inputs(batch=64, generator=g)["cond"].numpy()
            for prec in PRECISIONS:
                dst = w / f"{name}-{prec}.onnx"
                calib = calibration_feeds(src, {"cond": cond}) if prec == "int8-static" else None
                r = quantize_onnx(src, dst, prec, calibration=calib)
                rows[f"{name}-{prec}"] = {
                    "bytes": r.size_bytes,
                    "fp32_bytes": r.source_size_bytes,
                    "max_abs_err": r.max_abs_err,
                    "mean_abs_err": r.mean_abs_err,
                    "rel_err": r.rel_err,
                }
                paths[prec] = dst
            rows.setdefault(f"{name}-fp32", {"bytes": src.stat().st_size})
            for prec, path in paths.items():
                s = ort_session(path, threads=1)
                calls[f"{name}-{prec}"] = lambda s=s, f=feeds: s.run(None, f)
        times = time_interleaved(calls, rounds=a.rounds, per_round=5, warmup=3)
    med = {k: float(np.median(v) * 1e3) for k, v in times.items()}
    best = {k: float(np.min(v) * 1e3) for k, v in times.items()}
    teacher_ms = 100 * med["teacher-call-fp32"]
    for k in med:
        if k == "teacher-call-fp32":
            continue
        rows[k].update(
            median_ms=med[k],
            min_ms=best[k],
            speedup_vs_teacher_median=teacher_ms / med[k],
            speedup_vs_teacher_best=100 * best["teacher-call-fp32"] / best[k],
        )
    data = {
        "command": command,
        "started": started,
        "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "load_avg_1m": {"start": load0[0], "end": os.getloadavg()[0]},
        "machine": machine_info(),
        "teacher": {"call_median_ms": med["teacher-call-fp32"], "x100_median_ms": teacher_ms},
        "rows": rows,
        "target": "int8 D2 x 4 >= 150x faster than the fp32 8-layer DDPM-100 teacher (stretch 200x)",
    }
    lines = [
        "# Quantised ONNX Runtime samplers vs the fp32 teacher (dp-t preset, 1 thread, batch 1)",
        "",
        f"- **command**: `{command}`",
        f"- **measured (UTC)**: {started} to {data['finished']}; load average (1 min) "
        f"{load0[0]:.2f} / {data['load_avg_1m']['end']:.2f}: a shared machine, read the ratios "
        "(timed round-robin in one run)",
        f"- **teacher**: fp32 denoiser call {med['teacher-call-fp32']:.3f} ms (median) x 100 = "
        f"{teacher_ms:.1f} ms",
        "",
        "| sampler | MB | median ms | best ms | vs teacher (median) | vs teacher (best) | max abs err vs fp32 | rel err |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for k, r in rows.items():
        err = f"{r['max_abs_err']:.2e} | {r['rel_err']:.3f}" if "max_abs_err" in r else "— | —"
        lines.append(
            f"| {k} | {r['bytes'] / 1e6:.1f} | {r['median_ms']:.3f} | {r['min_ms']:.3f} | "
            f"{r['speedup_vs_teacher_median']:.0f}x | {r['speedup_vs_teacher_best']:.0f}x | {err} |"
        )
    best_int8 = max(rows[k]["speedup_vs_teacher_median"] for k in rows if k.startswith("D2-int8"))
    status = "met" if best_int8 >= 150 else f"**missed** ({best_int8:.0f}x)"
    lines += ["", f"Target int8 D2 x 4 >= 150x the fp32 teacher (median): {status}."]
    a.out.mkdir(parents=True, exist_ok=True)
    for name, text in (
        ("quantized.json", json.dumps(data, indent=2)),
        ("quantized.md", "\n".join(lines) + "\n"),
    ):
        with atomic_path(a.out / name) as tmp:
            Path(tmp).write_text(text)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
