"""On-policy teacher labels for a trajectory student (DAgger rounds; issue #15).

A trajectory student is trained on the teacher's ODE trajectories at the *demonstrations'*
observations, but closed loop it meets the states its own actions lead to. Each round here

1. rolls the current student out closed loop from ``episodes`` fresh starts (gym-pusht
   ``reset(seed=s)`` vectors, s from ``first_seed``: disjoint from the test states, legacy seeds
   100000-100049, and the held-out states, gym seeds 10000-10049) and records the observation
   window of every policy call;
2. labels those windows with the teacher's trajectories (:func:`policyprune.distill.bank.build_bank`
   over :class:`~policyprune.distill.bank.ConditionWindows`: the same solver, grid and passes as
   the student's demonstration bank);
3. trains the student ``steps`` more on the demonstration bank plus every on-policy bank so far
   (each repeated ``repeat`` times), and scores it on the curve states (training side).

Before training, the round's endpoint error on its own fresh on-policy windows and on the
demonstration bank is recorded (``gap``): how much worse the student is where it actually goes.
Every stage is saved atomically in ``<run>/onpolicy/<student>/round-K/`` and a killed run resumes
(rerun the command); the result is a student folder ``<run>/students/<student>-dagger/`` in the
schema :mod:`benchmarks.pusht.table2` scores (cell ``lightdp-4-8-traj4-dagger``), its cost
adding the rounds' rollout, labelling and training core-minutes to the base student's.

Usage::

    python -m benchmarks.pusht.onpolicy --run benchmarks/pusht/runs/pilot \\
        --student benchmarks/pusht/results/students/4-8-learned+ddpm6000-traj-4 --threads 1

Example:
    >>> rollout_starts(20000, 2).shape
    (2, 5)
"""

from __future__ import annotations

import argparse
import copy
import json
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

import policyprune as pp
from policyprune.distill import TrajectoryConfig, TrajectoryDistiller
from policyprune.distill.bank import (
    BankBatches,
    ConditionWindows,
    bank_cpu_minutes,
    build_bank,
    concat_banks,
)
from policyprune.errors import check_int
from policyprune.train import fit

from .compress import Budget
from .env_runner import run_policy
from .make_heldout_states import reset_vector
from .policy import ChunkPolicy, atomic_write, write_json
from .students import BANK_PASSES, Students, _now
from .table2 import load_student_info, load_student_model, student_sampler


@dataclass(frozen=True)
class OnPolicyConfig:
    """The rounds' settings (recorded in the result's ``student.json``)."""

    rounds: int = 2
    episodes: int = 64  # rollouts per round (each ~38 policy calls at 300 env steps)
    steps: int = 1500  # optimizer steps per round
    repeat: int = 3  # weight of each on-policy bank in the training mix
    lr: float = 1e-4
    first_seed: int = 20000  # gym reset seeds: round k uses first_seed + k * episodes + i

    def __post_init__(self) -> None:
        for name in ("rounds", "episodes", "steps", "repeat", "first_seed"):
            check_int(name, getattr(self, name), low=1 if name != "first_seed" else 0)
        if not (isinstance(self.lr, float) and 0.0 < self.lr < 1.0):
            raise ValueError(f"lr: expected a float in (0, 1), got {self.lr!r}")


def rollout_starts(first_seed: int, n: int) -> np.ndarray:
    """``(n, 5)`` reset vectors of gym-pusht ``reset(seed=s)``, s = first_seed ... + n - 1."""
    return np.stack([reset_vector(s) for s in range(first_seed, first_seed + n)])


class RecordingPolicy(ChunkPolicy):
    """A :class:`ChunkPolicy` that keeps every raw observation window it is asked about."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.windows: list[np.ndarray] = []

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.windows.append(np.array(obs, dtype=np.float32))
        return super().__call__(obs)


def collect(sampler: nn.Module, runner: Students, starts: np.ndarray, seed: int) -> dict:
    """Roll ``sampler`` out from ``starts``; the raw windows (N, To, 20) and the scores."""
    cfg = runner.mcfg
    policy = RecordingPolicy(sampler, runner.normalizer, cfg.n_obs_steps, cfg.n_action_steps, seed)
    rng = torch.get_rng_state()
    try:
        result = run_policy(
            policy,
            starts,
            n_obs_steps=cfg.n_obs_steps,
            n_action_steps=cfg.n_action_steps,
            seed=seed,
            progress=False,
        )
    finally:
        torch.set_rng_state(rng)
    return {"windows": np.concatenate(policy.windows), "score": float(result.score.mean())}


@torch.no_grad()
def endpoint_error(d: TrajectoryDistiller, bank: dict[str, Any], n: int = 1024) -> float:
    """The student's mean endpoint loss on (up to) the first ``n`` entries of ``bank``."""
    b = next(iter(BankBatches(_head(bank, n), min(n, bank["noise"].shape[0]), seed=0)))
    training = d.student.training
    d.student.eval()
    try:
        return float(d.loss(b))
    finally:
        d.student.train(training)


