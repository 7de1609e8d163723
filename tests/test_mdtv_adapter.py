"""MDT-V adapter: discovery, structural match, gate invariants, hoisted encoder, bad input.

The contract MDT-V shares with MoDE (keep-all, finalize, removal, bad schemes, presets,
distillation) is tested once for both in ``test_edm_family_adapters.py``.
"""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

import policyprune as pp
from conftest import randomize_gate_logits, upstream_case
from conftest import tiny_mdtv as tiny
from policyprune.adapters.mdtv import MDTVAdapter
from policyprune.adapters.mdtv.model import GCDenoiser, MDTVTransformer
from policyprune.prune.scheme import plan_scheme
from policyprune.prune.scoring import svd_residual

E3D3 = {"encoder": "3:4", "decoder": "3:4"}


def inputs(m, batch=3, seed=0):
    return MDTVAdapter().example_inputs(m, batch, torch.Generator().manual_seed(seed))


def call(m, inp, prepared=False):
    adapter = MDTVAdapter()
    if prepared:
        return adapter.denoise_prepared(
            m, inp.sample, inp.t, adapter.prepare_condition(m, inp.cond)
        )
    return adapter.denoise(m, inp.sample, inp.t, inp.cond)


def upstream_like(m: GCDenoiser) -> nn.Module:
    """A deep copy whose wrapper class is not ours and, like upstream's, has no encode /
    denoise_encoded; its encoder list is an nn.Sequential, as upstream's."""
    keep = ("forward", "get_scalings", "_broadcast_scalings")
    cls = type(
        "GCDenoiser",
        (nn.Module,),
        {
            **{k: GCDenoiser.__dict__[k] for k in keep},
            "__module__": "mdt.models.edm_diffusion.score_wrappers",
        },
    )
    up = copy.deepcopy(m)
    up.__class__ = cls
    up.inner_model.encoder.blocks = nn.Sequential(*up.inner_model.encoder.blocks)
    return up


# ---- discovery ------------------------------------------------------------------------------
def test_discovery_groups_paths_and_matrices():
    m = tiny()
    adapter = pp.get_adapter(m)
    assert isinstance(adapter, MDTVAdapter) and adapter.time_kind == "sigma"
    enc, dec = adapter.block_groups(m)
    assert (enc.name, enc.container) == ("encoder", "inner_model.encoder.blocks")
    assert (dec.name, dec.container) == ("decoder", "inner_model.decoder.blocks")
    assert [b.path for b in enc.blocks] == [f"inner_model.encoder.blocks.{i}" for i in range(2)]
    assert [b.path for b in dec.blocks] == [f"inner_model.decoder.blocks.{i}" for i in range(2)]
    attn = {f"attn.{p}": (32, 32) for p in ("query", "key", "value")}
    mlp = {"mlp.c_fc": (128, 32), "mlp.c_proj": (32, 128)}
    cross = {f"cross_att.{p}": (32, 32) for p in ("query", "key", "value")}
    enc_mats = adapter.score_matrices(m, enc.blocks[1])
    dec_mats = adapter.score_matrices(m, dec.blocks[0])
    assert {k: tuple(v.shape) for k, v in enc_mats.items()} == {**attn, **mlp}
    assert {k: tuple(v.shape) for k, v in dec_mats.items()} == {**attn, **cross, **mlp}
    # The matrices are the module's weights, not copies; AdaLN is not among them.
    block = m.inner_model.decoder.blocks[0]
    assert dec_mats["cross_att.key"] is block.cross_att.key.weight
    assert dec_mats["mlp.c_proj"] is block.mlp.c_proj.weight
    assert not any("adaLN" in k for k in dec_mats)
    assert adapter.action_shape(m) == (10, 7)


