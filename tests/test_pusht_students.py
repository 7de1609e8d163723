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


def _tiny_data(n: int):
    """A stand-in for the training windows: ``len(train)`` and ``batch(index)``."""
    cfg = ModelConfig(n_layer=1, n_head=2, n_emb=16)
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(n, cfg.n_obs_steps, cfg.obs_dim, generator=g)
    act = torch.randn(n, cfg.horizon, cfg.action_dim, generator=g)

    class Data:
        train = range(n)

        def batch(self, index):
            index = torch.as_tensor(index)
            return {"action": act[index], "cond": {"cond": obs[index]}}

    return cfg, Data()


def test_bank_build_resumes_to_the_same_numbers_and_is_the_teachers_sampler(tmp_path, monkeypatch):
    import policyprune as pp
    from benchmarks.pusht import bank as bank_mod
    from policyprune.distill import TrajectoryConfig, TrajectoryDistiller
    from policyprune.sampling import DPMSolverSampler

    monkeypatch.setattr(bank_mod, "CHUNK", 4)
    cfg, data = _tiny_data(10)
    torch.manual_seed(0)
    teacher = cfg.build().eval()
    config = TrajectoryConfig(nfe=2, teacher_nfe=10)

    def distiller():
        return TrajectoryDistiller(teacher, cfg.build(), cfg.schedule(), config=config)

    whole = bank_mod.build_bank(distiller(), data, tmp_path / "a", passes=2)
    assert whole["trajectory"].shape == (20, 11, cfg.horizon, cfg.action_dim)
    # killed after two chunks: the rebuilt bank is the same, bit for bit
    (tmp_path / "b").mkdir()
    for name in sorted(p.name for p in (tmp_path / "a").glob("chunk-*"))[:2]:
        (tmp_path / "b" / name).write_bytes((tmp_path / "a" / name).read_bytes())
    again = bank_mod.build_bank(distiller(), data, tmp_path / "b", passes=2)
    assert all(torch.equal(whole[k], again[k]) for k in whole)
    # the two passes drew different noise for the same windows
    assert not torch.equal(whole["noise"][:10], whole["noise"][10:])
    # each endpoint is the teacher's DPM-Solver++(2M)-10 sample from the stored noise
    ref = DPMSolverSampler(teacher, pp.get_adapter(teacher), cfg.schedule(), 10, clipped_eps=True)
    with torch.no_grad():
        out = ref(whole["noise"], {"cond": whole["cond"]})
    assert torch.allclose(out, whole["trajectory"][:, -1], atol=1e-6)
    # a distiller on another grid refuses the bank
    other = TrajectoryDistiller(
        teacher, cfg.build(), cfg.schedule(), config=TrajectoryConfig(nfe=2, teacher_nfe=20)
    )
    import pytest

    with pytest.raises(ValueError, match="grid"):
        bank_mod.build_bank(other, data, tmp_path / "a", passes=2)


def test_bank_batches_resume_where_they_stopped():
    from benchmarks.pusht.bank import BankBatches

    bank = {
        "cond": torch.arange(10.0).reshape(10, 1, 1),
        "noise": torch.zeros(10, 2, 1),
        "trajectory": torch.arange(10.0).reshape(10, 1, 1, 1).repeat(1, 3, 2, 1),
    }
    a = BankBatches(bank, 3, seed=1)
    first = [b["cond"]["cond"].flatten().tolist() for b in a]
    second = [b["cond"]["cond"].flatten().tolist() for b in a]
    assert first != second and len(first) == 3
    b = BankBatches(bank, 3, seed=1)
    b.load_state_dict(a.state_dict())
    a_next = [x["cond"]["cond"].flatten().tolist() for x in a]
    b_next = [x["cond"]["cond"].flatten().tolist() for x in b]
    assert a_next == b_next
    batch = next(iter(BankBatches(bank, 3, seed=1)))
    assert torch.equal(batch["action"], batch["trajectory"][:, -1])
