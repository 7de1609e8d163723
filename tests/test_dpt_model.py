"""Tests of the DP-T re-implementation against the upstream reference fixtures and its contracts.

The fixtures (``tests/fixtures/upstream/dpt/<case>/``, committed) hold the upstream state_dict
layout of each case and, for the small ones, random weights plus inputs/outputs of three draws made
with the upstream code. The cases are listed here, so a missing fixture fails its test.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch
from torch import nn

from conftest import UPSTREAM
from policyprune.adapters.dpt.model import SinusoidalPosEmb, TransformerForDiffusion

DPT_DIR = UPSTREAM / "dpt"
# Every case, named (not globbed): a case missing from the fixtures fails instead of vanishing.
PAPER_CASES = ["pusht_image_paper", "pusht_lowdim_paper"]
SMALL_CASES = ["small_causal", "small_cond_encoder"]  # these also hold weights and io draws
PAPER_PARAM_COUNTS = {"pusht_lowdim_paper": 8_965_122, "pusht_image_paper": 8_975_362}

# Small config used by the fixture-free tests (same shape family as dpt/small_causal).
SMALL = {
    "input_dim": 2,
    "output_dim": 3,
    "horizon": 8,
    "n_obs_steps": 2,
    "cond_dim": 10,
    "n_layer": 3,
    "n_head": 4,
    "n_emb": 32,
    "p_drop_emb": 0.0,
    "p_drop_attn": 0.0,
    "causal_attn": True,
    "time_as_cond": True,
    "obs_as_cond": True,
    "n_cond_layers": 0,
}


# ---- helpers ----------------------------------------------------------------------------------
def _case_dirs() -> list:
    return [pytest.param(DPT_DIR / name, id=name) for name in PAPER_CASES + SMALL_CASES]


def _small_case_dirs() -> list:
    return [pytest.param(DPT_DIR / name, id=name) for name in SMALL_CASES]


def _case(d: Path) -> dict[str, Any]:
    return json.loads((d / "case.json").read_text())


def _loaded(d: Path) -> tuple[TransformerForDiffusion, dict[str, torch.Tensor]]:
    """The case's model with its fixture weights (strict), in eval mode, and its io tensors."""
    from safetensors.torch import load_file

    model = TransformerForDiffusion(**_case(d)["kwargs"])
    model.load_state_dict(load_file(d / "weights.safetensors"), strict=True)
    return model.eval(), load_file(d / "io.safetensors")


