"""MoDE adapter: discovery, expert-weighted scores, identity semantics, gate invariants.

The contract MoDE shares with MDT-V (keep-all, finalize, removal, bad schemes, presets,
distillation) is tested once for both in ``test_edm_family_adapters.py``.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch import nn

import policyprune as pp
from conftest import randomize_gate_logits, upstream_case
from conftest import tiny_mode as tiny
from policyprune.adapters.mode import MoDEAdapter
from policyprune.adapters.mode.adapter import routing_sigmas
from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT
from policyprune.prune.scheme import plan_scheme
from policyprune.prune.scoring import svd_residual

ROUTING_HELPERS = ("router_probs", "expert_routing", "expert_selection_frequency")


def inputs(m, batch=3, seed=0):
    return MoDEAdapter().example_inputs(m, batch, torch.Generator().manual_seed(seed))


def call(m, inp):
    adapter = MoDEAdapter()
    return adapter.denoise_prepared(m, inp.sample, inp.t, adapter.prepare_condition(m, inp.cond))


def upstream_like(m: GCDenoiser) -> nn.Module:
    """A deep copy whose wrapper and inner classes are not ours; the inner one lacks our
    routing helpers (upstream has none of them)."""

    def foreign(cls, module, drop=()):
        body = {
            k: v
            for k, v in cls.__dict__.items()
            if not (k.startswith("__") and k.endswith("__")) and k not in drop
        }
        body["forward"] = cls.forward
        return type(cls.__name__, (nn.Module,), {**body, "__module__": module})

    up = copy.deepcopy(m)
    up.__class__ = foreign(GCDenoiser, "mode.models.edm_diffusion.score_wrappers")
    up.inner_model.__class__ = foreign(MoDeDiT, "mode.models.networks.modedit", ROUTING_HELPERS)
    return up


def reference_frequency(m: GCDenoiser) -> torch.Tensor:
    """(L, E) via the model's own helper on an independently built grid."""
    sigmas = torch.exp(torch.linspace(math.log(0.001), math.log(80.0), 100, dtype=torch.float64))
    return m.inner_model.expert_selection_frequency(sigmas.float())


# ---- discovery ------------------------------------------------------------------------------
def test_discovery_group_paths_and_matrices():
    m = tiny()
    adapter = pp.get_adapter(m)
    assert isinstance(adapter, MoDEAdapter) and adapter.time_kind == "sigma"
    (g,) = adapter.block_groups(m)
    assert (g.name, g.container) == ("blocks", "inner_model.blocks")
    assert [b.path for b in g.blocks] == [f"inner_model.blocks.{i}" for i in range(4)]
    mats = adapter.score_matrices(m, g.blocks[2])
    want = {f"attn.{p}": (32, 32) for p in ("query", "key", "value")}
    for e in range(4):
        want[f"experts.expert_{e}.up_proj.value"] = (128, 32)
        want[f"experts.expert_{e}.up_proj.gate"] = (128, 32)
        want[f"experts.expert_{e}.down_proj"] = (32, 128)
    assert {k: tuple(v.shape) for k, v in mats.items()} == want
    expert = m.inner_model.blocks[2].experts["expert_3"]
    up = expert.mlp[0].project.weight
    assert mats["experts.expert_3.up_proj.value"].data_ptr() == up[:128].data_ptr()  # a view
    assert torch.equal(mats["experts.expert_3.up_proj.gate"], up[128:])
    assert mats["experts.expert_3.down_proj"] is expert.mlp[2].weight
    assert mats["attn.key"] is m.inner_model.blocks[2].attn.key.weight
    assert adapter.action_shape(m) == (5, 3)
    inp = inputs(m, batch=2)
    assert inp.sample.shape == (2, 5, 3) and inp.t.shape == (2,)
    assert inp.cond["state_images"].shape == (2, 2, 16) and inp.cond["goal"].shape == (2, 1, 8)
    assert sorted(inp.cond) == ["goal", "state_images"]


