"""Train Push-T students: one pruned stage 1, a distillation recipe, a learning curve (issue #15).

A student is a scheme (``4:8`` = D4), a block selection (``learned`` gates, ``svd``, ``first``),
a distillation recipe (:data:`RECIPES`) and a training seed. Stage 1 (the sweep's: gates trained
with the weights, :func:`policyprune.finalize`, fine-tune; or a fixed selection + the same number
of fine-tune steps) is shared by every recipe of a scheme / selection / seed. The recipe then
distils a copy of it from the committed teacher for ``--steps`` optimizer steps, and every
``--curve-every`` steps the student is rolled out closed loop on ``--curve-states``
*training-side* states (the first state of training episodes: never the test or held-out
states, which only ``table2`` reads), seed 0, at each of its NFEs. The curve's evaluations are not
counted in ``cpu_minutes`` (wall minutes of training x threads).

Everything is checkpointed (``policyprune.checkpoint``) at every curve point and the curve file is
rewritten after each point, so a killed run resumes bit-identically (rerun the command). A
finished student is ``<run>/students/<tag>-<selection>-<recipe>[@seedK]/`` with ``model/`` (a
``save_pruned`` directory) and ``student.json`` (recipe, resolved config, NFEs, cost, curve),
which :mod:`benchmarks.pusht.table2` scores.

Usage:
    # the pilot (D4 only, every recipe recipe), one process per recipe is fine:
    nohup python -m benchmarks.pusht.students --run benchmarks/pusht/runs/pilot \
        --recipes cd-today cd-ode > benchmarks/pusht/runs/pilot/a.log 2>&1 &
    python -m benchmarks.pusht.students --run benchmarks/pusht/runs/pilot --report \
        --out benchmarks/pusht/results/pilot          # pilot.{md,json,png}

Example:
    >>> sorted(RECIPES)
    ['cd-ode', 'cd-ode-online', 'cd-today', 'dmd-1', 'dmd-2', 'traj-1', 'traj-1-ema', 'traj-2', \
'traj-2-ema', 'traj-4', 'traj-4-ema']
    >>> student_name("2:8", "learned", "cd-ode", 1)
    '2-8-learned-cd-ode@seed1'
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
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

import policyprune as pp
from policyprune.data import episode_split
from policyprune.distill import (
    ConsistencyDistiller,
    DistillConfig,
    DistributionMatchingConfig,
    DistributionMatchingDistiller,
    TrajectoryConfig,
    TrajectoryDistiller,
)
from policyprune.distill.bank import BankBatches, bank_cpu_minutes, bank_name, build_bank
from policyprune.train import fit

from .compress import (
    Batches,
    Budget,
    load_stage,
    prune_stage,
    save_stage,
    teacher_sampler,
    train_denoiser,
)
from .env_runner import evaluate
from .obs import load_lowdim
from .policy import ChunkPolicy, ema_update, load_checkpoint, write_json
from .train_teacher import DEFAULT_DATA, TrainConfig, make_data

HERE = Path(__file__).resolve().parent
TEACHER = HERE / "results" / "teacher"
RUN = HERE / "runs" / "pilot"
RESULTS = HERE / "results" / "pilot"
#: passes over the training windows in the trajectory bank (fresh noise each)
BANK_PASSES = 2


@dataclass(frozen=True)
class Recipe:
    """One recipe: ``kind`` ``cd`` (consistency) or ``dmd``; its config fields; optimiser."""

    kind: str
    config: dict[str, Any] = field(default_factory=dict)
    lr: float = 1e-3
    nfes: tuple[int, ...] = (4, 1)
    warmup_steps: int = 500  # x0 warm-up (consistency only; counted in the steps)
    #: trajectory recipes: an EMA of the student's weights (the saved and scored model) and a
    #: cosine learning-rate decay to 0 over the steps
    ema: float | None = None
    cosine: bool = False


RECIPES: dict[str, Recipe] = {
    # the recorded Table 2's recipe: DDIM target over the skip-10 grid, network epsilon
    "cd-today": Recipe("cd"),
    # the toy's best (docs/method.md): DPM-Solver++(2M) over 5 substeps, epsilon from the
    # clipped x0 (the teacher audit's best deterministic sampler)
    "cd-ode": Recipe("cd", {"solver": "dpmpp_2m", "teacher_substeps": 5, "clipped_eps": True}),
    # the same with the online target (EMA decay 0, improved consistency training)
    "cd-ode-online": Recipe(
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
    "dmd-2": Recipe(
        "dmd", {"nfe": 2, "anchor_weight": 0.5, "anchor": "teacher"}, lr=3e-5, nfes=(2,)
    ),
    # trajectory distillation: the student's own 4 / 2 / 1-step DDIM regressed onto the
    # teacher's DPM-Solver++(2M)-20 ODE with epsilon from the clipped x0 (the audit's 99.9 %
    # sampler), the student unrolled from the noise, endpoint loss, true clamp gradient, over a
    # bank of 2 passes of trajectories. First position 95, not 100: at 100 the cosine
    # schedule's sqrt(abar) is 5e-4, so the x0 estimate there is clamp noise; a 400-step probe
    # on 4096 windows (D4) took the endpoint error 0.00268 -> 0.00177 from 95 and
    # 0.00422 -> 0.00280 from 100; lr 1e-3 (and straight-through clipping) diverged.
    "traj-4": Recipe("traj", {"nfe": 4, "positions": [95, 70, 45, 20]}, lr=3e-4, nfes=(4,)),
    "traj-2": Recipe("traj", {"nfe": 2, "positions": [95, 45]}, lr=3e-4, nfes=(2,)),
    "traj-1": Recipe("traj", {"nfe": 1, "positions": [95]}, lr=3e-4, nfes=(1,)),
    # the same with an EMA of the weights (0.999) and a cosine lr decay: the constant-lr
    # student's curve swung 0.515 -> 0.343 between two points (D4, 10 curve states)
    "traj-4-ema": Recipe(
        "traj",
        {"nfe": 4, "positions": [95, 70, 45, 20]},
        lr=3e-4,
        nfes=(4,),
        ema=0.999,
        cosine=True,
    ),
    "traj-2-ema": Recipe(
        "traj", {"nfe": 2, "positions": [95, 45]}, lr=3e-4, nfes=(2,), ema=0.999, cosine=True
    ),
    "traj-1-ema": Recipe(
        "traj", {"nfe": 1, "positions": [95]}, lr=3e-4, nfes=(1,), ema=0.999, cosine=True
    ),
    # the same, one step
    "dmd-1": Recipe(
        "dmd", {"nfe": 1, "anchor_weight": 0.5, "anchor": "teacher"}, lr=3e-5, nfes=(1,)
    ),
}


#: re-noise positions tried per NFE by ``--choose-sampling`` (the first: the default spread)
SAMPLING_CANDIDATES: dict[int, list[list[int]]] = {
    4: [
        [100, 80, 50, 30],
        [100, 70, 40, 10],
        [100, 60, 30, 10],
        [100, 50, 20, 5],
        [100, 40, 15, 3],
        [100, 30, 10, 2],
    ],
    2: [[100, 50], [100, 30], [100, 20], [100, 10]],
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


def stage_key(scheme: str, selection: str, seed: int = 0) -> str:
    """The folder name of a stage 1 under ``<run>/prune`` (``@seedK`` only for seeds other
    than 0).

    >>> stage_key("4:8", "learned", 1)
    '4-8-learned@seed1'
    """
    return f"{scheme.replace(':', '-')}-{selection}" + ("" if seed == 0 else f"@seed{seed}")


def student_name(scheme: str, selection: str, recipe: str, seed: int = 0) -> str:
    """The folder name of a student (``@seedK`` only for training seeds other than 0)."""
    name = f"{scheme.replace(':', '-')}-{selection}-{recipe}"
    return name if seed == 0 else f"{name}@seed{seed}"


def build_samplers(
    model: nn.Module, mcfg: Any, kind: str, config: dict[str, Any], nfes: tuple[int, ...]
) -> dict[int, nn.Module]:
    """The student's samplers by NFE (``table2.student_sampler``: consistency multistep, or the
    distribution-matching generator at its own NFE)."""
    from .table2 import student_sampler

    info = {"kind": kind, "config": config}
    if kind != "cd":
        nfes = (len(config["positions"] or ()) or config["nfe"],)
    return {k: student_sampler(model, mcfg, info, k) for k in nfes}


class Students:
    """Trains (or resumes) students in ``run`` (see the module docstring)."""

    def __init__(self, run: Path, curve_states: int, threads: int, teacher: Path = TEACHER):
        self.run, self.threads, self.teacher_dir = Path(run), threads, Path(teacher)
        self.teacher, self.normalizer, self.mcfg, self.tmeta = load_checkpoint(self.teacher_dir)
        self.teacher.requires_grad_(False).eval()
        self.data = make_data(DEFAULT_DATA, self.mcfg, TrainConfig(), self.normalizer)
        self.states = train_side_states(curve_states)

    def stage1(
        self, scheme: str, selection: str, seed: int
    ) -> tuple[nn.Module, pp.PruneResult, dict[str, Any]]:
        """Pruned + fine-tuned model and its meta (cached in ``<run>/prune``)."""
        key = stage_key(scheme, selection, seed)
        pdir = self.run / "prune" / key
        loaded = load_stage(pdir, self.mcfg)
        if loaded is None:
            budget = dataclasses.replace(Budget(), seed=seed)
            model, result, meta = prune_stage(
                self.teacher, scheme, selection, self.data, self.mcfg, budget
            )
            meta["cpu_minutes"] = meta["minutes"] * self.threads
            save_stage(pdir, model, result, meta)
            loaded = load_stage(pdir, self.mcfg)
        return loaded  # type: ignore[return-value]

    def longer_stage1(
        self,
        scheme: str,
        selection: str,
        seed: int,
        loss: str,
        steps: int,
        lr: float,
        curve_every: int,
    ) -> tuple[nn.Module, pp.PruneResult, dict[str, Any]]:
        """Stage 1 fine-tuned ``steps`` more (``loss``: ``ddpm`` on the data, or ``kd``: the
        teacher's epsilon as target), with an EMA and a curve of the EMA model's DDPM-100 score
        on the curve states every ``curve_every`` steps (cached as its own stage)."""
        base, result, base_meta = self.stage1(scheme, selection, seed)
        key = stage_key(scheme, selection, seed)
        pdir = self.run / "prune" / f"{key}+{loss}{steps}"
        loaded = load_stage(pdir, self.mcfg)
        if loaded is not None:
            return loaded  # type: ignore[return-value]
        model = copy.deepcopy(base).requires_grad_(True)
        curve: list[dict[str, Any]] = []
        t0, paused = time.time(), [0.0]

        def point(done: int, ema: nn.Module) -> None:
            if done % curve_every and done != steps:
                return
            start = time.time()
            row = {"step": done, "cpu_minutes": (start - t0 - paused[0]) / 60 * self.threads}
            row["ddpm100"] = self.score(teacher_sampler(ema, self.mcfg, "ddpm", 100))
            curve.append(row)
            print(f"[{_now()}] stage1 {pdir.name}: {row}", flush=True)
            paused[0] += time.time() - start

        model = train_denoiser(
            model,
            self.data,
            self.mcfg.schedule(),
            steps,
            lr,
            seed + 10,
            label=f"stage1 {loss}",
            batch_size=Budget().batch_size,
            progress=False,
            teacher=self.teacher if loss == "kd" else None,
            on_step=point,
        )
        spent = time.time() - t0 - paused[0]
        meta = {
            **base_meta,
            "extra_finetune": {"loss": loss, "steps": steps, "lr": lr, "curve": curve},
            "minutes": base_meta["minutes"] + spent / 60,
            "cpu_minutes": base_meta.get("cpu_minutes", base_meta["minutes"])
            + spent / 60 * self.threads,
            "wall_minutes_with_curve": (time.time() - t0) / 60,
        }
        save_stage(pdir, model.eval(), result, meta)
        return load_stage(pdir, self.mcfg)  # type: ignore[return-value]

    def bank(self, d: TrajectoryDistiller, passes: int) -> dict[str, torch.Tensor]:
        """The teacher's trajectories for ``d``'s solver (built once, in ``<run>/banks/``;
        :mod:`policyprune.distill.bank`), shared by every trajectory student of this teacher and solver; its
        build time is recorded in ``bank.json`` and in each student's ``cpu_minutes``."""
        # a separate distiller object: the build moves its random-stream counter
        probe = TrajectoryDistiller(self.teacher, d.student, d.schedule, config=d.user_config)
        return build_bank(
            probe, self.data, self.bank_dir(d, passes), passes, log=lambda m: print(m, flush=True)
        )

    def bank_dir(self, d: TrajectoryDistiller, passes: int) -> Path:
        return self.run / "banks" / bank_name(d, passes)

    def score(self, sampler: nn.Module, seeds: tuple[int, ...] = (0,)) -> dict[str, Any]:
        """Closed-loop mean score on the training-side states (seed 0 unless ``seeds``)."""
        mcfg = self.mcfg
        rng = torch.get_rng_state()  # the curve must not shift the training's random stream
        try:
            ev = evaluate(
                lambda s: ChunkPolicy(
                    sampler, self.normalizer, mcfg.n_obs_steps, mcfg.n_action_steps, s
                ),
                self.states,
                seeds,
                progress=False,
                n_obs_steps=mcfg.n_obs_steps,
                n_action_steps=mcfg.n_action_steps,
            )
        finally:
            torch.set_rng_state(rng)
        return {"score": ev["mean_score"], "success": ev["success_rate"]}

    def choose_sampling(
        self,
        out_dir: Path,
        candidates: dict[int, list[list[int]]],
        seeds: tuple[int, ...] = (0, 1, 2),
    ) -> dict[str, Any]:
        """Pick a consistency student's re-noise positions per NFE on the curve states (training
        side, ``seeds``), write them into its ``student.json`` (``sampling``, read by
        ``table2.student_sampler``) and return that block. Idempotent: a chosen block is kept."""
        from .table2 import student_sampler

        info = json.loads((out_dir / "student.json").read_text())
        if info.get("sampling") or info["kind"] != "cd":
            return info.get("sampling") or {}
        model, _ = pp.load_pruned(self.mcfg.build(), out_dir / "model")
        model.eval()
        tried: dict[str, list[dict[str, Any]]] = {}
        chosen: dict[str, list[int]] = {}
        for nfe, options in candidates.items():
            rows = []
            for positions in options:
                probe = {**info, "sampling": {"positions": {str(nfe): positions}}}
                sampler = student_sampler(model, self.mcfg, probe, nfe)
                score = self.score(sampler, seeds)["score"]
                rows.append({"positions": positions, "score": score})
                print(f"[{_now()}] {out_dir.name} NFE {nfe} {positions}: {score:.3f}", flush=True)
            tried[str(nfe)] = rows
            chosen[str(nfe)] = max(rows, key=lambda r: r["score"])["positions"]
        sampling = {
            "positions": chosen,
            "noise_scale": 1.0,
            "chosen_on": f"{len(self.states)} training-side states x seeds {list(seeds)}",
            "candidates": tried,
        }
        info["sampling"] = sampling
        info["nfes"] = sorted({*info["nfes"], *candidates}, reverse=True)
        write_json(out_dir / "student.json", info)
        return sampling

    def references(self) -> dict[str, Any]:
        """The teacher's DDPM-100 / DDIM-10 and each undistilled stage 1 on the curve states
        (cached in ``<run>/references.json``): the lines a curve is read against."""
        path = self.run / "references.json"
        refs = json.loads(path.read_text()) if path.is_file() else {}
        todo = {
            "teacher-ddpm100": (self.teacher, "ddpm", 100),
            "teacher-ddim10": (self.teacher, "ddim", 10),
        }
        # each stage 1 (pruned + fine-tuned, not distilled) with the teacher's own sampler: what
        # distillation can at best keep of it
        for stage in sorted((self.run / "prune").glob("*/stage.json")):
            loaded = load_stage(stage.parent, self.mcfg)
            if loaded is not None:
                todo[f"stage1-{stage.parent.name}-ddpm100"] = (loaded[0], "ddpm", 100)
        for name, (model, kind, nfe) in todo.items():
            if name not in refs:
                refs[name] = self.score(teacher_sampler(model, self.mcfg, kind, nfe))
                write_json(path, refs)
        return refs

    def run_student(
        self,
        scheme: str,
        selection: str,
        recipe: str,
        steps: int,
        curve_every: int,
        seed: int = 0,
        command: str = "",
        longer: tuple[str, int, float] | None = None,
    ) -> Path:
        """Distil (or resume) one student; returns its folder (``model/`` + ``student.json``).

        ``longer``: ``(loss, steps, lr)`` of :meth:`longer_stage1` to distil from instead of the
        plain stage 1 (the folder name then says so, e.g. ``4-8-learned+ddpm6000-cd-ode``)."""
        cand = RECIPES[recipe]
        sel = selection if longer is None else f"{selection}+{longer[0]}{longer[1]}"
        out_dir = self.run / "students" / student_name(scheme, sel, recipe, seed)
        if (out_dir / "student.json").is_file():
            return out_dir
        if longer is None:
            stage, result, stage_meta = self.stage1(scheme, selection, seed)
        else:
            stage, result, stage_meta = self.longer_stage1(
                scheme, selection, seed, *longer, curve_every=2000
            )
        curve_path = out_dir / "curve.json"
        curve: dict[str, Any] = (
            json.loads(curve_path.read_text())
            if curve_path.is_file()
            else {
                "recipe": recipe,
                "kind": cand.kind,
                "config": cand.config,
                "lr": cand.lr,
                "steps": steps,
                "threads": self.threads,
                "points": [],
                "train_seconds": 0.0,
                "started": _now(),
            }
        )
        student = copy.deepcopy(stage).requires_grad_(True).train()
        torch.manual_seed(seed + 2)
        lr_scheduler: Any = None
        averaged: nn.Module | None = None
        if cand.kind == "cd":
            dcfg = DistillConfig(
                total_steps=steps, warmup_steps=cand.warmup_steps, seed=seed, **cand.config
            )
            d: Any = ConsistencyDistiller(self.teacher, student, self.mcfg.schedule(), config=dcfg)
            opt = torch.optim.AdamW(
                student.parameters(), lr=cand.lr, betas=(0.9, 0.95), weight_decay=1e-3
            )
            after = [lambda _: d.update_target()]

            def final() -> tuple[nn.Module, dict[str, Any]]:
                return d.target, d.config.to_dict()
        elif cand.kind == "traj":
            d = TrajectoryDistiller(
                self.teacher,
                student,
                self.mcfg.schedule(),
                config=TrajectoryConfig(seed=seed, **cand.config),
            )
            opt = torch.optim.AdamW(
                student.parameters(), lr=cand.lr, betas=(0.9, 0.95), weight_decay=1e-3
            )
            bank = self.bank(d, BANK_PASSES)
            averaged = copy.deepcopy(student).requires_grad_(False) if cand.ema else None
            after = (
                [lambda _: ema_update(averaged, student, cand.ema)] if averaged is not None else []
            )
            if cand.cosine:
                lr_scheduler = torch.optim.lr_scheduler.LambdaLR(
                    opt, lambda k: 0.5 * (1.0 + math.cos(math.pi * min(k / steps, 1.0)))
                )

            def final() -> tuple[nn.Module, dict[str, Any]]:
                return (averaged if averaged is not None else d.student), d.config.to_dict()
        else:
            d = DistributionMatchingDistiller(
                self.teacher,
                student,
                self.mcfg.schedule(),
                config=DistributionMatchingConfig(seed=seed, **cand.config),
            )
            opt = torch.optim.Adam(d.param_groups(cand.lr, 1e-3), betas=(0.0, 0.999))
            after = []

            def final() -> tuple[nn.Module, dict[str, Any]]:
                return d.generator, d.config.to_dict()

        last = {"t": time.perf_counter()}

        def point(done: int, loss: float) -> None:
            if done % curve_every and done != steps:
                return
            curve["train_seconds"] += time.perf_counter() - last["t"]
            if not any(p["step"] == done for p in curve["points"]):
                training = student.training
                model, config = final()
                row = {
                    "step": done,
                    "loss": float(loss),
                    "cpu_minutes": curve["train_seconds"] / 60 * self.threads,
                }
                for k, s in build_samplers(model, self.mcfg, cand.kind, config, cand.nfes).items():
                    row[f"nfe{k}"] = self.score(s)
                student.train(training)
                curve["points"].append(row)
                write_json(curve_path, curve)
                print(f"[{_now()}] {out_dir.name} step {done}: {row}", flush=True)
            last["t"] = time.perf_counter()

        out_dir.mkdir(parents=True, exist_ok=True)
        batches = (
            BankBatches(bank, Budget().batch_size, seed + 2)
            if cand.kind == "traj"
            else Batches(self.data, Budget().batch_size, seed + 2)
        )
        fit(
            student,
            d.loss,
            batches,
            opt,
            steps,
            lr_scheduler=lr_scheduler,
            after_step=after,
            callbacks=[point],
            state={"distiller": d, **({"ema": averaged} if averaged is not None else {})},
            checkpoint=out_dir / "ckpt",
            checkpoint_every=curve_every,
            resume=True,
            label=out_dir.name,
            progress=False,
        )
        model, config = final()
        pp.save_pruned(model.eval(), result, out_dir / "model")
        nfes = sorted(build_samplers(model, self.mcfg, cand.kind, config, cand.nfes), reverse=True)
        write_json(
            out_dir / "student.json",
            {
                "scheme": scheme,
                "selection": selection,
                "recipe": recipe,
                "kind": cand.kind,
                "config": config,
                "recipe_fields": cand.config,
                "lr": cand.lr,
                "ema": cand.ema,
                "lr_schedule": "cosine" if cand.cosine else "constant",
                "nfes": nfes,
                "steps": steps,
                "threads": self.threads,
                "training_seed": seed,
                "kept": stage_meta["kept"],
                "cpu_minutes": {
                    "stage1": stage_meta.get("cpu_minutes", stage_meta["minutes"] * self.threads),
                    "distill": curve["train_seconds"] / 60 * self.threads,
                    **(
                        {"bank_shared": bank_cpu_minutes(self.bank_dir(d, BANK_PASSES))}
                        if cand.kind == "traj"
                        else {}
                    ),
                },
                "teacher": {"path": str(self.teacher_dir), "step": self.tmeta.get("step")},
                "curve": curve["points"],
                "command": command,
                "started": curve.get("started"),
                "finished": _now(),
            },
        )
        return out_dir


def report(run: Path, out: Path) -> None:
    """Every student's curve in ``run`` -> ``pilot.json``, ``pilot.md`` and ``pilot.png``."""
    curves = []
    for p in sorted(run.glob("students/*/curve.json")):
        c = json.loads(p.read_text())
        curves.append({"student": p.parent.name, **c})
    refs_path = run / "references.json"
    refs = json.loads(refs_path.read_text()) if refs_path.is_file() else {}
    stages = {p.parent.name: json.loads(p.read_text()) for p in run.glob("prune/*/stage.json")}
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "pilot.json", {"stages": stages, "references": refs, "curves": curves})
    lines = [
        "# Push-T pilot: distillation recipes (issue #15)",
        "",
        "Curve states: the first states of 10 training episodes, seed 0 (never the test or "
        "held-out states). cpu-min: distillation only, wall minutes x threads.",
        "",
        "References on the same states: "
        + ", ".join(f"{k} {v['score']:.3f}" for k, v in refs.items()),
    ]
    lines += [
        "",
        "Stage 1 fine-tuned longer (EMA model, teacher's DDPM-100 sampler, same states):",
        "",
        "| stage | loss | lr | DDPM-100 score by extra step (core-minutes) |",
        "|---|---|---:|---|",
    ]
    for name, st in sorted(stages.items()):
        extra = st.get("extra_finetune")
        if extra:
            lines.append(
                f"| {name} | {extra['loss']} | {extra['lr']:g} | "
                + ", ".join(
                    f"{p['step']}: {p['ddpm100']['score']:.3f} ({p['cpu_minutes']:.0f})"
                    for p in extra["curve"]
                )
                + " |"
            )
    lines += [
        "",
        "| student | steps | cpu-min | score by NFE (last point) | best point |",
        "|---|---:|---:|---|---|",
    ]
    for c in curves:
        if not c["points"]:
            continue
        last = c["points"][-1]
        nfes = [k for k in last if k.startswith("nfe")]
        best = max(c["points"], key=lambda p: max(p[k]["score"] for k in nfes))
        lines.append(
            f"| {c['student']} | {last['step']} | {last['cpu_minutes']:.0f} | "
            + ", ".join(f"{k}: {last[k]['score']:.3f}" for k in nfes)
            + f" | step {best['step']}: "
            + ", ".join(f"{k} {best[k]['score']:.3f}" for k in nfes)
            + " |"
        )
    chosen = {}
    for p in sorted(run.glob("students/*/student.json")):
        sampling = json.loads(p.read_text()).get("sampling")
        if sampling:
            chosen[p.parent.name] = sampling
    if chosen:
        lines += [
            "",
            "Re-noise positions per NFE (`--choose-sampling`; curve states x 3 seeds; chosen: "
            "bold):",
            "",
            "| student | NFE | positions: score |",
            "|---|---:|---|",
        ]
        for name, sampling in chosen.items():
            for nfe, rows in sampling["candidates"].items():
                best = sampling["positions"][nfe]
                cells = [
                    (
                        f"**{r['positions']}: {r['score']:.3f}**"
                        if r["positions"] == best
                        else f"{r['positions']}: {r['score']:.3f}"
                    )
                    for r in rows
                ]
                lines.append(f"| {name} | {nfe} | " + ", ".join(cells) + " |")
    (out / "pilot.md").write_text("\n".join(lines) + "\n")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(9, 5.5))
    # one colour per line (tab20 has enough), one line style per method
    style = {"traj": "-", "cd": "--", "dmd": ":"}
    lines = [(c, k) for c in curves if c["points"] for k in c["points"][0] if k.startswith("nfe")]
    colours = plt.get_cmap("tab20")
    for i, (c, k) in enumerate(lines):
        ax.plot(
            [p["cpu_minutes"] for p in c["points"]],
            [p[k]["score"] for p in c["points"]],
            marker="o",
            ms=3,
            ls=style.get(c.get("kind", ""), "-"),
            color=colours(i % 20),
            label=f"{c['student']} {k.upper()}",
        )
    for i, (k, v) in enumerate(refs.items()):
        ax.axhline(v["score"], ls="-.", color="0.4", lw=1 + 0.5 * i, label=k)
    ax.set_xlabel("distillation core-minutes")
    ax.set_ylabel("closed-loop score (10 training-side states)")
    ax.set_title(
        "solid: trajectory, dashed: consistency, dotted: distribution matching", fontsize=9
    )
    ax.legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    fig.savefig(out / "pilot.png", dpi=120)


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=RUN)
    p.add_argument("--recipes", nargs="+", choices=sorted(RECIPES), default=[])
    p.add_argument("--scheme", default="4:8")
    p.add_argument("--selection", choices=("learned", "svd", "first"), default="learned")
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--curve-every", type=int, default=500)
    p.add_argument("--curve-states", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--teacher", type=Path, default=TEACHER)
    p.add_argument(
        "--references", action="store_true", help="score the teacher on the curve states"
    )
    p.add_argument(
        "--stage1-loss",
        choices=("ddpm", "kd"),
        default=None,
        help="fine-tune stage 1 longer with this loss before distilling",
    )
    p.add_argument("--stage1-steps", type=int, default=6000)
    p.add_argument("--stage1-lr", type=float, default=3e-4)
    p.add_argument(
        "--choose-sampling",
        action="store_true",
        help="pick each finished consistency student's re-noise positions (NFE 4, 2)",
    )
    p.add_argument(
        "--bank",
        action="store_true",
        help="only build the teacher-trajectory bank of the traj recipes (once, before them)",
    )
    p.add_argument("--report", action="store_true")
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.bank:
        runner = Students(a.run, a.curve_states, a.threads, a.teacher)
        probe = TrajectoryDistiller(
            runner.teacher, copy.deepcopy(runner.teacher), runner.mcfg.schedule()
        )
        runner.bank(probe, BANK_PASSES)
    if a.recipes or a.references or a.stage1_loss:
        runner = Students(a.run, a.curve_states, a.threads, a.teacher)
        cmd = "python -m benchmarks.pusht.students " + " ".join(
            map(shlex.quote, sys.argv[1:] if argv is None else argv)
        )
        print(f"[{_now()}] {cmd}", flush=True)
        if a.stage1_loss:
            longer = (a.stage1_loss, a.stage1_steps, a.stage1_lr)
            runner.longer_stage1(a.scheme, a.selection, a.seed, *longer, curve_every=2000)
        else:
            longer = None
        if a.references:
            print(runner.references(), flush=True)
        for name in a.recipes:
            out = runner.run_student(
                a.scheme, a.selection, name, a.steps, a.curve_every, a.seed, cmd, longer
            )
            print(f"[{_now()}] {out}", flush=True)
            if a.choose_sampling:
                runner.choose_sampling(out, SAMPLING_CANDIDATES)
    if a.report:
        report(a.run, a.out)


if __name__ == "__main__":
    main()
