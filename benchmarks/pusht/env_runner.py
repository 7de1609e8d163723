"""Batched gym-pusht evaluation with Diffusion Policy's Push-T protocol.

* reset each env to one of the eval states with ``reset(options={"reset_to_state": s})``
  (gym-pusht sets the block position, then its angle: exactly Diffusion Policy's legacy test
  states);
* the policy sees the last ``n_obs_steps`` observations (the first one repeated at reset) and
  returns ``n_action_steps`` actions, executed one per env step (10 Hz);
* an episode stops at success (coverage > 0.95, gym-pusht terminates) or after 300 env steps;
* its score is the max reward over the episode, reward = clip(coverage / 0.95, 0, 1).

All envs run in lockstep in one process and the policy is called once per chunk for every
still-running env, so the denoiser sees a batch of up to 50.

Example:
    >>> import numpy as np
    >>> hold = lambda obs: np.repeat(obs[:, -1:, 18:20], 8, axis=1)   # stay in place
    >>> r = run_policy(hold, np.array([[235, 124, 299.6, 145.2, 5.378]]), max_steps=16,
    ...                progress=False)
    >>> r.steps.tolist(), bool(r.success[0])
    ([16], False)
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .obs import obs_from_state

ENV_ID = "gym_pusht/PushT-v0"
MAX_STEPS = 300
SUCCESS_COVERAGE = 0.95

Policy = Callable[[np.ndarray], np.ndarray]  # (B, To, 20) -> (B, Ta, 2)


def load_eval_states(path: str | os.PathLike, split: str = "test") -> np.ndarray:
    """The (S, 5) ``reset_to_state`` vectors of ``split`` (``test`` or ``held_out``).

    Raises ``ValueError`` for a missing file or key, or entries that are not finite 5-vectors.

    >>> path = Path(__file__).parent / "data" / "pusht_eval_states.json"  # vendored
    >>> load_eval_states(path).shape, load_eval_states(path, "held_out").shape
    ((50, 5), (50, 5))
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"eval states {path}: no such file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"eval states {path}: not JSON ({err})") from None
    if not isinstance(data, dict) or split not in data:
        keys = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"eval states {path}: expected a key {split!r}, got {keys}")
    try:
        states = np.asarray(data[split], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"eval states {path}[{split!r}]: not a list of numeric vectors") from None
    if states.ndim != 2 or states.shape[1] != 5 or states.shape[0] == 0:
        raise ValueError(
            f"eval states {path}[{split!r}]: expected shape (S, 5) "
            f"[agent_x, agent_y, block_x, block_y, block_angle], got {states.shape}"
        )
    if not np.all(np.isfinite(states)):
        raise ValueError(f"eval states {path}[{split!r}]: non-finite entries")
    return states


@dataclass
class RolloutResult:
    """Per-episode outcome of one seed: ``score`` (max reward), ``success``, ``steps``."""

    score: np.ndarray
    success: np.ndarray
    steps: np.ndarray
    seed: int = 0
    frames: list[np.ndarray] = field(default_factory=list)

    @property
    def mean(self) -> float:
        return float(self.score.mean())

    @property
    def std(self) -> float:
        return float(self.score.std())

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "mean_score": self.mean,
            "std_over_states": self.std,
            "success_rate": float(self.success.mean()),
            "mean_steps": float(self.steps.mean()),
            "scores": [round(float(s), 6) for s in self.score],
        }


