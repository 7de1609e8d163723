"""Upstream options the adapters used to mis-model (#16 items 8, 9, 10).

* MoDE routing options (``use_shared_expert``, ``cond_router=False``, ``use_goal_in_routing``)
  against a stand-in written from reading upstream's ``modedit.py`` (commit 72cf8a2): expert
  dispatch as upstream does it (a Python loop over experts, ``if mask.any()``, boolean-index
  writes), same ``state_dict`` names as the fixtures. The stand-in is anchored on the golden
  ``mode/small`` numbers with the default options first.
* ``to_reference``: the upstream-style module converts to our ``MoDeDiT`` with the same
  outputs; exporting the upstream-style module fails with a message saying to convert.
* DP-T's encoder-only layout (``time_as_cond=False``): the adapter's horizon.
"""

from __future__ import annotations

import json
import math

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

import policyprune as pp
from policyprune.adapters.mode import MoDEAdapter, to_reference
from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT

try:  # the repository's copy of the golden data (tests/fixtures/upstream)
    from conftest import UPSTREAM
except ImportError:  # older conftest
    from conftest import FIXTURES as UPSTREAM

MODE_SMALL = UPSTREAM / "mode" / "small"


# ---- an upstream-style MoDE (data-dependent dispatch) -------------------------------------------
class UpRMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.scale, self.eps = dim**-0.5, eps
        self.g = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x / (torch.norm(x, dim=-1, keepdim=True) * self.scale).clamp(min=self.eps) * self.g


class UpSwish(nn.Module):
    def __init__(self, d_in: int, d_out: int) -> None:
        super().__init__()
        self.project = nn.Linear(d_in, 2 * d_out)

    def forward(self, x: Tensor) -> Tensor:
        value, gate = self.project(x).tensor_split(2, dim=-1)
        return value * F.silu(gate)


class UpMlp(nn.Module):
    def __init__(self, d: int, p: float) -> None:
        super().__init__()
        self.mlp = nn.Sequential(UpSwish(d, 4 * d), nn.Dropout(p), nn.Linear(4 * d, d, bias=False))

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x)


