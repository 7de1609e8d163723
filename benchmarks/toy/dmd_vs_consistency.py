"""One-step students on the toy GMM: distribution matching (both weightings) vs consistency.

Usage: ``python benchmarks/toy/dmd_vs_consistency.py [--steps 800] [--out FILE.json]``
(one thread; a few minutes). Every student starts as a copy of the checkpointed teacher
(``gmm.load_teacher``) and trains ``--steps`` optimizer steps on batches of 256 with the same
condition stream. Distance: mean over c = 0.1, 0.5, 0.9 of the sliced-Wasserstein distance of
2000 samples to 2000 samples of the teacher's DDPM-100 sampler (the distribution a
distribution-matching student targets), plus the mode-A mass and the in-mode fraction.

Recipes: DMD: Adam betas (0, 0.999), lr 3e-5 generator / 1e-3 fake; ``weighting`` "eps"
(default) or "dmd"; "eps" with the teacher-ODE anchor (weight 0.5, DDIM-10); "eps" with a 2-step
generator (sampled with 2 steps); consistency: tests/test_distill_toy.py's recipe (Adam 2e-3
cosine, skip 10, EMA 0.95 -> 0.999), sampled with one step.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gmm

from policyprune.distill import (
    ConsistencyDistiller,
    DistillConfig,
    DistributionMatchingConfig,
    DistributionMatchingDistiller,
)
from policyprune.sampling import DDPMSampler
from policyprune.train import fit

CONDITIONS = (0.1, 0.5, 0.9)
N = 2000


def _metrics(sample, refs) -> dict[str, float]:
    rows = []
    with torch.no_grad():
        for cv in CONDITIONS:
            x = sample({"c": torch.full((N, 1), cv)}, torch.Generator().manual_seed(8))
            ref = refs[cv]
            rows.append(
                (gmm.sliced_wasserstein(x, ref), gmm.mass_a(x) - gmm.mass_a(ref), gmm.in_mode(x))
            )
    return {
        "sw": sum(r[0] for r in rows) / len(rows),
        "mass_error": max(abs(r[1]) for r in rows),
        "in_mode": sum(r[2] for r in rows) / len(rows),
    }


def _train(loss_of, opt, steps, lrs=None, after=None) -> float:
    """``steps`` optimizer steps through the library's loop; returns the wall seconds."""
    params = [p for group in opt.param_groups for p in group["params"]]
    batches = gmm.policy_batches(256, torch.Generator().manual_seed(123))
    hooks = [] if after is None else [lambda _: after()]
    t0 = time.perf_counter()
    fit(params, loss_of, batches, opt, steps, lr_scheduler=lrs, after_step=hooks, progress=False)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    teacher, sched, adapter = gmm.load_teacher(), gmm.schedule(), gmm.GMMAdapter()
    refs = {}
    with torch.no_grad():
        for cv in CONDITIONS:
            cond = {"c": torch.full((N, 1), cv)}
            refs[cv] = DDPMSampler(teacher, adapter, sched, 100).sample(
                cond, generator=torch.Generator().manual_seed(7)
            )
    out: dict[str, dict] = {"steps": args.steps, "batch": 256, "rows": {}}
    variants = {
        "dmd-eps": DistributionMatchingConfig(weighting="eps"),
        "dmd-dmd": DistributionMatchingConfig(weighting="dmd"),
        "dmd-eps-anchor0.5": DistributionMatchingConfig(anchor_weight=0.5, anchor="teacher"),
        "dmd-eps-nfe2": DistributionMatchingConfig(nfe=2),
    }
    for name, config in variants.items():
        torch.manual_seed(0)
        d = DistributionMatchingDistiller(
            teacher, copy.deepcopy(teacher).train(), sched, adapter, config
        )
        opt = torch.optim.Adam(d.param_groups(3e-5, 1e-3), betas=(0.0, 0.999))

        def sample(cond, g, d=d):
            return d.sampler().sample(cond, generator=g)

        before = _metrics(sample, refs)
        secs = _train(d.loss, opt, args.steps)
        out["rows"][name] = {
            "config": config.to_dict(),
            "init": before,
            "final": _metrics(sample, refs),
            "train_seconds": round(secs, 1),
        }
        print(name, out["rows"][name], flush=True)
    torch.manual_seed(0)
    student = copy.deepcopy(teacher).train()
    cd = ConsistencyDistiller(
        teacher,
        student,
        sched,
        adapter,
        DistillConfig(skip=10, total_steps=args.steps, seed=0),
    )
    opt = torch.optim.Adam(student.parameters(), lr=2e-3)
    lrs = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)

    def cm1(cond, g):
        return cd.sampler(1).sample(cond, generator=g)

    before = _metrics(cm1, refs)
    secs = _train(cd.loss, opt, args.steps, lrs, cd.update_target)
    out["rows"]["consistency-1"] = {
        "init": before,
        "final": _metrics(cm1, refs),
        "train_seconds": round(secs, 1),
    }
    print("cm1", out["rows"]["consistency-1"], flush=True)
    text = json.dumps(out, indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
