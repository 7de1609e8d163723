"""Replay-buffer demonstrations: a zarr loader, a sequence sampler and a min-max normaliser.

The on-disk layout is Diffusion Policy's ``ReplayBuffer`` (zarr v2 directory store)::

    <store>.zarr/data/<key>          (N, ...)  one row per frame, all keys the same N
    <store>.zarr/meta/episode_ends   (E,)      exclusive cumulative end row of each episode

* :class:`ReplayBuffer` reads the requested ``data/`` keys into memory and checks the layout, so
  a malformed store fails with a ``ValueError`` naming what is wrong before any training starts.
* :class:`SequenceSampler` cuts fixed-length windows out of episodes with Diffusion Policy's
  edge padding: windows may start up to ``pad_before`` frames before an episode and end up to
  ``pad_after`` frames after it; the missing frames repeat the episode's first / last frame.
  For a policy with ``n_obs_steps`` To and ``n_action_steps`` Ta this is ``pad_before = To - 1``,
  ``pad_after = Ta - 1`` (:meth:`SequenceSampler.for_policy`).
* :class:`MinMaxNormalizer` maps every feature to [-1, 1] from the min / max of the data it is
  fitted on (the training episodes); constant features map to 0. It round-trips through JSON and
  through flat tensor dicts, so it can be stored next to a model in one safetensors file.

Nothing here knows a task: which keys form the observation is the caller's business.

Example:
    >>> import numpy as np, zarr, tempfile, os
    >>> d = tempfile.mkdtemp(); path = os.path.join(d, "toy.zarr")
    >>> root = zarr.open(path, mode="w")
    >>> _ = root.create_dataset("data/action", data=np.arange(10.0).reshape(5, 2))
    >>> _ = root.create_dataset("meta/episode_ends", data=np.array([2, 5]))
    >>> buf = ReplayBuffer.load(path, keys=["action"])
    >>> buf.n_episodes, buf.episode_lengths.tolist()
    (2, [2, 3])
    >>> s = SequenceSampler(buf, sequence_length=3, pad_before=1, pad_after=1)
    >>> s.sample(0)["action"][:, 0].tolist()   # episode 0 = rows 0, 1; padded at both ends
    [0.0, 0.0, 2.0]
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "MinMaxNormalizer",
    "ReplayBuffer",
    "SequenceSampler",
    "episode_split",
]

ArrayLike = Any  # np.ndarray or torch.Tensor


# ---- loading ---------------------------------------------------------------------------------
@dataclass
class ReplayBuffer:
    """Frames of many episodes: ``data[key]`` (N, ...) and ``episode_ends`` (E,).

    Build it with :meth:`load` (from a zarr store) or directly from arrays (checked either way).

    >>> buf = ReplayBuffer({"x": np.zeros((4, 1))}, np.array([1, 4]))
    >>> [buf.episode_slice(i) for i in range(2)]
    [slice(0, 1, None), slice(1, 4, None)]
    """

    data: dict[str, np.ndarray]
    episode_ends: np.ndarray
    attrs: dict[str, Any] = field(default_factory=dict)
    path: str | None = None

    def __post_init__(self) -> None:
        where = f"replay buffer {self.path}" if self.path else "replay buffer"
        ends = np.asarray(self.episode_ends)
        if ends.ndim != 1 or ends.size == 0 or not np.issubdtype(ends.dtype, np.integer):
            raise ValueError(
                f"{where}: meta/episode_ends must be a non-empty 1-D integer array, "
                f"got shape {ends.shape} dtype {ends.dtype}"
            )
        if ends[0] <= 0 or np.any(np.diff(ends) <= 0):
            raise ValueError(
                f"{where}: meta/episode_ends must be strictly increasing and > 0 (each episode "
                f"has at least one frame), got {ends[:8].tolist()}..."
            )
        if not self.data:
            raise ValueError(f"{where}: no data keys loaded")
        for key, arr in self.data.items():
            if arr.ndim < 1 or arr.shape[0] != ends[-1]:
                raise ValueError(
                    f"{where}: data/{key} has {arr.shape[0] if arr.ndim else 0} rows, but "
                    f"meta/episode_ends[-1] = {int(ends[-1])} (they must be equal)"
                )
        self.episode_ends = ends.astype(np.int64)

    @classmethod
    def load(cls, path: str | os.PathLike, keys: Sequence[str] | None = None) -> ReplayBuffer:
        """Read ``data/<key>`` for ``keys`` (default: every key) and ``meta/episode_ends``.

        Raises ``ValueError`` for a path that is not a zarr group, a store without
        ``meta/episode_ends``, a missing key (the message lists the ones present) or rows that
        do not add up.
        """
        import zarr

        path = os.fspath(path)
        if not Path(path).exists():
            raise ValueError(f"replay buffer {path}: no such file or directory")
        try:
            root = zarr.open(path, mode="r")
        except Exception as err:  # zarr raises several types for "not a store"
            raise ValueError(f"replay buffer {path}: not a readable zarr store ({err})") from None
        if not hasattr(root, "keys"):
            raise ValueError(f"replay buffer {path}: expected a zarr group, got a single array")
        if "meta" not in root or "episode_ends" not in root["meta"]:
            raise ValueError(
                f"replay buffer {path}: no meta/episode_ends array; expected Diffusion Policy's "
                "ReplayBuffer layout (data/<key> + meta/episode_ends)"
            )
        if "data" not in root:
            raise ValueError(f"replay buffer {path}: no data/ group")
        present = sorted(root["data"].keys())
        wanted = present if keys is None else list(keys)
        missing = [k for k in wanted if k not in present]
        if missing:
            raise ValueError(
                f"replay buffer {path}: missing data keys {missing}; the store has {present}"
            )
        data = {k: np.asarray(root["data"][k][:]) for k in wanted}
        ends = np.asarray(root["meta"]["episode_ends"][:])
        return cls(data, ends, dict(root.attrs), path)

    # ---- episodes ------------------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        """Total frames N."""
        return int(self.episode_ends[-1])

    @property
    def n_episodes(self) -> int:
        """Number of episodes E."""
        return int(self.episode_ends.shape[0])

    @property
    def episode_starts(self) -> np.ndarray:
        """(E,) first row of each episode."""
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        """(E,) frames per episode."""
        return self.episode_ends - self.episode_starts

    def episode_slice(self, i: int) -> slice:
        """Rows of episode ``i``."""
        if not 0 <= i < self.n_episodes:
            raise IndexError(f"episode {i}: expected 0 <= i < {self.n_episodes}")
        return slice(int(self.episode_starts[i]), int(self.episode_ends[i]))

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """Every loaded key of episode ``i``."""
        sl = self.episode_slice(i)
        return {k: v[sl] for k, v in self.data.items()}

    def frames(self, episodes: Iterable[int] | None = None) -> dict[str, np.ndarray]:
        """Rows of the given episodes (default all), concatenated per key (e.g. to fit stats)."""
        if episodes is None:
            return dict(self.data)
        rows = np.concatenate(
            [np.arange(*self.episode_slice(int(i)).indices(self.n_frames)) for i in episodes]
        )
        return {k: v[rows] for k, v in self.data.items()}

    def with_data(self, data: Mapping[str, np.ndarray]) -> ReplayBuffer:
        """Same episodes, other per-frame arrays (e.g. a derived observation)."""
        return ReplayBuffer(dict(data), self.episode_ends.copy(), dict(self.attrs), self.path)


def episode_split(
    n_episodes: int,
    val_ratio: float = 0.0,
    seed: int = 42,
    max_train_episodes: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) episode indices: ``round(E * val_ratio)`` random validation episodes (at
    least one when the ratio is > 0, never all), then optionally a random subset of the rest.

    >>> tr, va = episode_split(10, val_ratio=0.2, seed=0)
    >>> len(tr), len(va), sorted(set(tr) | set(va)) == list(range(10))
    (8, 2, True)
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes: expected >= 1, got {n_episodes}")
    if not 0.0 <= val_ratio < 1.0:
        raise ValueError(f"val_ratio: expected a fraction in [0, 1), got {val_ratio}")
    rng = np.random.default_rng(seed)
    n_val = 0 if val_ratio == 0 else min(max(1, round(n_episodes * val_ratio)), n_episodes - 1)
    perm = rng.permutation(n_episodes)
    val, train = np.sort(perm[:n_val]), np.sort(perm[n_val:])
    if max_train_episodes is not None and len(train) > max_train_episodes:
        if max_train_episodes < 1:
            raise ValueError(f"max_train_episodes: expected >= 1, got {max_train_episodes}")
        train = np.sort(rng.choice(train, size=max_train_episodes, replace=False))
    return train.astype(np.int64), val.astype(np.int64)


# ---- sequences -------------------------------------------------------------------------------
class SequenceSampler:
    """Fixed-length windows over episodes with edge padding (Diffusion Policy's sampler).

    Window ``j`` of an episode of length ``L`` starts at offset ``s`` in
    ``[-pad_before, L - sequence_length + pad_after]``; row ``s + t`` is clamped into
    ``[0, L - 1]``, which repeats the first / last frame exactly as Diffusion Policy pads.
    Windows never cross episode boundaries.

    Args:
        buffer: the frames.
        sequence_length: window length (the policy's horizon).
        pad_before, pad_after: how far windows may reach before / after an episode.
        episodes: episode indices to draw from (e.g. the training split); default all.
        keys: keys to return; default all of the buffer's.

    >>> buf = ReplayBuffer({"a": np.arange(4.0)[:, None]}, np.array([4]))
    >>> s = SequenceSampler(buf, 3, pad_before=1, pad_after=2)
    >>> len(s), s.sample(len(s) - 1)["a"].ravel().tolist()
    (5, [3.0, 3.0, 3.0])
    """

    def __init__(
        self,
        buffer: ReplayBuffer,
        sequence_length: int,
        pad_before: int = 0,
        pad_after: int = 0,
        episodes: Iterable[int] | None = None,
        keys: Sequence[str] | None = None,
    ) -> None:
        for name, v, lo in (
            ("sequence_length", sequence_length, 1),
            ("pad_before", pad_before, 0),
            ("pad_after", pad_after, 0),
        ):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")
        if pad_before >= sequence_length or pad_after >= sequence_length:
            raise ValueError(
                f"pad_before={pad_before}, pad_after={pad_after}: each must be < "
                f"sequence_length={sequence_length} (a window needs one real frame)"
            )
        keys = list(buffer.data) if keys is None else list(keys)
        missing = [k for k in keys if k not in buffer.data]
        if missing:
            raise ValueError(f"keys: {missing} not in the buffer (it has {sorted(buffer.data)})")
        eps = np.arange(buffer.n_episodes) if episodes is None else np.asarray(list(episodes))
        if eps.size and (eps.min() < 0 or eps.max() >= buffer.n_episodes):
            raise ValueError(f"episodes: indices must be in [0, {buffer.n_episodes})")
        self.buffer, self.keys = buffer, keys
        self.sequence_length, self.pad_before, self.pad_after = (
            int(sequence_length),
            int(pad_before),
            int(pad_after),
        )
        starts, lo, hi = [], [], []
        for e in eps.tolist():
            s0, length = int(buffer.episode_starts[e]), int(buffer.episode_lengths[e])
            offsets = np.arange(-pad_before, length - sequence_length + pad_after + 1)
            starts.append(s0 + offsets)
            lo.append(np.full(offsets.shape, s0))
            hi.append(np.full(offsets.shape, s0 + length - 1))
        cat = (
            (lambda xs: np.concatenate(xs).astype(np.int64))
            if starts
            else (lambda xs: np.zeros(0, np.int64))
        )
        # Per window: first (unclamped) row and the episode's first / last row.
        self._start, self._lo, self._hi = cat(starts), cat(lo), cat(hi)
        if len(self._start) == 0:
            raise ValueError(
                f"no windows of length {sequence_length} (pad_before={pad_before}, "
                f"pad_after={pad_after}) fit the selected episodes"
            )

    @classmethod
    def for_policy(
        cls,
        buffer: ReplayBuffer,
        horizon: int,
        n_obs_steps: int,
        n_action_steps: int,
        **kwargs: Any,
    ) -> SequenceSampler:
        """Windows for a ``horizon`` / ``n_obs_steps`` / ``n_action_steps`` policy, padded as
        Diffusion Policy's datasets: ``pad_before = To - 1``, ``pad_after = Ta - 1``.

        >>> buf = ReplayBuffer({"a": np.zeros((20, 2))}, np.array([20]))
        >>> SequenceSampler.for_policy(buf, 16, 2, 8).pad_after
        7
        """
        if n_obs_steps < 1 or n_action_steps < 1:
            raise ValueError(
                f"n_obs_steps={n_obs_steps}, n_action_steps={n_action_steps}: expected >= 1"
            )
        if n_obs_steps - 1 + n_action_steps > horizon:
            raise ValueError(
                f"horizon={horizon}: expected >= n_obs_steps - 1 + n_action_steps = "
                f"{n_obs_steps - 1 + n_action_steps} (the executed actions must lie inside it)"
            )
        return cls(buffer, horizon, n_obs_steps - 1, n_action_steps - 1, **kwargs)

    def __len__(self) -> int:
        return int(self._start.shape[0])

    def rows(self, index: ArrayLike) -> np.ndarray:
        """Buffer rows (B, sequence_length) of windows ``index`` (B,), padding included."""
        idx = np.asarray(index, dtype=np.int64)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise IndexError(f"window index out of range [0, {len(self)})")
        raw = self._start[idx][..., None] + np.arange(self.sequence_length)  # (B, L)
        return np.clip(raw, self._lo[idx][..., None], self._hi[idx][..., None])

    def sample(self, index: int) -> dict[str, np.ndarray]:
        """Window ``index``: ``{key: (sequence_length, ...)}``."""
        rows = self.rows(np.asarray([index]))[0]
        return {k: self.buffer.data[k][rows] for k in self.keys}

    def batch(self, index: ArrayLike) -> dict[str, np.ndarray]:
        """Windows ``index`` (B,) at once: ``{key: (B, sequence_length, ...)}`` (vectorised)."""
        rows = self.rows(index)
        return {k: self.buffer.data[k][rows] for k in self.keys}

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        return self.sample(index)


# ---- normalisation ---------------------------------------------------------------------------
class MinMaxNormalizer:
    """Per-key, per-feature affine map of ``[min, max]`` onto ``[-1, 1]``.

    ``x_n = x * scale + offset``; features whose range is below ``range_eps`` are centred on 0
    with unit scale (Diffusion Policy's ``limits`` mode). Works on numpy arrays and torch
    tensors whose trailing dims are the fitted feature shape.

    >>> n = MinMaxNormalizer.fit({"a": np.array([[0.0, 5.0], [10.0, 5.0]])})
    >>> n.normalize("a", np.array([[0.0, 5.0], [10.0, 5.0]])).tolist()
    [[-1.0, 0.0], [1.0, 0.0]]
    >>> MinMaxNormalizer.from_json(n.to_json()).unnormalize("a", np.array([0.0, 0.0])).tolist()
    [5.0, 5.0]
    """

    FORMAT = "policyprune.minmax/1"

    def __init__(self, params: Mapping[str, Mapping[str, np.ndarray]]) -> None:
        self.params: dict[str, dict[str, np.ndarray]] = {}
        for key, p in params.items():
            missing = {"scale", "offset", "min", "max"} - set(p)
            if missing:
                raise ValueError(f"normaliser[{key!r}]: missing {sorted(missing)}")
            arrs = {n: np.asarray(v, dtype=np.float64) for n, v in p.items()}
            shapes = {n: a.shape for n, a in arrs.items()}
            if len(set(shapes.values())) != 1:
                raise ValueError(f"normaliser[{key!r}]: fields differ in shape {shapes}")
            if not all(np.all(np.isfinite(a)) for a in arrs.values()) or np.any(arrs["scale"] == 0):
                raise ValueError(f"normaliser[{key!r}]: non-finite values or a zero scale")
            self.params[key] = arrs

    @classmethod
    def fit(cls, data: Mapping[str, ArrayLike], range_eps: float = 1e-4) -> MinMaxNormalizer:
        """Fit on ``{key: (N, *feature_shape)}`` (statistics over the first axis)."""
        params = {}
        for key, x in data.items():
            x = _to_numpy(x).astype(np.float64)
            if x.ndim < 1 or x.shape[0] == 0:
                raise ValueError(f"fit[{key!r}]: expected (N, ...) with N >= 1, got {x.shape}")
            if not np.all(np.isfinite(x)):
                raise ValueError(f"fit[{key!r}]: data has NaN or inf")
            lo, hi = x.min(axis=0), x.max(axis=0)
            span = hi - lo
            flat = span < range_eps
            scale = np.where(flat, 1.0, 2.0 / np.where(flat, 1.0, span))
            offset = np.where(flat, -lo, -1.0 - scale * lo)  # constant -> 0, else min -> -1
            params[key] = {"scale": scale, "offset": offset, "min": lo, "max": hi}
        return cls(params)

    @property
    def keys(self) -> list[str]:
        """Fitted keys."""
        return sorted(self.params)

    def feature_shape(self, key: str) -> tuple[int, ...]:
        """Trailing shape the key was fitted on."""
        return tuple(self._p(key)["scale"].shape)

    def _p(self, key: str) -> dict[str, np.ndarray]:
        if key not in self.params:
            raise KeyError(f"normaliser has no key {key!r} (fitted: {self.keys})")
        return self.params[key]

    def _apply(self, key: str, x: ArrayLike, inverse: bool) -> ArrayLike:
        p = self._p(key)
        fs = p["scale"].shape
        if tuple(x.shape[x.ndim - len(fs) :]) != fs:
            raise ValueError(
                f"normaliser[{key!r}]: expected trailing shape {fs}, got {tuple(x.shape)}"
            )
        scale, offset = p["scale"], p["offset"]
        if not isinstance(x, np.ndarray):  # torch: keep dtype / device
            import torch

            scale = torch.as_tensor(scale, dtype=x.dtype, device=x.device)
            offset = torch.as_tensor(offset, dtype=x.dtype, device=x.device)
            return (x - offset) / scale if inverse else x * scale + offset
        out = (x - offset) / scale if inverse else x * scale + offset
        return out.astype(x.dtype) if np.issubdtype(x.dtype, np.floating) else out

    def normalize(self, key: str, x: ArrayLike) -> ArrayLike:
        """Map ``x`` (..., *feature_shape) into [-1, 1]."""
        return self._apply(key, x, inverse=False)

    def unnormalize(self, key: str, x: ArrayLike) -> ArrayLike:
        """Inverse of :meth:`normalize`."""
        return self._apply(key, x, inverse=True)

    # ---- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (floats kept exactly: python floats are float64)."""
        return {
            "format": self.FORMAT,
            "params": {
                k: {n: a.tolist() for n, a in p.items()} for k, p in sorted(self.params.items())
            },
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MinMaxNormalizer:
        """Inverse of :meth:`to_dict`."""
        if not isinstance(data, Mapping) or data.get("format") != cls.FORMAT:
            got = data.get("format") if isinstance(data, Mapping) else type(data).__name__
            raise ValueError(f"normaliser: expected format {cls.FORMAT!r}, got {got!r}")
        return cls({k: {n: np.asarray(v) for n, v in p.items()} for k, p in data["params"].items()})

    def to_json(self) -> str:
        """Stable JSON text."""
        return json.dumps(self.to_dict(), sort_keys=True, indent=1)

    @classmethod
    def from_json(cls, text: str) -> MinMaxNormalizer:
        """Parse :meth:`to_json`."""
        return cls.from_dict(json.loads(text))

    def save(self, path: str | os.PathLike) -> Path:
        """Write JSON atomically (temp file + rename)."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(self.to_json())
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> MinMaxNormalizer:
        """Read :meth:`save`'s file."""
        return cls.from_json(Path(path).read_text())

    def to_tensors(self, prefix: str = "normalizer") -> dict[str, Any]:
        """Flat ``{f"{prefix}.{key}.{field}": float64 tensor}`` for a safetensors file."""
        import torch

        return {
            f"{prefix}.{k}.{n}": torch.from_numpy(np.ascontiguousarray(a))
            for k, p in self.params.items()
            for n, a in p.items()
        }

    @classmethod
    def from_tensors(
        cls, tensors: Mapping[str, Any], prefix: str = "normalizer"
    ) -> MinMaxNormalizer:
        """Inverse of :meth:`to_tensors`; entries without ``prefix`` are ignored."""
        params: dict[str, dict[str, np.ndarray]] = {}
        head = prefix + "."
        for name, t in tensors.items():
            if not name.startswith(head):
                continue
            key, _, fld = name[len(head) :].rpartition(".")
            params.setdefault(key, {})[fld] = _to_numpy(t)
        if not params:
            raise ValueError(f"no normaliser tensors with prefix {prefix!r}")
        return cls(params)

    def __repr__(self) -> str:
        return f"MinMaxNormalizer({ {k: self.feature_shape(k) for k in self.keys} })"


def _to_numpy(x: ArrayLike) -> np.ndarray:
    if isinstance(x, np.ndarray):
        return x
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    return np.asarray(x)
