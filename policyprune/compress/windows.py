"""Training windows for compression: observations built from replay-buffer keys, normalised.

A Diffusion Policy low-dim policy sees, per frame, a vector assembled from the replay buffer's
``data/`` keys (Push-T: the 9 flattened block keypoints, then the first two ``state`` columns,
the agent position). :func:`parse_obs_keys` reads that recipe from a short string
(``"keypoint,state:2"``: each key flattened per frame, ``key:K`` keeps its first K columns);
:class:`Windows` cuts Diffusion Policy windows (edge padding, :class:`~policyprune.data.
SequenceSampler`) from the chosen episodes and applies the policy's own normaliser, so a batch is
exactly what the denoiser was trained on: ``{"action": (B, T, Da), "cond": {"cond": (B, To, Do)}}``.
:class:`WindowBatches` iterates them in seeded random order with a checkpointable pass counter.

Example:
    >>> import numpy as np
    >>> from policyprune.data import ReplayBuffer
    >>> buf = ReplayBuffer({"keypoint": np.zeros((6, 9, 2)), "state": np.ones((6, 5)),
    ...                     "action": np.zeros((6, 2))}, np.array([6]))
    >>> keys = parse_obs_keys("keypoint,state:2")
    >>> w = Windows(buf, keys, horizon=4, n_obs_steps=2, n_action_steps=2)
    >>> b = w.batch(np.arange(2))
    >>> b["action"].shape, b["cond"]["cond"].shape
    (torch.Size([2, 4, 2]), torch.Size([2, 2, 20]))
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..data import ReplayBuffer, SequenceSampler
from ..errors import InvalidValue, check_int


@dataclass(frozen=True)
class ObsKey:
    """One ``data/`` key of the observation: flattened per frame, optionally its first
    ``columns`` only."""

    key: str
    columns: int | None = None

    def __str__(self) -> str:
        return self.key if self.columns is None else f"{self.key}:{self.columns}"


def parse_obs_keys(text: str) -> tuple[ObsKey, ...]:
    """``"keypoint,state:2"`` -> keys in order (``key:K``: the first K columns).

    >>> [str(k) for k in parse_obs_keys("keypoint, state:2")]
    ['keypoint', 'state:2']
    >>> parse_obs_keys("state:x")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: obs_keys: expected comma-separated 'key' or 'key:K' (K a \
positive int), got 'state:x'
    """
    if not isinstance(text, str) or not text.strip():
        raise InvalidValue("obs_keys", "a non-empty string such as 'keypoint,state:2'", repr(text))
    out = []
    for part in (p.strip() for p in text.split(",")):
        key, _, cols = part.partition(":")
        if not key or (cols and not (cols.isdigit() and int(cols) > 0)):
            raise InvalidValue(
                "obs_keys", "comma-separated 'key' or 'key:K' (K a positive int)", repr(part)
            )
        out.append(ObsKey(key, int(cols) if cols else None))
    return tuple(out)


def observation(buffer: ReplayBuffer, keys: Sequence[ObsKey]) -> np.ndarray:
    """The per-frame observation (N, D) from ``keys`` (float32)."""
    parts = []
    for k in keys:
        if k.key not in buffer.data:
            raise InvalidValue(
                "obs_keys", f"keys of the replay buffer ({sorted(buffer.data)})", repr(k.key)
            )
        x = np.asarray(buffer.data[k.key], dtype=np.float32).reshape(buffer.n_frames, -1)
        if k.columns is not None:
            if k.columns > x.shape[1]:
                raise InvalidValue(
                    f"obs_keys {k}", f"at most {x.shape[1]} columns (data/{k.key})", k.columns
                )
            x = x[:, : k.columns]
        parts.append(x)
    return np.concatenate(parts, axis=1)


class Windows:
    """Normalised policy windows of ``buffer`` (see the module docstring).

    Args:
        buffer: the demonstrations.
        obs_keys: how a frame's observation is assembled.
        horizon, n_obs_steps, n_action_steps: the policy's window sizes.
        episodes: episodes to draw from (default all).
        normalize: ``normalize(field, x)`` with ``field`` ``"obs"`` / ``"action"`` (torch in,
            torch out); default identity.
        action_key: the buffer's action key.
        obs_dim: expected observation width (checked: a dataset that does not match the
            policy's config fails here, naming both).

    >>> buf = ReplayBuffer({"obs": np.zeros((8, 3)), "action": np.zeros((8, 2))}, np.array([8]))
    >>> len(Windows(buf, parse_obs_keys("obs"), horizon=4, n_obs_steps=2, n_action_steps=2))
    7
    >>> Windows(buf, parse_obs_keys("obs"), 4, 2, 2, obs_dim=5)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: obs_keys: expected an observation of 5 numbers per frame \
(the policy's obs_dim), got 3 from obs
    """

    def __init__(
        self,
        buffer: ReplayBuffer,
        obs_keys: Sequence[ObsKey],
        horizon: int,
        n_obs_steps: int,
        n_action_steps: int,
        *,
        episodes: Iterable[int] | None = None,
        normalize: Callable[[str, Tensor], Tensor] | None = None,
        action_key: str = "action",
        obs_dim: int | None = None,
    ) -> None:
        if action_key not in buffer.data:
            raise InvalidValue(
                "action_key",
                f"a key of the replay buffer ({sorted(buffer.data)})",
                repr(action_key),
            )
        obs = observation(buffer, obs_keys)
        if obs_dim is not None and obs.shape[1] != obs_dim:
            raise InvalidValue(
                "obs_keys",
                f"an observation of {obs_dim} numbers per frame (the policy's obs_dim)",
                f"{obs.shape[1]} from {', '.join(map(str, obs_keys))}",
            )
        act = np.asarray(buffer.data[action_key], dtype=np.float32).reshape(buffer.n_frames, -1)
        self.buffer = buffer.with_data({"obs": obs, "action": act})
        self.sampler = SequenceSampler.for_policy(
            self.buffer, horizon, n_obs_steps, n_action_steps, episodes=episodes
        )
        self.n_obs_steps = n_obs_steps
        self.normalize = normalize or (lambda field, x: x)

    def __len__(self) -> int:
        return len(self.sampler)

    def batch(self, index: Any) -> dict[str, Any]:
        """``{"action": (B, T, Da), "cond": {"cond": (B, To, Do)}}``, normalised float32."""
        b = self.sampler.batch(np.asarray(index))
        obs = torch.from_numpy(np.ascontiguousarray(b["obs"][:, : self.n_obs_steps]))
        act = torch.from_numpy(np.ascontiguousarray(b["action"]))
        with torch.no_grad():
            return {
                "action": self.normalize("action", act).float(),
                "cond": {"cond": self.normalize("obs", obs).float()},
            }


class WindowBatches:
    """Re-iterable random batches of ``windows`` (one pass = ``len // batch_size`` batches);
    pass ``k`` uses ``default_rng([seed, k])``, and the pass counter is the checkpointed state.

    >>> class W:
    ...     def __len__(self): return 5
    ...     def batch(self, i): return {"i": list(i)}
    >>> [len(b["i"]) for b in WindowBatches(W(), 2, seed=0)]
    [2, 2]
    """

    def __init__(self, windows: Any, batch_size: int, seed: int) -> None:
        check_int("batch_size", batch_size, low=1)
        if len(windows) < batch_size:
            raise InvalidValue(
                "batch_size", f"at most the {len(windows)} training windows", batch_size
            )
        self.windows, self.batch_size, self.seed, self.epoch = windows, batch_size, seed, 0

    def __iter__(self) -> Iterator[dict[str, Any]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        self.epoch += 1
        perm = rng.permutation(len(self.windows))
        for i in range(len(perm) // self.batch_size):
            yield self.windows.batch(perm[i * self.batch_size : (i + 1) * self.batch_size])

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch = int(state["epoch"])


__all__ = ["ObsKey", "WindowBatches", "Windows", "observation", "parse_obs_keys"]
