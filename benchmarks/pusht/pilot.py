"""Issue #15's pilot: which distillation recipe keeps the Push-T policy (D4/4-8 only).

One learned-gate D4/4-8 student is pruned and fine-tuned once (the sweep's stage 1, same budget);
every candidate recipe then distils a copy of it from the committed teacher for a fixed number of
steps, and a learning curve is recorded on the way: every ``--curve-every`` steps the student is
rolled out closed loop on ``--curve-states`` *training-side* states (the first state of training
episodes, never the test or held-out states), one seed, at its evaluation NFEs. The curve's
evaluations are not counted in ``cpu_minutes`` (wall minutes of training x threads).

Each candidate is checkpointed (``policyprune.checkpoint``) every curve point, and the curve file
is rewritten after every point, so a killed run resumes where it stopped (rerun the command).

Usage:
    nohup python -m benchmarks.pusht.pilot --candidates cd-today cd-ode \\
        > benchmarks/pusht/runs/pilot/pilot.log 2>&1 &     # one process per candidate is fine
    python -m benchmarks.pusht.pilot --report            # results/pilot/pilot.{md,json,png}

Example:
    >>> sorted(CANDIDATES)
    ['cd-ode', 'cd-ode-online', 'cd-today', 'dmd-2']
"""

from __future__ import annotations

import argparse
import copy
import json
import shlex
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from policyprune.data import episode_split
from policyprune.distill import (
    ConsistencyDistiller,
    DistillConfig,
    DistributionMatchingConfig,
    DistributionMatchingDistiller,
)
from policyprune.train import fit

from .compress import Batches, Budget, consistency_sampler, load_stage, prune_stage, save_stage
from .env_runner import evaluate
from .obs import load_lowdim
from .policy import ChunkPolicy, load_checkpoint, write_json
from .train_teacher import DEFAULT_DATA, TrainConfig, make_data

HERE = Path(__file__).resolve().parent
TEACHER = HERE / "results" / "teacher"
RUN = HERE / "runs" / "pilot"
RESULTS = HERE / "results" / "pilot"
SCHEME = "4:8"


@dataclass(frozen=True)
class Candidate:
    """One recipe: ``kind`` ``cd`` (consistency) or ``dmd``; its config fields; optimiser."""

    kind: str
    config: dict[str, Any] = field(default_factory=dict)
    lr: float = 1e-3
    nfes: tuple[int, ...] = (4, 1)
    warmup_steps: int = 500  # x0 warm-up (consistency only; counted in the steps)


CANDIDATES: dict[str, Candidate] = {
    # the recorded Table 2's recipe: DDIM target over the skip-10 grid, network epsilon
    "cd-today": Candidate("cd"),
    # the toy's best (docs/method.md): DPM-Solver++(2M) over 5 substeps, epsilon from the
    # clipped x0 (the teacher audit's best deterministic sampler)
    "cd-ode": Candidate("cd", {"solver": "dpmpp_2m", "teacher_substeps": 5, "clipped_eps": True}),
    # the same with the online target (EMA decay 0, improved consistency training)
    "cd-ode-online": Candidate(
        "cd",
        {
            "solver": "dpmpp_2m",
            "teacher_substeps": 5,
            "clipped_eps": True,
            "ema_start": 0.0,
            "ema_end": 0.0,
        },
    ),
    # distribution matching, 2-step generator (OneDP's recipe: Adam betas (0, 0.999), small
    # generator lr), with the teacher-ODE anchor that kept the toy's modes
    "dmd-2": Candidate(
        "dmd", {"nfe": 2, "anchor_weight": 0.5, "anchor": "teacher"}, lr=3e-5, nfes=(2,)
    ),
}


def train_side_states(n: int, data_path: Path = DEFAULT_DATA) -> np.ndarray:
    """The first env state (the ``reset_to_state`` 5-vector) of the first ``n`` training
    episodes of the teacher's split: states the recipe choice may look at.

    >>> train_side_states(2).shape
    (2, 5)
    """
    buf = load_lowdim(data_path)
    cfg = TrainConfig()
    train_eps, _ = episode_split(buf.n_episodes, cfg.val_ratio, cfg.seed, cfg.max_train_episodes)
    starts = np.concatenate([[0], buf.episode_ends[:-1]])
    return np.asarray(buf.data["state"][starts[np.sort(train_eps)[:n]]], dtype=np.float64)


