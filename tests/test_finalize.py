"""finalize: the adapter instance travels with the gates, the cut copies no autograd state, the
cut is checked against the hard-gated model, a failure leaves the policy as it was, and tied
blocks (pruning units) are cut together."""

from __future__ import annotations

import warnings

import pytest
import torch
from policy_stand_ins import (
    CachingWrapper,
    HeadReadsBlock0,
    InlineDiT,
    ParityDiT,
    TwoTowers,
    example,
)

import policyprune as pp
from conftest import tiny_dpt
from policyprune.adapter import Adapter, Block, BlockGroup
from policyprune.errors import InvalidValue
from policyprune.generic import GenericAdapter
from policyprune.prune.surgery import CutMismatch


def _denoise(adapter, model, inp):
    modes = [(m, m.training) for m in model.modules()]
    with torch.no_grad():
        out = adapter.denoise(model.eval(), inp.sample, inp.t, inp.cond)
    for m, training in modes:
        m.training = training
    return out


def _state(model):
    return (
        [(name, m.training) for name, m in model.named_modules()],
        {k: v.clone() for k, v in model.state_dict().items()},
        sorted(vars(model)),
    )


def _same_state(a, b):
    assert a[0] == b[0] and a[2] == b[2]
    assert a[1].keys() == b[1].keys()
    assert all(torch.equal(a[1][k], b[1][k]) for k in a[1])


def _drop_block_0(gates):
    with torch.no_grad():  # 1:2 runs: the first run keeps its second block
        gates.logits[0].copy_(torch.tensor([0.0, 1.0]))


def test_head_reading_a_removed_block_is_refused_naming_it_and_the_policy_is_unchanged():
    torch.manual_seed(0)
    model = HeadReadsBlock0()
    model.blocks[2].train(False)  # mixed modes must survive the check
    inp = example()
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=inp)
    _drop_block_0(gates)
    adapter = gates.adapter
    before = _state(model)
    gated = _denoise(adapter, model, inp)
    with pytest.raises(CutMismatch) as err:
        pp.finalize(model)
    msg = str(err.value)
    assert "blocks.0" in msg and "max |diff|" in msg and "at output" in msg
    assert [(r.block, r.accessed, r.reader) for r in err.value.readers] == [
        ("blocks.0", "blocks.0.norm1.emb", "")
    ]
    # Exactly as before: gates attached and acting, modes, weights and attributes unchanged.
    assert model.prune_gates is gates
    _same_state(_state(model), before)
    torch.testing.assert_close(_denoise(adapter, model, inp), gated, rtol=0, atol=0)
    with gates.forced("all"):
        assert not torch.equal(_denoise(adapter, model, inp), gated)  # the hooks still gate
    # Keeping block 0, the same model finalizes and the cut equals the gated model.
    with torch.no_grad():
        gates.logits[0].copy_(torch.tensor([1.0, 0.0]))
    gated = _denoise(adapter, model, inp)
    pruned, result = pp.finalize(model)
    assert result.kept["blocks"][0] == 0
    torch.testing.assert_close(_denoise(adapter, pruned, inp), gated, rtol=0, atol=1e-6)


def test_check_false_skips_the_comparison():
    model = HeadReadsBlock0()
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=example())
    _drop_block_0(gates)
    pruned, result = pp.finalize(model, check=False)
    assert 0 not in result.kept["blocks"] and len(pruned.blocks) == 2


def test_finalize_after_a_training_forward_that_cached_graph_tensors():
    torch.manual_seed(0)
    model = CachingWrapper().train()
    inp = example()
    sigma_inp = pp.DenoiserInputs(inp.sample, torch.rand(2) + 0.1, inp.cond)
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=sigma_inp)
    opt = torch.optim.AdamW(gates.param_groups(lr=1e-3))
    loss = model.loss(inp.sample, inp.cond["obs"])  # through inner_model, as upstream's loss
    loss.backward()
    opt.step()
    gated = _denoise(gates.adapter, model, sigma_inp)
    model.loss(inp.sample, inp.cond["obs"])  # a training forward leaves graph tensors behind
    inner = model.inner_model
    cached = (inner.latent_encoder_emb, inner.router.logits, inner.cache["probs"])
    assert all(t.grad_fn is not None for t in cached)  # graph tensors kept as attributes
    pruned, result = pp.finalize(model)
    assert result.depth() == {"inner_model.layers": 2}
    # The policy keeps its own cached tensors (the same objects); the copy has detached ones.
    assert inner.latent_encoder_emb is cached[0] and inner.router.logits is cached[1]
    assert inner.cache["probs"] is cached[2]
    copied = pruned.inner_model
    assert copied.latent_encoder_emb.grad_fn is None
    assert torch.equal(copied.latent_encoder_emb, cached[0].detach())
    assert copied.router.logits.grad_fn is None and copied.cache["probs"].grad_fn is None
    assert pruned.training  # the copy keeps the policy's mode
    torch.testing.assert_close(
        _denoise(GenericAdapter(), pruned, sigma_inp), gated, rtol=0, atol=1e-6
    )


