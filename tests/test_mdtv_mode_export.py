"""MDT-V and MoDE whole-sampler ONNX export at the ``small`` fixture configs.

* parity of the consistency sampler (NFE 1 and 4) with torch, max abs err <= 1e-4;
* MDT-V: the sampler graph holds the (hoisted) encoder once, not once per step;
* MoDE: routing depends on sigma and is computed in the graph: per-step parity of the
  denoiser graph at each of the 4-step sampler's sigmas, the top-k experts the ONNX graph
  implies equal torch's, and a graph traced at one sigma stays right at a sigma that routes
  to other experts (it would not if the routing were frozen at trace time).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from policyprune.adapter import Adapter
from policyprune.adapters.mdtv.adapter import MDTVAdapter
from policyprune.adapters.mdtv.presets import SMALL as MDTV_SMALL
from policyprune.adapters.mdtv.presets import build_denoiser as build_mdtv
from policyprune.adapters.mode.adapter import MoDEAdapter
from policyprune.adapters.mode.presets import SMALL as MODE_SMALL
from policyprune.adapters.mode.presets import build_denoiser as build_mode
from policyprune.bench.params import params_read
from policyprune.bench.spec import build_sampler
from policyprune.deploy import DenoiserGraph, SamplerGraph, export, export_onnx
from policyprune.deploy.onnx import ort_session
from policyprune.deploy.wrap import TensorCall

TOL = 1e-4
MODE_SEED = 1  # its routing differs between the 4-step sampler's sigmas (checked below)


class PlainMDTVAdapter(MDTVAdapter):
    """MDT-V without hoisting: every denoiser call runs the plain forward (encoder included)."""

    prepare_condition = Adapter.prepare_condition
    denoise_prepared = Adapter.denoise_prepared


def matmuls(ops: dict[str, int]) -> int:
    return ops.get("MatMul", 0) + ops.get("Gemm", 0)


# ---- MDT-V ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mdtv():
    return build_mdtv(MDTV_SMALL, seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("nfe", [1, 4])
def test_mdtv_sampler_parity(mdtv, nfe, tmp_path):
    sampler = build_sampler(mdtv, MDTVAdapter(), "consistency", nfe)
    result = export(sampler, tmp_path / f"mdtv{nfe}.onnx", parity_draws=2)
    assert result.parity.passed and result.parity.max_abs_err <= TOL
    assert result.nfe == nfe
    names = [t.name for t in result.spec.inputs]
    assert names[:2] == ["goal", "state_images"] and names[2] == "noise"


class EncodeOnly(nn.Module):
    """The hoisted work alone: ``policy.encode(state, goal)`` -> context."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, goal: torch.Tensor, state_images: torch.Tensor) -> torch.Tensor:
        return self.policy.encode({"state_images": state_images, "modality": "lang"}, goal)


@pytest.mark.slow
def test_mdtv_graph_holds_the_encoder_once(mdtv, tmp_path):
    """2-step graph = encoder once + 2 decoders; a per-step encoder would add one more."""
    adapter = MDTVAdapter()
    cond = adapter.example_inputs(mdtv, batch=1).cond

    def ops(sampler_adapter, name):
        graph = SamplerGraph(build_sampler(mdtv, sampler_adapter, "consistency", 2), cond)
        return matmuls(export_onnx(graph, tmp_path / name, optimize=False).ops)

    encoder = TensorCall(EncodeOnly(mdtv), {k: cond[k] for k in ("goal", "state_images")})
    n_enc = matmuls(export_onnx(encoder, tmp_path / "e.onnx", optimize=False).ops)
    assert n_enc >= 4 * len(mdtv.inner_model.encoder.blocks)  # q, k, v, ... per block
    calls = []

    class Counting(MDTVAdapter):
        def prepare_condition(self, policy, cond):
            calls.append(1)
            return super().prepare_condition(policy, cond)

    hoisted = ops(Counting(), "h.onnx")
    assert len(calls) == 1  # tracing the sampler ran prepare_condition once
    assert ops(PlainMDTVAdapter(), "p.onnx") - hoisted == n_enc


