"""``example_inputs=`` reaches every API that needs shapes (#16 item 2): ``PolicySpec``,
``analyze``, ``export`` (ONNX parity on a model only the generic fallback knows) and
``insert_gates``; without them the error names ``example_inputs`` instead of a bare
``NotImplementedError``."""

from __future__ import annotations

import pytest
import torch
from torch import nn

import policyprune as pp
from policyprune.bench import PolicySpec, analyze
from policyprune.deploy import export
from policyprune.errors import InvalidValue
from policyprune.generic import GenericAdapter
from policyprune.inputs import resize_inputs, with_example_inputs
from policyprune.sampling import ConsistencySampler
from policyprune.sampling.schedules import DiscreteSchedule

HORIZON, ACTION, OBS, D = 6, 2, 5, 16


class Net(nn.Module):
    """A self-written denoiser: ``(sample (B, 6, 2), t (B,), obs (B, 5)) -> (B, 6, 2)``."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.inp = nn.Linear(ACTION, D)
        self.obs = nn.Linear(OBS, D)
        self.time = nn.Embedding(100, D)
        self.blocks = nn.ModuleList(
            [nn.TransformerEncoderLayer(D, 2, 32, dropout=0.0, batch_first=True) for _ in range(4)]
        )
        self.out = nn.Linear(D, ACTION)

    def forward(self, sample: torch.Tensor, t: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        h = self.inp(sample) + (self.obs(obs) + self.time(t.long()))[:, None]
        for block in self.blocks:
            h = block(h)
        return self.out(h)


def example(batch: int = 2, seed: int = 0) -> pp.DenoiserInputs:
    g = torch.Generator().manual_seed(seed)
    return pp.DenoiserInputs(
        torch.randn(batch, HORIZON, ACTION, generator=g),
        torch.randint(0, 100, (batch,), generator=g),
        {"obs": torch.randn(batch, OBS, generator=g)},
    )


class KnowsShapeOnly(GenericAdapter):
    """A user adapter that knows the action shape but builds no inputs."""

    name = "knows-shape"

    def action_shape(self, policy: nn.Module) -> tuple[int, ...]:
        return (HORIZON, ACTION)


def test_policy_spec_without_inputs_names_example_inputs():
    with pytest.raises(InvalidValue, match="example_inputs: expected one denoiser call's inputs"):
        PolicySpec.from_policy(Net())


def test_policy_spec_with_inputs_builds_components_at_its_batch():
    net, ex = Net(), example(batch=1)
    spec = PolicySpec.from_policy(net, sampler="consistency", nfe=2, batch=3, example_inputs=ex)
    assert spec.adapter.name == "generic" and spec.sampler.action_shape == (HORIZON, ACTION)
    assert spec.condition()["obs"].shape == (3, OBS)
    (den,) = spec.components()
    inputs = den.graph.example_inputs(batch=3, generator=torch.Generator().manual_seed(0))
    assert inputs["sample"].shape == (3, HORIZON, ACTION)
    with torch.no_grad():  # the denoiser graph is the model's own forward
        expected = net(inputs["sample"], inputs["t"], inputs["obs"])
        torch.testing.assert_close(den.graph(*inputs.values()), expected)
    pruned = spec.pruned("1:2", method="first")  # what-if keeps working on the same inputs
    assert len(pruned.policy.blocks) == 2 and pruned.components()


def test_resize_inputs_keeps_valid_times_and_static_values():
    ex = pp.DenoiserInputs(torch.zeros(2, 4, 2), torch.tensor([3, 9]), {"m": "lang"})
    big = resize_inputs(ex, 5, torch.Generator().manual_seed(0))
    assert big.sample.shape == (5, 4, 2) and set(big.t.tolist()) <= {3, 9}
    assert big.cond == {"m": "lang"}
    with pytest.raises(InvalidValue, match=r"example_inputs.t: expected a scalar or a \(2,\)"):
        with_example_inputs(GenericAdapter(), pp.DenoiserInputs(ex.sample, torch.zeros(3), {}))


def test_analyze_a_bare_module_and_a_hand_built_spec_with_inputs():
    net, ex = Net(), example(batch=1)
    fast = {"backends": ["torch"], "warmup": 0, "repeats": 2, "budget_s": 0.2}
    with pytest.raises(InvalidValue, match="example_inputs"):
        analyze(net, **fast)
    doc = analyze(net, example_inputs=ex, **fast).to_json()
    (den,) = doc["components"]
    assert den["params"] == sum(p.numel() for p in net.parameters())
    assert den["gflops_per_call"] > 0 and den["latency_ms"]["torch"] > 0
    sampler = ConsistencySampler(net, KnowsShapeOnly(), DiscreteSchedule.make(100), 2)
    spec = PolicySpec("hand-built", net, KnowsShapeOnly(), sampler)
    assert analyze(spec, example_inputs=ex, **fast).to_json()["sampler"]["nfe"] == 2


def test_insert_gates_on_the_generic_fallback_with_inputs_checks_the_blocks_run():
    net = Net()
    gates = pp.insert_gates(net, pp.PruneConfig(scheme="2:4"), example_inputs=example())
    assert gates.adapter.name == "generic" and gates.example_inputs is not None
    with pytest.raises(TypeError, match="example_inputs: expected a policyprune.DenoiserInputs"):
        pp.insert_gates(Net(), pp.PruneConfig(scheme="2:4"), example_inputs={"obs": 1})


@pytest.mark.slow
def test_export_with_example_inputs_onnx_parity_on_a_generic_model(tmp_path):
    net, ex = Net().eval(), example(batch=1)
    sampler = ConsistencySampler(net, KnowsShapeOnly(), DiscreteSchedule.make(100), 2)
    with pytest.raises(InvalidValue, match="example_inputs: expected one denoiser call's inputs"):
        export(sampler, tmp_path / "none.onnx")
    bad = pp.DenoiserInputs(torch.zeros(1, HORIZON + 1, ACTION), ex.t, ex.cond)
    with pytest.raises(InvalidValue, match=r"example_inputs.sample: expected a tensor \(B, 6, 2\)"):
        export(sampler, tmp_path / "bad.onnx", example_inputs=bad)
    result = export(sampler, tmp_path / "net.onnx", example_inputs=ex)
    assert result.parity.max_abs_err <= 1e-4 and (tmp_path / "net.onnx").is_file()
    assert [t["name"] for t in result.spec.to_json()["inputs"]] == ["obs", "noise", "step_noise"]
