"""Loop export vs unrolled export on the ``dp-t`` preset (issue #18 item 1).

For DP-T 8 layers x DDPM-100 and D6 / D4 / D2 (N:8) x 4-step consistency, on ONNX Runtime (CPU,
one thread): the export time and file size of the loop graph (``export(..., loop=True)``) and of
the unrolled graph, and the latency of each whole-sampler graph against K x one denoiser call,
all timed round-robin in one run (``time_interleaved``: a slowdown of the shared machine falls on
every graph alike). The 100-step teacher is not exported unrolled: ~30 minutes by the issue's
estimate; its unrolled column is empty. Weights are random (latency does not depend on them).

Usage:
    python benchmarks/latency/loop_export.py            # ~5 minutes on 2 loaded cores
    python benchmarks/latency/loop_export.py --quick    # D2 only, few rounds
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

from policyprune.adapters.dpt.presets import PRESETS
from policyprune.atomic import atomic_path
from policyprune.bench import machine_info
from policyprune.bench.latency import time_interleaved
from policyprune.deploy import export, export_onnx, ort_session
from policyprune.deploy.onnx import to_numpy_feeds

HERE = Path(__file__).resolve().parent
VARIANTS = [
    ("8L", None, "ddpm", 100),
    ("D6", "6:8", "consistency", 4),
    ("D4", "4:8", "consistency", 4),
    ("D2", "2:8", "consistency", 4),
]


def _stats(times: list[float]) -> dict[str, float]:
    a = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(a)), "min_ms": float(a.min()), "n": int(a.size)}


def measure(name: str, scheme: str | None, kind: str, nfe: int, rounds: int, work: Path) -> dict:
    """One variant: exports (loop, unrolled when K <= 10, one denoiser call) and their latency."""
    spec = PRESETS["dp-t"]()
    if scheme:
        spec = spec.pruned(scheme)
    spec = spec.with_sampler(kind, nfe)
    sampler, cond = spec.sampler, spec.condition()
    row: dict[str, Any] = {"variant": name, "scheme": scheme, "sampler": kind, "nfe": nfe}
    t0 = time.perf_counter()
    loop = export(sampler, work / f"{name}-loop.onnx", cond=cond, loop=True, parity_draws=2)
    row["loop"] = {
        "export_s": time.perf_counter() - t0,
        "bytes": loop.spec.size_bytes,
        "parity_max_abs_err": loop.parity.max_abs_err,
    }
    files = {"loop": loop.path}
    if nfe <= 10:
        t0 = time.perf_counter()
        unrolled = export(sampler, work / f"{name}-unrolled.onnx", cond=cond, parity_draws=2)
        row["unrolled"] = {
            "export_s": time.perf_counter() - t0,
            "bytes": unrolled.spec.size_bytes,
            "parity_max_abs_err": unrolled.parity.max_abs_err,
        }
        files["unrolled"] = unrolled.path
    den = spec.denoiser().graph
    export_onnx(den, work / f"{name}-call.onnx")
    files["call"] = work / f"{name}-call.onnx"
    graph = spec.sampler_graph()
    feeds = to_numpy_feeds(graph.example_inputs(batch=1))
    call_feeds = to_numpy_feeds(den.example_inputs(batch=1))
    sessions = {k: ort_session(p, threads=1) for k, p in files.items()}
    calls = {
        k: (lambda s=s, f=(call_feeds if k == "call" else feeds): s.run(None, f))
        for k, s in sessions.items()
    }
    per_round = 1 if nfe > 10 else 5
    times = time_interleaved(calls, rounds=rounds, per_round=per_round, warmup=2)
    for k, ts in times.items():
        row.setdefault(k, {}).update(_stats(ts))
    one = row["call"]
    for k in ("loop", "unrolled"):
        if k in row:
            row[k]["vs_k_calls_median"] = row[k]["median_ms"] / (nfe * one["median_ms"])
            row[k]["vs_k_calls_min"] = row[k]["min_ms"] / (nfe * one["min_ms"])
    return row


def write(rows: list[dict], out: Path, command: str, started: str, load: tuple) -> None:
    data = {
        "command": command,
        "started": started,
        "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "load_avg_1m": {"start": load[0], "end": os.getloadavg()[0]},
        "machine": machine_info(),
        "backend": "onnxruntime CPU, 1 thread, batch 1",
        "rows": rows,
    }
    lines = [
        "# Loop export vs unrolled export (dp-t preset, ONNX Runtime, 1 thread)",
        "",
        f"- **command**: `{command}`",
        f"- **measured (UTC)**: {started} to {data['finished']}; load average (1 min) "
        f"{load[0]:.2f} at the start, {data['load_avg_1m']['end']:.2f} at the end (shared machine:"
        " read the ratios, which were timed round-robin in one run)",
        f"- **machine**: {json.dumps(data['machine'])}",
        "",
        "| variant | NFE | loop export (s) | unrolled export (s) | loop MB | unrolled MB | "
        "one call (ms) | loop graph (ms) | unrolled graph (ms) | loop / (K x call) median, min "
        "| unrolled / (K x call) median, min |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]

    def cell(r: dict, k: str, f: str, fmt: str = "{:.2f}") -> str:
        return fmt.format(r[k][f]) if k in r and f in r[k] else "—"

    for r in rows:
        ratio = {
            k: (f"{r[k]['vs_k_calls_median']:.3f}, {r[k]['vs_k_calls_min']:.3f}" if k in r else "—")
            for k in ("loop", "unrolled")
        }
        lines.append(
            f"| {r['variant']} | {r['nfe']} | {cell(r, 'loop', 'export_s', '{:.1f}')} | "
            f"{cell(r, 'unrolled', 'export_s', '{:.1f}')} | "
            f"{r['loop']['bytes'] / 1e6:.1f} | "
            + (f"{r['unrolled']['bytes'] / 1e6:.1f}" if "unrolled" in r else "—")
            + f" | {cell(r, 'call', 'median_ms', '{:.3f}')} | {cell(r, 'loop', 'median_ms')} | "
            f"{cell(r, 'unrolled', 'median_ms')} | {ratio['loop']} | {ratio['unrolled']} |"
        )
    lines += [
        "",
        "Target (issue #18): the 100-step teacher exports in <= 60 s; whole graph <= 1.05 x K x "
        "one call. The unrolled 100-step teacher is not exported (about 30 minutes).",
    ]
    for name, text in (
        ("loop_export.json", json.dumps(data, indent=2)),
        ("loop_export.md", "\n".join(lines) + "\n"),
    ):
        with atomic_path(out / name) as tmp:
            Path(tmp).write_text(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="D2 only, 3 rounds")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    command = "python benchmarks/latency/loop_export.py " + " ".join(
        map(shlex.quote, sys.argv[1:] if argv is None else argv)
    )
    started = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")
    load = os.getloadavg()
    variants = VARIANTS[-1:] if a.quick else VARIANTS
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for v in variants:
            rows.append(measure(*v, rounds=3 if a.quick else a.rounds, work=Path(tmp)))
            print(json.dumps(rows[-1]), flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    write(rows, a.out, command, started, load)
    print(f"wrote {a.out / 'loop_export.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
