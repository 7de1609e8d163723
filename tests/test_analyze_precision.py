"""``analyze`` columns per backend *and* precision, and the loop form in ``analyze`` (issue #18
items 1, 4 and 8).

* ``"onnxruntime:int8-dynamic"`` and friends parse, validate and become their own columns, in
  the JSON that ``analysis.schema.json`` checks;
* above ``max_graph_nfe`` ONNX Runtime times the sampler's loop graph (``graph_form``), below
  it the unrolled one; ``loop=False`` / a sampler without a loop form fall back to per call x
  NFE with the reason said;
* int8 of a loop graph really quantises the step inside the body (ORT's quantiser alone would
  leave it fp32), and ``quantize_onnx`` refuses to pretend on a graph with a ``Loop``;
* ``plan.measure`` times each asked precision and labels the rows with it.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import onnx
import pytest
import torch

from policyprune.adapters.dpt import TransformerForDiffusion
from policyprune.bench import PolicySpec, analyze
from policyprune.bench.latency import get_backend, parse_backends, split_key
from policyprune.bench.schema import validate
from policyprune.deploy.loop import LoopStepGraph, export_loop_onnx, trajectory_feeds
from policyprune.deploy.onnx import ort_session, to_numpy_feeds
from policyprune.deploy.quantize import quantize_onnx
from policyprune.errors import InvalidType, InvalidValue
from policyprune.sampling import DPMSolverSampler

FAST = {"warmup": 0, "repeats": 3, "budget_s": 0.2, "threads": 1}


@pytest.fixture(scope="module")
def spec() -> PolicySpec:
    torch.manual_seed(0)
    m = TransformerForDiffusion(
        2,
        2,
        horizon=8,
        n_obs_steps=2,
        cond_dim=4,
        n_layer=2,
        n_head=2,
        n_emb=32,
        causal_attn=True,
        obs_as_cond=True,
    ).eval()
    return PolicySpec.from_policy(m)


def _ops(path) -> collections.Counter:
    """Op counts of a model, loop bodies included."""
    counts: collections.Counter = collections.Counter()

    def walk(graph) -> None:
        for node in graph.node:
            counts[node.op_type] += 1
            for attr in node.attribute:
                if attr.g is not None:
                    walk(attr.g)

    walk(onnx.load(str(path)).graph)
    return counts


def test_backend_names_carry_a_precision():
    assert parse_backends("ort:int8-static, onnxruntime, executorch:fp32") == [
        "onnxruntime:int8-static",
        "onnxruntime",
        "executorch",
    ]
    assert split_key("executorch:int8") == ("executorch", "int8")
    b = get_backend("onnxruntime:fp16", threads=1)
    assert (b.name, b.precision, b.key) == ("onnxruntime", "fp16", "onnxruntime:fp16")
    assert b.describe()["precision"] == "fp16"
    for bad, named in (("onnxruntime:int4", "int4"), ("coreml:int8-dynamic", "coreml")):
        with pytest.raises(ValueError, match=named):
            parse_backends(bad)
    with pytest.raises(ValueError, match="precision"):
        get_backend("onnxruntime").__class__(precision="int3")


def test_each_precision_is_a_column_and_the_loop_graph_is_timed_above_max_graph_nfe(spec):
    teacher = spec.with_sampler("ddpm", 20)
    a = analyze(teacher, "torch,onnxruntime,onnxruntime:int8-dynamic", max_graph_nfe=8, **FAST)
    doc = a.to_json()
    assert validate(doc) == []
    assert doc["backends"] == ["torch", "onnxruntime", "onnxruntime:int8-dynamic"]
    for key in doc["backends"]:
        assert doc["sampler"]["latency_ms"][key] > 0, doc["sampler"]["unavailable"]
        assert doc["total_basis"][key] == "encoders + whole sampler"
    assert doc["sampler"]["graph_form"] == {
        "onnxruntime": "loop",
        "onnxruntime:int8-dynamic": "loop",
    }
    described = {b["name"]: b["precision"] for b in doc["machine"]["backends"]}
    assert described["onnxruntime:int8-dynamic"] == "int8-dynamic"
    # at or below max_graph_nfe: the unrolled graph, as before
    small = analyze(spec.with_sampler("consistency", 2), "onnxruntime", **FAST).to_json()
    assert small["sampler"]["graph_form"] == {"onnxruntime": "unrolled"}


def test_without_the_loop_the_total_is_per_call_and_says_why(spec):
    teacher = spec.with_sampler("ddpm", 20)
    off = analyze(teacher, "onnxruntime", loop=False, **FAST).to_json()
    assert off["sampler"]["latency_ms"]["onnxruntime"] is None
    assert "max_graph_nfe" in off["sampler"]["unavailable"]["onnxruntime"]
    assert off["total_basis"]["onnxruntime"] == "encoders + denoiser/call x NFE"
    dpm = dataclasses.replace(
        teacher,
        sampler=DPMSolverSampler(teacher.policy, teacher.adapter, teacher.sampler.schedule, 10),
    )
    forced = analyze(dpm, "onnxruntime", loop=True, **FAST).to_json()
    assert "no loop form" in forced["sampler"]["unavailable"]["onnxruntime"]
    with pytest.raises(InvalidType, match="loop"):
        analyze(teacher, "onnxruntime", loop="yes", **FAST)


def test_int8_of_a_loop_graph_quantises_the_step_inside_the_body(spec, tmp_path):
    graph = spec.with_sampler("ddpm", 20).sampler_graph()
    fp32 = tmp_path / "loop.onnx"
    export_loop_onnx(graph.sampler, fp32, graph.condition())
    # ORT's quantiser works on the top-level graph only: refuse instead of a silent fp32 copy
    with pytest.raises(InvalidValue, match="Loop"):
        quantize_onnx(fp32, tmp_path / "loop.int8.onnx", "int8-dynamic")
    feeds = to_numpy_feeds(
        graph.example_inputs(batch=2, generator=torch.Generator().manual_seed(3))
    )
    want = graph(*map(torch.from_numpy, feeds.values())).detach().numpy()
    for precision, quant_op in (
        ("int8-dynamic", "MatMulInteger"),
        ("int8-static", "QuantizeLinear"),
        ("fp16", None),
    ):
        path = tmp_path / f"loop.{precision}.onnx"
        export_loop_onnx(graph.sampler, path, graph.condition(), precision=precision)
        onnx.checker.check_model(str(path))  # fp16's input casts are put in order in the body
        ops = _ops(path)
        if quant_op:
            assert ops[quant_op] > 0, ops
        got = ort_session(path).run(None, feeds)[0]
        assert got.shape == want.shape and np.isfinite(got).all()
        if precision == "fp16":
            assert np.abs(got - want).max() < 2e-2


def test_static_calibration_follows_the_samplers_own_trajectory(spec):
    sampler = spec.with_sampler("ddim", 4).sampler
    step = LoopStepGraph(sampler, spec.with_sampler("ddim", 4).sampler_graph().condition())
    feeds = trajectory_feeds(step, draws=3, max_feeds=100)
    assert len(feeds) == 3 * 4
    table = sampler.loop_table().numpy()
    # every recorded row is the step's row, in order, and x starts at the initial noise scale
    for i, feed in enumerate(feeds):
        np.testing.assert_allclose(feed["row"], table[i % 4], rtol=0, atol=0)
    starts = np.concatenate([f["x"].ravel() for f in feeds[::4]])
    assert 0.5 < starts.std() / sampler.loop_init_scale < 1.5
    assert len(trajectory_feeds(step, draws=3, max_feeds=5)) == 5


@pytest.mark.slow
def test_plan_times_each_precision_and_labels_its_rows(spec):
    from policyprune.bench.plan import measure

    table = measure(
        spec,
        ["2:2", "1:2"],
        [2],
        "onnxruntime",
        precisions=["fp32", "int8-dynamic"],
        **{k: FAST[k] for k in ("threads",)},
        warmup=0,
        repeats=3,
        budget_s=0.2,
    )
    got = sorted((r.scheme, r.precision, r.backend) for r in table.rows)
    assert got == [
        ("1:2", "fp32", "onnxruntime"),
        ("1:2", "int8-dynamic", "onnxruntime"),
        ("full", "fp32", "onnxruntime"),
        ("full", "int8-dynamic", "onnxruntime"),
    ] or got == [
        ("1:2", "fp32", "onnxruntime"),
        ("1:2", "int8-dynamic", "onnxruntime"),
        ("2:2", "fp32", "onnxruntime"),
        ("2:2", "int8-dynamic", "onnxruntime"),
    ]
    assert all(r.latency_ms > 0 for r in table.rows)
    with pytest.raises(InvalidValue, match="precisions"):
        measure(spec, ["1:2"], [2], "torch", precisions=["int8-dynamic"])


def test_the_cli_takes_precision_columns(capsys):
    # flags are checked before any model is built
    from policyprune.cli import main

    assert main(["analyze", "--backend", "onnxruntime:int4"]) == 2
    assert "int4" in capsys.readouterr().err
