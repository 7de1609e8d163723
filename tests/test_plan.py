"""``policyprune plan``: the planner on synthetic latency tables (choice within budget, quality
-aware choice, Pareto front, a budget nobody meets, ties), the table's JSON round trip and
validation, the CLI reading a saved table, and one real (tiny) measurement."""

from __future__ import annotations

import json

import pytest

from conftest import ROOT, tiny_dpt
from policyprune.bench.plan import (
    FORMAT,
    LatencyTable,
    PlanRow,
    Quality,
    choose,
    measure,
    pareto_front,
    quality_from_json,
    read_quality,
    scheme_key,
    with_quality,
)
from policyprune.bench.spec import PolicySpec
from policyprune.cli import main
from policyprune.errors import InvalidValue

ORT = "onnxruntime"


def row(scheme: str, nfe: int, ms: float, precision: str = "fp32", **kw) -> PlanRow:
    n, m = (int(x) for x in scheme.split(":"))
    depth = kw.pop("depth", 8 * n // m)
    return PlanRow(scheme, depth, nfe, precision, kw.pop("backend", ORT), ms, **kw)


# A DP-T-like table: latency ~ encoder + depth x NFE.
SYNTH = [
    row("8:8", 1, 1.20, params=570_000, gflops=0.016),
    row("8:8", 4, 4.10, params=570_000, gflops=0.064),
    row("8:8", 100, 120.0, params=570_000, gflops=1.59),
    row("4:8", 1, 0.55, params=303_000, gflops=0.008),
    row("4:8", 2, 1.05, params=303_000, gflops=0.016),
    row("4:8", 4, 2.20, params=303_000, gflops=0.032),
    row("2:8", 1, 0.31, params=170_000, gflops=0.004),
    row("2:8", 2, 0.58, params=170_000, gflops=0.008),
    row("2:8", 4, 1.10, params=170_000, gflops=0.016),
]
QUALITY = {
    ("full", 100): Quality(1.0, "teacher-ddpm100"),
    ("4:8", 4): Quality(0.865, "lightdp-4-8-traj4", "traj"),
    ("4:8", 2): Quality(0.652, "lightdp-4-8-traj2", "traj"),
    ("4:8", 1): Quality(0.412, "lightdp-4-8-traj1", "traj"),
    ("2:8", 4): Quality(0.594, "lightdp-2-8-traj4", "traj"),
    ("2:8", 2): Quality(0.624, "lightdp-2-8-traj2", "traj"),
    ("2:8", 1): Quality(0.265, "lightdp-2-8-traj1", "traj"),
}


def labels(rows):
    return [r.label for r in rows]


# ---- the planner ----------------------------------------------------------------------------
def test_choice_without_quality_is_the_least_compressed_that_fits():
    c = choose(SYNTH, budget_ms=2.0)
    assert c.fits and c.row.label == "8:8 x NFE 1"  # deepest first, then NFE
    assert c.candidates == 6 and "least compressed" in c.rule
    assert choose(SYNTH, budget_ms=1.0).row.label == "4:8 x NFE 1"
    assert choose(SYNTH, budget_ms=500).row.label == "8:8 x NFE 100"
    # exactly on the budget fits
    assert choose(SYNTH, budget_ms=4.10).row.label == "8:8 x NFE 4"


def test_choice_with_quality_takes_the_best_retention_within_budget():
    rows = with_quality(SYNTH, QUALITY)
    c = choose(rows, budget_ms=2.0)
    assert c.row.label == "4:8 x NFE 2" and c.row.quality == pytest.approx(0.652)
    assert "best expected quality" in c.rule and "lightdp-4-8-traj2" in c.message()
    assert choose(rows, budget_ms=3.0).row.label == "4:8 x NFE 4"
    # 8:8 x NFE 1 fits and is deeper, but has no quality measurement: not preferred
    assert choose(rows, budget_ms=1.5).row.label == "4:8 x NFE 2"
    assert choose(rows, budget_ms=1.0).row.label == "2:8 x NFE 2"
    # a quality table none of the fitting rows is in: the compute rule, said so
    only_teacher = with_quality(SYNTH, {("full", 100): Quality(1.0, "teacher")})
    c = choose(only_teacher, budget_ms=2.0)
    assert c.row.label == "8:8 x NFE 1" and "no configuration within budget" in c.rule


def test_quality_ties_go_to_the_lower_latency():
    rows = [
        row("4:8", 4, 2.2, quality=0.8),
        row("2:8", 4, 1.1, quality=0.8),
        row("8:8", 1, 1.2, quality=0.7),
    ]
    assert choose(rows, 3.0).row.label == "2:8 x NFE 4"


def test_compute_ties_go_to_precision_bits_then_lower_latency():
    rows = [
        row("4:8", 4, 2.0, "fp16"),
        row("4:8", 4, 2.5, "fp32"),
        row("4:8", 1, 0.4, depth=4),
        row("2:4", 1, 0.3, depth=4),  # same depth and NFE as 4:8 x 1, faster
    ]
    assert choose(rows, 3.0).row.key == ("4:8", 4, "fp32", ORT)
    assert choose(rows, 2.2).row.key == ("4:8", 4, "fp16", ORT)
    assert choose(rows, 1.0).row.label == "2:4 x NFE 1"


def test_a_budget_nobody_meets_names_the_fastest():
    c = choose(SYNTH, budget_ms=0.2)
    assert not c.fits and c.row is None and c.candidates == 0
    assert c.fastest.label == "2:8 x NFE 1"
    assert c.message() == (
        "no configuration meets the 0.2 ms budget on onnxruntime: the fastest is 2:8 x NFE 1 "
        "(fp32) at 0.31 ms"
    )
    assert c.to_json()["choice"] is None and c.to_json()["fastest"]["latency_ms"] == 0.31


def test_choose_rejects_a_bad_budget_and_no_rows():
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(InvalidValue, match="budget_ms: expected a finite number > 0"):
            choose(SYNTH, bad)
    with pytest.raises(InvalidValue, match="rows: expected at least one configuration"):
        choose([], 1.0)


def test_pareto_front_removes_dominated_rows():
    # cost only: a row is dominated by a faster one at least as deep with at least its NFE
    slow = row("4:8", 1, 1.5)  # slower than 8:8 x 1, shallower, same NFE: dominated
    front = pareto_front([*SYNTH[:3], slow, SYNTH[5]])
    assert labels(front) == ["8:8 x NFE 1", "4:8 x NFE 4", "8:8 x NFE 4", "8:8 x NFE 100"]
    # with quality: latency vs retention; rows without a quality measurement are left out
    rows = with_quality(SYNTH, QUALITY)
    front = pareto_front(rows)
    assert labels(front) == [
        "2:8 x NFE 1",
        "4:8 x NFE 1",
        "2:8 x NFE 2",
        "4:8 x NFE 2",
        "4:8 x NFE 4",
        "8:8 x NFE 100",
    ]
    # 2:8 x 4 (1.10 ms, 0.594) is beaten by 4:8 x 2 (1.05 ms, 0.652)
    assert "2:8 x NFE 4" not in labels(front)
    # every dropped row with a quality is dominated by one on the front
    for r in rows:
        if r.quality is not None and r not in front:
            assert any(f.latency_ms <= r.latency_ms and f.quality >= r.quality for f in front)


def test_pareto_front_keeps_equal_rows_and_checks_keys():
    a, b = row("4:8", 2, 1.0), row("2:4", 2, 1.0, depth=4)
    assert labels(pareto_front([a, b])) == ["4:8 x NFE 2", "2:4 x NFE 2"]
    assert labels(pareto_front(SYNTH, keys=["latency_ms"])) == ["2:8 x NFE 1"]
    assert labels(pareto_front(SYNTH, keys=["latency_ms", "gflops"])) == [
        "2:8 x NFE 1",
        "4:8 x NFE 1",
        "4:8 x NFE 2",
        "4:8 x NFE 4",
        "8:8 x NFE 4",
        "8:8 x NFE 100",
    ]
    with pytest.raises(InvalidValue, match="keys: expected names from"):
        pareto_front(SYNTH, keys=["speed"])


def test_precision_is_a_column_the_front_respects():
    fp32, fp16 = row("4:8", 4, 2.2), row("4:8", 4, 1.4, "fp16")
    # fp16 is faster but has fewer bits: neither dominates the other
    assert len(pareto_front([fp32, fp16])) == 2
    assert len(pareto_front([fp32, row("4:8", 4, 2.5, "fp16")])) == 1


# ---- quality tables -------------------------------------------------------------------------
def test_pusht_table2_maps_scheme_and_nfe_to_the_best_retention():
    q = read_quality(ROOT / "benchmarks/pusht/results/pusht_table2.json")
    doc = json.loads((ROOT / "benchmarks/pusht/results/pusht_table2.json").read_text())
    for r in doc["rows"]:
        key = (scheme_key(r["scheme"]), r["nfe"])
        if r.get("primary_training_seed") is False:  # a second seed / variant: not a choice
            assert q[key].source != r["cell"]
            continue
        assert q[key].retention >= r["retention"]
    assert q[("full", 100)] == Quality(1.0, "teacher-ddpm100", None)
    # 4:8 x 4 has cm, traj, first-N and SVD-only cells: the best one wins
    assert q[("4:8", 4)].source == "lightdp-4-8-traj4" and q[("4:8", 4)].kind == "traj"
    assert q[("2:8", 2)].source == "lightdp-2-8-traj2"
    assert len(q) == 7  # teacher + {4:8, 2:8} x {1, 2, 4}
    rows = with_quality([row("8:8", 100, 90.0), row("4:8", 4, 2.0), row("8:8", 4, 4.0)], q)
    assert [r.quality_source for r in rows] == ["teacher-ddpm100", "lightdp-4-8-traj4", None]


def test_quality_files_are_validated():
    assert quality_from_json([{"scheme": "D4/4-8", "nfe": 4, "retention": 0.5}]) == {
        ("4:8", 4): Quality(0.5, "row 0")
    }
    assert quality_from_json([{"nfe": 4, "retention": None}, {"nfe": 1, "retention": 0.2}]) == {
        ("full", 1): Quality(0.2, "row 1")
    }
    cases = [
        ({"rows": "x"}, "rows: expected a list of rows"),
        ([{"nfe": 4}], "rows[0]: expected a field 'retention'"),
        ([{"nfe": 0, "retention": 0.5}], "rows[0].nfe: expected an integer >= 1, got 0"),
        ([{"nfe": 1, "retention": "high"}], "rows[0].retention: expected a finite number >= 0"),
        ([{"nfe": 1, "retention": 0.5, "scheme": "9:8"}], "rows[0].scheme: expected an 'N:M'"),
        ([{"nfe": 1, "retention": None}], "rows: expected at least one row with a retention"),
    ]
    for doc, message in cases:
        with pytest.raises(InvalidValue) as err:
            quality_from_json(doc)
        assert message in str(err.value)


# ---- the table as JSON ----------------------------------------------------------------------
def test_json_round_trip(tmp_path):
    table = LatencyTable(
        with_quality(SYNTH, QUALITY),
        model="synthetic",
        settings={"threads": 1, "timed_calls": 45},
        machine={"cpu_count": 2},
        notes=["synthetic"],
    )
    path = table.save(tmp_path / "sub" / "t.json", plan={"front": ["x"]})
    doc = json.loads(path.read_text())
    assert doc["format"] == FORMAT and doc["plan"] == {"front": ["x"]}
    assert "quality" not in doc["rows"][0]  # 8:8 x 1 has no quality: the field is left out
    back = LatencyTable.load(path)
    assert back == table


def _doc(**row_fields):
    good = {"scheme": "4:8", "depth": 4, "nfe": 4, "precision": "fp32", "backend": ORT}
    return {"format": FORMAT, "rows": [{**good, "latency_ms": 2.0, **row_fields}]}


@pytest.mark.parametrize(
    ("doc", "field", "message"),
    [
        ([], "document", "expected a JSON object, got list"),
        ({"rows": []}, "format", "expected 'policyprune.latency-table/1', got None"),
        ({"format": FORMAT, "rows": []}, "rows", "expected a non-empty list of rows, got []"),
        ({**_doc(), "extra": 1}, "document", "got ['extra']"),
        (_doc(latency_ms=float("nan")), "rows[0].latency_ms", "finite number > 0, got nan"),
        (_doc(latency_ms=float("inf")), "rows[0].latency_ms", "finite number > 0, got inf"),
        (_doc(latency_ms=0), "rows[0].latency_ms", "finite number > 0, got 0"),
        (_doc(latency_ms="2"), "rows[0].latency_ms", "finite number > 0, got '2'"),
        (_doc(p90_ms=-1.0), "rows[0].p90_ms", "finite number > 0, got -1.0"),
        (_doc(nfe=2.5), "rows[0].nfe", "an integer >= 1, got 2.5"),
        (_doc(depth=True), "rows[0].depth", "an integer >= 1, got True"),
        (_doc(params=-3), "rows[0].params", "an integer >= 0, got -3"),
        (_doc(scheme="5:4"), "rows[0].scheme", "N must be <= M"),
        (_doc(precision="fp8"), "rows[0].precision", "expected one of ['fp32', 'fp16'"),
        (_doc(backend="tpu"), "rows[0].backend", "expected one of ['coreml', 'executorch'"),
        (_doc(speed=1), "rows[0]", "got unknown ['speed']"),
        (
            {"format": FORMAT, "rows": [{"scheme": "4:8", "nfe": 1}]},
            "rows[0]",
            "got no ['depth', 'precision', 'backend', 'latency_ms']",
        ),
        ({**_doc(), "model": 3}, "model", "expected a string, got 3"),
        ({**_doc(), "notes": "x"}, "notes", "expected a JSON list"),
    ],
)
def test_json_validation_names_the_field(doc, field, message):
    with pytest.raises(InvalidValue) as err:
        LatencyTable.from_json(doc)
    assert err.value.field == field
    assert message in str(err.value)


def test_duplicate_rows_and_bad_files_are_refused(tmp_path):
    doc = _doc()
    doc["rows"].append(dict(doc["rows"][0]))
    with pytest.raises(InvalidValue, match=r"rows\[1\]: expected one row per scheme"):
        LatencyTable.from_json(doc)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InvalidValue, match="bad.json: expected a JSON latency table"):
        LatencyTable.load(bad)
    bad.write_text(json.dumps(_doc(latency_ms=-1)))
    with pytest.raises(InvalidValue, match=r"bad.json: rows\[0\].latency_ms"):
        LatencyTable.load(bad)
    with pytest.raises(FileNotFoundError):
        LatencyTable.load(tmp_path / "missing.json")


