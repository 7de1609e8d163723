"""Reproduce LightDP's Table 1 layout and Table 2 latency columns on this machine.

* Table 1 (DP-T, Push-T image): observation encoder / denoiser per call / NFE / totals at
  100 DDPM steps, on torch (eager) and ONNX Runtime (CPU EP); Core ML reported unavailable off
  macOS.
* Table 2: DP-T 8 layers x 100 NFE (DDPM) and D6 / D4 / D2 (N:8 depth pruning) x 4 NFE
  (multistep consistency sampler): params, GFLOPs, denoiser total, whole sampler.
* Both tables on ONNX Runtime fp32 and int8 (dynamic) as columns; the teacher's 100-step
  sampler is timed as an ONNX ``Loop`` graph (``analyze``'s loop form), the 4-step ones unrolled.
* Checks: whole-sampler ONNX latency vs K x one denoiser call (target <= 1.05x), ONNX Runtime
  sampler vs the torch eager loop at batch 1, and the 8L x 100 vs D2 x 4 speedup (paper: 93x
  on an iPhone 13 for the denoiser).
* Sections, each its own script run here in turn (``--sections``), summarised in latency.md
  with their full JSON in latency.json: loop export times and ratios (``loop_export.py``), the
  roofline fraction (``roofline.py``), quantised samplers vs the teacher (``quantized.py``),
  ExecuTorch (``executorch_probe.py``; reported unavailable without the extra) and the
  whole-policy graphs' parity (``policy_graph.py``).

Weights are random (latency does not depend on them), except the Push-T rows of the
whole-policy section. Writes ``results/latency.md`` and ``results/latency.json`` with the exact
command, machine and date.

Usage:
    python benchmarks/latency/run.py                 # full run (~25 minutes on 2 cores)
    python benchmarks/latency/run.py --quick         # smoke run: D2 only, few repeats, no sections
    python benchmarks/latency/run.py --sections loop roofline   # tables + those sections
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import shlex
import subprocess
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
INT8 = "onnxruntime:int8-dynamic"
BACKENDS = ["torch", "onnxruntime", INT8, "coreml"]
MEASURED = ["torch", "onnxruntime"]
#: section name -> (script, its result JSON, extra arguments)
SECTIONS: dict[str, tuple[str, str, list[str]]] = {
    "loop": ("loop_export.py", "loop_export.json", []),
    "roofline": ("roofline.py", "roofline.json", []),
    "quantized": ("quantized.py", "quantized.json", []),
    "executorch": ("executorch_probe.py", "executorch_probe.json", []),
    "policy": ("policy_graph.py", "policy_graph.json", []),
    "mode": ("mode_sparse.py", "mode_sparse.json", []),
    "encoder": ("encoder.py", "encoder.json", []),
}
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
        k = a.sampler.nfe  # 8L x 100: the loop graph; the others unrolled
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
        out["int8_D2x4_vs_fp32_8L100"] = {
            stat: _ratio(
                _ms(big, "sampler", "onnxruntime", stat), _ms(small, "sampler", INT8, stat)
            )
            for stat in ("median", "min")
        }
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
            "call x 100). ONNX Runtime: the 100-step sampler exported as an ONNX Loop over one "
            f"step graph ({_export_note(res)}), {fmt_ms(t1.sampler.ms('onnxruntime'))} ms as one "
            f"call (vs {fmt_ms(den.total_ms('onnxruntime'))} ms = per call x 100); int8-dynamic "
            f"(the step graph quantised inside the loop) {fmt_ms(t1.sampler.ms(INT8))} ms. "
            "Policy total "
            f"(IE + sampler): torch {fmt_ms(t1.total_latency_ms('torch'))} ms, ORT "
            f"{fmt_ms(t1.total_latency_ms('onnxruntime'))} ms, ORT int8 "
            f"{fmt_ms(t1.total_latency_ms(INT8))} ms."
        ),
        "",
        "## Table 2 latency columns: depth x NFE",
        "",
        (
            "GFLOPs are 2 x MACs per sample (FlopCounterMode, SDPA math backend), per denoiser "
            "call and per action chunk (x NFE). Latency columns are the denoiser side only "
            "(as the paper's Table 2): per call x NFE, and the whole sampler timed as one call "
            "(one ONNX graph: unrolled for 4 NFE, a Loop for 100; the eager loop in torch). "
            "int8: ONNX Runtime dynamic int8 of the same graphs."
        ),
        "",
        (
            "| model | depth | params (M) | NFE | GFLOPs / call | GFLOPs / chunk | "
            "DT total torch (ms) | DT total ORT (ms) | sampler torch (ms) | sampler ORT (ms) | "
            "sampler ORT int8 (ms) | paper: params / GFLOPs / ms |"
        ),
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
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
            f"{fmt_ms(a.sampler.ms(INT8))} | {pp_} / {pg} / {pl} (NFE {pn}) |"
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
        k = res["variants"][name].sampler.nfe
        form = res["variants"][name].sampler.graph_form.get("onnxruntime", "unrolled")
        lines.append(
            f"- {name} x {k}: whole-sampler ONNX graph ({form}) / ({k} x one ONNX denoiser call) = "
            f"{_x(ort['median'], 3)} [{_x(ort['min'], 3)}] ({verdict} the <= 1.05x target); torch "
            f"loop / ({k} x one call) = {_x(r['torch']['median'])} [{_x(r['torch']['min'])}]; "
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
    q = chk.get("int8_D2x4_vs_fp32_8L100")
    if q:
        lines.append(
            f"- int8-dynamic D2 x 4 vs the fp32 8L x 100 teacher on ONNX Runtime (whole samplers, "
            f"the teacher's Loop graph): {_x(q['median'], 1)} [{_x(q['min'], 1)}] "
            "(target 150x, stretch 200x; the quantised section below times the same pair "
            "round-robin)."
        )
    lines += section_markdown(res.get("sections", {}), Path(res.get("out", HERE / "results")))
    lines += ["", "## Why this machine differs from the paper", "", why(res, chk), ""]
    return "\n".join(lines)


def _export_note(res: dict[str, Any]) -> str:
    # Seconds the loop export of the 100-step teacher took here (export + ORT session).
    secs = res["table1"].sampler.prepare_s.get("onnxruntime")
    return "export not measured" if not secs else f"exported and loaded in {secs:.0f} s"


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
        "- **Export cost.** An unrolled sampler graph is traced over its K steps, so tracing "
        "plus optimizing grows with steps x layers (about 30 min for 100 steps x 8 layers); "
        "the loop form traces one step, so the 100-step DDPM teacher is timed as one graph "
        f"here ({_export_note(res)}; the loop-export section compares both forms).",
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


# ---- sections: the other latency scripts, run in turn and summarised here -------------------
def run_sections(names: list[str], out: Path) -> dict[str, dict[str, Any]]:
    """Run each section's script (a subprocess: its own threads and memory) writing into
    ``out``; returns ``{name: {"status", "seconds", "result" (its JSON), "reason"}}``."""
    done: dict[str, dict[str, Any]] = {}
    root = HERE.parents[1]
    for name in names:
        script, result, extra = SECTIONS[name]
        if name == "executorch":
            from policyprune.deploy.executorch import executorch_unavailable_reason

            reason = executorch_unavailable_reason()
            if reason:
                done[name] = {"status": "unavailable", "reason": reason, "result": None}
                print(f"section {name}: unavailable ({reason})", file=sys.stderr)
                continue
        target = out / result if name == "executorch" else out
        if target.resolve().is_relative_to(root):  # the recorded command reads as typed in root
            target = target.resolve().relative_to(root)
        cmd = [sys.executable, str(HERE.relative_to(root) / script), "--out", str(target), *extra]
        print(f"section {name}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
        start = time.perf_counter()
        proc = subprocess.run(cmd, cwd=root, capture_output=True, text=True)
        seconds = time.perf_counter() - start
        entry: dict[str, Any] = {"status": "ran", "seconds": round(seconds, 1), "result": None}
        if proc.returncode != 0:
            entry.update(status="failed", reason=proc.stderr.strip()[-2000:])
        path = out / result
        if path.is_file():
            entry["result"] = json.loads(path.read_text())
        done[name] = entry
    return done


def _ratio_text(m: float | None, b: float | None) -> str:
    return "n/a" if m is None else f"{m:.2f}x ({'n/a' if b is None else f'{b:.2f}x'})"


def section_markdown(sections: dict[str, dict[str, Any]], out: Path) -> list[str]:
    """latency.md's summary of each section (written into ``out``), with a link to its file."""
    lines: list[str] = []
    for name, entry in sections.items():
        res = entry.get("result")
        title = {
            "loop": "Loop export: the K steps as an ONNX Loop over one step graph",
            "roofline": "Roofline: the D2 x 4 sampler vs matmuls of its own shapes",
            "quantized": "Quantised samplers (ONNX Runtime) vs the fp32 teacher",
            "executorch": "ExecuTorch (XNNPACK) vs ONNX Runtime",
            "policy": "Whole-policy graphs: observation in, action chunk out",
            "mode": "MoDE at paper scale: sparse vs dense experts, SVD scoring time",
            "encoder": "The observation encoder compressed too: width pruning, distillation, int8",
        }[name]
        lines += ["", f"## {title}", ""]
        if entry["status"] == "unavailable":
            lines.append(f"Not measured: {entry['reason']}.")
            continue
        if entry["status"] == "failed":
            lines.append(
                f"**The section's script failed** (exit code != 0): `{entry['reason'][-300:]}`"
            )
            if res is None:
                continue
        src = SECTIONS[name][1]
        lines.append(
            f"`{res['command']}` ({entry['seconds'] / 60:.1f} min; full table: "
            f"[{src.replace('.json', '.md') if name != 'executorch' else src}]"
            f"({src.replace('.json', '.md') if name != 'executorch' else src}))"
        )
        lines.append("")
        if name in SUMMARIES:
            lines += SUMMARIES[name](res)
        else:  # the section's own report, less its title
            own = (out / src.replace(".json", ".md")).read_text().splitlines()
            lines += [
                ln.replace("## ", "### ", 1) if ln.startswith("## ") else ln for ln in own[1:]
            ]
    return lines


