"""ExecuTorch (XNNPACK) export and latency backend: parity, int8, atomic writes, availability.

Everything but the first test needs executorch (``pip install 'policyprune[executorch]'``) and
skips without it; the first checks the message a user without it gets.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from torch import nn

import policyprune as pp
from policyprune.bench.latency import ExecuTorchBackend, get_backend
from policyprune.deploy.executorch import (
    EXTRA,
    executorch_unavailable_reason,
    export_executorch,
    load_executorch,
)
from policyprune.deploy.onnx import ExportError
from policyprune.deploy.wrap import SamplerGraph, TensorCall
from policyprune.errors import InvalidValue
from policyprune.sampling import ConsistencySampler
from policyprune.sampling.schedules import DiscreteSchedule


@pytest.fixture(scope="module")
def et():
    return pytest.importorskip("executorch")


def linear_graph() -> TensorCall:
    torch.manual_seed(0)
    return TensorCall(nn.Linear(16, 8), {"x": torch.zeros(1, 16)}, ("y",))


def tiny_sampler_graph() -> SamplerGraph:
    from policyprune.adapters.dpt import TransformerForDiffusion

    torch.manual_seed(0)
    m = TransformerForDiffusion(
        2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1, n_head=2, n_emb=32,
        causal_attn=True,
    )  # fmt: skip
    sched = DiscreteSchedule.make(100, clip_sample=1.0)
    return SamplerGraph(ConsistencySampler(m, pp.get_adapter(m), sched, nfe=2))


@pytest.fixture(scope="module")
def exported(et, tmp_path_factory):
    # One fp32 and one int8 export of the same tiny sampler (each takes tens of seconds).
    d = tmp_path_factory.mktemp("executorch")
    graph = tiny_sampler_graph()
    specs = {p: export_executorch(graph, d / f"dpt.{p}.pte", p) for p in ("fp32", "int8")}
    return graph, specs, d


def test_unavailable_reason_names_the_extra_when_the_import_fails(monkeypatch, tmp_path):
    # None in sys.modules makes every `import executorch...` raise ImportError, installed or not.
    for name in [n for n in sys.modules if n == "executorch" or n.startswith("executorch.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "executorch", None)
    reason = executorch_unavailable_reason()
    assert reason is not None and reason.endswith(EXTRA) and "not installed" in reason
    assert EXTRA == "pip install 'policyprune[executorch]'"
    assert ExecuTorchBackend(threads=1).unavailable_reason() == reason
    with pytest.raises(ImportError, match=r"policyprune\[executorch\]"):
        export_executorch(linear_graph(), tmp_path / "lin.pte")
    with pytest.raises(RuntimeError, match=r"policyprune\[executorch\]"):
        get_backend("executorch", threads=1).prepare(linear_graph(), tmp_path)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_fp32_parity_of_a_tiny_dpt_sampler(exported):
    graph, specs, _ = exported
    spec = specs["fp32"]
    assert spec.parity.passed and spec.parity.max_abs_err <= 1e-4 and spec.parity.tol == 1e-4
    assert spec.n_delegates > 0 and spec.batch == 1
    assert [t.name for t in spec.inputs] == ["cond", "noise", "step_noise"]
    assert spec.outputs[0].shape == (1, 8, 2)
    # The loaded program on fresh draws, against torch.
    run = load_executorch(spec.path, threads=1)
    inputs = graph.example_inputs(1, torch.Generator().manual_seed(7))
    with torch.no_grad():
        ref = graph.eval()(*inputs.values())
    np.testing.assert_allclose(run(inputs)[0].numpy(), ref.numpy(), atol=1e-4, rtol=0)
    with pytest.raises(InvalidValue, match="fixed batch"):
        run(graph.example_inputs(2))


@pytest.mark.slow
def test_int8_runs_and_its_error_is_finite_and_reported(exported):
    _, specs, _ = exported
    spec = specs["int8"]
    assert spec.precision == "int8" and spec.parity.tol is None and spec.parity.passed is None
    assert np.isfinite(spec.parity.max_abs_err) and spec.parity.max_abs_err > 0
    assert spec.size_bytes < specs["fp32"].size_bytes  # int8 weights
    assert spec.to_json()["parity"]["max_abs_err"] == spec.parity.max_abs_err


@pytest.mark.slow
def test_pte_is_written_atomically(et, tmp_path):
    out = tmp_path / "lin.pte"
    spec = export_executorch(linear_graph(), out)
    assert [p.name for p in tmp_path.iterdir()] == ["lin.pte"] and spec.size_bytes > 0

    class DataDependent(nn.Module):
        def forward(self, x):
            return x if x.sum() > 0 else -x  # torch.export cannot trace this branch

    bad = TensorCall(DataDependent(), {"x": torch.zeros(1, 4)})
    out.write_bytes(b"old")
    with pytest.raises(ExportError, match="ExecuTorch fp32 export of TensorCall"):
        export_executorch(bad, out)
    with pytest.raises(ExportError):
        export_executorch(bad, tmp_path / "new.pte")
    assert out.read_bytes() == b"old"  # the old file is untouched, no temp file is left
    assert [p.name for p in tmp_path.iterdir()] == ["lin.pte"]


@pytest.mark.slow
def test_backend_measures_a_positive_latency(et, tmp_path):
    backend = get_backend("executorch", threads=1)
    assert isinstance(backend, ExecuTorchBackend) and backend.unavailable_reason() is None
    graph = linear_graph()
    runner = backend.prepare(graph, tmp_path)
    for batch in (1, 2):  # batch 2: exported again at that (static) batch, outside timing
        stats = backend.measure(runner, graph.example_inputs(batch), warmup=1, repeats=5)
        assert stats.repeats == 5 and stats.threads == 1
        assert 0 < stats.min_ms <= stats.median_ms <= stats.p90_ms
    assert len(backend.export_seconds) == 2
    assert backend.describe()["version"].startswith("1.")
