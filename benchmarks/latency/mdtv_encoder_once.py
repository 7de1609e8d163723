"""MDT-V: what hoisting the denoiser's encoder out of the sampling loop saves.

The ``mdt-v`` preset (CALVIN paper config, random weights) runs its denoiser's encoder (4 blocks
over goal + state tokens, sigma-independent) once per action chunk via the adapter's
``prepare_condition``; only the decoder runs every step. The baseline is the same network and
sampler with an adapter that calls the plain forward (encoder + decoder) at every step.

Both are measured in the same run with ``policyprune.bench.analyze`` (torch eager) and, as a
cross-check, by timing the two samplers interleaved (A, B, A, B, ...) on the same inputs.
Outputs agree to float round-off (the hoisting is exact). Writes
``results/mdtv_encoder_once.{md,json}``.

Usage:
    python benchmarks/latency/mdtv_encoder_once.py [--repeats 10] [--threads 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import shlex
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from policyprune.adapter import Adapter
from policyprune.adapters.mdtv.adapter import MDTVAdapter
from policyprune.adapters.mdtv.presets import PRESETS
from policyprune.bench import analyze, machine_info
from policyprune.bench.spec import build_sampler

HERE = Path(__file__).resolve().parent


class PlainMDTVAdapter(MDTVAdapter):
    """MDT-V without hoisting: every denoiser call is the plain forward."""

    prepare_condition = Adapter.prepare_condition
    denoise_prepared = Adapter.denoise_prepared


def plain_spec(spec: Any, kind: str, nfe: int) -> Any:
    adapter = PlainMDTVAdapter()
    sampler = build_sampler(spec.policy, adapter, kind, nfe)
    return dataclasses.replace(
        spec, name=f"{spec.name} (plain forward per step)", adapter=adapter, sampler=sampler
    )


def interleaved_ms(a: Any, b: Any, cond: dict, repeats: int) -> tuple[float, float, float]:
    """Median ms of sampler ``a`` and ``b`` timed alternately, and their max abs difference."""
    gen = torch.Generator().manual_seed(0)
    noise = torch.randn(1, 10, 7, generator=gen)
    step = torch.randn(a.step_noise_shape(1), generator=gen) if a.needs_step_noise else None
    ta, tb = [], []
    with torch.no_grad():
        out_a, out_b = a(noise, cond, step), b(noise, cond, step)  # warm-up
        for _ in range(repeats):
            for smp, times in ((a, ta), (b, tb)):
                t0 = time.perf_counter()
                smp(noise, cond, step)
                times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ta), statistics.median(tb), float((out_a - out_b).abs().max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    base = PRESETS["mdt-v"]()
    rows = []
    for kind, nfe in (("edm", 10), ("consistency", 4)):
        hoisted = base.with_sampler(kind, nfe, name=f"mdt-v [{kind} x{nfe}]")
        plain = plain_spec(hoisted, kind, nfe)
        res = {}
        for label, spec in (("hoisted", hoisted), ("plain", plain)):
            a = analyze(
                spec, "torch", repeats=args.repeats, warmup=2, threads=args.threads, budget_s=None
            )
            comps = {c.name: c for c in a.components}
            res[label] = {
                "sampler_ms": a.sampler.ms("torch"),
                "denoiser_ms_per_call": comps["denoiser"].ms("torch"),
                "denoiser_gflops_per_call": comps["denoiser"].gflops_per_call,
                "prepare_ms": (
                    comps["condition encoder (prepare_condition)"].ms("torch")
                    if "condition encoder (prepare_condition)" in comps
                    else None
                ),
            }
        ms_h, ms_p, diff = interleaved_ms(
            hoisted.sampler, plain.sampler, hoisted.condition(), args.repeats
        )
        rows.append(
            {
                "sampler": kind,
                "nfe": nfe,
                "analyze": res,
                "analyze_saving_pct": 100
                * (1 - res["hoisted"]["sampler_ms"] / res["plain"]["sampler_ms"]),
                "interleaved_ms": {"hoisted": ms_h, "plain": ms_p},
                "interleaved_saving_pct": 100 * (1 - ms_h / ms_p),
                "max_abs_diff": diff,
            }
        )
        print(f"{kind} x{nfe}: hoisted {ms_h:.1f} ms vs plain {ms_p:.1f} ms", file=sys.stderr)
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    doc = {
        "command": command,
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine_info(args.threads),
        "model": "mdt-v (CALVIN paper config, random weights; encoder stand-ins not timed here)",
        "rows": rows,
    }
    out = HERE / "results"
    out.mkdir(exist_ok=True)
    (out / "mdtv_encoder_once.json").write_text(json.dumps(doc, indent=2) + "\n")
    lines = [
        "# MDT-V: the denoiser's encoder once per chunk vs every step",
        "",
        f"- Command: `{command}`",
        f"- Date: {doc['date']}; CPU: {doc['machine'].get('processor', '?')} x{doc['machine'].get('cpu_count', '?')}; "
        f"threads {args.threads}; torch eager, batch 1",
        "- Model: `mdt-v` preset denoiser (4 enc + 4 dec blocks, width 384, random weights). "
        "Hoisted: `prepare_condition` runs `encode` once, each step runs the decoder. Plain: "
        "the full forward (encoder + decoder) at every step.",
        "",
        "| sampler | NFE | whole sampler, hoisted (ms) | plain (ms) | saving | interleaved "
        "hoisted / plain (ms) | saving | denoiser per call hoisted / plain (ms) | "
        "GFLOPs per call hoisted / plain | max abs diff |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        h, p = r["analyze"]["hoisted"], r["analyze"]["plain"]
        lines.append(
            f"| {r['sampler']} | {r['nfe']} | {h['sampler_ms']:.1f} | {p['sampler_ms']:.1f} | "
            f"{r['analyze_saving_pct']:.0f}% | {r['interleaved_ms']['hoisted']:.1f} / "
            f"{r['interleaved_ms']['plain']:.1f} | {r['interleaved_saving_pct']:.0f}% | "
            f"{h['denoiser_ms_per_call']:.2f} / {p['denoiser_ms_per_call']:.2f} | "
            f"{h['denoiser_gflops_per_call']:.4f} / {p['denoiser_gflops_per_call']:.4f} | "
            f"{r['max_abs_diff']:.1e} |"
        )
    lines += [
        "",
        "Whole sampler = `analyze`'s one-call timing of the sampler graph (hoisted: prepare + "
        "NFE decoder calls). Random weights: latency does not depend on them.",
        "",
    ]
    (out / "mdtv_encoder_once.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