def test_discovery_at_paper_config():
    case = upstream_case("mdtv", "calvin_paper")
    torch.manual_seed(0)
    m = GCDenoiser(MDTVTransformer(**case["kwargs"]), **case["wrapper"]["kwargs"]).eval()
    adapter = pp.get_adapter(m)
    assert adapter.name == "mdtv"
    groups = adapter.block_groups(m)
    assert [(g.name, len(g)) for g in groups] == [("encoder", 4), ("decoder", 4)]
    mats = adapter.score_matrices(m, groups[1].blocks[3])
    assert {k: tuple(v.shape) for k, v in mats.items()} == {
        **{
            f"{a}.{p}": (384, 384) for a in ("attn", "cross_att") for p in ("query", "key", "value")
        },
        "mlp.c_fc": (1536, 384),
        "mlp.c_proj": (384, 1536),
    }
    assert len(adapter.score_matrices(m, groups[0].blocks[0])) == 5
    # E3-D3, per group or one pattern for both.
    for scheme in (E3D3, "3:4"):
        runs = plan_scheme(scheme, groups)
        assert [(r.group, r.start, r.n, r.m) for r in runs] == [
            ("encoder", 0, 3, 4),
            ("decoder", 0, 3, 4),
        ]
    inp = adapter.example_inputs(m, batch=2, generator=torch.Generator().manual_seed(0))
    assert inp.sample.shape == (2, 10, 7) and inp.t.shape == (2,)
    assert inp.cond["state_images"].shape == (2, 3, 384)
    assert inp.cond["goal"].shape == (2, 1, 512) and inp.cond["modality"] == "lang"
    assert bool(((inp.t >= 0.001) & (inp.t <= 80.0)).all())
    with torch.no_grad():
        assert adapter.denoise(m, inp.sample, inp.t, inp.cond).shape == (2, 10, 7)


def test_example_sigmas_are_log_uniform_in_the_edm_range():
    t = inputs(tiny(), batch=4000).t
    assert t.dtype == torch.float32 and float(t.min()) >= 0.001 and float(t.max()) <= 80.0
    log_t = t.double().log()
    mid = (torch.tensor(0.001).log() + torch.tensor(80.0).log()) / 2
    assert float(log_t.mean()) == pytest.approx(float(mid), abs=0.25)
    assert float((t < 1.0).double().mean()) == pytest.approx(0.61, abs=0.05)  # log-uniform


def test_upstream_like_instance_matches_structurally_and_falls_back_to_plain_forward():
    ours = tiny().eval()
    up = upstream_like(ours).eval()
    assert not isinstance(up, GCDenoiser) and not hasattr(up, "encode")
    adapter = pp.get_adapter(up)
    assert adapter.name == "mdtv"
    assert [g.name for g in adapter.block_groups(up)] == ["encoder", "decoder"]
    inp = inputs(ours)
    prepared = adapter.prepare_condition(up, inp.cond)
    assert "context" not in prepared
    ref = call(ours, inp)
    torch.testing.assert_close(call(up, inp), ref, rtol=0, atol=0)
    torch.testing.assert_close(
        adapter.denoise_prepared(up, inp.sample, inp.t, prepared), ref, rtol=0, atol=0
    )
    # Removal works on the nn.Sequential encoder list and keeps its type.
    adapter.remove_blocks(up, adapter.block_groups(up)[0], [1])
    assert isinstance(up.inner_model.encoder.blocks, nn.Sequential)
    assert len(up.inner_model.encoder.blocks) == 1 and call(up, inp).shape == (3, 10, 7)


def test_bare_inner_network_and_other_families_are_refused():
    with pytest.raises(ValueError, match=r"mdtv: no `inner_model` \(a bare MDTVTransformer"):
        pp.get_adapter(tiny().inner_model, fallback=False)
    assert MDTVAdapter().match(nn.Linear(2, 2)) == (
        "no `inner_model` module (the EDM GCDenoiser wrapper)"
    )
    broken = tiny()
    del broken.inner_model.decoder.blocks[1].cross_att
    assert "cross_att.query" in MDTVAdapter().match(broken)


