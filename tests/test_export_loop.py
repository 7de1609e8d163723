"""Loop export (issue #18 item 1): the K-step sampler as an ONNX ``Loop`` over one step graph.

* every sampler with a loop form gives the unrolled sampler's actions (ONNX Runtime vs torch,
  max abs err <= 1e-4), DDPM / stochastic DDIM / consistency with their step noise;
* the graph does not grow with the steps (one step's nodes whatever K), so a 100-step teacher
  exports in about the time of one step;
* MDT-V's once-per-chunk encoder runs once, before the loop (the body has no encoder);
* samplers without a loop form (multistep DPM-Solver++) and Core ML get clear errors.
"""

from __future__ import annotations

import onnx
import pytest
import torch

import policyprune as pp
from policyprune.adapters.dpt import TransformerForDiffusion
from policyprune.deploy.loop import run_loop
from policyprune.errors import InvalidValue
from policyprune.sampling import (
    ConsistencySampler,
    DDIMSampler,
    DDPMSampler,
    DPMSolverSampler,
)
from policyprune.sampling.schedules import DiscreteSchedule

TOL = 1e-4


@pytest.fixture(scope="module")
def dpt():
    torch.manual_seed(0)
    m = TransformerForDiffusion(
        2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2, n_head=2, n_emb=32, causal_attn=True
    ).eval()
    return m, pp.get_adapter(m), DiscreteSchedule.make(100, clip_sample=1.0)


SAMPLERS = {
    "ddpm-100": lambda m, a, s: DDPMSampler(m, a, s, 100),
    "ddim-4-positions-clipeps": lambda m, a, s: DDIMSampler(
        m, a, s, 4, clipped_eps=True, positions=[95, 70, 45, 20]
    ),
    "ddim-10-eta": lambda m, a, s: DDIMSampler(m, a, s, 10, eta=0.5),
    "cm-4": lambda m, a, s: ConsistencySampler(m, a, s, 4),
    "cm-1": lambda m, a, s: ConsistencySampler(m, a, s, 1),
    "cm-2-eps": lambda m, a, s: ConsistencySampler(m, a, s, 2, parameterization="epsilon"),
}


@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_torch_loop_form_is_the_sampler(dpt, name):
    sampler = SAMPLERS[name](*dpt)
    g = torch.Generator().manual_seed(1)
    cond = {"cond": torch.randn(3, 2, 4, generator=g)}
    noise = torch.randn(3, 8, 2, generator=g)
    steps = torch.randn(sampler.step_noise_shape(3), generator=g)
    with torch.no_grad():
        want = sampler(noise, cond, steps if sampler.needs_step_noise else None)
    got = run_loop(sampler, noise, cond, steps if sampler.needs_step_noise else None)
    assert torch.allclose(got, want, atol=1e-6), (got - want).abs().max()


@pytest.mark.parametrize("name", ["ddpm-100", "ddim-4-positions-clipeps", "cm-4", "cm-1"])
def test_loop_export_matches_torch_in_onnx_runtime(dpt, name, tmp_path):
    sampler = SAMPLERS[name](*dpt)
    result = pp.export(sampler, tmp_path / "loop.onnx", loop=True, parity_draws=2)
    assert result.parity.passed and result.parity.max_abs_err <= TOL
    unrolled_inputs = pp.deploy.SamplerGraph(sampler).input_names
    assert tuple(t.name for t in result.spec.inputs) == unrolled_inputs
    assert result.spec.ops.get("Loop") == 1


def _nodes(path) -> int:
    model = onnx.load(str(path))
    total = len(model.graph.node)
    for node in model.graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                total += len(attr.g.node)
    return total


def test_the_loop_graph_does_not_grow_with_the_steps(dpt, tmp_path):
    m, a, s = dpt
    sizes = {}
    for k in (2, 100):
        path = tmp_path / f"ddpm{k}.onnx"
        pp.export(DDPMSampler(m, a, s, k), path, loop=True, parity_draws=1)
        sizes[k] = _nodes(path)
    assert sizes[2] == sizes[100]
    unrolled = tmp_path / "unrolled.onnx"
    pp.export(DDPMSampler(m, a, s, 4), unrolled, parity_draws=1)
    assert _nodes(unrolled) > 2 * sizes[2] > 0  # 4 unrolled steps vs one step + the loop


