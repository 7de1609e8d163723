"""The score of doing nothing: a policy that holds the agent where it is, same protocol.

Push-T's score is the *maximum* coverage over an episode, so a test state whose block already
overlaps the goal scores above 0 before any push. This no-op policy measures that floor; a
learned policy's score is only informative above it.

Example:
    python -m benchmarks.pusht.floor          # -> benchmarks/pusht/runs/full/floor.json
    python -m benchmarks.pusht.results benchmarks/pusht/runs/full   # the table shows it
"""

from __future__ import annotations

import argparse
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .env_runner import evaluate, load_eval_states
from .policy import ModelConfig, write_json
from .train_teacher import DEFAULT_DATA

HERE = Path(__file__).resolve().parent


class HoldPolicy:
    """Every action is the current agent position (the last observation's last two entries).

    >>> HoldPolicy(3)(np.arange(40.0).reshape(1, 2, 20)).tolist()
    [[[38.0, 39.0], [38.0, 39.0], [38.0, 39.0]]]
    """

    def __init__(self, n_action_steps: int = 8) -> None:
        self.n_action_steps = n_action_steps

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        here = np.asarray(obs)[:, -1:, 18:20]  # (B, 1, 2) agent x, y
        return np.repeat(here, self.n_action_steps, axis=1)  # (B, Ta, 2)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Push-T no-op floor score")
    p.add_argument(
        "--eval-states-file", type=Path, default=DEFAULT_DATA.parent / "pusht_eval_states.json"
    )
    p.add_argument("--states", type=int, default=50)
    p.add_argument("--run", type=Path, default=HERE / "runs" / "full", help="sweep folder")
    a = p.parse_args(argv)
    states = load_eval_states(a.eval_states_file, "test")[: a.states]
    cfg = ModelConfig()  # the benchmark's observation / action windows
    ev = evaluate(
        lambda seed: HoldPolicy(cfg.n_action_steps),
        states,
        [0],
        n_obs_steps=cfg.n_obs_steps,
        n_action_steps=cfg.n_action_steps,
    )
    out = {
        "policy": "hold the agent position (no-op)",
        "measured_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m benchmarks.pusht.floor",
        **ev,
    }
    a.run.mkdir(parents=True, exist_ok=True)
    write_json(a.run / "floor.json", out)
    print(f"no-op floor: score {ev['mean_score']:.3f}, success {ev['success_rate']:.2f}")


if __name__ == "__main__":
    main()