# ---- MoDE -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mode():
    return build_mode(MODE_SMALL, seed=MODE_SEED)


def step_sigmas(sampler) -> list[float]:
    return [float(step[0]) for step in sampler._steps]


def topk_sets(policy: nn.Module, sigma: float) -> list[frozenset[int]]:
    idx, _ = policy.inner_model.expert_routing(torch.tensor([sigma]))  # (L, 1, k)
    return [frozenset(row[0].tolist()) for row in idx]


@pytest.mark.slow
@pytest.mark.parametrize("nfe", [1, 4])
def test_mode_sampler_parity(mode, nfe, tmp_path):
    sampler = build_sampler(mode, MoDEAdapter(), "consistency", nfe)
    result = export(sampler, tmp_path / f"mode{nfe}.onnx", parity_draws=2)
    assert result.parity.passed and result.parity.max_abs_err <= TOL
    assert result.nfe == nfe


class RouterGraph(nn.Module):
    """sigma (B,) -> eval top-k expert indices (L, B, k) and weights: the routing as a graph."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, sigma: torch.Tensor):
        return self.policy.inner_model.expert_routing(sigma)


@pytest.fixture(scope="module")
def mode_graphs(mode, tmp_path_factory):
    """The denoiser graph traced at sigma_a = 80 (the first step) and the routing graph."""
    adapter = MoDEAdapter()
    tmp = tmp_path_factory.mktemp("mode_step")
    ex = adapter.example_inputs(mode, batch=1, generator=torch.Generator().manual_seed(0))
    den = DenoiserGraph(mode, adapter, ex.cond, ex.sample, torch.tensor([80.0]))
    export_onnx(den, tmp / "denoiser.onnx")
    router = TensorCall(RouterGraph(mode), {"sigma": torch.tensor([80.0])}, ("idx", "w"))
    export_onnx(router, tmp / "router.onnx")
    return (
        ort_session(tmp / "denoiser.onnx", threads=1),
        ort_session(tmp / "router.onnx", threads=1),
        ex.cond,
    )


def test_mode_routing_differs_between_steps(mode):
    sigmas = step_sigmas(build_sampler(mode, MoDEAdapter(), "consistency", 4))
    routes = [topk_sets(mode, s) for s in sigmas]
    assert routes[0] != routes[1]  # the premise of the tests below: one graph, many routings
    assert all(a != b for a, b in zip(routes[0], routes[1]))  # in every block


def test_mode_per_step_parity_and_routing(mode, mode_graphs):
    """Each step of the 4-step sampler, in torch and through the ONNX denoiser graph."""
    den_sess, router_sess, cond = mode_graphs
    adapter = MoDEAdapter()
    sampler = build_sampler(mode, adapter, "consistency", 4).eval()
    seen: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[frozenset[int]]]] = []

    class Recording(MoDEAdapter):
        def denoise_prepared(self, policy, sample, t, prepared):
            out = super().denoise_prepared(policy, sample, t, prepared)
            topk = [frozenset(b.last_topk_indices[0].tolist()) for b in policy.inner_model.blocks]
            seen.append((sample.clone(), t.clone(), out.clone(), topk))
            return out

    sampler.adapter = Recording()
    gen = torch.Generator().manual_seed(3)
    noise = torch.randn(1, *adapter.action_shape(mode), generator=gen)
    step_noise = torch.randn(sampler.step_noise_shape(1), generator=gen)
    with torch.no_grad():
        sampler(noise, cond, step_noise)
    assert len(seen) == 4
    assert [round(float(t[0]), 4) for _, t, _, _ in seen] == [
        round(s, 4) for s in step_sigmas(sampler)
    ]
    feeds_cond = {k: v.numpy() for k, v in cond.items() if isinstance(v, torch.Tensor)}
    for sample, t, ref, topk in seen:
        out = den_sess.run(None, {"sample": sample.numpy(), "t": t.numpy(), **feeds_cond})[0]
        np.testing.assert_allclose(out, ref.numpy(), atol=TOL, rtol=0)
        idx = router_sess.run(None, {"sigma": t.numpy()})[0]  # (L, 1, k)
        assert [frozenset(row[0].tolist()) for row in idx] == topk == topk_sets(mode, float(t))


def test_mode_graph_routes_in_graph_not_frozen(mode, mode_graphs):
    """Traced at sigma_a = 80, run at sigma_b (other experts in every block): still torch's
    output at sigma_b; the output with sigma_a's routing frozen is measurably different."""
    den_sess, _, cond = mode_graphs
    adapter = MoDEAdapter()
    sigma_a = 80.0
    sigma_b = step_sigmas(build_sampler(mode, adapter, "consistency", 4))[1]
    assert all(a != b for a, b in zip(topk_sets(mode, sigma_a), topk_sets(mode, sigma_b)))
    sample = torch.randn(1, *adapter.action_shape(mode), generator=torch.Generator().manual_seed(5))
    t_b = torch.tensor([sigma_b])
    with torch.no_grad():
        ref = adapter.denoise(mode, sample, t_b, cond)
        frozen = frozen_routing_output(mode, adapter, sample, t_b, cond, sigma_a)
    feeds = {k: v.numpy() for k, v in cond.items() if isinstance(v, torch.Tensor)}
    out = den_sess.run(None, {"sample": sample.numpy(), "t": t_b.numpy(), **feeds})[0]
    np.testing.assert_allclose(out, ref.numpy(), atol=TOL, rtol=0)
    # A graph with routing baked at sigma_a would give `frozen`: far outside the tolerance.
    assert float((frozen - ref).abs().max()) > 100 * TOL
    assert float(np.abs(out - frozen.numpy()).max()) > 100 * TOL


