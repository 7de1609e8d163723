"""The gates learn: the training signal overrides a wrong score-based initialisation.

Construction: a 4-layer DP-T whose target function is the *same network with only blocks 2 and 3*
(so keeping {2, 3} gives zero loss). Blocks 0 and 1 get their MLP output weights scaled up, which
raises their SVD scores, so the initial gate logits prefer keeping {0, 1}. After a short joint
training (weights and gates), the finalized mask must be {2, 3}. The authors' released code built
its optimizer before replacing the gate parameters, so its gates never moved and it would keep
{0, 1} here.
"""

from __future__ import annotations

import copy

import torch

import policyprune as pp
from conftest import tiny_dpt


def test_gates_learn_the_right_blocks_against_a_wrong_init():
    torch.manual_seed(0)
    model = tiny_dpt(4, seed=0).train()
    with torch.no_grad():
        for i in (0, 1):
            model.decoder.layers[i].linear2.weight.mul_(3.0)
    adapter = pp.get_adapter(model)
    target_net = copy.deepcopy(model).eval()
    adapter.remove_blocks(target_net, adapter.block_groups(target_net)[0], [2, 3])

    gates = pp.insert_gates(model, pp.PruneConfig(scheme="2:4"))
    init_choice = gates.best_choice()[0]
    init_kept = [i for i, v in enumerate(gates.mask_table(0)[init_choice].tolist()) if v]
    assert init_kept == [0, 1], "the construction must make the score-based init prefer {0, 1}"

    groups = gates.param_groups(lr=1e-3)  # gates at 10x = 1e-2
    groups[0]["lr"] = 1e-4  # the weights move little, so the gates must do the work
    opt = torch.optim.Adam(groups)
    steps = 100
    gen = torch.Generator().manual_seed(1)
    for step in range(steps):
        gates.step(step / (steps - 1))
        inp = adapter.example_inputs(model, batch=8, generator=gen)
        with torch.no_grad():
            target = adapter.denoise(target_net, inp.sample, inp.t, inp.cond)
        loss = (adapter.denoise(model, inp.sample, inp.t, inp.cond) - target).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    pruned, result = pp.finalize(model)
    assert result.kept == {"decoder": [2, 3]}
    assert gates.best_choice()[0] != init_choice
    # The kept model reproduces the target closely (the weights barely moved at lr 1e-4).
    inp = adapter.example_inputs(pruned, batch=8, generator=gen)
    with torch.no_grad():
        err = (
            (
                adapter.denoise(pruned.eval(), inp.sample, inp.t, inp.cond)
                - adapter.denoise(target_net, inp.sample, inp.t, inp.cond)
            )
            .abs()
            .max()
        )
    assert err < 0.1
