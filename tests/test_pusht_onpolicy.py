"""The on-policy (DAgger) rounds of a Push-T trajectory student: disjoint rollout starts, a round
that records the student's own windows, labels them with the teacher and trains on the mix, and a
resumed round that gives the same weights."""

from __future__ import annotations

import copy
import shutil

import numpy as np
import pytest
import torch

from benchmarks.pusht.env_runner import load_eval_states
from benchmarks.pusht.onpolicy import OnPolicy, OnPolicyConfig, rollout_starts
from benchmarks.pusht.students import Students
from benchmarks.pusht.table2 import load_student_info
from conftest import PUSHT_DATA, ROOT

STUDENT = ROOT / "benchmarks/pusht/results/students/4-8-learned+ddpm6000-traj-4"


def test_rollout_starts_are_gym_resets_and_never_test_or_held_out():
    from benchmarks.pusht.make_heldout_states import draw

    starts = rollout_starts(20000, 3)
    vectors, _ = draw([20000, 20001, 20002])  # checked against the env's own seeded reset
    assert np.array_equal(starts, np.asarray(vectors))
    for split in ("test", "held_out"):
        evals = load_eval_states(PUSHT_DATA / "pusht_eval_states.json", split)
        many = rollout_starts(20000, 64)
        assert np.abs(many[:, None] - evals[None]).max(-1).min() > 1.0


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="episodes"):
        OnPolicyConfig(episodes=0)
    with pytest.raises(ValueError, match="lr"):
        OnPolicyConfig(lr=2.0)


def _weights(path):
    from safetensors.torch import load_file

    return load_file(str(next((path / "model").glob("*.safetensors"))))


@pytest.mark.slow
def test_a_round_labels_the_students_own_windows_and_resumes_to_the_same_weights(tmp_path):
    from policyprune.distill.bank import ConditionWindows, build_bank

    torch.set_num_threads(1)
    config = OnPolicyConfig(rounds=1, episodes=2, steps=4)
    runs = []
    for name in ("a", "b"):
        runner = Students(tmp_path / name, curve_states=1, threads=1)
        op = OnPolicy(runner, STUDENT, config)
        # a small demonstration bank stands in for the 47k-window one
        cond = runner.data.batch(np.arange(16))["cond"]["cond"]
        demo = build_bank(
            op.distiller(copy.deepcopy(runner.teacher), seed=0),
            ConditionWindows({"cond": cond}, (runner.mcfg.horizon, runner.mcfg.action_dim)),
            tmp_path / name / "demo",
        )
        runs.append((runner, op, demo))
    runner, op, demo = runs[0]
    row = op.round(0, demo, [])
    rdir = op.work / "round-0"
    with np.load(rdir / "windows.npz") as z:
        windows = z["windows"]
    assert windows.shape[1:] == (2, 20) and len(windows) == row["windows"] > 2
    assert set(row["endpoint_error_before"]) == {"demo", "onpolicy"}
    assert all(np.isfinite(v) for v in row["endpoint_error_before"].values())
    base, trained = _weights(STUDENT), _weights(rdir)
    assert any(not torch.equal(base[k], trained[k]) for k in base)  # it trained
    # the second folder resumes from the first's rollouts and labels (a run killed after them)
    _, op_b, demo_b = runs[1]
    for part in ("windows.npz", "bank"):
        src, dst = rdir / part, op_b.work / "round-0" / part
        dst.parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    op_b.round(0, demo_b, [])
    again = _weights(op_b.work / "round-0")
    assert all(torch.equal(trained[k], again[k]) for k in trained)
    # a finished round is read back, not rerun
    assert op.round(0, demo, [])["finished"] == row["finished"]
    assert load_student_info(STUDENT)["kind"] == "traj"