def test_a_failing_cut_leaves_the_gates_attached():
    class BrokenCut(GenericAdapter):
        name = "test-broken-cut"

        def remove_blocks(self, policy, group, keep):
            raise RuntimeError("cut failed")

    model = InlineDiT().train()
    inp = example()
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), BrokenCut(), example_inputs=inp)
    before = _state(model)
    gated = _denoise(gates.adapter, model, inp)
    with pytest.raises(RuntimeError, match="cut failed"):
        pp.finalize(model)
    assert model.prune_gates is gates
    _same_state(_state(model), before)
    torch.testing.assert_close(_denoise(gates.adapter, model, inp), gated, rtol=0, atol=0)
    # The same gates finalize with a working adapter afterwards.
    pruned, _ = pp.finalize(model, adapter=GenericAdapter())
    assert len(pruned.trunk) == 2


def test_finalize_uses_the_gates_adapter_instance_even_unregistered():
    class Unregistered(GenericAdapter):
        name = "test-never-registered"

    model = InlineDiT()
    adapter = Unregistered()
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), adapter, example_inputs=example())
    assert gates.adapter is adapter
    pruned, result = pp.finalize(model)
    assert result.adapter == "test-never-registered" and len(pruned.trunk) == 2
    fresh = InlineDiT()
    with pytest.raises(InvalidValue, match="adapter"):  # a name nobody can look up
        pp.apply_prune(fresh, result, GenericAdapter())
    pp.apply_prune(fresh, result, adapter)  # the instance itself works
    assert len(fresh.trunk) == 2


def test_without_example_inputs_the_check_warns_and_is_skipped():
    model = InlineDiT()
    pp.insert_gates(model, pp.PruneConfig(scheme="1:2"))
    with pytest.warns(UserWarning, match="not checked.*example_inputs"):
        pp.finalize(model)
    model = InlineDiT()
    pp.insert_gates(model, pp.PruneConfig(scheme="1:2"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pp.finalize(model, example_inputs=example())


def test_bundled_adapter_checks_with_its_own_example_inputs():
    model = tiny_dpt(4)
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pruned, result = pp.finalize(model, gates)
    assert result.adapter == "dpt" and len(pruned.decoder.layers) == 2
    assert len(pp.apply_prune(tiny_dpt(4), result).decoder.layers) == 2  # by name, as on load


class PairsAdapter(GenericAdapter):
    """Even blocks cross-attend, odd blocks self-attend: prune them in pairs."""

    name = "test-pairs"

    def pruning_unit(self, policy, group):
        return 2


def test_index_tied_blocks_are_caught_without_a_unit_and_pruned_right_with_one():
    torch.manual_seed(0)
    model = ParityDiT(depth=8, context_dim=16)  # both kinds of block have the same shapes
    inp = example()
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=inp)
    _drop_block_0(gates)  # keep block 1: a self-attention block would cross-attend after the cut
    with pytest.raises(CutMismatch) as err:
        pp.finalize(model)
    assert err.value.readers == [] and "pruning_unit" in str(err.value)
    pp.remove_gates(model)

    adapter = PairsAdapter()
    (group,) = adapter.block_groups(model)
    assert len(group) == 4 and group.unit == 2
    assert group.blocks[1].paths == ("blocks.2", "blocks.3")
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), adapter, example_inputs=inp)
    _drop_block_0(gates)  # now unit 0 (blocks 0 and 1) is dropped together
    gated = _denoise(adapter, model, inp)
    with gates.forced("all"):
        full = _denoise(adapter, model, inp)
    assert not torch.equal(gated, full)
    pruned, result = pp.finalize(model)
    assert result.kept["blocks"][0] == 1 and result.original_depth == {"blocks": 4}
    survivors = [m for u in result.kept["blocks"] for m in (2 * u, 2 * u + 1)]
    assert len(pruned.blocks) == 4
    for cut, i in zip(pruned.blocks, survivors):  # the pairs survive whole, in order
        assert torch.equal(cut.attn.to_k.weight, model.blocks[i].attn.to_k.weight)
    torch.testing.assert_close(_denoise(adapter, pruned, inp), gated, rtol=0, atol=1e-6)


