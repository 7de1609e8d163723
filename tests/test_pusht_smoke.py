"""Push-T benchmark: dataset layouts, the env-side observation, the runner, and one smoke sweep.

The sweep test (``slow``, ~2 min on 2 CPU cores) runs load -> train -> prune -> distill ->
export -> evaluate end to end on a tiny model and 2 eval states. The data is the committed copy in
``benchmarks/pusht/data/`` (found through ``conftest``): a missing file fails, never skips.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from conftest import PUSHT_EVAL_STATES as STATES
from conftest import PUSHT_LOWDIM as EXPERT
from conftest import ROOT

if str(ROOT) not in sys.path:  # benchmarks/ is run from the repository root, not installed
    sys.path.insert(0, str(ROOT))

from benchmarks.pusht.env_runner import load_eval_states, run_policy  # noqa: E402
from benchmarks.pusht.obs import KEYPOINTS_LOCAL, keypoints_from_state, load_lowdim  # noqa: E402


def human_layout_store(path: Path, n_eps: int = 3, length: int = 12) -> Path:
    """A store shaped like Diffusion Policy's ``pusht_cchi_v7_replay.zarr``: keys img, state,
    keypoint, action, n_contacts; no root attributes; pymunk's unwrapped block angle."""
    rng = np.random.default_rng(0)
    n = n_eps * length
    state = np.column_stack([rng.uniform(50, 450, (n, 4)), rng.uniform(-9, 9, n)])
    root = zarr.open(str(path), mode="w")
    root.create_dataset("data/state", data=state.astype(np.float32))
    root.create_dataset(
        "data/keypoint", data=keypoints_from_state(state.astype(np.float32)).astype(np.float32)
    )
    root.create_dataset("data/action", data=rng.uniform(0, 512, (n, 2)).astype(np.float32))
    root.create_dataset("data/n_contacts", data=np.zeros((n, 1), np.float32))
    root.create_dataset("data/img", data=np.zeros((n, 4, 4, 3), np.uint8))
    root.create_dataset("meta/episode_ends", data=np.arange(1, n_eps + 1) * length)
    return path


# ---- data -----------------------------------------------------------------------------------------
def test_human_layout_loads_unchanged(tmp_path):
    buf = load_lowdim(human_layout_store(tmp_path / "pusht_cchi_v7_replay.zarr"))
    assert buf.data["obs"].shape == (36, 20) and buf.n_episodes == 3
    np.testing.assert_allclose(buf.data["obs"][:, 18:], buf.data["state"][:, :2])


def test_wrong_keypoints_are_refused(tmp_path):
    path = human_layout_store(tmp_path / "h.zarr")
    root = zarr.open(str(path), mode="r+")
    root["data/keypoint"][:] = root["data/keypoint"][:] + 3.0
    with pytest.raises(ValueError, match="9-keypoint formula"):
        load_lowdim(path)


def test_missing_observation_key(tmp_path):
    root = zarr.open(str(tmp_path / "x.zarr"), mode="w")
    root.create_dataset("data/state", data=np.zeros((4, 5), np.float32))
    root.create_dataset("data/action", data=np.zeros((4, 2), np.float32))
    root.create_dataset("meta/episode_ends", data=np.array([4]))
    with pytest.raises(ValueError, match=r"missing data keys \['keypoint'\]"):
        load_lowdim(tmp_path / "x.zarr")


def test_expert_store_obs_matches_formula():
    buf = load_lowdim(EXPERT)
    assert buf.data["obs"].shape == (25808, 20)
    local = np.asarray(zarr.open(str(EXPERT), mode="r").attrs["dp_block_keypoints_local"])
    np.testing.assert_allclose(local, KEYPOINTS_LOCAL, atol=0)


@pytest.mark.parametrize(
    "content,match",
    [
        ({"test": [[1, 2, 3, 4]] * 3}, r"shape \(S, 5\)"),
        ({"held_out": [[1, 2, 3, 4, 5]]}, "expected a key 'test'"),
        ({"test": [[1, 2, 3, 4, "x"]]}, "numeric"),
        ({"test": []}, "shape"),
    ],
)
def test_bad_eval_state_files(tmp_path, content, match):
    p = tmp_path / "states.json"
    p.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=match):
        load_eval_states(p)


def test_eval_states_file():
    assert load_eval_states(STATES).shape == (50, 5)
    assert load_eval_states(STATES, "held_out").shape == (50, 5)