def _loop_summary(res: dict[str, Any]) -> list[str]:
    lines = [
        "| variant | NFE | loop export (s) | unrolled export (s) | loop / (K x call): median (best) "
        "| unrolled / (K x call): median (best) |",
        "|---|---:|---:|---:|---|---|",
    ]
    for r in res["rows"]:
        loop, unrolled = r["loop"], r.get("unrolled") or {}
        unrolled_s = f"{unrolled['export_s']:.1f}" if unrolled else "not run"
        lines.append(
            f"| {r['variant']} | {r['nfe']} | {loop['export_s']:.1f} | {unrolled_s} | "
            f"{_ratio_text(loop.get('vs_k_calls_median'), loop.get('vs_k_calls_min'))} | "
            f"{_ratio_text(unrolled.get('vs_k_calls_median'), unrolled.get('vs_k_calls_min'))} |"
        )
    return lines + [
        "",
        "Targets: the 100-step teacher exports in <= 60 s; whole graph <= 1.05x K calls.",
    ]


def _roofline_summary(res: dict[str, Any]) -> list[str]:
    rows = res["rows"]
    best = max(
        (k for k in rows if k != "roofline"), key=lambda k: rows[k]["fraction_of_roofline_median"]
    )
    lines = [
        f"{res['sampler']}: {res['sampler_gflops']:.3f} GFLOP per chunk; the roofline is "
        f"{res['matmuls']} ONNX Runtime MatMuls of exactly its shapes, timed in the same run "
        f"({rows['roofline']['gflops_per_s_median']:.1f} GFLOP/s median).",
        "",
        "| graph | median ms | GFLOP/s | fraction of the roofline (median / best) |",
        "|---|---:|---:|---|",
    ]
    for k, r in rows.items():
        lines.append(
            f"| {k} | {r['median_ms']:.2f} | {r['gflops_per_s_median']:.1f} | "
            f"{r['fraction_of_roofline_median'] * 100:.0f} % / {r['fraction_of_roofline_best'] * 100:.0f} % |"
        )
    verdict = "met" if rows[best]["fraction_of_roofline_median"] >= 0.67 else "missed"
    return lines + ["", f"Target D2 x 4 >= 67 % of the roofline: {verdict} ({best})."]