class Pilot:
    """Shared stage 1, then one candidate at a time (see the module docstring)."""

    def __init__(self, run: Path, budget: Budget, curve_states: int, threads: int) -> None:
        self.run, self.budget, self.threads = Path(run), budget, threads
        self.teacher, self.normalizer, self.mcfg, self.tmeta = load_checkpoint(TEACHER)
        self.teacher.requires_grad_(False).eval()
        self.data = make_data(DEFAULT_DATA, self.mcfg, TrainConfig(), self.normalizer)
        self.states = train_side_states(curve_states)

    def stage1(self) -> nn.Module:
        """The D4/4-8 learned-gate model, pruned and fine-tuned (cached in ``<run>/prune``)."""
        pdir = self.run / "prune" / "4-8-learned"
        loaded = load_stage(pdir, self.mcfg)
        if loaded is None:
            model, result, meta = prune_stage(
                self.teacher, SCHEME, "learned", self.data, self.mcfg, self.budget
            )
            meta["cpu_minutes"] = meta["minutes"] * self.threads
            save_stage(pdir, model, result, meta)
            loaded = load_stage(pdir, self.mcfg)
        return loaded[0]  # type: ignore[index]

    def score(self, sampler: nn.Module) -> dict[str, Any]:
        """Closed-loop mean score on the training-side states, seed 0."""
        mcfg = self.mcfg
        rng = torch.get_rng_state()  # the curve must not shift the training's random stream
        try:
            ev = evaluate(
                lambda s: ChunkPolicy(
                    sampler, self.normalizer, mcfg.n_obs_steps, mcfg.n_action_steps, s
                ),
                self.states,
                (0,),
                progress=False,
                n_obs_steps=mcfg.n_obs_steps,
                n_action_steps=mcfg.n_action_steps,
            )
        finally:
            torch.set_rng_state(rng)
        return {"score": ev["mean_score"], "success": ev["success_rate"]}

    def run_candidate(self, name: str, steps: int, curve_every: int) -> dict[str, Any]:
        """Distil (or resume) candidate ``name`` for ``steps``; returns its curve file content."""
        cand = CANDIDATES[name]
        out_dir = self.run / "candidates" / name
        curve_path = out_dir / "curve.json"
        curve: dict[str, Any] = (
            json.loads(curve_path.read_text())
            if curve_path.is_file()
            else {
                "candidate": name,
                "kind": cand.kind,
                "config": cand.config,
                "lr": cand.lr,
                "steps": steps,
                "threads": self.threads,
                "points": [],
                "train_seconds": 0.0,
            }
        )
        student = copy.deepcopy(self.stage1()).requires_grad_(True).train()
        torch.manual_seed(self.budget.seed + 2)
        if cand.kind == "cd":
            dcfg = DistillConfig(
                total_steps=steps,
                warmup_steps=cand.warmup_steps,
                seed=self.budget.seed,
                **cand.config,
            )
            d: Any = ConsistencyDistiller(self.teacher, student, self.mcfg.schedule(), config=dcfg)
            opt = torch.optim.AdamW(
                student.parameters(), lr=cand.lr, betas=(0.9, 0.95), weight_decay=1e-3
            )
            after = [lambda _: d.update_target()]
            state = {"distiller": d}

            def samplers() -> dict[int, nn.Module]:
                meta = {"distill": d.config.to_dict()}
                return {
                    k: consistency_sampler(d.target.eval(), self.mcfg, k, meta) for k in cand.nfes
                }
        else:
            d = DistributionMatchingDistiller(
                self.teacher,
                student,
                self.mcfg.schedule(),
                config=DistributionMatchingConfig(seed=self.budget.seed, **cand.config),
            )
            opt = torch.optim.Adam(d.param_groups(cand.lr, 1e-3), betas=(0.0, 0.999))
            after = []
            state = {"distiller": d}

            def samplers() -> dict[int, nn.Module]:
                return {cand.nfes[0]: d.sampler()}

        last = {"t": time.perf_counter()}

        def point(done: int, loss: float) -> None:
            if done % curve_every and done != steps:
                return
            curve["train_seconds"] += time.perf_counter() - last["t"]
            if not any(p["step"] == done for p in curve["points"]):
                was = [m.training for m in (student,)]
                row = {
                    "step": done,
                    "loss": float(loss),
                    "cpu_minutes": curve["train_seconds"] / 60 * self.threads,
                }
                for k, s in samplers().items():
                    row[f"nfe{k}"] = self.score(s)
                student.train(was[0])
                curve["points"].append(row)
                write_json(curve_path, curve)
                print(f"[{_now()}] {name} step {done}: {row}", flush=True)
            last["t"] = time.perf_counter()

        out_dir.mkdir(parents=True, exist_ok=True)
        fit(
            student,
            d.loss,
            Batches(self.data, self.budget.batch_size, self.budget.seed + 2),
            opt,
            steps,
            after_step=after,
            callbacks=[point],
            state=state,
            checkpoint=out_dir / "ckpt",
            checkpoint_every=curve_every,
            resume=True,
            label=name,
            progress=False,
        )
        # the last point may exist already (a finished run rerun): make sure it is written
        if not any(p["step"] == steps for p in curve["points"]):
            point(steps, float("nan"))
        return curve


