"""Cost of one consistency-distillation step vs one plain DDPM training step (DP-T).

DP-T at the paper's Push-T low-dim config (8 layers, width 256), the same batch for both, timed
side by side in one run (interleaved, median of repeats, after warm-up). The distillation step is
``distiller.loss`` (student forward, one teacher DDIM step, EMA-target forward) + backward +
AdamW step + ``update_target``; the plain step is the epsilon loss + backward + AdamW step.
Writes benchmarks/results/distill_cost.{md,json}.

    python benchmarks/distill_cost.py [--batch 64] [--repeats 10] [--warmup 2] [--threads 2]
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import shlex
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

import policyprune as pp
from policyprune.adapters.dpt import TransformerForDiffusion
from policyprune.distill import ConsistencyDistiller, DistillConfig
from policyprune.sampling.schedules import DiscreteSchedule

PAPER_LOWDIM = {
    "input_dim": 2,
    "output_dim": 2,
    "horizon": 16,
    "n_obs_steps": 2,
    "cond_dim": 20,
    "n_layer": 8,
    "n_head": 4,
    "n_emb": 256,
    "p_drop_emb": 0.0,
    "p_drop_attn": 0.01,
    "causal_attn": True,
    "time_as_cond": True,
    "obs_as_cond": True,
    "n_cond_layers": 0,
}
RESULTS = Path(__file__).parent / "results"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def plain_step(model, adapter, schedule, opt, batch, gen) -> None:
    """DDPM epsilon training step."""
    x0 = batch["action"]  # (B, T, A)
    n = torch.randint(1, schedule.num_steps + 1, (x0.shape[0],), generator=gen)
    eps = torch.randn(x0.shape, generator=gen)
    n, eps = n.to(x0.device), eps.to(x0.device)
    x_t = schedule.add_noise(x0, eps, n)  # (B, T, A)
    out = adapter.denoise(model, x_t, schedule.t_model(n), batch["cond"])  # (B, T, A)
    loss = (out - eps).pow(2).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def distill_step(distiller, opt, batch) -> None:
    """One consistency-distillation step, EMA update included."""
    loss = distiller.loss(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    distiller.update_target()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--note", default="", help="free text for the report (e.g. machine load)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(0)

    teacher = TransformerForDiffusion(**PAPER_LOWDIM).to(device).eval()
    plain = copy.deepcopy(teacher).train()
    student = copy.deepcopy(teacher).train()
    adapter = pp.get_adapter(teacher)
    schedule = DiscreteSchedule.make(100, "squaredcos_cap_v2", clip_sample=1.0)  # DP-T's
    distiller = ConsistencyDistiller(
        teacher, student, schedule, adapter, DistillConfig(total_steps=args.repeats + args.warmup)
    )
    opt_plain = torch.optim.AdamW(plain.parameters(), lr=1e-4)
    opt_student = torch.optim.AdamW(student.parameters(), lr=1e-4)
    inp = adapter.example_inputs(teacher, args.batch, torch.Generator().manual_seed(0))
    batch = {"action": inp.sample.to(device), "cond": inp.cond}
    gen = torch.Generator().manual_seed(1)

    times: dict[str, list[float]] = {"plain": [], "distill": [], "update_target": []}
    for i in range(args.repeats + args.warmup):  # interleaved, so load drift hits both alike
        for name, fn in (
            ("plain", lambda: plain_step(plain, adapter, schedule, opt_plain, batch, gen)),
            ("distill", lambda: distill_step(distiller, opt_student, batch)),
            ("update_target", distiller.update_target),
        ):
            _sync(device)
            t0 = time.perf_counter()
            fn()
            _sync(device)
            if i >= args.warmup:
                times[name].append((time.perf_counter() - t0) * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    spread = {k: (min(v), max(v)) for k, v in times.items()}
    ratio = med["distill"] / med["plain"]
    # Under a shared, bursty CPU the minimum and the median of adjacent-pair ratios are the
    # steadier estimates; all three are reported.
    ratio_min = spread["distill"][0] / spread["plain"][0]
    ratio_paired = statistics.median(d / p for d, p in zip(times["distill"], times["plain"]))
    result = {
        "benchmark": "distill_cost",
        "command": "python benchmarks/distill_cost.py " + shlex.join(argv or sys.argv[1:]),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {
            "platform": platform.platform(),
            "processor": _cpu_model(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "device": str(device),
            "note": args.note,
        },
        "config": {
            "model": "DP-T Push-T low-dim paper config",
            **PAPER_LOWDIM,
            "batch": args.batch,
            "repeats": args.repeats,
            "warmup": args.warmup,
            "schedule": repr(schedule),
            "distill": distiller.config.to_dict(),
        },
        "median_ms": med,
        "min_max_ms": spread,
        "distill_over_plain": ratio,
        "distill_over_plain_min": ratio_min,
        "distill_over_plain_paired_median": ratio_paired,
    }

    table = Table(title=f"DP-T paper config, batch {args.batch}, median of {args.repeats}")
    for col in ("step", "median (ms)", "min .. max (ms)", "vs plain"):
        table.add_column(col, justify="right" if col != "step" else "left")
    for name in ("plain", "distill", "update_target"):
        lo, hi = spread[name]
        table.add_row(
            name, f"{med[name]:.1f}", f"{lo:.1f} .. {hi:.1f}", f"{med[name] / med['plain']:.2f}x"
        )
    Console().print(table)
    Console().print(
        f"distill / plain: median {ratio:.2f}x, min {ratio_min:.2f}x, "
        f"median of paired ratios {ratio_paired:.2f}x"
    )

    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "distill_cost.json").write_text(json.dumps(result, indent=2) + "\n")
    m = result["machine"]
    md = [
        "# Consistency-distillation step cost",
        "",
        f"Command: `{result['command'].strip()}`  ",
        f"Date: {result['date']}  ",
        f"Machine: {m['platform']}, {m['processor']}, torch {m['torch']}, {m['device']}, "
        f"{m['threads']} threads" + (f" ({m['note']})" if m["note"] else ""),
        "",
        (
            f"DP-T paper low-dim config (8 layers, width 256), batch {args.batch}, DDIM teacher "
            f"solver with skip {distiller.skip}, median of {args.repeats} interleaved steps "
            f"after {args.warmup} warm-up rounds."
        ),
        "",
        "| step | median (ms) | min .. max (ms) | vs plain |",
        "|---|---:|---:|---:|",
    ]
    for name in ("plain", "distill", "update_target"):
        lo, hi = spread[name]
        md.append(
            f"| {name} | {med[name]:.1f} | {lo:.1f} .. {hi:.1f} | {med[name] / med['plain']:.2f}x |"
        )
    md += [
        "",
        (
            f"distill / plain: **{ratio_paired:.2f}x** (median of adjacent-pair ratios); "
            f"{ratio:.2f}x (ratio of medians); {ratio_min:.2f}x (ratio of minima)."
        ),
        "",
        (
            "A distillation step adds two no-grad forwards (one teacher DDIM step, one "
            "EMA-target forward) and the EMA update to the student's forward + backward + "
            "optimizer step; a plain step is one forward + backward + optimizer step. `distill` "
            "includes `update_target`, which is also timed alone."
        ),
        "",
    ]
    (RESULTS / "distill_cost.md").write_text("\n".join(md))
    return result


if __name__ == "__main__":
    main()
