"""The contract both EDM families (MDT-V, MoDE) share, one test body each, run for both.

Gate invariants (keep-all is bit-identical, finalize equals the hard-gated model), block removal
equals a model built with those blocks, schemes that do not tile a group are refused, the preset
table, and consistency distillation learning on a toy batch. Family-specific behaviour (discovery
paths, scores, the hoisted encoder, routing, bad input) stays in ``test_mdtv_adapter.py`` and
``test_mode_adapter.py``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import torch
from torch import nn

import policyprune as pp
from conftest import randomize_gate_logits, tiny_mdtv, tiny_mode
from policyprune.adapters.mdtv import MDTVAdapter
from policyprune.adapters.mode import MoDEAdapter
from policyprune.distill import ConsistencyDistiller, DistillConfig
from policyprune.sampling.schedules import EDMSchedule


@dataclass(frozen=True)
class Family:
    """What a shared test needs to know about one family's tiny model."""

    name: str
    adapter: type
    tiny: Callable[..., nn.Module]  # tiny(*depth, seed=, dropout=); depth in `containers` order
    containers: dict[str, str]  # block group -> path of its block list
    depth_attrs: dict[str, tuple[str, str]]  # block group -> (owner path, attribute) of its depth

    def __str__(self) -> str:  # the test id
        return self.name


MDTV = Family(
    "mdtv",
    MDTVAdapter,
    tiny_mdtv,
    {"encoder": "inner_model.encoder.blocks", "decoder": "inner_model.decoder.blocks"},
    {"encoder": ("inner_model", "n_enc_layers"), "decoder": ("inner_model.decoder", "n_layers")},
)
MODE = Family(
    "mode",
    MoDEAdapter,
    tiny_mode,
    {"blocks": "inner_model.blocks"},
    {"blocks": ("inner_model", "n_layers")},
)
E3D3 = {"encoder": "3:4", "decoder": "3:4"}


def inputs(fam: Family, m: nn.Module, batch: int = 3, seed: int = 0):
    return fam.adapter().example_inputs(m, batch, torch.Generator().manual_seed(seed))


def call(fam: Family, m: nn.Module, inp, prepared: bool = False) -> torch.Tensor:
    """One denoiser call, through the plain path or the hoisted-condition one."""
    adapter = fam.adapter()
    if prepared:
        cond = adapter.prepare_condition(m, inp.cond)
        return adapter.denoise_prepared(m, inp.sample, inp.t, cond)
    return adapter.denoise(m, inp.sample, inp.t, inp.cond)


def blocks(m: nn.Module, path: str) -> nn.Module:
    return m.get_submodule(path)


# ---- gate invariants ------------------------------------------------------------------------
@pytest.mark.parametrize("prepared", [False, True])
@pytest.mark.parametrize("training", [False, True])
@pytest.mark.parametrize(
    "fam, scheme", [(MDTV, {"encoder": "1:2", "decoder": "1:2"}), (MODE, "2:4")], ids=str
)
def test_keep_all_is_bit_identical_to_the_original(fam, scheme, training, prepared):
    # training: dropout and goal dropout (MoDE: stochastic routing too)
    m = fam.tiny(dropout=0.2).train(training)
    inp = inputs(fam, m)
    torch.manual_seed(0)
    ref = call(fam, m, inp, prepared)
    gates = pp.insert_gates(m, pp.PruneConfig(scheme=scheme))
    with gates.forced("all"):
        torch.manual_seed(0)
        out = call(fam, m, inp, prepared)
    assert torch.equal(ref, out)
    if training:  # the seed matters, so the comparison above is not vacuous
        torch.manual_seed(1)
        assert not torch.equal(call(fam, m, inp, prepared), ref)


@pytest.mark.parametrize(
    "fam, depth, scheme",
    [
        (MDTV, (2, 2), {"encoder": "1:2", "decoder": "1:2"}),
        (MDTV, (2, 2), "1:2"),
        (MDTV, (2, 2), {"decoder": "1:2"}),
        (MDTV, (4, 4), E3D3),
        (MDTV, (4, 4), {"encoder": "1:4", "decoder": [(1, 2), (1, 2)]}),
        (MODE, (4,), "1:2"),
        (MODE, (4,), "2:4"),
        (MODE, (4,), "1:4"),
        (MODE, (4,), [(1, 3), (1, 1)]),
    ],
    ids=str,
)
def test_finalize_equals_the_eval_mode_hard_gated_model(fam, depth, scheme):
    m = fam.tiny(*depth).eval()
    gates = pp.insert_gates(m, pp.PruneConfig(scheme=scheme))
    randomize_gate_logits(gates)
    inp = inputs(fam, m)
    gated, gated_prepared = call(fam, m, inp), call(fam, m, inp, prepared=True)
    torch.testing.assert_close(gated_prepared, gated, rtol=0, atol=0)
    expect = pp.prune.gate_result(m).kept
    pruned, result = pp.finalize(m)
    assert result.kept == expect and result.adapter == fam.name
    for (group, path), n in zip(fam.containers.items(), depth):
        assert len(blocks(pruned, path)) == len(result.kept[group])
        if isinstance(scheme, dict) and group not in scheme:
            assert result.kept[group] == list(range(n))  # not pruned
    torch.testing.assert_close(call(fam, pruned.eval(), inp), gated, rtol=0, atol=0)
    torch.testing.assert_close(call(fam, pruned, inp, prepared=True), gated, rtol=0, atol=0)
    # finalize works on a copy: the gated model keeps its blocks and loses its gates
    assert [len(blocks(m, p)) for p in fam.containers.values()] == list(depth)
    assert not hasattr(m, "prune_gates")


