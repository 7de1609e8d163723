"""The generic path on models we did not write: structural discovery, gates that learn, a
self-checked finalize and the saved-result cut, with no adapter code (only example inputs)."""

from __future__ import annotations

import copy

import pytest
import torch
from policy_stand_ins import (
    AltBlock,
    CachingWrapper,
    HeadBlock,
    InlineDiT,
    MixedWidths,
    PartialListPolicy,
    SequentialEncoderPolicy,
    TransformerEncoderPolicy,
    TrunkLayer,
    example,
)
from torch import nn

import policyprune as pp
from policyprune.adapter import Adapter, Block, BlockGroup
from policyprune.errors import InvalidValue
from policyprune.generic import GenericAdapter, find_block_runs, is_attention_block
from policyprune.prune.surgery import CutMismatch, count_parameters


def _denoise(adapter, model, inp):
    with torch.no_grad():
        return adapter.denoise(model.eval(), inp.sample, inp.t, inp.cond)


@pytest.mark.parametrize(
    "cls, group",
    [
        (InlineDiT, "trunk"),  # fused qkv + scaled_dot_product_attention, no "attn" in names
        (SequentialEncoderPolicy, "stack"),
        (TransformerEncoderPolicy, "encoder.layers"),
        (PartialListPolicy, "stack[1:5]"),  # the blocks share their list with other layers
    ],
)
def test_generic_policy_prunes_end_to_end_without_adapter_code(cls, group):
    torch.manual_seed(0)
    model = cls()
    fresh = copy.deepcopy(model)
    full_params = count_parameters(model)
    inp = example()
    adapter = pp.get_adapter(model)
    assert type(adapter) is GenericAdapter
    assert [(g.name, len(g)) for g in adapter.block_groups(model)] == [(group, 4)]

    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=inp)
    assert type(gates.adapter) is GenericAdapter  # the instance travels with the gates
    opt = torch.optim.AdamW(gates.param_groups(lr=1e-2))
    before = [lg.detach().clone() for lg in gates.logits]
    model.train()
    for step in range(3):
        gates.step(step / 2)
        loss = adapter.denoise(model, inp.sample, inp.t, inp.cond).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert any(not torch.equal(a, b) for a, b in zip(before, gates.logits)), "gates did not learn"

    gated = _denoise(adapter, model, inp)
    pruned, result = pp.finalize(model)  # self-checked against the gated model
    assert result.adapter == "generic" and result.depth() == {group: 2}
    assert not hasattr(model, "prune_gates")
    torch.testing.assert_close(_denoise(adapter, pruned, inp), gated, rtol=0, atol=1e-6)
    # Exactly the two dropped blocks' parameters are gone (no other child of the list).
    dropped = [i for i in range(4) if i not in result.kept[group]]
    blocks = {b.index: b.path for b in adapter.block_groups(model)[0].blocks}
    lost = sum(count_parameters(model.get_submodule(blocks[i])) for i in dropped)
    assert count_parameters(pruned) == full_params - lost

    # The saved result cuts a fresh model of the same architecture ("generic" has no lookup
    # name: it is found by structure again).
    fresh.load_state_dict(model.state_dict())
    pp.apply_prune(fresh, result)
    torch.testing.assert_close(_denoise(adapter, fresh, inp), gated, rtol=0, atol=1e-6)


def test_transformer_encoder_num_layers_follows_the_cut():
    model = TransformerEncoderPolicy(depth=4)
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=example())
    pruned, _ = pp.finalize(model, gates)
    assert len(pruned.encoder.layers) == pruned.encoder.num_layers == 2
    assert model.encoder.num_layers == 4


def test_attention_is_detected_by_structure_not_names():
    assert is_attention_block(TrunkLayer(16))  # fused qkv Linear(D, 3D) + SDPA
    assert is_attention_block(AltBlock(16, 8))  # to_q / to_k / to_v siblings, cross widths
    assert is_attention_block(HeadBlock(16))  # nn.MultiheadAttention

    class Mlp(nn.Module):  # a residual MLP is not an attention block
        def __init__(self):
            super().__init__()
            self.fc1, self.fc2 = nn.Linear(16, 64), nn.Linear(64, 16)

    class ScaledDot(nn.Module):  # inline attention whose projections give no hint
        def __init__(self):
            super().__init__()
            self.a, self.b = nn.Linear(16, 16), nn.Linear(16, 16)

        def forward(self, x):
            return torch.nn.functional.scaled_dot_product_attention(self.a(x), self.b(x), x)

    assert not is_attention_block(Mlp())
    assert is_attention_block(ScaledDot())
    model = nn.Module()
    model.mlps = nn.ModuleList([Mlp(), Mlp()])
    model.trunk = nn.ModuleList([TrunkLayer(16), TrunkLayer(16), TrunkLayer(16)])
    assert [(r.name, r.start, r.stop) for r in find_block_runs(model)] == [("trunk", 0, 3)]


def test_graph_tensor_caching_wrapper_is_found_inside_inner_model():
    model = CachingWrapper()
    (group,) = pp.get_adapter(model).block_groups(model)
    assert group.name == "inner_model.layers" and len(group) == 4