class UpAttention(nn.Module):
    def __init__(self, d: int, heads: int, p: float) -> None:
        super().__init__()
        self.key, self.query, self.value = (nn.Linear(d, d) for _ in range(3))
        self.c_proj = nn.Linear(d, d, bias=False)
        self.attn_dropout = nn.Dropout(p)
        self.n_head = heads
        self.q_norm = UpRMSNorm(d // heads)
        self.k_norm = UpRMSNorm(d // heads)

    def forward(self, x: Tensor) -> Tensor:
        b, t, d = x.shape

        def heads(y: Tensor) -> Tensor:
            return y.view(b, t, self.n_head, d // self.n_head).transpose(1, 2)

        q, k, v = (
            self.q_norm(heads(self.query(x))),
            self.k_norm(heads(self.key(x))),
            heads(self.value(x)),
        )
        y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        return self.c_proj(y.transpose(1, 2).reshape(b, t, d))


class UpRouterMLP(nn.Module):
    def __init__(self, d: int, n: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(d, 2 * d), nn.GELU(), nn.Dropout(0.0), nn.Linear(2 * d, n)
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.mlp(x)


class UpRouter(nn.Module):
    """Flattened (B*T, E) routing; the condition is repeated over the tokens."""

    def __init__(self, d: int, n: int, k: int, cond_router: bool) -> None:
        super().__init__()
        self.num_experts, self.top_k, self.normalize, self.temperature = n, k, True, 1.0
        self.use_argmax, self.cond_router, self.router_context_cond_only = False, cond_router, True
        self.router = UpRouterMLP(d, n)

    def forward(self, x: Tensor, cond: Tensor | None):
        b, t, d = x.shape
        if self.cond_router:
            logits = self.router(cond.repeat(1, t // cond.shape[1], 1).reshape(-1, d))
        else:
            logits = self.router(x.reshape(-1, d))
        logits = logits - logits.max(dim=-1, keepdim=True).values
        probs = torch.softmax(logits, dim=-1).clamp(1e-9, 1 - 1e-9)
        if self.training:
            top = torch.multinomial(probs, self.top_k)
        else:
            top = probs.topk(self.top_k, dim=-1).indices
        mask = torch.zeros_like(probs).scatter_(1, top, 1).view(b, t, -1)
        weights = torch.zeros_like(probs).scatter_(1, top, probs.gather(1, top)).view(b, t, -1)
        return mask, weights / weights.sum(dim=-1, keepdim=True)


class UpBlock(nn.Module):
    def __init__(self, d, heads, p, n, k, cond_router, shared) -> None:
        super().__init__()
        self.ln_1 = UpRMSNorm(d)
        self.attn = UpAttention(d, heads, p)
        self.ln_2 = UpRMSNorm(d)
        self.cond_router, self.use_shared_expert = cond_router, shared
        n_r, k_r = (n - 1, k - 1) if shared else (n, k)
        self.router = UpRouter(d, n_r, k_r, cond_router)
        self.experts = nn.ModuleDict({f"expert_{i}": UpMlp(d, p) for i in range(n_r)})
        if shared:
            self.shared_mlp = UpMlp(d, p)
        self.top_k = None  # upstream keeps this attribute unset

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        x = x + self.attn(self.ln_1(x) + c)
        x = self.ln_2(x)
        mask, weights = self.router(x, c if self.cond_router else None)
        out = torch.zeros_like(x)
        for i in range(len(self.experts)):
            picked = mask[:, :, i].bool()
            if picked.any():  # data-dependent: what torch.export cannot trace
                w = weights[:, :, i][picked].unsqueeze(-1)
                out[picked] += w * self.experts[f"expert_{i}"](x[picked])
        if self.use_shared_expert:
            out = out + self.shared_mlp(x)
        return x + out


class UpMoDeDiT(nn.Module):
    def __init__(self, kw: dict) -> None:
        super().__init__()
        d, g, a = kw["embed_dim"], kw["goal_seq_len"], kw["action_seq_len"]
        self.sigma_emb = nn.Linear(1, d)
        self.sigma_linear = nn.Linear(d, d, bias=False)
        self.tok_emb = nn.Linear(kw["obs_dim"], d, bias=False)
        self.gripper_embed = nn.Linear(kw["obs_dim"], d, bias=False)
        self.goal_emb = nn.Linear(kw["goal_dim"], d, bias=False)
        self.action_emb = nn.Linear(kw["action_dim"], d, bias=False)
        self.pos_emb = nn.Parameter(torch.zeros(1, g + kw["obs_seq_len"] - 1 + a, d))
        self.drop = nn.Dropout(kw["embed_pdrob"])
        self.cond_mask_prob = kw["goal_drop"]
        self.blocks = nn.ModuleList(
            UpBlock(
                d,
                kw["n_heads"],
                kw["mlp_pdrop"],
                kw["num_experts"],
                kw["top_k"],
                kw.get("cond_router", True),
                kw.get("use_shared_expert", False),
            )
            for _ in range(kw["n_layers"])
        )
        self.num_layers = kw["n_layers"]
        self.ln = UpRMSNorm(d)
        self.out = nn.Linear(d, kw["action_dim"])
        self.goal_seq_len, self.action_seq_len = g, a
        self.num_experts, self.top_k = kw["num_experts"], kw["top_k"]
        self.use_shared_expert = kw.get("use_shared_expert", False)
        self.use_goal_in_routing = kw.get("use_goal_in_routing", False)
        self.use_noise_token_as_input, self.goal_conditioned, self.causal = True, True, True
        self.init_style = kw.get("init_style", "default")

    def forward(self, states, actions, goals, sigma, uncond: bool = False):
        emb_t = self.sigma_linear(self.sigma_emb((sigma.log() / 4).reshape(-1, 1))).unsqueeze(1)
        if goals.ndim == 2:
            goals = goals.unsqueeze(1)
        if uncond:
            goals = torch.zeros_like(goals)
        g = self.goal_seq_len
        pos = self.pos_emb[:, : g + self.action_seq_len]
        goal_embed = self.goal_emb(goals)
        seq = torch.cat(
            [
                emb_t,
                self.drop(goal_embed + pos[:, :g]),
                self.drop(self.tok_emb(states["state_images"]) + pos[:, g : g + 1]),
                self.drop(self.action_emb(actions) + pos[:, g:]),
            ],
            dim=1,
        )
        cond = emb_t + goal_embed if self.use_goal_in_routing else emb_t
        for block in self.blocks:
            seq = block(seq, cond)
        return self.out(self.ln(seq)[:, -self.action_seq_len :])


class UpGCDenoiser(nn.Module):
    def __init__(self, inner: nn.Module, sigma_data: float = 0.5) -> None:
        super().__init__()
        self.inner_model, self.sigma_data = inner, sigma_data

    def forward(self, state, action, goal, sigma, **kwargs):
        sd = self.sigma_data
        c_skip = (sd**2 / (sigma**2 + sd**2))[:, None, None]
        c_out = (sigma * sd / (sigma**2 + sd**2) ** 0.5)[:, None, None]
        c_in = (1 / (sigma**2 + sd**2) ** 0.5)[:, None, None]
        return (
            self.inner_model(state, action * c_in, goal, sigma, **kwargs) * c_out + action * c_skip
        )


def small_kwargs(**options) -> dict:
    kw = json.loads((MODE_SMALL / "case.json").read_text())["kwargs"]
    return dict(kw, **options)


def standin(seed: int = 0, **options) -> UpGCDenoiser:
    """Upstream-style MoDE at the small fixture config, weights redrawn as the fixtures do."""
    torch.manual_seed(seed)
    m = UpGCDenoiser(UpMoDeDiT(small_kwargs(**options)))
    with torch.no_grad():
        for name, p in m.named_parameters():
            if p.ndim >= 2 and "pos_emb" not in name:
                p.copy_(torch.randn_like(p) / math.sqrt(p.shape[-1]))
            elif "pos_emb" in name:
                p.copy_(0.5 * torch.randn_like(p))
            elif name.endswith(".g"):
                p.copy_(1 + 0.2 * torch.randn_like(p))
            else:
                p.copy_(0.1 * torch.randn_like(p))
    return m.eval()


def draw(m: nn.Module, seed: int, batch: int = 3):
    inp = MoDEAdapter().example_inputs(m, batch, torch.Generator().manual_seed(seed))
    return ({"state_images": inp.cond["state_images"]}, inp.sample, inp.cond["goal"], inp.t)


OPTIONS = {
    "shared_expert": {"use_shared_expert": True},
    "token_router": {"cond_router": False},
    "goal_routing": {"use_goal_in_routing": True},
    "all_three": {"use_shared_expert": True, "cond_router": False, "use_goal_in_routing": True},
}


# ---- the stand-in is upstream (default options, golden numbers) --------------------------------
def test_standin_reproduces_the_upstream_fixture():
    from safetensors.torch import load_file

    m = UpGCDenoiser(UpMoDeDiT(small_kwargs())).eval()
    m.load_state_dict(load_file(MODE_SMALL / "weights.safetensors"), strict=True)
    io = load_file(MODE_SMALL / "io.safetensors")
    with torch.no_grad():
        for i in range(3):
            state = {"state_images": io[f"in{i}.state_images"]}
            out = m(state, io[f"in{i}.action"], io[f"in{i}.goal"], io[f"in{i}.sigma"])
            torch.testing.assert_close(out, io[f"out{i}"], rtol=0, atol=1e-4)


# ---- item 8: routing options modelled ------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(OPTIONS))
def test_reference_class_models_the_routing_option(name):
    up = standin(**OPTIONS[name])
    ours = GCDenoiser(MoDeDiT(**small_kwargs(**OPTIONS[name])), sigma_data=0.5).eval()
    ours.load_state_dict(up.state_dict(), strict=True)  # same names as upstream
    with torch.no_grad():
        for seed in range(3):
            args = draw(up, seed)
            torch.testing.assert_close(ours(*args), up(*args), rtol=0, atol=1e-5)


def test_token_routing_differs_per_token_and_goal_routing_reads_the_goal():
    ours = to_reference(standin(cond_router=False))
    state, action, goal, sigma = draw(ours, 0)
    with torch.no_grad():
        ours(state, action, goal, sigma)
    idx = ours.inner_model.blocks[0].last_topk_indices  # (B, T, k): one choice per token
    assert idx.shape == (3, 14, 2) and len({tuple(r) for r in idx[0].tolist()}) > 1
    with pytest.raises(ValueError, match="cond_router=False"):
        ours.inner_model.router_probs(sigma)

    goal_routed = to_reference(standin(use_goal_in_routing=True)).inner_model
    with pytest.raises(ValueError, match="goals: required"):
        goal_routed.router_probs(sigma)
    p1 = goal_routed.router_probs(sigma, goal)
    p2 = goal_routed.router_probs(sigma, goal + 1.0)
    assert p1.shape == (2, 3, 4) and not torch.allclose(p1, p2)
    with pytest.raises(ValueError, match="goal_seq_len == 1"):
        MoDeDiT(**small_kwargs(use_goal_in_routing=True, goal_seq_len=2))
    with pytest.raises(ValueError, match="top_k >= 2"):
        MoDeDiT(**small_kwargs(use_shared_expert=True, top_k=1))


def test_adapter_scores_the_shared_expert_and_counts_the_real_top_k():
    up = standin(use_shared_expert=True)
    adapter = pp.get_adapter(up)
    assert adapter.name == "mode"
    assert adapter.top_k(up) == 1  # the router picks 1 of 3; the 4th "expert" is shared_mlp
    (group,) = adapter.block_groups(up)
    mats = adapter.score_matrices(up, group.blocks[0])
    assert {k for k in mats if k.startswith("shared_mlp.")} == {
        "shared_mlp.up_proj.value",
        "shared_mlp.up_proj.gate",
        "shared_mlp.down_proj",
    }
    assert mats["shared_mlp.down_proj"] is up.inner_model.blocks[0].shared_mlp.mlp[2].weight
    weights = adapter.matrix_weights(up, group.blocks[0], sorted(mats))
    assert weights["shared_mlp.down_proj"] == 1.0
    routed = [weights[f"experts.expert_{e}.down_proj"] for e in range(3)]
    assert math.isclose(sum(routed), 1.0, abs_tol=1e-6)
    freq = adapter.selection_frequency(up)
    assert freq.shape == (2, 3)
    torch.testing.assert_close(freq.sum(-1), torch.ones(2))
    # active: everything but 2 of the 3 routed experts per block, and the unused gripper_embed
    expert = sum(p.numel() for p in up.inner_model.blocks[0].experts["expert_0"].parameters())
    gripper = up.inner_model.gripper_embed.weight.numel()
    total = sum(p.numel() for p in up.parameters())
    assert adapter.active_parameters(up) == total - 2 * 2 * expert - gripper
    # the reference twin scores the same
    assert pp.score_blocks(to_reference(up)) == pp.score_blocks(up)


@pytest.mark.parametrize("name", ["token_router", "goal_routing"])
def test_data_dependent_routing_gets_uniform_expert_weights(name):
    up = standin(**OPTIONS[name])
    adapter = MoDEAdapter()
    freq = adapter.selection_frequency(up)  # no data-free routing: top_k / E each
    torch.testing.assert_close(freq, torch.full((2, 4), 0.5), rtol=0, atol=0)
    # the sigma-only router read would not be uniform on these weights
    plain = standin()
    assert not torch.allclose(adapter.selection_frequency(plain), torch.full((2, 4), 0.5))


# ---- item 9: conversion for export ---------------------------------------------------------------
@pytest.mark.parametrize("name", ["default", "shared_expert"])
def test_to_reference_same_weights_same_outputs(name):
    options = OPTIONS.get(name, {})
    up = standin(seed=3, **options).train()
    ref = to_reference(up)
    assert isinstance(ref, GCDenoiser) and isinstance(ref.inner_model, MoDeDiT)
    assert ref.training and up.training  # modes kept
    assert ref.sigma_data == up.sigma_data
    assert list(ref.state_dict()) == list(up.state_dict())
    assert all(
        torch.equal(a, b) for a, b in zip(ref.state_dict().values(), up.state_dict().values())
    )
    up.eval(), ref.eval()
    with torch.no_grad():
        args = draw(up, 5)
        torch.testing.assert_close(ref(*args), up(*args), rtol=0, atol=1e-5)
    bare = to_reference(up.inner_model)
    assert isinstance(bare, MoDeDiT) and len(bare.blocks) == 2


def test_to_reference_follows_a_pruned_depth_and_refuses_mismatches():
    up = standin()
    up.inner_model.blocks = nn.ModuleList([up.inner_model.blocks[1]])  # depth-pruned
    assert len(to_reference(up).inner_model.blocks) == 1
    up.inner_model.blocks[0].router.temperature = 2.0
    with pytest.raises(ValueError, match="temperature"):
        to_reference(up)
    with pytest.raises(TypeError, match="module"):
        to_reference("not a module")


def _export_graph(policy: nn.Module):
    """torch.export of one adapter denoiser call, as the exporters trace it."""
    adapter = MoDEAdapter()

    class Call(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, sample, t, state_images, goal):
            cond = {"state_images": state_images, "goal": goal}
            return adapter.denoise(self.policy, sample, t, cond)

    inp = adapter.example_inputs(policy, 1, torch.Generator().manual_seed(0))
    args = (inp.sample, inp.t, inp.cond["state_images"], inp.cond["goal"])
    return torch.export.export(Call().eval(), args), args


@pytest.mark.slow
def test_export_of_upstream_dispatch_says_how_to_convert():
    up = standin()
    with pytest.raises(RuntimeError, match=r"to_reference\(policy\)") as info:
        _export_graph(up)
    assert "UpMoDeDiT" in str(info.value)
    program, args = _export_graph(to_reference(up))  # the conversion traces
    with torch.no_grad():
        want = MoDEAdapter().denoise(
            up, args[0], args[1], {"state_images": args[2], "goal": args[3]}
        )
    torch.testing.assert_close(program.module()(*args), want, rtol=0, atol=1e-5)


@pytest.mark.slow
def test_pp_export_of_upstream_mode_names_the_conversion(tmp_path):
    from policyprune.bench.spec import build_sampler
    from policyprune.deploy import export

    up = standin()
    with pytest.raises(RuntimeError, match=r"convert first with `policy = policyprune\.adapters"):
        export(build_sampler(up, MoDEAdapter(), "consistency", 1), tmp_path / "a.onnx")
    assert not (tmp_path / "a.onnx").exists()
    sampler = build_sampler(to_reference(up), MoDEAdapter(), "consistency", 1)
    result = export(sampler, tmp_path / "b.onnx", parity_draws=1)
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4


# ---- item 10: DP-T encoder-only horizon ----------------------------------------------------------
def test_dpt_encoder_only_horizon_and_example_inputs():
    from policyprune.adapters.dpt import DPTAdapter, TransformerForDiffusion

    m = TransformerForDiffusion(
        input_dim=2,
        output_dim=2,
        horizon=8,
        n_obs_steps=2,
        cond_dim=0,
        n_layer=2,
        n_head=2,
        n_emb=16,
        time_as_cond=False,
        p_drop_emb=0.0,
        p_drop_attn=0.0,
    ).eval()
    adapter = pp.get_adapter(m)
    assert isinstance(adapter, DPTAdapter)
    assert m.pos_emb.shape[1] == 9 and adapter.horizon(m) == 8
    inp = adapter.example_inputs(m, batch=2)
    assert inp.sample.shape == (2, 8, 2)
    assert adapter.denoise(m, inp.sample, inp.t, inp.cond).shape == (2, 8, 2)
    del m.horizon  # a stand-in without the attribute: read off pos_emb and time_as_cond
    assert adapter.horizon(m) == 8


# ---- item 10: MDT-V without AdaLN conditioning (upstream's default) -----------------------------
MDTV_SMALL = UPSTREAM / "mdtv" / "small"


def mdtv_no_ada():
    """The MDT-V small config with use_ada_conditioning=False, fixture weights (minus AdaLN)."""
    from safetensors.torch import load_file

    from policyprune.adapters.mdtv.model import GCDenoiser as MDTVDenoiser
    from policyprune.adapters.mdtv.model import MDTVTransformer

    case = json.loads((MDTV_SMALL / "case.json").read_text())
    kwargs = dict(case["kwargs"], use_ada_conditioning=False)
    model = MDTVDenoiser(MDTVTransformer(**kwargs), **case["wrapper"]["kwargs"]).eval()
    weights = load_file(MDTV_SMALL / "weights.safetensors")
    plain = {k: v for k, v in weights.items() if ".adaLN_zero." not in k}
    model.load_state_dict(plain, strict=True)
    upstream_keys = [k for k, _, _ in json.loads((MDTV_SMALL / "state_dict.json").read_text())]
    return model, [k for k in upstream_keys if ".adaLN_zero." not in k]


def upstream_no_ada_forward(m, state, action, goal, sigma):
    """Upstream's MDTVTransformer forward for use_ada_conditioning=False, composed by hand from
    the submodules: encoder input [sigma token, goal, states]; decoder blocks
    x += attn(ln_1 x); x += cross_att(ln3 x, ctx); x += mlp(ln_2 x); EDM wrapper around it."""
    inner, sd = m.inner_model, m.sigma_data
    c_skip, c_out, c_in = (
        v[:, None, None]
        for v in (
            sd**2 / (sigma**2 + sd**2),
            sigma * sd / (sigma**2 + sd**2) ** 0.5,
            1 / (sigma**2 + sd**2) ** 0.5,
        )
    )
    emb_t = inner.sigma_emb((sigma.log() / 4)[:, None])  # (B, 1, D)
    goal_net = inner.lang_emb if state.get("modality") == "lang" else inner.goal_emb
    seq = torch.cat([emb_t, goal_net(goal), inner.tok_emb(state["state_images"])], dim=1)
    for blk in inner.encoder.blocks:
        seq = seq + blk.attn(blk.ln_1(seq))
        seq = seq + blk.mlp(blk.ln_2(seq))
    ctx = inner.encoder.ln(seq)
    x = inner.action_emb(action * c_in)
    for blk in inner.decoder.blocks:
        x = x + blk.attn(blk.ln_1(x))
        x = x + blk.cross_att(blk.ln3(x), ctx)
        x = x + blk.mlp(blk.ln_2(x))
    return inner.action_pred(inner.decoder.ln(x)) * c_out + action * c_skip


def test_mdtv_without_ada_conditioning_is_upstreams_layout_and_forward():
    model, upstream_keys = mdtv_no_ada()
    assert list(model.state_dict()) == upstream_keys  # upstream's keys, in upstream's order
    g = torch.Generator().manual_seed(0)
    for modality in ("lang", "vis"):
        state = {"state_images": torch.randn(3, 3, 384, generator=g), "modality": modality}
        action, goal = torch.randn(3, 10, 7, generator=g), torch.randn(3, 1, 512, generator=g)
        sigma = torch.tensor([0.002, 0.7, 40.0])
        with torch.no_grad():
            out = model(state, action, goal, sigma)
            want = upstream_no_ada_forward(model, state, action, goal, sigma)
        torch.testing.assert_close(out, want, rtol=0, atol=1e-5)
        with torch.no_grad():  # the encoder reads sigma now
            a = model.encode(state, goal, sigma=sigma)
            b = model.encode(state, goal, sigma=sigma * 2)
        assert a.shape == (3, 5, 64) and not torch.allclose(a, b)
    with pytest.raises(ValueError, match="sigma: required"):
        model.encode(state, goal)


def test_mdtv_adapter_does_not_hoist_a_sigma_dependent_encoder():
    from policyprune.adapters.mdtv.adapter import MDTVAdapter

    model, _ = mdtv_no_ada()
    adapter = pp.get_adapter(model)
    assert isinstance(adapter, MDTVAdapter)
    inp = adapter.example_inputs(model, 2, torch.Generator().manual_seed(1))
    prepared = adapter.prepare_condition(model, inp.cond)
    assert "context" not in prepared
    with torch.no_grad():
        got = adapter.denoise_prepared(model, inp.sample, inp.t, prepared)
        want = adapter.denoise(model, inp.sample, inp.t, inp.cond)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    dec = adapter.block_groups(model)[1]
    assert not any("adaLN" in k for k in adapter.score_matrices(model, dec.blocks[0]))
