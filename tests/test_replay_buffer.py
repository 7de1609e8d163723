"""policyprune.data: zarr loading, sequence sampling with edge padding, min-max normalisation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from conftest import PUSHT_LOWDIM as EXPERT
from policyprune.data import MinMaxNormalizer, ReplayBuffer, SequenceSampler, episode_split


def make_store(path: Path, lengths=(3, 5), keys=("action", "obs"), ends=None, meta=True) -> Path:
    """A tiny replay buffer: frame i of the store holds value i in every feature."""
    n = sum(lengths)
    root = zarr.open(str(path), mode="w")
    for k, width in zip(keys, (2, 3, 4)):
        root.create_dataset(
            f"data/{k}", data=np.repeat(np.arange(n, dtype=np.float32)[:, None], width, axis=1)
        )
    if meta:
        root.create_dataset(
            "meta/episode_ends", data=np.cumsum(lengths) if ends is None else np.asarray(ends)
        )
    return path


def reference_windows(lengths, seq, before, after):
    """Diffusion Policy's padded windows, spelled out: rows of each window, pad by repetition."""
    out, start = [], 0
    for length in lengths:
        for s in range(-before, length - seq + after + 1):
            rows = []
            for t in range(s, s + seq):
                rows.append(start + min(max(t, 0), length - 1))
            out.append(rows)
        start += length
    return out


# ---- loading ----------------------------------------------------------------------------------
def test_load_reads_keys_and_episodes(tmp_path):
    buf = ReplayBuffer.load(make_store(tmp_path / "a.zarr"), keys=["action"])
    assert list(buf.data) == ["action"]
    assert buf.n_frames == 8 and buf.n_episodes == 2
    assert buf.episode_lengths.tolist() == [3, 5]
    assert buf.episode(1)["action"][:, 0].tolist() == [3, 4, 5, 6, 7]
    assert buf.frames([1])["action"].shape == (5, 2)


def test_missing_meta_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="meta/episode_ends"):
        ReplayBuffer.load(make_store(tmp_path / "nometa.zarr", meta=False))


def test_missing_key_lists_the_present_ones(tmp_path):
    with pytest.raises(ValueError, match=r"missing data keys \['keypoint'\].*\['action', 'obs'\]"):
        ReplayBuffer.load(make_store(tmp_path / "a.zarr"), keys=["action", "keypoint"])


@pytest.mark.parametrize(
    "ends,match", [([3, 9], "rows"), ([5, 3, 8], "increasing"), ([0, 8], "increasing")]
)
def test_inconsistent_episode_ends(tmp_path, ends, match):
    with pytest.raises(ValueError, match=match):
        ReplayBuffer.load(make_store(tmp_path / "bad.zarr", ends=ends))


def test_not_a_store(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        ReplayBuffer.load(tmp_path / "nothing.zarr")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError):
        ReplayBuffer.load(tmp_path / "empty")


def test_episode_split_is_a_partition():
    tr, va = episode_split(50, val_ratio=0.02, seed=1)
    assert len(va) == 1 and len(tr) == 49 and not set(tr) & set(va)
    tr2, _ = episode_split(50, val_ratio=0.02, seed=1, max_train_episodes=10)
    assert len(tr2) == 10 and set(tr2) <= set(tr)
    assert episode_split(3)[1].size == 0


# ---- sequences --------------------------------------------------------------------------------
@pytest.mark.parametrize("seq,before,after", [(4, 1, 2), (3, 0, 0), (5, 2, 4), (2, 1, 1)])
def test_windows_match_diffusion_policy_padding(tmp_path, seq, before, after):
    lengths = (3, 5, 1)
    buf = ReplayBuffer.load(make_store(tmp_path / "a.zarr", lengths=lengths))
    s = SequenceSampler(buf, seq, before, after)
    ref = reference_windows(lengths, seq, before, after)
    assert len(s) == len(ref)
    got = [s[i]["action"][:, 0].astype(int).tolist() for i in range(len(s))]
    assert got == ref
    batch = s.batch(np.arange(len(s)))
    assert batch["obs"].shape == (len(s), seq, 3)
    assert batch["obs"][:, :, 0].astype(int).tolist() == ref


