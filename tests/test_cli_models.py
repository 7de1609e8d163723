"""How the CLI finds models (#16 items 2 and 5): ``--model`` factories in the current
directory, ``analyze DIR`` for a model written by ``save_pruned``, one-line errors that keep the
adapters' reasons, and a model whose shapes cannot be inferred (one line, exit 2)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

import policyprune as pp
from conftest import tiny_dpt
from policyprune.cli import main

FAST = "--backend torch --nfe 2 --repeats 2 --warmup 0 --budget 0.2 --quiet".split()

MYMODEL = '''
import torch
from torch import nn


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.inp = nn.Linear(2, 16)
        self.blocks = nn.ModuleList(
            [nn.TransformerEncoderLayer(16, 2, 32, dropout=0.0, batch_first=True) for _ in range(2)]
        )

    def forward(self, sample, t, obs):
        h = self.inp(sample) + obs[:, None] + t.float()[:, None, None]
        for block in self.blocks:
            h = block(h)
        return h[..., :2]


def make():
    """Shapes known: the model with one denoiser call's inputs."""
    import policyprune as pp

    ex = pp.DenoiserInputs(torch.zeros(1, 4, 2), torch.tensor([3]), {"obs": torch.zeros(1, 16)})
    return Net(), ex


def bare():
    """Shapes unknown: the generic fallback cannot guess them."""
    return Net()


def unmatched():
    return nn.Linear(2, 2)
'''


def tiny4():
    """The unpruned architecture of the saved model below."""
    return tiny_dpt(4, seed=3)


def tiny2():
    """Another architecture (2 layers): the saved 4-layer weights do not fit it."""
    return tiny_dpt(2, seed=3)


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def user_dir(tmp_path, monkeypatch):
    """A directory holding mymodel.py, made the current directory; neither it nor '' is on
    sys.path (as for the installed console script), and mymodel is not imported yet."""
    (tmp_path / "mymodel.py").write_text(MYMODEL)
    monkeypatch.chdir(tmp_path)
    kept = [p for p in sys.path if p not in ("", ".", str(tmp_path))]
    monkeypatch.setattr(sys, "path", kept)
    monkeypatch.delitem(sys.modules, "mymodel", raising=False)
    yield tmp_path
    sys.modules.pop("mymodel", None)


def test_a_factory_in_the_current_directory_is_found(user_dir, capsys):
    path = user_dir / "out.json"
    code, _, err = run(capsys, "analyze", "--model", "mymodel:make", "--json", str(path), *FAST)
    assert code == 0, err
    (den,) = json.loads(path.read_text())["components"]
    assert den["params"] == sum(p.numel() for p in sys.modules["mymodel"].Net().parameters())


def test_shapes_that_cannot_be_inferred_are_one_line_exit_2(user_dir, capsys):
    code, _, err = run(capsys, "analyze", "--model", "mymodel:bare", *FAST)
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "cannot infer the input shapes of Net (adapter 'generic')" in err
    assert "policyprune.DenoiserInputs" in err


def test_no_adapter_matches_keeps_every_reason_on_one_line(user_dir, capsys):
    code, _, err = run(capsys, "analyze", "--model", "mymodel:unmatched", *FAST)
    assert code == 2
    assert err.count("\n") == 1 and "no adapter matches" in err
    for name in pp.available_adapters():
        assert f"- {name}:" in err  # each bundled adapter's reason survives
    assert "generic fallback:" in err


@pytest.mark.slow
def test_the_console_script_imports_from_its_working_directory(tmp_path):
    (tmp_path / "mymodel.py").write_text(MYMODEL)
    script = Path(sys.executable).with_name("policyprune")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [str(script), "analyze", "--model", "mymodel:make", *FAST],
        cwd=tmp_path,
        env={**env, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "mymodel:make" in proc.stdout


def saved_pruned(directory: Path) -> nn.Module:
    model = tiny4()
    result = pp.selection_result(model, "2:4", method="first")
    pp.apply_prune(model, result)
    pp.save_pruned(model, result, directory)
    return model


def test_analyze_a_directory_written_by_save_pruned(tmp_path, capsys):
    pruned = saved_pruned(tmp_path / "pruned")
    path = tmp_path / "out.json"
    code, _, err = run(
        capsys,
        "analyze",
        str(tmp_path / "pruned"),
        "--model",
        f"{__name__}:tiny4",
        "--json",
        str(path),
        *FAST,
    )
    assert code == 0, err
    doc = json.loads(path.read_text())
    assert doc["params_total"] == sum(p.numel() for p in pruned.parameters())
    assert doc["params_total"] < sum(p.numel() for p in tiny4().parameters())
    assert any("kept decoder: [0, 1]" in n for n in doc["notes"]), doc["notes"]
    assert doc["model"].startswith("pruned (pruned)")


class Stack(nn.Module):
    """A model no bundled family describes (the generic fallback finds its blocks)."""

    def __init__(self):
        super().__init__()
        self.blocks = nn.ModuleList(
            [nn.TransformerEncoderLayer(16, 2, 32, dropout=0.0, batch_first=True) for _ in range(4)]
        )

    def forward(self, sample, t):
        for block in self.blocks:
            sample = block(sample)
        return sample


def test_analyze_a_directory_explains_what_it_needs(tmp_path, capsys):
    saved_pruned(tmp_path / "pruned")
    stack = Stack()
    result = pp.selection_result(stack, "2:4", method="first")
    pp.save_pruned(pp.apply_prune(stack, result), result, tmp_path / "generic")
    code, _, err = run(capsys, "analyze", str(tmp_path / "generic"), *FAST)
    assert code == 2 and err.count("\n") == 1
    assert "needs its unpruned architecture: pass --model package.module:factory" in err
    # a bundled family's directory describes its model (#19): no --model needed
    code, _, err = run(capsys, "analyze", str(tmp_path / "pruned"), *FAST)
    assert code == 0, err
    code, _, err = run(capsys, "analyze", str(tmp_path), "--model", f"{__name__}:tiny4", *FAST)
    assert code == 2 and "expected a directory written by save_pruned" in err
    # The wrong architecture: one line naming the directory, never a traceback.
    code, _, err = run(
        capsys, "analyze", str(tmp_path / "pruned"), "--model", f"{__name__}:tiny2", *FAST
    )
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err


def test_saved_model_weights_are_the_ones_analyzed(tmp_path, capsys):
    # The spec's policy is the saved one (weights loaded), not a fresh one of the same shape.
    from policyprune.cli import resolve_spec

    pruned = saved_pruned(tmp_path / "pruned")
    spec = resolve_spec(str(tmp_path / "pruned"), f"{__name__}:tiny4", batch=1)
    for (k, v), (k2, v2) in zip(spec.policy.state_dict().items(), pruned.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