def test_mixed_widths_are_refused_naming_blocks_and_shapes():
    model = MixedWidths()
    with pytest.raises(InvalidValue) as err:
        pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=example())
    msg = str(err.value)
    assert "block group 'blocks': expected blocks of one width" in msg
    assert (
        "parameter 'attn.in_proj_weight' shaped blocks.0 [48, 16], blocks.1 [48, 16], "
        "blocks.2 [96, 32], blocks.3 [96, 32]" in msg
    )
    assert not hasattr(model, "prune_gates")


def test_remove_blocks_of_a_group_covering_part_of_a_list():
    model = nn.Module()
    model.layers = nn.ModuleList(nn.Linear(2, 2) for _ in range(6))
    original = list(model.layers)
    group = BlockGroup("mid", "layers", tuple(Block(f"layers.{i + 2}", i) for i in range(4)))
    Adapter().remove_blocks(model, group, [1, 3])
    assert list(model.layers) == [original[0], original[1], original[3], original[5]]
    assert [k for k, _ in model.layers.named_children()] == ["0", "1", "2", "3"]


def test_two_groups_in_one_list_are_cut_without_shifting_each_other():
    class TwoRuns(Adapter):
        name = "test-two-runs"

        def block_groups(self, policy):
            return [
                BlockGroup("a", "layers", tuple(Block(f"layers.{i}", i) for i in range(2))),
                BlockGroup("b", "layers", tuple(Block(f"layers.{i + 3}", i) for i in range(3))),
            ]

    model = nn.Module()
    model.layers = nn.ModuleList(nn.Linear(2, 2) for _ in range(6))
    original = list(model.layers)
    result = pp.PruneResult(
        adapter="test-two-runs", scheme="1:2", kept={"a": [1], "b": [0, 2]},
        original_depth={"a": 2, "b": 3},
    )
    pp.apply_prune(model, result, TwoRuns())
    assert list(model.layers) == [original[1], original[2], original[3], original[5]]


def _tiny_dit():
    import diffusers  # the dev extra installs it
    torch.manual_seed(0)
    return diffusers.DiTTransformer2DModel(
        num_attention_heads=2, attention_head_dim=8, in_channels=4, out_channels=4,
        num_layers=4, sample_size=8, patch_size=2, num_embeds_ada_norm=10, norm_num_groups=1,
    ).eval()


@pytest.mark.slow  # importing diffusers takes seconds
def test_diffusers_dit_head_reads_block_0_refused_or_kept_never_silently_wrong():
    model = _tiny_dit()
    adapter = pp.get_adapter(model)
    assert type(adapter) is GenericAdapter
    assert [(g.name, len(g)) for g in adapter.block_groups(model)] == [("transformer_blocks", 4)]
    g = torch.Generator().manual_seed(0)
    inp = pp.DenoiserInputs(
        torch.randn(2, 4, 8, 8, generator=g), torch.tensor([3, 50]),
        {"class_labels": torch.tensor([1, 2])},
    )
    gates = pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=inp)
    with torch.no_grad():  # the first run keeps block 1, so block 0 is cut
        gates.logits[0].copy_(torch.tensor([0.0, 1.0]))
    with pytest.raises(CutMismatch) as err:
        pp.finalize(model)
    assert "transformer_blocks.0" in str(err.value)
    assert [r.accessed for r in err.value.readers] == ["transformer_blocks.0.norm1.emb"]
    assert model.prune_gates is gates
    with torch.no_grad():  # keep block 0: the cut model is the gated one
        gates.logits[0].copy_(torch.tensor([1.0, 0.0]))
    gated = _denoise(adapter, model, inp)
    pruned, result = pp.finalize(model)
    assert 0 in result.kept["transformer_blocks"]
    torch.testing.assert_close(_denoise(adapter, pruned, inp), gated, rtol=0, atol=1e-6)


def test_generic_pruned_model_saves_loads_and_samples_at_nfe_4(tmp_path):
    from policyprune.inputs import with_example_inputs
    from policyprune.sampling import DDIMSampler
    from policyprune.sampling.schedules import DiscreteSchedule

    torch.manual_seed(0)
    model, inp = InlineDiT(), example()
    architecture = copy.deepcopy(model)
    pp.insert_gates(model, pp.PruneConfig(scheme="1:2"), example_inputs=inp)
    pruned, result = pp.finalize(model)
    out = pp.save_pruned(pruned, result, tmp_path / "pruned")
    loaded, again = pp.load_pruned(architecture, out)  # "generic": found by structure again
    assert again == result and len(loaded.trunk) == 2
    adapter = with_example_inputs(GenericAdapter(), inp)
    schedule = DiscreteSchedule.make(100)
    noise = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a = DDIMSampler(loaded.eval(), adapter, schedule, nfe=4)(noise, inp.cond)
        b = DDIMSampler(pruned.eval(), adapter, schedule, nfe=4)(noise, inp.cond)
    assert a.shape == (2, 6, 3) and torch.isfinite(a).all()
    torch.testing.assert_close(a, b, rtol=0, atol=0)