def test_discovery_at_paper_config_on_the_meta_device():
    case = upstream_case("mode", "calvin_paper")
    with torch.device("meta"):
        m = GCDenoiser(MoDeDiT(**case["kwargs"]), **case["wrapper"]["kwargs"])
    adapter = pp.get_adapter(m)
    assert adapter.name == "mode"
    (g,) = adapter.block_groups(m)
    assert len(g) == 12 and g.blocks[-1].path == "inner_model.blocks.11"
    mats = adapter.score_matrices(m, g.blocks[11])
    assert len(mats) == 3 + 4 * 3 and all(w.is_meta for w in mats.values())
    assert {tuple(mats[f"attn.{p}"].shape) for p in ("query", "key", "value")} == {(1024, 1024)}
    assert tuple(mats["experts.expert_0.up_proj.value"].shape) == (4096, 1024)
    assert tuple(mats["experts.expert_0.up_proj.gate"].shape) == (4096, 1024)
    assert tuple(mats["experts.expert_3.down_proj"].shape) == (1024, 4096)
    assert adapter.top_k(m) == 2 and adapter.action_shape(m) == (10, 7)
    inp = adapter.example_inputs(m, batch=2)
    assert inp.sample.shape == (2, 10, 7) and inp.sample.is_meta
    assert inp.cond["state_images"].shape == (2, 2, 2048) and inp.cond["goal"].shape == (2, 1, 512)
    runs = plan_scheme("D6/2-4", [g])
    assert [(r.start, r.n, r.m) for r in runs] == [(0, 2, 4), (4, 2, 4), (8, 2, 4)]


def test_upstream_like_instance_matches_and_scores_the_same():
    ours = tiny().eval()
    up = upstream_like(ours).eval()
    assert not isinstance(up.inner_model, MoDeDiT)
    assert not hasattr(up.inner_model, "expert_selection_frequency")
    adapter = pp.get_adapter(up)
    assert adapter.name == "mode"
    torch.testing.assert_close(
        adapter.selection_frequency(up), reference_frequency(ours), rtol=0, atol=0
    )
    assert pp.score_blocks(up) == pp.score_blocks(ours)
    inp = inputs(ours)
    torch.testing.assert_close(call(up, inp), call(ours, inp), rtol=0, atol=0)
    assert (
        MoDEAdapter().match(nn.Linear(2, 2))
        == "no `inner_model` module (the EDM GCDenoiser wrapper)"
    )
    with pytest.raises(ValueError, match=r"mode: no `inner_model` module"):
        pp.get_adapter(up.inner_model, fallback=False)  # the bare inner network


def test_other_families_are_refused():
    from policyprune.adapters.mdtv.model import GCDenoiser as MDTVDenoiser
    from policyprune.adapters.mdtv.model import MDTVTransformer

    mdtv = MDTVDenoiser(
        MDTVTransformer(
            obs_dim=8,
            goal_dim=4,
            device="cpu",
            n_obs_token=1,
            goal_conditioned=True,
            action_dim=2,
            proprio_dim=2,
            embed_dim=16,
            embed_pdrob=0.0,
            attn_pdrop=0.0,
            resid_pdrop=0.0,
            mlp_pdrop=0.0,
            n_dec_layers=1,
            n_enc_layers=1,
            n_heads=2,
            goal_seq_len=1,
            obs_seq_len=1,
            action_seq_len=4,
            use_ada_conditioning=True,
        )
    )
    assert "inner_model.blocks" in MoDEAdapter().match(mdtv)
    assert pp.get_adapter(mdtv).name == "mdtv" and pp.get_adapter(tiny()).name == "mode"
    broken = tiny()
    del broken.inner_model.blocks[0].router
    assert "router" in MoDEAdapter().match(broken)


# ---- scores ---------------------------------------------------------------------------------
def test_svd_score_equals_the_hand_computed_expert_weighted_sum():
    m = tiny()
    freq = reference_frequency(m)  # (L, E), rows sum to top_k
    assert torch.allclose(freq.sum(1), torch.full((4,), 2.0))
    assert len({round(float(v), 6) for v in freq.flatten()}) > 2  # non-trivial weights
    scores = pp.score_blocks(m, "mode")
    for i, block in enumerate(m.inner_model.blocks):
        want = sum(svd_residual(getattr(block.attn, p).weight) for p in ("query", "key", "value"))
        for e in range(4):
            expert = block.experts[f"expert_{e}"]
            up = expert.mlp[0].project.weight
            part = (
                svd_residual(up[:128]) + svd_residual(up[128:]) + svd_residual(expert.mlp[2].weight)
            )
            want += float(freq[i, e]) / 2 * part
        assert scores[f"inner_model.blocks.{i}"] == pytest.approx(want, rel=1e-9)