def test_held_out_states_are_what_their_command_draws_and_disjoint_from_the_test_states():
    from benchmarks.pusht.make_heldout_states import check_disjoint, main

    assert main(["--check", "--file", str(STATES)]) == 0  # the generator reproduces the file
    data = json.loads(STATES.read_text())
    check_disjoint(data)
    assert len({tuple(v) for v in data["held_out"]}) == 50
    assert data["held_out_seeds"] == list(range(10000, 10050))
    assert not set(data["held_out_seeds"]) & set(range(200))  # not a training episode's seed
    with pytest.raises(ValueError, match="held-out states also in the test set"):
        check_disjoint({**data, "held_out": data["held_out"][:3] + data["test"][:1]})


# ---- env: observation and protocol ------------------------------------------------------------------
def test_replayed_expert_sees_dataset_observations():
    """Open-loop replay of episode 0 through the runner: the env-side 20-D obs equals the
    dataset's (so state -> keypoints matches data/keypoint) and the episode succeeds."""
    buf = load_lowdim(EXPERT)
    ep = buf.episode(0)
    reset = zarr.open(str(EXPERT), mode="r").attrs["reset_to_state"][0]
    seen, t = [], [0]

    def replay(obs):
        seen.append(obs[0, -1].copy())
        a = ep["action"][t[0] : t[0] + 8]
        a = np.concatenate([a, np.repeat(a[-1:], 8 - len(a), 0)]) if len(a) < 8 else a
        t[0] += 8
        return a[None]

    r = run_policy(replay, np.array([reset]), progress=False)
    assert r.success[0] and r.score[0] == 1.0
    for k, obs in enumerate(seen):  # the obs before chunk k is dataset row 8 k
        np.testing.assert_allclose(obs, ep["obs"][8 * k], atol=1e-2)


@pytest.mark.slow
def test_runner_protocol_batches_and_stops_at_300():
    states = load_eval_states(STATES)[:3]
    calls = []

    def still(obs):
        calls.append(obs.shape)
        np.testing.assert_array_equal(obs[:, 0], obs[:, 1]) if len(calls) == 1 else None
        return np.repeat(obs[:, -1:, 18:20], 8, axis=1)  # hold the agent in place

    r = run_policy(still, states, progress=False)
    assert r.steps.tolist() == [300, 300, 300]
    assert calls[0] == (3, 2, 20) and len(calls) == 38  # ceil(300 / 8) batched calls
    assert (r.score >= 0).all() and (r.score <= 1).all() and not r.success.any()


# ---- the whole pipeline -------------------------------------------------------------------------------
@pytest.mark.slow
def test_smoke_sweep_end_to_end(tmp_path):
    """load -> train -> prune -> distill -> export -> evaluate, tiny (slow: ~2 min)."""
    from benchmarks.pusht.sweep import main

    run = tmp_path / "smoke"
    main(["--smoke", "--run", str(run)])
    cells = {p.stem: json.loads(p.read_text()) for p in (run / "cells").glob("*.json")}
    assert {
        "teacher-ddpm10",
        "teacher-ddim4",
        "lightdp-2-4-cm4",
        "lightdp-2-4-cm1",
        "gates-2-4-ddim4",
        "first-2-4-cm4",
        "svd-2-4-cm4",
    } <= set(cells)
    assert cells["lightdp-2-4-cm4"]["depth"] == 2 and cells["teacher-ddpm10"]["depth"] == 4
    assert cells["first-2-4-cm4"]["meta"]["prune"]["kept"] == {"decoder": [0, 1]}
    for c in cells.values():
        assert 0.0 <= c["eval"]["mean_score"] <= 1.0 and c["gflops"] > 0
    ol = {p.stem: json.loads(p.read_text()) for p in (run / "fidelity").glob("*.json")}
    assert set(ol) == set(cells) and all(v["ode_px"] >= 0 and v["data_px"] > 0 for v in ol.values())
    lat = json.loads((run / "latency.json").read_text())["cells"]
    assert set(lat) == set(cells) and all(v["median_ms"] > 0 for v in lat.values())
    assert lat["lightdp-2-4-cm1"]["median_ms"] < lat["teacher-ddpm10"]["median_ms"]
    table = json.loads((run / "results" / "pusht_table2.json").read_text())
    assert len(table["rows"]) == len(cells)
    assert "DP-T-D2/2-4" in (run / "results" / "pusht_table2.md").read_text()
    # Resumable: a second run finds the teacher and every cell done and recomputes nothing.
    before = {p: p.stat().st_mtime for p in (run / "cells").glob("*.json")}
    main(["--smoke", "--run", str(run), "--no-latency"])
    assert {p: p.stat().st_mtime for p in (run / "cells").glob("*.json")} == before