def make_env(render: bool = False) -> Any:
    """A headless gym-pusht env with the state observation and the 300-step limit."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # pygame without a display
    import gym_pusht  # noqa: F401  (registers the env id)
    import gymnasium as gym

    return gym.make(
        ENV_ID,
        obs_type="state",
        render_mode="rgb_array",
        max_episode_steps=MAX_STEPS,
        disable_env_checker=True,
    )


def run_policy(
    policy: Policy,
    states: np.ndarray,
    *,
    n_obs_steps: int = 2,
    n_action_steps: int = 8,
    max_steps: int = MAX_STEPS,
    seed: int = 0,
    progress: bool = True,
    record: int | None = None,
    record_every: int = 8,
) -> RolloutResult:
    """Roll ``policy`` out from every state in lockstep; ``record`` keeps frames of that env.

    ``seed`` only labels the result: the policy holds its own noise generator.
    """
    states = np.asarray(states, dtype=np.float64)
    n = len(states)
    envs = [make_env() for _ in range(n)]
    hist = np.zeros((n, n_obs_steps, 20), np.float32)
    for i, (env, s) in enumerate(zip(envs, states)):
        obs, _ = env.reset(options={"reset_to_state": s.tolist()})
        hist[i] = obs_from_state(obs)  # the first observation fills the history
    score, success = np.zeros(n), np.zeros(n, bool)
    steps, done = np.zeros(n, np.int64), np.zeros(n, bool)
    frames: list[np.ndarray] = []
    if record is not None:
        frames.append(envs[record].render())
    bar, task = _bar(progress, n * max_steps)
    try:
        while not done.all():
            active = np.flatnonzero(~done)
            actions = np.asarray(policy(hist[active]))  # (A, Ta, 2)
            if actions.shape != (len(active), n_action_steps, 2):
                raise ValueError(
                    f"policy: expected actions ({len(active)}, {n_action_steps}, 2)"
                    f", got {actions.shape}"
                )
            before = steps.sum()
            for j, i in enumerate(active):
                for k in range(n_action_steps):
                    obs, reward, terminated, truncated, info = envs[i].step(actions[j, k])
                    steps[i] += 1
                    score[i] = max(score[i], float(reward))
                    success[i] |= bool(info.get("is_success", False))
                    hist[i] = np.roll(hist[i], -1, axis=0)
                    hist[i, -1] = obs_from_state(obs)
                    if i == record and steps[i] % record_every == 0:
                        frames.append(envs[i].render())
                    if terminated or truncated or steps[i] >= max_steps:
                        done[i] = True
                        break
            if bar is not None:
                finished = done.sum() * max_steps + steps[~done].sum()
                bar.update(task, completed=int(finished), score=float(score.mean()))
            assert steps.sum() > before
    finally:
        if bar is not None:
            bar.stop()
        for env in envs:
            env.close()
    if record is not None:
        frames.append(envs[record].render())
    return RolloutResult(score, success, steps, seed, frames)


def evaluate(
    make_policy: Callable[[int], Policy],
    states: np.ndarray,
    seeds: Sequence[int],
    progress: bool = True,
    **kwargs: Any,
) -> dict[str, Any]:
    """Run every seed; mean ± std over seeds (of per-seed means) and over all episodes."""
    runs = [run_policy(make_policy(s), states, seed=s, progress=progress, **kwargs) for s in seeds]
    means = np.array([r.mean for r in runs])
    pooled = np.concatenate([r.score for r in runs])
    return {
        "n_states": int(len(states)),
        "seeds": list(seeds),
        "mean_score": float(means.mean()),
        "std_over_seeds": float(means.std()) if len(runs) > 1 else None,
        "std_over_states": float(pooled.std()),
        "success_rate": float(np.concatenate([r.success for r in runs]).mean()),
        "mean_steps": float(np.concatenate([r.steps for r in runs]).mean()),
        "per_seed": [r.to_dict() for r in runs],
    }


def save_strip(
    frames: Sequence[np.ndarray], path: str | os.PathLike, max_frames: int = 8, size: int = 160
) -> Path:
    """A horizontal PNG strip of up to ``max_frames`` evenly spaced rollout frames."""
    from PIL import Image

    if not frames:
        raise ValueError("frames: nothing recorded (pass record= to run_policy)")
    pick = np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round().astype(int)
    tiles = [Image.fromarray(frames[i]).resize((size, size)) for i in pick]
    strip = Image.new("RGB", (size * len(tiles), size), "white")
    for j, t in enumerate(tiles):
        strip.paste(t, (j * size, 0))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    strip.save(path)
    return path


def _bar(show: bool, total: int) -> tuple[Any, Any]:
    if not show:
        return None, None
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(
        TextColumn("[bold]rollout"),
        BarColumn(),
        TextColumn("score {task.fields[score]:.3f}"),
        TimeElapsedColumn(),
        transient=True,
    )
    bar.start()
    return bar, bar.add_task("rollout", total=total, score=0.0)
