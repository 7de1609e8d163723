"""Consistency-distillation options compared on the toy GMM policy, at equal steps (#15 item 2).

Each variant distils the same teacher (benchmarks/toy/gmm_teacher.safetensors) into a same-size
student for ``--steps`` Adam steps (batch 512, lr 2e-3 cosine, ``--train-seed``, default 0) and is scored by the mean
sliced Wasserstein distance (3 conditions x 2000 samples) of its 1/2/4-step samples to the
teacher's DDPM-100 samples. Rows for the teacher's own samplers and a second DDPM-100 draw (the
sampling-noise floor of the metric) come first.

Usage: ``python benchmarks/toy/cd_options.py [--steps 800] [--only baseline epsilon]``; writes
``benchmarks/toy/cd_options.json`` and ``.md`` (one thread, a few CPU-minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gmm

from policyprune.distill import DistillConfig
from policyprune.sampling import DDIMSampler, DDPMSampler, DPMSolverSampler

HERE = Path(__file__).resolve().parent
#: name -> DistillConfig overrides (on top of skip=10, total_steps=steps, seed=0).
VARIANTS: dict[str, dict] = {
    "baseline": {},
    "epsilon": {"parameterization": "epsilon"},
    "online": {"ema_start": 0.0, "ema_end": 0.0},
    "epsilon+online": {"parameterization": "epsilon", "ema_start": 0.0, "ema_end": 0.0},
    "epsilon+clamp0.3": {"parameterization": "epsilon", "eps_alpha_min": 0.3},
    "lognormal": {"interval_sampling": "lognormal"},
    "inverse_dt": {"loss_weighting": "inverse_dt"},
    "lognormal+inverse_dt": {"interval_sampling": "lognormal", "loss_weighting": "inverse_dt"},
    "huber": {"loss": "huber"},
    "clipped_eps": {"clipped_eps": True},
    "substeps10": {"teacher_substeps": 10},
    "dpmpp_2m+substeps5": {"solver": "dpmpp_2m", "teacher_substeps": 5},
    "warmup200": {"warmup_steps": 200},
}
#: consistency re-noise positions tried for the NFE-2 sampler of the baseline student
POSITIONS_2 = ([100, 50], [100, 30], [100, 20], [100, 10])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--only", nargs="+", default=None, choices=list(VARIANTS))
    ap.add_argument("--train-seed", type=int, default=0, help="student init / data / draws")
    ap.add_argument("--out", type=Path, default=HERE / "cd_options")
    args = ap.parse_args()
    torch.set_num_threads(1)
    teacher, sched, adapter = gmm.load_teacher(), gmm.schedule(), gmm.GMMAdapter()
    ref = gmm.teacher_reference(teacher)
    t0 = time.process_time()
    out: dict = {
        "command": "python benchmarks/toy/cd_options.py " + " ".join(sys.argv[1:]),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "steps": args.steps,
        "train_seed": args.train_seed,
        "load_avg_1m": os.getloadavg()[0],
        "metric": "mean sliced W1 over c in (0.1, 0.5, 0.9), 2000 samples, to DDPM-100",
        "teacher": {},
        "variants": {},
    }
    teacher_samplers = {
        "ddpm100_other_seed": DDPMSampler(teacher, adapter, sched, 100),
        "ddim100": DDIMSampler(teacher, adapter, sched, 100),
        "ddim100_clipped_eps": DDIMSampler(teacher, adapter, sched, 100, clipped_eps=True),
        "ddim10": DDIMSampler(teacher, adapter, sched, 10),
        "dpmpp2m10": DPMSolverSampler(teacher, adapter, sched, 10),
        "ddim4": DDIMSampler(teacher, adapter, sched, 4),
        "dpmpp2m4": DPMSolverSampler(teacher, adapter, sched, 4),
    }
    out["teacher"] = gmm.score_samplers(teacher_samplers, ref)
    print("teacher", out["teacher"], flush=True)
    for name, kw in VARIANTS.items():
        if args.only and name not in args.only:
            continue
        c0 = time.process_time()
        config = DistillConfig(skip=10, total_steps=args.steps, seed=args.train_seed, **kw)
        d = gmm.distill_student(teacher, config, args.steps, seed=args.train_seed)
        row = gmm.score_student(d, ref)
        if name == "baseline":
            row["positions2"] = gmm.score_samplers(
                {str(p): d.sampler(positions=p) for p in POSITIONS_2}, ref
            )
            row["noise_scale2"] = gmm.score_samplers(
                {str(s): d.sampler(2, noise_scale=s) for s in (0.8, 1.0)}, ref
            )
        row["cpu_s"] = time.process_time() - c0
        out["variants"][name] = {"config": kw, **row}
        print(name, row, flush=True)
    out["cpu_s"] = time.process_time() - t0
    args.out.with_suffix(".json").write_text(json.dumps(out, indent=2) + "\n")
    args.out.with_suffix(".md").write_text(to_markdown(out))


def to_markdown(out: dict) -> str:
    """The result as a table (SW to DDPM-100; lower is better)."""
    lines = [
        "# Toy GMM: consistency-distillation options at equal steps",
        "",
        f"`{out['command']}` ({out['date']}, {out['steps']} steps each, training seed "
        f"{out.get('train_seed', 0)}, load "
        f"{out['load_avg_1m']:.1f}). Metric: {out['metric']}; lower is better.",
        "",
        "| teacher sampler | SW |",
        "|---|---:|",
    ]
    lines += [f"| {k} | {v:.4f} |" for k, v in out["teacher"].items()]
    lines += ["", "| variant | config | NFE 1 | NFE 2 | NFE 4 |", "|---|---|---:|---:|---:|"]
    for name, r in out["variants"].items():
        lines.append(
            f"| {name} | `{json.dumps(r['config'])}` | {r['cm1']:.4f} | {r['cm2']:.4f} | "
            f"{r['cm4']:.4f} |"
        )
    base = out["variants"].get("baseline", {})
    if "positions2" in base:
        lines += ["", "Baseline student, NFE 2 at chosen positions (start, re-noise):", ""]
        lines += [f"- `{k}`: {v:.4f}" for k, v in base["positions2"].items()]
        lines += [f"- noise_scale {k}: {v:.4f}" for k, v in base["noise_scale2"].items()]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