def _quantized_summary(res: dict[str, Any]) -> list[str]:
    t = res["teacher"]
    lines = [
        f"fp32 teacher: one denoiser call {t['call_median_ms']:.3f} ms x 100 = "
        f"{t['x100_median_ms']:.1f} ms (median).",
        "",
        "| sampler | MB | median ms | vs teacher (median / best) | rel err vs fp32 |",
        "|---|---:|---:|---|---:|",
    ]
    for k, r in res["rows"].items():
        rel = r.get("rel_err")
        lines.append(
            f"| {k} | {r['bytes'] / 1e6:.1f} | {r['median_ms']:.3f} | "
            f"{r['speedup_vs_teacher_median']:.0f}x / {r['speedup_vs_teacher_best']:.0f}x | "
            f"{'—' if rel is None else f'{rel:.3f}'} |"
        )
    best = max(
        (r["speedup_vs_teacher_median"] for k, r in res["rows"].items() if k.startswith("D2-int8")),
        default=None,
    )
    if best is not None:
        verdict = "met" if best >= 150 else "missed"
        stretch = "met" if best >= 200 else "missed"
        lines += [
            "",
            f"Target int8 D2 x 4 >= 150x (stretch 200x): {best:.0f}x, {verdict} (stretch {stretch}).",
        ]
    return lines