@pytest.mark.slow
def test_teacher_trains_on_its_own_threads_and_restores_the_callers(tmp_path):
    import torch

    from benchmarks.pusht.policy import ModelConfig, load_checkpoint
    from benchmarks.pusht.train_teacher import TrainConfig, train

    before = torch.get_num_threads()
    caller = 2 if before == 1 else 1
    own = 3 - caller  # whichever of 1 / 2 the caller is not using
    cfg = TrainConfig(steps=2, batch_size=4, warmup_steps=1, checkpoint_every=1, threads=own)
    torch.set_num_threads(caller)
    try:
        train(EXPERT, tmp_path, ModelConfig(n_layer=1, n_head=2, n_emb=16), cfg, progress=False)
        assert torch.get_num_threads() == caller
    finally:
        torch.set_num_threads(before)
    assert load_checkpoint(tmp_path)[3]["threads"] == own


def test_parallel_workers_keep_each_others_provenance(tmp_path):
    from benchmarks.pusht.sweep import record_invocation

    path = tmp_path / "provenance.json"
    a = {"command": "a", "started_at": "2026-01-01T00:00:00", "finished_at": None, "pid": 1}
    b = {"command": "b", "started_at": "2026-01-01T00:00:05", "finished_at": None, "pid": 2}
    record_invocation(path, a)
    record_invocation(path, b)  # a second worker starts while the first runs
    record_invocation(path, {**a, "finished_at": "2026-01-01T01:00:00"})
    prov = record_invocation(path, {**b, "finished_at": "2026-01-01T01:00:09"})
    assert [r["command"] for r in prov["invocations"]] == ["a", "b"]
    assert all(r["finished_at"] for r in json.loads(path.read_text())["invocations"])


@pytest.mark.slow
def test_cached_onnx_is_reused_only_for_the_same_weights(tmp_path):
    import torch

    from benchmarks.pusht.compress import teacher_sampler
    from benchmarks.pusht.measure import export_sampler
    from benchmarks.pusht.policy import ModelConfig

    cfg = ModelConfig(n_layer=1, n_head=2, n_emb=16)
    torch.manual_seed(0)
    model = cfg.build().eval()
    path = tmp_path / "s.onnx"
    first = export_sampler(teacher_sampler(model, cfg, "ddim", 2), path)
    made = path.stat().st_mtime_ns
    again = export_sampler(teacher_sampler(model, cfg, "ddim", 2), path)
    assert again == first and path.stat().st_mtime_ns == made  # cached
    with torch.no_grad():  # the cell is retrained into the same folder: stale graph
        model.pos_emb.add_(0.1)
    changed = export_sampler(teacher_sampler(model, cfg, "ddim", 2), path)
    assert changed["fingerprint"] != first["fingerprint"] and path.stat().st_mtime_ns != made


def test_budget_may_change_only_before_anything_is_compressed(tmp_path):
    from benchmarks.pusht.policy import write_json
    from benchmarks.pusht.sweep import check_same_config, full_config

    write_json(tmp_path / "sweep_config.json", full_config().to_dict())
    check_same_config(tmp_path, full_config(budget=2))  # only the teacher exists: allowed
    (tmp_path / "distill").mkdir()
    with pytest.raises(ValueError, match=r"other settings \(budget differ\)"):
        check_same_config(tmp_path, full_config(budget=2))
    changed_teacher = dataclasses.replace(full_config(), teacher_minutes=1.0)
    (tmp_path / "distill").rmdir()
    with pytest.raises(ValueError, match=r"other settings \(teacher_minutes differ\)"):
        check_same_config(tmp_path, changed_teacher)


