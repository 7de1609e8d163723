"""Core ML export: conversion succeeds (FP16 and FP32), the spec names its I/O with float32
types, and off macOS prediction is reported unavailable rather than faked."""

from __future__ import annotations

import platform

import pytest
import torch

import policyprune as pp
from conftest import tiny_dpt
from policyprune.deploy import coreml_unavailable_reason, export
from policyprune.deploy.coreml import export_coreml
from policyprune.deploy.wrap import TensorCall
from policyprune.sampling import ConsistencySampler
from policyprune.sampling.schedules import DiscreteSchedule

# coremltools is a dependency, imported by policyprune.deploy.coreml only when it converts (its
# import takes seconds), so collecting this module stays cheap.


def sampler(nfe):
    m = tiny_dpt(2, seed=1)
    return ConsistencySampler(m, pp.get_adapter(m), DiscreteSchedule.make(100), nfe=nfe)


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["fp16", "fp32"])
def test_whole_sampler_converts_with_named_float32_io(tmp_path, precision):
    result = export(sampler(2), tmp_path / "dpt.mlpackage", "coreml", precision=precision)
    spec = result.spec
    assert [(t.name, t.dtype, t.shape) for t in spec.inputs] == [
        ("cond", "float32", (1, 2, 10)),
        ("noise", "float32", (1, 8, 2)),
        ("step_noise", "float32", (1, 1, 8, 2)),
    ]
    assert [(t.name, t.dtype, t.shape) for t in spec.outputs] == [("action", "float32", (1, 8, 2))]
    assert spec.precision == precision and spec.size_bytes > 0
    assert spec.ops.get("linear", 0) > 0 and spec.ops.get("softmax", 0) > 0
    assert set(spec.weight_dtypes) == {"float16" if precision == "fp16" else "float32"}
    assert result.path.is_dir() and sorted(p.name for p in tmp_path.iterdir()) == ["dpt.mlpackage"]
    if platform.system() != "Darwin":
        assert result.parity is None and "needs macOS" in result.note
        assert spec.prediction.startswith("unavailable: Core ML prediction needs macOS")
    else:
        assert result.parity is not None and result.parity.passed


def test_unavailable_reason_off_macos():
    reason = coreml_unavailable_reason()
    if platform.system() == "Darwin":
        pytest.skip("prediction is available on macOS")
    assert reason and "macOS" in reason


@pytest.mark.slow
def test_integer_inputs_become_int32_and_path_is_checked(tmp_path):
    class Embed(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.emb = torch.nn.Embedding(10, 4)

        def forward(self, ids):
            return self.emb(ids)

    graph = TensorCall(Embed(), {"ids": torch.zeros(1, 3, dtype=torch.long)}, ("feat",))
    spec = export_coreml(graph, tmp_path / "emb.mlpackage", precision="fp32")
    assert [(t.name, t.dtype) for t in spec.inputs] == [("ids", "int32")]
    assert [(t.name, t.dtype) for t in spec.outputs] == [("feat", "float32")]
    with pytest.raises(ValueError, match="ending in .mlpackage"):
        export_coreml(graph, tmp_path / "emb.onnx")
    (tmp_path / "file").write_text("")  # missing parents are created; a file in the way is not
    with pytest.raises(ValueError, match="is not a directory"):
        export_coreml(graph, tmp_path / "file" / "emb.mlpackage")
    with pytest.raises(ValueError, match="precision"):
        export_coreml(graph, tmp_path / "emb2.mlpackage", precision="int4")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("precision", "op"),
    [("int8", "constexpr_affine_dequantize"), ("palettize-4", "constexpr_lut_to_dense")],
)
def test_compressed_weights_are_in_the_spec(tmp_path, precision, op):
    """Core ML weight compression (int8 linear, 4-bit palette) is checked on Linux by the spec:
    the weights sit in dequantise-at-load ops and the package shrinks."""
    base = export(sampler(2), tmp_path / "fp16.mlpackage", "coreml", precision="fp16").spec
    result = export(sampler(2), tmp_path / f"{precision}.mlpackage", "coreml", precision=precision)
    spec = result.spec
    assert spec.precision == precision and spec.ops.get(op, 0) > 0
    # one compressed tensor per weight matrix (the unrolled steps share them)
    assert spec.compressed_weights == spec.ops[op] > 0
    assert spec.size_bytes < base.size_bytes * (0.75 if precision == "int8" else 0.5)
    assert [t.name for t in spec.inputs] == [t.name for t in base.inputs]
    if platform.system() != "Darwin":
        assert result.parity is None
    else:  # reported, not asserted
        assert result.parity is not None and result.parity.tol is None
    with pytest.raises(ValueError, match="precision"):
        export(sampler(2), tmp_path / "x.mlpackage", "coreml", precision="int4")