def test_matrix_weights_follow_the_router_over_the_sigma_grid():
    m = tiny()
    adapter = MoDEAdapter()
    block = adapter.block_groups(m)[0].blocks[1]
    names = list(adapter.score_matrices(m, block))
    w = adapter.matrix_weights(m, block, names)
    assert [w[f"attn.{p}"] for p in ("query", "key", "value")] == [1.0, 1.0, 1.0]
    downs = [w[f"experts.expert_{e}.down_proj"] for e in range(4)]
    assert sum(downs) == pytest.approx(1.0)
    assert downs == pytest.approx((reference_frequency(m)[1] / 2).tolist())
    for e in range(4):
        assert (
            w[f"experts.expert_{e}.up_proj.value"]
            == w[f"experts.expert_{e}.up_proj.gate"]
            == downs[e]
        )
    grid = routing_sigmas()
    assert grid.shape == (100,) and float(grid[0]) == pytest.approx(0.001)
    assert float(grid[-1]) == pytest.approx(80.0)
    # An expert the router never picks contributes nothing: force expert 0 out everywhere.
    with torch.no_grad():
        m.inner_model.blocks[1].router.router.mlp[3].bias[0] = -1e4
    w = adapter.matrix_weights(m, block, names)
    assert w["experts.expert_0.down_proj"] == 0.0


# ---- identity semantics ---------------------------------------------------------------------
class NormOnly(nn.Module):
    """A block replaced by only its stream normalisation ln_2 (what the identity is *not*)."""

    def __init__(self, block):
        super().__init__()
        self.ln_2 = block.ln_2

    def forward(self, x, c):
        return self.ln_2(x)


def test_a_dropped_block_returns_the_stream_unchanged_not_normalised():
    m = tiny(2).eval()
    with torch.no_grad():  # make ln_2 differ from a pure rescaling the next norm would undo
        for blk in m.inner_model.blocks:
            blk.ln_2.g.add_(
                0.3 * torch.randn(blk.ln_2.g.shape, generator=torch.Generator().manual_seed(2))
            )
    inp = inputs(m)
    adapter = MoDEAdapter()
    removed = copy.deepcopy(m)
    adapter.remove_blocks(removed, adapter.block_groups(removed)[0], [1])
    norm_only = copy.deepcopy(m)
    norm_only.inner_model.blocks[0] = NormOnly(norm_only.inner_model.blocks[0])
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="1:2"))
    with gates.forced([[0, 1]]):
        gated = call(m, inp)
    torch.testing.assert_close(gated, call(removed, inp), rtol=0, atol=0)
    assert not torch.allclose(gated, call(norm_only, inp), atol=1e-4)


# ---- gate invariants ------------------------------------------------------------------------
@pytest.mark.parametrize("scheme", ["1:2", "2:4", "1:4", [(1, 3), (1, 1)]])
def test_routing_helpers_follow_the_finalized_block_list(scheme):
    m = tiny().eval()
    randomize_gate_logits(pp.insert_gates(m, pp.PruneConfig(scheme=scheme)))
    pruned, result = pp.finalize(m)
    assert len(pruned.inner_model.blocks) == len(result.kept["blocks"]) < 4
    inp = inputs(pruned)
    assert pruned.inner_model.router_probs(inp.t).shape[0] == len(result.kept["blocks"])


def test_prepare_condition_is_the_identity():
    m = tiny()
    cond = inputs(m).cond
    assert MoDEAdapter().prepare_condition(m, cond) is cond


# ---- bad input ------------------------------------------------------------------------------
def test_bad_input_names_the_field():
    m = tiny().eval()
    adapter, inp = MoDEAdapter(), inputs(m)
    with pytest.raises(ValueError, match=r"cond\['state_images'\]: missing .* got keys \['goal'\]"):
        adapter.denoise(m, inp.sample, inp.t, {"goal": inp.cond["goal"]})
    with pytest.raises(ValueError, match=r"cond\['goal'\]: missing"):
        adapter.denoise(m, inp.sample, inp.t, {"state_images": inp.cond["state_images"]})
    with pytest.raises(TypeError, match=r"cond\['goal'\]: expected a tensor"):
        adapter.denoise(m, inp.sample, inp.t, {**inp.cond, "goal": [1.0]})
    with pytest.raises(TypeError, match="cond: expected a dict"):
        adapter.denoise(m, inp.sample, inp.t, None)
    bad = inp.t.clone()
    bad[0] = 0.0
    with pytest.raises(ValueError, match=r"sigma: expected every noise level > 0"):
        adapter.denoise(m, inp.sample, bad, inp.cond)
    with pytest.raises(ValueError, match=r"state\['state_images'\]: expected shape \(3, \*, 16\)"):
        adapter.denoise(m, inp.sample, inp.t, {**inp.cond, "state_images": torch.randn(3, 2, 5)})