# ---- removal --------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "fam, depth, keep",
    [
        (MDTV, (4, 4), {"encoder": [1, 3], "decoder": [0]}),
        (MODE, (4,), {"blocks": [0, 3]}),
    ],
    ids=str,
)
def test_removal_equals_model_built_with_those_blocks_and_updates_depth_attributes(
    fam, depth, keep
):
    m = fam.tiny(*depth).eval()
    for (owner, attr), n in zip(fam.depth_attrs.values(), depth):
        setattr(m.get_submodule(owner), attr, n)  # a variant that records its depth
    adapter = pp.get_adapter(m)
    ref = fam.tiny(*(len(keep[g]) for g in fam.containers), seed=9).eval()
    state = m.state_dict()
    for group, path in fam.containers.items():
        for new, old in enumerate(keep[group]):
            prefix = f"{path}.{old}."
            for k, v in list(state.items()):
                if k.startswith(prefix):
                    state[f"{path}.{new}.{k[len(prefix) :]}"] = v
    ref.load_state_dict({k: v for k, v in state.items() if k in ref.state_dict()}, strict=True)
    for g in adapter.block_groups(m):
        adapter.remove_blocks(m, g, keep[g.name])
    for group, path in fam.containers.items():
        assert isinstance(blocks(m, path), nn.ModuleList)
        owner, attr = fam.depth_attrs[group]
        assert getattr(m.get_submodule(owner), attr) == len(keep[group])
    assert [len(g) for g in adapter.block_groups(m)] == [len(keep[g]) for g in fam.containers]
    inp = inputs(fam, m)
    torch.testing.assert_close(call(fam, m, inp), call(fam, ref, inp), rtol=0, atol=0)
    torch.testing.assert_close(
        call(fam, m, inp, prepared=True), call(fam, ref, inp), rtol=0, atol=0
    )


# ---- bad schemes ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "fam, depth, scheme, message",
    [
        (
            MDTV,
            (2, 2),
            "3:4",
            r"scheme '3:4' for block group 'encoder': M=4 must divide the group's 2 blocks",
        ),
        (
            MDTV,
            (2, 2),
            {"encoder": "1:2", "decoder": "3:4"},
            r"for block group 'decoder': M=4 must divide",
        ),
        (MDTV, (2, 2), {"blocks": "1:2"}, r"block groups \['blocks'\] are not in this model"),
        (MDTV, (2, 2), "D3/1-2", r"the name says depth 3"),
        (
            MODE,
            (2,),
            "3:4",
            r"scheme '3:4' for block group 'blocks': M=4 must divide the group's 2 blocks",
        ),
        (MODE, (2,), [(1, 1)], r"the M's must add up to the group's 2 blocks, got 1"),
        (MODE, (2,), {"decoder": "1:2"}, r"block groups \['decoder'\] are not in this model"),
    ],
    ids=str,
)
def test_schemes_that_do_not_tile_a_group_are_refused(fam, depth, scheme, message):
    m = fam.tiny(*depth)
    with pytest.raises(ValueError, match=message):
        pp.insert_gates(m, pp.PruneConfig(scheme=scheme))
    assert not hasattr(m, "prune_gates")


@pytest.mark.parametrize("fam", [MDTV, MODE], ids=str)
def test_presets_is_a_dict(fam):
    presets = fam.adapter().presets()
    assert isinstance(presets, dict) and all(callable(v) for v in presets.values())


# ---- distillation ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "fam, scheme", [(MDTV, {"encoder": "1:2", "decoder": "1:2"}), (MODE, "1:2")], ids=str
)
def test_distillation_loss_decreases_on_a_toy_batch(fam, scheme):
    teacher = fam.tiny().eval()
    student = copy.deepcopy(teacher)
    pp.apply_prune(student, pp.selection_result(student, scheme))
    # eval: no dropout and (MoDE) deterministic top-k routing, so a fixed draw gives a fixed loss
    student.eval()
    d = ConsistencyDistiller(
        teacher, student, EDMSchedule.exponential(10), config=DistillConfig(seed=0)
    )
    assert d.adapter.name == fam.name
    inp = inputs(fam, teacher, batch=8, seed=1)
    batch = {"action": inp.sample.clamp(-1, 1), "cond": inp.cond}

    def fixed_draw_loss():
        d.draws = 0  # the same grid positions and noise each time
        with torch.no_grad():
            return sum(float(d.loss(batch)) for _ in range(3)) / 3

    before = fixed_draw_loss()
    opt = torch.optim.Adam(student.parameters(), lr=1e-3)
    for _ in range(20):
        opt.zero_grad()
        d.loss(batch).backward()
        opt.step()
    assert fixed_draw_loss() < 0.85 * before
