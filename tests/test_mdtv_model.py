"""MDT-V re-implementation vs the upstream reference fixtures (names, shapes, numbers), plus API.

Fixtures: ``tests/fixtures/upstream/mdtv/<case>/`` (committed; see its README). A missing file
fails the test that reads it.
"""

from __future__ import annotations

import inspect
import json

import pytest
import torch
from torch import nn

from conftest import UPSTREAM
from policyprune.adapters.mdtv.model import (
    GCDenoiser,
    MDTVDecoderBlock,
    MDTVEncoderBlock,
    MDTVTransformer,
    UnsupportedOptionError,
)

MDTV = UPSTREAM / "mdtv"
CASES = ["small", "calvin_paper"]


def _case(name: str) -> dict:
    return json.loads((MDTV / name / "case.json").read_text())


def _build(name: str) -> GCDenoiser:
    case = _case(name)
    torch.manual_seed(0)
    return GCDenoiser(MDTVTransformer(**case["kwargs"]), **case["wrapper"]["kwargs"])


@pytest.fixture(scope="module")
def built() -> dict[str, GCDenoiser]:
    """Each case built once (the paper case has 22.5M parameters)."""
    return {name: _build(name) for name in CASES}


@pytest.fixture(scope="module")
def small() -> tuple[GCDenoiser, dict[str, torch.Tensor], dict]:
    """The small case with the upstream weights loaded strictly, in eval mode, and its io."""
    from safetensors.torch import load_file

    model = _build("small").eval()
    result = model.load_state_dict(load_file(MDTV / "small" / "weights.safetensors"), strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    return model, load_file(MDTV / "small" / "io.safetensors"), _case("small")


def _entries(sd: dict[str, torch.Tensor]) -> list[list]:
    return [[k, list(v.shape), str(v.dtype).removeprefix("torch.")] for k, v in sd.items()]


def _draw(io: dict, case: dict, i: int) -> tuple[dict, torch.Tensor, torch.Tensor, torch.Tensor]:
    state = {"state_images": io[f"in{i}.state_images"], "modality": case["draws"][i]["modality"]}
    return state, io[f"in{i}.action"], io[f"in{i}.goal"], io[f"in{i}.sigma"]


# ---- names, shapes, counts ------------------------------------------------------------------


@pytest.mark.parametrize("name", CASES)
def test_state_dict_matches_upstream(built: dict[str, GCDenoiser], name: str) -> None:
    model = built[name]
    wrapper_ref = json.loads((MDTV / name / "state_dict.json").read_text())
    inner_ref = json.loads((MDTV / name / "state_dict_inner.json").read_text())
    assert _entries(model.state_dict()) == wrapper_ref  # keys, order, shapes, dtypes
    assert _entries(model.inner_model.state_dict()) == inner_ref
    assert len(wrapper_ref) == _case(name)["state_dict_entries"]


@pytest.mark.parametrize("name", CASES)
def test_param_count(built: dict[str, GCDenoiser], name: str) -> None:
    expected = _case(name)["param_count"]
    assert sum(p.numel() for p in built[name].parameters()) == expected
    if name == "calvin_paper":
        assert expected == 22_517_767


def test_constructor_accepts_exactly_upstream_kwargs() -> None:
    params = inspect.signature(MDTVTransformer.__init__).parameters
    names = set(params) - {"self"}
    case_kwargs = set(_case("small")["kwargs"])
    assert case_kwargs <= names
    # rotary_xpos is the one upstream argument the fixtures do not record.
    assert names - case_kwargs == {"rotary_xpos"}
    # Upstream defaults.
    assert params["goal_drop"].default == 0.1
    assert params["use_ada_conditioning"].default is False
    assert params["use_modality_encoder"].default is False
    assert params["use_mlp_goal"].default is False
    assert params["linear_output"].default is True
    assert params["obs_dim"].default is inspect.Parameter.empty


def test_structure(built: dict[str, GCDenoiser]) -> None:
    inner = built["calvin_paper"].inner_model
    assert isinstance(inner.encoder.blocks, nn.ModuleList)
    assert isinstance(inner.decoder.blocks, nn.ModuleList)
    assert len(inner.encoder.blocks) == 4 and len(inner.decoder.blocks) == 4
    assert all(isinstance(b, MDTVEncoderBlock) for b in inner.encoder.blocks)
    assert all(isinstance(b, MDTVDecoderBlock) for b in inner.decoder.blocks)


# ---- numbers --------------------------------------------------------------------------------


@pytest.mark.parametrize("i", [0, 1, 2])
def test_parity_with_upstream(small, i: int) -> None:
    model, io, case = small
    atol = case["atol"]
    state, action, goal, sigma = _draw(io, case, i)
    assert action.shape[0] == case["draws"][i]["batch"]
    with torch.no_grad():
        out = model(state, action, goal, sigma)
        inner_out = model.inner_model(state, io[f"inner_in{i}.action"], goal, sigma)
        _, _, c_in = model.get_scalings(sigma)
    assert out.shape == io[f"out{i}"].shape
    torch.testing.assert_close(out, io[f"out{i}"], atol=atol, rtol=0)
    torch.testing.assert_close(inner_out, io[f"inner_out{i}"], atol=atol, rtol=0)
    # The wrapper scales the action exactly as upstream does before calling the inner network.
    torch.testing.assert_close(action * c_in[:, None, None], io[f"inner_in{i}.action"])


def test_modality_routing_matters(small) -> None:
    """Swapping the modality must break parity, so the goal MLP choice is really checked."""
    model, io, case = small
    state, _action, goal, sigma = _draw(io, case, 1)  # recorded as "vis"
    with torch.no_grad():
        wrong = model.inner_model(
            {**state, "modality": "lang"}, io["inner_in1.action"], goal, sigma
        )
        missing = model.inner_model(
            {"state_images": state["state_images"]}, io["inner_in1.action"], goal, sigma
        )
    assert (wrong - io["inner_out1"]).abs().max() > 1e-2
    # No modality at all routes through goal_emb, like any non-"lang" value.
    torch.testing.assert_close(missing, io["inner_out1"], atol=case["atol"], rtol=0)


def test_encode_once_then_decode_equals_forward(small) -> None:
    model, io, case = small
    state, action, goal, sigma = _draw(io, case, 2)
    inner = model.inner_model
    with torch.no_grad():
        ctx = inner.encode(state, goal)
        assert ctx.shape == (action.shape[0], 4, inner.embed_dim)
        assert torch.equal(inner.decode(action, sigma, ctx), inner(state, action, goal, sigma))
        # One wrapper context serves several noise levels.
        ctx_w = model.encode(state, goal)
        for s in (sigma, sigma.flip(0), torch.full_like(sigma, 3.0)):
            assert torch.equal(
                model.denoise_encoded(action, s, ctx_w), model(state, action, goal, s)
            )


def test_goal_given_as_2d_or_per_frame(small) -> None:
    model, io, case = small
    state, action, goal, sigma = _draw(io, case, 0)
    with torch.no_grad():
        ref = model(state, action, goal, sigma)
        flat = model(state, action, goal[:, 0], sigma)  # (B, goal_dim)
        per_frame = model(state, action, goal.repeat(1, 3, 1) + torch.arange(3.0)[:, None], sigma)
        other = model(state, action, goal + 1.0, sigma)  # what frame 1's goal alone gives
    assert torch.equal(flat, ref)
    # The first of 3 per-frame goals is used. Not bit-equal: the goal embedding multiplies a
    # (B*3, D) matrix instead of (B, D), and the CPU GEMM picks another kernel (other summation
    # order) for that shape. 1e-6 is ~8 float32 ulps at |out| ~ 1.2 (seen: 1.2e-7), while using
    # another frame's goal moves the output by ~0.2, as `other` checks.
    torch.testing.assert_close(per_frame, ref, rtol=0, atol=1e-6)
    assert float((other - ref).abs().max()) > 1e-2


def test_uncond_zeroes_the_goal() -> None:
    model = _tiny().eval()
    state = {"state_images": torch.randn(2, 3, 16), "modality": "lang"}
    action, goal, sigma = torch.randn(2, 10, 7), torch.randn(2, 1, 12), torch.tensor([0.3, 2.0])
    with torch.no_grad():
        a = model(state, action, goal, sigma, uncond=True)
        b = model(state, action, torch.zeros_like(goal), sigma)
    assert torch.equal(a, b)


# ---- pruning-friendliness -------------------------------------------------------------------


def _tiny(**overrides) -> GCDenoiser:
    kwargs = {
        "obs_dim": 16,
        "goal_dim": 12,
        "device": "cpu",
        "n_obs_token": 3,
        "goal_conditioned": True,
        "action_dim": 7,
        "proprio_dim": 8,
        "embed_dim": 32,
        "embed_pdrob": 0.0,
        "attn_pdrop": 0.0,
        "resid_pdrop": 0.0,
        "mlp_pdrop": 0.0,
        "n_dec_layers": 3,
        "n_enc_layers": 3,
        "n_heads": 4,
        "goal_seq_len": 1,
        "obs_seq_len": 1,
        "action_seq_len": 10,
        "use_ada_conditioning": True,
        "use_modality_encoder": True,
        "use_mlp_goal": True,
    }
    kwargs.update(overrides)
    torch.manual_seed(1)
    return GCDenoiser(MDTVTransformer(**kwargs), sigma_data=0.5)


class _Bypass(nn.Module):
    """Generic identity bypass ``x + m * (block(x, ...) - x)``."""

    def __init__(self, block: nn.Module, m: float) -> None:
        super().__init__()
        self.block, self.m = block, m

    def forward(self, x: torch.Tensor, *args: torch.Tensor) -> torch.Tensor:
        return x + self.m * (self.block(x, *args) - x)


@pytest.mark.parametrize("group", ["encoder", "decoder"])
def test_shorter_block_list_equals_bypassed_block(group: str) -> None:
    model = _tiny().eval()
    state = {"state_images": torch.randn(2, 3, 16), "modality": "vis"}
    args = (torch.randn(2, 10, 7), torch.randn(2, 1, 12), torch.tensor([0.05, 7.0]))
    container = getattr(model.inner_model, group)
    blocks = list(container.blocks)
    with torch.no_grad():
        full = model(state, *args)
        container.blocks = nn.ModuleList([blocks[0], _Bypass(blocks[1], 1.0), blocks[2]])
        assert torch.allclose(model(state, *args), full, atol=1e-6)
        container.blocks = nn.ModuleList([blocks[0], _Bypass(blocks[1], 0.0), blocks[2]])
        bypassed = model(state, *args)
        container.blocks = nn.ModuleList([blocks[0], blocks[2]])  # block 1 physically removed
        pruned = model(state, *args)
        container.blocks = nn.ModuleList()  # even no block at all runs
        model(state, *args)
    assert torch.allclose(pruned, bypassed, atol=1e-6)
    assert not torch.allclose(pruned, full, atol=1e-3)


def test_optional_upstream_variants_build_and_run() -> None:
    state = {"state_images": torch.randn(2, 3, 16), "modality": "lang"}
    args = (torch.randn(2, 10, 7), torch.randn(2, 1, 12), torch.tensor([0.5, 1.5]))
    for overrides in (
        {"use_noise_encoder": True},
        {"use_modality_encoder": False, "use_mlp_goal": False},
        {"linear_output": False, "bias": True},
        {"goal_conditioned": False},
    ):
        model = _tiny(**overrides).eval()
        with torch.no_grad():
            assert model(state, *args).shape == (2, 10, 7), overrides
    keys = _tiny(use_noise_encoder=True).state_dict()
    assert not any("adaLN_zero" in k for k in keys)
    aliased = _tiny(use_modality_encoder=False).inner_model
    assert aliased.lang_emb is aliased.goal_emb  # upstream aliases them; both names in the keys
    assert "lang_emb.0.weight" in aliased.state_dict()


# ---- export ---------------------------------------------------------------------------------


class _FixedModality(nn.Module):
    def __init__(self, denoiser: GCDenoiser, modality: str) -> None:
        super().__init__()
        self.denoiser, self.modality = denoiser, modality

    def forward(self, images, action, goal, sigma):
        state = {"state_images": images, "modality": self.modality}
        return self.denoiser(state, action, goal, sigma)


@pytest.mark.slow
@pytest.mark.parametrize("modality", ["lang", "vis"])
def test_torch_export(modality: str) -> None:
    model = _FixedModality(_tiny().eval(), modality)
    args = (torch.randn(3, 3, 16), torch.randn(3, 10, 7), torch.randn(3, 1, 12),
            torch.tensor([0.01, 1.0, 60.0]))  # fmt: skip
    batch = torch.export.Dim("batch", min=2, max=64)
    ep = torch.export.export(
        model, args, dynamic_shapes=({0: batch}, {0: batch}, {0: batch}, {0: batch})
    )
    with torch.no_grad():
        ref = model(*args)
        torch.testing.assert_close(ep.module()(*args), ref)
        more = (torch.randn(5, 3, 16), torch.randn(5, 10, 7), torch.randn(5, 1, 12),
                torch.rand(5) + 0.1)  # fmt: skip
        torch.testing.assert_close(ep.module()(*more), model(*more))


# ---- bad inputs -----------------------------------------------------------------------------


def _good() -> tuple[dict, torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        {"state_images": torch.randn(2, 3, 16), "modality": "lang"},
        torch.randn(2, 10, 7),
        torch.randn(2, 1, 12),
        torch.tensor([0.5, 2.0]),
    )


@pytest.mark.parametrize(
    ("mutate", "exc", "match"),
    [
        (lambda s, a, g, t: ({"modality": "lang"}, a, g, t), KeyError, "state_images"),
        (lambda s, a, g, t: (s["state_images"], a, g, t), TypeError, "state"),
        (lambda s, a, g, t: ({**s, "modality": 1}, a, g, t), TypeError, "modality"),
        (lambda s, a, g, t: ({**s, "state_obs": torch.randn(2, 1, 8)}, a, g, t),
         UnsupportedOptionError, "state_obs"),
        (lambda s, a, g, t: (s, a, g, torch.tensor([0.5, 0.0])), ValueError, "sigma"),
        (lambda s, a, g, t: (s, a, g, torch.tensor([0.5, -1.0])), ValueError, "sigma"),
        (lambda s, a, g, t: (s, a, g, torch.tensor(0.5)), ValueError, r"sigma.*\(2\).*\(\)"),
        (lambda s, a, g, t: (s, a, g, torch.tensor([1, 2])), TypeError, "sigma"),
        (lambda s, a, g, t: (s, a[:, :5], g, t), ValueError, r"action.*\(2, 10, 7\).*\(2, 5, 7\)"),
        (lambda s, a, g, t: (s, a[:1], g, t[:1]), ValueError, "action"),
        (lambda s, a, g, t: (s, a, g[..., :4], t), ValueError, r"goal.*\(2, 1, 12\)"),
        (lambda s, a, g, t: (s, a, g[:, :, :, None], t), ValueError, "goal"),
        (lambda s, a, g, t: ({**s, "state_images": torch.randn(2, 4, 16)}, a, g, t),
         ValueError, r"state_images.*\(\*, 3, 16\).*\(2, 4, 16\)"),
        (lambda s, a, g, t: ({**s, "state_images": torch.randn(2, 3, 8)}, a, g, t),
         ValueError, "state_images"),
    ],
)  # fmt: skip
def test_bad_inputs_name_the_field(mutate, exc, match) -> None:
    model = _tiny().eval()
    with pytest.raises(exc, match=match), torch.no_grad():
        model(*mutate(*_good()))


def test_bad_context_names_the_field() -> None:
    model = _tiny().eval()
    state, action, goal, sigma = _good()
    ctx = model.encode(state, goal)
    with pytest.raises(ValueError, match="context"):
        model.denoise_encoded(action, sigma, ctx[..., :8])
    with pytest.raises(ValueError, match="action"):
        model.denoise_encoded(action, sigma, ctx[:1])  # batch mismatch


@pytest.mark.parametrize(
    ("overrides", "exc", "match"),
    [
        ({"use_rot_embed": True}, UnsupportedOptionError, "use_rot_embed"),
        ({"rotary_xpos": True}, UnsupportedOptionError, "rotary_xpos"),
        ({"n_heads": 5}, ValueError, "n_heads"),
        ({"embed_dim": 9, "n_heads": 3}, ValueError, "embed_dim"),
        ({"attn_pdrop": 1.5}, ValueError, "attn_pdrop"),
        ({"embed_dim": 32.0}, TypeError, "embed_dim"),
        ({"bias": "no"}, TypeError, "bias"),
        ({"n_enc_layers": -1}, ValueError, "n_enc_layers"),
        ({"not_an_upstream_arg": 1}, TypeError, "not_an_upstream_arg"),
    ],
)
def test_bad_constructor_args_name_the_field(overrides, exc, match) -> None:
    with pytest.raises(exc, match=match):
        _tiny(**overrides)


def test_unsupported_option_is_also_value_and_not_implemented_error() -> None:
    with pytest.raises(ValueError):
        _tiny(use_rot_embed=True)
    with pytest.raises(NotImplementedError):
        _tiny(use_rot_embed=True)


def test_wrapper_args() -> None:
    inner = _tiny().inner_model
    with pytest.raises(TypeError, match="inner_model"):
        GCDenoiser({"_target_": "MDTVTransformer"})  # a config, not the module
    with pytest.raises(ValueError, match="sigma_data"):
        GCDenoiser(inner, sigma_data=0.0)
    den = GCDenoiser(inner, sigma_data=0.5)
    sigma = torch.tensor([0.001, 0.5, 80.0])
    c_skip, c_out, c_in = den.get_scalings(sigma)
    assert c_skip.shape == c_out.shape == c_in.shape == sigma.shape
    torch.testing.assert_close(c_skip, 0.25 / (sigma**2 + 0.25))
    torch.testing.assert_close(c_out, sigma * 0.5 / (sigma**2 + 0.25).sqrt())
    torch.testing.assert_close(c_in, 1 / (sigma**2 + 0.25).sqrt())
