"""Optional width stage and the prune_and_finetune reference driver."""

from __future__ import annotations

import itertools

import pytest
import torch

import policyprune as pp
from conftest import tiny_dpt
from policyprune.prune.width import prune_mlp_width


def test_width_pruning_keeps_model_runnable_and_exact_when_dropped_units_are_dead():
    m = tiny_dpt(2).eval()
    adapter = pp.get_adapter(m)
    with torch.no_grad():  # make half of each MLP's hidden units dead (zero in and out)
        for layer in m.decoder.layers:
            layer.linear1.weight[64:] = 0
            layer.linear1.bias[64:] = 0
            layer.linear2.weight[:, 64:] = 0
    inp = adapter.example_inputs(m, 3, torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = adapter.denoise(m, inp.sample, inp.t, inp.cond)
    changed = prune_mlp_width(m, ratio=0.5)
    assert changed == {"decoder.layers.0": (128, 64), "decoder.layers.1": (128, 64)}
    assert m.decoder.layers[1].linear2.in_features == 64
    with torch.no_grad():
        out = adapter.denoise(m, inp.sample, inp.t, inp.cond)
    # GELU(0) = 0, so removing dead units changes nothing.
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-6)
    ep = torch.export.export(m, (inp.sample, inp.t, inp.cond["cond"]))
    torch.testing.assert_close(
        ep.module()(inp.sample, inp.t, inp.cond["cond"]), out, atol=1e-5, rtol=0
    )


def test_width_pruning_bad_ratio():
    with pytest.raises(ValueError, match=r"ratio: expected a fraction in \[0, 1\), got 1.0"):
        prune_mlp_width(tiny_dpt(2), ratio=1.0)


def test_prune_and_finetune_driver():
    m = tiny_dpt(4)
    adapter = pp.get_adapter(m)
    gen = torch.Generator().manual_seed(0)
    batches = (adapter.example_inputs(m, 4, gen) for _ in itertools.count())

    def loss_fn(model, b):
        return adapter.denoise(model, b.sample, b.t, b.cond).pow(2).mean()

    run = pp.prune_and_finetune(
        m,
        loss_fn,
        batches,
        pp.PruneConfig(scheme="2:4"),
        prune_steps=3,
        finetune_steps=2,
        progress=False,
    )
    assert len(run.prune_losses) == 3 and len(run.finetune_losses) == 2
    assert run.result.depth() == {"decoder": 2} and len(run.model.decoder.layers) == 2
    assert not hasattr(m, "prune_gates") and len(m.decoder.layers) == 4
    with pytest.raises(ValueError, match="batches: ran out after 1 of 3"):
        pp.prune_and_finetune(
            tiny_dpt(4),
            loss_fn,
            iter([next(batches)]),
            pp.PruneConfig(scheme="2:4"),
            prune_steps=3,
            progress=False,
        )
