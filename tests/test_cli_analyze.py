"""``policyprune analyze`` in-process: JSON validates against the schema, Core ML off macOS is
null with a reason, compare mode, bad input gives one-line errors with exit code 2."""

from __future__ import annotations

import json
import platform

import pytest

from conftest import tiny_dpt
from policyprune.bench.schema import load_schema, validate
from policyprune.cli import main

FAST = ["--repeats", "2", "--warmup", "0", "--budget", "0.5", "--quiet"]


def tiny_factory():
    """A --model factory: a 2-layer DP-T (adapter found structurally)."""
    return tiny_dpt(2, seed=11)


def tiny_named_factory():
    """A --model factory returning (policy, adapter name)."""
    return tiny_dpt(2, seed=12), "dpt"


def not_a_module():
    return {"weights": 1}


def exploding():
    raise RuntimeError("no weights here")


MODEL = f"{__name__}:tiny_factory"


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.slow
def test_json_validates_against_the_schema(tmp_path, capsys):
    path = tmp_path / "out.json"
    code, out, err = run(
        capsys,
        "analyze",
        "--model",
        MODEL,
        "--backend",
        "torch,onnxruntime,coreml",
        "--nfe",
        "2",
        "--max-graph-nfe",
        "0",
        "--loop",
        "off",  # per call x NFE (the loop form is tests/test_analyze_precision.py's)
        "--json",
        str(path),
        *FAST,
    )
    assert code == 0, err
    doc = json.loads(path.read_text())
    assert validate(doc) == []
    assert doc["model"] == f"{MODEL} [ConsistencySampler x2]"
    assert doc["backends"] == ["torch", "onnxruntime", "coreml"]
    (den,) = doc["components"]
    assert den["name"] == "denoiser" and den["calls"] == 2
    assert den["params"] == sum(p.numel() for p in tiny_factory().parameters())
    assert den["gflops_per_call"] > 0
    assert den["latency_ms"]["torch"] > 0 and den["latency_ms"]["onnxruntime"] > 0
    assert doc["sampler"]["kind"] == "ConsistencySampler" and doc["sampler"]["nfe"] == 2
    assert doc["sampler"]["latency_ms"]["onnxruntime"] is None  # max-graph-nfe 0, no loop
    assert "max_graph_nfe" in doc["sampler"]["unavailable"]["onnxruntime"]
    assert doc["total_latency_ms"]["torch"] > 0 and doc["total_latency_ms"]["onnxruntime"] > 0
    assert doc["settings"]["threads"] == 1 and doc["machine"]["cpu_count"] >= 1
    assert "Parameter (M)" in out and "GFLOPs = 2 x MACs" in out


def test_coreml_on_linux_is_null_with_a_reason(tmp_path, capsys):
    if platform.system() == "Darwin":
        pytest.skip("Core ML runs on macOS")
    path = tmp_path / "coreml.json"
    code, _, err = run(
        capsys,
        "analyze",
        "--model",
        MODEL,
        "--backend",
        "coreml",
        "--nfe",
        "1",
        "--json",
        str(path),
        *FAST,
    )
    assert code == 0, err
    doc = json.loads(path.read_text())
    assert validate(doc) == []
    for comp in doc["components"]:
        assert comp["latency_ms"] == {"coreml": None}
        assert "needs macOS" in comp["unavailable"]["coreml"]
    assert doc["total_latency_ms"] == {"coreml": None}
    assert "needs macOS" in doc["sampler"]["unavailable"]["coreml"]


def test_compare_reports_speedup_in_one_run(tmp_path, capsys):
    path, plot = tmp_path / "cmp.json", tmp_path / "cmp.png"
    code, out, err = run(
        capsys,
        "analyze",
        "--model",
        f"{__name__}:tiny_named_factory",
        "--backend",
        "torch",
        "--scheme",
        "1:2",
        "--nfe",
        "2",
        "--compare",
        "--json",
        str(path),
        "--plot",
        str(plot),
        *FAST,
    )
    assert code == 0, err
    doc = json.loads(path.read_text())
    assert validate(doc) == []
    comp = doc["compare"]["compressed"]
    assert doc["sampler"]["nfe"] == 100 and comp["sampler"]["nfe"] == 2
    assert comp["components"][-1]["params"] < doc["components"][-1]["params"]
    assert any("what-if depth 1:2" in n and "svd" in n for n in comp["notes"])
    assert doc["compare"]["speedup"]["torch"] > 1
    assert "speedup" in out and plot.read_bytes()[:4] == b"\x89PNG"


