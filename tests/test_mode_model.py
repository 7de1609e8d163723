"""MoDE (MoDeDiT + EDM GCDenoiser) against the upstream fixtures: names, counts, numbers, routing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch import nn

from conftest import UPSTREAM
from policyprune.adapters.mode.model import GCDenoiser, MoDeBlock, MoDeDiT

MODE = UPSTREAM / "mode"  # committed fixtures: a missing file fails the test that reads it


def _case(name: str) -> dict:
    return json.loads((MODE / name / "case.json").read_text())


def _entries(path: Path) -> list[list]:
    return [[k, list(s), d] for k, s, d in json.loads(path.read_text())]


def _describe(sd: dict[str, torch.Tensor]) -> list[list]:
    return [[k, list(v.shape), str(v.dtype).removeprefix("torch.")] for k, v in sd.items()]


def _build(name: str, meta: bool = False) -> GCDenoiser:
    case = _case(name)
    if meta:
        with torch.device("meta"):
            inner = MoDeDiT(**case["kwargs"])
    else:
        inner = MoDeDiT(**case["kwargs"])
    return GCDenoiser(inner, **case["wrapper"]["kwargs"])


@pytest.fixture(scope="module")
def small() -> tuple[GCDenoiser, dict, dict[str, torch.Tensor]]:
    """The small case with the stored weights (strict), in eval mode, plus its io tensors."""
    from safetensors.torch import load_file

    model = _build("small")
    result = model.load_state_dict(load_file(MODE / "small" / "weights.safetensors"), strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    io = load_file(MODE / "small" / "io.safetensors")
    return model.eval(), _case("small"), io


def _draw(io: dict[str, torch.Tensor], i: int) -> tuple:
    state = {"state_images": io[f"in{i}.state_images"]}
    return state, io[f"in{i}.action"], io[f"in{i}.goal"], io[f"in{i}.sigma"]


# ---- names, shapes, counts --------------------------------------------------------------
@pytest.mark.parametrize("name", ["small", "calvin_paper"])
def test_state_dict_matches_upstream(name: str) -> None:
    model = _build(name, meta=name == "calvin_paper")
    assert _describe(model.state_dict()) == _entries(MODE / name / "state_dict.json")
    assert _describe(model.inner_model.state_dict()) == _entries(
        MODE / name / "state_dict_inner.json"
    )
    case = _case(name)
    assert len(model.state_dict()) == case["state_dict_entries"]
    assert sum(p.numel() for p in model.parameters()) == case["param_count"]


def test_paper_param_count_and_unused_gripper_embed() -> None:
    model = _build("calvin_paper", meta=True)
    assert sum(p.numel() for p in model.parameters()) == 685_853_751
    assert tuple(model.inner_model.gripper_embed.weight.shape) == (1024, 2048)
    assert isinstance(model.inner_model.blocks, nn.ModuleList)
    assert len(model.inner_model.blocks) == 12


# ---- numbers ----------------------------------------------------------------------------
@pytest.mark.parametrize("i", [0, 1, 2])
def test_wrapper_and_inner_parity(small, i: int) -> None:
    model, case, io = small
    atol = case["atol"]
    state, action, goal, sigma = _draw(io, i)
    with torch.no_grad():
        out = model(state, action, goal, sigma)
        c_in = model.get_scalings(sigma)[2].reshape(-1, 1, 1)
        inner = model.inner_model(state, io[f"inner_in{i}.action"], goal, sigma)
    torch.testing.assert_close(action * c_in, io[f"inner_in{i}.action"], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out, io[f"out{i}"], atol=atol, rtol=0)
    torch.testing.assert_close(inner, io[f"inner_out{i}"], atol=atol, rtol=0)


@pytest.mark.parametrize("i", [0, 1, 2])
def test_eval_routing_matches_upstream(small, i: int) -> None:
    model, case, io = small
    expected = case["expert_routing"][i]["experts_per_block_per_sample"]  # [block][sample][k]
    state, action, goal, sigma = _draw(io, i)
    with torch.no_grad():
        model(state, action, goal, sigma)
        recorded = [blk.last_topk_indices.tolist() for blk in model.inner_model.blocks]
        idx, w = model.inner_model.expert_routing(sigma)
        probs = model.inner_model.router_probs(sigma)
    assert recorded == expected
    assert idx.tolist() == expected
    torch.testing.assert_close(w.sum(-1), torch.ones(w.shape[:2]))
    for b, blk in enumerate(model.inner_model.blocks):
        torch.testing.assert_close(probs[b], blk.last_router_probs)
        # Dense weights: zero off the chosen experts, renormalised over the chosen ones.
        weights = blk.last_expert_weights
        torch.testing.assert_close(weights.gather(-1, idx[b]), w[b])
        assert int((weights > 0).sum()) == weights.shape[0] * case["kwargs"]["top_k"]


def test_selection_frequency(small) -> None:
    model, case, _ = small
    sigmas = torch.logspace(-3, torch.log10(torch.tensor(80.0)).item(), 16)
    freq = model.inner_model.expert_selection_frequency(sigmas)
    assert tuple(freq.shape) == (2, case["kwargs"]["num_experts"])
    torch.testing.assert_close(freq.sum(-1), torch.full((2,), float(case["kwargs"]["top_k"])))


def test_training_routing_is_sampled_per_token(small) -> None:
    model, case, io = small
    state, action, goal, sigma = _draw(io, 1)
    eval_idx, _ = model.inner_model.expert_routing(sigma)  # (L, B, k)
    model.train()
    try:
        torch.manual_seed(0)
        with torch.no_grad():
            model(state, action, goal, sigma)
        agree_with_topk = []
        for b, blk in enumerate(model.inner_model.blocks):
            idx = blk.last_topk_indices  # (B, T, k): one draw per token
            assert tuple(idx.shape) == (3, 14, case["kwargs"]["top_k"])
            assert bool((idx[..., 0] != idx[..., 1]).all())  # without replacement
            agree_with_topk.append(
                (idx.sort(-1).values == eval_idx[b].sort(-1).values[:, None]).all(-1)
            )
        assert not bool(torch.cat(agree_with_topk).all())  # stochastic, not plain top-k
    finally:
        model.eval()


# ---- structure --------------------------------------------------------------------------
def test_blocks_bypass_and_prune(small) -> None:
    model, _, io = small
    inner = model.inner_model
    state, action, goal, sigma = _draw(io, 0)
    x = torch.randn(2, 14, 64)
    c = inner.sigma_embedding(sigma)
    with torch.no_grad():
        assert inner.blocks[0](x, c).shape == x.shape
        full = model(state, action, goal, sigma)
        original = inner.blocks
        try:
            inner.blocks = nn.ModuleList([original[0]])
            short = model(state, action, goal, sigma)
            assert inner.router_probs(sigma).shape[0] == 1
        finally:
            inner.blocks = original
    assert short.shape == full.shape and not torch.allclose(short, full)


@pytest.mark.slow
def test_export(small) -> None:
    """Eval-mode export traces (top-k routing, no data-dependent branches), dynamic batch."""
    model, case, io = small
    batch = torch.export.Dim("batch", min=2, max=64)
    shapes = ({"state_images": {0: batch}}, {0: batch}, {0: batch}, {0: batch})
    ep = torch.export.export(model, _draw(io, 1), dynamic_shapes=shapes)
    for i in (0, 1):  # batch 2 and 3 through one program
        with torch.no_grad():
            got = ep.module()(*_draw(io, i))
        torch.testing.assert_close(got, io[f"out{i}"], atol=case["atol"], rtol=0)


# ---- bad inputs -------------------------------------------------------------------------
def _bad_inputs(io):
    state, action, goal, sigma = _draw(io, 0)
    return [
        ({}, action, goal, sigma, "state_images"),
        ({"rgb": state["state_images"]}, action, goal, sigma, "state_images"),
        ({"state_images": state["state_images"][:, :, :100]}, action, goal, sigma, "state_images"),
        (state, action, goal, torch.tensor([0.5, 0.0]), "sigma"),
        (state, action, goal, torch.tensor([0.5, -1.0]), "sigma"),
        (state, action, goal, torch.tensor([0.5, 1.0, 2.0]), "sigma"),
        (state, action[:, :5], goal, sigma, "actions"),
        (state, action[..., :3], goal, sigma, "actions"),
        (state, action, goal[..., :10], sigma, "goals"),
        (state, action, goal[:1], sigma, "goals"),
    ]


@pytest.mark.parametrize("case_i", range(10))
def test_bad_inputs_raise_naming_the_argument(small, case_i: int) -> None:
    model, _, io = small
    state, action, goal, sigma, field = _bad_inputs(io)[case_i]
    for fn in (model, model.inner_model):
        with pytest.raises((ValueError, TypeError), match=field):
            fn(state, action, goal, sigma)


def test_error_message_has_expected_and_received(small) -> None:
    model, _, io = small
    state, action, goal, sigma = _draw(io, 0)
    with pytest.raises(ValueError, match=r"actions: expected shape \(\*, 10, 7\), got \(2, 5, 7\)"):
        model(state, action[:, :5], goal, sigma)


@pytest.mark.parametrize(
    "field,value",
    [
        ("use_proprio", True),
        ("use_custom_attn_mask", True),
        ("goal_conditioned", False),
        ("linear_output", False),
        ("causal", False),
        ("init_style", "xavier"),
        ("top_k", 5),
    ],
)
def test_unsupported_options_raise(field: str, value) -> None:
    kwargs = dict(_case("small")["kwargs"], **{field: value})
    with pytest.raises((NotImplementedError, ValueError), match=field):
        MoDeDiT(**kwargs)


def test_block_type() -> None:
    with torch.device("meta"):
        model = _build("small")
    assert all(isinstance(b, MoDeBlock) for b in model.inner_model.blocks)
