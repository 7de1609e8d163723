"""Teacher training throughput on this CPU, setting by setting (why the recipe is what it is).

Times one teacher training step (batch draw, forward, backward, AdamW) under each setting,
round-robin (:func:`policyprune.bench.latency.time_interleaved`), so a slowdown of the machine
falls on every setting alike, and reports samples per second relative to the first setting,
the previous recipe (attention dropout 0.01, one thread, batch 64).

Example:
    python -m benchmarks.pusht.throughput   # -> benchmarks/pusht/results/teacher_throughput.*
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .measure import machine_info
from .policy import ModelConfig, atomic_write, write_json
from .train_teacher import DEFAULT_DATA, TrainConfig, diffusion_loss, make_data

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Setting:
    """One way to run a teacher training step."""

    name: str
    p_drop_attn: float
    threads: int
    batch_size: int


SETTINGS = (
    Setting("previous recipe: dropout 0.01, 1 thread, batch 64", 0.01, 1, 64),
    Setting("dropout 0, 1 thread, batch 64", 0.0, 1, 64),
    Setting("dropout 0, 2 threads, batch 64", 0.0, 2, 64),
    Setting("recipe: dropout 0, 2 threads, batch 128", 0.0, 2, 128),
)


def training_step(setting: Setting, model_cfg: ModelConfig, data: Any) -> Callable[[], None]:
    """A closure running one training step of a fresh teacher under ``setting``."""
    cfg = dataclasses.replace(model_cfg, p_drop_attn=setting.p_drop_attn)
    torch.manual_seed(0)
    model = cfg.build().train()
    opt = model.configure_optimizers(TrainConfig.lr, TrainConfig.weight_decay, TrainConfig.betas)
    schedule, rng = cfg.schedule(), np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)

    def step() -> None:
        torch.set_num_threads(setting.threads)
        batch = data.batch(rng.integers(0, len(data.train), setting.batch_size))
        loss = diffusion_loss(model, schedule, batch, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def measure(settings: tuple[Setting, ...], rounds: int, per_round: int) -> list[dict[str, Any]]:
    """Median ms per step and samples/s of every setting, timed round-robin."""
    from policyprune.bench.latency import time_interleaved, torch_threads

    model_cfg = ModelConfig()
    data = make_data(DEFAULT_DATA, model_cfg, TrainConfig())
    calls = {s.name: training_step(s, model_cfg, data) for s in settings}
    with torch_threads(None):  # each call sets its own; the caller's comes back after
        times = time_interleaved(calls, rounds=rounds, per_round=per_round, warmup=3)
    rows = []
    for s in settings:
        ms = float(np.median(times[s.name])) * 1e3
        rows.append(
            {**dataclasses.asdict(s), "ms_per_step": ms, "samples_per_s": s.batch_size / ms * 1e3}
        )
    for r in rows:
        r["vs_first"] = r["samples_per_s"] / rows[0]["samples_per_s"]
    return rows


def to_markdown(rows: list[dict[str, Any]], header: dict[str, Any]) -> str:
    """The header as bullets, then one table line per setting."""
    lines = ["# Push-T teacher: training throughput per setting", ""]
    lines += [f"- **{k}**: {v}" for k, v in header.items()]
    lines += [
        "",
        "| Setting | ms / step | samples / s | vs. previous recipe |",
        "|---|---|---|---|",
    ]
    lines += [
        f"| {r['name']} | {r['ms_per_step']:.1f} | {r['samples_per_s']:.0f} | {r['vs_first']:.2f}x |"
        for r in rows
    ]
    lines += [
        "",
        "One step: batch draw, forward, backward, AdamW, of the 8 x 64 teacher. Median over "
        "round-robin rounds, so the ratios hold even when the machine is shared.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Push-T teacher training throughput per setting")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--per-round", type=int, default=5)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    rows = measure(SETTINGS, a.rounds, a.per_round)
    args = sys.argv[1:] if argv is None else argv
    header = {
        "command": " ".join(["python -m benchmarks.pusht.throughput", *map(shlex.quote, args)]),
        "measured at": started,
        "machine": machine_info(),
        "rounds x steps per round": f"{a.rounds} x {a.per_round}",
    }
    text = to_markdown(rows, header)
    write_json(a.out / "teacher_throughput.json", {"header": header, "rows": rows})
    atomic_write(a.out / "teacher_throughput.md", lambda p: Path(p).write_text(text))
    print(text)


if __name__ == "__main__":
    main()
