"""benchmarks/pusht/table2.py: the issue #15 Table 2 scorer and the re-score command.

A tiny random teacher (2 layers, 16 wide) and tiny students (pruned copies saved like the
students runner does) are scored on 2 states per split, 1-2 seeds, 16 env steps: the schema,
the paired bootstrap, the cache (reused, invalidated by new weights), the targets with missing
rows, the re-score command's agreement with the table, and the CLI's bad-input errors.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("gym_pusht")

import policyprune as pp  # noqa: E402
from benchmarks.pusht import table2  # noqa: E402
from benchmarks.pusht.policy import ModelConfig, save_checkpoint  # noqa: E402
from policyprune.data import MinMaxNormalizer  # noqa: E402
from policyprune.distill import DistillConfig, DistributionMatchingConfig  # noqa: E402

CFG = ModelConfig(n_layer=2, n_head=2, n_emb=16)
FAST = {"n_states": 2, "max_steps": 16, "latency": False}


def _teacher(root: Path) -> Path:
    torch.manual_seed(0)
    model = CFG.build().eval()
    rng = np.random.default_rng(0)
    normalizer = MinMaxNormalizer.fit(
        {"obs": rng.uniform(0, 512, (64, 20)), "action": rng.uniform(0, 512, (64, 2))}
    )
    return save_checkpoint(root / "teacher", model, normalizer, CFG, {"step": 7})


def _student(root: Path, name: str, kind: str, seed: int = 0, scale: float = 1.0) -> Path:
    from benchmarks.pusht.policy import load_checkpoint

    teacher, *_ = load_checkpoint(root / "teacher")
    result = pp.selection_result(teacher, "1:2", method="first")
    model = pp.apply_prune(copy.deepcopy(teacher), result)
    with torch.no_grad():  # a different network from the teacher's
        for p in model.parameters():
            p.mul_(scale)
    d = root / "students" / name
    pp.save_pruned(model, result, d / "model")
    schedule = CFG.schedule()
    if kind == "cd":
        config, nfes = DistillConfig().resolve(schedule).to_dict(), [4, 1]
    else:
        config, nfes = DistributionMatchingConfig(nfe=2).resolve(schedule).to_dict(), [2]
    info = {
        "scheme": "1:2",
        "selection": "learned",
        "recipe": f"{kind}-test",
        "kind": kind,
        "config": config,
        "nfes": nfes,
        "steps": 10,
        "threads": 1,
        "cpu_minutes": {"stage1": 1.5, "distill": 2.25},
        "training_seed": seed,
        "teacher": {"path": str(root / "teacher"), "step": 7},
        "curve": [
            {"step": 5, "cpu_minutes": 1.0, "nfe4": {"score": 0.1, "success": 0.0}, "loss": 1},
            {"step": 10, "cpu_minutes": 2.0, "nfe4": {"score": 0.2, "success": 0.0}},
        ],
        "command": "test",
        "started": "2026-12-17T00:00:00+00:00",
        "finished": "2026-12-17T00:01:00+00:00",
    }
    (d / "student.json").write_text(json.dumps(info))
    return d


class Counter:
    """``table2.evaluate`` wrapped: counts the (cell-agnostic) rollout calls."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls = 0
        self.real = table2.evaluate
        monkeypatch.setattr(table2, "evaluate", self)

    def __call__(self, *a, **k):
        self.calls += 1
        return self.real(*a, **k)


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny teacher checkpoint and three student folders (no rollouts: fast)."""
    root = tmp_path_factory.mktemp("table2")
    _teacher(root)
    _student(root, "1-2-learned-cd", "cd", scale=0.9)
    _student(root, "1-2-learned-cd-seed1", "cd", seed=1, scale=0.8)
    _student(root, "1-2-learned-dmd", "dmd", scale=0.9)
    return root


@pytest.fixture(scope="module")
def scored(folders: Path) -> tuple[Path, dict]:
    """The table of ``folders`` (rollouts on 2 + 2 states, 2 seeds, 16 env steps)."""
    root = folders
    torch.set_num_threads(1)
    data = table2.score_table(
        [root / "students"],
        root / "teacher",
        seeds=(0, 1),
        out=root / "out",
        cache=root / "cache",
        teacher_samplers=root / "none.json",
        command="test",
        **FAST,
    )
    return root, data


@pytest.mark.slow
def test_schema_cells_and_fields(scored: tuple[Path, dict]) -> None:
    root, data = scored
    cells = [r["cell"] for r in data["rows"]]
    assert cells == [
        "teacher-ddpm100",
        "lightdp-1-2-cm4",
        "lightdp-1-2-cm1",
        "lightdp-1-2-cm4@seed1",
        "lightdp-1-2-cm1@seed1",
        "lightdp-1-2-dmd2",
    ]
    by = {r["cell"]: r for r in data["rows"]}
    for r in data["rows"]:
        assert r["n_states"] == 4  # 2 test + 2 held-out
        assert set(r["splits"]) == {"test", "held_out"}
        for s in r["splits"].values():
            assert np.asarray(s["per_seed_scores"]).shape == (2, 2)
        lo, hi = r["retention_ci95"]
        assert lo <= r["retention"] <= hi
        assert r["seeds"] == [0, 1]
    t = by["teacher-ddpm100"]
    assert t["nfe"] == 100 and t["depth"] == 2 and t["cpu_minutes"] is None
    assert t["retention"] == 1.0 and t["score"] > 0
    cm4 = by["lightdp-1-2-cm4"]
    assert cm4["cpu_minutes"] == pytest.approx(3.75)
    assert cm4["cpu_minutes_parts"] == {"stage1": 1.5, "distill": 2.25}
    assert cm4["depth"] == 1 and cm4["sampler"] == "cm" and cm4["kind"] == "cd"
    assert cm4["training_seed"] == 0 and by["lightdp-1-2-cm4@seed1"]["training_seed"] == 1
    assert cm4["curve"][0] == {
        "step": 5,
        "cpu_minutes": 1.0,
        "nfe4": {"score": 0.1, "success": 0.0},
    }
    # the row's score is re-derivable from its per-seed scores
    pooled = np.concatenate(
        [np.asarray(cm4["splits"][s]["per_seed_scores"]) for s in ("test", "held_out")], axis=1
    )
    assert cm4["score"] == pytest.approx(pooled.mean())
    assert cm4["retention"] == pytest.approx(cm4["score"] / t["score"])
    assert by["lightdp-1-2-dmd2"]["sampler"] == "dmd"
    assert data["header"]["state_sets"]["held_out"]["source_seeds"] == [10000, 10001]
    assert data["teacher_samplers"] is None
    assert [s["cells"] for s in data["students"]] == [
        ["lightdp-1-2-cm4", "lightdp-1-2-cm1"],
        ["lightdp-1-2-cm4@seed1", "lightdp-1-2-cm1@seed1"],
        ["lightdp-1-2-dmd2"],
    ]
    md = (root / "out" / "pusht_table2.md").read_text()
    assert "`lightdp-1-2-dmd2`" in md and "## Targets" in md
    assert json.loads((root / "out" / "pusht_table2.json").read_text())["rows"][1]["cell"] == (
        "lightdp-1-2-cm4"
    )


@pytest.mark.slow
def test_targets_missing_rows_are_missing(scored: tuple[Path, dict]) -> None:
    _, data = scored
    status = {t["target"]: t["status"] for t in data["targets"]}
    # only 1:2 students here: every retention / order target lacks its row
    assert [s for k, s in status.items() if "core-minutes" not in k] == ["missing"] * 5
    budget = next(t for t in data["targets"] if "core-minutes" in t["target"])
    assert budget["status"] == "met" and budget["measured"] == pytest.approx(3.75)


def test_targets_read_best_learned_row() -> None:
    def row(cell, score, sel="learned", scheme="4:8", nfe=4, kind="cd", primary=True):
        return {
            "cell": cell,
            "score": score,
            "score_std": 0.01,
            "selection": sel,
            "scheme": scheme,
            "nfe": nfe,
            "kind": kind,
            "retention": score / 0.5,
            "retention_ci95": [score / 0.5 - 0.02, score / 0.5 + 0.02],
            "primary_training_seed": primary,
            "cpu_minutes": 130.0,
            "student": cell,
        }

    rows = [
        row("lightdp-4-8-cm4", 0.45),
        row("lightdp-4-8-dmd4", 0.499, kind="dmd"),
        row("lightdp-4-8-cm4@seed1", 0.6, primary=False),
        row("svd-4-8-cm4", 0.40, sel="svd"),
        row("first-4-8-cm4", 0.41, sel="first"),
    ]
    t = {x["target"][:6]: x for x in table2.check_targets(rows)}
    d4 = t["D4/4-8"]
    assert d4["cell"] == "lightdp-4-8-dmd4" and d4["status"] == "met"  # 99.8 %, any method
    assert d4["ci95"] == pytest.approx([0.978, 1.018])
    assert [o["cell"] for o in d4["other_training_seeds"]] == []
    order = next(x for x in table2.check_targets(rows) if x["target"].startswith("D4:"))
    assert order["status"] == "met" and order["within_noise"]  # 0.40 < 0.41 within 0.02
    rows[-1]["score"] = 0.47
    order = next(x for x in table2.check_targets(rows) if x["target"].startswith("D4:"))
    assert order["status"] == "missed"
    budget = next(x for x in table2.check_targets(rows) if "core-minutes" in x["target"])
    assert budget["status"] == "missed"


def test_bootstrap_identical_is_exactly_one_and_degraded_lower() -> None:
    rng = np.random.default_rng(1)
    teacher = rng.uniform(0, 1, (3, 100))
    same = table2.bootstrap_retention(teacher, teacher.copy())
    assert same["retention"] == 1.0 and same["ci95"] == [1.0, 1.0]
    worse = teacher.copy()
    worse[:, :50] *= 0.5  # half the states lose half their score
    b = table2.bootstrap_retention(worse, teacher)
    assert b["ci95"][1] < 1.0 and b["ci95"][0] < b["retention"] < b["ci95"][1]
    assert b["retention"] == pytest.approx(worse.mean() / teacher.mean())
    # paired: the same state draw for both, so a constant factor has no width at all
    assert table2.bootstrap_retention(0.9 * teacher, teacher)["ci95"] == pytest.approx([0.9, 0.9])
    # fixed seed: reproducible; another seed: another interval
    assert table2.bootstrap_retention(worse, teacher)["ci95"] == b["ci95"]
    assert table2.bootstrap_retention(worse, teacher, seed=5)["ci95"] != b["ci95"]


def test_bootstrap_bad_shapes_and_zero_teacher() -> None:
    with pytest.raises(ValueError, match="student"):
        table2.bootstrap_retention(np.zeros((2, 3)), np.zeros((2, 4)))
    b = table2.bootstrap_retention(np.ones((1, 3)), np.zeros((1, 3)))
    assert b["retention"] is None and b["ci95"] is None and b["n_valid"] == 0


@pytest.mark.slow
def test_cache_reused_then_invalidated_by_new_weights(
    scored: tuple[Path, dict], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    root, data = scored
    count = Counter(monkeypatch)
    kw = dict(
        seeds=(0, 1), out=None, cache=root / "cache", teacher_samplers=root / "none.json", **FAST
    )
    again = table2.score_table([root / "students"], root / "teacher", **kw)
    assert count.calls == 0
    assert [r["score"] for r in again["rows"]] == [r["score"] for r in data["rows"]]
    # a third seed: only that seed is rolled out (6 cells x 2 splits)
    table2.score_table([root / "students"], root / "teacher", **{**kw, "seeds": (0, 1, 2)})
    assert count.calls == 12
    # retrain one student (new weights in the same folder): only its 2 cells x 2 splits x 2 seeds
    _student(root, "1-2-learned-dmd", "dmd", scale=0.7)
    count.calls = 0
    new = table2.score_table([root / "students"], root / "teacher", **kw)
    assert count.calls == 4 and new["rows"][-1]["cell"] == "lightdp-1-2-dmd2"
    # other states are another key too
    count.calls = 0
    table2.score_table(
        [root / "students" / "1-2-learned-cd"], root / "teacher", **{**kw, "n_states": 1}
    )
    assert count.calls == 3 * 2 * 2  # teacher + cm4 + cm1, 2 splits, 2 seeds


@pytest.mark.slow
def test_rescore_matches_the_table(
    scored: tuple[Path, dict], capsys, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root, data = scored
    by = {r["cell"]: r for r in data["rows"]}
    common = [
        "--splits",
        "test",
        "held_out",
        "--seeds",
        "0",
        "1",
        "--states",
        "2",
        "--max-steps",
        "16",
        "--teacher",
        str(root / "teacher"),
    ]
    res = table2.main(
        ["rescore", "--model", str(root / "students" / "1-2-learned-cd"), "--nfe", "4", *common]
    )
    out = json.loads(capsys.readouterr().out)
    assert list(out["cells"]) == ["lightdp-1-2-cm4"] == list(res["cells"])
    got = out["cells"]["lightdp-1-2-cm4"]["held_out"]
    assert got["per_seed_scores"] == by["lightdp-1-2-cm4"]["splits"]["held_out"]["per_seed_scores"]
    res = table2.main(
        [
            "rescore",
            "--model",
            str(root / "teacher"),
            "--sampler",
            "ddpm-100",
            "--cache",
            str(tmp_path / "cache"),
            *common[:-2],
        ]
    )
    capsys.readouterr()
    assert res["cells"]["teacher-ddpm100"]["test"]["score"] == pytest.approx(
        by["teacher-ddpm100"]["splits"]["test"]["score"]
    )
    # the teacher's rescore filled the table's cache: the table rolls out the students only
    count = Counter(monkeypatch)
    table2.score_table(
        [root / "students" / "1-2-learned-cd"],
        root / "teacher",
        seeds=(0, 1),
        out=None,
        cache=tmp_path / "cache",
        **FAST,
    )
    assert count.calls == 2 * 2 * 2  # cm4 + cm1, 2 splits, 2 seeds; the teacher from the cache


def test_duplicate_cell_is_an_error(folders: Path, tmp_path: Path) -> None:
    root = folders
    src = root / "students" / "1-2-learned-cd"
    for name in ("a", "b"):
        d = tmp_path / name
        (d / "model").mkdir(parents=True)
        for f in (src / "model").iterdir():
            (d / "model" / f.name).write_bytes(f.read_bytes())
        (d / "student.json").write_text((src / "student.json").read_text())
    with pytest.raises(ValueError, match="one student per cell"):
        table2.plan_cells(table2.find_students([tmp_path]))


def test_student_json_checked(tmp_path: Path) -> None:
    (tmp_path / "model").mkdir()
    (tmp_path / "student.json").write_text(json.dumps({"scheme": "4:8"}))
    with pytest.raises(ValueError, match="missing"):
        table2.load_student_info(tmp_path)
    info = {k: None for k in table2.REQUIRED} | {
        "scheme": "4:8",
        "selection": "learned",
        "kind": "dmd",
        "nfes": [1, 2],
    }
    (tmp_path / "student.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="exactly one NFE"):
        table2.load_student_info(tmp_path)


def test_cli_bad_inputs(folders: Path, tmp_path: Path, capsys) -> None:
    root = folders
    teacher = ["--teacher", str(root / "teacher")]
    cases = [
        (["--students", str(tmp_path / "nope"), *teacher], "--students: no such directory"),
        (["--students", str(tmp_path), *teacher], "--students: no student folder"),
        (["--students", str(root / "students"), "--splits", "train", *teacher], "--splits"),
        (["--students", str(root / "students"), "--seeds", *teacher], "--seeds"),
        (["--students", str(root / "students"), "--seeds", "1", "1", *teacher], "--seeds"),
        (["--students", str(root / "students"), "--teacher", str(tmp_path)], "--teacher"),
        (
            [
                "--students",
                str(root / "students"),
                "--states-file",
                str(tmp_path / "x.json"),
                *teacher,
            ],
            "--states-file",
        ),
        (["rescore", "--model", str(tmp_path / "nope")], "--model: no such directory"),
        (["rescore", "--model", str(root / "teacher"), "--nfe", "0"], "--nfe"),
    ]
    for argv, msg in cases:
        with pytest.raises(SystemExit) as err:
            table2.main(argv)
        assert err.value.code == 2, argv
        assert msg in capsys.readouterr().err, argv
    with pytest.raises(ValueError, match="--sampler"):
        table2.main(["rescore", "--model", str(root / "teacher"), "--sampler", "ddim-3"])
    with pytest.raises(ValueError, match="--model"):
        table2.main(["rescore", "--model", str(tmp_path), *teacher])


@pytest.mark.slow
def test_latency_rows(tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime")
    _teacher(tmp_path)
    _student(tmp_path, "1-2-learned-dmd", "dmd", scale=0.9)
    data = table2.score_table(
        [tmp_path / "students"],
        tmp_path / "teacher",
        seeds=(0,),
        out=tmp_path / "out",
        cache=tmp_path / "cache",
        teacher_samplers=tmp_path / "none.json",
        **{**FAST, "n_states": 1, "latency": True},
    )
    by = {r["cell"]: r for r in data["rows"]}
    teacher, dmd = by["teacher-ddpm100"], by["lightdp-1-2-dmd2"]
    # the 100-step teacher is timed as its 4-step graph and scaled by 25
    assert teacher["latency_extrapolated_from_nfe"] == 4
    assert data["latency"]["cells"]["teacher-ddpm100"]["median_ms"] == teacher["latency_ms"]
    assert dmd["latency_extrapolated_from_nfe"] is None and dmd["latency_ms"] > 0
    assert teacher["latency_ms"] > dmd["latency_ms"]
    assert (tmp_path / "onnx" / "teacher-ddpm100-nfe4.onnx").is_file()


def test_other_teacher_step_is_refused(
    folders: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = folders
    count = Counter(monkeypatch)
    src = root / "students" / "1-2-learned-cd"
    d = tmp_path / "s"
    (d / "model").mkdir(parents=True)
    for f in (src / "model").iterdir():
        (d / "model" / f.name).write_bytes(f.read_bytes())
    info = json.loads((src / "student.json").read_text())
    info["teacher"]["step"] = 8  # the scored teacher is at step 7
    (d / "student.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="teacher.step"):
        table2.score_table([d], root / "teacher", seeds=(0,), out=None, cache=None, **FAST)
    assert count.calls == 0  # refused before any rollout


def test_teacher_samplers_section_of_the_committed_audit() -> None:
    sec = table2.teacher_samplers_section(table2.TEACHER_SAMPLERS)
    raw = json.loads(table2.TEACHER_SAMPLERS.read_text())
    assert sec["command"] == raw["command"] and sec["teacher_step"] == raw["teacher"]["step"]
    by = {r["row"]: r for r in sec["rows"]}
    assert by["ddpm-100"]["retention_vs_ddpm100"] == pytest.approx(1.0)
    ref = next(r for r in raw["rows"] if r["row"] == "ddpm-100")
    for r in raw["rows"]:
        if not r["seeds"]:
            continue
        common = [s for s in r["seeds"] if s in ref["seeds"]]
        mine = np.mean([r["per_seed_mean"][r["seeds"].index(s)] for s in common])
        theirs = np.mean([ref["per_seed_mean"][ref["seeds"].index(s)] for s in common])
        assert by[r["row"]]["retention_vs_ddpm100"] == pytest.approx(mine / theirs)
        assert by[r["row"]]["paired_seeds"] == len(common)
    data = {
        "header": {
            "command": "c",
            "started": "s",
            "finished": "f",
            "machine": {},
            "load_avg_1m_start": 1.0,
            "load_avg_1m_end": 1.0,
            "teacher": {"path": "t", "step": 1},
            "states_file": "x",
            "state_sets": {},
            "splits": [],
            "seeds": [0],
            "threads": 1,
            "max_steps": 300,
            "retention": "r",
        },
        "rows": [],
        "targets": table2.check_targets([]),
        "teacher_samplers": sec,
    }
    md = table2.markdown(data)
    assert "| `ddim-100-clipeps` |" in md and "missing (no row)" in md


def test_readme_and_method_quote_the_recorded_table():
    """The headline retention numbers in README.md and docs/method.md are the result file's."""
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    rows = {
        r["cell"]: r
        for r in json.loads((root / "benchmarks/pusht/results/pusht_table2.json").read_text())[
            "rows"
        ]
    }
    readme = (root / "README.md").read_text()
    method = (root / "docs/method.md").read_text()
    for cell in ("lightdp-4-8-traj4", "lightdp-2-8-traj4", "lightdp-2-8-traj1"):
        pct = f"{100 * rows[cell]['retention']:.1f} %"
        assert pct in readme, (cell, pct)
        assert pct in method, (cell, pct)
    lo, hi = rows["lightdp-4-8-traj4"]["retention_ci95"]
    assert f"[{100 * lo:.1f}, {100 * hi:.1f}]" in readme
