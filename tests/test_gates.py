"""Gates: identity invariants, initialisation sign, gradients, annealing, removal."""

from __future__ import annotations

import pytest
import torch

import policyprune as pp
from conftest import tiny_dpt
from policyprune.prune.gates import init_logits
from policyprune.prune.scheme import plan_scheme


def inputs(m, batch=3, seed=0):
    return pp.get_adapter(m).example_inputs(m, batch, torch.Generator().manual_seed(seed))


def call(m, inp):
    return pp.get_adapter(m).denoise(m, inp.sample, inp.t, inp.cond)


@pytest.mark.parametrize("training", [False, True])
def test_keep_all_is_bit_identical_to_the_original(training):
    m = tiny_dpt(4, n_cond_layers=2).train(training)
    inp = inputs(m)
    torch.manual_seed(0)
    ref = call(m, inp)
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="1:2"))
    with gates.forced("all"):
        torch.manual_seed(0)
        out = call(m, inp)
    assert torch.equal(ref, out)


def test_state_dict_keys_unchanged_apart_from_gates_and_removal_restores():
    m = tiny_dpt(4).eval()
    keys = list(m.state_dict())
    inp = inputs(m)
    ref = call(m, inp)
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="2:4"))
    assert list(m.state_dict())[: len(keys)] == keys
    assert sorted(k for k in m.state_dict() if k not in keys) == [
        "prune_gates.logits.0",
        "prune_gates.progress",
    ]
    assert any(p is gates.logits[0] for p in m.parameters())
    pp.remove_gates(m)
    assert list(m.state_dict()) == keys
    assert torch.equal(call(m, inp), ref)
    assert not any(layer._forward_hooks for layer in m.decoder.layers) and not m._forward_pre_hooks


def test_eval_mode_uses_the_argmax_mask_deterministically():
    m = tiny_dpt(4).eval()
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="2:4"))
    with torch.no_grad():
        gates.logits[0].copy_(torch.arange(6.0))  # argmax = last mask = keep {2, 3}
    inp = inputs(m)
    out1, out2 = call(m, inp), call(m, inp)
    assert torch.equal(out1, out2)
    with gates.forced([[0, 0, 1, 1]]):
        assert torch.equal(call(m, inp), out1)
    with gates.forced([[1, 1, 0, 0]]):
        assert not torch.allclose(call(m, inp), out1)


def test_init_sign_more_important_block_raises_every_mask_keeping_it():
    groups = pp.get_adapter("dpt").block_groups(tiny_dpt(4))
    runs = plan_scheme("2:4", groups)
    paths = {(g.name, b.index): b.path for g in groups for b in g.blocks}
    scores = {p: 1.0 for p in paths.values()}
    scores["decoder.layers.2"] = 5.0
    (logits,) = init_logits(runs, paths, scores)
    masks = runs[0].masks()
    keeps2 = masks[:, 2] == 1
    assert logits[keeps2].min() > logits[~keeps2].max()
    # Exactly the sum of the normalised scores of the kept blocks.
    p = torch.tensor([1.0, 1.0, 5.0, 1.0]) / 8.0
    torch.testing.assert_close(logits, masks @ p)


def test_gates_get_gradients_and_change_after_a_step_from_param_groups():
    m = tiny_dpt(4).train()
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="2:4"))
    groups = gates.param_groups(lr=1e-3, weight_decay=0.01)
    assert groups[-1]["lr"] == pytest.approx(1e-2) and groups[-1]["weight_decay"] == 0.0
    assert groups[0]["weight_decay"] == 0.01
    assert {id(p) for p in groups[-1]["params"]} == {id(gates.logits[0])}
    assert all(id(p) != id(gates.logits[0]) for p in groups[0]["params"])
    opt = torch.optim.AdamW(groups)
    before = gates.logits[0].detach().clone()
    inp = inputs(m, batch=8)
    loss = call(m, inp).pow(2).mean()
    loss.backward()
    assert gates.logits[0].grad is not None and gates.logits[0].grad.abs().sum() > 0
    opt.step()
    assert not torch.equal(before, gates.logits[0].detach())


def test_one_draw_per_sample_in_training():
    m = tiny_dpt(4).train()
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="2:4", scaling=(1.0, 1.0)))
    torch.manual_seed(0)
    (masks,) = gates.sample_masks(64)
    assert masks.shape == (64, 4) and (masks.sum(1) == 2).all()
    assert len({tuple(r) for r in masks.tolist()}) > 1  # samples differ


def test_annealing_schedule_and_progress_is_state():
    m = tiny_dpt(4)
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="2:4", tau=(4.0, 0.1), scaling=(100.0, 50.0)))
    assert gates.tau == pytest.approx(4.0) and gates.scaling == pytest.approx(100.0)
    gates.step(0.5)
    assert gates.tau == pytest.approx(2.05) and gates.scaling == pytest.approx(75.0)
    gates.step(1.0)
    assert gates.tau == pytest.approx(0.1)
    assert float(m.state_dict()["prune_gates.progress"]) == 1.0
    with pytest.raises(ValueError, match=r"progress: expected a value in \[0, 1\], got 1.5"):
        gates.step(1.5)


def test_bad_input():
    m = tiny_dpt(4)
    with pytest.raises(ValueError, match="M=3 must divide the group's 4 blocks"):
        pp.insert_gates(m, pp.PruneConfig(scheme="1:3"))
    with pytest.raises(ValueError, match=r"scores: unknown block paths \['decoder.layers.9'\]"):
        pp.insert_gates(m, pp.PruneConfig(scheme="1:2"), scores={"decoder.layers.9": 1.0})
    with pytest.raises(TypeError, match="config: expected a PruneConfig"):
        pp.insert_gates(m, "2:4")
    with pytest.raises(ValueError, match="tau: expected"):
        pp.PruneConfig(tau=(4.0, 0.0))
    pp.insert_gates(m, pp.PruneConfig(scheme="1:2"))
    with pytest.raises(ValueError, match="already has gates"):
        pp.insert_gates(m, pp.PruneConfig(scheme="1:2"))
    gates = m.prune_gates
    with pytest.raises(ValueError, match=r"masks: expected 'all' or 2 masks"):
        with gates.forced([[1, 0]]):
            pass
