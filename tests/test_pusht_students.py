"""The Push-T students runner's pieces that decide numbers: which states the learning curves
read (training side only), folder names, and the output-distillation loss of a longer stage 1."""

from __future__ import annotations

import numpy as np
import torch

from benchmarks.pusht.compress import teacher_matching_loss
from benchmarks.pusht.env_runner import load_eval_states
from benchmarks.pusht.policy import ModelConfig
from benchmarks.pusht.students import student_name, train_side_states
from conftest import PUSHT_DATA


def test_curve_states_are_training_episode_starts_and_never_test_or_held_out():
    states = train_side_states(10)
    assert states.shape == (10, 5) and np.isfinite(states).all()
    assert len({tuple(s) for s in states}) == 10  # ten different episodes
    path = PUSHT_DATA / "pusht_eval_states.json"
    for split in ("test", "held_out"):
        evals = load_eval_states(path, split)
        closest = np.abs(states[:, None, :] - evals[None, :, :]).max(-1).min()
        assert closest > 1.0, f"a curve state is (nearly) a {split} state"
    # the first n of more: the set grows, it does not reshuffle
    assert np.array_equal(train_side_states(12)[:10], states)


def test_student_names_say_scheme_selection_recipe_and_only_a_nonzero_seed():
    assert student_name("4:8", "learned", "cd-ode") == "4-8-learned-cd-ode"
    assert student_name("2:8", "learned+ddpm6000", "dmd-2", 1) == "2-8-learned+ddpm6000-dmd-2@seed1"


def test_teacher_matching_loss_is_zero_for_the_teacher_and_positive_for_another_model():
    cfg = ModelConfig(n_layer=2, n_head=2, n_emb=16)
    torch.manual_seed(0)
    teacher, other = cfg.build().eval(), cfg.build().eval()
    batch = {
        "action": torch.randn(4, cfg.horizon, cfg.action_dim),
        "cond": {"cond": torch.randn(4, cfg.n_obs_steps, cfg.obs_dim)},
    }
    schedule = cfg.schedule()

    def loss(model):
        return teacher_matching_loss(
            model, teacher, schedule, batch, torch.Generator().manual_seed(3)
        )

    assert loss(teacher).item() == 0.0
    assert loss(other).item() > 1e-4
    # the target carries no gradient: only the student's parameters get one
    student = cfg.build()
    loss(student).backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in student.parameters())

