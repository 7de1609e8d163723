"""Issue #15's Table 2: score trained students and the committed teacher, or re-score one model.

Table mode reads student folders (``<root>/<name>/`` with ``model/``, a
:func:`policyprune.save_pruned` directory, and ``student.json``, written by the students runner)
and the committed teacher, rolls every row out closed loop on the declared state sets (the 50
Diffusion Policy test states and the 50 held-out states) with the same evaluation seeds, and
writes ``pusht_table2.json`` / ``.md``: one row per student and NFE plus the teacher's DDPM-100
reference row, each with its score per split, std over seeds, distillation cost
(``cpu_minutes``), retention with a paired bootstrap 95 % interval, latency; then the issue's
targets and the teacher-sampler audit summarised.

Cells: ``lightdp-<N>-<M>-<method><nfe>`` for learned gates (method ``cm`` for consistency
students, ``dmd`` for distribution-matching generators), ``first-...`` / ``svd-...`` for the
selection ablations; a student of training seed k != 0 gets ``@seed<k>``
(``lightdp-4-8-cm4@seed1``), and the targets read seed 0's rows only. Every evaluation (cell,
split, seed) is cached in ``--cache`` under a key of the sampler's weights and settings, the
normaliser, the states and the rollout settings, so an interrupted run resumes and a retrained
model is never scored from a stale cache.

Usage::

    python -m benchmarks.pusht.table2 --students benchmarks/pusht/runs/students \\
        --teacher benchmarks/pusht/results/teacher --splits test held_out --seeds 0 1 2 \\
        --threads 1 --out benchmarks/pusht/results
    python -m benchmarks.pusht.table2 rescore --model benchmarks/pusht/results/teacher \\
        --sampler ddpm-100 --splits test held_out --seeds 0 1 2      # any committed model

Example:
    >>> cell_name("learned", "4:8", "cd", 4), cell_name("svd", "2:8", "cd", 1, seed=1)
    ('lightdp-4-8-cm4', 'svd-2-8-cm1@seed1')
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

import policyprune as pp
from policyprune.bench.latency import torch_threads
from policyprune.distill import DistillConfig, DistributionMatchingConfig, TrajectoryConfig
from policyprune.distill.distribution_matching import GeneratorSampler
from policyprune.errors import InvalidValue, check_choice, check_int
from policyprune.sampling import ConsistencySampler, DDIMSampler, DDPMSampler

from .env_runner import MAX_STEPS, evaluate, load_eval_states
from .measure import (
    LATENCY_PER_ROUND,
    export_sampler,
    gflops,
    machine_info,
    ort_latency_ms,
    params_m,
    sampler_fingerprint,
)
from .policy import ChunkPolicy, ModelConfig, atomic_write, load_checkpoint, write_json

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
TEACHER = HERE / "results" / "teacher"
STATES_FILE = HERE / "data" / "pusht_eval_states.json"
TEACHER_SAMPLERS = HERE / "results" / "teacher_samplers.json"
DEFAULT_CACHE = HERE / "runs" / "table2" / "cells"
DEFAULT_OUT = HERE / "results"
SPLITS = ("test", "held_out")
#: what each split is (the header declares it; never used to choose a recipe)
STATE_SETS = {
    "test": "Diffusion Policy's 50 Push-T test states (legacy np.random.RandomState seeds "
    "100000-100049)",
    "held_out": "gym-pusht reset(seed=s) for s = 10000-10049 "
    "(python -m benchmarks.pusht.make_heldout_states)",
}
TEACHER_CELL = "teacher-ddpm100"
N_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
#: the issue's budget per student (core-minutes: wall minutes x threads)
BUDGET_CPU_MINUTES = 120.0
#: (label, scheme, NFE, minimum retention): read on the best learned-gate distilled row
RETENTION_TARGETS = (
    ("D4/4-8 x NFE 4 keeps >= 99 % of the teacher's DDPM-100 score", "4:8", 4, 0.99),
    ("D2/2-8 x NFE 4 keeps >= 97 % of the teacher's DDPM-100 score", "2:8", 4, 0.97),
    ("D2/2-8 x NFE 1 keeps >= 95 % of the teacher's DDPM-100 score", "2:8", 1, 0.95),
)
ORDER_TARGETS = (("D4", "4:8"), ("D2", "2:8"))
LATENCY_GRAPH_NFE = 4
LATENCY_REPEATS = 50
_PREFIX = {"learned": "lightdp", "svd": "svd", "first": "first"}
_METHOD = {"cd": "cm", "dmd": "dmd", "traj": "traj"}
#: the parts of a student's cost (``student.json`` ``cpu_minutes``) a row's total sums
#: (``onpolicy``: the DAgger rounds' rollouts, labels and training, :mod:`.onpolicy`)
_CPU_PARTS = ("stage1", "distill", "bank_shared", "onpolicy")


# ---- bootstrap --------------------------------------------------------------------------------
def bootstrap_retention(
    student: np.ndarray,
    teacher: np.ndarray,
    n_resamples: int = N_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
    level: float = 0.95,
) -> dict[str, Any]:
    """Paired bootstrap of the retention ``mean(student) / mean(teacher)``.

    ``student`` and ``teacher`` are (seeds, states) per-episode scores on the same states and
    seeds. Each resample draws states with replacement (the same draw for both, every seed
    kept); its retention is the student's mean over the drawn states and all seeds over the
    teacher's. Resamples whose teacher mean is 0 are dropped (counted in ``n_valid``). Returns
    the point estimate and the percentile interval (``None`` when undefined).

    >>> t = np.array([[0.5, 1.0, 0.2, 0.8]])
    >>> bootstrap_retention(t, t)["ci95"]
    [1.0, 1.0]
    >>> r = bootstrap_retention(0.5 * t, t); r["retention"], r["ci95"]
    (0.5, [0.5, 0.5])
    """
    s, t = np.asarray(student, np.float64), np.asarray(teacher, np.float64)
    if s.ndim != 2 or s.shape != t.shape or s.size == 0:
        raise InvalidValue(
            "student", f"a non-empty (seeds, states) array shaped like teacher {t.shape}", s.shape
        )
    check_int("n_resamples", n_resamples, low=1)
    # per-state sums over seeds: a resample's means are sums over drawn states / constants
    s_state, t_state = s.sum(axis=0), t.sum(axis=0)  # (S,)
    point = float(s_state.sum() / t_state.sum()) if t_state.sum() > 0 else None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, s.shape[1], size=(n_resamples, s.shape[1]))  # (R, S)
    num, den = s_state[idx].sum(axis=1), t_state[idx].sum(axis=1)  # (R,)
    ok = den > 0
    ratios = num[ok] / den[ok]
    if point is None or not ratios.size:
        ci = None
    else:
        q = (1 - level) / 2
        lo, hi = np.quantile(ratios, [q, 1 - q])
        ci = [float(lo), float(hi)]
    return {
        "retention": point,
        "ci95": ci,
        "n_resamples": int(n_resamples),
        "n_valid": int(ok.sum()),
        "seed": int(seed),
        "level": level,
        "method": "paired bootstrap over states (same draw for student and teacher, all seeds "
        "kept), percentile interval",
    }


# ---- students ---------------------------------------------------------------------------------
def cell_name(
    selection: str,
    scheme: str,
    kind: str,
    nfe: int,
    seed: int | None = None,
    variant: str | None = None,
) -> str:
    """``lightdp-4-8-cm4`` style names; ``variant``: a ``-<variant>`` suffix (a student trained
    further, e.g. ``dagger``: :mod:`benchmarks.pusht.onpolicy`); ``seed``: a ``@seed<k>`` suffix.

    >>> cell_name("first", "4:8", "dmd", 1), cell_name("learned", "4:8", "traj", 4, 1, "dagger")
    ('first-4-8-dmd1', 'lightdp-4-8-traj4-dagger@seed1')
    """
    check_choice("selection", selection, tuple(_PREFIX))
    check_choice("kind", kind, tuple(_METHOD))
    if variant is not None and (not isinstance(variant, str) or not variant.isalnum()):
        raise InvalidValue("variant", "an alphanumeric name", repr(variant))
    n, m = _scheme(scheme)
    name = f"{_PREFIX[selection]}-{n}-{m}-{_METHOD[kind]}{nfe}"
    if variant:
        name += f"-{variant}"
    return name if seed is None else f"{name}@seed{seed}"


def _scheme(scheme: str) -> tuple[int, int]:
    try:
        n, m = (int(x) for x in str(scheme).split(":"))
    except ValueError:
        raise InvalidValue("scheme", "'N:M' with integers N <= M", repr(scheme)) from None
    return n, m


REQUIRED = ("scheme", "selection", "kind", "config", "nfes", "cpu_minutes", "training_seed")


def load_student_info(directory: str | os.PathLike) -> dict[str, Any]:
    """``student.json`` of a student folder, checked (keys, kinds, NFEs, a ``model/`` folder).

    >>> load_student_info("/nonexistent")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: student: expected a folder with student.json and model/, got '/nonexistent'
    """
    d = Path(directory)
    if not (d / "student.json").is_file() or not (d / "model").is_dir():
        raise InvalidValue("student", "a folder with student.json and model/", repr(str(d)))
    info = json.loads((d / "student.json").read_text())
    missing = [k for k in REQUIRED if k not in info]
    if missing:
        raise InvalidValue(f"{d}/student.json", f"the keys {list(REQUIRED)}", f"missing {missing}")
    check_choice(f"{d}/student.json: kind", info["kind"], tuple(_METHOD))
    check_choice(f"{d}/student.json: selection", info["selection"], tuple(_PREFIX))
    _scheme(info["scheme"])
    nfes = info["nfes"]
    if not isinstance(nfes, list) or not nfes:
        raise InvalidValue(f"{d}/student.json: nfes", "a non-empty list of ints", repr(nfes))
    for i, k in enumerate(nfes):
        check_int(f"{d}/student.json: nfes[{i}]", k, low=1)
    if info["kind"] in ("dmd", "traj") and len(nfes) != 1:
        raise InvalidValue(
            f"{d}/student.json: nfes",
            f"exactly one NFE for a {info['kind']} student (trained at its positions)",
            repr(nfes),
        )
    return info


def find_students(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """Student folders: each path is one (it has ``student.json``) or a root of several.

    >>> find_students([])
    []
    """
    out: list[Path] = []
    for p in map(Path, paths):
        if (p / "student.json").is_file():
            out.append(p)
        elif p.is_dir():
            out += sorted(q.parent for q in p.glob("*/student.json"))
    return out


@dataclass
class Cell:
    """One row to score: its name, how to build its sampler and what it reports."""

    name: str
    nfe: int
    kind: str  # ddpm (the teacher) / cd / dmd
    student_dir: Path | None = None
    info: dict[str, Any] = field(default_factory=dict)
    primary: bool = True  # False for a second training seed (@seed<k>)


def plan_cells(student_dirs: Sequence[Path]) -> list[Cell]:
    """The teacher's row, then every student at each of its NFEs. Training seed 0 is a cell's
    primary student; another seed ``k`` is named ``<cell>@seed<k>`` (the students runner's
    folder convention). Two students on one name (e.g. two recipes of one scheme, selection and
    kind) are an error naming both folders.

    >>> [c.name for c in plan_cells([])]
    ['teacher-ddpm100']
    """
    cells = [Cell(TEACHER_CELL, 100, "ddpm")]
    seen: dict[str, Path] = {}
    for d in map(Path, student_dirs):
        info = load_student_info(d)
        seed = int(info["training_seed"])
        for k in info["nfes"]:
            name = cell_name(
                info["selection"],
                info["scheme"],
                info["kind"],
                k,
                None if seed == 0 else seed,
                info.get("variant"),
            )
            if name in seen:
                raise InvalidValue(
                    "--students",
                    f"one student per cell, got {name} from both {seen[name]} and {d} "
                    "(several recipes of one cell: pass the chosen students' folders)",
                    "duplicates",
                )
            seen[name] = d
            # a further-trained variant (e.g. DAgger rounds) is reported beside its base
            # student, not picked for the targets after the fact
            primary = seed == 0 and not info.get("variant")
            cells.append(Cell(name, int(k), info["kind"], d, info, primary=primary))
    return cells


@dataclass
class Teacher:
    """The loaded teacher checkpoint: model, normaliser, config, meta, path."""

    model: nn.Module
    normalizer: Any
    cfg: ModelConfig
    meta: dict[str, Any]
    path: Path

    @classmethod
    def load(cls, path: str | os.PathLike) -> Teacher:
        model, normalizer, cfg, meta = load_checkpoint(path)
        return cls(model.requires_grad_(False).eval(), normalizer, cfg, meta, Path(path))


def load_student_model(directory: Path, teacher_cfg: ModelConfig) -> tuple[nn.Module, Any]:
    """``model/`` rebuilt on the teacher's architecture (as ``compress.load_stage``)."""
    model, result = pp.load_pruned(teacher_cfg.build(), Path(directory) / "model")
    return model.requires_grad_(False).eval(), result


