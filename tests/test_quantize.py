"""Quantised ONNX copies (fp16, int8 dynamic, int8 static): same I/O, integer / half weights,
smaller files, a reported (loosely bounded) error, checked calibration sets, atomic writes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import policyprune as pp
from conftest import tiny_dpt
from policyprune.deploy.onnx import onnx_spec, ort_session
from policyprune.deploy.quantize import (
    PRECISIONS,
    QuantizeError,
    calibration_feeds,
    quantize_onnx,
)
from policyprune.errors import InvalidType, InvalidValue
from policyprune.sampling import ConsistencySampler
from policyprune.sampling.schedules import DiscreteSchedule

INT8_OPS = {"QuantizeLinear", "DequantizeLinear", "MatMulInteger", "DynamicQuantizeLinear"}
# loose: the error is reported, not asserted tight (issue #18); these catch a broken copy
REL_BOUND = {"fp16": 1e-2, "int8-dynamic": 0.5, "int8-static": 0.5}


def toy_graph(path, weight: float | None = None) -> None:
    """A sampler-shaped ONNX graph, built in milliseconds: cond (B, 64), noise (B, 64, 2),
    step_noise (1, B, 64, 2) -> action (B, 64, 2) = reshape(cond @ W) + noise + step_noise."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    w = np.random.default_rng(0).standard_normal((64, 128)).astype(np.float32)
    if weight is not None:
        w[:] = weight
    f = TensorProto.FLOAT
    inputs = [
        helper.make_tensor_value_info("cond", f, ["batch", 64]),
        helper.make_tensor_value_info("noise", f, ["batch", 64, 2]),
        helper.make_tensor_value_info("step_noise", f, [1, "batch", 64, 2]),
    ]
    output = helper.make_tensor_value_info("action", f, ["batch", 64, 2])
    inits = [
        numpy_helper.from_array(w, "w"),
        numpy_helper.from_array(np.array([-1, 64, 2], np.int64), "shape"),
        numpy_helper.from_array(np.array([0], np.int64), "axis0"),
    ]
    nodes = [
        helper.make_node("MatMul", ["cond", "w"], ["h"]),
        helper.make_node("Reshape", ["h", "shape"], ["h3"]),
        helper.make_node("ReduceSum", ["step_noise", "axis0"], ["s"], keepdims=0),
        helper.make_node("Add", ["h3", "noise"], ["a"]),
        helper.make_node("Add", ["a", "s"], ["action"]),
    ]
    graph = helper.make_graph(nodes, "toy", inputs, [output], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


@pytest.fixture
def toy(tmp_path):
    toy_graph(tmp_path / "toy.onnx")
    return tmp_path / "toy.onnx"


def windows(n: int, shape=(64,), seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((n, *shape)).astype(np.float32)


def initializers(path):
    import onnx

    return list(onnx.load(str(path)).graph.initializer)


def float_elements(path, data_type: int) -> int:
    return sum(int(np.prod(i.dims)) for i in initializers(path) if i.data_type == data_type)


# ---- the toy graph: fast checks of every path ------------------------------------------------
@pytest.mark.parametrize("precision", PRECISIONS)
def test_toy_copy_keeps_io_and_reports_a_finite_error(toy, tmp_path, precision):
    calib = calibration_feeds(toy, {"cond": windows(20)}) if precision == "int8-static" else None
    r = quantize_onnx(toy, tmp_path / f"toy.{precision}.onnx", precision, calibration=calib)
    fp32, copy = onnx_spec(toy), onnx_spec(r.path)
    assert (copy.inputs, copy.outputs) == (fp32.inputs, fp32.outputs)
    assert r.size_bytes == r.path.stat().st_size < r.source_size_bytes == toy.stat().st_size
    assert r.batches == (1, 3) and r.draws == 8
    numbers = [r.max_abs_err, r.mean_abs_err, r.rel_err]
    assert all(math.isfinite(x) for x in numbers) and 0 < r.rel_err < REL_BOUND[precision]
    assert r.mean_abs_err <= r.max_abs_err
    assert json.loads(json.dumps(r.to_json()))["precision"] == precision
    # nothing beside the two files (no temp copy, no ORT scratch file)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["toy.onnx", r.path.name])


def test_calibration_feeds_pair_windows_with_seeded_noise(toy):
    cond = windows(40)
    feeds = calibration_feeds(toy, {"cond": cond}, seed=3, batch=16)
    assert [sorted(f) for f in feeds] == [["cond", "noise", "step_noise"]] * 3
    assert [f["cond"].shape[0] for f in feeds] == [16, 16, 8]
    assert [f["step_noise"].shape for f in feeds] == [(1, 16, 64, 2), (1, 16, 64, 2), (1, 8, 64, 2)]
    np.testing.assert_array_equal(np.concatenate([f["cond"] for f in feeds]), cond)  # in order
    again = calibration_feeds(toy, {"cond": cond}, seed=3, batch=16)
    other = calibration_feeds(toy, {"cond": cond}, seed=4, batch=16)
    assert all(np.array_equal(a["noise"], b["noise"]) for a, b in zip(feeds, again))
    assert not np.array_equal(feeds[0]["noise"], other[0]["noise"])
    noise = np.concatenate([f["noise"] for f in feeds])
    assert abs(noise.mean()) < 0.05 and abs(noise.std() - 1) < 0.05  # standard normal
    # float64 windows (or torch tensors) are converted to the graph's float32
    assert (
        calibration_feeds(toy, {"cond": torch.zeros(2, 64, dtype=torch.float64)})[0]["cond"].dtype
        == np.float32
    )


def test_calibration_feeds_refuse_wrong_conditioning(toy):
    with pytest.raises(InvalidValue, match=r"missing \['cond'\], unexpected \['obs'\]") as e:
        calibration_feeds(toy, {"obs": windows(4)})
    assert e.value.field == "cond"
    with pytest.raises(InvalidValue, match=r"unexpected \['noise'\]"):  # noise is drawn here
        calibration_feeds(toy, {"cond": windows(4), "noise": windows(4, (64, 2))})
    with pytest.raises(InvalidValue) as e:
        calibration_feeds(toy, {"cond": windows(4, (2, 32))})
    assert e.value.field == "cond['cond']"
    assert e.value.expected == "an array (batch, 64)" and e.value.got == "shape (4, 2, 32)"
    with pytest.raises(InvalidValue, match="finite"):
        calibration_feeds(toy, {"cond": np.full((2, 64), np.nan)})
    with pytest.raises(InvalidType):
        calibration_feeds(toy, [windows(4)])


def test_static_calibration_is_checked_before_anything_is_written(toy, tmp_path):
    dst = tmp_path / "q.onnx"
    good = calibration_feeds(toy, {"cond": windows(4)})[0]

    def refused(calibration, field, match):
        with pytest.raises((InvalidValue, InvalidType), match=match) as e:
            quantize_onnx(toy, dst, "int8-static", calibration=calibration)
        assert e.value.field == field, str(e.value)
        assert not dst.exists()

    no_noise = {k: v for k, v in good.items() if k != "noise"}
    refused([good, no_noise], "calibration[1]", r"missing \['noise'\]")
    refused([{**good, "obs": good["cond"]}], "calibration[0]", r"unexpected \['obs'\]")
    refused([good, {**good, "cond": good["cond"][:, :32]}], "calibration[1]['cond']", "64")
    # one feed whose inputs disagree on the batch size
    refused([{**good, "noise": good["noise"][:2]}], "calibration[0]['noise']", "batch 4")
    # the stacked form: a dict of arrays on their batch axes, checked the same way
    stacked = {**good, "step_noise": good["step_noise"][:, :3]}
    refused(stacked, "calibration['step_noise']", r"batch 4 .*got 3")
    refused({**good, "cond": good["cond"][None]}, "calibration['cond']", r"\(batch, 64\)")
    refused([], "calibration", "at least one feed")
    refused(None, "calibration", "calibration_feeds")
    refused("feeds.npz", "calibration", "list")
    # calibration belongs to int8-static only
    with pytest.raises(InvalidValue, match="only 'int8-static' is calibrated"):
        quantize_onnx(toy, dst, "int8-dynamic", calibration=[good])
    assert not dst.exists()
    # the stacked form itself works, and is cut into feeds of calibration_batch samples
    stacked = {
        k: np.concatenate([v, v], axis=1 if k == "step_noise" else 0) for k, v in good.items()
    }
    r = quantize_onnx(toy, dst, "int8-static", calibration=stacked, calibration_batch=3)
    assert "calibrated on 3 feeds" in r.note and r.rel_err < 0.5


def test_arguments_are_refused_with_the_field_named(toy, tmp_path):
    dst = tmp_path / "q.onnx"
    with pytest.raises(ValueError, match=r"precision: expected one of \['fp16', 'int8-dyn"):
        quantize_onnx(toy, dst, "int4")
    with pytest.raises(InvalidValue, match="draws"):
        quantize_onnx(toy, dst, "fp16", draws=0)
    with pytest.raises(InvalidValue, match="a path other than src"):
        quantize_onnx(toy, toy, "fp16")
    with pytest.raises(InvalidValue, match=r"ort_options: .*\['bogus'\]"):
        quantize_onnx(toy, dst, "int8-dynamic", ort_options={"bogus": 1})
    with pytest.raises(FileNotFoundError, match="src"):
        quantize_onnx(tmp_path / "missing.onnx", dst, "fp16")
    (tmp_path / "junk.onnx").write_bytes(b"not a graph")
    with pytest.raises(ValueError, match="not an ONNX model"):
        quantize_onnx(tmp_path / "junk.onnx", dst, "fp16")
    assert not dst.exists()
    # an already quantised graph is not a source
    quantize_onnx(toy, dst, "int8-dynamic")
    with pytest.raises(InvalidValue, match="an fp32 ONNX graph"):
        quantize_onnx(dst, tmp_path / "twice.onnx", "int8-dynamic")
    half = quantize_onnx(toy, tmp_path / "half.onnx", "fp16").path
    with pytest.raises(InvalidValue, match="fp16 weights"):
        quantize_onnx(half, tmp_path / "twice.onnx", "int8-dynamic")


def test_a_failing_quantisation_leaves_dst_unchanged(toy, tmp_path, monkeypatch):
    import onnxruntime.quantization as oq

    dst = tmp_path / "q.onnx"
    dst.write_bytes(b"previous copy")

    def half_written(model_input, model_output, **kwargs):
        with open(model_output, "wb") as f:
            f.write(b"\x08\x07half")
        raise RuntimeError("quantiser crashed")

    monkeypatch.setattr(oq, "quantize_dynamic", half_written)
    with pytest.raises(QuantizeError, match="quantiser crashed.*was not changed"):
        quantize_onnx(toy, dst, "int8-dynamic")
    assert dst.read_bytes() == b"previous copy"

    # a copy that loads but gives NaN: refused by the error report, dst untouched again
    def nan_graph(model_input, model_output, **kwargs):
        toy_graph(model_output, weight=float("nan"))

    monkeypatch.setattr(oq, "quantize_dynamic", nan_graph)
    with pytest.raises(QuantizeError, match="quantised graph gives non-finite 'action'"):
        quantize_onnx(toy, dst, "int8-dynamic")
    assert dst.read_bytes() == b"previous copy"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["q.onnx", "toy.onnx"]  # no temp left


# ---- a real exported DP-T sampler ------------------------------------------------------------
@pytest.fixture(scope="module")
def dpt_onnx(tmp_path_factory):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        m = tiny_dpt(2, seed=0).eval()
        # nfe 2 re-noises once: the graph takes step_noise (1, batch, 8, 2), batch on axis 1
        sampler = ConsistencySampler(m, pp.get_adapter(m), DiscreteSchedule.make(100), nfe=2)
        result = pp.export(sampler, tmp_path_factory.mktemp("dpt") / "s.onnx", parity_draws=2)
    finally:
        torch.set_num_threads(threads)
    assert [t.name for t in result.spec.inputs] == ["cond", "noise", "step_noise"]
    return result.path


@pytest.mark.slow
@pytest.mark.parametrize("precision", PRECISIONS)
def test_dpt_sampler_quantised(dpt_onnx, tmp_path, precision):
    import onnx

    calib = None
    if precision == "int8-static":  # the user's observation windows: (N, n_obs_steps, cond_dim)
        calib = calibration_feeds(dpt_onnx, {"cond": windows(32, (2, 10))})
    r = quantize_onnx(dpt_onnx, tmp_path / f"s.{precision}.onnx", precision, calibration=calib)
    fp32, copy = onnx_spec(dpt_onnx), onnx_spec(r.path)
    assert (copy.inputs, copy.outputs) == (fp32.inputs, fp32.outputs)
    assert r.size_bytes < r.source_size_bytes
    assert 0 < r.rel_err < REL_BOUND[precision] and 0 < r.mean_abs_err <= r.max_abs_err

    # our own run, on feeds the report never saw: it runs, batch 3, finite, close-ish to fp32
    rng = np.random.default_rng(123)
    feeds = {
        "cond": rng.standard_normal((3, 2, 10)).astype(np.float32),
        "noise": rng.standard_normal((3, 8, 2)).astype(np.float32),
        "step_noise": rng.standard_normal((1, 3, 8, 2)).astype(np.float32),
    }
    want = ort_session(dpt_onnx, threads=1).run(None, feeds)[0]
    got = ort_session(r.path, threads=1).run(None, feeds)[0]
    assert got.shape == want.shape == (3, 8, 2) and got.dtype == np.float32
    assert np.isfinite(got).all()
    err = float(np.abs(got - want).max())
    assert 0 < err < REL_BOUND[precision] * float(np.abs(want).max())

    F, F16, I8 = onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16, onnx.TensorProto.INT8
    if precision == "fp16":
        assert float_elements(r.path, F) == 0 and float_elements(r.path, F16) > 0
        assert not INT8_OPS & set(r.ops)
    else:
        assert INT8_OPS & set(r.ops)
        if precision == "int8-dynamic":
            assert {"MatMulInteger", "DynamicQuantizeLinear"} <= set(r.ops)
        else:
            assert {"QuantizeLinear", "DequantizeLinear"} <= set(r.ops)
        # the weights really are int8: most float weight elements are gone, not duplicated
        assert float_elements(r.path, I8) > 0.5 * float_elements(dpt_onnx, F)
        assert float_elements(r.path, F) < 0.5 * float_elements(dpt_onnx, F)
