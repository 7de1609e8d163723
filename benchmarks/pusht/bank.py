"""The teacher's ODE trajectories on the Push-T training windows, computed once and reused.

:class:`policyprune.distill.TrajectoryDistiller` regresses a student onto the teacher's
deterministic trajectories; solving them costs ``teacher_nfe`` teacher calls per example, more
than the student's own update, so the students runner computes them once per teacher and
solver: ``passes`` passes over the training windows, each with fresh noise, in chunk files
(``<bank>/chunk-PPP-CCCC.safetensors``, written atomically; a killed build resumes at the first
missing chunk and gives the same numbers, since every chunk's noise is seeded by its index).
Students of any depth and positions on the same grid share one bank.

Example:
    >>> import torch
    >>> bank = {"cond": torch.zeros(5, 2, 3), "noise": torch.zeros(5, 4, 2),
    ...         "trajectory": torch.zeros(5, 3, 4, 2)}
    >>> batches = BankBatches(bank, 2, seed=0)
    >>> [b["trajectory"].shape[0] for b in batches]
    [2, 2]
    >>> batches.state_dict()
    {'epoch': 1}
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policyprune.distill import TrajectoryDistiller

from .policy import atomic_write, write_json

CHUNK = 1024


def bank_name(d: TrajectoryDistiller, passes: int) -> str:
    """Folder name of a bank: the teacher solver, its steps, clipping, passes.

    >>> from policyprune.distill import TrajectoryConfig
    >>> class D: user_config = TrajectoryConfig()
    >>> bank_name(D(), 2)
    'dpmpp_2m20-clipeps-x2'
    """
    c = d.user_config
    return f"{c.solver}{c.teacher_nfe}" + ("-clipeps" if c.clipped_eps else "") + f"-x{passes}"


def build_bank(d: TrajectoryDistiller, data: Any, out: Path, passes: int) -> dict[str, torch.Tensor]:
    """The bank in ``out`` (built or completed there first): ``cond`` (N, To, obs), ``noise``
    (N, T, A) and ``trajectory`` (N, grid + 1, T, A), N = ``passes x`` training windows, in
    window order per pass."""
    from safetensors.torch import load_file, save_file

    out = Path(out)
    n = len(data.train)
    chunks = [(p, c) for p in range(passes) for c in range((n + CHUNK - 1) // CHUNK)]
    meta_path = out / "bank.json"
    t0 = time.time()
    for i, (p, c) in enumerate(chunks):
        path = out / f"chunk-{p:03d}-{c:04d}.safetensors"
        if path.is_file():
            continue
        batch = data.batch(np.arange(c * CHUNK, min(n, (c + 1) * CHUNK)))
        d.draws = i  # the chunk's noise depends on its index only: resumable, same numbers
        traj = d.trajectories(batch)
        tensors = {
            "cond": batch["cond"]["cond"].contiguous(),
            "noise": traj["noise"].contiguous(),
            "trajectory": traj["trajectory"].contiguous(),
        }
        atomic_write(path, lambda tmp, t=tensors: save_file(t, tmp))
        print(f"bank {out.name}: chunk {i + 1}/{len(chunks)} ({time.time() - t0:.0f} s)", flush=True)
    if not meta_path.is_file():
        write_json(
            meta_path,
            {
                "config": d.user_config.to_dict(),
                "grid": d.grid,
                "passes": passes,
                "windows": n,
                # this process's build time (0 when only loaded) and its threads
                "build_seconds": time.time() - t0,
                "threads": torch.get_num_threads(),
            },
        )
    parts = [load_file(str(out / f"chunk-{p:03d}-{c:04d}.safetensors")) for p, c in chunks]
    bank = {k: torch.cat([part[k] for part in parts]) for k in ("cond", "noise", "trajectory")}
    saved = json.loads(meta_path.read_text())
    if saved["grid"] != d.grid or bank["trajectory"].shape[1] != len(d.grid) + 1:
        raise ValueError(
            f"bank {out}: expected the grid {d.grid}, got {saved['grid']} (another teacher_nfe)"
        )
    if not all(torch.isfinite(v).all() for v in bank.values()):
        raise ValueError(f"bank {out}: non-finite values")
    return bank


def bank_cpu_minutes(out: Path) -> float | None:
    """The bank's build cost, wall minutes x threads, from its ``bank.json`` (``None``
    without one)."""
    path = Path(out) / "bank.json"
    if not path.is_file():
        return None
    meta = json.loads(path.read_text())
    return meta["build_seconds"] / 60 * meta["threads"]


class BankBatches:
    """Re-iterable random batches of a bank (one pass = ``N // batch_size`` batches), shaped
    like the distiller's batches: ``action`` (the teacher's endpoint), ``cond``, ``noise``,
    ``trajectory``. The pass counter is the checkpointed state (as ``compress.Batches``)."""

    def __init__(self, bank: dict[str, torch.Tensor], batch_size: int, seed: int) -> None:
        self.bank, self.batch_size, self.seed, self.epoch = bank, batch_size, seed, 0

    def __iter__(self) -> Iterator[dict[str, Any]]:
        rng = np.random.default_rng([self.seed, self.epoch, 7])
        self.epoch += 1
        n = self.bank["noise"].shape[0]
        perm = torch.from_numpy(rng.permutation(n))
        for i in range(n // self.batch_size):
            idx = perm[i * self.batch_size : (i + 1) * self.batch_size]
            traj = self.bank["trajectory"][idx]
            yield {
                "action": traj[:, -1],
                "cond": {"cond": self.bank["cond"][idx]},
                "noise": self.bank["noise"][idx],
                "trajectory": traj,
            }

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch = int(state["epoch"])
