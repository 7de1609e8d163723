"""One compression cell: select blocks, recover, distil, and build the samplers to evaluate.

Only the library's public API is used: :func:`policyprune.insert_gates` / :func:`finalize`
(learned N:M gates), :func:`policyprune.selection_result` + :func:`apply_prune` (score-only
and first-N baselines), :class:`policyprune.ConsistencyDistiller` + :func:`policyprune.distill.distill`
(consistency distillation) and the samplers of :mod:`policyprune.sampling`.

Pipeline of a LightDP cell (two stages, each saved so a rerun resumes):

1. *prune*: gates on a copy of the teacher, trained jointly with the weights on the DDPM loss
   while tau anneals (``gate_steps``); :func:`finalize`; then the cut model is fine-tuned on the
   same loss with an EMA (``finetune_steps``). Baselines replace the gates with a fixed
   selection and fine-tune for ``gate_steps + finetune_steps``;
2. *distil*: consistency distillation of the stage-1 model from the teacher (DDIM solver, skip
   10, EMA target 0.95 -> 0.999) for ``distill_steps``; sampled with 4 or 1 steps.

Example:
    >>> Budget().scaled(2).distill_steps
    3000
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

import policyprune as pp
from policyprune.compress import WindowBatches
from policyprune.distill import ConsistencyDistiller, DistillConfig, distill
from policyprune.errors import check_real
from policyprune.sampling import ConsistencySampler, DDIMSampler, DDPMSampler
from policyprune.train import fit

from .policy import ModelConfig, ema_decay, ema_update, write_json
from .train_teacher import Data, diffusion_loss


@dataclass(frozen=True)
class Budget:
    """Optimisation steps and rates of one cell (``--budget`` scales the step counts)."""

    gate_steps: int = 1000
    finetune_steps: int = 500
    distill_steps: int = 1500
    #: x0 warm-up steps before distillation (``DistillConfig.warmup_steps``), on top of
    #: ``distill_steps``: the pruned student is an epsilon predictor, distillation reads x0.
    distill_warmup_steps: int = 500
    batch_size: int = 64
    lr: float = 1e-4
    #: warm-up + distillation; 1e-4 (the fine-tune's) left the students ~2x further from the
    #: teacher's ODE endpoint (see the README's distillation follow-up)
    distill_lr: float = 1e-3
    seed: int = 0

    def scaled(self, factor: float) -> Budget:
        """Step counts times ``factor`` (at least 1 each; a warm-up of 0 stays 0).

        >>> Budget().scaled(0)
        Traceback (most recent call last):
        ...
        policyprune.errors.InvalidValue: factor: expected a finite float > 0, got 0.0
        """
        check_real("factor", factor, low=0, low_open=True)
        steps = ("gate_steps", "finetune_steps", "distill_steps")
        return dataclasses.replace(
            self,
            **{k: max(1, round(getattr(self, k) * factor)) for k in steps},
            distill_warmup_steps=round(self.distill_warmup_steps * factor),
        )


class Batches(WindowBatches):
    """Re-iterable random training batches of the teacher's windows: the library's
    :class:`policyprune.compress.WindowBatches` (pass ``n`` draws the permutation
    ``default_rng([seed, n])``; the pass counter is what a checkpoint keeps), with ``data`` kept
    under its old name."""

    def __init__(self, data: Data, batch_size: int, seed: int) -> None:
        super().__init__(data, batch_size, seed)
        self.data = data


def train_denoiser(
    model: nn.Module,
    data: Data,
    schedule: Any,
    steps: int,
    lr: float,
    seed: int,
    *,
    gates: pp.GateSet | None = None,
    use_ema: bool = True,
    label: str = "train",
    batch_size: int = 64,
    progress: bool = True,
    checkpoint: Path | None = None,
    teacher: nn.Module | None = None,
    on_step: Callable[[int, nn.Module], None] | None = None,
) -> nn.Module:
    """DDPM-loss training of ``model`` (and its gates); returns the EMA copy (or the model).

    With ``teacher``, the regression target is the teacher's epsilon at the same noisy input
    (output distillation, :func:`teacher_matching_loss`) instead of the drawn noise: the same
    inputs, a target without the noise's variance. ``on_step(steps_done, ema_or_model)`` runs
    after every step (learning curves).

    With gates, progress goes 0 -> 1 over ``steps`` (tau anneals) and no EMA is kept: the gated
    model carries hooks that a copy would still route through the original gates. The steps run
    through :func:`policyprune.train.fit`; with ``checkpoint`` (a directory) they are saved
    every 250 steps and a rerun resumes from there, bit-identically.
    """
    model.train()
    params = gates.param_groups(lr) if gates is not None else model.parameters()
    opt = torch.optim.AdamW(params, lr=lr, betas=(0.9, 0.95), weight_decay=1e-3)
    ema = copy.deepcopy(model).eval().requires_grad_(False) if use_ema and gates is None else None
    gen: dict[str, torch.Generator] = {}
    ema_step = [] if ema is None else [lambda step: ema_update(ema, model, ema_decay(step + 1))]

    def start_step(step: int) -> None:
        if gates is not None:
            gates.step(step / max(1, steps - 1))
        torch.manual_seed(seed * 7919 + step)
        gen["now"] = torch.Generator().manual_seed(seed * 1_000_003 + step)

    def loss(batch: dict[str, Any]) -> torch.Tensor:
        if teacher is None:
            return diffusion_loss(model, schedule, batch, gen["now"])
        return teacher_matching_loss(model, teacher, schedule, batch, gen["now"])

    fit(
        model,
        loss,
        Batches(data, batch_size, seed),
        opt,
        steps,
        before_step=[start_step],
        after_step=ema_step,
        callbacks=[]
        if on_step is None
        else [lambda done, _: on_step(done, ema if ema is not None else model)],
        state={"model": model} if ema is None else {"model": model, "ema": ema},
        checkpoint=checkpoint,
        checkpoint_every=250,
        resume=True if checkpoint is not None else None,
        label=label,
        progress=progress,
    )
    model.eval()
    return ema if ema is not None else model


def teacher_matching_loss(
    model: nn.Module,
    teacher: nn.Module,
    schedule: Any,
    batch: dict[str, Any],
    generator: torch.Generator,
) -> torch.Tensor:
    """MSE between the model's and the frozen teacher's epsilon at uniformly drawn timesteps
    (the noisy inputs :func:`diffusion_loss` would draw from the same generator)."""
    x0, cond = batch["action"], batch["cond"]["cond"]
    noise = torch.randn(x0.shape, generator=generator)
    t = torch.randint(0, schedule.num_train_timesteps, (x0.shape[0],), generator=generator)
    x_t = schedule.add_noise(x0, noise, t + 1)  # position t + 1 is timestep t
    with torch.no_grad():
        target = teacher(x_t, t, cond)
    return torch.nn.functional.mse_loss(model(x_t, t, cond), target)


# ---- stage 1: which blocks stay -----------------------------------------------------------------
def prune_stage(
    teacher: nn.Module,
    scheme: str,
    selection: str,
    data: Data,
    cfg: ModelConfig,
    budget: Budget,
    progress: bool = True,
) -> tuple[nn.Module, pp.PruneResult, dict[str, Any]]:
    """``selection``: ``learned`` (gates), ``svd`` (score only) or ``first`` (first-N)."""
    t0, schedule = time.time(), cfg.schedule()
    # Gumbel noise and dropout draw from the global RNG: seeded per stage, so a stage's result
    # does not depend on what its process ran before (parallel workers, resumed runs).
    torch.manual_seed(budget.seed)
    student = copy.deepcopy(teacher).requires_grad_(True)  # the teacher itself stays frozen
    if selection == "learned":
        gates = pp.insert_gates(student, pp.PruneConfig(scheme=scheme))
        train_denoiser(
            student,
            data,
            schedule,
            budget.gate_steps,
            budget.lr,
            budget.seed,
            gates=gates,
            label=f"gates {scheme}",
            batch_size=budget.batch_size,
            progress=progress,
        )
        pruned, result = pp.finalize(student)
        steps = budget.finetune_steps
    elif selection in ("svd", "first"):
        result = pp.selection_result(teacher, scheme, method=selection)
        pruned = pp.apply_prune(student, result)
        steps = budget.gate_steps + budget.finetune_steps  # same total as the gated run
    else:
        raise ValueError(f"selection: expected 'learned', 'svd' or 'first', got {selection!r}")
    model = train_denoiser(
        pruned,
        data,
        schedule,
        steps,
        budget.lr,
        budget.seed + 1,
        label=f"finetune {scheme} ({selection})",
        batch_size=budget.batch_size,
        progress=progress,
    )
    meta = {
        "scheme": scheme,
        "selection": selection,
        "kept": result.kept,
        "probabilities": result.probabilities,
        "minutes": (time.time() - t0) / 60,
    }
    return model, result, meta


# ---- stage 2: step distillation ------------------------------------------------------------------
def distill_stage(
    teacher: nn.Module,
    student: nn.Module,
    data: Data,
    cfg: ModelConfig,
    budget: Budget,
    checkpoint: Path,
    progress: bool = True,
) -> tuple[nn.Module, dict[str, Any]]:
    """Consistency-distil ``student`` from ``teacher``; ``checkpoint`` is a directory
    (:mod:`policyprune.checkpoint`) that a rerun resumes from, bit-identically."""
    t0 = time.time()
    warm = budget.distill_warmup_steps
    total = warm + budget.distill_steps
    dcfg = DistillConfig(total_steps=total, warmup_steps=warm, seed=budget.seed)
    student.requires_grad_(True)  # stage 1 hands over a frozen EMA copy
    distiller = ConsistencyDistiller(teacher.eval(), student.train(), cfg.schedule(), config=dcfg)
    opt = torch.optim.AdamW(
        student.parameters(), lr=budget.distill_lr, betas=(0.9, 0.95), weight_decay=1e-3
    )
    torch.manual_seed(budget.seed + 2)  # dropout: see prune_stage
    batches = Batches(data, budget.batch_size, budget.seed + 2)
    losses = distill(
        distiller,
        batches,
        total,
        opt,
        checkpoint=checkpoint,
        checkpoint_every=250,
        resume=True,  # from ``checkpoint`` when it exists: data, RNG and all
        progress=progress,
    )
    meta = {
        "distill": distiller.config.to_dict(),
        "steps": distiller.step,
        "final_loss": float(np.mean(losses[-50:])) if losses else None,
        "minutes": (time.time() - t0) / 60,
    }
    return distiller.target.eval(), meta


def consistency_sampler(
    model: nn.Module, cfg: ModelConfig, nfe: int, distill_meta: dict[str, Any]
) -> ConsistencySampler:
    """The multistep consistency sampler with the distillation's resolved settings (the same
    builder as the Table 2 scorer's, :func:`benchmarks.pusht.table2.student_sampler`)."""
    from .table2 import student_sampler  # table2 imports nothing from here: no cycle

    return student_sampler(model, cfg, {"kind": "cd", "config": distill_meta["distill"]}, nfe)


def teacher_sampler(model: nn.Module, cfg: ModelConfig, kind: str, nfe: int) -> nn.Module:
    """``ddpm`` (the teacher's own ancestral sampler) or ``ddim`` with ``nfe`` steps."""
    cls = {"ddpm": DDPMSampler, "ddim": DDIMSampler}[kind]
    return cls(model, pp.get_adapter(model), cfg.schedule(), nfe)


def save_stage(
    directory: Path, model: nn.Module, result: pp.PruneResult, meta: dict[str, Any]
) -> None:
    """Pruned weights (``save_pruned``) + ``stage.json``; the JSON is written last, so its
    presence means the stage finished."""
    directory.parent.mkdir(parents=True, exist_ok=True)
    pp.save_pruned(model, result, directory)
    write_json(directory / "stage.json", meta)


def load_stage(
    directory: Path, teacher_cfg: ModelConfig
) -> tuple[nn.Module, pp.PruneResult, dict[str, Any]] | None:
    """:func:`save_stage`'s output rebuilt on a fresh teacher architecture, or ``None``."""
    if not (directory / "stage.json").is_file():
        return None
    model, result = pp.load_pruned(teacher_cfg.build(), directory)
    return model.eval(), result, json.loads((directory / "stage.json").read_text())
