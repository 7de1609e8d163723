"""``policyprune compress`` on an upstream-layout Diffusion Policy checkpoint (#19 item 3).

The checkpoint is written in the exact upstream layout (tests/test_dp_checkpoint.py's builder:
dill-pickled OmegaConf config, EMA weights, LinearNormalizer state), plus the Push-T low-dim
``task.dataset`` section; the demonstrations are a zarr replay buffer in Diffusion Policy's
layout. A tiny budget keeps the run to seconds; what is checked is that every artefact is there,
loads, and is right: the student loads from its folder alone, the ONNX graph matches torch to
1e-4, the report is finite, a resumed run equals an uninterrupted one.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch
import zarr
from omegaconf import OmegaConf
from test_dp_checkpoint import ACTION_DIM, workspace_cfg, write_checkpoint

import policyprune as pp
from policyprune.cli import main

TINY = [
    "--scheme",
    "1:2",
    "--nfe",
    "2",
    "--prune-steps",
    "3",
    "--finetune-steps",
    "2",
    "--distill-steps",
    "3",
    "--batch-size",
    "8",
    "--bank-passes",
    "1",
    "--threads",
    "1",
]


def _checkpoint(path, dataset=True, timesteps=100):
    cfg = workspace_cfg()
    cfg.policy.noise_scheduler.num_train_timesteps = timesteps
    if dataset:
        cfg.task = OmegaConf.create(
            {
                "dataset": {
                    "_target_": "diffusion_policy.dataset.pusht_dataset.PushTLowdimDataset",
                    "zarr_path": "data/pusht/pusht_cchi_v7_replay.zarr",
                    "horizon": 8,
                    "obs_key": "keypoint",
                    "state_key": "state",
                    "action_key": "action",
                    "val_ratio": 0.2,
                    "seed": 42,
                }
            }
        )
    write_checkpoint(path, cfg=cfg)
    return path


def _zarr(path, episodes=6, length=30):
    """Push-T-like demonstrations: keypoint (N, 3) + state (N, 5) -> obs 3 + 2 = 5 numbers."""
    g = np.random.default_rng(0)
    n = episodes * length
    root = zarr.open(str(path), mode="w")
    root.create_dataset("data/keypoint", data=g.normal(size=(n, 3)).astype(np.float32))
    root.create_dataset("data/state", data=g.normal(size=(n, 5)).astype(np.float32))
    root.create_dataset("data/action", data=g.normal(size=(n, ACTION_DIM)).astype(np.float32))
    root.create_dataset("meta/episode_ends", data=np.arange(1, episodes + 1) * length)
    return path


@pytest.fixture
def inputs(tmp_path):
    return _checkpoint(tmp_path / "latest.ckpt"), _zarr(tmp_path / "demo.zarr")


def _student_state(out):
    from safetensors.torch import load_file

    return load_file(str(out / "student" / "model.safetensors"))


def test_compress_a_checkpoint_end_to_end(inputs, tmp_path, capsys):
    ckpt, data = inputs
    out = tmp_path / "student-run"
    assert main(["compress", str(ckpt), "--data", str(data), "--out", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert "student:" in printed and "fidelity" in printed

    # the student loads from its folder alone, at the cut depth, with its saved sampler
    model, result = pp.load_pruned(out / "student")
    assert result.kept["decoder"] and len(result.kept["decoder"]) == 1
    meta = pp.read_prune_meta(out / "student")
    assert meta.sampler["kind"] == "ddim" and meta.sampler["positions"] == [95, 45]

    # the ONNX graph is the student's sampler: parity on fresh inputs
    import onnxruntime as ort

    from policyprune.sampling import DDIMSampler

    sess = ort.InferenceSession(str(out / "student.onnx"), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    g = torch.Generator().manual_seed(5)
    cond = torch.randn(3, 2, 5, generator=g)
    noise = torch.randn(3, 8, ACTION_DIM, generator=g)
    feeds = {n: (cond if n != "noise" else noise).numpy() for n in names}
    (got,) = sess.run(None, feeds)
    sampler = DDIMSampler(
        model.eval(), pp.get_adapter(model), meta.schedule, 2, clipped_eps=True, positions=[95, 45]
    )
    with torch.no_grad():
        want = sampler(noise, {"cond": cond})
    assert np.abs(got - want.numpy()).max() <= 1e-4

    # the report: finite numbers of held-out windows; the plan says what ran
    fid = json.loads((out / "report" / "fidelity.json").read_text())
    assert fid["windows"] >= 1 and np.isfinite(fid["mse_student_vs_teacher"])
    assert fid["mse_student_vs_teacher"] > 0  # a 3-step student is not the teacher
    assert (out / "report" / "fidelity.md").is_file()
    plan = json.loads((out / "plan.json").read_text())
    assert (plan["prune_steps"], plan["finetune_steps"], plan["distill_steps"]) == (3, 2, 3)
    summary = json.loads((out / "compress.json").read_text())
    assert summary["onnx"] == "student.onnx" and summary["kept"] == result.kept

    # the student written back as a Diffusion Policy checkpoint: its own denoiser, the cut
    # depth, a DDIM scheduler at the student's positions
    from policyprune.adapters.dpt.checkpoint import load_checkpoint

    assert "student.ckpt" in printed
    back = load_checkpoint(out / "student.ckpt")
    assert back.model_kwargs["n_layer"] == 1 and back.meta.n_action_steps > 0
    with torch.no_grad():
        t = torch.tensor([10, 90])
        x = torch.randn(2, 8, ACTION_DIM, generator=g)
        c = torch.randn(2, 2, 5, generator=g)
        assert torch.equal(back.denoiser.eval()(x, t, c), model(x, t, c))

    # rerunning the finished folder changes nothing
    before = _student_state(out)
    assert main(["compress", str(ckpt), "--data", str(data), "--out", str(out), *TINY]) == 0
    after = _student_state(out)
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_an_interrupted_run_resumes_to_the_uninterrupted_student(inputs, tmp_path, monkeypatch):
    from policyprune.compress import pipeline

    ckpt, data = inputs
    args = ["--data", str(data), *TINY, "--no-onnx"]
    assert main(["compress", str(ckpt), "--out", str(tmp_path / "a"), *args]) == 0

    real = pipeline.compress

    def stop_after_pruning(*a, **kw):
        log = kw["log"]

        def interrupting(msg):
            log(msg)
            if msg.startswith("pruned:"):
                raise KeyboardInterrupt

        kw["log"] = interrupting
        return real(*a, **kw)

    monkeypatch.setattr(pipeline, "compress", stop_after_pruning)
    import policyprune.compress.command as command

    monkeypatch.setattr(command, "compress", stop_after_pruning, raising=False)
    assert main(["compress", str(ckpt), "--out", str(tmp_path / "b"), *args]) == 130
    assert (tmp_path / "b" / "pruned").is_dir() and not (tmp_path / "b" / "student").exists()
    monkeypatch.undo()
    assert main(["compress", str(ckpt), "--out", str(tmp_path / "b"), *args]) == 0
    a, b = _student_state(tmp_path / "a"), _student_state(tmp_path / "b")
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_bad_input_is_named(inputs, tmp_path, capsys):
    ckpt, data = inputs
    # an observation recipe that does not give the policy's 5 numbers per frame
    code = main(
        [
            "compress",
            str(ckpt),
            "--data",
            str(data),
            "--out",
            str(tmp_path / "o"),
            "--obs-keys",
            "keypoint",
            *TINY,
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "obs_keys" in err and "5" in err
    # a key the buffer does not have
    code = main(
        [
            "compress",
            str(ckpt),
            "--data",
            str(data),
            "--out",
            str(tmp_path / "o2"),
            "--obs-keys",
            "pixels",
            *TINY,
        ]
    )
    assert code == 2
    # a checkpoint without a known dataset needs --obs-keys
    bare = _checkpoint(tmp_path / "bare.ckpt", dataset=False)
    code = main(["compress", str(bare), "--data", str(data), "--out", str(tmp_path / "o3"), *TINY])
    err = capsys.readouterr().err
    assert code == 2 and "--obs-keys" in err
    # another config on a started folder is refused, naming the fields
    out = tmp_path / "o4"
    assert (
        main(["compress", str(ckpt), "--data", str(data), "--out", str(out), *TINY, "--no-onnx"])
        == 0
    )
    code = main(
        [
            "compress",
            str(ckpt),
            "--data",
            str(data),
            "--out",
            str(out),
            *TINY,
            "--no-onnx",
            "--seed",
            "3",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "seed" in err


def test_minutes_scale_the_step_counts_to_the_measured_budget():
    from policyprune.compress.pipeline import CompressConfig, _plan

    cost = {"prune_step": 0.1, "distill_step": 0.2, "bank_window": 0.001, "windows": 1000.0}
    cfg = CompressConfig(
        prune_steps=100, finetune_steps=300, distill_steps=200, minutes=10.0, bank_passes=2
    )
    plan = _plan(cfg, lambda: cost)
    # 600 s - 2 s of bank; 40 s + 40 s per unit scale -> 598 / 80 = 7.475x, ratios kept
    assert (plan["prune_steps"], plan["finetune_steps"], plan["distill_steps"]) == (747, 2242, 1495)
    predicted = (
        cost["prune_step"] * (plan["prune_steps"] + plan["finetune_steps"])
        + cost["distill_step"] * plan["distill_steps"]
        + cost["bank_window"] * cost["windows"] * 2
    )
    assert 590 <= predicted <= 600
    # no minutes: the counts as given, nothing measured
    plain = _plan(CompressConfig(prune_steps=7), None)
    assert plain["prune_steps"] == 7 and "measured" not in plain
    # a budget the bank alone exceeds is refused, naming the field
    with pytest.raises(ValueError, match="minutes"):
        _plan(CompressConfig(minutes=0.01), lambda: cost)


def test_measure_returns_positive_costs_and_keeps_the_callers_rng():
    from policyprune.adapters.dpt import TransformerForDiffusion
    from policyprune.compress.pipeline import CompressConfig, _measure
    from policyprune.sampling.schedules import DiscreteSchedule

    teacher = TransformerForDiffusion(
        2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2, n_head=2, n_emb=16, causal_attn=True
    ).eval()

    class Windows:
        def __len__(self):
            return 16

        def batch(self, i):
            return {
                "action": torch.zeros(len(i), 8, 2),
                "cond": {"cond": torch.zeros(len(i), 2, 4)},
            }

    torch.manual_seed(3)
    cost = _measure(
        teacher,
        pp.get_adapter(teacher),
        DiscreteSchedule.make(100, clip_sample=1.0),
        Windows(),
        CompressConfig(scheme="1:2", nfe=2, batch_size=4),
    )
    after = torch.rand(1)
    torch.manual_seed(3)
    assert torch.equal(after, torch.rand(1))  # measuring drew nothing from the caller's stream
    assert set(cost) == {"prune_step", "distill_step", "bank_window", "windows"}
    assert all(v > 0 and np.isfinite(v) for v in cost.values())
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    assert all(torch.equal(before[k], v) for k, v in teacher.state_dict().items())


def test_analyze_and_export_take_the_checkpoint_file(tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "latest.ckpt", timesteps=50)
    out = tmp_path / "teacher.onnx"
    assert main(["export", str(ckpt), "--nfe", "2", "--sampler", "ddim", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert out.is_file() and "DDIMSampler, NFE 2" in printed
    # the checkpoint's own 50-step schedule is baked in, not the 100-step default
    assert "num_train_timesteps=50" in printed and "positions [50, 25]" in printed
    assert main(["analyze", str(ckpt), "--backend", "torch", "--repeats", "3"]) == 0
    assert "latest.ckpt" in capsys.readouterr().out
    # a file no reader opens: exit 2, naming the readers
    other = tmp_path / "weights.bin"
    other.write_bytes(b"x")
    assert main(["analyze", str(other), "--backend", "torch"]) == 2
    assert "diffusion-policy-workspace" in capsys.readouterr().err


@pytest.mark.slow  # a full compress (with the ONNX export) per stand-in
@pytest.mark.parametrize("name", ["InlineDiT", "TransformerEncoderPolicy"])
def test_compress_a_model_we_did_not_write(name, tmp_path):
    """The generic path: a self-written inline-attention DiT and an ``nn.TransformerEncoder``
    stack (tests/policy_stand_ins.py), no adapter code beyond example inputs, compressed end to
    end: the student is cut to the scheme, loads back, and its ONNX graph matches torch."""
    import policy_stand_ins

    from policyprune.compress import CompressConfig, compress
    from policyprune.inputs import with_example_inputs
    from policyprune.sampling import DDIMSampler
    from policyprune.sampling.schedules import DiscreteSchedule

    torch.manual_seed(0)
    teacher = getattr(policy_stand_ins, name)(depth=4, dim=16, action=3, obs=5).eval()
    inp = policy_stand_ins.example(batch=2, horizon=8, action=3, obs=5)
    adapter = with_example_inputs(pp.get_adapter(teacher), inp)

    class Windows:
        def __len__(self):
            return 32

        def batch(self, index):
            g = torch.Generator().manual_seed(int(index[0]))
            return {
                "action": torch.rand(len(index), 8, 3, generator=g) * 2 - 1,
                "cond": {"obs": torch.randn(len(index), 5, generator=g)},
            }

    schedule = DiscreteSchedule.make(100, clip_sample=1.0)
    config = CompressConfig(
        scheme="1:2",
        nfe=2,
        prune_steps=3,
        finetune_steps=2,
        distill_steps=3,
        batch_size=8,
        bank_passes=1,
        teacher_nfe=10,
        fidelity_windows=8,
    )
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    result = compress(teacher, schedule, Windows(), tmp_path / "out", config, adapter=adapter)
    assert all(torch.equal(before[k], v) for k, v in teacher.state_dict().items())  # untouched
    ((group, kept),) = result.kept.items()
    assert len(kept) == 2
    student, _ = pp.load_pruned(copy.deepcopy(teacher), result.student_dir)
    sampler = DDIMSampler(
        student.eval(),
        adapter,
        schedule,
        2,
        clipped_eps=True,
        positions=result.sampler["positions"],
    )
    import onnxruntime as ort

    sess = ort.InferenceSession(str(result.onnx), providers=["CPUExecutionProvider"])
    g = torch.Generator().manual_seed(3)
    feeds = {"obs": torch.randn(3, 5, generator=g), "noise": torch.randn(3, 8, 3, generator=g)}
    (got,) = sess.run(None, {i.name: feeds[i.name].numpy() for i in sess.get_inputs()})
    with torch.no_grad():
        want = sampler(feeds["noise"], {"obs": feeds["obs"]})
    assert np.abs(got - want.numpy()).max() <= 1e-4
    assert np.isfinite(result.fidelity["mse_student_vs_teacher"])


def test_a_folder_started_with_another_teacher_is_refused(tmp_path):
    from policyprune.adapters.dpt import TransformerForDiffusion
    from policyprune.compress import CompressConfig, compress
    from policyprune.sampling.schedules import DiscreteSchedule

    class Windows:
        def __len__(self):
            return 16

        def batch(self, index):
            n = len(index)
            return {"action": torch.zeros(n, 8, 2), "cond": {"cond": torch.zeros(n, 2, 4)}}

    def teacher(seed):
        torch.manual_seed(seed)
        return TransformerForDiffusion(
            2,
            2,
            horizon=8,
            n_obs_steps=2,
            cond_dim=4,
            n_layer=2,
            n_head=2,
            n_emb=16,
            causal_attn=True,
        ).eval()

    cfg = CompressConfig(
        scheme="1:2",
        nfe=1,
        prune_steps=1,
        finetune_steps=0,
        distill_steps=1,
        batch_size=4,
        bank_passes=1,
        teacher_nfe=10,
        fidelity_windows=4,
    )
    schedule = DiscreteSchedule.make(100, clip_sample=1.0)
    compress(teacher(0), schedule, Windows(), tmp_path / "o", cfg, export_onnx=False)
    with pytest.raises(ValueError, match="another teacher|other weights"):
        compress(teacher(1), schedule, Windows(), tmp_path / "o", cfg, export_onnx=False)
    # the same teacher resumes (nothing left to do)
    compress(teacher(0), schedule, Windows(), tmp_path / "o", cfg, export_onnx=False)