# ---- the command, on a saved table (nothing is timed) ---------------------------------------
@pytest.fixture
def saved(tmp_path):
    rows = [*SYNTH, row("4:8", 4, 3.0, backend="torch")]
    return LatencyTable(rows, "synthetic", {"threads": 1}).save(tmp_path / "table.json")


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_plans_from_a_measurement(saved, tmp_path, capsys):
    quality = ROOT / "benchmarks/pusht/results/pusht_table2.json"
    out_json = tmp_path / "plan.json"
    code, out, err = run(
        capsys,
        "plan",
        "--measurement",
        saved,
        "--backend",
        "ort",
        "--budget-ms",
        "2",
        "--quality",
        quality,
        "--json",
        out_json,
    )
    assert code == 0, err
    # the choice follows the committed Table 2: the best retention among the synthetic rows
    # within 2 ms (of each cell's rows, the best; variants and second seeds left out)
    best: dict[tuple[str, int], tuple[float, str]] = {}
    for r in json.loads(quality.read_text())["rows"]:
        if r.get("retention") is None or r.get("primary_training_seed") is False:
            continue
        key = (r["scheme"] or "8:8", r["nfe"])
        best[key] = max(best.get(key, (-1.0, "")), (r["retention"], r["cell"]))
    fits = [x for x in SYNTH if x.backend == ORT and x.latency_ms <= 2 and (x.scheme, x.nfe) in best]
    pick = max(fits, key=lambda x: (best[(x.scheme, x.nfe)][0], -x.latency_ms))
    retention, cell = best[(pick.scheme, pick.nfe)]
    assert f"choice: {pick.scheme} x NFE {pick.nfe} (fp32, depth {pick.depth})" in out, out
    assert f"expected retention {retention * 100:.1f}% ({cell})" in out, out
    assert "Pareto front (latency vs quality)" in out and "lightdp-4-8-traj4" in out
    doc = json.loads(out_json.read_text())
    assert doc["plan"]["choice"]["choice"]["scheme"] == pick.scheme
    assert doc["plan"]["front_keys"] == ["latency_ms", "quality"]
    assert doc["plan"]["quality_file"] == str(quality)
    # what --json wrote is a measurement again
    code, out, err = run(capsys, "plan", "--measurement", out_json, "--backend", ORT)
    assert code == 0, err
    assert "Pareto front (latency vs depth, NFE, precision)" in out


