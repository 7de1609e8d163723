"""A bank of the teacher's ODE trajectories, computed once and reused over epochs.

:class:`~policyprune.distill.trajectory.TrajectoryDistiller` regresses a student onto the
teacher's deterministic trajectories; solving one costs ``teacher_nfe`` teacher calls per example,
more than the student's own update. :func:`build_bank` solves them once for ``passes`` passes
over the user's training windows (fresh noise each pass), in chunk files
``<dir>/chunk-PPP-CCCC.safetensors`` written atomically; a killed build resumes at the first
missing chunk and gives the same numbers, since each chunk's noise is seeded by its index alone.
:class:`BankBatches` iterates a bank in seeded random order with a checkpointable pass counter, so
:func:`policyprune.train.fit` resumes it bit-identically. Students of any depth and positions on
the same teacher grid share one bank.

``windows`` is anything with ``len(windows)`` and ``windows.batch(index) -> {"action": (B, ...),
"cond": {name: (B, ...)}}`` (index: an int array), e.g. a thin wrapper over
:class:`policyprune.data.SequenceSampler`.

Example:
    >>> import copy, tempfile, torch
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.distill import TrajectoryConfig, TrajectoryDistiller
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> teacher = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> d = TrajectoryDistiller(teacher, copy.deepcopy(teacher), DiscreteSchedule.make(100),
    ...     config=TrajectoryConfig(nfe=2, teacher_nfe=10))
    >>> class Windows:
    ...     def __len__(self): return 6
    ...     def batch(self, index):
    ...         n = len(index)
    ...         return {"action": torch.zeros(n, 8, 2), "cond": {"cond": torch.ones(n, 2, 4)}}
    >>> bank = build_bank(d, Windows(), tempfile.mkdtemp(), passes=2, chunk=4)
    >>> bank["trajectory"].shape, sorted(bank["cond"])
    (torch.Size([12, 11, 8, 2]), ['cond'])
    >>> [b["trajectory"].shape[0] for b in BankBatches(bank, 5, seed=0)]
    [5, 5]
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..atomic import atomic_path
from ..errors import InvalidValue, check_int
from .trajectory import TrajectoryDistiller

#: windows per chunk file
CHUNK = 1024
FORMAT = "policyprune.trajectory_bank/1"


def bank_name(d: TrajectoryDistiller, passes: int) -> str:
    """A bank folder name from what its numbers depend on besides the teacher and data.

    >>> from policyprune.distill import TrajectoryConfig
    >>> class D: user_config = TrajectoryConfig()
    >>> bank_name(D(), 2)
    'dpmpp_2m20-clipeps-x2'
    """
    c = d.user_config
    return f"{c.solver}{c.teacher_nfe}" + ("-clipeps" if c.clipped_eps else "") + f"-x{passes}"


def _write(path: Path, write: Callable[[str], Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        write(str(tmp))


def build_bank(
    d: TrajectoryDistiller,
    windows: Any,
    out: str | os.PathLike,
    passes: int = 1,
    *,
    chunk: int = CHUNK,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The bank in ``out`` (built or completed there first): ``cond`` ({name: (N, ...)}),
    ``noise`` (N, *A) and ``trajectory`` (N, grid + 1, *A), N = ``passes x len(windows)``, in
    window order per pass. ``d``'s random-stream counter is restored afterwards.

    Raises ``ValueError`` when ``out`` holds a bank of another grid, or non-finite values
    (a runnable build is in the module docstring).

    >>> build_bank(None, [], "bank", passes=0)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: passes: expected an int >= 1, got 0
    """
    from safetensors.torch import load_file, save_file

    check_int("passes", passes, low=1)
    check_int("chunk", chunk, low=1)
    out = Path(out)
    n = len(windows)
    if n < 1:
        raise InvalidValue("windows", "at least one training window", "0")
    chunks = [(p, c) for p in range(passes) for c in range((n + chunk - 1) // chunk)]
    from ..checkpoint import state_digest

    meta_path = out / "bank.json"
    teacher_sha = state_digest(d.teacher)
    if meta_path.is_file():
        saved = json.loads(meta_path.read_text())
        if saved.get("teacher_sha256", teacher_sha) != teacher_sha:  # absent: an older bank
            raise InvalidValue(
                f"bank {out}",
                "trajectories of this teacher (another teacher builds another bank)",
                f"a bank of other weights (sha256 {str(saved['teacher_sha256'])[:12]})",
            )
        if saved.get("grid") != d.grid:
            raise InvalidValue(
                f"bank {out}",
                f"the grid {d.grid} (another teacher_nfe or solver builds another bank)",
                repr(saved.get("grid")),
            )
    draws, t0 = d.draws, time.time()
    try:
        for i, (p, c) in enumerate(chunks):
            path = out / f"chunk-{p:03d}-{c:04d}.safetensors"
            if path.is_file():
                continue
            batch = windows.batch(np.arange(c * chunk, min(n, (c + 1) * chunk)))
            d.draws = i  # the chunk's noise depends on its index only: resumable, same numbers
            traj = d.trajectories(batch)
            tensors = {f"cond.{k}": v.contiguous() for k, v in batch["cond"].items()}
            tensors["noise"] = traj["noise"].contiguous()
            tensors["trajectory"] = traj["trajectory"].contiguous()
            _write(path, lambda tmp, t=tensors: save_file(t, tmp))
            if log is not None:
                log(f"bank {out.name}: chunk {i + 1}/{len(chunks)} ({time.time() - t0:.0f} s)")
    finally:
        d.draws = draws
    if not meta_path.is_file():
        meta = {
            "format": FORMAT,
            "config": d.user_config.to_dict(),
            "grid": d.grid,
            "teacher_sha256": teacher_sha,
            "passes": passes,
            "windows": n,
            "chunk": chunk,
            # the build time of the process that finished it, and its threads
            "build_seconds": time.time() - t0,
            "threads": torch.get_num_threads(),
        }
        _write(meta_path, lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2)))
    parts = [load_file(str(out / f"chunk-{p:03d}-{c:04d}.safetensors")) for p, c in chunks]
    names = sorted(k[5:] for k in parts[0] if k.startswith("cond."))
    bank: dict[str, Any] = {
        "cond": {k: torch.cat([part[f"cond.{k}"] for part in parts]) for k in names},
        "noise": torch.cat([part["noise"] for part in parts]),
        "trajectory": torch.cat([part["trajectory"] for part in parts]),
    }
    if bank["trajectory"].shape[1] != len(d.grid) + 1:
        raise InvalidValue(
            f"bank {out}", f"{len(d.grid) + 1} states per trajectory", bank["trajectory"].shape[1]
        )
    tensors = [bank["noise"], bank["trajectory"], *bank["cond"].values()]
    if not all(bool(torch.isfinite(v).all()) for v in tensors if v.is_floating_point()):
        raise InvalidValue(f"bank {out}", "finite values", "NaN or inf")
    return bank