def frozen_routing_output(policy, adapter, sample, t, cond, sigma_frozen: float) -> torch.Tensor:
    """The denoiser output at ``t`` with every router fed sigma_frozen's noise embedding."""
    inner = policy.inner_model
    c_frozen = inner.sigma_embedding(torch.tensor([sigma_frozen]))  # (1, 1, D)
    originals = [blk.router.probs for blk in inner.blocks]
    try:
        for blk, probs in zip(inner.blocks, originals):
            blk.router.probs = lambda c, probs=probs: probs(c_frozen.expand_as(c))
        return adapter.denoise(policy, sample, t, cond)
    finally:
        for blk in inner.blocks:
            del blk.router.probs  # back to the class method


# ---- MoDE active parameters -----------------------------------------------------------------
def test_mode_active_parameters_count_only_the_routed_experts(mode):
    adapter = MoDEAdapter()
    inner = mode.inner_model
    total = sum(p.numel() for p in mode.parameters())
    expert = sum(p.numel() for p in inner.blocks[0].experts["expert_0"].parameters())
    unused_emb = inner.gripper_embed.weight.numel()
    n_blocks, e, k = len(inner.blocks), inner.num_experts, inner.top_k
    active = adapter.active_parameters(mode)
    assert active == total - n_blocks * (e - k) * expert - unused_emb
    # The same count measured on one eval call: the parameters it reads (our forward runs
    # every expert densely) less the experts the routers left out.
    ex = adapter.example_inputs(mode, batch=1, generator=torch.Generator().manual_seed(1))
    read = params_read(lambda: adapter.denoise(mode, ex.sample, ex.t, ex.cond), mode)
    unused = sum(
        p.numel()
        for blk in inner.blocks
        for j in set(range(e)) - set(blk.last_topk_indices[0].tolist())
        for p in blk.experts[f"expert_{j}"].parameters()
    )
    assert active == read - unused
    assert 0 < active < total
