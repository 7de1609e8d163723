"""Draw the 50 held-out Push-T initial states and write them into ``pusht_eval_states.json``.

The held-out states are what gym-pusht's own ``reset(seed=s)`` draws for s = 10000-10049: gym
seeds outside the training episodes' (0-199), drawn by a different generator than Diffusion
Policy's 50 test states (legacy ``np.random.RandomState`` seeds 100000-100049), so the two sets
share no state. Each state is stored as the ``reset_to_state`` vector that recreates it, plus the
observation the environment reports right after that reset. The command is deterministic:
rerunning it rewrites the same file (``--check`` only compares).

Usage:
    python -m benchmarks.pusht.make_heldout_states            # (re)write the held-out keys
    python -m benchmarks.pusht.make_heldout_states --check    # exit 1 if the file differs

Example:
    >>> v = reset_vector(10000)
    >>> [float(x) for x in v[:4]], round(float(v[4]), 6)
    ([116.0, 256.0, 220.0, 227.0], 0.466688)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from .env_runner import ENV_ID

EVAL_STATES = Path(__file__).resolve().parent / "data" / "pusht_eval_states.json"
FIRST_SEED = 10000
N_STATES = 50
COMMAND = "python -m benchmarks.pusht.make_heldout_states"


def reset_vector(seed: int) -> np.ndarray:
    """The ``reset_to_state`` vector gym-pusht's ``reset(seed=seed)`` draws.

    Mirrors ``PushTEnv.reset``: the env seeds ``np_random`` with gymnasium's seeding and draws
    agent x, y, block x, y as integers and the block angle uniform in [-pi, pi), in that order.
    :func:`draw` checks the result against a real ``reset(seed=seed)``.
    """
    from gymnasium.utils import seeding

    rng, _ = seeding.np_random(int(seed))
    return np.array(
        [
            rng.integers(50, 450),
            rng.integers(50, 450),
            rng.integers(100, 400),
            rng.integers(100, 400),
            rng.uniform(-np.pi, np.pi),
        ],
        dtype=np.float64,
    )


def draw(seeds: list[int]) -> tuple[list[list[float]], list[list[float]]]:
    """``(reset vectors, initial observations)`` for ``seeds``, each checked against the env.

    Raises ``RuntimeError`` when a vector does not reproduce the env's own seeded reset (a
    gym-pusht version whose reset draws differently).
    """
    import gym_pusht  # noqa: F401  (registers the env id)
    import gymnasium as gym

    env = gym.make(ENV_ID, obs_type="state")
    vectors, observations = [], []
    try:
        for seed in seeds:
            vec = reset_vector(seed)
            seeded, _ = env.reset(seed=seed)
            obs, _ = env.reset(options={"reset_to_state": vec.tolist()})
            if not np.array_equal(np.asarray(seeded), np.asarray(obs)):
                raise RuntimeError(
                    f"seed {seed}: reset_to_state {vec.tolist()} gives {np.asarray(obs).tolist()}, "
                    f"reset(seed={seed}) gives {np.asarray(seeded).tolist()}"
                )
            vectors.append([float(x) for x in vec])
            observations.append([float(x) for x in np.asarray(obs, dtype=np.float64)])
    finally:
        env.close()
    return vectors, observations


def held_out_entries(first_seed: int = FIRST_SEED, n: int = N_STATES) -> dict:
    """The JSON keys this command owns: ``held_out``, its seeds, observations and provenance."""
    seeds = list(range(first_seed, first_seed + n))
    vectors, observations = draw(seeds)
    return {
        "held_out": vectors,
        "held_out_seeds": seeds,
        "held_out_initial_obs": observations,
        "held_out_source": (
            f"gym-pusht {ENV_ID} reset(seed=s) for s = {seeds[0]}-{seeds[-1]}, written by `{COMMAND}`"
        ),
    }


def check_disjoint(data: dict) -> None:
    """Raise ``ValueError`` if a held-out state or seed is also a test state or seed."""
    test = {tuple(v) for v in data["test"]}
    shared = [v for v in data["held_out"] if tuple(v) in test]
    if shared:
        raise ValueError(f"held-out states also in the test set: {shared}")
    seeds = set(data["test_seeds"]) & set(data["held_out_seeds"])
    if seeds:
        raise ValueError(f"held-out seeds also test seeds: {sorted(seeds)}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--file", type=Path, default=EVAL_STATES)
    p.add_argument("--check", action="store_true", help="compare only; exit 1 on a difference")
    a = p.parse_args(argv)
    data = json.loads(a.file.read_text())
    new = dict(data, **held_out_entries())
    check_disjoint(new)
    if a.check:
        same = new == data
        print(f"{a.file}: held-out states {'match' if same else 'DIFFER from'} `{COMMAND}`")
        return 0 if same else 1
    a.file.write_text(json.dumps(new, indent=1) + "\n")
    print(f"wrote {len(new['held_out'])} held-out states to {a.file}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
