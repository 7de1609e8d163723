"""The Push-T low-dimensional observation: 9 block keypoints (flattened) + agent position = 20-D.

Diffusion Policy's ``PushTLowdimDataset`` and its keypoint env build the same vector; at test
time it is computed from the live env state with the same 9 block-frame keypoints
(``kp = R(angle) @ local + (x, y)``), so :func:`obs_from_state` must agree with the dataset's
``keypoint`` column, which :func:`load_lowdim` checks.

Example:
    >>> import numpy as np
    >>> obs_from_state(np.array([[100.0, 200.0, 256.0, 300.0, 0.0]])).shape
    (1, 20)
"""

from __future__ import annotations

import os

import numpy as np

from policyprune.data import ReplayBuffer

OBS_DIM, ACTION_DIM = 20, 2
#: Diffusion Policy's 9 block keypoints in the block frame (README table / root attribute
#: ``dp_block_keypoints_local``); the human set has no attribute, so the table is the default.
KEYPOINTS_LOCAL = np.array(
    [
        [9.269786713763871, 90.04097352393619],
        [-60.983472364471474, -1.1867297607997276],
        [60.91275557727772, -1.3933642242328201],
        [-0.2705034390160016, 25.54362499146542],
        [-14.064927576212233, 122.81585355412153],
        [39.002738500170146, 32.857404276587566],
        [-39.966414424694534, 32.729655446429945],
        [-16.82434437939744, 62.86317892234989],
        [23.54146122024909, -1.7002881094626152],
    ]
)
#: Largest keypoint disagreement (px) tolerated between a dataset and the formula.
KEYPOINT_TOL_PX = 0.5


def keypoints_from_state(state: np.ndarray, local: np.ndarray = KEYPOINTS_LOCAL) -> np.ndarray:
    """World keypoints (..., 9, 2) of states ``[ax, ay, bx, by, angle]`` (..., 5)."""
    state = np.asarray(state, dtype=np.float64)
    a = state[..., 4]
    c, s = np.cos(a)[..., None], np.sin(a)[..., None]  # (..., 1)
    x = c * local[:, 0] - s * local[:, 1] + state[..., 2:3]  # (..., 9)
    y = s * local[:, 0] + c * local[:, 1] + state[..., 3:4]  # (..., 9)
    return np.stack([x, y], axis=-1)


def lowdim_obs(keypoint: np.ndarray, agent_pos: np.ndarray) -> np.ndarray:
    """``concat(keypoint.reshape(..., 18), agent_pos)``: (..., 20) float32."""
    kp = np.asarray(keypoint)
    flat = kp.reshape(*kp.shape[:-2], kp.shape[-2] * kp.shape[-1])
    return np.concatenate([flat, np.asarray(agent_pos)], axis=-1).astype(np.float32)


def obs_from_state(state: np.ndarray, local: np.ndarray = KEYPOINTS_LOCAL) -> np.ndarray:
    """The policy observation (..., 20) of env states (..., 5), as the dataset builds it."""
    state = np.asarray(state)
    return lowdim_obs(keypoints_from_state(state, local), state[..., :2])


def keypoint_error(buffer: ReplayBuffer, local: np.ndarray = KEYPOINTS_LOCAL) -> float:
    """Max |data/keypoint - formula(data/state)| in px (0 up to float32 storage error)."""
    pred = keypoints_from_state(buffer.data["state"], local)
    return float(np.abs(pred - buffer.data["keypoint"].astype(np.float64)).max())


def load_lowdim(path: str | os.PathLike) -> ReplayBuffer:
    """A Push-T replay buffer (scripted-expert or Diffusion Policy's human set) as
    ``{"obs": (N, 20), "action": (N, 2)}``; ``state`` is kept for diagnostics.

    Raises ``ValueError`` on a malformed store, wrong shapes, or keypoints that do not match the
    9-keypoint table (then the env-side observation would differ from the training one).
    """
    buf = ReplayBuffer.load(path, keys=["state", "keypoint", "action"])
    shapes = {k: buf.data[k].shape[1:] for k in ("state", "keypoint", "action")}
    if shapes != {"state": (5,), "keypoint": (9, 2), "action": (2,)}:
        raise ValueError(
            f"replay buffer {path}: expected per-frame shapes state (5,), keypoint (9, 2), "
            f"action (2,), got {shapes}"
        )
    local = np.asarray(buf.attrs.get("dp_block_keypoints_local", KEYPOINTS_LOCAL), np.float64)
    if local.shape != (9, 2):
        raise ValueError(f"{path}: attribute dp_block_keypoints_local has shape {local.shape}")
    err = keypoint_error(buf, local)
    if err > KEYPOINT_TOL_PX or np.abs(local - KEYPOINTS_LOCAL).max() > 1e-6:
        raise ValueError(
            f"{path}: data/keypoint differs from the 9-keypoint formula by {err:.3g} px (or its "
            "keypoint table differs from Diffusion Policy's); the env observation would not "
            "match the training observation"
        )
    data = {
        "obs": lowdim_obs(buf.data["keypoint"], buf.data["state"][:, :2]),
        "action": buf.data["action"].astype(np.float32),
        "state": buf.data["state"],
    }
    return buf.with_data(data)