def bank_cpu_minutes(out: str | os.PathLike) -> float | None:
    """The bank's build cost, wall minutes x threads, from its ``bank.json`` (``None`` without
    one)."""
    path = Path(out) / "bank.json"
    if not path.is_file():
        return None
    meta = json.loads(path.read_text())
    return meta["build_seconds"] / 60 * meta["threads"]


class ConditionWindows:
    """Windows with conditions and no demonstrated actions, for :func:`build_bank`: the teacher's
    trajectories need only the condition and the action's shape. Use it to label states a
    student visits itself (on-policy / DAgger data), which have no demonstration.

    >>> w = ConditionWindows({"cond": torch.ones(3, 2, 4)}, action_shape=(8, 2))
    >>> len(w), w.batch(np.array([0, 2]))["action"].shape
    (3, torch.Size([2, 8, 2]))
    """

    def __init__(self, cond: dict[str, Tensor], action_shape: tuple[int, ...]) -> None:
        if not isinstance(cond, dict) or not cond:
            raise InvalidValue("cond", "a non-empty dict of tensors", type(cond).__name__)
        sizes = {k: v.shape[0] for k, v in cond.items() if isinstance(v, Tensor)}
        if len(sizes) != len(cond) or len(set(sizes.values())) != 1:
            raise InvalidValue("cond", "tensors with one leading size", repr(sizes))
        for k, v in cond.items():
            if v.is_floating_point() and not bool(torch.isfinite(v).all()):
                raise InvalidValue(f"cond[{k!r}]", "finite values", "NaN or inf")
        self.cond, self.action_shape = cond, tuple(int(a) for a in action_shape)
        self.n = next(iter(sizes.values()))

    def __len__(self) -> int:
        return self.n

    def batch(self, index: np.ndarray) -> dict[str, Any]:
        idx = torch.as_tensor(np.asarray(index), dtype=torch.long)
        first = next(iter(self.cond.values()))
        action = torch.zeros((len(idx), *self.action_shape), dtype=torch.float32)
        if first.is_floating_point():
            action = action.to(first.dtype)
        return {"action": action, "cond": {k: v[idx] for k, v in self.cond.items()}}


