"""Follow-up to a finished sweep: the x0 warm-up and the distillation learning rate, 2 x 2.

Re-distils the sweep's D4/4-8 learned-gate student (same teacher, same pruned and fine-tuned
model, same seeds) with the warm-up on / off and the distillation lr 1e-3 / 1e-4, and reports
the closed-loop score and the open-loop action error (:mod:`.fidelity`) of each at NFE 4 and 1.
The variant equal to the sweep's own budget is read from the sweep folder, not retrained.

Example:
    python -m benchmarks.pusht.distill_variants --run benchmarks/pusht/runs/full \\
        --out benchmarks/pusht/results/distill_variants
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import shutil
import sys
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from .compress import Budget
from .policy import atomic_write, write_json
from .sweep import Sweep, SweepConfig, check_same_config, full_config

HERE = Path(__file__).resolve().parent
#: (name, x0 warm-up steps, distillation lr); the steps of distillation proper stay the sweep's.
VARIANTS = (
    ("no warm-up, lr 1e-4", 0, 1e-4),
    ("warm-up 500, lr 1e-4", 500, 1e-4),
    ("no warm-up, lr 1e-3", 0, 1e-3),
    ("warm-up 500, lr 1e-3", 500, 1e-3),
)
CELLS = ("lightdp-4-8-cm4", "lightdp-4-8-cm1")
STAGE = "4-8-learned"
#: the sweep's own rows shown beside the variants (the teacher's ODE, and the pruned model before
#: distillation, at the same NFE as the students)
REFERENCES = ("teacher-ddim100", "teacher-ddim4", "gates-4-8-ddim4")


def slug(name: str) -> str:
    """``"warm-up 500, lr 1e-3"`` -> ``"warm-up-500-lr-1e-3"`` (a folder name)."""
    return "-".join(name.replace(",", " ").split())


def variant_config(base: SweepConfig, warmup: int, lr: float) -> SweepConfig:
    """``base`` with the distillation warm-up and lr replaced."""
    budget: Budget = dataclasses.replace(base.budget, distill_warmup_steps=warmup, distill_lr=lr)
    return dataclasses.replace(base, budget=budget)


def run_variants(run: Path, progress: bool = True) -> list[dict[str, Any]]:
    """Every variant's two cells (cached in ``<run>/variants/<slug>/``); rows for the table."""
    base = full_config()
    check_same_config(run, base)  # the variants change the documented run's budget only
    for needed in (run / "teacher", run / "prune" / STAGE):
        if not needed.exists():
            raise ValueError(f"{run}: missing {needed.name} (run the sweep's 4:8 cells first)")
    rows = []
    for name, warmup, lr in VARIANTS:
        cfg = variant_config(base, warmup, lr)
        same = cfg.budget == base.budget
        folder = run if same else run / "variants" / slug(name)
        if not same and not (folder / "prune" / STAGE).exists():
            shutil.copytree(run / "prune" / STAGE, folder / "prune" / STAGE)
        sweep = Sweep(folder, cfg, progress=progress, teacher_dir=run / "teacher")
        row: dict[str, Any] = {"variant": name, "warmup_steps": warmup, "distill_lr": lr}
        row["folder"] = str(folder)
        for cell in (c for c in sweep.cells if c.name in CELLS):
            ev = sweep.run_cell(cell)["eval"]
            ol = sweep.open_loop(cell)
            row[f"nfe{cell.nfe}"] = {
                "score": ev["mean_score"],
                "std_over_seeds": ev["std_over_seeds"],
                "success_rate": ev["success_rate"],
                **ol,
            }
            print(f"{name} {cell.name}: {ev['mean_score']:.3f} {ol}", flush=True)
        rows.append(row)
    return rows


def reference_rows(run: Path, progress: bool = True) -> list[dict[str, Any]]:
    """The sweep's :data:`REFERENCES` rows (score and open-loop error, cached or computed)."""
    sweep = Sweep(run, full_config(), progress=progress, teacher_dir=run / "teacher")
    rows = []
    for cell in (c for c in sweep.cells if c.name in REFERENCES):
        ev = sweep.run_cell(cell)["eval"]
        rows.append(
            {
                "cell": cell.name,
                "method": f"{cell.method}, NFE {cell.nfe}",
                "score": ev["mean_score"],
                "std_over_seeds": ev["std_over_seeds"],
                **sweep.open_loop(cell),
            }
        )
    return rows


def markdown(
    rows: list[dict[str, Any]], header: dict[str, str], refs: Sequence[dict[str, Any]] = ()
) -> str:
    """The 2 x 2 table, then the reference rows."""
    lines = ["# Push-T D4/4-8: x0 warm-up x distillation lr (one teacher, one pruned model)", ""]
    lines += [f"- **{k}**: {v}" for k, v in header.items()]
    lines += [
        "",
        "| Variant | NFE 4 score | NFE 1 score | NFE 1 px to ODE / data | NFE 4 px to ODE / data |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        a, b = r["nfe4"], r["nfe1"]
        lines.append(
            f"| {r['variant']} | {a['score']:.3f} ± {a['std_over_seeds']:.3f} | "
            f"{b['score']:.3f} ± {b['std_over_seeds']:.3f} | {b['ode_px']:.1f} / "
            f"{b['data_px']:.1f} | {a['ode_px']:.1f} / {a['data_px']:.1f} |"
        )
    if refs:
        lines += [
            "",
            "| Reference (the sweep's rows) | score | px to ODE / data |",
            "|---|---|---|",
        ]
        lines += [
            f"| {r['method']} | {r['score']:.3f} ± {r['std_over_seeds']:.3f} | "
            f"{r['ode_px']:.1f} / {r['data_px']:.1f} |"
            for r in refs
        ]
    lines += [
        "",
        "Score: closed loop, 50 test states x 3 seeds, ± over seeds. px: open loop on 512 "
        "validation windows, same noise for every row; to ODE = to the teacher's DDIM-100 endpoint "
        "(for NFE 1, a deterministic map, this is the distillation error; NFE 4 re-noises between "
        "steps and adds its own spread), to data = to the demonstrated actions.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Push-T distillation follow-up: warm-up x lr")
    p.add_argument("--run", type=Path, default=HERE / "runs" / "full")
    p.add_argument("--out", type=Path, default=HERE / "results" / "distill_variants")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    rows = run_variants(a.run)
    refs = reference_rows(a.run)
    args = sys.argv[1:] if argv is None else argv
    header = {
        "command": "`python -m benchmarks.pusht.distill_variants "
        + " ".join(map(shlex.quote, args))
        + "`",
        "run folder": str(a.run),
        "UTC start / end": f"{started} / "
        f"{datetime.now(timezone.utc).isoformat(timespec='seconds')}",
    }
    a.out.mkdir(parents=True, exist_ok=True)
    text = markdown(rows, header, refs)
    atomic_write(a.out / "distill_variants.md", lambda p: Path(p).write_text(text))
    write_json(
        a.out / "distill_variants.json", {"header": header, "rows": rows, "references": refs}
    )
    print(text)


if __name__ == "__main__":
    main()
