"""Issue #17's catalogue of hostile inputs and faults: each gives a clear error (type asserted,
message naming the field or file) or the correct behaviour.

The 33 distinct inputs (issue item in brackets; ``E`` = parametrised in
``test_bad_input_is_a_clear_error``, else the named test):

Files and saves
 1. [1]  weights of one save + prune.json of another, same depth (E ``mixed-directory``)
 2. [1]  a kill between the directory swap's two renames (``test_kill_between_the_renames``)
 3. [1]  a kill mid-write: dead writer's temp dir, old-scheme temp files
         (``.model.*.tmp.safetensors``, ``.tmpXXXXXX``) (``test_kill_mid_write_leftovers``)
 4. [2]  prune.json with ``kept`` edited to other indices (E ``kept-edited``)
 5. [11] truncated model.safetensors (E ``truncated-weights``)
 6. [11] a pickle (torch.save) in model.safetensors' place (E ``pickle-weights``)
 7. [11] garbage prune.json (E ``garbage-prune-json``)
 8. [11] a directory saved from a model of another width (E ``other-width``)
 9. [12] full disk during a save (``test_full_disk``: tmpfs; skipped where mount is refused)
10. [-]  a read-only directory (``test_read_only_directory``: read-only mount, or skipped)
11. [13] save_pruned of the unpruned model with a 2:8 result (E ``save-unpruned-model``)
12. [13] save_pruned into a missing parent (``test_missing_parent_is_created``)
Numbers
13. [3]  prune_and_finetune(lr=-1) (E ``finetune-lr-negative``)
14. [3]  prune_and_finetune(lr=nan) (E ``finetune-lr-nan``)
15. [3]  PruneConfig(gate_lr_mult=nan) (E ``gate-lr-mult-nan``)
16. [3]  finalize from NaN gate probabilities (E ``finalize-nan-gates``)
17. [4]  PruneConfig(tau=(inf, 0.1)) (E ``tau-inf``)
18. [4]  DistillConfig(ema_start=nan) (E ``ema-nan``)
19. [4]  DistillConfig(loss="huber", huber_c=inf) (E ``huber-c-inf``)
20. [4]  ``policyprune analyze --budget nan`` (``test_cli_numbers_exit_2``)
21. [4]  ``python -m benchmarks.pusht.sweep --budget nan`` (``test_sweep_budget_nan``)
22. [5]  a NaN in a distillation batch (E ``distill-nan-batch``)
Types
23. [8]  PruneConfig(gate_lr_mult='10') (E ``gate-lr-mult-str``)
24. [8]  prune_and_finetune(prune_steps=2.5) (E ``prune-steps-float``)
25. [8]  prune_and_finetune(prune_steps='5') (E ``prune-steps-str``)
26. [8]  ``kept`` as a string (E ``kept-str``)
27. [8]  PruneConfig(groups='decoder') (E ``groups-str``)
28. [9]  ConsistencyDistiller(teacher, student, schedule, DistillConfig()) (E ``config-positional``)
29. [10] a student with another action dim (E ``student-action-dim``)
30. [10] a student with another horizon (E ``student-horizon``)
Export, CLI, concurrency
31. [7]  export of a gated, not finalized model (E ``export-gated``)
32. [#14.7] a bug inside a CLI command: traceback and exit 1, not "bad input" 2
         (``test_cli_bug_is_a_traceback_exit_1``)
33. [14] two processes recording 200 provenance entries each (``test_provenance_two_processes``)

Item 6 (resume bit-identical under SIGKILL) is the training layer's (tests of
``policyprune.train``); the many-SIGKILL version of items 1 is tests/test_atomic_kill.py.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import policyprune as pp
from conftest import tiny_dpt
from policyprune import atomic
from policyprune.errors import CorruptArtifact, InvalidType, InvalidValue, WriteFailed

ROOT = Path(__file__).resolve().parents[1]
NAN, INF = float("nan"), float("inf")


def pruned_pair(seed: int = 0, keep=(0, 2)):
    """A 4-block tiny DP-T cut to ``keep`` and its result (weights depend on ``seed``)."""
    m = tiny_dpt(4, seed=seed)
    result = pp.PruneResult(
        adapter="dpt", scheme="1:2", kept={"decoder": list(keep)}, original_depth={"decoder": 4}
    )
    return pp.apply_prune(m, result), result


def saved(tmp_path: Path, seed: int = 0, keep=(0, 2), name: str = "pruned") -> Path:
    model, result = pruned_pair(seed, keep)
    return pp.save_pruned(model, result, tmp_path / name)


def leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if ".tmp" in p.name or ".old" in p.name)


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def dead_token() -> str:
    return f"{atomic._HOST}-{dead_pid()}-abcdef"


# ---- the parametrised catalogue ---------------------------------------------------------------
def mixed_directory(tmp_path):
    a, b = saved(tmp_path, 1, name="a"), saved(tmp_path, 2, name="b")
    (a / "prune.json").write_bytes((b / "prune.json").read_bytes())
    pp.load_pruned(tiny_dpt(4), a)


def kept_edited(tmp_path):
    d = saved(tmp_path)
    doc = json.loads((d / "prune.json").read_text())
    doc["kept"] = {"decoder": [1, 3]}
    (d / "prune.json").write_text(json.dumps(doc))
    pp.load_pruned(tiny_dpt(4), d)


def truncated_weights(tmp_path):
    d = saved(tmp_path)
    blob = (d / "model.safetensors").read_bytes()
    (d / "model.safetensors").write_bytes(blob[: len(blob) // 2])
    pp.load_pruned(tiny_dpt(4), d)


def pickle_weights(tmp_path):
    d = saved(tmp_path)
    model, _ = pruned_pair()
    torch.save(model.state_dict(), d / "model.safetensors")
    pp.load_pruned(tiny_dpt(4), d)


def garbage_prune_json(tmp_path):
    d = saved(tmp_path)
    (d / "prune.json").write_text("{'kept': [0, 2],")
    pp.load_pruned(tiny_dpt(4), d)


def other_width(tmp_path):
    from policyprune.adapters.dpt import TransformerForDiffusion

    d = saved(tmp_path)
    wide = TransformerForDiffusion(
        2,
        2,
        horizon=8,
        n_obs_steps=2,
        cond_dim=10,
        n_layer=4,
        n_head=2,
        n_emb=48,
        causal_attn=True,
    )
    pp.load_pruned(wide, d)


def save_unpruned_model(tmp_path):
    m = tiny_dpt(8)
    result = pp.selection_result(m, "2:8", method="first")
    pp.save_pruned(m, result, tmp_path / "pruned")


def toy_loss(model, batch):
    a = pp.get_adapter(model)
    return a.denoise(model, batch.sample, batch.t, batch.cond).pow(2).mean()


def finetune(tmp_path, **kwargs):
    m = tiny_dpt(4)
    a = pp.get_adapter(m)
    batches = (a.example_inputs(m, 2) for _ in itertools.count())
    args = {"prune_steps": 2, "progress": False, **kwargs}
    pp.prune_and_finetune(m, toy_loss, batches, pp.PruneConfig(scheme="1:2"), **args)


def finalize_nan_gates(tmp_path):
    m = tiny_dpt(4)
    gates = pp.insert_gates(m, pp.PruneConfig(scheme="1:2"))
    with torch.no_grad():
        for logit in gates.logits:
            logit.fill_(NAN)
    pp.finalize(m)


def distill_nan_batch(tmp_path):
    from policyprune.distill import ConsistencyDistiller, distill
    from policyprune.sampling.schedules import DiscreteSchedule

    teacher = tiny_dpt(2)
    d = ConsistencyDistiller(teacher, copy.deepcopy(teacher), DiscreteSchedule.make(100))
    batch = {"action": torch.full((2, 8, 2), NAN), "cond": {"cond": torch.randn(2, 2, 10)}}
    opt = torch.optim.SGD(d.student.parameters(), lr=1e-3)
    distill(d, [batch], 2, opt, progress=False)


def distiller(student_kwargs=None, positional_config=False):
    from policyprune.adapters.dpt import TransformerForDiffusion
    from policyprune.distill import ConsistencyDistiller, DistillConfig
    from policyprune.sampling.schedules import DiscreteSchedule

    base = {
        "input_dim": 2,
        "output_dim": 2,
        "horizon": 8,
        "n_obs_steps": 2,
        "cond_dim": 10,
        "n_layer": 2,
        "n_head": 2,
        "n_emb": 16,
        "causal_attn": True,
    }
    teacher = TransformerForDiffusion(**base)
    student = TransformerForDiffusion(**{**base, **(student_kwargs or {})})
    args = [teacher, student, DiscreteSchedule.make(100)]
    if positional_config:
        args.append(DistillConfig())
    ConsistencyDistiller(*args)


def export_gated(tmp_path):
    from policyprune.deploy import export
    from policyprune.sampling import ConsistencySampler
    from policyprune.sampling.schedules import DiscreteSchedule

    m = tiny_dpt(4)
    pp.insert_gates(m, pp.PruneConfig(scheme="1:2"))
    export(
        ConsistencySampler(m, pp.get_adapter(m), DiscreteSchedule.make(100), nfe=1),
        tmp_path / "gated.onnx",
    )


def distill_config(**kwargs):
    from policyprune.distill import DistillConfig

    DistillConfig(**kwargs)


CASES = [
    # id, issue item, call(tmp_path), error type, substrings the message must contain
    (
        "mixed-directory",
        1,
        mixed_directory,
        CorruptArtifact,
        ["model.safetensors", "different saves"],
    ),
    ("kept-edited", 2, kept_edited, CorruptArtifact, ["prune.json", "kept"]),
    ("finetune-lr-negative", 3, lambda p: finetune(p, lr=-1.0), InvalidValue, ["lr"]),
    ("finetune-lr-nan", 3, lambda p: finetune(p, lr=NAN), InvalidValue, ["lr", "nan"]),
    (
        "gate-lr-mult-nan",
        3,
        lambda p: pp.PruneConfig(gate_lr_mult=NAN),
        InvalidValue,
        ["gate_lr_mult", "nan"],
    ),
    ("finalize-nan-gates", 3, finalize_nan_gates, ValueError, ["nan"]),
    ("tau-inf", 4, lambda p: pp.PruneConfig(tau=(INF, 0.1)), InvalidValue, ["tau", "inf"]),
    ("ema-nan", 4, lambda p: distill_config(ema_start=NAN), ValueError, ["ema_start"]),
    (
        "huber-c-inf",
        4,
        lambda p: distill_config(loss="huber", huber_c=INF),
        ValueError,
        ["huber_c"],
    ),
    ("distill-nan-batch", 5, distill_nan_batch, FloatingPointError, ["step 1"]),
    ("export-gated", 7, export_gated, InvalidValue, ["sampler", "finalize"]),
    (
        "gate-lr-mult-str",
        8,
        lambda p: pp.PruneConfig(gate_lr_mult="10"),
        InvalidType,
        ["gate_lr_mult", "'10'"],
    ),
    (
        "prune-steps-float",
        8,
        lambda p: finetune(p, prune_steps=2.5),
        InvalidType,
        ["prune_steps", "2.5"],
    ),
    (
        "prune-steps-str",
        8,
        lambda p: finetune(p, prune_steps="5"),
        InvalidType,
        ["prune_steps", "'5'"],
    ),
    (
        "kept-str",
        8,
        lambda p: pp.PruneResult(
            adapter="dpt", scheme="1:2", kept={"decoder": "02"}, original_depth={"decoder": 4}
        ),
        InvalidType,
        ["kept['decoder']", "str"],
    ),
    (
        "groups-str",
        8,
        lambda p: pp.PruneConfig(groups="decoder"),
        InvalidType,
        ["groups", "'decoder'"],
    ),
    (
        "config-positional",
        9,
        lambda p: distiller(positional_config=True),
        InvalidType,
        ["adapter", "DistillConfig", "config="],
    ),
    (
        "student-action-dim",
        10,
        lambda p: distiller({"output_dim": 3}),
        InvalidValue,
        ["student", "output shape (1, 8, 2)", "(1, 8, 3)"],
    ),
    (
        "student-horizon",
        10,
        lambda p: distiller({"horizon": 12}),
        InvalidValue,
        ["student", "horizon"],
    ),
    (
        "truncated-weights",
        11,
        truncated_weights,
        CorruptArtifact,
        ["model.safetensors", "not a readable safetensors"],
    ),
    ("pickle-weights", 11, pickle_weights, CorruptArtifact, ["model.safetensors", "pickle"]),
    ("garbage-prune-json", 11, garbage_prune_json, CorruptArtifact, ["prune.json", "not JSON"]),
    ("other-width", 11, other_width, InvalidValue, ["unpruned", "model.safetensors", "size"]),
    (
        "save-unpruned-model",
        13,
        save_unpruned_model,
        InvalidValue,
        ["model", "2 blocks in 'decoder'", "8 blocks", "finalize"],
    ),
]


@pytest.mark.parametrize(
    ("call", "error", "needles"),
    [pytest.param(c, e, n, id=f"item{i}-{name}") for name, i, c, e, n in CASES],
)
def test_bad_input_is_a_clear_error(tmp_path, call, error, needles):
    with pytest.raises(error) as info:
        call(tmp_path)
    text = str(info.value)
    for needle in needles:
        assert needle in text, f"{needle!r} not in {text!r}"


def test_the_catalogue_is_what_the_docstring_lists():
    listed = set(re.findall(r"\(E ``([^`]+)``\)", __doc__))
    assert listed == {name for name, *_ in CASES}
    numbered = [ln for ln in __doc__.splitlines() if ln[:4].strip().rstrip(".").isdigit()]
    assert len(numbered) == 33


# ---- saves under faults -----------------------------------------------------------------------
def test_kill_between_the_renames(tmp_path):
    """The state a SIGKILL between ``X -> .old`` and ``.tmp -> X`` leaves: X missing, both
    copies there. Load must return one save completely (the new one), the next save must
    leave nothing behind."""
    final = saved(tmp_path, 1)
    new = saved(tmp_path, 2, keep=(1, 3), name="new")
    token = dead_token()
    final.rename(atomic._temp_name(final, token, "old"))
    new.rename(atomic._temp_name(final, token, "tmp"))
    loaded, result = pp.load_pruned(tiny_dpt(4), final)
    want, _ = pruned_pair(2, (1, 3))
    assert result.kept == {"decoder": [1, 3]}
    for k, v in want.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    assert leftovers(tmp_path) == []
    saved(tmp_path, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pruned"]


def test_kill_mid_write_leftovers(tmp_path):
    final = saved(tmp_path, 1)
    token = dead_token()
    half = atomic._temp_name(final, token, "tmp")
    half.mkdir()
    (half / "model.safetensors").write_bytes(b"half a file")
    (tmp_path / ".pruned.0badbeef.tmp").mkdir()  # the previous naming
    (final / ".model.1a2b3c4d.tmp.safetensors").write_bytes(b"x")  # old per-file temps
    (final / ".tmpab12cd").write_bytes(b"x")
    live = atomic._temp_name(final, f"{atomic._HOST}-{os.getpid()}-abcdef", "tmp")
    live.mkdir()  # a write in progress in a live process: must be left alone
    _, result = pp.load_pruned(tiny_dpt(4), final)
    assert result.kept == {"decoder": [0, 2]}
    assert leftovers(tmp_path) == [live.name]
    saved(tmp_path, 2)
    assert sorted(p.name for p in final.iterdir()) == ["model.safetensors", "prune.json"]
    live.rmdir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pruned"]


def test_missing_parent_is_created(tmp_path):
    out = saved(tmp_path, name="a/b/c")
    assert out == tmp_path / "a/b/c" and pp.load_pruned(tiny_dpt(4), out)[1].kept["decoder"]
    (tmp_path / "file").write_text("")
    model, result = pruned_pair()
    with pytest.raises(InvalidValue, match=r"directory: .*file is not a directory"):
        pp.save_pruned(model, result, tmp_path / "file" / "pruned")


def test_save_refuses_a_directory_with_other_files(tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "notes.txt").write_text("mine")
    model, result = pruned_pair()
    with pytest.raises(InvalidValue, match=r"other files \['notes.txt'\]"):
        pp.save_pruned(model, result, tmp_path / "run")
    assert (tmp_path / "run" / "notes.txt").read_text() == "mine"


def test_version_1_directories_still_load(tmp_path):
    from safetensors.torch import save_file

    model, result = pruned_pair(4)
    d = tmp_path / "v1"
    d.mkdir()
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, d / "model.safetensors")
    doc = json.loads(result.to_json())
    assert doc["version"] == 1 and "digest" not in doc  # what the previous version wrote
    (d / "prune.json").write_text(result.to_json())
    loaded, again = pp.load_pruned(tiny_dpt(4), d)
    assert again == result and again.digest is None
    assert json.loads((saved(tmp_path, name="v2") / "prune.json").read_text())["version"] == 3


@contextlib.contextmanager
def mounted(path: Path, options: str):
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.decode().strip() or 'refused'})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def test_full_disk(tmp_path):
    size = sum(p.stat().st_size for p in saved(tmp_path, name="probe").iterdir())
    # room for one save and a half: the second save runs out while the first is still there
    with mounted(tmp_path / "small", f"size={int(size * 1.5) + 8192}") as disk:
        first = saved(disk, 1)
        before = {p.name: p.read_bytes() for p in first.iterdir()}
        model, result = pruned_pair(2, (1, 3))
        with pytest.raises(WriteFailed) as info:
            pp.save_pruned(model, result, first)
        assert str(first) in str(info.value) and "nothing was changed" in str(info.value)
        assert info.value.errno == 28  # ENOSPC, as an OSError
        assert {p.name: p.read_bytes() for p in first.iterdir()} == before
        assert sorted(p.name for p in disk.iterdir()) == ["pruned"]
        assert pp.load_pruned(tiny_dpt(4), first)[1].kept == {"decoder": [0, 2]}


def test_read_only_directory(tmp_path):
    with mounted(tmp_path / "ro", "size=4m") as disk:
        first = saved(disk, 1)
        done = subprocess.run(["mount", "-o", "remount,ro", str(disk)], capture_output=True)
        if done.returncode != 0:
            pytest.skip(f"cannot remount read-only ({done.stderr.decode().strip()})")
        model, result = pruned_pair(2, (1, 3))
        with pytest.raises(WriteFailed, match="nothing was changed") as info:
            pp.save_pruned(model, result, first)
        assert str(disk) in str(info.value)
        assert pp.load_pruned(tiny_dpt(4), first)[1].kept == {"decoder": [0, 2]}  # still reads


# ---- CLI and benchmarks -----------------------------------------------------------------------
@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--budget", "nan"], "--budget: expected a finite number > 0, got nan"),
        (["--budget", "inf"], "--budget: expected a finite number > 0, got inf"),
        (["--nfe", "2.5"], "--nfe: expected an integer >= 1, got 2.5"),
    ],
)
def test_cli_numbers_exit_2(capsys, argv, message):
    from policyprune.cli import main

    assert main(["analyze", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_cli_bug_is_a_traceback_exit_1(capsys, monkeypatch):
    from policyprune import cli

    def command(func):
        return lambda sub: sub.add_parser("x").set_defaults(func=func)

    def bug(args):
        raise KeyError("a bug in our code")

    def bad_input(args):
        raise InvalidValue("lr", "a finite float > 0", "nan")

    monkeypatch.setattr(cli, "SUBCOMMANDS", (command(bug),))
    assert cli.main(["x"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "KeyError: 'a bug in our code'" in err
    # a library validation error raised inside a command is still bad input: one line, 2
    monkeypatch.setattr(cli, "SUBCOMMANDS", (command(bad_input),))
    assert cli.main(["x"]) == 2
    assert (
        capsys.readouterr().err == "policyprune: error: lr: expected a finite float > 0, got nan\n"
    )


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--budget", "nan"], "--budget: expected a finite factor > 0, got nan"),
        (["--teacher-minutes", "inf"], "--teacher-minutes: expected a finite factor > 0, got inf"),
        (["--states", "0"], "--states: expected an integer >= 1, got 0"),
        (["--threads", "1.5"], "--threads: expected an integer >= 1, got 1.5"),
    ],
)
def test_sweep_budget_nan(capsys, argv, message):
    from benchmarks.pusht import sweep

    with pytest.raises(SystemExit) as info:
        sweep.main(argv)
    assert info.value.code == 2
    assert message in capsys.readouterr().err


WORKER = """
import sys
import time
from pathlib import Path
sys.path.insert(0, {root!r})
from benchmarks.pusht.sweep import record_invocation
path, tag = Path(sys.argv[1]), sys.argv[2]
for i in range(int(sys.argv[3])):
    record_invocation(path, {{"pid": tag, "started_at": f"{{i:04d}}-{{tag}}"}})