def concat_banks(banks: list[dict[str, Any]], repeats: list[int] | None = None) -> dict[str, Any]:
    """One bank of several (same condition names and shapes), bank ``i`` repeated
    ``repeats[i]`` times: its weight in :class:`BankBatches`' passes.

    >>> a = {"cond": {"c": torch.zeros(2, 1)}, "noise": torch.zeros(2, 3),
    ...      "trajectory": torch.zeros(2, 4, 3)}
    >>> concat_banks([a, a], repeats=[1, 3])["noise"].shape
    torch.Size([8, 3])
    """
    if not banks:
        raise InvalidValue("banks", "at least one bank", "[]")
    repeats = [1] * len(banks) if repeats is None else list(repeats)
    if len(repeats) != len(banks):
        raise InvalidValue("repeats", f"{len(banks)} ints (one per bank)", repr(repeats))
    for i, r in enumerate(repeats):
        check_int(f"repeats[{i}]", r, low=1)
    names = sorted(banks[0]["cond"])
    for i, b in enumerate(banks):
        if sorted(b["cond"]) != names:
            raise InvalidValue(f"banks[{i}]", f"the conditions {names}", repr(sorted(b["cond"])))
        if b["trajectory"].shape[1:] != banks[0]["trajectory"].shape[1:]:
            raise InvalidValue(
                f"banks[{i}]",
                f"trajectories shaped (N, {tuple(banks[0]['trajectory'].shape[1:])})",
                tuple(b["trajectory"].shape),
            )

    def cat(get: Callable[[dict[str, Any]], Tensor]) -> Tensor:
        return torch.cat([get(b) for b, r in zip(banks, repeats) for _ in range(r)])

    return {
        "cond": {k: cat(lambda b, k=k: b["cond"][k]) for k in names},
        "noise": cat(lambda b: b["noise"]),
        "trajectory": cat(lambda b: b["trajectory"]),
    }


class BankBatches:
    """Re-iterable random batches of a bank (one pass = ``N // batch_size`` batches), shaped like
    the distiller's batches: ``action`` (the teacher's endpoint), ``cond``, ``noise`` and
    ``trajectory``. Pass ``k`` uses the permutation ``default_rng([seed, k, 7])``; the pass
    counter is the checkpointed state (``state_dict``).

    >>> bank = {"cond": {"c": torch.zeros(5, 1)}, "noise": torch.zeros(5, 2),
    ...         "trajectory": torch.zeros(5, 3, 2)}
    >>> b = BankBatches(bank, 2, seed=0); [x["noise"].shape[0] for x in b], b.state_dict()
    ([2, 2], {'epoch': 1})
    """

    def __init__(self, bank: dict[str, Any], batch_size: int, seed: int) -> None:
        check_int("batch_size", batch_size, low=1)
        self.bank, self.batch_size, self.seed, self.epoch = bank, batch_size, seed, 0

    def __iter__(self) -> Iterator[dict[str, Any]]:
        rng = np.random.default_rng([self.seed, self.epoch, 7])
        self.epoch += 1
        n = self.bank["noise"].shape[0]
        perm = torch.from_numpy(rng.permutation(n))
        for i in range(n // self.batch_size):
            idx = perm[i * self.batch_size : (i + 1) * self.batch_size]
            traj: Tensor = self.bank["trajectory"][idx]
            yield {
                "action": traj[:, -1],
                "cond": {k: v[idx] for k, v in self.bank["cond"].items()},
                "noise": self.bank["noise"][idx],
                "trajectory": traj,
            }

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.epoch = int(state["epoch"])


__all__ = [
    "BankBatches",
    "ConditionWindows",
    "bank_cpu_minutes",
    "bank_name",
    "build_bank",
    "concat_banks",
]
