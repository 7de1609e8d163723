"""The built-in MDT-V and MoDE presets: paper configs (fixtures), EDM teacher, labelled stand-in
encoders whose outputs are the denoisers' conditioning, the MDT-V encoder hoisted out of the
loop (once per chunk), and ``policyprune analyze`` running on both."""

from __future__ import annotations

import json

import pytest
import torch

from conftest import upstream_case
from policyprune.adapter import Adapter
from policyprune.adapters.mdtv import presets as mdtv_presets
from policyprune.adapters.mdtv.adapter import MDTVAdapter
from policyprune.adapters.mode import presets as mode_presets
from policyprune.cli import discover_presets, main


@pytest.mark.parametrize(
    ("kwargs", "family", "case"),
    [
        (mdtv_presets.CALVIN, "mdtv", "calvin_paper"),
        (mdtv_presets.SMALL, "mdtv", "small"),
        (mode_presets.CALVIN, "mode", "calvin_paper"),
        (mode_presets.SMALL, "mode", "small"),
    ],
)
def test_kwargs_are_the_fixture_configs(kwargs, family, case):
    data = upstream_case(family, case)
    assert kwargs == data["kwargs"]
    assert data["wrapper"]["kwargs"] == {"sigma_data": 0.5}


def test_discovery():
    found = discover_presets()
    assert found["mdt-v"][0] == "mdtv" and found["mode"][0] == "mode"


def check_teacher(spec) -> None:
    assert spec.network_calls == 10 and spec.sampler_kind == "EDMSampler"
    sched = spec.sampler.schedule
    sigmas = sched.sigmas[1:]  # sigmas[0] is the clean end, 0
    assert float(sigmas.min()) == pytest.approx(0.001) and float(sigmas.max()) == pytest.approx(80)
    assert sched.sigma_data == 0.5 and spec.policy.sigma_data == 0.5
    assert any("random weights" in n for n in spec.notes)
    assert any("stand-in" in n for n in spec.notes)
    assert all("stand-in" in c.name for c in spec.encoders)


# ---- MDT-V ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mdtv_spec():
    return mdtv_presets.PRESETS["mdt-v"]()


@pytest.mark.slow
def test_mdtv_components_params_and_encoder_outputs(mdtv_spec):
    spec = mdtv_spec
    check_teacher(spec)
    assert (
        sum(p.numel() for p in spec.policy.parameters())
        == upstream_case("mdtv", "calvin_paper")["param_count"]
    )  # Table 1: DT 22.52 M
    names = [c.name for c in spec.components()]
    assert names == [
        "image encoder (Voltron stand-in)",
        "goal encoder (CLIP text stand-in)",
        "condition encoder (prepare_condition)",
        "denoiser",
    ]
    image, goal = spec.encoders
    assert 20e6 < sum(p.numel() for p in image.graph.parameters()) < 25e6  # ViT-S/16 + pooling
    assert 63e6 < sum(p.numel() for p in goal.graph.parameters()) < 64e6  # CLIP text tower
    cond = spec.adapter.example_inputs(spec.policy, batch=2).cond
    with torch.no_grad():
        states = image.graph(*image.graph.example_inputs(2).values())
        goals = goal.graph(*goal.graph.example_inputs(2).values())
        assert tuple(image.graph.example_inputs(2)["images"].shape) == (2, 2, 3, 224, 224)
        assert states.shape == cond["state_images"].shape == (2, 3, 384)
        assert goals.shape == cond["goal"].shape == (2, 1, 512)
        # The stand-ins' outputs drive the denoiser's sampler.
        out = spec.sampler.sample({"state_images": states, "goal": goals, "modality": "lang"})
    assert out.shape == (2, 10, 7) and torch.isfinite(out).all()


class PlainMDTVAdapter(MDTVAdapter):
    prepare_condition = Adapter.prepare_condition
    denoise_prepared = Adapter.denoise_prepared