def _head(bank: dict[str, Any], n: int) -> dict[str, Any]:
    return {
        "cond": {k: v[:n] for k, v in bank["cond"].items()},
        "noise": bank["noise"][:n],
        "trajectory": bank["trajectory"][:n],
    }


class OnPolicy:
    """Runs (or resumes) the rounds for one trajectory student (see the module docstring)."""

    def __init__(self, runner: Students, student_dir: Path, config: OnPolicyConfig) -> None:
        self.runner, self.config = runner, config
        self.base_dir = Path(student_dir)
        self.info = load_student_info(self.base_dir)
        if self.info["kind"] != "traj":
            raise ValueError(
                f"--student: expected a trajectory student (kind 'traj'), got {self.info['kind']!r}"
            )
        self.work = runner.run / "onpolicy" / self.base_dir.name
        self.out_dir = runner.run / "students" / f"{self.base_dir.name}-dagger"
        self.tconfig = TrajectoryConfig.from_dict(self.info["config"])

    def distiller(self, student: nn.Module, seed: int) -> TrajectoryDistiller:
        config = TrajectoryConfig.from_dict({**self.tconfig.to_dict(), "seed": seed})
        return TrajectoryDistiller(
            self.runner.teacher, student, self.runner.mcfg.schedule(), config=config
        )

    def model(self, k: int) -> tuple[nn.Module, Any]:
        """The student after round ``k - 1`` (``k = 0``: the base student)."""
        src = self.base_dir if k == 0 else self.work / f"round-{k - 1}"
        return load_student_model(src, self.runner.mcfg)

    def sampler(self, model: nn.Module) -> nn.Module:
        return student_sampler(model, self.runner.mcfg, self.info, int(self.info["nfes"][0]))

    def round(self, k: int, demo: dict[str, Any], banks: list[dict[str, Any]]) -> dict[str, Any]:
        """Round ``k`` (resumed from whatever of it is on disk); its ``round.json``."""
        rdir, cfg, runner = self.work / f"round-{k}", self.config, self.runner
        done = rdir / "round.json"
        if done.is_file():
            banks.append(self._bank(k, None))
            return json.loads(done.read_text())
        model, result = self.model(k)
        obs_path = rdir / "windows.npz"
        t0 = time.time()
        if not obs_path.is_file():
            starts = rollout_starts(cfg.first_seed + k * cfg.episodes, cfg.episodes)
            got = collect(self.sampler(model), runner, starts, seed=k)
            got["minutes"] = (time.time() - t0) / 60 * runner.threads
            atomic_write(obs_path, lambda p: _savez(p, got))
            print(f"[{_now()}] round {k}: {len(got['windows'])} windows, score {got['score']:.3f}")
        with np.load(obs_path) as z:
            windows, rollout_score = z["windows"], float(z["score"])
            collect_minutes = float(z["minutes"])
        bank = self._bank(k, windows)
        banks.append(bank)
        student = copy.deepcopy(model).requires_grad_(True).train()
        torch.manual_seed(100 + k)
        d = self.distiller(student, seed=100 + k)
        gap = {"demo": endpoint_error(d, demo), "onpolicy": endpoint_error(d, bank)}
        print(f"[{_now()}] round {k}: endpoint error {gap}", flush=True)
        mix = concat_banks([demo, *banks], [1] + [cfg.repeat] * len(banks))
        opt = torch.optim.AdamW(
            student.parameters(), lr=cfg.lr, betas=(0.9, 0.95), weight_decay=1e-3
        )
        t1 = time.time()
        losses = fit(
            student,
            d.loss,
            BankBatches(mix, Budget().batch_size, seed=200 + k),
            opt,
            cfg.steps,
            state={"distiller": d},
            checkpoint=rdir / "ckpt",
            checkpoint_every=max(1, cfg.steps // 3),
            resume=True,
            label=f"{self.base_dir.name} round {k}",
            progress=False,
        )
        train_minutes = (time.time() - t1) / 60 * runner.threads
        student.eval()
        pp.save_pruned(student, result, rdir / "model")
        score = runner.score(self.sampler(student))
        row = {
            "round": k,
            "windows": int(len(windows)),
            "rollout_score": rollout_score,
            "endpoint_error_before": gap,
            "final_loss": float(np.mean(losses[-50:])),
            "curve_score": score,
            "cpu_minutes": {
                "rollouts": collect_minutes,
                "bank": bank_cpu_minutes(rdir / "bank"),
                "train": train_minutes,
            },
            "finished": _now(),
        }
        write_json(done, row)
        print(f"[{_now()}] round {k}: {row}", flush=True)
        return row

    def _bank(self, k: int, windows: np.ndarray | None) -> dict[str, Any]:
        rdir = self.work / f"round-{k}"
        if windows is None:
            with np.load(rdir / "windows.npz") as z:
                windows = z["windows"]
        cond = torch.from_numpy(self.runner.normalizer.normalize("obs", windows))
        cfg = self.runner.mcfg
        w = ConditionWindows({"cond": cond}, (cfg.horizon, cfg.action_dim))
        probe = self.distiller(copy.deepcopy(self.runner.teacher), seed=1000 + k)
        return build_bank(probe, w, rdir / "bank", BANK_PASSES)

    def run(self, command: str) -> Path:
        """Every round, then the student folder (``model/`` + ``student.json``)."""
        if (self.out_dir / "student.json").is_file():
            return self.out_dir
        probe = self.distiller(copy.deepcopy(self.runner.teacher), seed=0)
        demo = self.runner.bank(probe, BANK_PASSES)
        banks: list[dict[str, Any]] = []
        rows = [self.round(k, demo, banks) for k in range(self.config.rounds)]
        last = self.work / f"round-{self.config.rounds - 1}"
        model, result = load_student_model(last, self.runner.mcfg)
        pp.save_pruned(model, result, self.out_dir / "model")
        cpu = dict(self.info["cpu_minutes"])
        cpu["onpolicy"] = sum(sum(v or 0.0 for v in r["cpu_minutes"].values()) for r in rows)
        info = {
            **self.info,
            "recipe": f"{self.info['recipe']}-dagger",
            "variant": "dagger",
            "base_student": str(self.base_dir),
            "onpolicy": {**asdict(self.config), "rounds_detail": rows},
            "steps": int(self.info["steps"]) + self.config.rounds * self.config.steps,
            "cpu_minutes": cpu,
            "curve": [
                *self.info.get("curve", []),
                *[_curve_point(self.info, r, self.config) for r in rows],
            ],
            "command": command,
            "finished": _now(),
        }
        write_json(self.out_dir / "student.json", info)
        return self.out_dir


def _curve_point(info: dict[str, Any], row: dict[str, Any], cfg: OnPolicyConfig) -> dict:
    """A round's curve-state score as a point after the base student's steps."""
    nfe = int(info["nfes"][0])
    step = int(info["steps"]) + (row["round"] + 1) * cfg.steps
    return {"step": step, "round": row["round"], f"nfe{nfe}": row["curve_score"]}


def _savez(path: str, got: dict[str, Any]) -> None:
    with open(path, "wb") as f:  # a file object: np.savez would append ".npz" to the name
        np.savez(f, windows=got["windows"], score=got["score"], minutes=got["minutes"])


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=Path("benchmarks/pusht/runs/pilot"))
    p.add_argument("--student", type=Path, required=True, help="a trajectory student folder")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--curve-states", type=int, default=10)
    defaults = OnPolicyConfig()
    for name, value in asdict(defaults).items():
        p.add_argument(f"--{name.replace('_', '-')}", type=type(value), default=value)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    config = OnPolicyConfig(**{k: getattr(a, k) for k in asdict(defaults)})
    cmd = "python -m benchmarks.pusht.onpolicy " + " ".join(
        map(shlex.quote, sys.argv[1:] if argv is None else argv)
    )
    print(f"[{_now()}] {cmd}", flush=True)
    runner = Students(a.run, a.curve_states, a.threads)
    out = OnPolicy(runner, a.student, config).run(cmd)
    print(f"[{_now()}] {out}", flush=True)


if __name__ == "__main__":
    main()