def student_sampler(
    model: nn.Module, cfg: ModelConfig, info: dict[str, Any], nfe: int
) -> nn.Module:
    """The sampler of a student at ``nfe``: a consistency sampler with the distillation's
    resolved settings (its parameterization included), or the dmd generator's chain.

    >>> cfg = ModelConfig(n_layer=1, n_emb=16, n_head=2); m = cfg.build().eval()
    >>> info = {"kind": "dmd", "config": DistributionMatchingConfig(nfe=2).to_dict()}
    >>> student_sampler(m, cfg, info, 2).positions
    (100, 50)
    """
    schedule = cfg.schedule()
    if info["kind"] == "cd":
        d = DistillConfig.from_dict(info["config"]).resolve(schedule)
        # a student may carry sampling positions / noise scale chosen after training
        sampling = info.get("sampling") or {}
        positions = (sampling.get("positions") or {}).get(str(nfe))
        return ConsistencySampler(
            model,
            pp.get_adapter(model),
            schedule,
            None if positions else nfe,
            skip=d.skip,
            sigma_data=d.sigma_data,
            time_scale=d.time_scale,
            positions=positions,
            noise_scale=float(sampling.get("noise_scale", 1.0)),
            parameterization=d.parameterization,
            eps_alpha_min=d.eps_alpha_min,
        )
    if info["kind"] == "traj":
        tc = TrajectoryConfig.from_dict(info["config"]).resolve(schedule)
        if nfe != tc.nfe:
            raise InvalidValue("nfe", f"{tc.nfe} (the student's trained positions)", nfe)
        return DDIMSampler(
            model,
            pp.get_adapter(model),
            schedule,
            tc.nfe,
            clipped_eps=tc.clipped_eps,
            positions=list(tc.positions or ()),
        )
    dm = DistributionMatchingConfig.from_dict(info["config"]).resolve(schedule)
    positions = tuple(dm.positions or ())
    if len(positions) != nfe:
        raise InvalidValue("nfe", f"{len(positions)} (the generator's positions)", nfe)
    return GeneratorSampler(model, pp.get_adapter(model), schedule, positions)


