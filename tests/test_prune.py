"""finalize, PruneResult JSON, save/load round trip, score-only selection."""

from __future__ import annotations

import json

import pytest
import torch

import policyprune as pp
from conftest import tiny_dpt


def inputs(m, batch=3, seed=0):
    return pp.get_adapter(m).example_inputs(m, batch, torch.Generator().manual_seed(seed))


def call(m, inp):
    return pp.get_adapter(m).denoise(m, inp.sample, inp.t, inp.cond)


@pytest.mark.parametrize("scheme", ["2:4", "1:2", "3:4", "1:4", [(1, 2), (2, 2)]])
def test_finalize_equals_the_eval_mode_hard_gated_model(scheme):
    m = tiny_dpt(4, n_cond_layers=2).eval()
    gates = pp.insert_gates(m, pp.PruneConfig(scheme=scheme, groups=["decoder"]))
    with torch.no_grad():
        for logit in gates.logits:
            logit.copy_(torch.randn(logit.shape, generator=torch.Generator().manual_seed(1)))
    inp = inputs(m)
    gated = call(m, inp)
    expect_kept = pp.prune.gate_result(m).kept
    pruned, result = pp.finalize(m)
    assert result.kept == expect_kept
    assert len(pruned.decoder.layers) == sum(
        len(k) for g, k in result.kept.items() if g == "decoder"
    )
    assert len(pruned.encoder.layers) == 2  # not pruned
    torch.testing.assert_close(call(pruned.eval(), inp), gated, rtol=0, atol=0)
    assert not hasattr(m, "prune_gates") and len(m.decoder.layers) == 4  # original kept intact
    with pytest.raises(ValueError, match="has no gates"):
        pp.finalize(m)


def test_finalize_keeps_the_learned_subset_not_the_first_layers():
    m = tiny_dpt(4).eval()
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="2:4"))
    with torch.no_grad():
        gates.logits[0].zero_()
        gates.logits[0][-1] = 1.0  # mask keeps blocks {2, 3}
    w2 = m.decoder.layers[2].linear1.weight.detach().clone()
    pruned, result = pp.finalize(m)
    assert result.kept == {"decoder": [2, 3]}
    assert torch.equal(pruned.decoder.layers[0].linear1.weight, w2)


def test_prune_result_json_is_stable_and_round_trips():
    m = tiny_dpt(4)
    pp.insert_gates(m, pp.PruneConfig(scheme=[(1, 2), (1, 2)]))
    _, result = pp.finalize(m)
    text = result.to_json()
    assert text == result.to_json()
    data = json.loads(text)
    assert set(data) == {
        "adapter",
        "kept",
        "original_depth",
        "probabilities",
        "scheme",
        "scores",
        "selection",
        "version",
    }
    assert list(data) == sorted(data)
    assert pp.PruneResult.from_json(text) == result
    with pytest.raises(ValueError, match="expected a JSON object with version 1"):
        pp.PruneResult.from_json('{"version": 99}')


def test_save_load_round_trip_reproduces_outputs_exactly(tmp_path):
    m = tiny_dpt(4, seed=3).eval()
    pp.insert_gates(m, pp.PruneConfig(scheme="1:2"))
    pruned, result = pp.finalize(m)
    with torch.no_grad():  # fine-tuned weights must be what is saved
        pruned.decoder.layers[0].linear1.weight.add_(0.5)
    out_dir = pp.save_pruned(pruned, result, tmp_path / "pruned")
    assert sorted(p.name for p in out_dir.iterdir()) == ["model.safetensors", "prune.json"]
    loaded, loaded_result = pp.load_pruned(tiny_dpt(4, seed=99), out_dir)
    assert loaded_result == result
    inp = inputs(m)
    torch.testing.assert_close(call(loaded.eval(), inp), call(pruned.eval(), inp), rtol=0, atol=0)
    with pytest.raises(ValueError, match="already pruned"):
        pp.apply_prune(loaded, result)
    with pytest.raises(ValueError, match="expected file 'model.safetensors'"):
        pp.load_pruned(tiny_dpt(4), tmp_path)


def test_score_only_selection_and_first_n():
    m = tiny_dpt(4)
    with torch.no_grad():
        m.decoder.layers[3].linear1.weight.mul_(5)
        m.decoder.layers[1].linear1.weight.mul_(5)
    svd = pp.selection_result(m, "2:4", method="svd")
    assert svd.kept == {"decoder": [1, 3]} and svd.selection == "svd-scores"
    first = pp.selection_result(m, "1:2", method="first")
    assert first.kept == {"decoder": [0, 2]}