def _draw(io: dict[str, torch.Tensor], i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return io[f"in{i}.sample"], io[f"in{i}.timestep"], io[f"in{i}.cond"]


def _randomize(model: nn.Module, seed: int = 0) -> nn.Module:
    """Redraw every float parameter (as the fixtures do) so no weight is trivially 0 or 1."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.numel() == 0:
                continue
            if p.ndim >= 2 and "pos_emb" not in name:
                p.copy_(torch.randn(p.shape, generator=g) / p.shape[-1] ** 0.5)
            elif "pos_emb" in name:
                p.copy_(0.5 * torch.randn(p.shape, generator=g))
            elif name.endswith("weight") and ("norm" in name or name.startswith("ln_f")):
                p.copy_(1 + 0.2 * torch.randn(p.shape, generator=g))
            else:
                p.copy_(0.1 * torch.randn(p.shape, generator=g))
    return model


def _small(**overrides: Any) -> TransformerForDiffusion:
    return _randomize(TransformerForDiffusion(**{**SMALL, **overrides})).eval()


def _inputs(
    model: TransformerForDiffusion, batch: int = 3, seed: int = 1
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    g = torch.Generator().manual_seed(seed)
    sample = torch.randn(batch, model.horizon, model.input_dim, generator=g)
    t = torch.randint(0, 100, (batch,), generator=g)
    cond = None
    if model.obs_as_cond:
        cond = torch.randn(batch, model.n_obs_steps, model.cond_dim, generator=g)
    return sample, t, cond


# ---- fixtures: names, shapes, counts ----------------------------------------------------------
@pytest.mark.parametrize("case_dir", _case_dirs())
def test_state_dict_layout_matches_upstream(case_dir: Path) -> None:
    case = _case(case_dir)
    model = TransformerForDiffusion(**case["kwargs"])
    got = [
        [k, list(v.shape), str(v.dtype).removeprefix("torch.")]
        for k, v in model.state_dict().items()
    ]
    expected = json.loads((case_dir / "state_dict.json").read_text())
    assert [e[0] for e in got] == [e[0] for e in expected]  # keys and order first: clearer diff
    assert got == expected
    assert len(got) == case["state_dict_entries"]


@pytest.mark.parametrize("case_dir", _case_dirs())
def test_param_count_matches_upstream(case_dir: Path) -> None:
    case = _case(case_dir)
    model = TransformerForDiffusion(**case["kwargs"])
    count = sum(p.numel() for p in model.parameters())
    assert count == case["param_count"]
    if case_dir.name in PAPER_PARAM_COUNTS:
        assert count == PAPER_PARAM_COUNTS[case_dir.name]


# ---- fixtures: numbers ------------------------------------------------------------------------
@pytest.mark.parametrize("case_dir", _small_case_dirs())
def test_outputs_match_upstream(case_dir: Path) -> None:
    model, io = _loaded(case_dir)
    atol = _case(case_dir)["atol"]
    with torch.no_grad():
        for i in range(3):
            sample, t, cond = _draw(io, i)
            out = model(sample, t, cond)
            ref = io[f"out{i}"]
            assert out.shape == ref.shape
            err = (out - ref).abs().max().item()
            assert err <= atol, f"draw {i}: max abs error {err:.3g} > atol {atol}"


@pytest.mark.parametrize("case_dir", _small_case_dirs())
def test_python_int_timestep_equals_0d_tensor(case_dir: Path) -> None:
    model, io = _loaded(case_dir)
    sample, t, cond = _draw(io, 0)
    assert t.ndim == 0
    with torch.no_grad():
        from_tensor = model(sample, t, cond)
        from_int = model(sample, int(t), cond)
        from_batch = model(sample, t.expand(sample.shape[0]).clone(), cond)
    torch.testing.assert_close(from_int, from_tensor, rtol=0, atol=0)
    torch.testing.assert_close(from_batch, from_tensor, rtol=0, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize("case_dir", _small_case_dirs())
def test_torch_export_matches_eager(case_dir: Path) -> None:
    model, io = _loaded(case_dir)
    # Draw 0 has a 0-d timestep, draw 1 a (B,) one; the program of draw 1 also serves draw 2.
    for traced, checked in ((0, [0]), (1, [1, 2])):
        exported = torch.export.export(model, _draw(io, traced)).module()
        for i in checked:
            args = _draw(io, i)
            with torch.no_grad():
                eager = model(*args)
            got = exported(*args)
            torch.testing.assert_close(got, eager, rtol=0, atol=1e-5)
            torch.testing.assert_close(got, io[f"out{i}"], rtol=0, atol=_case(case_dir)["atol"])


@pytest.mark.slow
def test_torch_export_dynamic_batch_and_encoder_only() -> None:
    batch = torch.export.Dim("batch", min=1, max=64)
    for model in (_small(), _small(cond_dim=0, time_as_cond=False, obs_as_cond=False)):
        sample, t, cond = _inputs(model, batch=3)
        shapes = ({0: batch}, {0: batch}, None if cond is None else {0: batch})
        exported = torch.export.export(model, (sample, t, cond), dynamic_shapes=shapes)
        sample5, t5, cond5 = _inputs(model, batch=5, seed=7)
        with torch.no_grad():
            ref = model(sample5, t5, cond5)
        torch.testing.assert_close(exported.module()(sample5, t5, cond5), ref, rtol=0, atol=1e-5)


# ---- time embedding and timesteps -------------------------------------------------------------
def test_sinusoidal_embedding_sin_half_first() -> None:
    emb = SinusoidalPosEmb(8)(torch.tensor([0.0, 2.0]))
    freqs = torch.tensor([10000.0 ** (-i / 3) for i in range(4)])
    expected = torch.cat([torch.sin(2.0 * freqs), torch.cos(2.0 * freqs)])
    torch.testing.assert_close(emb[0], torch.tensor([0.0] * 4 + [1.0] * 4))
    torch.testing.assert_close(emb[1], expected)


def test_float_timesteps_are_not_truncated() -> None:
    model = _small()
    sample, _, cond = _inputs(model)
    with torch.no_grad():
        at3 = model(sample, torch.tensor([3, 3, 3]), cond)
        at3f = model(sample, 3.0, cond)
        at3ft = model(sample, torch.tensor(3.0, dtype=torch.float64), cond)
        at25 = model(sample, 2.5, cond)
        at2 = model(sample, 2, cond)
    torch.testing.assert_close(at3f, at3, rtol=0, atol=0)
    torch.testing.assert_close(at3ft, at3, rtol=0, atol=0)
    assert not torch.allclose(at25, at2) and not torch.allclose(at25, at3)


# ---- masks and layouts ------------------------------------------------------------------------
def test_causal_masks_hide_the_future() -> None:
    model = _small()
    sample, t, cond = _inputs(model)
    with torch.no_grad():
        base = model(sample, t, cond)
        later = sample.clone()
        later[:, 5:] += 1.0  # change actions 5.. only
        out = model(later, t, cond)
        assert torch.equal(out[:, :5], base[:, :5]) and not torch.allclose(out[:, 5:], base[:, 5:])
        obs = cond.clone()
        obs[:, 1] += 1.0  # 2nd observation = condition token 2: action 0 may not see it
        out = model(sample, t, obs)
        assert torch.equal(out[:, 0], base[:, 0]) and not torch.allclose(out[:, 1:], base[:, 1:])
        # A shorter chunk gives the leading outputs of the full one (masks are sliced).
        short = model(sample[:, :4], t, cond)
    torch.testing.assert_close(short, base[:, :4], rtol=0, atol=1e-5)


def test_mask_buffers_match_upstream_convention() -> None:
    model = TransformerForDiffusion(**SMALL)
    inf = float("-inf")
    assert model.mask[0, 1] == inf and model.mask[1, 0] == 0 and model.mask.diagonal().eq(0).all()
    # memory row t allows condition tokens s <= t + 1 (token 0 is the time step).
    assert model.memory_mask.shape == (8, 3)
    assert model.memory_mask[0].tolist() == [0.0, 0.0, inf]
    assert model.memory_mask[1:].eq(0).all()
    assert TransformerForDiffusion(**{**SMALL, "causal_attn": False}).mask is None


@pytest.mark.parametrize(
    "overrides, keys_absent, encoder_only",
    [
        ({"cond_dim": 0, "obs_as_cond": False}, {"cond_obs_emb.weight", "memory_mask"}, False),
        ({"cond_dim": 0, "obs_as_cond": False, "time_as_cond": False}, {"cond_pos_emb"}, True),
        ({"n_cond_layers": 2, "causal_attn": False}, {"mask", "encoder.0.weight"}, False),
    ],
    ids=["time-only", "encoder-only", "cond-encoder"],
)
def test_other_layouts_run(overrides: dict, keys_absent: set[str], encoder_only: bool) -> None:
    model = _small(**overrides)
    assert model.encoder_only is encoder_only
    assert not keys_absent & set(model.state_dict())
    sample, t, cond = _inputs(model)
    with torch.no_grad():
        out = model(sample, t, cond)
    assert out.shape == (3, 8, 3) and torch.isfinite(out).all()
    if encoder_only:
        assert model.decoder is None and model.pos_emb.shape == (1, 9, 32)
        assert model.n_layer == len(model.encoder.layers) == SMALL["n_layer"]


# ---- depth pruning ----------------------------------------------------------------------------
def _keep_layers(stack: nn.Module, keep: list[int]) -> None:
    stack.layers = nn.ModuleList([stack.layers[i] for i in keep])
    stack.num_layers = len(keep)


def _renumbered(state: dict[str, torch.Tensor], prefix: str, keep: list[int]) -> dict:
    """``state`` with the kept ``prefix.<i>.`` blocks renumbered 0.. and the others dropped."""
    out = {}
    for key, value in state.items():
        if key.startswith(prefix):
            idx, rest = key[len(prefix) :].split(".", 1)
            if int(idx) in keep:
                out[f"{prefix}{keep.index(int(idx))}.{rest}"] = value
        else:
            out[key] = value
    return out


@pytest.mark.parametrize(
    "overrides, stack_name, n_layers, keep",
    [
        ({}, "decoder", 3, [0, 2]),
        ({"n_cond_layers": 3, "causal_attn": False}, "encoder", 3, [1]),
        ({"cond_dim": 0, "obs_as_cond": False, "time_as_cond": False}, "encoder", 3, [0, 2]),
    ],
    ids=["decoder", "cond-encoder", "encoder-only"],
)
def test_truncated_layers_equal_a_shallower_model(
    overrides: dict, stack_name: str, n_layers: int, keep: list[int]
) -> None:
    model = _small(**overrides)
    sample, t, cond = _inputs(model)
    with torch.no_grad():
        full = model(sample, t, cond)
    state = model.state_dict()
    _keep_layers(getattr(model, stack_name), keep)
    depth_kw = "n_layer" if stack_name == "decoder" or model.encoder_only else "n_cond_layers"
    shallow = TransformerForDiffusion(**{**SMALL, **overrides, depth_kw: len(keep)}).eval()
    shallow.load_state_dict(_renumbered(state, f"{stack_name}.layers.", keep), strict=True)
    assert list(shallow.state_dict()) == list(model.state_dict())
    with torch.no_grad():
        pruned = model(sample, t, cond)
        ref = shallow(sample, t, cond)
    torch.testing.assert_close(pruned, ref, rtol=0, atol=0)
    assert not torch.allclose(pruned, full)  # the removed blocks did matter


def test_all_decoder_layers_removed_is_identity_trunk() -> None:
    model = _small()
    _keep_layers(model.decoder, [])
    sample, t, cond = _inputs(model)
    with torch.no_grad():
        out = model(sample, t, cond)
        h = model.input_emb(sample) + model.pos_emb
        ref = model.head(model.ln_f(h))
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-6)


# ---- optimiser groups -------------------------------------------------------------------------
def test_optim_groups_cover_every_parameter_once() -> None:
    model = TransformerForDiffusion(**{**SMALL, "n_cond_layers": 1})
    decay, no_decay = model.get_optim_groups(weight_decay=0.5)
    assert decay["weight_decay"] == 0.5 and no_decay["weight_decay"] == 0.0
    ids = [id(p) for g in (decay, no_decay) for p in g["params"]]
    assert sorted(ids) == sorted(id(p) for p in model.parameters())
    assert any(p is model.decoder.layers[0].self_attn.in_proj_weight for p in decay["params"])
    for p in (model.pos_emb, model._dummy_variable, model.ln_f.weight, model.head.bias):
        assert any(p is q for q in no_decay["params"])
    assert isinstance(model.configure_optimizers(), torch.optim.AdamW)


# ---- argument validation ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides, exc, field",
    [
        ({"n_emb": 30, "n_head": 4}, ValueError, "n_emb"),
        ({"n_emb": 33, "n_head": 3}, ValueError, "n_emb"),
        ({"horizon": -1}, ValueError, "horizon"),
        ({"input_dim": 0}, ValueError, "input_dim"),
        ({"cond_dim": -2}, ValueError, "cond_dim"),
        ({"n_layer": 0}, ValueError, "n_layer"),
        ({"n_cond_layers": -1}, ValueError, "n_cond_layers"),
        ({"n_obs_steps": 0}, ValueError, "n_obs_steps"),
        ({"p_drop_attn": 1.5}, ValueError, "p_drop_attn"),
        ({"horizon": 8.0}, TypeError, "horizon"),
        ({"n_head": "4"}, TypeError, "n_head"),
        ({"output_dim": True}, TypeError, "output_dim"),
        ({"causal_attn": 1}, TypeError, "causal_attn"),
        ({"p_drop_emb": "0.1"}, TypeError, "p_drop_emb"),
        ({"time_as_cond": False}, ValueError, "time_as_cond"),
    ],
)
def test_bad_kwargs_raise_with_field_name(overrides: dict, exc: type, field: str) -> None:
    with pytest.raises(exc, match=field):
        TransformerForDiffusion(**{**SMALL, **overrides})


def test_obs_as_cond_without_cond_dim_warns() -> None:
    with pytest.warns(UserWarning, match="obs_as_cond"):
        model = TransformerForDiffusion(**{**SMALL, "cond_dim": 0})
    assert model.obs_as_cond is False


@pytest.mark.parametrize(
    "change, exc, field",
    [
        ({"sample": torch.zeros(3, 8)}, ValueError, "sample"),
        ({"sample": torch.zeros(3, 8, 5)}, ValueError, "sample"),
        ({"sample": torch.zeros(3, 9, 2)}, ValueError, "sample"),
        ({"sample": [[0.0]]}, TypeError, "sample"),
        ({"sample": torch.zeros(3, 8, 2, dtype=torch.long)}, TypeError, "sample"),
        ({"cond": None}, TypeError, "cond"),
        ({"cond": torch.zeros(3, 2, 7)}, ValueError, "cond"),
        ({"cond": torch.zeros(2, 2, 10)}, ValueError, "cond"),
        ({"cond": torch.zeros(3, 3, 10)}, ValueError, "cond"),
        ({"timestep": torch.zeros(2, dtype=torch.long)}, ValueError, "timestep"),
        ({"timestep": torch.zeros(3, 1, dtype=torch.long)}, ValueError, "timestep"),
        ({"timestep": "5"}, TypeError, "timestep"),
        ({"timestep": True}, TypeError, "timestep"),
    ],
)
def test_bad_inputs_raise_with_argument_name(change: dict, exc: type, field: str) -> None:
    model = TransformerForDiffusion(**SMALL).eval()
    args = {"sample": torch.zeros(3, 8, 2), "timestep": torch.zeros(3, dtype=torch.long)}
    args["cond"] = torch.zeros(3, 2, 10)
    args.update(change)
    with pytest.raises(exc, match=field):
        model(**args)


def test_cond_given_to_unconditioned_model_raises() -> None:
    model = TransformerForDiffusion(**{**SMALL, "cond_dim": 0, "obs_as_cond": False})
    with pytest.raises(ValueError, match="cond"):
        model(torch.zeros(1, 8, 2), 0, torch.zeros(1, 2, 10))


def test_every_vendored_dpt_case_is_tested() -> None:
    """The fixture folder holds exactly the listed cases: no untested data, none missing."""
    assert sorted(p.name for p in DPT_DIR.iterdir()) == sorted(PAPER_CASES + SMALL_CASES)
