"""The Push-T compression sweep (LightDP Table 2 + ablations), resumable cell by cell.

Stages, each skipped when its output exists (so an interrupted run is simply rerun):

1. teacher: :mod:`.train_teacher` into ``<run>/teacher`` (capped by ``--teacher-minutes``);
2. cells: for every cell, the stage-1 (prune) and stage-2 (distil) models it needs are built
   once (``<run>/prune/<scheme>-<selection>``, ``<run>/distill/<scheme>-<selection>``), then the
   sampler is rolled out on the eval states for every seed -> ``<run>/cells/<cell>.json``;
3. latency: every finished cell's whole sampler exported to ONNX and timed in ONNX Runtime,
   all in this one process, teacher included -> ``<run>/latency.json``;
4. results: the table (markdown + JSON) and the Pareto plot in ``--results``.

Cells: the teacher (DDPM 100, as trained; DDIM 100; DDIM 4), LightDP (learned gates +
consistency distillation) at 6:8, 4:8, 2:4, 1:2, 2:8, 1:4 with 4 and 1 steps, and at D4 (4:8)
and D2 (2:8): first-N truncation and SVD-score-only selection (same fine-tune + distillation),
and learned gates without distillation (DDIM 4).

Examples:
    python -m benchmarks.pusht.sweep --smoke                       # ~2 min, tiny everything
    nohup python -m benchmarks.pusht.sweep --run benchmarks/pusht/runs/full \\
        > benchmarks/pusht/runs/full/sweep.log 2>&1 &               # the documented full run
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shlex
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch
from torch import nn

from policyprune.atomic import update_lock
from policyprune.errors import check_int, check_real

from .compress import (
    Budget,
    consistency_sampler,
    distill_stage,
    load_stage,
    prune_stage,
    save_stage,
    teacher_sampler,
)
from .env_runner import evaluate, load_eval_states, run_policy, save_strip
from .fidelity import OpenLoopSet, open_loop_errors, sample_actions
from .measure import (
    LATENCY_PER_ROUND,
    export_sampler,
    gflops,
    machine_info,
    ort_latency_ms,
    params_m,
)
from .policy import ChunkPolicy, ModelConfig, load_checkpoint, write_json
from .train_teacher import DEFAULT_DATA, TrainConfig, make_data, train

HERE = Path(__file__).resolve().parent
SCHEMES = ("6:8", "4:8", "2:4", "1:2", "2:8", "1:4")
ABLATION_SCHEMES = ("4:8", "2:8")  # D4 and D2


@dataclass(frozen=True)
class Cell:
    """One row of the table: which model (``source``) and which sampler."""

    name: str
    method: str
    group: str  # "main" or "ablation"
    source: str  # "teacher" | "prune" | "distill"
    sampler: str  # "ddpm" | "ddim" | "cm"
    nfe: int
    scheme: str | None = None
    selection: str | None = None  # "learned" | "svd" | "first"

    @property
    def stage_key(self) -> str:
        return f"{tag(self.scheme)}-{self.selection}" if self.scheme else "teacher"


def tag(scheme: str) -> str:
    """``"2:8"`` -> ``"2-8"``: file names without ``:`` (not allowed on Windows / macOS APIs)."""
    return scheme.replace(":", "-")


def paper_name(scheme: str, depth: int) -> str:
    """``DP-T-D4/2-4``: depth kept / local N:M scheme."""
    n, m = scheme.split(":")
    return f"DP-T-D{depth}/{n}-{m}"


def kept_depth(scheme: str, n_layer: int = 8) -> int:
    n, m = (int(v) for v in scheme.split(":"))
    return n_layer // m * n


def plan_cells(
    schemes: tuple[str, ...] = SCHEMES,
    ablation: tuple[str, ...] = ABLATION_SCHEMES,
    n_layer: int = 8,
    nfes: tuple[int, ...] = (4, 1),
    teacher_nfe: int = 100,
) -> list[Cell]:
    """Every cell of the sweep, cheapest-first within each group (``teacher_nfe``: the
    teacher's own DDPM step count; the smoke run uses 10)."""
    k = teacher_nfe
    cells = [
        Cell("teacher-ddim4", "DP-T (DDIM)", "ablation", "teacher", "ddim", 4),
        Cell(f"teacher-ddpm{k}", "DP-T", "main", "teacher", "ddpm", k),
        Cell(f"teacher-ddim{k}", "DP-T (DDIM)", "ablation", "teacher", "ddim", k),
    ]
    for s in schemes:
        name = paper_name(s, kept_depth(s, n_layer))
        cells += [
            Cell(f"lightdp-{tag(s)}-cm{k}", name, "main", "distill", "cm", k, s, "learned")
            for k in nfes
        ]
    for s in ablation:
        d = kept_depth(s, n_layer)
        cells.append(
            Cell(
                f"gates-{tag(s)}-ddim4",
                f"{paper_name(s, d)} w/o distillation",
                "ablation",
                "prune",
                "ddim",
                4,
                s,
                "learned",
            )
        )
        for sel, label in (("first", "first-N truncation"), ("svd", "SVD-score selection")):
            cells.append(
                Cell(
                    f"{sel}-{tag(s)}-cm4",
                    f"DP-T-D{d} {label}",
                    "ablation",
                    "distill",
                    "cm",
                    4,
                    s,
                    sel,
                )
            )
    return cells


# ---- settings ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepConfig:
    """Everything that decides the numbers (stored in every result)."""

    teacher: ModelConfig
    teacher_train: TrainConfig
    teacher_minutes: float
    budget: Budget
    eval_split: str = "test"
    n_states: int = 50
    seeds: tuple[int, ...] = (0, 1, 2)
    latency_repeats: int = 50
    schemes: tuple[str, ...] = SCHEMES
    ablation: tuple[str, ...] = ABLATION_SCHEMES
    skip: tuple[str, ...] = ()
    teacher_nfe: int = 100
    #: samplers with more steps are timed as this many steps, scaled linearly: the unrolled
    #: graph grows with the steps (an 8-layer 10-step DDPM graph took over 6 CPU-minutes to
    #: export here, the 4-step one 80 s); 0: never.
    latency_max_graph_nfe: int = 4

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def full_config(budget: float = 1.0) -> SweepConfig:
    """The documented full run (``--budget`` scales the per-cell training steps)."""
    return SweepConfig(ModelConfig(), TrainConfig(eval_every=4000), 60.0, Budget().scaled(budget))


def smoke_config() -> SweepConfig:
    """Tiny model (4 layers: export time grows with depth x steps), a few hundred steps, 2 eval
    states, one scheme (2:4, so first-N keeps blocks 0, 1): exercises every stage."""
    return SweepConfig(
        ModelConfig(n_layer=4, n_head=2, n_emb=16),
        TrainConfig(
            steps=100, batch_size=32, lr=1e-3, warmup_steps=10, checkpoint_every=50, threads=1
        ),
        10.0,
        Budget(
            gate_steps=20,
            finetune_steps=20,
            distill_steps=20,
            distill_warmup_steps=5,
            batch_size=32,
        ),
        n_states=2,
        seeds=(0,),
        latency_repeats=5,
        schemes=("2:4",),
        ablation=("2:4",),
        skip=("teacher-ddim10",),
        teacher_nfe=10,
        latency_max_graph_nfe=4,
    )


# ---- the sweep -----------------------------------------------------------------------------------
class Sweep:
    """Runs / resumes one sweep in ``run_dir`` (see the module docstring)."""

    def __init__(
        self,
        run_dir: Path,
        cfg: SweepConfig,
        data_path: Path = DEFAULT_DATA,
        states_path: Path | None = None,
        progress: bool = True,
        teacher_dir: Path | None = None,
    ) -> None:
        self.run_dir, self.cfg, self.data_path = Path(run_dir), cfg, Path(data_path)
        #: a finished teacher to load instead of training one into ``<run>/teacher``
        self.teacher_dir = None if teacher_dir is None else Path(teacher_dir)
        self.states_path = Path(states_path or self.data_path.parent / "pusht_eval_states.json")
        self.progress = progress
        self.cells = [
            c
            for c in plan_cells(
                cfg.schemes, cfg.ablation, cfg.teacher.n_layer, teacher_nfe=cfg.teacher_nfe
            )
            if c.name not in cfg.skip
        ]
        # Inputs are checked up front, so bad paths fail before any training.
        load_eval_states(self.states_path, cfg.eval_split)
        self._teacher: tuple[nn.Module, Any, ModelConfig, dict[str, Any]] | None = None
        self._data = None
        self._open_loop: tuple[OpenLoopSet, torch.Tensor] | None = None

    # ---- stage 1 ----------------------------------------------------------------------------
    def teacher(self) -> tuple[nn.Module, Any, ModelConfig, dict[str, Any]]:
        """The teacher (trained on first use unless ``teacher_dir`` was given; a finished /
        time-capped one is reused)."""
        if self._teacher is None:
            src = self.teacher_dir
            if src is None:
                src = self.run_dir / "teacher"
                train(
                    self.data_path,
                    src,
                    self.cfg.teacher,
                    self.cfg.teacher_train,
                    max_minutes=self.cfg.teacher_minutes,
                    progress=self.progress,
                    states_path=self.states_path,
                )
            self._teacher = load_checkpoint(src)
            self._teacher[0].requires_grad_(False)
        return self._teacher

    def data(self) -> Any:
        if self._data is None:
            _, normalizer, mcfg, _ = self.teacher()
            self._data = make_data(self.data_path, mcfg, self.cfg.teacher_train, normalizer)
        return self._data

    # ---- stage 2: models ----------------------------------------------------------------------
    def stage_model(self, cell: Cell) -> tuple[nn.Module, dict[str, Any]]:
        """The network a cell samples with, built (and saved) on first use."""
        teacher, _, mcfg, tmeta = self.teacher()
        if cell.source == "teacher":
            return teacher, {"teacher_step": tmeta.get("step")}
        pdir = self.run_dir / "prune" / cell.stage_key
        loaded = load_stage(pdir, mcfg)
        if loaded is None:
            _log(f"prune stage {cell.stage_key}: start")
            model, result, meta = prune_stage(
                teacher,
                cell.scheme,
                cell.selection,
                self.data(),
                mcfg,
                self.cfg.budget,
                self.progress,
            )
            save_stage(pdir, model, result, meta)
            loaded = (model, result, meta)
        pruned, result, pmeta = loaded
        if cell.source == "prune":
            return pruned, {"prune": pmeta}
        ddir = self.run_dir / "distill" / cell.stage_key
        dloaded = load_stage(ddir, mcfg)
        if dloaded is None:
            _log(f"distill stage {cell.stage_key}: start")
            target, dmeta = distill_stage(
                teacher,
                pruned,
                self.data(),
                mcfg,
                self.cfg.budget,
                ddir.with_suffix(".ckpt.safetensors"),
                self.progress,
            )
            save_stage(ddir, target, result, dmeta)
            dloaded = (target, result, dmeta)
        return dloaded[0], {"prune": pmeta, "distill": dloaded[2]}

    def sampler(self, cell: Cell) -> tuple[nn.Module, dict[str, Any]]:
        model, meta = self.stage_model(cell)
        mcfg = self.teacher()[2]
        if cell.sampler == "cm":
            return consistency_sampler(model, mcfg, cell.nfe, meta["distill"]), meta
        return teacher_sampler(model, mcfg, cell.sampler, cell.nfe), meta

    def run_cell(self, cell: Cell) -> dict[str, Any]:
        """Evaluate one cell (cached in ``cells/<name>.json``)."""
        path = self.run_dir / "cells" / f"{cell.name}.json"
        if path.is_file():
            return json.loads(path.read_text())
        sampler, meta = self.sampler(cell)
        _, normalizer, mcfg, _ = self.teacher()
        states = load_eval_states(self.states_path, self.cfg.eval_split)[: self.cfg.n_states]
        t0 = time.time()

        def make_policy(seed: int) -> ChunkPolicy:
            return ChunkPolicy(sampler, normalizer, mcfg.n_obs_steps, mcfg.n_action_steps, seed)

        ev = evaluate(
            make_policy,
            states,
            self.cfg.seeds,
            progress=self.progress,
            n_obs_steps=mcfg.n_obs_steps,
            n_action_steps=mcfg.n_action_steps,
        )
        out = {
            **dataclasses.asdict(cell),
            "depth": int(sampler.policy.n_layer),
            "params_m": params_m(sampler.policy),
            "gflops": gflops(sampler, mcfg),
            "eval": ev,
            "eval_minutes": (time.time() - t0) / 60,
            "meta": meta,
            "finished_at": _now(),
        }
        write_json(path, out)
        return out

    def open_loop(self, cell: Cell) -> dict[str, Any]:
        """Open-loop action error of one cell (:mod:`.fidelity`; cached in
        ``fidelity/<name>.json``), against the teacher's DDIM sampler with all its steps."""
        path = self.run_dir / "fidelity" / f"{cell.name}.json"
        if path.is_file():
            return json.loads(path.read_text())
        teacher, normalizer, mcfg, _ = self.teacher()
        if self._open_loop is None:
            windows = OpenLoopSet.from_data(self.data())
            ode = teacher_sampler(teacher, mcfg, "ddim", self.cfg.teacher_nfe)
            self._open_loop = (windows, sample_actions(ode, windows, normalizer))
        windows, reference = self._open_loop
        sampler, _ = self.sampler(cell)
        out = {
            **open_loop_errors(
                sampler, reference, windows, normalizer, mcfg.n_obs_steps, mcfg.n_action_steps
            ),
            "reference": f"teacher DDIM {self.cfg.teacher_nfe}",
            "windows": int(windows.noise.shape[0]),
        }
        write_json(path, out)
        return out

    # ---- stage 3: latency ----------------------------------------------------------------------
    def latency(self) -> dict[str, Any]:
        """Export + time every finished cell in this process (the teacher's too)."""
        self.teacher()  # trained / loaded first: the samplers below need it
        torch.set_num_threads(1)
        rows: dict[str, Any] = {}
        done = [c for c in self.cells if (self.run_dir / "cells" / f"{c.name}.json").is_file()]
        cap = self.cfg.latency_max_graph_nfe
        graphs: dict[str, Path] = {}
        made: dict[str, tuple[Cell, dict[str, Any]]] = {}
        for cell in done:  # export everything first: timing then interleaves all rows
            timed = dataclasses.replace(cell, nfe=cap) if cap and cell.nfe > cap else cell
            sampler, _ = self.sampler(timed)
            t0 = time.time()
            onnx = self.run_dir / "onnx" / f"{timed.name}-nfe{timed.nfe}.onnx"
            how = export_sampler(sampler, onnx)
            graphs[cell.name] = onnx
            made[cell.name] = (timed, {"export_s": time.time() - t0, **how})
        rounds = max(1, self.cfg.latency_repeats // LATENCY_PER_ROUND)
        timings = ort_latency_ms(graphs, rounds=rounds)
        for cell in done:
            timed, how = made[cell.name]
            row = {**timings[cell.name], **how}
            if timed is not cell:  # per-step cost is the same: scale the shorter graph
                row = {
                    **row,
                    "median_ms": row["median_ms"] * cell.nfe / timed.nfe,
                    "p10_ms": row["p10_ms"] * cell.nfe / timed.nfe,
                    "p90_ms": row["p90_ms"] * cell.nfe / timed.nfe,
                    "extrapolated_from_nfe": timed.nfe,
                }
            rows[cell.name] = row
            _log(f"latency {cell.name}: {row['median_ms']:.2f} ms")
        out = {
            "backend": "onnxruntime CPUExecutionProvider, batch 1, 1 intra-op thread, all rows "
            "timed round-robin",
            "machine": machine_info(),
            "measured_at": _now(),
            "cells": rows,
        }
        write_json(self.run_dir / "latency.json", out)
        return out

    # ---- everything -------------------------------------------------------------------------------
    def run(
        self,
        only: str | None = None,
        latency: bool = True,
        results_dir: Path | None = None,
        command: str = "",
    ) -> None:
        """Every stage; the table is rewritten after each cell, so it fills in as the run goes."""
        # Every invocation is recorded, so a resumed run lists all the commands that made it.
        # Workers on disjoint ``--only`` sets may share a run folder: each re-reads the file
        # before it writes, so none drops another's entry.
        prov_path = self.run_dir / "provenance.json"
        this = {
            "command": command,
            "started_at": _now(),
            "finished_at": None,
            "only": only,
            "pid": os.getpid(),
        }
        prov = record_invocation(prov_path, this)

        def publish() -> None:
            if results_dir is not None:
                from .results import write_results

                write_results(self.run_dir, results_dir, self.cfg.to_dict(), prov)

        self.teacher()
        pattern = re.compile(only) if only else None
        for cell in self.cells:
            if pattern and not pattern.search(cell.name):
                continue
            r = self.run_cell(cell)
            ev = r["eval"]
            ol = self.open_loop(cell)
            _log(
                f"cell {cell.name}: score {ev['mean_score']:.3f} success {ev['success_rate']:.2f}"
                f" open-loop {ol['ode_px']:.1f} px from the ODE, {ol['data_px']:.1f} from data"
            )
            publish()
        self.strip()
        if latency:
            self.latency()
        this["finished_at"] = _now()
        prov = record_invocation(prov_path, this)
        publish()

    def strip(self) -> None:
        """PNG strip of the teacher and the smallest LightDP cell on the first test state."""
        for name in (
            f"teacher-ddpm{self.cfg.teacher_nfe}",
            f"lightdp-{tag(self.cfg.schemes[-1])}-cm4",
        ):
            cell = next((c for c in self.cells if c.name == name), None)
            png = self.run_dir / "strips" / f"{name}.png"
            if (
                cell is None
                or png.exists()
                or not (self.run_dir / "cells" / f"{name}.json").exists()
            ):
                continue
            sampler, _ = self.sampler(cell)
            _, normalizer, mcfg, _ = self.teacher()
            states = load_eval_states(self.states_path, self.cfg.eval_split)[:1]
            pol = ChunkPolicy(sampler, normalizer, mcfg.n_obs_steps, mcfg.n_action_steps, 0)
            r = run_policy(pol, states, record=0, progress=False)
            save_strip(r.frames, png)


def record_invocation(path: Path, entry: dict[str, Any]) -> dict[str, Any]:
    """Add or update ``entry`` (matched on ``pid`` + ``started_at``) in the provenance file at
    ``path``; returns the file's new content.

    Read, update and atomic write happen under one ``flock``
    (:func:`policyprune.atomic.update_lock`), so parallel sweep workers recording at the same
    time lose none of each other's entries.
    """
    with update_lock(path):
        prov = json.loads(path.read_text()) if path.is_file() else {"invocations": []}
        key = (entry.get("pid"), entry["started_at"])
        runs = [r for r in prov["invocations"] if (r.get("pid"), r.get("started_at")) != key]
        prov["invocations"] = sorted([*runs, dict(entry)], key=lambda r: r["started_at"])
        write_json(path, prov)
    return prov


#: settings that only shape the latency stage, which re-measures every row in one process
#: anyway, so a folder may be resumed with other values.
LATENCY_ONLY = ("latency_repeats", "latency_max_graph_nfe")
#: settings that only shape the compressed models (the prune / distill stages): a folder that
#: holds no such stage yet (only the teacher and its cells) may be resumed with other values.
COMPRESSION_ONLY = ("budget",)


def check_same_config(run_dir: Path, cfg: SweepConfig) -> None:
    """Refuse to resume a run folder made with other settings (its cached cells would mix).

    >>> import tempfile
    >>> d = Path(tempfile.mkdtemp())
    >>> write_json(d / "sweep_config.json", full_config().to_dict())
    >>> check_same_config(d, full_config(budget=2))  # nothing compressed yet: allowed
    >>> (d / "prune").mkdir()
    >>> check_same_config(d, full_config(budget=2))
    Traceback (most recent call last):
    ...
    ValueError: ...: made with other settings (budget differ); resume it with the same options or pick another --run folder
    """
    run_dir = Path(run_dir)
    path = run_dir / "sweep_config.json"
    if not path.is_file():
        return
    old = json.loads(path.read_text())
    new = json.loads(json.dumps(cfg.to_dict()))  # tuples -> lists, as stored
    exempt = set(LATENCY_ONLY)
    if not any((run_dir / stage).exists() for stage in ("prune", "distill")):
        exempt |= set(COMPRESSION_ONLY)
    differ = sorted(
        k for k in new.keys() | old.keys() if k not in exempt and old.get(k) != new.get(k)
    )
    if differ:
        raise ValueError(
            f"{run_dir}: made with other settings ({', '.join(differ)} differ); resume it with "
            "the same options or pick another --run folder"
        )


def _log(msg: str) -> None:
    print(f"[{_now()}] {msg}", flush=True)  # plain lines: the nohup log shows where a run is


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _budget(text: str) -> float:
    """``--budget`` (and ``--teacher-minutes``): a finite number > 0 (argparse's ``float``
    takes ``nan`` and ``inf``).

    >>> _budget("0.5")
    0.5
    >>> _budget("nan")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: expected a finite factor > 0, got nan
    """
    try:
        return float(check_real("--budget", float(text), low=0, low_open=True))  # type: ignore
    except (ValueError, TypeError):
        raise argparse.ArgumentTypeError(f"expected a finite factor > 0, got {text}") from None


def _positive_int(text: str) -> int:
    """``--states`` / ``--threads``: an integer >= 1.

    >>> _positive_int("0")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: expected an integer >= 1, got 0
    """
    try:
        return int(check_int("count", int(text), low=1))  # type: ignore[arg-type]
    except (ValueError, TypeError):
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text}") from None


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Push-T compression sweep (LightDP Table 2)")
    p.add_argument(
        "--run",
        type=Path,
        default=None,
        help="run folder (default benchmarks/pusht/runs/full, or runs/smoke)",
    )
    p.add_argument("--smoke", action="store_true", help="tiny model / steps / 2 states")
    p.add_argument(
        "--budget", type=_budget, default=1.0, help="scale the per-cell training steps (> 0)"
    )
    p.add_argument("--teacher-minutes", type=_budget, default=None)
    p.add_argument(
        "--states", type=_positive_int, default=None, help="eval states (default 50; smoke 2)"
    )
    p.add_argument("--seeds", type=int, nargs="+", default=None)
    p.add_argument("--only", default=None, help="regex over cell names")
    p.add_argument("--no-latency", action="store_true")
    p.add_argument(
        "--latency-graph-nfe",
        type=int,
        default=None,
        help="time samplers with more steps as a graph of this many steps, scaled (default 4)",
    )
    p.add_argument(
        "--results",
        type=Path,
        default=None,
        help="where the table goes (default benchmarks/pusht/results/sweep; smoke: <run>)",
    )
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--eval-states-file", type=Path, default=None)
    p.add_argument("--threads", type=_positive_int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = smoke_config() if a.smoke else full_config(a.budget)
    if a.teacher_minutes is not None:
        cfg = dataclasses.replace(cfg, teacher_minutes=a.teacher_minutes)
    if a.states is not None:
        cfg = dataclasses.replace(cfg, n_states=a.states)
    if a.seeds is not None:
        cfg = dataclasses.replace(cfg, seeds=tuple(a.seeds))
    if a.latency_graph_nfe is not None:
        if a.latency_graph_nfe < 1:
            p.error(f"--latency-graph-nfe: expected an int >= 1, got {a.latency_graph_nfe}")
        cfg = dataclasses.replace(cfg, latency_max_graph_nfe=a.latency_graph_nfe)
    run_dir = a.run or HERE / "runs" / ("smoke" if a.smoke else "full")
    results = a.results or (run_dir / "results" if a.smoke else HERE / "results" / "sweep")
    check_same_config(run_dir, cfg)
    sweep = Sweep(run_dir, cfg, a.data, a.eval_states_file)
    write_json(run_dir / "sweep_config.json", cfg.to_dict())
    command = "python -m benchmarks.pusht.sweep " + " ".join(
        map(shlex.quote, sys.argv[1:] if argv is None else argv)
    )
    sweep.run(a.only, latency=not a.no_latency, results_dir=results, command=command)
    print(f"results in {results}")


if __name__ == "__main__":
    main()