def test_open_loop_error_is_zero_for_the_reference_and_seeded():
    import torch

    from benchmarks.pusht.compress import teacher_sampler
    from benchmarks.pusht.fidelity import OpenLoopSet, open_loop_errors, sample_actions
    from benchmarks.pusht.policy import ModelConfig
    from policyprune.data import MinMaxNormalizer

    cfg = ModelConfig(n_layer=1, n_head=2, n_emb=16)
    torch.manual_seed(0)
    model = cfg.build().eval()
    rng = np.random.default_rng(0)
    norm = MinMaxNormalizer.fit(
        {"obs": rng.uniform(0, 512, (50, 20)), "action": rng.uniform(0, 512, (50, 2))}
    )
    batch = {"action": torch.rand(6, 16, 2) * 2 - 1, "cond": {"cond": torch.rand(6, 2, 20)}}
    windows = OpenLoopSet.make(batch, seed=3)
    ref = sample_actions(teacher_sampler(model, cfg, "ddim", 10), windows, norm)
    same = open_loop_errors(teacher_sampler(model, cfg, "ddim", 10), ref, windows, norm, 2, 8)
    assert same["ode_px"] == 0.0 and same["data_px"] > 0
    short = open_loop_errors(teacher_sampler(model, cfg, "ddim", 2), ref, windows, norm, 2, 8)
    assert short["ode_px"] > 0
    ddpm = [
        open_loop_errors(teacher_sampler(model, cfg, "ddpm", 10), ref, windows, norm, 2, 8)
        for _ in range(2)
    ]
    assert ddpm[0] == ddpm[1] and ddpm[0]["ode_px"] > 0  # stochastic, but seeded


def test_stages_do_not_depend_on_the_global_rng_state(tmp_path):
    import torch

    from benchmarks.pusht.compress import Budget, distill_stage, prune_stage
    from benchmarks.pusht.policy import ModelConfig
    from benchmarks.pusht.train_teacher import TrainConfig, make_data

    cfg = ModelConfig(n_layer=2, n_head=2, n_emb=16, p_drop_attn=0.1)
    torch.manual_seed(0)
    teacher = cfg.build().eval().requires_grad_(False)
    data = make_data(EXPERT, cfg, TrainConfig(max_train_episodes=4))
    budget = Budget(gate_steps=3, finetune_steps=2, distill_steps=3, distill_warmup_steps=1)

    def build(rng_state_before: int):
        torch.manual_seed(rng_state_before)  # whatever the process did before the stage
        pruned, _, _ = prune_stage(teacher, "1:2", "learned", data, cfg, budget, progress=False)
        torch.manual_seed(rng_state_before + 1)
        ckpt = tmp_path / f"distill-{rng_state_before}.safetensors"
        target, _ = distill_stage(teacher, pruned, data, cfg, budget, ckpt, progress=False)
        return target.state_dict()

    a, b = build(1), build(2)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_floor_policy_and_gain_over_the_floor():
    from benchmarks.pusht.floor import HoldPolicy
    from benchmarks.pusht.results import check_targets

    obs = np.arange(80.0).reshape(2, 2, 20)
    assert HoldPolicy(8)(obs).shape == (2, 8, 2)
    assert (HoldPolicy(8)(obs)[:, :, :] == obs[:, -1:, 18:20]).all()
    rows = [
        {"cell": "teacher-ddpm100", "score": 0.3, "retention": 1.0, "score_std": 0.01},
        {"cell": "lightdp-4-8-cm4", "score": 0.2, "retention": 2 / 3, "score_std": 0.01},
    ]
    gain = [t for t in check_targets(rows, floor=0.1) if "floor" in t["target"]]
    assert [t["measured"] for t in gain] == ["50.0 %"]  # (0.2 - 0.1) / (0.3 - 0.1)
    assert not [t for t in check_targets(rows) if "floor" in t["target"]]


@pytest.mark.slow
def test_throughput_rows_are_relative_to_the_first_setting_and_restore_threads():
    import torch

    from benchmarks.pusht.throughput import Setting, measure, to_markdown

    before = torch.get_num_threads()
    settings = (Setting("a", 0.01, 1, 8), Setting("b", 0.0, 2, 16))
    rows = measure(settings, rounds=1, per_round=1)
    assert torch.get_num_threads() == before
    assert [r["name"] for r in rows] == ["a", "b"] and rows[0]["vs_first"] == 1.0
    for r in rows:
        assert r["samples_per_s"] == pytest.approx(r["batch_size"] / r["ms_per_step"] * 1e3)
    assert rows[1]["vs_first"] == pytest.approx(rows[1]["samples_per_s"] / rows[0]["samples_per_s"])
    md = to_markdown(rows, {"command": "x"})
    assert md.count("\n| ") == 3 and "| a | " in md  # header + one line per setting