"""


@pytest.mark.slow
def test_provenance_two_processes(tmp_path):
    path = tmp_path / "provenance.json"
    code = WORKER.format(root=str(ROOT))
    procs = [subprocess.Popen([sys.executable, "-c", code, str(path), tag, "200"]) for tag in "ab"]
    assert [p.wait(timeout=300) for p in procs] == [0, 0]
    entries = json.loads(path.read_text())["invocations"]
    assert len(entries) == 400
    assert {(e["pid"], e["started_at"]) for e in entries} == {
        (t, f"{i:04d}-{t}") for t in "ab" for i in range(200)
    }
    assert sorted(p.name for p in tmp_path.iterdir()) == ["provenance.json"]


def test_prune_result_rejects_non_finite_probabilities():
    with pytest.raises(InvalidValue, match=r"probabilities\['decoder\[0:2\]'\]"):
        pp.PruneResult(
            adapter="dpt",
            scheme="1:2",
            kept={"decoder": [0]},
            original_depth={"decoder": 2},
            probabilities={"decoder[0:2]": [NAN, 1.0]},
        )


LOCKER = """
import sys, time
from policyprune.atomic import update_lock
print("ready", flush=True)
start = time.monotonic()
with update_lock(sys.argv[1]):
    print(round(time.monotonic() - start, 3), flush=True)