def test_mdtv_sampler_encodes_once_per_chunk(mdtv_spec):
    spec = mdtv_spec
    encoder = spec.policy.inner_model.encoder
    calls = []
    handle = encoder.register_forward_hook(lambda *_: calls.append(1))
    try:
        cond = spec.condition()
        with torch.no_grad():
            spec.sampler.sample(cond, generator=torch.Generator().manual_seed(0))
            assert len(calls) == 1  # 10 denoiser calls, one encoder call
            calls.clear()
            plain = spec.with_sampler("edm", 10)
            plain.sampler.adapter = PlainMDTVAdapter()
            plain.sampler.sample(cond, generator=torch.Generator().manual_seed(0))
            assert len(calls) == plain.network_calls == 10  # the plain forward encodes every step
    finally:
        handle.remove()
    prep, den = spec.components()[-2:]
    assert (prep.role, prep.calls, den.calls) == ("prepare", 1, 10)


@pytest.mark.slow
def test_analyze_mdtv_cli(tmp_path):
    out = tmp_path / "mdtv.json"
    args = ["analyze", "mdt-v", "--backend", "torch", "--repeats", "2", "--warmup", "0"]
    assert main([*args, "--json", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    comps = {c["name"]: c for c in doc["components"]}
    assert comps["condition encoder (prepare_condition)"]["calls"] == 1
    assert comps["denoiser"]["calls"] == 10
    assert all(c["latency_ms"]["torch"] > 0 for c in doc["components"])


# ---- MoDE (paper config: 685.9 M params, ~10-20 s to build on 2 cores, so `slow`) ----------
@pytest.fixture(scope="module")
def mode_spec():
    return mode_presets.PRESETS["mode"]()


@pytest.mark.slow
def test_mode_components_params_and_encoder_outputs(mode_spec):
    spec = mode_spec
    check_teacher(spec)
    total = sum(p.numel() for p in spec.policy.parameters())
    assert total == upstream_case("mode", "calvin_paper")["param_count"]
    comps = spec.components()
    assert [c.name for c in comps] == [
        "image encoder (ResNet-50 stand-in)",
        "goal encoder (CLIP text stand-in)",
        "denoiser",
    ]  # MoDE hoists nothing: its routers and blocks read sigma
    inner = spec.policy.inner_model
    expert = sum(p.numel() for p in inner.blocks[0].experts["expert_0"].parameters())
    active = total - 12 * (4 - 2) * expert - inner.gripper_embed.weight.numel()
    assert comps[-1].active_params == spec.adapter.active_parameters(spec.policy) == active
    image = comps[0]
    assert 2 * 23.4e6 < sum(p.numel() for p in image.graph.parameters()) < 2 * 23.6e6
    cond = spec.adapter.example_inputs(spec.policy, batch=1).cond
    with torch.no_grad():
        states = image.graph(*image.graph.example_inputs(1).values())
    assert states.shape == cond["state_images"].shape == (1, 2, 2048)


@pytest.mark.slow
def test_analyze_mode_cli(mode_spec, tmp_path, monkeypatch):
    # The smallest run: 1-step consistency sampler, one timed call per graph (the full
    # 10-step EDM analyze takes about a minute on 2 cores: 685.9 M params per call).
    monkeypatch.setitem(mode_presets.PRESETS, "mode", lambda batch=1: mode_spec)
    out = tmp_path / "mode.json"
    args = ["analyze", "mode", "--backend", "torch", "--nfe", "1", "--repeats", "1"]
    assert main([*args, "--warmup", "0", "--budget", "0.1", "--json", str(out), "--quiet"]) == 0
    doc = json.loads(out.read_text())
    den = next(c for c in doc["components"] if c["name"] == "denoiser")
    assert den["active_params"] == mode_spec.adapter.active_parameters(mode_spec.policy)
    assert den["active_params"] < den["params"] and den["calls"] == 1
