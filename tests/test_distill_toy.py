"""Distillation on a toy with a known answer: a conditional 2-D Gaussian mixture.

The teacher (benchmarks/toy/gmm.py: DDPM epsilon MLP, 100 steps, checkpoint made by
benchmarks/toy/make_gmm_teacher.py) is distilled into a same-size student for 1500 steps with the
paper's recipe (DDIM solver, skip 10, L2, EMA 0.95 -> 0.999 linear); then, over the conditions
c = 0.1, 0.5, 0.9 (mode-A weight 0.22, 0.5, 0.78), 4000 samples each:

* the teacher's 100-step DDIM samples put the known mass on each mode;
* the 4-step student matches them: mean sliced-Wasserstein <= 0.06 and per-mode mass within
  0.06 (seen: ~0.04 and <= 0.03);
* NFE 4 is at least as good as NFE 1 (tolerance 0.015; both sit near the 10-step-DDIM ceiling
  that skip 10 implies);
* both are far better than the teacher with 4 DDIM steps: SW at most half of DDIM-4's (seen:
  ~0.3x) and >= 0.2 more of the samples inside a mode (seen: ~0.88 vs ~0.53).
"""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch

from conftest import toy_gmm
from policyprune.distill import ConsistencyDistiller, DistillConfig
from policyprune.sampling import DDIMSampler

ROOT = Path(__file__).resolve().parents[1]
CONDITIONS = (0.1, 0.5, 0.9)
N = 4000
STEPS = 1500


@pytest.fixture(scope="module")
def results():
    gmm = toy_gmm()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic reductions, and fair to a shared machine
    try:
        teacher, sched, adapter = gmm.load_teacher(), gmm.schedule(), gmm.GMMAdapter()
        torch.manual_seed(0)
        student = copy.deepcopy(teacher).train()
        d = ConsistencyDistiller(
            teacher, student, sched, adapter, DistillConfig(skip=10, total_steps=STEPS, seed=0)
        )
        opt = torch.optim.Adam(student.parameters(), lr=2e-3)
        lrs = torch.optim.lr_scheduler.CosineAnnealingLR(opt, STEPS)
        gen = torch.Generator().manual_seed(123)
        for _ in range(STEPS):
            c = torch.rand(512, 1, generator=gen)  # (B, 1)
            loss = d.loss({"action": gmm.sample_actions(c, gen), "cond": {"c": c}})
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            lrs.step()
            d.update_target()

        out = {}
        with torch.no_grad():
            for cv in CONDITIONS:
                cond = {"c": torch.full((N, 1), cv)}
                g = torch.Generator().manual_seed(7)
                ref = DDIMSampler(teacher, adapter, sched, 100).sample(cond, generator=g)
                samples = {
                    "ddim4": DDIMSampler(teacher, adapter, sched, 4).sample(cond, generator=g),
                    "cm1": d.sampler(1).sample(cond, generator=g),
                    "cm4": d.sampler(4).sample(cond, generator=g),
                }
                row = {
                    "ref_mass": gmm.mass_a(ref),
                    "ref_in": gmm.in_mode(ref),
                    "weight": float(gmm.weight_a(torch.tensor(cv))),
                }
                for k, x in samples.items():
                    row[k] = {
                        "sw": gmm.sliced_wasserstein(x, ref),
                        "mass": gmm.mass_a(x),
                        "in": gmm.in_mode(x),
                    }
                out[cv] = row
    finally:
        torch.set_num_threads(threads)
    return out


def _mean(results, key, field):
    return sum(r[key][field] for r in results.values()) / len(results)


def test_teacher_has_the_known_mode_weights(results):
    for cv, r in results.items():
        assert abs(r["ref_mass"] - r["weight"]) <= 0.05, (cv, r["ref_mass"], r["weight"])
        assert r["ref_in"] >= 0.97, (cv, r["ref_in"])


def test_four_step_student_matches_the_100_step_teacher(results):
    assert _mean(results, "cm4", "sw") <= 0.06, results
    for cv, r in results.items():
        assert abs(r["cm4"]["mass"] - r["ref_mass"]) <= 0.06, (cv, r)
        assert r["cm4"]["in"] >= 0.8, (cv, r)


def test_four_steps_at_least_as_good_as_one(results):
    assert _mean(results, "cm4", "sw") <= _mean(results, "cm1", "sw") + 0.015, results


def test_far_better_than_four_ddim_steps(results):
    ddim = _mean(results, "ddim4", "sw")
    for key in ("cm1", "cm4"):
        assert _mean(results, key, "sw") <= 0.5 * ddim, (key, results)
        assert _mean(results, key, "in") >= _mean(results, "ddim4", "in") + 0.2, (key, results)