def test_the_schema_rejects_what_it_should():
    schema = load_schema()
    good = {
        "model": "m",
        "backends": ["torch"],
        "machine": {"platform": "p", "cpu_count": 1, "date": "d"},
        "total_latency_ms": {"torch": 1.0},
        "components": [
            {
                "name": "denoiser",
                "params": 1,
                "gflops_per_call": 0.1,
                "calls": 4,
                "latency_ms": {"torch": None},
                "unavailable": {"torch": "why"},
            }
        ],
    }
    assert validate(good, schema) == []
    bad = json.loads(json.dumps(good))
    bad["backends"] = ["tpu"]
    bad["components"][0]["params"] = 1.5
    bad["components"][0]["calls"] = 0
    del bad["machine"]
    errors = validate(bad, schema)
    assert any("backends[0]" in e for e in errors)
    assert any("params: expected type integer" in e for e in errors)
    assert any("calls: expected >= 1" in e for e in errors)
    assert any("missing required property 'machine'" in e for e in errors)
    bad = json.loads(json.dumps(good))
    bad["components"][0]["latency_ms"]["torch"] = "fast"
    bad["components"][0]["unavailable"]["torch"] = True
    assert len(validate(bad, schema)) == 2


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--backend", "torch,tpu"], "unknown: tpu"),
        (["--nfe", "0"], "--nfe: expected an integer >= 1, got 0"),
        (["--nfe", "-3"], "--nfe: expected an integer >= 1"),
        (["--batch", "x"], "--batch: expected an integer >= 1"),
        (["--model", "no_such_pkg.mod:make"], "cannot import 'no_such_pkg.mod'"),
        (["--model", "no_colon"], "expected 'package.module:factory'"),
        (["--model", f"{__name__}:missing"], "has no attribute 'missing'"),
        (["--model", f"{__name__}:not_a_module"], "returned dict; expected an nn.Module"),
        (["--model", f"{__name__}:exploding"], "the factory raised RuntimeError: no weights"),
        (["no-such-preset"], "unknown model 'no-such-preset': presets are dp-t"),
        (["dp-t", "--model", MODEL], "not both"),
        # a missing directory is created on write; a file where a directory belongs is refused
        (["--json", f"{__file__}/out.json"], f"({__file__} is not a directory)"),
        (["--plot", f"{__file__}/out.png"], f"({__file__} is not a directory)"),
        (["--budget", "nan"], "--budget: expected a finite number > 0, got nan"),
        (["--budget", "0"], "--budget: expected a finite number > 0, got 0"),
        (["--scheme", "5:4"], "--scheme: scheme '5:4': N must be <= M"),
        (["--score", "best"], "--score: expected one of"),
        (["--plot", "out.svg"], "expected a .png file"),
        (["--compare"], "--compare needs a compressed variant"),
    ],
)
def test_bad_input_is_one_line_exit_2(capsys, argv, message):
    code, _, err = run(capsys, "analyze", *argv)
    assert code == 2
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_export_path_in_missing_directory(capsys):
    code, _, err = run(capsys, "export", "--model", MODEL, "--out", f"{__file__}/p.onnx")
    assert code == 2 and f"({__file__} is not a directory)" in err
    code, _, err = run(capsys, "export", "--model", MODEL, "--out", "p.mlpackage")
    assert code == 2 and "expected a .onnx file" in err


def test_list_models_and_nfe_without_compare(capsys):
    code, out, _ = run(capsys, "analyze", "--list-models")
    assert code == 0 and "dp-t\t" in out and "dp-t-lowdim\t" in out
    code, out, err = run(
        capsys,
        "analyze",
        "--model",
        MODEL,
        "--backend",
        "torch",
        "--nfe",
        "3",
        "--sampler",
        "ddim",
        *FAST,
    )
    assert code == 0, err
    assert "DDIMSampler, NFE 3" in out


def test_help_lists_subcommands(capsys):
    assert main([]) == 2
    assert "analyze" in capsys.readouterr().out


def test_sampler_choices_are_the_registry_kinds():
    from policyprune.cli import SAMPLER_KINDS
    from policyprune.sampling.registry import SAMPLERS

    assert SAMPLER_KINDS == SAMPLERS