def report(run: Path, out: Path) -> None:
    """Every candidate's curve -> ``pilot.json``, ``pilot.md`` and ``pilot.png``."""
    curves = [json.loads(p.read_text()) for p in sorted(run.glob("candidates/*/curve.json"))]
    stage = json.loads((run / "prune" / "4-8-learned" / "stage.json").read_text())
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "pilot.json", {"stage1": stage, "curves": curves})
    lines = [
        "# Push-T pilot: distillation recipes on D4/4-8 (issue #15)",
        "",
        f"Stage 1 (learned gates + fine-tune): {stage['minutes']:.1f} min; curve states: "
        "first states of training episodes, seed 0 (never the test / held-out states).",
        "",
        "| candidate | steps | cpu-min | " + "score by NFE (last point) | best point |",
        "|---|---:|---:|---|---|",
    ]
    for c in curves:
        last = c["points"][-1]
        nfes = [k for k in last if k.startswith("nfe")]
        best = max(c["points"], key=lambda p: max(p[k]["score"] for k in nfes))
        lines.append(
            f"| {c['candidate']} | {last['step']} | {last['cpu_minutes']:.0f} | "
            + ", ".join(f"{k}: {last[k]['score']:.3f}" for k in nfes)
            + f" | step {best['step']}: "
            + ", ".join(f"{k} {best[k]['score']:.3f}" for k in nfes)
            + " |"
        )
    (out / "pilot.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    for c in curves:
        for k in [k for k in c["points"][0] if k.startswith("nfe")]:
            ax.plot(
                [p["cpu_minutes"] for p in c["points"]],
                [p[k]["score"] for p in c["points"]],
                marker="o",
                label=f"{c['candidate']} {k.upper()}",
            )
    ax.set_xlabel("distillation core-minutes")
    ax.set_ylabel("closed-loop score (training-side states)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "pilot.png", dpi=120)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=RUN)
    p.add_argument("--candidates", nargs="+", choices=sorted(CANDIDATES), default=[])
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--curve-every", type=int, default=250)
    p.add_argument("--curve-states", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--report", action="store_true")
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.candidates:
        pilot = Pilot(a.run, Budget(), a.curve_states, a.threads)
        cmd = "python -m benchmarks.pusht.pilot " + " ".join(map(shlex.quote, sys.argv[1:]))
        print(f"[{_now()}] {cmd}", flush=True)
        for name in a.candidates:
            pilot.run_candidate(name, a.steps, a.curve_every)
    if a.report:
        report(a.run, a.out)


if __name__ == "__main__":
    main()
