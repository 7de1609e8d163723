"""Whole-sampler ONNX export: parity with torch (NFE 1, 4, pruned), dynamic batch, atomicity."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import policyprune as pp
from conftest import tiny_dpt
from policyprune.deploy import ExportError, ParityError, SamplerGraph, export, export_onnx
from policyprune.deploy.onnx import ort_session, run_session
from policyprune.deploy.wrap import TensorCall
from policyprune.sampling import ConsistencySampler, DDIMSampler, DDPMSampler
from policyprune.sampling.schedules import DiscreteSchedule


def consistency(m, nfe):
    return ConsistencySampler(m, pp.get_adapter(m), DiscreteSchedule.make(100), nfe=nfe)


@pytest.fixture(scope="module")
def nfe4(tmp_path_factory):
    m = tiny_dpt(2, seed=3)
    path = tmp_path_factory.mktemp("onnx") / "dpt_nfe4.onnx"
    return m, consistency(m, 4), export(consistency(m, 4), path)


def test_sampler_graph_inputs_follow_the_sampler():
    m = tiny_dpt(1)
    g4 = SamplerGraph(consistency(m, 4))
    assert g4.input_names == ("cond", "noise", "step_noise")
    assert g4.batch_axes == {"cond": 0, "noise": 0, "step_noise": 1}  # (K-1, B, T, A)
    assert tuple(g4.example_inputs(3)["step_noise"].shape) == (3, 3, 8, 2)
    assert SamplerGraph(consistency(m, 1)).input_names == ("cond", "noise")  # no empty input
    assert SamplerGraph(
        DDIMSampler(m, pp.get_adapter(m), DiscreteSchedule.make(100), nfe=3)
    ).input_names == ("cond", "noise")
    assert (
        "step_noise"
        in SamplerGraph(
            DDPMSampler(m, pp.get_adapter(m), DiscreteSchedule.make(100), nfe=3)
        ).input_names
    )


@pytest.mark.slow
def test_nfe4_parity_dynamic_batch_and_single_file(nfe4):
    _, sampler, result = nfe4
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4
    assert result.parity.batches == (1, 3) and result.nfe == 4
    names = [(t.name, t.dtype, t.shape) for t in result.spec.inputs]
    assert names == [
        ("cond", "float32", ("batch", 2, 10)),
        ("noise", "float32", ("batch", 8, 2)),
        ("step_noise", "float32", (3, "batch", 8, 2)),
    ]
    assert [t.name for t in result.spec.outputs] == ["action"]
    assert result.spec.size_bytes < 2**31 and result.spec.ops.get("MatMul", 0) > 0
    # One self-contained file (no external data), valid, and the temp files are gone.
    assert sorted(p.name for p in result.path.parent.iterdir()) == ["dpt_nfe4.onnx"]
    import onnx  # here, not at module level: its import takes ~1.5 s of test collection

    onnx.checker.check_model(str(result.path))
    # The batch axis is really dynamic: the same session runs batch 1 and 3 against torch.
    session = ort_session(result.path, threads=1)
    graph = SamplerGraph(sampler)
    for batch in (1, 3):
        inputs = graph.example_inputs(batch, torch.Generator().manual_seed(batch))
        with torch.no_grad():
            ref = sampler.eval()(inputs["noise"], {"cond": inputs["cond"]}, inputs["step_noise"])
        out = run_session(session, inputs)[0]
        assert out.shape == (batch, 8, 2)
        np.testing.assert_allclose(out, ref.numpy(), atol=1e-4, rtol=0)


@pytest.mark.slow
def test_nfe1_parity(tmp_path):
    result = export(consistency(tiny_dpt(2, seed=5), 1), tmp_path / "nfe1.onnx", parity_draws=2)
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4
    assert [t.name for t in result.spec.inputs] == ["cond", "noise"]


@pytest.mark.slow
@pytest.mark.parametrize("sampler_cls", [DDIMSampler, DDPMSampler])
def test_teacher_samplers_export_with_parity(tmp_path, sampler_cls):
    # Regression: an int-position schedule lookup used to trace as a data-dependent scalar
    # whose sqrt has no ONNX lowering (DispatchError: _sym_sqrt), so no DDPM-family teacher
    # sampler could be exported. clip_sample=1.0 as DP-T's teachers sample.
    m = tiny_dpt(2, seed=6)
    schedule = DiscreteSchedule.make(100, "squaredcos_cap_v2", clip_sample=1.0)
    sampler = sampler_cls(m, pp.get_adapter(m), schedule, nfe=3)
    result = export(sampler, tmp_path / "teacher.onnx", parity_draws=2)
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4
    # the exporter's per-node debug metadata (stack traces) is stripped from the file
    import onnx

    model = onnx.load(str(tmp_path / "teacher.onnx"))
    assert not any(len(n.metadata_props) for n in model.graph.node)


@pytest.mark.slow
def test_pruned_model_parity(tmp_path):
    m = tiny_dpt(4, seed=7).eval()
    pruned = pp.apply_prune(m, pp.selection_result(m, "1:2"))
    assert len(pruned.decoder.layers) == 2
    result = export(consistency(pruned, 2), tmp_path / "pruned.onnx", parity_draws=2)
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4


def test_parity_failure_raises_and_leaves_no_file(tmp_path, monkeypatch):
    from policyprune.deploy import api

    real = api.run_session

    def off_by_one(session, feeds, names=None):
        return [x + 1.0 for x in real(session, feeds, names)]

    monkeypatch.setattr(api, "run_session", off_by_one)
    with pytest.raises(ParityError, match="exceeds the tolerance"):
        export(consistency(tiny_dpt(1), 1), tmp_path / "bad.onnx", parity_draws=1)
    assert list(tmp_path.iterdir()) == []


def test_graph_that_onnx_runtime_cannot_load_is_an_export_error_and_leaves_no_file(
    tmp_path, monkeypatch
):
    # diffusers' PixArt meets this for real (tests/test_generic_end_to_end.py, slow): the graph
    # converts, ORT refuses it at load; its pybind error must not escape unexplained
    from policyprune.deploy import api

    class Fail(RuntimeError):  # stands in for onnxruntime's pybind ``Fail``
        pass

    def refuse(path, threads=None, device="cpu"):
        raise Fail("[ONNXRuntimeError] : 1 : FAIL : ShapeInferenceError")

    monkeypatch.setattr(api, "ort_session", refuse)
    with pytest.raises(ExportError, match=r"does not load in ONNX Runtime \(Fail: .*Shape"):
        export(consistency(tiny_dpt(1), 1), tmp_path / "x.onnx", parity_draws=1)
    assert list(tmp_path.iterdir()) == []


def test_failed_export_leaves_no_file(tmp_path):
    class DataDependent(torch.nn.Module):
        def forward(self, x):
            return x * 2 if x.sum() > 0 else x  # a branch torch.export cannot trace

    graph = TensorCall(DataDependent(), {"x": torch.ones(1, 3)})
    with pytest.raises(ExportError, match="ONNX export of TensorCall"):
        export_onnx(graph, tmp_path / "dd.onnx")
    assert list(tmp_path.iterdir()) == []


def test_missing_directory_is_created_and_a_file_in_the_way_is_refused(tmp_path):
    # one policy for a missing parent everywhere (docs/failure-modes.md): create it
    result = export(consistency(tiny_dpt(1), 1), tmp_path / "a" / "b" / "x.onnx", parity_draws=1)
    assert result.path.is_file() and sorted(p.name for p in result.path.parent.iterdir()) == [
        "x.onnx"
    ]
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=r"export path: .*file is not a directory"):
        export(consistency(tiny_dpt(1), 1), tmp_path / "file" / "x.onnx")


def test_bad_arguments():
    s = consistency(tiny_dpt(1), 1)
    with pytest.raises(ValueError, match="format: expected one of"):
        export(s, "x.tflite", format="tflite")
    with pytest.raises(ValueError, match="ONNX export is fp32 only"):
        export(s, "x.onnx", precision="fp16")
    with pytest.raises(TypeError, match="sampler interface"):
        export(torch.nn.Linear(2, 2), "x.onnx")


def test_overwrites_existing_file_atomically(tmp_path):
    graph = TensorCall(torch.nn.Linear(3, 2), {"x": torch.zeros(1, 3)}, output_names=("y",))
    path = tmp_path / "lin.onnx"
    path.write_bytes(b"old")
    spec = export_onnx(graph, path)
    assert spec.inputs[0].shape == ("batch", 3) and path.read_bytes() != b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lin.onnx"]