def test_units_with_other_context_width_need_the_unit_and_score_both_members():
    model = ParityDiT(depth=4, context_dim=8)  # cross-attention blocks have other k/v shapes
    with pytest.raises(InvalidValue, match="pruning_unit") as err:
        GenericAdapter().block_groups(model)
    assert "'attn.to_k.weight' shaped blocks.0 [16, 8], blocks.1 [16, 16]" in str(err.value)
    same_shapes = ParityDiT(depth=4, context_dim=16)
    single = pp.score_blocks(same_shapes, GenericAdapter())
    pairs = pp.score_blocks(same_shapes, PairsAdapter())
    assert sorted(pairs) == ["blocks.0", "blocks.2"]
    assert pairs["blocks.2"] == pytest.approx(single["blocks.2"] + single["blocks.3"])
    (group,) = PairsAdapter().block_groups(model)
    assert [b.paths for b in group.blocks] == [("blocks.0", "blocks.1"), ("blocks.2", "blocks.3")]


def test_unit_that_does_not_divide_the_group_is_a_clear_error():
    class Triples(GenericAdapter):
        name = "test-triples"

        def pruning_unit(self, policy, group):
            return 3

    with pytest.raises(InvalidValue, match="a divisor of its 4 blocks"):
        Triples().block_groups(ParityDiT(depth=4))


def test_finalize_rejects_bad_arguments():
    model = InlineDiT()
    pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=example())
    with pytest.raises(TypeError, match="check"):
        pp.finalize(model, check="yes")
    with pytest.raises(TypeError, match="example_inputs"):
        pp.finalize(model, example_inputs=(1, 2))
    with pytest.raises(TypeError, match="adapter"):
        pp.finalize(model, adapter="generic")
    assert isinstance(model.prune_gates, pp.GateSet)
    assert isinstance(Adapter().pruning_unit(model, None), int)


class TiedTowersAdapter(GenericAdapter):
    """Layer i of the VLM and of the expert is one unit (members in two containers)."""

    name = "test-tied-towers"

    def block_groups(self, policy):
        n = len(policy.vlm.layers)
        blocks = tuple(
            Block(f"vlm.layers.{i}", i, (f"vlm.layers.{i}", f"expert.layers.{i}"))
            for i in range(n)
        )
        return [BlockGroup("layers", "vlm.layers", blocks)]


def test_units_across_two_containers_prune_both_towers_alike():
    torch.manual_seed(0)
    inp = example()
    untied = TwoTowers()
    gates = pp.insert_gates(untied, pp.PruneConfig(scheme="1:2", groups=["expert.layers"]),
                            example_inputs=inp)
    _drop_block_0(gates)  # expert layer 0 cut alone: the towers fall out of step
    with pytest.raises(CutMismatch):
        pp.finalize(untied)

    model = TwoTowers()
    adapter = TiedTowersAdapter()
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), adapter, example_inputs=inp)
    _drop_block_0(gates)
    gated = _denoise(adapter, model, inp)
    pruned, result = pp.finalize(model)
    kept = result.kept["layers"]
    assert kept[0] == 1 and len(pruned.vlm.layers) == len(pruned.expert.layers) == 2
    for i, k in enumerate(kept):
        assert torch.equal(pruned.expert.layers[i].ff[0].weight, model.expert.layers[k].ff[0].weight)
        assert torch.equal(
            pruned.vlm.layers[i].linear1.weight, model.vlm.layers[k].linear1.weight
        )
    torch.testing.assert_close(_denoise(adapter, pruned, inp), gated, rtol=0, atol=1e-6)


def test_a_graph_tensor_hidden_too_deep_is_a_clear_error_and_the_policy_is_kept():
    model = InlineDiT()
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=example())
    nested = model.inp(torch.ones(1, 3))  # a graph tensor ...
    for _ in range(10):  # ... ten lists deep
        nested = [nested]
    model.trunk[0].deep_cache = nested
    with pytest.raises(RuntimeError, match="no_grad"):
        pp.finalize(model)
    assert model.prune_gates is gates and model.trunk[0].deep_cache is nested


class CountedLoop(InlineDiT):
    """A forward that walks ``range(self.depth)``, a count stored at construction."""

    def __init__(self) -> None:
        super().__init__(depth=4)
        self.depth = 4

    def forward(self, sample, t, obs):
        c = self.cond(torch.cat([obs, t.float()[:, None] / 100], dim=-1))
        x = self.inp(sample)
        for i in range(self.depth):
            x = self.trunk[i](x, c)
        return self.out(x)


def test_a_cut_model_whose_forward_fails_is_refused_naming_the_error():
    model = CountedLoop()
    inp = example()
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=inp)
    with pytest.raises(CutMismatch, match="forward fails.*IndexError.*on_depth_changed") as err:
        pp.finalize(model)
    assert isinstance(err.value.failure, IndexError) and err.value.max_diff == float("inf")
    assert model.prune_gates is gates and len(model.trunk) == 4