# ---- scores ---------------------------------------------------------------------------------
def test_svd_score_is_the_sum_over_the_listed_matrices_and_ignores_adaln():
    m = tiny()
    scores = pp.score_blocks(m, "mdtv")
    for name, container in (("encoder", m.inner_model.encoder), ("decoder", m.inner_model.decoder)):
        for i, block in enumerate(container.blocks):
            mats = [
                block.attn.query,
                block.attn.key,
                block.attn.value,
                block.mlp.c_fc,
                block.mlp.c_proj,
            ]
            if name == "decoder":
                mats += [block.cross_att.query, block.cross_att.key, block.cross_att.value]
            want = sum(svd_residual(lin.weight) for lin in mats)
            assert scores[f"inner_model.{name}.blocks.{i}"] == pytest.approx(want, rel=1e-12)
    # AdaLN is a conditioning pathway: changing it does not move the score; the MLP does.
    with torch.no_grad():
        m.inner_model.decoder.blocks[0].adaLN_zero.modulation[1].weight.mul_(10.0)
    assert pp.score_blocks(m, "mdtv") == scores
    with torch.no_grad():
        m.inner_model.decoder.blocks[0].mlp.c_fc.weight.mul_(10.0)
    assert (
        pp.score_blocks(m, "mdtv")["inner_model.decoder.blocks.0"]
        > scores["inner_model.decoder.blocks.0"]
    )


# ---- gate invariants ------------------------------------------------------------------------
def test_dropping_a_block_is_its_identity_on_the_residual_stream():
    m = tiny().eval()
    inp = inputs(m)
    gates = pp.insert_gates(m, pp.PruneConfig(scheme={"encoder": "1:2", "decoder": "1:2"}))
    seen = {}
    handles = [
        blk.register_forward_hook(lambda mod, a, out, i=i: seen.__setitem__(i, (a[0], out)))
        for i, blk in enumerate([m.inner_model.encoder.blocks[0], m.inner_model.decoder.blocks[1]])
    ]
    with gates.forced([[0, 1], [1, 0]]):  # drop encoder block 0 and decoder block 1
        call(m, inp)
    for h in handles:
        h.remove()
    for x, out in seen.values():
        assert torch.equal(x, out)


def test_training_draws_are_redone_per_chunk_on_the_hoisted_path():
    # The hoisted path never calls the wrapper, so the gates must restart a draw at the encoder;
    # reusing the previous chunk's masks would fail the second backward (freed graph).
    m = tiny().train()
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="1:2", scaling=(1.0, 1.0)))
    assert MDTVAdapter().denoiser_module(m) is m.inner_model.encoder
    adapter, inp = MDTVAdapter(), inputs(m, batch=16)
    torch.manual_seed(0)
    draws = []
    for _ in range(4):
        prepared = adapter.prepare_condition(m, inp.cond)
        for k in range(2):  # two steps of one chunk share the chunk's draw
            out = adapter.denoise_prepared(m, inp.sample, inp.t * (k + 1), prepared)
            if k == 0:
                draws.append(torch.cat(gates._current, dim=1).detach().clone())
        out.pow(2).mean().backward()
        assert gates.logits[0].grad is not None
    assert len({tuple(d.flatten().tolist()) for d in draws}) > 1


def test_ddp_like_proxy_gets_the_forward_through_the_wrapper():
    class Proxy:  # what the distiller hands the adapter for a DDP-wrapped student
        def __init__(self, module):
            self.module, self.called = module, False

        def __getattr__(self, name):
            return getattr(self.module, name)

        def __call__(self, *args, **kwargs):
            self.called = True
            return self.module(*args, **kwargs)

    m = tiny().eval()
    adapter, inp = MDTVAdapter(), inputs(m)
    prepared = adapter.prepare_condition(m, inp.cond)
    proxy = Proxy(m)
    out = adapter.denoise_prepared(proxy, inp.sample, inp.t, prepared)
    assert proxy.called
    torch.testing.assert_close(out, call(m, inp), rtol=0, atol=0)


