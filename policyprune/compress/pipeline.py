"""One call from a trained diffusion policy to a deployed few-step student.

:func:`compress` runs the whole pipeline on the user's teacher and training windows, every stage
resumable and every artefact in one output folder:

1. **prune** (:func:`policyprune.prune_and_finetune`): Gumbel-softmax gates over the N:M keep
   masks trained jointly with the weights (``prune_steps``), the physical cut (checked: pruned ==
   hard-gated) and a fine-tune of the cut model (``finetune_steps``) with the teacher's own
   denoising loss -> ``pruned/`` (:func:`policyprune.save_pruned`);
2. **bank** (:func:`policyprune.distill.bank.build_bank`): the teacher's deterministic ODE
   (DPM-Solver++(2M)-20, epsilon from the clipped x0) from fresh noise for ``bank_passes``
   passes over the windows -> ``work/bank/``;
3. **distill** (:class:`policyprune.distill.TrajectoryDistiller`): the cut model's own
   ``nfe``-step DDIM sampler regressed onto those trajectories (``distill_steps``) ->
   ``student/`` (self-describing: model spec, schedule, sampler settings);
4. **export** (:func:`policyprune.export`): the student's sampler as one ONNX graph, parity
   checked -> ``student.onnx``;
5. **report**: open-loop fidelity on held-out windows (:mod:`.fidelity`) -> ``report/``.

Step counts are fixed up front in ``plan.json`` (from explicit counts, or from ``minutes`` and a
measured throughput), so a killed run resumes from its checkpoints to the numbers an
uninterrupted run gives (every stage checkpoints through :func:`policyprune.train.fit`, the bank
by chunks). The teacher is never modified.

Example (a tiny random policy; ``benchmarks`` and ``tests/test_compress.py`` run real ones):
    >>> import tempfile, torch
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> _ = torch.manual_seed(0)
    >>> teacher = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> class Windows:
    ...     def __len__(self): return 32
    ...     def batch(self, i):
    ...         g = torch.Generator().manual_seed(int(i[0]))
    ...         return {"action": torch.rand(len(i), 8, 2, generator=g) * 2 - 1,
    ...                 "cond": {"cond": torch.randn(len(i), 2, 4, generator=g)}}
    >>> cfg = CompressConfig(scheme="1:2", nfe=2, prune_steps=2, finetune_steps=1,
    ...     distill_steps=2, batch_size=8, bank_passes=1, teacher_nfe=10, fidelity_windows=8)
    >>> out = compress(teacher, DiscreteSchedule.make(100, clip_sample=1.0), Windows(),
    ...     tempfile.mkdtemp() + "/student", cfg, val_windows=Windows(), export_onnx=False)
    >>> len(out.kept["decoder"]), out.sampler["positions"]
    (1, [90, 40])
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ..adapter import Adapter, get_adapter
from ..atomic import atomic_path
from ..errors import InvalidType, InvalidValue, check_int, check_real, check_type
from ..sampling.schedules import DiscreteSchedule

FORMAT = "policyprune.compress/1"


@dataclass(frozen=True)
class CompressConfig:
    """What :func:`compress` does (validated on construction).

    Args:
        scheme: the N:M depth scheme (e.g. ``"4:8"``: keep 4 of every 8 blocks).
        nfe: the student's network calls per action chunk.
        prune_steps, finetune_steps: gate training and cut-model fine-tune steps.
        distill_steps: trajectory-distillation steps.
        minutes: when set, the three step counts are scaled so the whole run is predicted to
            take about this long on this machine (measured at the start, written to
            ``plan.json``); their ratio is kept.
        batch_size: windows per step (every stage).
        lr: prune / fine-tune learning rate (AdamW); ``distill_lr``: distillation's.
        bank_passes: passes over the windows in the teacher-trajectory bank.
        teacher_nfe: steps of the teacher's DPM-Solver++(2M) target.
        seed: seed of everything random (gates, noise, batches).
        fidelity_windows: held-out windows in the open-loop report (at most).

    >>> CompressConfig(scheme="4:8", nfe=0)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: nfe: expected an int >= 1, got 0
    """

    scheme: str = "4:8"
    nfe: int = 4
    prune_steps: int = 1000
    finetune_steps: int = 6500
    distill_steps: int = 4000
    minutes: float | None = None
    batch_size: int = 64
    lr: float = 3e-4
    distill_lr: float = 3e-4
    bank_passes: int = 2
    teacher_nfe: int = 20
    seed: int = 0
    fidelity_windows: int = 256

    def __post_init__(self) -> None:
        from ..prune import PruneConfig

        check_type("scheme", self.scheme, str, "an N:M string such as '4:8'")
        PruneConfig(scheme=self.scheme)  # validates it (field, expected, got)
        check_int("nfe", self.nfe, low=1)
        check_int("prune_steps", self.prune_steps, low=1)
        check_int("finetune_steps", self.finetune_steps, low=0)
        check_int("distill_steps", self.distill_steps, low=1)
        check_real("minutes", self.minutes, low=0, low_open=True, optional=True)
        check_int("batch_size", self.batch_size, low=1)
        check_real("lr", self.lr, low=0, low_open=True)
        check_real("distill_lr", self.distill_lr, low=0, low_open=True)
        check_int("bank_passes", self.bank_passes, low=1)
        check_int("teacher_nfe", self.teacher_nfe, low=2)
        check_int("seed", self.seed, low=0)
        check_int("fidelity_windows", self.fidelity_windows, low=1)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class CompressResult:
    """What :func:`compress` wrote (paths relative to nothing: absolute) and measured."""

    out: Path
    student_dir: Path
    onnx: Path | None
    kept: dict[str, list[int]]
    sampler: dict[str, Any]
    plan: dict[str, Any]
    fidelity: dict[str, Any]
    seconds: dict[str, float] = field(default_factory=dict)


def student_positions(schedule: DiscreteSchedule, nfe: int, teacher_nfe: int) -> list[int]:
    """The student's positions: :func:`policyprune.distill.trajectory.default_positions` on the
    teacher's ``teacher_nfe``-point grid.

    >>> student_positions(DiscreteSchedule.make(100), 4, 20)
    [95, 70, 45, 20]
    """
    from ..distill import TrajectoryConfig

    resolved = TrajectoryConfig(nfe=nfe, teacher_nfe=teacher_nfe).resolve(schedule)
    return list(resolved.positions or ())


def denoising_loss(
    adapter: Adapter, schedule: DiscreteSchedule
) -> Callable[[nn.Module, Any], Tensor]:
    """The teacher's own training loss ``loss(model, batch)``: noise the batch's actions at a
    uniform random timestep and regress the schedule's target (epsilon / x0 / v); global torch
    RNG (checkpointed by :func:`policyprune.train.fit`)."""

    def loss(model: nn.Module, batch: Mapping[str, Any]) -> Tensor:
        x0, cond = batch["action"], batch["cond"]
        n = torch.randint(1, schedule.num_steps + 1, (x0.shape[0],), device=x0.device)
        eps = torch.randn_like(x0)
        x_t = schedule.add_noise(x0, eps, n)
        out = adapter.denoise(model, x_t, schedule.t_model(n, device=x0.device), cond)
        if schedule.prediction_type == "epsilon":
            target = eps
        elif schedule.prediction_type == "sample":
            target = x0
        else:
            a, b = schedule._noise_coeffs(n, x0)
            target = a * eps - b * x0
        return (out - target).pow(2).mean()

    return loss


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(data, indent=2, default=str))


def _plan(config: CompressConfig, measure: Callable[[], dict[str, float]] | None) -> dict[str, Any]:
    steps = {
        "prune_steps": config.prune_steps,
        "finetune_steps": config.finetune_steps,
        "distill_steps": config.distill_steps,
    }
    plan: dict[str, Any] = {"format": FORMAT, "config": config.to_dict(), **steps}
    if config.minutes is not None and measure is not None:
        cost = measure()  # seconds per prune step, distill step, bank window
        fixed = cost["bank_window"] * cost["windows"] * config.bank_passes
        per_unit = (
            cost["prune_step"] * (config.prune_steps + config.finetune_steps)
            + cost["distill_step"] * config.distill_steps
        )
        budget = config.minutes * 60 - fixed
        if budget <= 0:
            raise InvalidValue(
                "minutes",
                f"more than the {fixed / 60:.1f} minutes the teacher-trajectory bank alone takes "
                f"here (lower bank_passes)",
                config.minutes,
            )
        scale = budget / per_unit
        for k, v in steps.items():
            plan[k] = max(1 if k != "finetune_steps" else 0, math.floor(v * scale))
        plan["measured"] = {**cost, "scale": scale}
    return plan


def compress(
    teacher: nn.Module,
    schedule: DiscreteSchedule,
    windows: Any,
    out: str | os.PathLike,
    config: CompressConfig | None = None,
    *,
    val_windows: Any | None = None,
    adapter: Adapter | None = None,
    export_onnx: bool = True,
    unnormalize_action: Callable[[Tensor], Tensor] | None = None,
    log: Callable[[str], None] | None = None,
    progress: bool = False,
) -> CompressResult:
    """Compress ``teacher`` into ``out`` (module docstring); resumes what ``out`` holds.

    Args:
        teacher: the trained policy (not modified; its copy is pruned).
        schedule: its :class:`DiscreteSchedule`.
        windows: training windows: ``len`` and ``batch(index) -> {"action", "cond"}``
            (:class:`~policyprune.compress.windows.Windows`).
        out: the output folder.
        config: :class:`CompressConfig`.
        val_windows: held-out windows for the fidelity report (default: ``windows``).
        adapter: the family adapter (default: looked up).
        export_onnx: write ``student.onnx`` (needs onnx / onnxruntime).
        unnormalize_action: maps normalised actions to the environment's units (report).
        log: progress lines (default: none).

    A runnable example is in the module docstring; bad input is refused before any work:

    >>> compress(torch.nn.Linear(1, 1), "ddpm", [], "out")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidType: schedule: expected a DiscreteSchedule, got str; compress \