"""


@pytest.mark.slow
def test_update_lock_is_exclusive_across_processes_and_reentrant(tmp_path):
    target = tmp_path / "provenance.json"
    child = subprocess.Popen(
        [sys.executable, "-c", LOCKER, str(target)], stdout=subprocess.PIPE, text=True
    )
    with atomic.update_lock(target):
        with atomic.atomic_path(target) as tmp:  # re-entrant: the writer takes the same lock
            tmp.write_text("{}")
        assert child.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # the child asks for the lock now and must wait for us
    waited = float(child.stdout.readline())
    assert child.wait(timeout=60) == 0
    assert waited > 0.5, f"the second process got the lock after {waited} s, while it was held"


@pytest.mark.parametrize("prefix", [b"\x80", b"PK"])
def test_safetensors_whose_header_size_starts_like_a_pickle_or_zip_still_loads(prefix):
    """Regression: a header of 0x80 (128 + 256 k) bytes starts the file with the pickle marker,
    and was refused as "a pickle / torch.save file" (met on a real D4 stage: 1 file in 32)."""
    from safetensors.torch import save

    from policyprune.prune.storage import _read_weights

    tensors = {"w": torch.arange(6.0).reshape(2, 3)}
    for pad in range(0, 20000, 8):  # "PK" as a size is 0x4B50 = 19280 bytes of header
        blob = save(tensors, metadata={"pad": "x" * pad})
        if blob.startswith(prefix):
            break
    else:
        pytest.fail("no padding gives that first byte")
    state, meta = _read_weights(Path("model.safetensors"), blob)
    assert torch.equal(state["w"], tensors["w"]) and meta == {"pad": "x" * pad}
