"""A clone anywhere is complete: the data-dependent tests pass on a fresh ``git clone``.

The test clones the committed HEAD of this repository into a temporary folder with no
``../shared`` (or anything else) beside it, installs the clone the way a user does
(``pip install --no-deps -e``, into a throw-away virtual environment that sees this one's
third-party packages but not its editable policyprune), and runs every test that reads vendored
data there: the upstream-parity tests (DP-T, MDT-V, MoDE fixtures), the paper-config discovery
tests, the Push-T dataset, eval-state and smoke-sweep tests. They must all pass, none skipped.
It tests committed files only: vendored data that is not committed fails it.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from conftest import ROOT

# Test files (or node ids) that read tests/fixtures/ or benchmarks/pusht/data/. The torch.export
# tests of the model files read no data and are left out (-k below) to keep this run short.
DATA_TESTS = [
    "tests/test_dpt_model.py",
    "tests/test_mdtv_model.py",
    "tests/test_mode_model.py",
    "tests/test_bench_presets.py::test_denoiser_kwargs_are_the_fixture_configs",
    "tests/test_mdtv_mode_presets.py::test_kwargs_are_the_fixture_configs",
    "tests/test_mdtv_mode_presets.py::test_mdtv_components_params_and_encoder_outputs",
    "tests/test_mdtv_mode_presets.py::test_mode_components_params_and_encoder_outputs",
    "tests/test_adapter.py::test_dpt_discovery_at_paper_config",
    "tests/test_mdtv_adapter.py::test_discovery_at_paper_config",
    "tests/test_mode_adapter.py::test_discovery_at_paper_config_on_the_meta_device",
    "tests/test_replay_buffer.py",
    "tests/test_pusht_smoke.py",
]
# The three heaviest Push-T tests (an ONNX re-export, throughput timing, a teacher run) read the
# data through the same conftest constants as the smoke sweep kept here; the parent suite runs
# them on the same vendored files, so the clone skips their cost.
NOT_DATA = (
    "not torch_export and not test_export and not cached_onnx and not throughput_rows"
    " and not teacher_trains_on_its_own_threads"
)


def _git(*args: str, cwd: Path) -> str:
    return subprocess.run(
        ["git", *args], cwd=cwd, check=True, capture_output=True, text=True
    ).stdout.strip()


@pytest.mark.slow
def test_data_tests_pass_on_a_fresh_clone_with_no_shared_folder(tmp_path):
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip(f"not a git checkout (or no git): nothing to clone at {ROOT}")
    clone = tmp_path / "elsewhere" / "policyprune"
    _git("clone", "--quiet", "--no-hardlinks", str(ROOT), str(clone), cwd=tmp_path)
    assert _git("rev-parse", "HEAD", cwd=clone) == _git("rev-parse", "HEAD", cwd=ROOT)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["elsewhere"]
    assert sorted(p.name for p in clone.parent.iterdir()) == ["policyprune"]  # no ../shared

    # A virtual environment whose only view of this one is its site-packages as a plain path:
    # the .pth files there (this checkout's editable install) are not processed.
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / ("Scripts" if os.name == "nt" else "bin") / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    Path(site, "parent_env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONDONTWRITEBYTECODE": "1",
        "PIP_NO_INDEX": "1",  # nothing is downloaded: the clone builds from what is here
    }
    env.pop("PYTHONPATH", None)
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "-e", "."],
        cwd=clone,
        env=env,
        check=True,
        capture_output=True,
    )
    show = "import policyprune as p, policyprune.adapters as a; print(p.__file__, a.__file__)"
    where = subprocess.run(
        [str(python), "-c", show],
        cwd=tmp_path,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    assert all(Path(f).is_relative_to(clone) for f in where), where  # the clone's code runs

    run = subprocess.run(
        [str(python), "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", "-k", NOT_DATA]
        + DATA_TESTS,
        cwd=clone,
        env=env,
        capture_output=True,
        text=True,
    )
    tail = run.stdout[-4000:] + run.stderr[-2000:]
    assert run.returncode == 0, tail
    summary = run.stdout.strip().splitlines()[-1]
    assert re.search(r"\b\d{2,} passed\b", summary), summary
    assert "skipped" not in summary and "SKIPPED" not in run.stdout, tail
