"""Reproduce LightDP's Table 1 layout and Table 2 latency columns on this machine.

* Table 1 (DP-T, Push-T image): observation encoder / denoiser per call / NFE / totals at
  100 DDPM steps, on torch (eager) and ONNX Runtime (CPU EP); Core ML reported unavailable off
  macOS.
* Table 2: DP-T 8 layers x 100 NFE (DDPM) and D6 / D4 / D2 (N:8 depth pruning) x 4 NFE
  (multistep consistency sampler): params, GFLOPs, denoiser total, whole sampler.
* Checks: whole-sampler ONNX latency vs K x one denoiser call (target <= 1.05x), ONNX Runtime
  sampler vs the torch eager loop at batch 1, and the 8L x 100 vs D2 x 4 speedup (paper: 93x
  on an iPhone 13 for the denoiser).

Weights are random (latency does not depend on them). Writes ``results/latency.md`` and
``results/latency.json`` with the exact command, machine and date.

Usage:
    python benchmarks/latency/run.py                 # full run (several minutes on 2 cores)
    python benchmarks/latency/run.py --quick         # smoke run: D2 only, few repeats
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from policyprune.adapters.dpt.presets import PRESETS
from policyprune.atomic import atomic_path
from policyprune.bench import analyze, machine_info
from policyprune.bench.analysis import Analysis
from policyprune.bench.report import fmt_ms

HERE = Path(__file__).resolve().parent
BACKENDS = ["torch", "onnxruntime", "coreml"]
MEASURED = ["torch", "onnxruntime"]
#: LightDP Table 1 / Table 2 on an iPhone 13 (Core ML, ANE): for side-by-side reading.
PAPER = {
    "table1": {
        "ie_ms": 1.28,
        "ie_params_m": 11.2,
        "dt_ms": 0.906,
        "dt_params_m": 8.97,
        "dt_total_ms": 90.6,
    },
    "table2": {
        "8L": (8.97, 100, 4.39, 90.6),
        "D6": (6.87, 4, 0.134, 4.79),
        "D4": (4.76, 4, 0.091, 2.72),
        "D2": (2.65, 4, 0.049, 0.97),
    },
    "speedup": 93,
}
VARIANTS = [
    ("8L", None, "ddpm", 100),
    ("D6", "6:8", "consistency", 4),
    ("D4", "4:8", "consistency", 4),
    ("D2", "2:8", "consistency", 4),
]


def _ms(a: Analysis, what: str, backend: str, stat: str = "median") -> float | None:
    timed = a.sampler if what == "sampler" else next(c for c in a.components if c.role == what)
    return timed.ms(backend) if stat == "median" else timed.min_ms(backend)


def _scale(x: float | None, k: int) -> float | None:
    return None if x is None else x * k


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else a / b


def _x(r: float | None, nd: int = 2) -> str:
    return "n/a" if r is None else f"{r:.{nd}f}x"


def run(args: argparse.Namespace) -> dict[str, Any]:
    kw = {
        "warmup": args.warmup,
        "repeats": args.repeats,
        "budget_s": args.budget,
        "threads": args.threads,
        "max_graph_nfe": 8,
        "progress": (lambda m: print(f"  .. {m}", file=sys.stderr, flush=True)),
    }
    base = PRESETS["dp-t"](batch=1)
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    print("Table 1: dp-t (encoder + 8L x 100 DDPM)", file=sys.stderr)
    table1 = analyze(base, BACKENDS, **kw)
    variants: dict[str, Analysis] = {}
    bare = dataclasses.replace(base, encoders=[])  # Table 2 times the denoiser side only
    for name, scheme, sampler, nfe in VARIANTS:
        if args.quick and name not in ("8L", "D2"):
            continue
        print(f"Table 2: {name}", file=sys.stderr)
        spec = bare.pruned(scheme, method="svd") if scheme else bare
        if name == "8L":
            variants[name] = table1  # the same run's 8L x 100 numbers, no second measurement
            continue
        variants[name] = analyze(
            spec.with_sampler(sampler, nfe, name=f"DP-T-{name}"), BACKENDS, **kw
        )
    return {
        "table1": table1,
        "variants": variants,
        "seconds": time.perf_counter() - t0,
        "load_start": load_start,
        "load_end": os.getloadavg()[0],
    }


def checks(res: dict[str, Any]) -> dict[str, Any]:
    """The derived ratios the issue asks for."""
    out: dict[str, Any] = {
        "sampler_vs_k_calls": {},
        "ort_vs_torch_sampler": {},
        "speedup_8L100_vs_D2x4": {},
    }
    for name, a in res["variants"].items():
        if a.sampler.nfe > 8:
            continue
        k = a.sampler.nfe
        out["sampler_vs_k_calls"][name] = {
            b: {
                stat: _ratio(_ms(a, "sampler", b, stat), _scale(_ms(a, "denoiser", b, stat), k))
                for stat in ("median", "min")
            }
            for b in MEASURED
        }
        out["ort_vs_torch_sampler"][name] = {
            stat: _ratio(_ms(a, "sampler", "torch", stat), _ms(a, "sampler", "onnxruntime", stat))
            for stat in ("median", "min")
        }
    big, small = res["variants"].get("8L"), res["variants"].get("D2")
    if big and small:
        for b in MEASURED:
            out["speedup_8L100_vs_D2x4"][b] = {
                "denoiser_total": _ratio(big.denoiser_total_ms(b), small.denoiser_total_ms(b)),
                "sampler": _ratio(
                    big.sampler.ms(b) or big.denoiser_total_ms(b), small.sampler.ms(b)
                ),
            }
    return out


def markdown(
    res: dict[str, Any], chk: dict[str, Any], command: str, machine: dict[str, Any]
) -> str:
    t1: Analysis = res["table1"]
    enc = next(c for c in t1.components if c.role == "encoder")
    den = next(c for c in t1.components if c.role == "denoiser")
    p1 = PAPER["table1"]
    lines = [
        "# Latency: LightDP Table 1 and Table 2 on this machine",
        "",
        f"- Command: `{command}`",
        f"- Date (UTC): {machine['date']}",
        (
            f"- Machine: {machine['processor']}, {machine['cpu_count']} cores visible, "
            f"{machine['platform']}; Python {machine['python']}, torch {machine['torch']}, "
            f"onnxruntime {machine['onnxruntime']}"
        ),
        (
            f"- Settings: batch 1, {t1.settings['threads']} intra-op thread(s), "
            f"warm-up {t1.settings['warmup']}, up to {t1.settings['repeats']} timed calls per "
            f"graph (stopping after {t1.settings['budget_s']} s, at least 3); medians "
            "(p90 in the JSON)"
        ),
        (
            f"- **Shared machine**: the 2 cores are shared with ~5 other workers (load average "
            f"{res['load_start']:.1f} at the start, {res['load_end']:.1f} at the end), so "
            "timings are noisy (10-50 % run to run) and slower than on an idle machine. Read "
            "ratios measured in the same run, not absolute numbers."
        ),
        (
            "- Weights are random (`dp-t` preset): cost only. Core ML: "
            f"{next(iter(t1.sampler.unavailable.get('coreml', 'n/a').split(';')))}."
        ),
        f"- Whole run: {res['seconds'] / 60:.1f} min.",
        "",
        "## Table 1 layout: DP-T (Push-T image), 100 DDPM steps",
        "",
        (
            "| | IE (torch) | DT (torch) | IE (ORT CPU) | DT (ORT CPU) | IE (paper, iPhone 13) "
            "| DT (paper, iPhone 13) |"
        ),
        "|---|---:|---:|---:|---:|---:|---:|",
        (
            f"| Latency / call (ms) | {fmt_ms(enc.ms('torch'))} | {fmt_ms(den.ms('torch'))} | "
            f"{fmt_ms(enc.ms('onnxruntime'))} | {fmt_ms(den.ms('onnxruntime'))} | "
            f"{p1['ie_ms']} | {p1['dt_ms']} |"
        ),
        (
            f"| Parameter (M) | {enc.params / 1e6:.2f} | {den.params / 1e6:.2f} | "
            f"{enc.params / 1e6:.2f} | {den.params / 1e6:.2f} | {p1['ie_params_m']} | "
            f"{p1['dt_params_m']} |"
        ),
        (
            f"| GFLOPs / call | {enc.gflops_per_call:.3f} | {den.gflops_per_call:.4f} | "
            f"{enc.gflops_per_call:.3f} | {den.gflops_per_call:.4f} | | |"
        ),
        f"| NFE | 1 | {den.calls} | 1 | {den.calls} | 1 | 100 |",
        (
            f"| Total latency (ms) | {fmt_ms(enc.total_ms('torch'))} | "
            f"{fmt_ms(den.total_ms('torch'))} | {fmt_ms(enc.total_ms('onnxruntime'))} | "
            f"{fmt_ms(den.total_ms('onnxruntime'))} | {p1['ie_ms']} | {p1['dt_total_ms']} |"
        ),
        "",
        (
            f"Whole sampler measured as one call: torch eager loop "
            f"{fmt_ms(t1.sampler.ms('torch'))} ms (vs {fmt_ms(den.total_ms('torch'))} ms = per "
            "call x 100). ONNX Runtime: the 100-step graph is not exported (the unrolled export "
            f"grows with steps x layers: {_export_note(res)}), so its total is per call x NFE. "
            "Sampler total "
            f"(IE + DT): torch {fmt_ms(t1.total_latency_ms('torch'))} ms, ORT "
            f"{fmt_ms(t1.total_latency_ms('onnxruntime'))} ms."
        ),
        "",
        "## Table 2 latency columns: depth x NFE",
        "",
        (
            "GFLOPs are 2 x MACs per sample (FlopCounterMode, SDPA math backend), per denoiser "
            "call and per action chunk (x NFE). Latency columns are the denoiser side only "
            "(as the paper's Table 2): per call x NFE, and the whole sampler timed as one call "
            "(one ONNX graph for 4 NFE; the eager loop in torch)."
        ),
        "",
        (
            "| model | depth | params (M) | NFE | GFLOPs / call | GFLOPs / chunk | "
            "DT total torch (ms) | DT total ORT (ms) | sampler torch (ms) | sampler ORT (ms) | "
            "paper: params / GFLOPs / ms |"
        ),
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for name, a in res["variants"].items():
        d = next(c for c in a.components if c.role == "denoiser")
        depth = 8 if name == "8L" else int(name[1:])
        pp_, pn, pg, pl = PAPER["table2"][name]
        lines.append(
            f"| DP-T{'' if name == '8L' else '-' + name} | {depth} | {d.params / 1e6:.2f} | "
            f"{d.calls} | {d.gflops_per_call:.4f} | {d.gflops_per_call * d.calls:.3f} | "
            f"{fmt_ms(d.total_ms('torch'))} | {fmt_ms(d.total_ms('onnxruntime'))} | "
            f"{fmt_ms(a.sampler.ms('torch'))} | {fmt_ms(a.sampler.ms('onnxruntime'))} | "
            f"{pp_} / {pg} / {pl} (NFE {pn}) |"
        )
    lines += ["", "## Checks", ""]
    lines.append(
        "Ratios from medians, and in brackets from each graph's fastest call (the "
        "least disturbed by the other jobs on the machine)."
    )
    lines.append("")
    for name, r in chk["sampler_vs_k_calls"].items():
        ort, vs = r["onnxruntime"], chk["ort_vs_torch_sampler"][name]
        got = [x for x in (ort["median"], ort["min"]) if x is not None]
        verdict = "n/a" if not got else ("meets" if min(got) <= 1.05 else "misses")
        lines.append(
            f"- {name} x 4: whole-sampler ONNX graph / (4 x one ONNX denoiser call) = "
            f"{_x(ort['median'], 3)} [{_x(ort['min'], 3)}] ({verdict} the <= 1.05x target); torch "
            f"loop / (4 x one call) = {_x(r['torch']['median'])} [{_x(r['torch']['min'])}]; "
            f"ORT sampler vs torch eager loop: {_x(vs['median'])} [{_x(vs['min'])}] faster."
        )
    big = res["variants"].get("8L")
    for b, r in chk["speedup_8L100_vs_D2x4"].items():
        basis = "measured 100-step loop" if big and big.sampler.ms(b) else "per call x 100"
        lines.append(
            f"- 8L x 100 DDPM vs D2 x 4 consistency on {b}: denoiser total "
            f"{_x(r['denoiser_total'], 1)}; whole sampler {_x(r['sampler'], 1)} (8L: {basis}, "
            f"D2: the 4-step graph) (paper, iPhone 13 denoiser: {PAPER['speedup']}x)."
        )
    lines += ["", "## Why this machine differs from the paper", "", why(res, chk), ""]
    return "\n".join(lines)


def _export_note(res: dict[str, Any]) -> str:
    # Export seconds of the 4-step D2 graph, scaled to the 100-step 8-layer teacher.
    small = res["variants"].get("D2")
    secs = None if small is None else small.sampler.prepare_s.get("onnxruntime")
    if not secs:
        return "not measured"
    per = secs / (4 * 2)  # 4 steps x 2 layers
    return (
        f"the 4-step D2 graph took {secs:.0f} s, {per:.1f} s per step-layer, i.e. about "
        f"{per * 100 * 8 / 60:.0f} min for 100 steps x 8 layers"
    )


def why(res: dict[str, Any], chk: dict[str, Any]) -> str:
    """The explanation section, with this run's numbers."""
    t1: Analysis = res["table1"]
    den = next(c for c in t1.components if c.role == "denoiser")
    sp = chk["speedup_8L100_vs_D2x4"]
    measured = ", ".join(f"{b} {_x(r['denoiser_total'], 0)}" for b, r in sp.items())
    above = ", ".join(b for b, r in sp.items() if (r["denoiser_total"] or 100) > 100)
    below = ", ".join(b for b, r in sp.items() if (r["denoiser_total"] or 100) < 100)
    k_ratios = (
        ", ".join(
            f"{n} {_x(r['onnxruntime']['min'])}" for n, r in chk["sampler_vs_k_calls"].items()
        )
        or "n/a"
    )
    bullets = [
        (
            "- **Hardware.** The paper times Core ML on an iPhone 13 (A15, 16-core Neural Engine, "
            "FP16). Here: 2 shared x86 cores, FP32, no accelerator. Core ML converts on Linux "
            "(see `tests/test_export_coreml.py`) but cannot run, so it is reported unavailable, "
            "never estimated."
        ),
        (
            f"- **Batch-1 calls are overhead- and bandwidth-bound.** One DP-T call is "
            f"{den.gflops_per_call:.3f} GFLOPs over 13 tokens: a few hundred small kernels that "
            "each read a weight matrix once. Per-op dispatch (Python + ATen in eager torch) and "
            "streaming the weights (36 MB FP32 for 8 layers) set the time, not arithmetic, which "
            "is why ONNX Runtime (one compiled graph, fused kernels) is several times faster than "
            "eager torch per call."
        ),
        (
            "- **Whole sampler vs K separate calls.** In the exported K-step graph every timestep "
            "is a constant, so the time embedding and what derives from it fold away at load "
            "time, and there is one `session.run` instead of K, so the graph is expected to cost "
            f"about K calls. Measured (fastest calls): {k_ratios}. A ratio above 1.05x in both "
            "the median and the fastest call (see Checks) means the unrolled graph did cost more "
            "than K calls in this run; above in the median only points to load noise."
        ),
        (
            f"- **The 93x.** The paper's ratio (90.6 ms / 0.97 ms) is 4x fewer layers times 25x "
            f"fewer calls = 100x less denoiser work. Measured here (denoiser total): {measured}."
        ),
    ]
    if above:
        bullets.append(
            f"  Above 100x ({above}) means a D2 call costs less than a quarter of an 8L "
            "call: at batch 1 each call streams all its weights, and D2's 10.6 MB stay much "
            "closer to the caches than 8L's 36 MB."
        )
    if below:
        bullets.append(
            f"  Below 100x ({below}) comes from the per-call work that does not shrink with "
            "depth (embeddings, time token, condition encoder, head, dispatch)."
        )
    bullets += [
        "- **Export cost.** The sampler graph is unrolled over its K steps, and tracing plus "
        f"optimizing grows with steps x layers ({_export_note(res)}), so the 100-step DDPM "
        "teacher is timed per call x NFE on ONNX Runtime, as the paper's Table 1 also computes "
        "its totals.",
        (
            "- **GFLOPs.** Ours are 2 x MACs of every matmul and convolution, attention included "
            "(SDPA math backend), per sample and call; the paper's GFLOPs column does not scale "
            "with NFE as printed (4.39 for 100 calls of 8 layers vs 0.049 for 4 calls of 2 "
            "layers), so compare per-call values."
        ),
        (
            "- **Noise.** Other jobs share the 2 cores (see the load average above); medians over "
            "few repeats move by tens of percent between runs, and separately timed graphs can "
            "disagree (e.g. torch per call x 100 vs the measured 100-step loop). Ratios from the "
            "same run are the meaningful numbers."
        ),
    ]
    return "\n".join(bullets)