def test_cli_filters_a_measurement(saved, capsys):
    code, out, err = run(
        capsys,
        "plan",
        "--measurement",
        saved,
        "--backend",
        ORT,
        "--schemes",
        "4:8",
        "2:8",
        "--nfes",
        "1",
        "4",
        "--budget-ms",
        "1.5",
    )
    assert code == 0, err
    assert "choice: 4:8 x NFE 1 (fp32, depth 4) at 0.55 ms" in out
    assert "8:8" not in out


def test_cli_budget_nobody_meets_is_exit_1_and_names_the_fastest(saved, capsys):
    code, out, _ = run(
        capsys, "plan", "--measurement", saved, "--backend", ORT, "--budget-ms", "0.1"
    )
    assert code == 1
    assert (
        "no configuration meets the 0.1 ms budget on onnxruntime: the fastest is 2:8 x NFE 1" in out
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--budget-ms", "0"], "--budget-ms: expected a finite number > 0, got 0"),
        (["--budget-ms", "nan"], "--budget-ms: expected a finite number > 0, got nan"),
        (["--nfes", "0"], "--nfes: expected an integer >= 1, got 0"),
        (["--schemes", "9:8"], "--schemes: scheme: expected an 'N:M' scheme"),
        (["--schemes", "half"], "--schemes: scheme: expected an 'N:M' scheme"),
        (["--backend", "tpu"], "unknown: tpu"),
        (["--backend", "torch,ort"], "--backend: expected one backend"),
        (["--score", "best"], "--score: expected one of"),
        (["--plot", "out.svg"], "expected a .png file"),
        (["--json", f"{__file__}/out.json"], f"({__file__} is not a directory)"),
        (["--measurement", "no-such.json"], "no-such.json: no such latency table"),
        (["--quality", "no-such.json"], "no-such.json: no such quality table"),
        (["dp-t", "--measurement", "t.json"], "--measurement reads a saved table"),
        (["--precisions", "int4"], "--precisions int4: onnxruntime runs in ['fp32', 'fp16',"),
        (["--backend", "ort:int8-dynamic"], "give the backend's name only"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(capsys, argv, message):
    code, _, err = run(capsys, "plan", *argv)
    assert code == 2, err
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_cli_measurement_mismatches_are_exit_2(saved, capsys):
    code, _, err = run(capsys, "plan", "--measurement", saved)
    assert code == 2 and "has rows for onnxruntime, torch: pass --backend" in err
    code, _, err = run(capsys, "plan", "--measurement", saved, "--backend", "coreml")
    assert code == 2 and "no rows for backend coreml" in err
    code, _, err = run(capsys, "plan", "--measurement", saved, "--backend", ORT, "--nfes", "3")
    assert code == 2 and "--nfes 3: not in" in err and "(it has 1 4 100 2)" in err
    code, _, err = run(
        capsys, "plan", "--measurement", saved, "--backend", ORT, "--precisions", "fp16"
    )
    assert code == 2 and "--precisions fp16: not in" in err


def test_cli_plot(saved, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    png = tmp_path / "plan.png"
    code, out, err = run(
        capsys, "plan", "--measurement", saved, "--backend", ORT, "--budget-ms", "2", "--plot", png
    )
    assert code == 0, err
    assert png.read_bytes()[:4] == b"\x89PNG" and "wrote" in out


# ---- one real measurement -------------------------------------------------------------------
def tiny_spec():
    return PolicySpec.from_policy(tiny_dpt(2, seed=3), name="tiny")


def test_measure_checks_its_arguments():
    spec = tiny_spec()
    with pytest.raises(InvalidValue, match="precisions: expected a list of \\['fp32'\\]"):
        measure(spec, ["2:2"], [1], "torch", precisions=["fp16"])
    with pytest.raises(InvalidValue, match="precisions: expected a list of \\['fp32', 'fp16'"):
        measure(spec, ["2:2"], [1], ORT, precisions=["int4"])
    with pytest.raises(InvalidValue, match="backend: expected one backend name"):
        measure(spec, ["2:2"], [1], "onnxruntime:fp16")
    with pytest.raises(InvalidValue, match="scheme: expected an N:M scheme that tiles"):
        measure(spec, ["1:4"], [1], "torch")
    with pytest.raises(InvalidValue, match="nfe: expected an integer >= 1"):
        measure(spec, ["2:2"], [0], "torch")


@pytest.mark.slow
def test_measure_a_tiny_model_on_onnxruntime_and_torch(tmp_path):
    spec = tiny_spec()
    lines: list[str] = []
    fast = {"warmup": 0, "repeats": 3, "budget_s": 0.2}
    table = measure(spec, ["2:2", "1:2"], [1, 3], ORT, progress=lines.append, **fast)
    assert [(r.scheme, r.depth, r.nfe) for r in table.rows] == [
        ("2:2", 2, 1),
        ("2:2", 2, 3),
        ("1:2", 1, 1),
        ("1:2", 1, 3),
    ]
    for r in table.rows:
        assert r.backend == ORT and r.precision == "fp32" and r.latency_ms > 0
        assert r.min_ms <= r.latency_ms <= r.p90_ms
        assert r.basis == "encoders + denoiser/call x NFE" and r.timed_calls == 3
    full, cut = table.rows[1], table.rows[3]
    assert full.params > cut.params and full.gflops > cut.gflops
    # one per-call analysis per scheme serves both NFEs: the total is per call x NFE
    assert table.rows[1].latency_ms == pytest.approx(3 * table.rows[0].latency_ms, rel=1e-4)
    assert table.settings["graphs_timed"] == 2 and table.settings["timed_calls"] == 6
    assert any("1:2 x NFE 1" in line for line in lines)
    assert LatencyTable.load(table.save(tmp_path / "t.json")) == table
    # torch times the eager loop of every NFE (the whole sampler)
    table = measure(spec, ["1:2"], [1, 2], "torch", **fast)
    assert [r.basis for r in table.rows] == ["encoders + whole sampler"] * 2
    assert table.settings["graphs_timed"] == 4  # denoiser + sampler, per NFE


def tiny_factory():
    """A --model factory: a 2-layer DP-T."""
    return tiny_dpt(2, seed=4)


def test_cli_refuses_a_backend_that_cannot_run_here(capsys):
    import platform

    if platform.system() == "Darwin":
        pytest.skip("Core ML runs on macOS")
    code, _, err = run(capsys, "plan", "--model", f"{__name__}:tiny_factory", "--backend", "coreml")
    assert code == 2 and "--backend coreml: " in err and "macOS" in err


def test_cli_measures_and_plans(tmp_path, capsys):
    # torch: nothing is exported, about 3 s
    out_json = tmp_path / "plan.json"
    code, out, err = run(
        capsys,
        "plan",
        "--model",
        f"{__name__}:tiny_factory",
        "--backend",
        "torch",
        "--schemes",
        "2:2",
        "1:2",
        "--nfes",
        "1",
        "2",
        "--budget-ms",
        "1000",
        "--warmup",
        "0",
        "--repeats",
        "3",
        "--time-per-graph",
        "0.2",
        "--quiet",
        "--json",
        out_json,
    )
    assert code == 0, err
    assert "choice: 2:2 x NFE 2 (fp32, depth 2)" in out  # everything fits: the least compressed
    assert "timed 24 calls over 8 graphs (warm-up 0, at most 3 per graph)" in out
    table = LatencyTable.load(out_json)
    assert [r.label for r in table.rows] == [
        "2:2 x NFE 1",
        "2:2 x NFE 2",
        "1:2 x NFE 1",
        "1:2 x NFE 2",
    ]
    assert table.settings["sampler"] == "consistency" and table.settings["threads"] == 1