def _executorch_summary(res: dict[str, Any]) -> list[str]:
    lines = [
        f"ExecuTorch {res['versions']['executorch']} (torchao {res['versions']['torchao']}), "
        f"{res['model']}; {res['timing']}.",
        "",
        "| runtime | export (s) | MB | parity max abs err | median ms | time / ONNX Runtime's "
        "(median / best) |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for k, r in res["latency"].items():
        e = res["exports"].get(k)
        exported = (
            f"{e['export_s']:.1f} | {e['bytes'] / 1e6:.1f} | {e['parity_max_abs_err']:.2e}"
            if e
            else "— | — | — (eager)"
        )
        lines.append(
            f"| {k} | {exported} | {r['median_ms']:.2f} | "
            f"{r['vs_onnxruntime_median']:.2f}x / {r['vs_onnxruntime_min']:.2f}x |"
        )
    return lines


def _policy_summary(res: dict[str, Any]) -> list[str]:
    lines = [
        f"Parity: ONNX Runtime vs the torch policy, {res['parity']['draws']} draws, target "
        f"<= {res['parity']['tol']:g}.",
        "",
        "| policy | graph | export (s) | parity max abs err | median ms |",
        "|---|---|---:|---:|---:|",
    ]
    for r in res["rows"]:
        ok = "" if r["parity_passed"] else " **FAIL**"
        lines.append(
            f"| {r['policy']} | {r['graph']} | {r['export_s']:.1f} | "
            f"{r['parity_max_abs_err']:.2e}{ok} | {r.get('median_ms', float('nan')):.2f} |"
        )
    for sp in res.get("speedups", []):
        lines.append("")
        lines.append(
            f"Whole policy {sp['family']}: teacher / compressed {sp['median']:.1f}x (median), "
            f"{sp['best']:.1f}x (fastest calls)."
        )
    return lines


SUMMARIES = {
    "loop": _loop_summary,
    "roofline": _roofline_summary,
    "quantized": _quantized_summary,
    "executorch": _executorch_summary,
    "policy": _policy_summary,
}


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
        "sections": res.get("sections", {}),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(HERE / "results"), help="results directory")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--budget", type=float, default=10.0, help="max seconds of timing per graph")
    p.add_argument("--quick", action="store_true", help="8L and D2 only, no sections (smoke run)")
    p.add_argument(
        "--sections",
        nargs="*",
        choices=list(SECTIONS),
        default=None,
        help=f"sections to run after the tables (default: all of {' '.join(SECTIONS)}; "
        "none with --quick)",
    )
    args = p.parse_args(argv)
    if args.sections is None:
        args.sections = [] if args.quick else list(SECTIONS)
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
    res["sections"], res["out"] = run_sections(args.sections, out), str(out)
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