# ---- the hoisted encoder --------------------------------------------------------------------
@pytest.mark.parametrize("gated", [False, True])
def test_encoder_runs_once_per_chunk_and_matches_plain_calls(gated):
    m = tiny().eval()
    adapter = MDTVAdapter()
    if gated:
        randomize_gate_logits(pp.insert_gates(m, pp.PruneConfig(scheme="1:2")))
    calls = []
    handle = m.inner_model.encoder.register_forward_hook(lambda *_: calls.append(1))
    base = inputs(m, batch=2)
    g = torch.Generator().manual_seed(5)
    steps = [
        (torch.randn(2, 10, 7, generator=g), torch.tensor([80.0, 3.0]) / 4**k) for k in range(4)
    ]
    prepared = adapter.prepare_condition(m, base.cond)
    hoisted = [adapter.denoise_prepared(m, x, s, prepared) for x, s in steps]
    assert len(calls) == 1
    plain = [adapter.denoise(m, x, s, base.cond) for x, s in steps]
    assert len(calls) == 1 + len(steps)
    handle.remove()
    for h, p in zip(hoisted, plain):
        torch.testing.assert_close(h, p, rtol=0, atol=0)


def test_encoder_output_does_not_depend_on_sigma_or_action():
    m = tiny().eval()
    outs = []
    handle = m.inner_model.encoder.register_forward_hook(lambda mod, a, out: outs.append(out))
    inp = inputs(m, batch=2)
    for k in range(3):
        sample = torch.randn(2, 10, 7, generator=torch.Generator().manual_seed(k))
        MDTVAdapter().denoise(m, sample, torch.tensor([0.002, 70.0]) * (k + 1), inp.cond)
    handle.remove()
    assert all(torch.equal(o, outs[0]) for o in outs[1:])


def test_modality_routes_the_goal_and_is_optional():
    m = tiny().eval()
    inp = inputs(m)
    lang = call(m, inp)
    vis = MDTVAdapter().denoise(m, inp.sample, inp.t, {**inp.cond, "modality": "vis"})
    none = {k: v for k, v in inp.cond.items() if k != "modality"}
    assert not torch.allclose(lang, vis)
    torch.testing.assert_close(
        MDTVAdapter().denoise(m, inp.sample, inp.t, none), vis, rtol=0, atol=0
    )
    scalar = MDTVAdapter().denoise(m, inp.sample[:1], 0.5, {k: v[:1] for k, v in none.items()})
    assert scalar.shape == (1, 10, 7)


# ---- bad input ------------------------------------------------------------------------------
def test_bad_input_names_the_field():
    m = tiny().eval()
    adapter, inp = MDTVAdapter(), inputs(m)
    no_states = {k: v for k, v in inp.cond.items() if k != "state_images"}
    for fn in (
        lambda c: adapter.denoise(m, inp.sample, inp.t, c),
        lambda c: adapter.prepare_condition(m, c),
    ):
        with pytest.raises(
            ValueError, match=r"cond\['state_images'\]: missing .* got keys \['goal', 'modality'\]"
        ):
            fn(no_states)
        with pytest.raises(TypeError, match=r"cond\['modality'\]: expected a str .* got int"):
            fn({**inp.cond, "modality": 1})
    with pytest.raises(ValueError, match=r"cond\['goal'\]: missing"):
        adapter.denoise(m, inp.sample, inp.t, {"state_images": inp.cond["state_images"]})
    with pytest.raises(TypeError, match="cond: expected a dict"):
        adapter.denoise(m, inp.sample, inp.t, [inp.cond["state_images"]])
    bad_sigma = inp.t.clone()
    bad_sigma[1] = 0.0
    with pytest.raises(ValueError, match=r"sigma: every EDM noise level must be > 0"):
        adapter.denoise(m, inp.sample, bad_sigma, inp.cond)
    with pytest.raises(ValueError, match=r"sigma: every EDM noise level must be > 0"):
        adapter.denoise_prepared(m, inp.sample, -inp.t, adapter.prepare_condition(m, inp.cond))
    with pytest.raises(ValueError, match=r"state\['state_images'\]: expected shape \(\*, 3, 16\)"):
        adapter.denoise(m, inp.sample, inp.t, {**inp.cond, "state_images": torch.randn(3, 2, 16)})