def _simple(v: Any) -> bool:
    if v is None or isinstance(v, (bool, int, float, str)):
        return True
    return isinstance(v, (list, tuple)) and all(_simple(x) for x in v)


def sampler_key(sampler: nn.Module, normalizer: Any, states: np.ndarray, rollout: dict) -> str:
    """SHA-256 of what a rollout's scores depend on: the sampler's weights
    (:func:`~.measure.sampler_fingerprint`) and plain settings (positions, skip, ...), the
    normaliser, the states and the rollout settings.

    >>> cfg = ModelConfig(n_layer=1, n_emb=16, n_head=2); m = cfg.build().eval()
    >>> from policyprune.data import MinMaxNormalizer
    >>> nz = MinMaxNormalizer.fit({"obs": np.zeros((2, 20)), "action": np.zeros((2, 2))})
    >>> a = DDPMSampler(m, pp.get_adapter(m), cfg.schedule(), 4)
    >>> st = np.zeros((1, 5))
    >>> sampler_key(a, nz, st, {}) == sampler_key(a, nz, st + 1, {})
    False
    """
    h = hashlib.sha256(sampler_fingerprint(sampler).encode())
    # ``training`` is not a setting (ChunkPolicy switches the sampler to eval mode)
    settings = {k: v for k, v in sorted(vars(sampler).items()) if _simple(v) and k != "training"}
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    for name, t in sorted(normalizer.to_tensors().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    h.update(np.ascontiguousarray(states, np.float64).tobytes())
    h.update(json.dumps(rollout, sort_keys=True).encode())
    return h.hexdigest()


# ---- evaluation with a cache ------------------------------------------------------------------
def evaluate_cached(
    name: str,
    split: str,
    sampler: nn.Module,
    teacher: Teacher,
    states: np.ndarray,
    seeds: Sequence[int],
    cache: Path | None,
    max_steps: int = MAX_STEPS,
) -> dict[str, Any]:
    """Closed-loop scores of ``sampler`` on ``states`` for every seed, one seed at a time; with
    ``cache`` each seed is stored in ``<cache>/<name>-<split>.json`` under :func:`sampler_key`
    (a file with another key is ignored and rewritten). Returns per-seed scores and summaries.
    """
    cfg = teacher.cfg
    rollout = {
        "n_obs_steps": cfg.n_obs_steps,
        "n_action_steps": cfg.n_action_steps,
        "max_steps": max_steps,
    }
    key = sampler_key(sampler, teacher.normalizer, states, rollout)
    path = None if cache is None else Path(cache) / f"{name}-{split}.json"
    stored: dict[str, Any] = {}
    if path is not None and path.is_file():
        data = json.loads(path.read_text())
        if data.get("key") == key:
            stored = data["seeds"]
    for s in seeds:
        if str(s) in stored:
            continue
        ev = evaluate(
            lambda sd: ChunkPolicy(
                sampler, teacher.normalizer, cfg.n_obs_steps, cfg.n_action_steps, sd
            ),
            states,
            [int(s)],
            progress=False,
            max_steps=max_steps,
            n_obs_steps=cfg.n_obs_steps,
            n_action_steps=cfg.n_action_steps,
        )
        run = ev["per_seed"][0]
        stored[str(s)] = {
            "scores": [float(x) for x in run["scores"]],
            "success_rate": float(run["success_rate"]),
        }
        if path is not None:
            write_json(
                path,
                {
                    "cell": name,
                    "split": split,
                    "key": key,
                    **rollout,
                    "n_states": int(len(states)),
                    "seeds": stored,
                },
            )
    scores = np.array([stored[str(s)]["scores"] for s in seeds])  # (seeds, states)
    means = scores.mean(axis=1)
    return {
        "score": float(means.mean()),
        "std_over_seeds": float(means.std()) if len(seeds) > 1 else None,
        "success": float(np.mean([stored[str(s)]["success_rate"] for s in seeds])),
        "n_states": int(scores.shape[1]),
        "seeds": [int(s) for s in seeds],
        "per_seed_mean": [float(x) for x in means],
        "per_seed_success": [stored[str(s)]["success_rate"] for s in seeds],
        "per_seed_scores": scores.round(6).tolist(),
    }


# ---- rows -------------------------------------------------------------------------------------
def _short_curve(curve: list[dict[str, Any]], keep: int = 20) -> list[dict[str, Any]]:
    """At most ``keep`` evenly spaced points (the last kept), scores only."""
    if not curve:
        return []
    pick = sorted(set(np.linspace(0, len(curve) - 1, min(keep, len(curve))).round().astype(int)))
    out = []
    for i in pick:
        p = curve[i]
        row = {k: p[k] for k in ("step", "cpu_minutes") if k in p}
        for k, v in p.items():
            if k.startswith("nfe") and isinstance(v, dict):
                row[k] = {m: v[m] for m in ("score", "success") if m in v}
        out.append(row)
    return out


def _method(cell: Cell, depth: int) -> str:
    if cell.kind == "ddpm":
        return "DP-T"
    info = cell.info
    n, m = _scheme(info["scheme"])
    k = {"cd": "CM", "dmd": "DMD", "traj": "TRAJ"}[cell.kind]
    if info.get("variant") == "dagger":
        k += " + DAgger"
    if info["selection"] == "learned":
        return f"DP-T-D{depth}/{n}-{m} {k}"
    what = {"first": "first-N truncation", "svd": "SVD-score selection"}[info["selection"]]
    return f"DP-T-D{depth} {what} ({k})"


def make_row(
    cell: Cell,
    model: nn.Module,
    sampler: nn.Module,
    cfg: ModelConfig,
    splits: dict[str, dict[str, Any]],
    teacher_splits: dict[str, dict[str, Any]] | None,
    kept: Any = None,
) -> dict[str, Any]:
    """One table row from the per-split evaluations (``teacher_splits``: the reference's on
    the same states and seeds; ``None`` for the teacher itself)."""
    names = list(splits)
    scores = np.concatenate([np.asarray(splits[s]["per_seed_scores"]) for s in names], axis=1)
    means = scores.mean(axis=1)  # per seed, over every state of every split
    seeds = splits[names[0]]["seeds"]
    n_split = {s: splits[s]["n_states"] for s in names}
    success = sum(splits[s]["success"] * n_split[s] for s in names) / sum(n_split.values())
    info = cell.info
    cpu = info.get("cpu_minutes") or {}
    row: dict[str, Any] = {
        "cell": cell.name,
        "method": _method(cell, getattr(model, "n_layer", None) or 0),
        "group": "main"
        if cell.kind == "ddpm" or info.get("selection") == "learned"
        else "ablation",
        "depth": int(getattr(model, "n_layer", 0)),
        "params_m": params_m(model),
        "nfe": cell.nfe,
        "gflops": gflops(sampler, cfg),
        "latency_ms": None,
        "latency_extrapolated_from_nfe": None,
        "score": float(means.mean()),
        "score_std": float(means.std()) if len(seeds) > 1 else float(scores.std()),
        "std_kind": "seeds" if len(seeds) > 1 else "states",
        "std_over_states": float(scores.std()),
        "success_rate": float(success),
        "n_states": int(scores.shape[1]),
        "seeds": seeds,
        "sampler": {"ddpm": "ddpm", "cd": "cm", "dmd": "dmd", "traj": "ddim"}[cell.kind],
        "selection": info.get("selection"),
        "scheme": info.get("scheme"),
        "kept": kept,
        "splits": {
            s: {
                "score": splits[s]["score"],
                "std_over_seeds": splits[s]["std_over_seeds"],
                "success": splits[s]["success"],
                "n_states": n_split[s],
                "per_seed_mean": splits[s]["per_seed_mean"],
                "per_seed_scores": splits[s]["per_seed_scores"],
            }
            for s in names
        },
        "recipe": info.get("recipe"),
        "kind": cell.kind if cell.kind != "ddpm" else None,
        "training_seed": info.get("training_seed"),
        "primary_training_seed": cell.primary,
        # a trajectory student's shared teacher-trajectory bank is counted in full in each
        "cpu_minutes": sum(float(cpu.get(k) or 0.0) for k in _CPU_PARTS) if cpu else None,
        "cpu_minutes_parts": {k: cpu.get(k) for k in _CPU_PARTS if k in cpu} if cpu else None,
        "distill_steps": info.get("steps"),
        "curve": _short_curve(info.get("curve") or []),
        "student": None if cell.student_dir is None else _rel(cell.student_dir),
    }
    if teacher_splits is None:
        row.update(retention=1.0, retention_ci95=[1.0, 1.0], bootstrap=None)
    else:
        t = np.concatenate([np.asarray(teacher_splits[s]["per_seed_scores"]) for s in names], 1)
        b = bootstrap_retention(scores, t)
        row.update(retention=b["retention"], retention_ci95=b["ci95"], bootstrap=b)
    return row


def _rel(p: Path) -> str:
    p = Path(p).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(p)


# ---- targets ----------------------------------------------------------------------------------
def _best(rows: list[dict[str, Any]], selection: str, scheme: str, nfe: int) -> dict | None:
    """The best distilled row of ``selection`` at ``scheme`` x ``nfe`` (primary training seed:
    a second seed's row is reported next to it, not picked)."""
    cands = [
        r
        for r in rows
        if r.get("kind") in _METHOD
        and r["selection"] == selection
        and r["scheme"] == scheme
        and r["nfe"] == nfe
        and r.get("primary_training_seed", True)
    ]
    return max(cands, key=lambda r: r["score"]) if cands else None


def check_targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's targets on the rows; ``status`` ``met`` / ``missed`` / ``missing`` (no row:
    ``met`` is ``None``).

    >>> [t["status"] for t in check_targets([])]
    ['missing', 'missing', 'missing', 'missing', 'missing', 'missing']
    """
    out: list[dict[str, Any]] = []
    for label, scheme, nfe, minimum in RETENTION_TARGETS:
        r = _best(rows, "learned", scheme, nfe)
        t: dict[str, Any] = {"target": label, "scheme": scheme, "nfe": nfe, "minimum": minimum}
        if r is None or r.get("retention") is None:
            out.append(
                {
                    **t,
                    "cell": None,
                    "measured": None,
                    "ci95": None,
                    "met": None,
                    "status": "missing",
                }
            )
            continue
        ret, ci = r["retention"], r.get("retention_ci95")
        others = [
            {"cell": o["cell"], "retention": o["retention"], "ci95": o.get("retention_ci95")}
            for o in rows
            if o["cell"].split("@")[0] == r["cell"] and o["cell"] != r["cell"]
        ]
        met = bool(ret >= minimum)
        out.append(
            {
                **t,
                "cell": r["cell"],
                "measured": ret,
                "measured_pct": f"{100 * ret:.1f} %",
                "ci95": ci,
                "ci_lower_above_minimum": None if ci is None else bool(ci[0] >= minimum),
                "gap_pct_points": 100 * (ret - minimum),
                "met": met,
                "status": "met" if met else "missed",
                "other_training_seeds": others,
            }
        )
    for depth, scheme in ORDER_TARGETS:
        label = f"{depth}: learned gates >= SVD-only >= first-N (NFE 4, within seed noise)"
        rs = [_best(rows, sel, scheme, 4) for sel in ("learned", "svd", "first")]
        if any(r is None for r in rs):
            out.append(
                {
                    "target": label,
                    "cells": [r and r["cell"] for r in rs],
                    "measured": None,
                    "met": None,
                    "status": "missing",
                }
            )
            continue
        broken = [(a, b) for a, b in zip(rs, rs[1:]) if a["score"] < b["score"]]
        noise = all(b["score"] - a["score"] < a["score_std"] + b["score_std"] for a, b in broken)
        met = not broken or noise
        out.append(
            {
                "target": label,
                "cells": [r["cell"] for r in rs],
                "measured": " vs ".join(f"{r['score']:.3f}" for r in rs),
                "met": met,
                "status": "met" if met else "missed",
                "strict_order": not broken,
                "within_noise": bool(broken) and noise,
                "broken": [
                    f"{a['cell']} < {b['cell']} by {b['score'] - a['score']:.3f} "
                    f"(seed stds {a['score_std']:.3f} + {b['score_std']:.3f})"
                    for a, b in broken
                ],
            }
        )
    students = {}
    for r in rows:
        if r.get("kind") in _METHOD and r.get("cpu_minutes") is not None:
            students[r["student"]] = (r["cell"], r["cpu_minutes"])
    label = f"each student costs <= {BUDGET_CPU_MINUTES:g} core-minutes (stage 1 + distillation)"
    if not students:
        out.append({"target": label, "measured": None, "met": None, "status": "missing"})
    else:
        over = {c: m for c, m in students.values() if m > BUDGET_CPU_MINUTES}
        worst = max(m for _, m in students.values())
        out.append(
            {
                "target": label,
                "measured": worst,
                "measured_pct": f"max {worst:.1f} core-minutes over {len(students)} student(s)",
                "over_budget": over,
                "met": not over,
                "status": "met" if not over else "missed",
            }
        )
    return out


# ---- the teacher-sampler audit ----------------------------------------------------------------
def teacher_samplers_section(path: str | os.PathLike = TEACHER_SAMPLERS) -> dict[str, Any] | None:
    """``results/teacher_samplers.json`` summarised: each row's score, std over seeds and its
    paired ratio to the audit's own DDPM-100 row; ``None`` when the file is absent.

    >>> teacher_samplers_section("/nonexistent") is None
    True
    """
    from .teacher_samplers import paired_ratio

    path = Path(path)
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    ref = next((r for r in data["rows"] if r["row"] == "ddpm-100" and r["seeds"]), None)
    rows = []
    for r in data["rows"]:
        if not r.get("seeds"):
            continue
        ratio, n = paired_ratio(r, ref) if ref else (None, 0)
        rows.append(
            {
                "row": r["row"],
                "label": r["label"],
                "nfe": r["nfe"],
                "deterministic": r["deterministic"],
                "mean_score": r["mean_score"],
                "std_over_seeds": r["std_over_seeds"],
                "success_rate": r.get("success_rate"),
                "seeds": r["seeds"],
                "retention_vs_ddpm100": ratio if n else None,
                "paired_seeds": n,
            }
        )
    return {
        "file": _rel(path),
        "command": data.get("command"),
        "teacher_step": (data.get("teacher") or {}).get("step"),
        "n_states": data.get("n_states"),
        "states_file": data.get("states_file"),
        "summary": data.get("summary"),
        "rows": rows,
    }


# ---- latency ----------------------------------------------------------------------------------
def measure_latency(
    samplers: dict[str, tuple[nn.Module, int]], onnx_dir: Path, cap: int = LATENCY_GRAPH_NFE
) -> dict[str, Any]:
    """Every sampler exported (``measure.export_sampler``) and timed in one ONNX Runtime
    process, round-robin, one thread. ``samplers``: cell -> (sampler at at most ``cap``
    steps, the row's NFE); a shorter graph's time is scaled to the row's NFE."""
    graphs, how, cells = {}, {}, {}
    for name, (sampler, _nfe) in samplers.items():
        path = Path(onnx_dir) / f"{name}-nfe{sampler.nfe}.onnx"
        try:
            how[name] = export_sampler(sampler, path)
        except Exception as err:  # one graph that fails to export must not lose the others
            cells[name] = {"median_ms": None, "error": f"{type(err).__name__}: {err}"}
            continue
        graphs[name] = path
    timings = ort_latency_ms(graphs, rounds=max(1, LATENCY_REPEATS // LATENCY_PER_ROUND))
    for name, (sampler, nfe) in samplers.items():
        if name not in graphs:
            continue
        row = {**timings[name], **how[name]}
        if sampler.nfe != nfe:
            f = nfe / sampler.nfe
            row.update(
                median_ms=row["median_ms"] * f,
                p10_ms=row["p10_ms"] * f,
                p90_ms=row["p90_ms"] * f,
                extrapolated_from_nfe=sampler.nfe,
            )
        cells[name] = row
    return {
        "backend": "onnxruntime CPUExecutionProvider, batch 1, 1 intra-op thread, all rows "
        "timed round-robin in one process",
        "machine": machine_info(),
        "measured_at": _now(),
        "cells": cells,
    }


# ---- the table --------------------------------------------------------------------------------
def load_states(
    states_file: str | os.PathLike, splits: Sequence[str], n_states: int | None = None
) -> dict[str, np.ndarray]:
    """``{split: (S, 5) states}`` (the first ``n_states`` of each split when given).

    >>> {k: v.shape for k, v in load_states(STATES_FILE, ["held_out"], 3).items()}
    {'held_out': (3, 5)}
    """
    for s in splits:
        check_choice("split", s, SPLITS)
    if n_states is not None:
        check_int("n_states", n_states, low=1)
    return {s: load_eval_states(states_file, s)[:n_states] for s in splits}


def score_table(
    students: Sequence[str | os.PathLike],
    teacher_dir: str | os.PathLike = TEACHER,
    splits: Sequence[str] = SPLITS,
    seeds: Sequence[int] = (0, 1, 2),
    out: str | os.PathLike | None = DEFAULT_OUT,
    cache: str | os.PathLike | None = DEFAULT_CACHE,
    states_file: str | os.PathLike = STATES_FILE,
    n_states: int | None = None,
    threads: int = 1,
    latency: bool = True,
    max_steps: int = MAX_STEPS,
    teacher_samplers: str | os.PathLike = TEACHER_SAMPLERS,
    command: str | None = None,
) -> dict[str, Any]:
    """Score the teacher and every student; write ``pusht_table2.json`` / ``.md`` into ``out``
    (``None``: write nothing) and return the JSON's content."""
    if not seeds:
        raise InvalidValue("seeds", "at least one evaluation seed", "[]")
    started, load_start = _now(), os.getloadavg()[0]
    states = load_states(states_file, splits, n_states)
    teacher = Teacher.load(teacher_dir)
    cells = plan_cells(find_students(students))
    for cell in cells[1:]:  # refused before any rollout
        _check_teacher(cell, teacher)
    cache_dir = None if cache is None else Path(cache)
    rows, evals, timed = [], {}, {}
    with torch_threads(threads):
        for cell in cells:
            model, kept = teacher.model, None
            if cell.student_dir is not None:
                model, result = load_student_model(cell.student_dir, teacher.cfg)
                kept = result.kept
                sampler = student_sampler(model, teacher.cfg, cell.info, cell.nfe)
            else:
                sampler = DDPMSampler(model, pp.get_adapter(model), teacher.cfg.schedule(), 100)
            evals[cell.name] = {
                s: evaluate_cached(cell.name, s, sampler, teacher, st, seeds, cache_dir, max_steps)
                for s, st in states.items()
            }
            ref = None if cell.student_dir is None else evals[TEACHER_CELL]
            rows.append(make_row(cell, model, sampler, teacher.cfg, evals[cell.name], ref, kept))
            _log(
                f"{cell.name}: score {rows[-1]['score']:.3f}, retention "
                f"{rows[-1]['retention'] if rows[-1]['retention'] is not None else float('nan'):.3f}"
            )
            if latency:
                timed_sampler = sampler
                if cell.nfe > LATENCY_GRAPH_NFE:
                    timed_sampler = DDPMSampler(
                        model, pp.get_adapter(model), teacher.cfg.schedule(), LATENCY_GRAPH_NFE
                    )
                timed[cell.name] = (timed_sampler, cell.nfe)
        lat = None
        if latency:
            onnx_dir = (cache_dir.parent if cache_dir is not None else Path(out or ".")) / "onnx"
            lat = measure_latency(timed, onnx_dir)
            for r in rows:
                c = lat["cells"][r["cell"]]
                r["latency_ms"] = c.get("median_ms")
                r["latency_extrapolated_from_nfe"] = c.get("extrapolated_from_nfe")
    rows.sort(key=_row_order)
    state_sets = _declared_sets(states_file, states)
    header = {
        "command": command,
        "started": started,
        "finished": _now(),
        "machine": machine_info(),
        "load_avg_1m_start": load_start,
        "load_avg_1m_end": os.getloadavg()[0],
        "teacher": {
            "path": _rel(teacher.path),
            "step": teacher.meta.get("step"),
            "model": teacher.cfg.to_dict(),
            "train_minutes": teacher.meta.get("train_minutes"),
        },
        "states_file": _rel(Path(states_file)),
        "state_sets": state_sets,
        "splits": list(states),
        "seeds": [int(s) for s in seeds],
        "threads": threads,
        "max_steps": max_steps,
        "retention": "student mean score / the teacher's DDPM-100 mean score on the same states "
        f"and seeds; 95 % interval: paired bootstrap over states ({N_RESAMPLES} resamples, "
        f"seed {BOOTSTRAP_SEED})",
        "cache": None if cache_dir is None else _rel(cache_dir),
    }
    audit = teacher_samplers_section(teacher_samplers)
    if audit is not None:  # the audit is read, not re-run: say whether it is this teacher
        audit["same_teacher_step_as_table"] = audit["teacher_step"] == teacher.meta.get("step")
    data = {
        "rows": rows,
        "targets": check_targets(rows),
        "teacher_samplers": audit,
        "header": header,
        "latency": lat,
        "students": [
            {k: v for k, v in c.info.items() if k != "curve"}
            | {"folder": _rel(d), "cells": [x.name for x in cells if x.student_dir == d]}
            for d, c in {c.student_dir: c for c in cells if c.student_dir is not None}.items()
        ],
    }
    if out is not None:
        out = Path(out)
        write_json(out / "pusht_table2.json", data)
        text = markdown(data)
        atomic_write(out / "pusht_table2.md", lambda p: Path(p).write_text(text))
    return data


def _row_order(r: dict[str, Any]) -> tuple:
    """Main rows (the teacher first, then deeper students first), then the ablations; within
    a student: seed 0 before other seeds, NFE descending."""
    return (
        r["group"] != "main",
        r["cell"] != TEACHER_CELL,
        -r["depth"],
        str(r["scheme"]),
        str(r["selection"]),
        str(r["kind"]),
        r["training_seed"] or 0,
        -r["nfe"],
    )


def _check_teacher(cell: Cell, teacher: Teacher) -> None:
    """A student distilled from another teacher step is scored against the wrong reference."""
    step = (cell.info.get("teacher") or {}).get("step")
    if step is not None and teacher.meta.get("step") is not None and step != teacher.meta["step"]:
        raise InvalidValue(
            f"{cell.student_dir}/student.json: teacher.step",
            f"the scored teacher's step {teacher.meta['step']} (--teacher {teacher.path})",
            step,
        )


def _declared_sets(states_file: Any, states: dict[str, np.ndarray]) -> dict[str, Any]:
    raw = json.loads(Path(states_file).read_text())
    out = {}
    for s, st in states.items():
        seeds = raw.get(f"{s}_seeds")
        out[s] = {
            "description": STATE_SETS[s],
            "n_states": int(len(st)),
            "source_seeds": None if seeds is None else seeds[: len(st)],
        }
    return out


# ---- markdown ---------------------------------------------------------------------------------
def _f(v: Any, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def markdown(data: dict[str, Any]) -> str:
    """The JSON as a readable table, targets and the teacher-sampler summary."""
    h = data["header"]
    lines = [
        "# Push-T Table 2 (issue #15): compressed students vs the DP-T teacher",
        "",
        f"- **command**: `{h['command']}`",
        f"- **measured (UTC)**: {h['started']} to {h['finished']}; load average (1 min) "
        f"{h['load_avg_1m_start']:.2f} at the start, {h['load_avg_1m_end']:.2f} at the end",
        f"- **machine**: {json.dumps(h['machine'])}",
        f"- **teacher**: `{h['teacher']['path']}`, step {h['teacher']['step']}",
        f"- **states** (`{h['states_file']}`): "
        + "; ".join(
            f"{s}: {v['n_states']} x {v['description']}" for s, v in h["state_sets"].items()
        ),
        f"- **seeds**: {h['seeds']}; torch threads {h['threads']}; at most {h['max_steps']} "
        "env steps",
        f"- **retention**: {h['retention']}",
        "",
        "| cell | method | depth | NFE | score ± std | "
        + " | ".join(f"{s}" for s in h["splits"])
        + " | retention [95 % CI] | success | core-min | "
        "latency (ms) |",
        "|---|---|---:|---:|---:|" + "---:|" * len(h["splits"]) + "---|---:|---:|---:|",
    ]
    for r in data["rows"]:
        ci = r.get("retention_ci95")
        ret = "—" if r["retention"] is None else f"{100 * r['retention']:.1f} %"
        if ci:
            ret += f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]"
        lat = _f(r["latency_ms"], ".2f")
        if r.get("latency_extrapolated_from_nfe"):
            lat = "≈" + lat
        lines.append(
            f"| `{r['cell']}` | {r['method']} | {r['depth']} | {r['nfe']} | "
            f"{r['score']:.3f} ± {r['score_std']:.3f} | "
            + " | ".join(f"{r['splits'][s]['score']:.3f}" for s in h["splits"])
            + f" | {ret} | {r['success_rate']:.2f} | {_f(r['cpu_minutes'], '.1f')} | {lat} |"
        )
    lines += [
        "",
        "## Targets",
        "",
        "| target | cell(s) | measured | 95 % CI | status |",
        "|---|---|---|---|---|",
    ]
    for t in data["targets"]:
        cells = t.get("cell") or ", ".join(c or "—" for c in t.get("cells") or []) or "—"
        ci = t.get("ci95")
        ci_s = "—" if not ci else f"[{100 * ci[0]:.1f}, {100 * ci[1]:.1f}] %"
        meas = t.get("measured_pct") or (
            t["measured"] if isinstance(t["measured"], str) else _f(t["measured"], ".3f")
        )
        status = {"met": "met", "missed": "**missed**", "missing": "missing (no row)"}[t["status"]]
        if "gap_pct_points" in t and t["status"] == "missed":
            status += f" by {-t['gap_pct_points']:.1f} points"
        if t.get("broken"):
            status += ": " + "; ".join(t["broken"])
        lines.append(f"| {t['target']} | {cells} | {meas} | {ci_s} | {status} |")
    ts = data.get("teacher_samplers")
    if ts:
        lines += [
            "",
            "## Teacher samplers (`" + ts["file"] + "`)",
            "",
            f"Command: `{ts['command']}`; teacher step {ts['teacher_step']}"
            + (
                ""
                if ts.get("same_teacher_step_as_table", True)
                else " (**not the table's teacher step**)"
            )
            + ", "
            f"{ts['n_states']} test states; 'vs DDPM-100' is paired with the audit's own "
            "DDPM-100 row on the seeds both measured.",
            "",
            "| row | sampler | NFE | deterministic | score | std over seeds | seeds | vs DDPM-100 |",
            "|---|---|---:|---|---:|---:|---|---:|",
        ]
        for r in ts["rows"]:
            rel = r["retention_vs_ddpm100"]
            lines.append(
                f"| `{r['row']}` | {r['label']} | {r['nfe']} | {r['deterministic']} | "
                f"{r['mean_score']:.3f} | "
                f"{_f(r['std_over_seeds'] if len(r['seeds']) > 1 else None, '.3f')} | "
                f"{r['seeds']} | "
                + ("—" if rel is None else f"{100 * rel:.1f} % ({r['paired_seeds']} seeds)")
                + " |"
            )
    lines += [
        "",
        "Score: per episode the max of clip(coverage / 0.95, 0, 1) (Diffusion Policy protocol); "
        "mean over every state of every split per seed, then over seeds; ± is the std over seeds "
        "of those per-seed means (over states when there is one seed). Core-min: stage 1 (pruning + fine-tune) + distillation, wall "
        "minutes x threads, learning-curve evaluations not counted. Latency: whole sampler in "
        "ONNX Runtime, CPU, batch 1, one thread, all rows timed round-robin in one process; ≈: "
        f"timed as its {LATENCY_GRAPH_NFE}-step graph and scaled.",
        "",
    ]
    return "\n".join(lines)


# ---- re-score one model -----------------------------------------------------------------------
def rescore(
    model_dir: str | os.PathLike,
    splits: Sequence[str] = SPLITS,
    seeds: Sequence[int] = (0, 1, 2),
    nfe: int | None = None,
    sampler: str = "ddpm-100",
    teacher_dir: str | os.PathLike = TEACHER,
    states_file: str | os.PathLike = STATES_FILE,
    n_states: int | None = None,
    threads: int = 1,
    max_steps: int = MAX_STEPS,
    cache: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Per-split score / std over seeds / success of one committed model: a teacher checkpoint
    (``config.json`` + ``model.safetensors``; ``sampler`` a row name of
    :mod:`.teacher_samplers`, e.g. ``ddpm-100`` or ``ddim-10-clipeps``) or a student folder (at
    ``nfe``, default every NFE it was trained for; its normaliser is ``teacher_dir``'s).
    Cells are named as in the table (``teacher-ddpm100``, ``lightdp-4-8-cm4``), so with the
    table's ``cache`` a rescore fills (or reads) the table's cache."""
    from .teacher_samplers import ROWS

    if not seeds:
        raise InvalidValue("seeds", "at least one evaluation seed", "[]")
    states = load_states(states_file, splits, n_states)
    d = Path(model_dir)
    plan: list[tuple[str, nn.Module, Teacher]] = []
    if (d / "student.json").is_file():
        teacher = Teacher.load(teacher_dir)
        info = load_student_info(d)
        nfes = info["nfes"] if nfe is None else [nfe]
        if nfe is not None and nfe not in info["nfes"] and info["kind"] in ("dmd", "traj"):
            raise InvalidValue("--nfe", f"one of {info['nfes']} (a {info['kind']} student)", nfe)
        cell = Cell("student", 0, info["kind"], d, info)
        _check_teacher(cell, teacher)
        model, _ = load_student_model(d, teacher.cfg)
        for k in nfes:
            seed = int(info["training_seed"])
            name = cell_name(
                info["selection"],
                info["scheme"],
                info["kind"],
                k,
                None if seed == 0 else seed,
                info.get("variant"),
            )
            plan.append((name, student_sampler(model, teacher.cfg, info, k), teacher))
    elif (d / "config.json").is_file() and (d / "model.safetensors").is_file():
        teacher = Teacher.load(d)
        rows = {r.name: r for r in ROWS}
        if sampler not in rows:
            raise InvalidValue("--sampler", f"one of {sorted(rows)}", repr(sampler))
        # named like the table's cells (teacher-ddpm100): with the table's --cache, a rescore
        # of the teacher fills the table's cache
        name = "teacher-" + sampler.replace("-", "", 1)
        plan.append((name, rows[sampler].sampler(teacher.model, teacher.cfg.schedule()), teacher))
    else:
        raise InvalidValue(
            "--model",
            "a student folder (student.json + model/) or a teacher checkpoint (config.json + "
            "model.safetensors)",
            repr(str(d)),
        )
    out: dict[str, Any] = {"model": _rel(d), "seeds": [int(s) for s in seeds], "cells": {}}
    with torch_threads(threads):
        for name, smp, t in plan:
            res = {
                s: evaluate_cached(
                    name, s, smp, t, st, seeds, None if cache is None else Path(cache), max_steps
                )
                for s, st in states.items()
            }
            out["cells"][name] = {
                s: {
                    k: v[k]
                    for k in (
                        "score",
                        "std_over_seeds",
                        "success",
                        "n_states",
                        "per_seed_mean",
                        "per_seed_scores",
                    )
                }
                for s, v in res.items()
            }
    return out


# ---- CLI --------------------------------------------------------------------------------------
def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--teacher", type=Path, default=TEACHER)
    p.add_argument("--splits", nargs="+", choices=SPLITS, default=list(SPLITS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--states-file", type=Path, default=STATES_FILE)
    p.add_argument("--states", type=int, default=None, help="first N states of each split")
    p.add_argument("--max-steps", type=int, default=MAX_STEPS)


def _validate(p: argparse.ArgumentParser, a: argparse.Namespace) -> None:
    if len(set(a.splits)) != len(a.splits):
        p.error(f"--splits: each split at most once, got {a.splits}")
    if any(s < 0 for s in a.seeds) or len(set(a.seeds)) != len(a.seeds):
        p.error(f"--seeds: distinct ints >= 0, got {a.seeds}")
    if a.threads < 1:
        p.error(f"--threads: an int >= 1, got {a.threads}")
    if a.states is not None and a.states < 1:
        p.error(f"--states: an int >= 1, got {a.states}")
    if a.max_steps < 1:
        p.error(f"--max-steps: an int >= 1, got {a.max_steps}")
    if not a.states_file.is_file():
        p.error(f"--states-file: no such file: {a.states_file}")
    if not (a.teacher / "config.json").is_file() or not (a.teacher / "model.safetensors").is_file():
        p.error(
            f"--teacher: not a teacher checkpoint (config.json + model.safetensors): {a.teacher}"
        )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = "python -m benchmarks.pusht.table2 " + shlex.join(argv)
    if argv and argv[0] == "rescore":
        p = argparse.ArgumentParser(
            prog="python -m benchmarks.pusht.table2 rescore",
            description="Re-score one committed model on any states and seeds (JSON on stdout)",
        )
        p.add_argument("--model", type=Path, required=True)
        p.add_argument("--nfe", type=int, default=None)
        p.add_argument("--sampler", default="ddpm-100", help="a teacher's sampler row")
        p.add_argument("--cache", type=Path, default=None)
        _common(p)
        a = p.parse_args(argv[1:])
        if not a.model.is_dir():
            p.error(f"--model: no such directory: {a.model}")
        if a.nfe is not None and a.nfe < 1:
            p.error(f"--nfe: an int >= 1, got {a.nfe}")
        if (a.model / "config.json").is_file() and not (a.model / "student.json").is_file():
            a.teacher = a.model  # a teacher is its own normaliser's source
        _validate(p, a)
        torch.set_num_threads(a.threads)
        res = rescore(
            a.model,
            a.splits,
            a.seeds,
            a.nfe,
            a.sampler,
            a.teacher,
            a.states_file,
            a.states,
            a.threads,
            a.max_steps,
            a.cache,
        )
        res["command"] = command
        print(json.dumps(res, indent=2))
        return res
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.pusht.table2",
        description="Score trained students + the teacher into pusht_table2.json / .md",
    )
    p.add_argument("--students", type=Path, nargs="+", required=True)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE)
    p.add_argument("--no-latency", action="store_true")
    p.add_argument("--teacher-samplers", type=Path, default=TEACHER_SAMPLERS)
    _common(p)
    a = p.parse_args(argv)
    for d in a.students:
        if not d.is_dir():
            p.error(f"--students: no such directory: {d}")
    if not find_students(a.students):
        p.error(f"--students: no student folder (student.json + model/) in {a.students}")
    _validate(p, a)
    torch.set_num_threads(a.threads)
    data = score_table(
        a.students,
        a.teacher,
        a.splits,
        a.seeds,
        a.out,
        a.cache,
        a.states_file,
        a.states,
        a.threads,
        not a.no_latency,
        a.max_steps,
        a.teacher_samplers,
        command,
    )
    print(f"wrote {a.out / 'pusht_table2.json'} and .md ({len(data['rows'])} rows)")
    return data


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _log(msg: str) -> None:
    print(f"[{_now()}] {msg}", flush=True)


__all__ = [
    "bootstrap_retention",
    "cell_name",
    "check_targets",
    "evaluate_cached",
    "find_students",
    "load_student_info",
    "main",
    "markdown",
    "plan_cells",
    "rescore",
    "sampler_key",
    "score_table",
    "student_sampler",
    "teacher_samplers_section",
]

if __name__ == "__main__":
    main()
