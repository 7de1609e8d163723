"""Latency backends share one interface; Core ML off macOS says why; params read per call."""

from __future__ import annotations

import dataclasses
import platform

import pytest
import torch
from torch import nn

from conftest import tiny_dpt
from policyprune.bench import PolicySpec, analyze
from policyprune.bench.latency import (
    BACKENDS,
    CoreMLBackend,
    OnnxRuntimeBackend,
    TorchBackend,
    parse_backends,
    time_calls,
)
from policyprune.bench.params import count_params, params_read
from policyprune.deploy.wrap import TensorCall


def linear_graph():
    return TensorCall(nn.Linear(16, 16), {"x": torch.zeros(1, 16)}, ("y",))


@pytest.mark.parametrize("cls", [TorchBackend, OnnxRuntimeBackend])
def test_backends_time_a_graph(cls, tmp_path):
    backend = cls(threads=1)
    assert backend.unavailable_reason() is None
    graph = linear_graph()
    runner = backend.prepare(graph, tmp_path)
    stats = backend.measure(runner, graph.example_inputs(1), warmup=1, repeats=5)
    assert stats.repeats == 5 and stats.threads == 1 and stats.warmup == 1
    assert 0 < stats.min_ms <= stats.median_ms <= stats.p90_ms


def test_torch_backend_restores_threads_and_modes():
    before = torch.get_num_threads()
    graph = TensorCall(nn.Dropout(0.5).train(), {"x": torch.ones(1, 8)})
    backend = TorchBackend(threads=1)
    out = backend.prepare(graph)(backend.convert_inputs(graph.example_inputs(1)))
    assert out.shape == (1, 8)
    backend.measure(backend.prepare(graph), graph.example_inputs(1), warmup=0, repeats=2)
    assert torch.get_num_threads() == before and graph.module.training


def test_coreml_backend_off_macos():
    if platform.system() == "Darwin":
        pytest.skip("Core ML runs on macOS")
    backend = CoreMLBackend()
    assert "needs macOS" in backend.unavailable_reason()
    with pytest.raises(RuntimeError, match="needs macOS"):
        backend.prepare(linear_graph())


def test_budget_stops_early_but_keeps_a_minimum():
    assert len(time_calls(lambda: None, warmup=0, repeats=50, budget_s=0.0, min_repeats=3)) == 3
    with pytest.raises(ValueError):
        time_calls(lambda: None, repeats=0)


def test_parse_backends():
    assert parse_backends("torch,onnxruntime,coreml,executorch") == list(BACKENDS)
    assert parse_backends(["ORT", "torch", "ort"]) == ["onnxruntime", "torch"]
    with pytest.raises(ValueError, match=r"unknown: tflite"):
        parse_backends("torch,tflite")
    with pytest.raises(ValueError):
        parse_backends("")


def test_params_read_counts_only_what_a_call_uses():
    m = nn.ModuleDict({"a": nn.Linear(4, 4), "b": nn.Linear(4, 2)})
    assert count_params(m).total == 20 + 10
    assert params_read(lambda: m["a"](torch.zeros(1, 4)), m) == 20
    assert count_params(m, active=lambda mod: 7).active == 7
    mha = nn.MultiheadAttention(8, 2, batch_first=True).eval()
    x = torch.zeros(1, 3, 8)
    assert params_read(lambda: mha(x, x, x), mha) == sum(p.numel() for p in mha.parameters())


def test_analyze_torch_only_and_active_params_hook():
    policy = tiny_dpt(2)
    spec = PolicySpec.from_policy(policy, sampler="ddim", nfe=3)

    class MoEHook(type(spec.adapter)):
        def active_parameters(self, policy):
            return 123

    spec.adapter = MoEHook()
    result = analyze(spec, ["torch"], warmup=0, repeats=2, budget_s=0.2)
    (den,) = result.components
    assert den.calls == 3 and den.active_params == 123 and den.ms("torch") > 0
    assert result.sampler.ms("torch") > 0 and result.total_basis("torch").endswith("sampler")
    assert result.total_latency_ms("torch") == result.sampler.ms("torch")
    doc = result.to_json()
    assert doc["components"][0]["active_params"] == 123
    assert doc["denoiser_total_ms"]["torch"] == pytest.approx(3 * den.ms("torch"), rel=1e-3)


def test_pruned_what_if_keeps_the_original():
    spec = PolicySpec.from_policy(tiny_dpt(4), name="tiny")
    small = spec.pruned("1:4").with_sampler("consistency", 4)
    assert len(small.policy.decoder.layers) == 1 and len(spec.policy.decoder.layers) == 4
    assert small.network_calls == 4 and spec.network_calls == 100
    assert "svd-scores" in small.notes[-1] and small.name.startswith("tiny [1:4]")


def test_interleaved_timing_rotates_and_counts():
    from policyprune.bench.latency import time_interleaved

    order = []
    calls = {n: (lambda n=n: order.append(n)) for n in "abc"}
    times = time_interleaved(calls, rounds=3, per_round=2, warmup=1)
    assert {k: len(v) for k, v in times.items()} == {"a": 6, "b": 6, "c": 6}
    assert order[:3] == ["a", "b", "c"]  # warm-up: once each
    rounds = ["".join(order[3 + 6 * r : 3 + 6 * (r + 1)]) for r in range(3)]
    assert rounds == ["aabbcc", "bbccaa", "ccaabb"]  # every round starts one further on
    with pytest.raises(ValueError, match="rounds >= 1"):
        time_interleaved(calls, rounds=0)


def test_policy_spec_counts_network_calls_and_its_old_nfe_name_warns():
    from conftest import tiny_mode
    from policyprune.sampling import EDMSampler
    from policyprune.sampling.schedules import EDMSchedule

    spec = PolicySpec.from_policy(tiny_mode(2))
    heun = EDMSampler(spec.policy, spec.adapter, EDMSchedule.exponential(3), nfe=3, solver="heun")
    spec = dataclasses.replace(spec, sampler=heun)  # Heun: 2 calls a step but the last
    assert spec.sampler.nfe == 3 and spec.network_calls == 5
    with pytest.warns(DeprecationWarning, match="network_calls"):
        assert spec.nfe == 5