def test_windows_never_cross_episodes(tmp_path):
    buf = ReplayBuffer.load(make_store(tmp_path / "a.zarr", lengths=(4, 6)))
    s = SequenceSampler.for_policy(buf, horizon=4, n_obs_steps=2, n_action_steps=2)
    for i in range(len(s)):
        rows = s[i]["action"][:, 0]
        assert (rows < 4).all() or (rows >= 4).all()


def test_for_policy_pads_like_upstream(tmp_path):
    buf = ReplayBuffer.load(make_store(tmp_path / "a.zarr", lengths=(20,)))
    s = SequenceSampler.for_policy(buf, horizon=16, n_obs_steps=2, n_action_steps=8)
    assert (s.pad_before, s.pad_after) == (1, 7)
    assert len(s) == 20 - 16 + 7 + 1 + 1
    first, last = s[0]["action"][:, 0], s[len(s) - 1]["action"][:, 0]
    assert first[:2].tolist() == [0, 0] and first[2] == 1  # first obs repeated
    assert last[-8:].tolist() == [19] * 8  # last action repeated


def test_short_episodes_give_no_windows_and_errors(tmp_path):
    buf = ReplayBuffer.load(make_store(tmp_path / "a.zarr", lengths=(2, 10)))
    s = SequenceSampler(buf, 8, 0, 0)
    assert len(s) == 3 and s[0]["action"][0, 0] == 2  # only the long episode
    with pytest.raises(ValueError, match="no windows"):
        SequenceSampler(buf, 8, 0, 0, episodes=[0])
    with pytest.raises(ValueError, match="pad_before"):
        SequenceSampler(buf, 4, 4, 0)
    with pytest.raises(ValueError, match="horizon"):
        SequenceSampler.for_policy(buf, horizon=8, n_obs_steps=2, n_action_steps=8)
    with pytest.raises(ValueError, match="not in the buffer"):
        SequenceSampler(buf, 4, keys=["img"])
    with pytest.raises(IndexError):
        s.batch([3])


# ---- normaliser -------------------------------------------------------------------------------
def test_normaliser_maps_limits_and_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.uniform(-50, 300, size=(200, 4)).astype(np.float32)
    x[:, 2] = 7.0  # a constant feature
    y = rng.uniform(0, 512, size=(200, 9, 2))
    n = MinMaxNormalizer.fit({"x": x, "y": y})
    xn = n.normalize("x", x)
    assert xn.dtype == np.float32
    np.testing.assert_allclose(xn[:, [0, 1, 3]].min(0), -1, atol=1e-6)
    np.testing.assert_allclose(xn[:, [0, 1, 3]].max(0), 1, atol=1e-6)
    np.testing.assert_allclose(xn[:, 2], 0)
    np.testing.assert_allclose(n.unnormalize("x", xn), x, atol=1e-4)
    assert n.feature_shape("y") == (9, 2)
    t = torch.from_numpy(y[:5]).float()
    assert torch.allclose(n.unnormalize("y", n.normalize("y", t)), t, atol=1e-3)
    # JSON file and safetensors round trips give the same maps.
    for other in (
        MinMaxNormalizer.load(n.save(tmp_path / "norm.json")),
        _via_safetensors(n, tmp_path / "m.safetensors"),
    ):
        np.testing.assert_array_equal(other.normalize("x", x), xn)
        assert other.keys == ["x", "y"]


def _via_safetensors(n, path):
    from safetensors.torch import load_file, save_file

    save_file({**n.to_tensors(), "model.w": torch.zeros(2)}, str(path))
    return MinMaxNormalizer.from_tensors(load_file(str(path)))


def test_normaliser_errors():
    n = MinMaxNormalizer.fit({"a": np.zeros((3, 2))})
    with pytest.raises(KeyError, match="fitted"):
        n.normalize("b", np.zeros(2))
    with pytest.raises(ValueError, match="trailing shape"):
        n.normalize("a", np.zeros((3, 5)))
    with pytest.raises(ValueError, match="NaN"):
        MinMaxNormalizer.fit({"a": np.array([[np.nan]])})
    with pytest.raises(ValueError, match="format"):
        MinMaxNormalizer.from_dict({"params": {}})


def test_loads_the_expert_store_unchanged():
    buf = ReplayBuffer.load(EXPERT, keys=["state", "keypoint", "action"])
    assert buf.n_episodes == 200 and buf.n_frames == 25808
    assert buf.data["keypoint"].shape == (25808, 9, 2)
