"""MoDE sparse (top-k) expert dispatch and the faster SVD scoring paths (issue #18 item 6).

Sparse dispatch gathers each routing group's k experts from the stacked expert weights: same
parameters and state_dict as dense, outputs equal within float tolerance (eval and training,
shared expert on/off, top_k 1-3, per-sample and per-token routing), ONNX parity, pruning,
gradients only to the selected experts. Scoring: ``svd_solver="gram"`` / ``"lowrank"`` against
the exact path, and the zero-weight skip.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

import policyprune as pp
from conftest import randomize_gate_logits, tiny_dpt
from policyprune.adapters.mode import MoDEAdapter
from policyprune.adapters.mode.model import GCDenoiser, MoDeBlock, MoDeDiT
from policyprune.errors import InvalidType, InvalidValue
from policyprune.prune.scoring import gram_residuals, lowrank_residual, svd_residual

ATOL = 1e-5  # dense vs sparse: the same math through other kernels (not bit-equal)


def build(dispatch: str = "dense", seed: int = 0, n_layers: int = 3, **kw) -> GCDenoiser:
    """A width-32 MoDE (4 experts, top-2 unless overridden) in its EDM wrapper."""
    torch.manual_seed(seed)
    args = dict(
        obs_dim=16, goal_dim=8, device="cpu", goal_conditioned=True, action_dim=3,
        embed_dim=32, embed_pdrob=0.0, attn_pdrop=0.0, n_layers=n_layers, n_heads=4,
        goal_seq_len=1, obs_seq_len=1, action_seq_len=5, state_dim=3, mlp_pdrop=0.0,
        goal_drop=0.0, num_experts=4, top_k=2,
    )  # fmt: skip
    args.update(kw)
    return GCDenoiser(MoDeDiT(**args, dispatch=dispatch), sigma_data=0.5)


def pair(**kw) -> tuple[GCDenoiser, GCDenoiser]:
    dense = build("dense", **kw)
    sparse = build("sparse", **kw)
    sparse.load_state_dict(dense.state_dict(), strict=True)
    return dense, sparse


def inputs(m: GCDenoiser, batch: int = 3, seed: int = 0):
    return MoDEAdapter().example_inputs(m, batch, torch.Generator().manual_seed(seed))


def call(m: GCDenoiser, inp) -> torch.Tensor:
    return MoDEAdapter().denoise(m, inp.sample, inp.t, inp.cond)


def blocks(m: GCDenoiser) -> list[MoDeBlock]:
    return list(m.inner_model.blocks)


# ---- parameters and state_dict --------------------------------------------------------------
def test_state_dict_is_the_same_in_both_modes():
    dense, sparse = build("dense"), build("sparse")
    d, s = dense.state_dict(), sparse.state_dict()
    assert list(d) == list(s)
    assert all(torch.equal(d[k], s[k]) for k in d)  # same seed, same parameters, same order
    assert [n for n, _ in dense.named_parameters()] == [n for n, _ in sparse.named_parameters()]
    # A checkpoint of either loads strictly into the other.
    assert not dense.load_state_dict(s, strict=True).missing_keys
    assert all(b.dispatch == "sparse" for b in blocks(sparse))
    assert all(b.dispatch == "dense" for b in blocks(dense))


def test_sparse_runs_only_the_gathered_experts_not_the_expert_modules():
    dense, sparse = pair()
    calls = []
    for m in (dense, sparse):
        for blk in blocks(m):
            for e in blk.experts.values():
                e.register_forward_hook(lambda *_: calls.append(1))
    inp = inputs(dense)
    with torch.no_grad():
        call(dense, inp)
        n_dense = len(calls)
        call(sparse, inp)
    assert n_dense == 3 * 4  # dense: every expert of every block
    assert len(calls) == n_dense  # sparse: none through the modules (stacked weights instead)


# ---- outputs: eval ---------------------------------------------------------------------------
ROUTING = [
    dict(top_k=1),
    dict(top_k=2),
    dict(top_k=3),
    dict(top_k=2, use_shared_expert=True),
    dict(top_k=3, use_shared_expert=True),
]


@pytest.mark.parametrize("cond_router", [True, False], ids=["per-sample", "per-token"])
@pytest.mark.parametrize(
    "routing", ROUTING, ids=lambda r: "-".join(f"{k}={v}" for k, v in r.items())
)
def test_eval_outputs_equal_dense(routing, cond_router):
    dense, sparse = pair(cond_router=cond_router, **routing)
    dense.eval(), sparse.eval()
    for batch, seed in ((1, 0), (4, 1)):
        inp = inputs(dense, batch, seed)
        with torch.no_grad():
            want, got = call(dense, inp), call(sparse, inp)
        torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
        for bd, bs in zip(blocks(dense), blocks(sparse)):
            assert torch.equal(bd.last_topk_indices, bs.last_topk_indices)
        with torch.no_grad():  # the tolerance is far below what other inputs change
            assert float((want - call(dense, inputs(dense, batch, seed + 7))).abs().max()) > 1e-3
    if not cond_router:  # per-token decisions: (B, T, k)
        assert blocks(sparse)[0].last_topk_indices.ndim == 3


def test_goal_routing_and_one_sigma_for_the_batch():
    dense, sparse = pair(use_goal_in_routing=True)
    dense.eval(), sparse.eval()
    inp = inputs(dense, 3)
    states = {"state_images": inp.cond["state_images"]}
    with torch.no_grad():
        for sigma in (inp.t, inp.t[0]):  # (B,) and a 0-d noise level
            want = dense(states, inp.sample, inp.cond["goal"], sigma)
            got = sparse(states, inp.sample, inp.cond["goal"], sigma)
            torch.testing.assert_close(got, want, atol=ATOL, rtol=0)


def test_set_dispatch_switches_and_the_saved_spec_follows():
    m = build("dense").eval()
    inp = inputs(m)
    with torch.no_grad():
        want = call(m, inp)
        m.inner_model.set_dispatch("sparse")
        got = call(m, inp)
    torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
    assert MoDEAdapter().model_spec(m)["inner"]["kwargs"]["dispatch"] == "sparse"
    rebuilt = MoDEAdapter().build_model(MoDEAdapter().model_spec(m))
    assert all(b.dispatch == "sparse" for b in blocks(rebuilt))
    rebuilt.inner_model.dispatch = "dense"  # the attribute is the same switch
    assert [b.dispatch for b in blocks(rebuilt)] == ["dense"] * 3
    assert MoDEAdapter().model_spec(rebuilt)["inner"]["kwargs"]["dispatch"] == "dense"


# ---- the eager cache follows the parameters --------------------------------------------------
def test_cache_follows_in_place_updates_dtype_and_copies():
    dense, sparse = pair()
    dense.eval(), sparse.eval()
    inp = inputs(dense)
    with torch.no_grad():
        call(sparse, inp)  # builds the caches
        assert blocks(sparse)[0]._expert_cache is not None
        for m in (dense, sparse):  # an optimizer-like in-place step on one expert
            m.inner_model.blocks[0].experts["expert_1"].down_proj.weight.mul_(3.0)
        torch.testing.assert_close(call(sparse, inp), call(dense, inp), atol=ATOL, rtol=0)
        sparse.load_state_dict(build("dense", seed=5).state_dict())  # in-place copy_
        dense.load_state_dict(build("dense", seed=5).state_dict())
        torch.testing.assert_close(call(sparse, inp), call(dense, inp), atol=ATOL, rtol=0)
        twin = copy.deepcopy(sparse)
        assert blocks(twin)[0]._expert_cache is None  # not copied: rebuilt on demand
        assert blocks(twin)[0]._scratch is blocks(twin)[1]._scratch  # still one shared buffer
        assert blocks(twin)[0]._scratch is not blocks(sparse)[0]._scratch
        torch.testing.assert_close(call(twin, inp), call(dense, inp), atol=ATOL, rtol=0)
        sparse.double(), dense.double()
        inp64 = type(inp)(inp.sample.double(), inp.t.double(), {
            k: v.double() for k, v in inp.cond.items()})  # fmt: skip
        torch.testing.assert_close(call(sparse, inp64), call(dense, inp64), atol=1e-10, rtol=0)
        sparse.inner_model.clear_dispatch_cache()
        assert all(b._expert_cache is None and b._scratch.buffer is None for b in blocks(sparse))


def test_a_busy_gather_buffer_falls_back_to_a_fresh_one():
    dense, sparse = pair()
    dense.eval(), sparse.eval()
    inp = inputs(dense)
    scratch = blocks(sparse)[0]._scratch
    with torch.no_grad():
        want = call(dense, inp)
        assert scratch.lock.acquire(blocking=False)  # as if another thread were in a block
        try:
            got = call(sparse, inp)
        finally:
            scratch.lock.release()
        assert scratch.buffer is None  # never written while held
        torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
        torch.testing.assert_close(call(sparse, inp), want, atol=ATOL, rtol=0)
        assert scratch.buffer is not None


# ---- training --------------------------------------------------------------------------------
def test_training_step_gradients_reach_only_the_selected_experts():
    dense, sparse = pair(use_argmax=True)  # deterministic top-k in training too
    dense.train(), sparse.train()
    inp = inputs(dense, batch=1, seed=2)  # one sample: k of 4 experts per block
    grads = {}
    for name, m in (("dense", dense), ("sparse", sparse)):
        m.zero_grad()
        loss = call(m, inp).square().mean()
        loss.backward()
        grads[name] = {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}
    picked = blocks(sparse)[1].last_topk_indices.flatten().unique().tolist()
    assert len(picked) == 2
    for e in range(4):
        g = grads["sparse"][f"inner_model.blocks.1.experts.expert_{e}.mlp.2.weight"]
        assert (float(g.abs().max()) > 0) == (e in picked), (e, picked)
        up = grads["sparse"][f"inner_model.blocks.1.experts.expert_{e}.mlp.0.project.weight"]
        assert (float(up.abs().max()) > 0) == (e in picked)
    assert set(grads["dense"]) == set(grads["sparse"])
    for n, g in grads["dense"].items():
        torch.testing.assert_close(grads["sparse"][n], g, atol=1e-6, rtol=1e-4, msg=n)
    opt = torch.optim.SGD(sparse.parameters(), lr=0.1)
    before = blocks(sparse)[1].experts[f"expert_{picked[0]}"].down_proj.weight.clone()
    opt.step()
    assert not torch.equal(
        before, blocks(sparse)[1].experts[f"expert_{picked[0]}"].down_proj.weight
    )


def test_training_with_sampled_per_token_routing_and_dropout_matches_dense_in_expectation():
    # Sampled routing (upstream's training mode): the same draws in both modes, so with dropout
    # off the outputs are equal; gradients are finite.
    dense, sparse = pair()
    dense.train(), sparse.train()
    inp = inputs(dense, batch=2, seed=3)
    torch.manual_seed(11)
    want = call(dense, inp)
    torch.manual_seed(11)
    got = call(sparse, inp)
    assert blocks(sparse)[0].last_topk_indices.shape == (2, 9, 2)  # per token
    torch.testing.assert_close(got, want, atol=ATOL, rtol=0)
    got.square().mean().backward()
    assert all(torch.isfinite(p.grad).all() for p in sparse.parameters() if p.grad is not None)
    # With expert dropout on, the sparse path drops units too (training only).
    drop = build("sparse", mlp_pdrop=0.5).train()
    a, b = call(drop, inp), call(drop, inp)
    assert not torch.allclose(a, b)
    drop.eval()
    with torch.no_grad():
        torch.testing.assert_close(call(drop, inp), call(drop, inp), atol=0, rtol=0)


# ---- pruning ---------------------------------------------------------------------------------
@pytest.mark.parametrize("scheme", ["1:2", "2:4"])
def test_depth_pruning_a_sparse_model(scheme, tmp_path):
    dense, sparse = pair(n_layers=4)
    scores = pp.score_blocks(sparse)
    assert scores == pp.score_blocks(dense)  # scoring reads the same matrices
    for m in (dense, sparse):
        randomize_gate_logits(pp.insert_gates(m, pp.PruneConfig(scheme=scheme), scores=scores))
    inp = inputs(dense)
    pruned_d, result_d = pp.finalize(dense)
    pruned_s, result_s = pp.finalize(sparse)
    assert result_s.kept == result_d.kept and len(pruned_s.inner_model.blocks) < 4
    assert all(b.dispatch == "sparse" for b in blocks(pruned_s))
    pruned_d.eval(), pruned_s.eval()
    with torch.no_grad():
        torch.testing.assert_close(call(pruned_s, inp), call(pruned_d, inp), atol=ATOL, rtol=0)
    out = pp.save_pruned(pruned_s, result_s, tmp_path / "sparse")
    loaded, _ = pp.load_pruned(out)  # rebuilt from the saved description: sparse again
    assert all(b.dispatch == "sparse" for b in blocks(loaded))
    loaded_d, _ = pp.load_pruned(build("dense", n_layers=4), out)  # the same file, dense
    loaded.eval(), loaded_d.eval()
    with torch.no_grad():
        torch.testing.assert_close(call(loaded, inp), call(pruned_d, inp), atol=ATOL, rtol=0)
        torch.testing.assert_close(call(loaded_d, inp), call(pruned_d, inp), atol=ATOL, rtol=0)


# ---- export ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_sparse_onnx_export_parity(tmp_path):
    from policyprune.adapters.mode.presets import SMALL, build_denoiser
    from policyprune.deploy import DenoiserGraph, export_onnx
    from policyprune.deploy.onnx import ort_session

    model = build_denoiser({**SMALL, "dispatch": "sparse"}, seed=1)
    adapter = MoDEAdapter()
    ex = adapter.example_inputs(model, batch=1, generator=torch.Generator().manual_seed(0))
    spec = export_onnx(DenoiserGraph(model, adapter, ex.cond, ex.sample, torch.tensor([80.0])),
                       tmp_path / "sparse.onnx")  # fmt: skip
    assert spec.ops.get("Gather", 0) >= 4 * len(model.inner_model.blocks) // 2  # the dispatch
    session = ort_session(tmp_path / "sparse.onnx", threads=1)
    routes = set()
    for batch, seed in ((1, 1), (3, 2), (2, 3)):  # dynamic batch; other sigmas, other experts
        inp = adapter.example_inputs(model, batch, torch.Generator().manual_seed(seed))
        with torch.no_grad():
            ref = call(model, inp)
        routes |= {tuple(b.last_topk_indices[0].tolist()) for b in model.inner_model.blocks}
        feeds = {"sample": inp.sample.numpy(), "t": inp.t.numpy()}
        feeds.update({k: v.numpy() for k, v in inp.cond.items()})
        out = session.run(None, feeds)[0]
        np.testing.assert_allclose(out, ref.numpy(), atol=1e-4, rtol=0)
    assert len(routes) > 2  # more than one routing went through the one graph
    # The whole sampler through the project's export entry point (its own parity check).
    from policyprune.bench.spec import build_sampler
    from policyprune.deploy import export

    result = export(
        build_sampler(model, adapter, "consistency", 2), tmp_path / "s.onnx", parity_draws=2
    )
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4


# ---- bad values ------------------------------------------------------------------------------
def test_bad_dispatch_values_name_the_field():
    with pytest.raises(
        InvalidValue, match=r"dispatch: expected one of \['dense', 'sparse'\], got 'fast'"
    ):
        build("fast")
    with pytest.raises(InvalidType, match=r"dispatch: expected one of .* got bool True"):
        MoDeBlock(32, 4, 0.0, 0.0, dispatch=True)
    blk = MoDeBlock(32, 4, 0.0, 0.0)
    with pytest.raises(InvalidValue) as err:
        blk.dispatch = "Sparse"
    assert (err.value.field, err.value.got) == ("dispatch", "'Sparse'")
    assert blk.dispatch == "dense"  # unchanged
    with pytest.raises(InvalidType, match="dispatch"):
        build().inner_model.set_dispatch(None)


def test_unequal_expert_shapes_are_a_clear_error():
    blk = MoDeBlock(16, 2, 0.0, 0.0, dispatch="sparse").eval()
    blk.experts["expert_2"].mlp[2] = torch.nn.Linear(64, 16)  # a bias the layout lacks
    with pytest.raises(ValueError, match="expert_2: expected an up projection with bias"):
        blk(torch.randn(1, 3, 16), torch.randn(1, 1, 16))


# ---- scoring: faster solvers -----------------------------------------------------------------
def rel_errors(a: dict[str, float], b: dict[str, float]) -> float:
    return max(abs(a[k] / b[k] - 1) for k in b)


def ranks(scores: dict[str, float]) -> list[str]:
    return sorted(scores, key=lambda k: -scores[k])


@pytest.mark.parametrize("model", ["mode", "dpt"])
def test_gram_scores_equal_exact_to_rounding(model):
    m = build(n_layers=4) if model == "mode" else tiny_dpt(4)
    for kw in ({}, {"rank": 3}, {"energy": 0.5, "max_rank": 6}):
        exact = pp.score_blocks(m, **kw)
        gram = pp.score_blocks(m, svd_solver="gram", **kw)
        assert rel_errors(gram, exact) < 1e-10, kw
        assert ranks(gram) == ranks(exact)


def test_lowrank_scores_match_exact_within_tolerance_and_keep_rng():
    m = build(n_layers=4, embed_dim=64)  # matrices 64 x 64 and 256 x 64: q = k + 10 < 64
    state = torch.get_rng_state()
    for kw in ({"rank": 4}, {"energy": 0.2, "max_rank": 8}):
        exact = pp.score_blocks(m, **kw)
        low = pp.score_blocks(m, svd_solver="lowrank", **kw)
        # Stated tolerance: 2 % relative per block (measured below 0.3 % here); a wrong
        # residual formula (the head instead of the tail, no exact ||W||_F) is off by > 30 %.
        assert rel_errors(low, exact) < 0.02, kw
        assert low == pp.score_blocks(m, svd_solver="lowrank", **kw)  # seeded: deterministic
    assert torch.equal(torch.get_rng_state(), state)  # the global RNG was not consumed


def test_lowrank_residual_single_matrices():
    g = torch.Generator().manual_seed(0)
    # A decaying spectrum (s_i from 1 to 1e-3), where the randomized SVD does well: 1e-4.
    u, _ = torch.linalg.qr(torch.randn(300, 120, generator=g))
    v, _ = torch.linalg.qr(torch.randn(120, 120, generator=g))
    w = (u * torch.logspace(0, -3, 120)) @ v.T  # (300, 120)
    for k in (1, 5, 20):
        assert lowrank_residual(w, rank=k) == pytest.approx(svd_residual(w, rank=k), rel=1e-4)
        assert lowrank_residual(w.T, rank=k) == pytest.approx(svd_residual(w, rank=k), rel=1e-4)
    assert lowrank_residual(w, energy=0.9, max_rank=30) == pytest.approx(
        svd_residual(w, energy=0.9, max_rank=30), rel=1e-4
    )
    assert lowrank_residual(w, rank=200) == svd_residual(w, rank=200)  # q >= min(m, n): exact
    assert lowrank_residual(torch.zeros(50, 40), rank=3) == 0.0
    assert gram_residuals([w, w.T, w[:7]], rank=5) == pytest.approx(
        [svd_residual(w, rank=5)] * 2 + [svd_residual(w[:7], rank=5)], rel=1e-9
    )


def test_zero_weight_matrices_are_not_decomposed(monkeypatch):
    m = build(n_layers=2)
    adapter = MoDEAdapter()
    with torch.no_grad():  # expert 0 of block 1 is never picked: weight 0
        m.inner_model.blocks[1].router.router.mlp[3].bias[0] = -1e4
    weights = {}
    for block in adapter.block_groups(m)[0].blocks:
        names = list(adapter.score_matrices(m, block))
        weights[block.path] = adapter.matrix_weights(m, block, names)
    w = weights["inner_model.blocks.1"]
    assert w["experts.expert_0.down_proj"] == 0.0
    mats = adapter.score_matrices(m, adapter.block_groups(m)[0].blocks[1])
    want = sum(w[n] * svd_residual(t) for n, t in mats.items())
    seen = []
    real = torch.linalg.svdvals
    monkeypatch.setattr(torch.linalg, "svdvals", lambda a: seen.append(tuple(a.shape)) or real(a))
    got = pp.score_blocks(m, adapter)["inner_model.blocks.1"]
    assert got == pytest.approx(want, rel=1e-12)
    nonzero = sum(1 for ws in weights.values() for v in ws.values() if v != 0.0)
    assert sum(1 for v in w.values() if v == 0.0) >= 3  # expert 0's three matrices at least
    assert len(seen) == nonzero  # one SVD per matrix of nonzero weight, none for the others
    assert all(a >= b for a, b in seen)  # every one decomposed tall (wide ones transposed)
    with torch.no_grad():  # still checked for finiteness although skipped
        m.inner_model.blocks[1].experts["expert_0"].down_proj.weight[0, 0] = float("nan")
    with pytest.raises(ValueError, match="expert_0.down_proj.*finite"):
        pp.score_blocks(m, adapter)


def test_bad_scoring_options_raise_clear_errors():
    m = tiny_dpt(2)
    with pytest.raises(InvalidValue) as err:
        pp.score_blocks(m, svd_solver="fast")
    assert err.value.field == "svd_solver" and "'exact', 'gram', 'lowrank'" in str(err.value)
    with pytest.raises(InvalidType, match="svd_solver: expected one of"):
        pp.score_blocks(m, svd_solver=1)
    with pytest.raises(InvalidValue, match="svd_solver: expected 'exact' or 'gram' when neither"):
        pp.score_blocks(m, svd_solver="lowrank")
    with pytest.raises(InvalidValue, match="lowrank_niter: expected an int >= 0, got -1"):
        pp.score_blocks(m, svd_solver="lowrank", rank=2, lowrank_niter=-1)
    with pytest.raises(InvalidType, match="lowrank_niter"):
        pp.score_blocks(m, svd_solver="lowrank", rank=2, lowrank_niter=1.5)
    with pytest.raises(InvalidValue, match="max_rank"):
        lowrank_residual(torch.randn(30, 20))
    # Through the gates' config, as a user would pass it.
    gates = pp.insert_gates(
        tiny_dpt(4), pp.PruneConfig(scheme="2:4", score_kwargs={"svd_solver": "gram"})
    )
    assert rel_errors(gates.scores, pp.score_blocks(tiny_dpt(4))) < 1e-10