def test_samplers_without_a_loop_form_and_core_ml_get_clear_errors(dpt, tmp_path):
    m, a, s = dpt
    with pytest.raises(InvalidValue, match="loop"):
        pp.export(DPMSolverSampler(m, a, s, 10), tmp_path / "dpm.onnx", loop=True)
    assert not (tmp_path / "dpm.onnx").exists()
    with pytest.raises(ValueError, match="ONNX only"):
        pp.export(DDPMSampler(m, a, s, 4), tmp_path / "x.mlpackage", "coreml", loop=True)
    with pytest.raises(TypeError, match="loop"):
        pp.export(DDPMSampler(m, a, s, 4), tmp_path / "x.onnx", loop="yes")


@pytest.mark.slow
def test_mdtv_encoder_runs_once_before_the_loop(tmp_path):
    from policyprune.adapters.mdtv.adapter import MDTVAdapter
    from policyprune.adapters.mdtv.presets import SMALL, build_denoiser
    from policyprune.bench.spec import build_sampler

    sampler = build_sampler(build_denoiser(SMALL, seed=0), MDTVAdapter(), "consistency", 4)
    result = pp.export(sampler, tmp_path / "mdtv.onnx", loop=True, parity_draws=2)
    assert result.parity.passed and result.parity.max_abs_err <= TOL
    model = onnx.load(str(tmp_path / "mdtv.onnx"))
    (loop,) = [n for n in model.graph.node if n.op_type == "Loop"]
    outer = [n for n in model.graph.node if n.op_type != "Loop"]
    body = loop.attribute[0].g.node
    # the encoder's matmuls are outside the loop; the body holds the decoder's only
    outer_mm = sum(n.op_type in ("MatMul", "Gemm") for n in outer)
    assert outer_mm > 0 and all(
        n.name.startswith("step/") or n.op_type in ("Gather", "Identity") for n in body
    )


@pytest.mark.slow
def test_cli_exports_the_100_step_teacher_as_a_loop(tmp_path, capsys):
    from policyprune.cli import main

    out = tmp_path / "teacher.onnx"
    args = ["export", "dp-t-lowdim", "--sampler", "ddpm", "--nfe", "100", "--loop"]
    assert main([*args, "--out", str(out), "--draws", "1"]) == 0
    printed = capsys.readouterr().out
    assert "NFE 100" in printed and "Loop 1" in printed and "parity" in printed
    model = onnx.load(str(out))
    (loop,) = [n for n in model.graph.node if n.op_type == "Loop"]
    trips = next(i for i in model.graph.initializer if i.name == loop.input[0])
    assert onnx.numpy_helper.to_array(trips) == 100


@pytest.mark.slow
@pytest.mark.parametrize("name", ["InlineDiT", "TransformerEncoderPolicy"])
def test_loop_export_of_models_we_did_not_write(name, tmp_path):
    """The generic path: a self-written inline-attention DiT and an ``nn.TransformerEncoder``
    stack (tests/policy_stand_ins.py) with only example inputs, 100-step DDPM and 4-step DDIM."""
    import policy_stand_ins

    from policyprune.inputs import with_example_inputs

    torch.manual_seed(0)
    m = getattr(policy_stand_ins, name)(depth=4, dim=16, action=3, obs=5).eval()
    inp = policy_stand_ins.example(batch=2, horizon=8, action=3, obs=5)
    adapter = with_example_inputs(pp.get_adapter(m), inp)
    schedule = DiscreteSchedule.make(100, clip_sample=1.0)
    for sampler in (
        DDPMSampler(m, adapter, schedule, 100),
        DDIMSampler(m, adapter, schedule, 4, clipped_eps=True),
    ):
        r = pp.export(sampler, tmp_path / "g.onnx", cond=inp.cond, loop=True, parity_draws=2)
        assert r.parity.passed and r.parity.max_abs_err <= TOL
        assert r.spec.ops.get("Loop") == 1 and r.nfe == sampler.nfe