distils with TrajectoryDistiller (DDPM-style teachers)
    """
    from .. import prune_and_finetune, save_pruned
    from ..distill import TrajectoryConfig, TrajectoryDistiller
    from ..distill.bank import BankBatches, build_bank
    from ..prune import PruneConfig
    from ..prune.storage import load_pruned
    from ..train import fit
    from .fidelity import fidelity_report
    from .windows import WindowBatches

    config = CompressConfig() if config is None else config
    check_type("config", config, CompressConfig, "a CompressConfig")
    if not isinstance(schedule, DiscreteSchedule):
        raise InvalidType(
            "schedule",
            "a DiscreteSchedule",
            type(schedule).__name__,
            "compress distils with TrajectoryDistiller (DDPM-style teachers)",
        )
    check_type("teacher", teacher, nn.Module, "an nn.Module")
    adapter = get_adapter(teacher) if adapter is None else adapter
    say = log or (lambda m: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    work = out / "work"
    teacher.requires_grad_(False).eval()
    seconds: dict[str, float] = {}

    # ---- plan --------------------------------------------------------------------------------
    from ..checkpoint import state_digest

    plan_path = out / "plan.json"
    teacher_sha = state_digest(teacher)
    if plan_path.is_file():
        plan = json.loads(plan_path.read_text())
        if plan.get("teacher_sha256") != teacher_sha:
            # the pruned model, bank and student in this folder were made from other weights
            raise InvalidValue(
                f"{out}",
                "the teacher this folder was started with (or a new folder)",
                f"a teacher with other weights (sha256 {teacher_sha[:12]}, folder: "
                f"{str(plan.get('teacher_sha256'))[:12]})",
            )
        if plan.get("config") != config.to_dict():
            raise InvalidValue(
                f"{out}",
                "the config this folder was started with (or a new folder)",
                f"another config: {sorted(k for k in config.to_dict() if plan['config'].get(k) != config.to_dict()[k])} differ",
            )
    else:
        plan = _plan(config, lambda: _measure(teacher, adapter, schedule, windows, config))
        plan["teacher_sha256"] = teacher_sha
        _write_json(plan_path, plan)
    say(
        f"plan: {plan['prune_steps']} gate + {plan['finetune_steps']} fine-tune + "
        f"{plan['distill_steps']} distillation steps"
    )

    # ---- 1. prune + fine-tune ------------------------------------------------------------------
    loss_fn = denoising_loss(adapter, schedule)
    pruned_dir = out / "pruned"
    t0 = time.time()
    if not (pruned_dir / "prune.json").is_file():
        torch.manual_seed(config.seed)
        run = prune_and_finetune(
            copy.deepcopy(teacher).requires_grad_(True).train(),
            loss_fn,
            WindowBatches(windows, config.batch_size, config.seed),
            PruneConfig(scheme=config.scheme),
            prune_steps=plan["prune_steps"],
            finetune_steps=plan["finetune_steps"],
            lr=config.lr,
            adapter=adapter,
            checkpoint=work / "prune",
            resume=True,
            progress=progress,
        )
        save_pruned(run.model.eval(), run.result, pruned_dir, adapter=adapter, schedule=schedule)
    student, result = load_pruned(copy.deepcopy(teacher), pruned_dir)
    seconds["prune"] = time.time() - t0
    say(f"pruned: kept {result.kept}")

    # ---- 2-3. bank + distill ---------------------------------------------------------------------
    positions = student_positions(schedule, config.nfe, config.teacher_nfe)
    tcfg = TrajectoryConfig(
        nfe=config.nfe,
        positions=tuple(positions),
        teacher_nfe=config.teacher_nfe,
        seed=config.seed,
    )
    student_dir = out / "student"
    sampler_info = {"kind": "ddim", "nfe": config.nfe, "positions": positions, "clipped_eps": True}
    t0 = time.time()
    if not (student_dir / "prune.json").is_file():
        student.requires_grad_(True).train()
        d = TrajectoryDistiller(teacher, student, schedule, adapter, tcfg)
        bank = build_bank(d, windows, work / "bank", config.bank_passes, log=say)
        seconds["bank"] = time.time() - t0
        opt = torch.optim.AdamW(
            student.parameters(), lr=config.distill_lr, betas=(0.9, 0.95), weight_decay=1e-3
        )
        torch.manual_seed(config.seed + 2)
        fit(
            student,
            d.loss,
            BankBatches(bank, config.batch_size, config.seed + 2),
            opt,
            plan["distill_steps"],
            state={"distiller": d},
            checkpoint=work / "distill",
            checkpoint_every=max(1, plan["distill_steps"] // 10),
            resume=True,
            label="distill",
            progress=progress,
        )
        save_pruned(
            student.eval(),
            result,
            student_dir,
            adapter=adapter,
            schedule=schedule,
            sampler=sampler_info,
        )
    student, _ = load_pruned(copy.deepcopy(teacher), student_dir)
    student.eval()
    seconds["distill"] = time.time() - t0
    from ..sampling import DDIMSampler

    sampler = DDIMSampler(
        student, adapter, schedule, config.nfe, clipped_eps=True, positions=positions
    )

    # ---- 4. export -------------------------------------------------------------------------------
    onnx_path: Path | None = None
    if export_onnx:
        from ..deploy import export

        onnx_path = out / "student.onnx"
        t0 = time.time()
        cond = windows.batch([0])["cond"]
        res = export(sampler, onnx_path, cond=cond, tol=1e-4)
        seconds["export"] = time.time() - t0
        parity = res.parity.max_abs_err if res.parity is not None else float("nan")
        say(f"exported {onnx_path} (parity: max abs error {parity:.2e})")

    # ---- 5. report -------------------------------------------------------------------------------
    fid = fidelity_report(
        teacher,
        sampler,
        schedule,
        adapter,
        val_windows if val_windows is not None else windows,
        out / "report",
        n=config.fidelity_windows,
        teacher_nfe=config.teacher_nfe,
        seed=config.seed,
        unnormalize_action=unnormalize_action,
    )
    _write_json(
        out / "compress.json",
        {
            "format": FORMAT,
            "plan": plan,
            "kept": result.kept,
            "sampler": sampler_info,
            "onnx": None if onnx_path is None else onnx_path.name,
            "fidelity": fid,
            "seconds_this_process": seconds,
        },
    )
    return CompressResult(
        out, student_dir, onnx_path, result.kept, sampler_info, plan, fid, seconds
    )


def _measure(
    teacher: nn.Module,
    adapter: Adapter,
    schedule: DiscreteSchedule,
    windows: Any,
    config: CompressConfig,
) -> dict[str, float]:
    """Seconds per gated training step, per distillation step and per bank window, measured on
    copies (the caller's RNG state is kept)."""
    from ..distill import TrajectoryConfig, TrajectoryDistiller

    with torch.random.fork_rng(devices=[]):
        batch = windows.batch(list(range(min(config.batch_size, len(windows)))))
        model = copy.deepcopy(teacher).requires_grad_(True).train()
        opt = torch.optim.AdamW(model.parameters(), 1e-6)
        loss_fn = denoising_loss(adapter, schedule)

        def timed(fn: Callable[[], Any], reps: int = 3) -> float:
            fn()
            t = time.perf_counter()
            for _ in range(reps):
                fn()
            return (time.perf_counter() - t) / reps

        def train_step() -> None:
            opt.zero_grad()
            loss_fn(model, batch).backward()
            opt.step()

        prune_step = timed(train_step)
        positions = student_positions(schedule, config.nfe, config.teacher_nfe)
        d = TrajectoryDistiller(
            teacher,
            model,
            schedule,
            adapter,
            TrajectoryConfig(
                nfe=config.nfe, positions=tuple(positions), teacher_nfe=config.teacher_nfe
            ),
        )
        bank_batch = d.trajectories(batch)
        bank = timed(lambda: d.trajectories(batch), 1) / len(batch["action"])

        def distill_step() -> None:
            opt.zero_grad()
            d.loss(bank_batch).backward()
            opt.step()

        # the student is the pruned model: about N/M of the full model's cost per call
        from ..prune.scheme import parse_runs

        runs = parse_runs(config.scheme)[0]
        ratio = sum(n for n, _ in runs) / sum(m for _, m in runs)
        distill = timed(distill_step) * ratio
    return {
        "prune_step": prune_step,
        "distill_step": distill,
        "bank_window": bank,
        "windows": float(len(windows)),
    }


__all__ = ["CompressConfig", "CompressResult", "compress", "denoising_loss", "student_positions"]
