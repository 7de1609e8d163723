"""Whole-policy graphs (issue #18 item 2): observation in, executed action chunk out, exported
with :func:`policyprune.deploy.policy_graph.export_policy` and checked against the torch policy
on 20 random draws (batches 1 and 3), then timed round-robin in one process on ONNX Runtime.

Rows:

* **Push-T low-dim** (the trained teacher of ``benchmarks/pusht/results/teacher`` and the
  committed D4 x 4 student): normaliser (min-max, as a graph constant), sampler, un-normaliser
  and the executed steps ``[To - 1, To - 1 + Ta)``. The teacher's 100 DDPM steps go in as an
  ONNX ``Loop``; the student's 4 steps unrolled;
* **DP-T image** (``dp-t`` preset, random weights: cost only): ResNet-18 observation encoder +
  8L x 100 DDPM (loop) vs the D2 x 4 consistency sampler (SVD-selected blocks, unrolled);
* **MDT-V** (``mdt-v`` preset, CALVIN paper config with its stand-in encoders, random
  weights): encoders in front of the hoisted condition encoder, consistency x 4.

Writes ``results/policy_graph.{json,md}`` with the command, date and load.

Usage:
    python benchmarks/latency/policy_graph.py            # all rows (~5 min on 2 cores)
    python benchmarks/latency/policy_graph.py --quick    # Push-T low-dim only, 3 rounds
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
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))  # benchmarks.pusht (the trained Push-T models) from a script
TEACHER = ROOT / "benchmarks/pusht/results/teacher"
STUDENT = ROOT / "benchmarks/pusht/results/students/4-8-learned+ddpm6000-traj-4"
DRAWS = 20
TOL = 1e-4


def _now() -> str:
    return dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds")


def pusht_graphs() -> dict[str, Any]:
    """The Push-T low-dim teacher (DDPM-100) and D4 x 4 student as PolicyGraphs."""
    from benchmarks.pusht.table2 import (
        Teacher,
        load_student_info,
        load_student_model,
        student_sampler,
    )
    from policyprune import get_adapter
    from policyprune.bench.spec import PolicySpec
    from policyprune.deploy.policy_graph import AffineNormalizer, PolicyGraph, executed_steps
    from policyprune.sampling import DDPMSampler

    teacher = Teacher.load(TEACHER)
    cfg = teacher.cfg
    obs, act = teacher.normalizer.params["obs"], teacher.normalizer.params["action"]
    norm = {
        "cond": AffineNormalizer(torch.from_numpy(obs["scale"]), torch.from_numpy(obs["offset"]))
    }
    unnorm = AffineNormalizer(
        torch.from_numpy(act["scale"]), torch.from_numpy(act["offset"]), inverse=True
    )
    steps = executed_steps(cfg.n_obs_steps, cfg.n_action_steps)

    def graph(model: torch.nn.Module, sampler: torch.nn.Module, name: str) -> Any:
        spec = replace(PolicySpec.from_policy(model, name=name), sampler=sampler)
        return PolicyGraph.from_spec(spec, norm, unnorm, action_steps=steps)

    ddpm = DDPMSampler(teacher.model, get_adapter(teacher.model), cfg.schedule(), 100)
    info = load_student_info(STUDENT)
    student, _ = load_student_model(STUDENT, cfg)
    return {
        "pusht-lowdim 8L x DDPM-100": (graph(teacher.model, ddpm, "teacher"), True),
        "pusht-lowdim D4 x 4 (traj4 student)": (
            graph(student, student_sampler(student, cfg, info, 4), "D4x4"),
            False,
        ),
    }


def image_graphs() -> dict[str, Any]:
    """DP-T image (ResNet-18 encoder): 8L x DDPM-100 teacher vs D2 x 4 consistency."""
    from policyprune.adapters.dpt.presets import PRESETS
    from policyprune.deploy.policy_graph import PolicyGraph

    base = PRESETS["dp-t"](batch=1)
    teacher = base.with_sampler("ddpm", 100)
    d2 = base.pruned("2:8", method="svd").with_sampler("consistency", 4)
    return {
        "dp-t image 8L x DDPM-100": (PolicyGraph.from_spec(teacher), True),
        "dp-t image D2 x 4": (PolicyGraph.from_spec(d2), False),
    }


def mdtv_graphs() -> dict[str, Any]:
    """MDT-V (paper config, stand-in encoders) as a 4-step consistency policy."""
    from policyprune.adapters.mdtv.presets import PRESETS
    from policyprune.deploy.policy_graph import PolicyGraph

    spec = PRESETS["mdt-v"](batch=1).with_sampler("consistency", 4)
    return {"mdt-v consistency x 4": (PolicyGraph.from_spec(spec), False)}


def export_rows(graphs: dict[str, Any], work: Path, say: Any) -> tuple[list[dict], dict]:
    """Export each graph (parity-checked), return rows and ``{name: session}``."""
    from policyprune.deploy.onnx import ort_session
    from policyprune.deploy.policy_graph import export_policy

    rows, sessions = [], {}
    for i, (name, (graph, loop)) in enumerate(graphs.items()):
        say(f"export {name} ({'loop' if loop else 'unrolled'})")
        path = work / f"policy{i}.onnx"
        start = time.perf_counter()
        result = export_policy(graph, path, loop=loop, parity_draws=DRAWS, tol=TOL)
        seconds = time.perf_counter() - start
        parity = result.parity
        rows.append(
            {
                "policy": name,
                "graph": "loop" if loop else "unrolled",
                "inputs": [t.to_json() for t in result.spec.inputs],
                "output": result.spec.outputs[0].to_json(),
                "export_s": round(seconds, 2),
                "mb": round(result.spec.size_bytes / 1e6, 2),
                "parity_draws": parity.draws,
                "parity_max_abs_err": parity.max_abs_err,
                "parity_units": parity.units,
                "parity_passed": parity.passed and parity.max_abs_err <= TOL,
                "params": sum(p.numel() for p in graph.parameters()),
            }
        )
        sessions[name] = (ort_session(path, threads=1), graph)
    return rows, sessions


def time_rows(rows: list[dict], sessions: dict, rounds: int) -> None:
    """Round-robin timing of every exported policy, one call = one action chunk."""
    from policyprune.bench.latency import time_interleaved
    from policyprune.deploy.onnx import to_numpy_feeds

    calls = {}
    for name, (session, graph) in sessions.items():
        feeds = to_numpy_feeds(
            graph.example_inputs(batch=1, generator=torch.Generator().manual_seed(0))
        )
        calls[name] = lambda s=session, f=feeds: s.run(None, f)
    times = time_interleaved(calls, rounds=rounds, per_round=3, warmup=2)
    for row in rows:
        t = np.array(times[row["policy"]]) * 1e3
        row.update(median_ms=float(np.median(t)), min_ms=float(t.min()), n=int(t.size))


def speedups(rows: list[dict]) -> list[dict]:
    """Teacher / student whole-policy ratios within each family (same run)."""
    out = []
    for family in ("pusht-lowdim", "dp-t image"):
        mine = [r for r in rows if r["policy"].startswith(family)]
        if len(mine) == 2 and all("median_ms" in r for r in mine):
            big, small = mine
            out.append(
                {
                    "family": family,
                    "teacher": big["policy"],
                    "student": small["policy"],
                    "median": big["median_ms"] / small["median_ms"],
                    "best": big["min_ms"] / small["min_ms"],
                }
            )
    return out


def markdown(doc: dict[str, Any]) -> str:
    lines = [
        "# Whole-policy graphs: observation in, action chunk out (ONNX Runtime, 1 thread)",
        "",
        f"- **command**: `{doc['command']}`",
        (
            f"- **measured (UTC)**: {doc['started']} to {doc['finished']}; load average (1 min) "
            f"{doc['load_avg_1m']['start']:.2f} / {doc['load_avg_1m']['end']:.2f} (start / end): "
            "a shared machine, read the ratios (timed round-robin in one run)"
        ),
        f"- **parity**: ONNX Runtime vs the torch policy, max abs error over {DRAWS} random draws "
        f"(batches 1 and 3), target <= {TOL:g}; for a policy with an affine un-normaliser the "
        "error is in the sampler's normalised action units (x the un-normaliser's scale: Push-T "
        "actions are pixels, where float32 rounding alone is ~1e-4)",
        "- Push-T rows are trained models (`benchmarks/pusht/results`); DP-T image and MDT-V "
        "have random weights (cost and parity only)",
        "",
        "| policy | graph | params (M) | MB | export (s) | parity max abs err (units) | parity | "
        "median ms | best ms |",
        "|---|---|---:|---:|---:|---:|---|---:|---:|",
    ]
    for r in doc["rows"]:
        lines.append(
            f"| {r['policy']} | {r['graph']} | {r['params'] / 1e6:.2f} | {r['mb']:.1f} | "
            f"{r['export_s']:.1f} | {r['parity_max_abs_err']:.2e} ({r['parity_units']}) | "
            f"{'pass' if r['parity_passed'] else '**FAIL**'} | {r.get('median_ms', float('nan')):.2f} | "
            f"{r.get('min_ms', float('nan')):.2f} |"
        )
    if doc["speedups"]:
        lines += ["", "Whole policy, teacher / compressed (same run):", ""]
        for s in doc["speedups"]:
            lines.append(
                f"- {s['family']}: {s['median']:.1f}x (median), {s['best']:.1f}x (fastest calls)"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="Push-T low-dim only, 3 rounds")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    command = "python benchmarks/latency/policy_graph.py " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])
    )
    started, load0 = _now(), os.getloadavg()[0]

    def say(msg: str) -> None:
        print(f"  .. {msg}", file=sys.stderr, flush=True)

    graphs = pusht_graphs()
    if not args.quick:
        graphs.update(image_graphs())
        graphs.update(mdtv_graphs())
    with tempfile.TemporaryDirectory(prefix="pp-policy-") as tmp:
        rows, sessions = export_rows(graphs, Path(tmp), say)
        say("timing")
        time_rows(rows, sessions, 3 if args.quick else args.rounds)
    from policyprune.atomic import atomic_path
    from policyprune.bench import machine_info

    doc = {
        "command": command.strip(),
        "started": started,
        "finished": _now(),
        "load_avg_1m": {"start": load0, "end": os.getloadavg()[0]},
        "machine": machine_info(1),
        "backend": "onnxruntime CPU, 1 thread, batch 1",
        "parity": {"draws": DRAWS, "tol": TOL},
        "rows": rows,
        "speedups": speedups(rows),
    }
    stem = "policy_graph-quick" if args.quick else "policy_graph"
    args.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out / f"{stem}.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=2) + "\n")
    with atomic_path(args.out / f"{stem}.md") as tmp:
        tmp.write_text(markdown(doc))
    print(markdown(doc))
    return 0 if all(r["parity_passed"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