def to_json(
    res: dict[str, Any], chk: dict[str, Any], command: str, machine: dict[str, Any]
) -> dict[str, Any]:
    return {
        "command": command,
        "machine": machine,
        "shared_machine": "2 cores shared with ~5 other workers; timings are noisy",
        "load_average": {"start": res["load_start"], "end": res["load_end"]},
        "seconds": round(res["seconds"], 1),
        "table1": res["table1"].to_json(),
        "table2": {k: v.to_json() for k, v in res["variants"].items()},
        "checks": chk,
        "paper": PAPER,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(HERE / "results"), help="results directory")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--budget", type=float, default=10.0, help="max seconds of timing per graph")
    p.add_argument("--quick", action="store_true", help="8L and D2 only (smoke run)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    command = " ".join(
        shlex.quote(a)
        for a in [
            "python",
            "benchmarks/latency/run.py",
            *(argv if argv is not None else sys.argv[1:]),
        ]
    )
    res = run(args)
    chk = checks(res)
    machine = {
        **machine_info(args.threads),
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
    }
    stem = "latency-quick" if args.quick else "latency"
    with atomic_path(out / f"{stem}.json") as tmp:
        tmp.write_text(json.dumps(to_json(res, chk, command, machine), indent=2) + "\n")
    with atomic_path(out / f"{stem}.md") as tmp:
        tmp.write_text(markdown(res, chk, command, machine) + "\n")
    print(f"wrote {out / (stem + '.md')} and {out / (stem + '.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
