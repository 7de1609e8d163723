"""Reference driver: joint prune + retrain with learnable gates, finalize, then fine-tune.

Built only on the public API (``insert_gates``, ``GateSet.param_groups``, ``GateSet.step``,
``finalize``), so it doubles as an example of the calls a user puts in their own loop.

Example:
    >>> import itertools, torch
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune import PruneConfig, get_adapter
    >>> m = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
    ...     cond_dim=10, n_layer=4, n_head=2, n_emb=32, obs_as_cond=True, causal_attn=True)
    >>> a = get_adapter(m)
    >>> batches = (a.example_inputs(m, 4) for _ in itertools.count())
    >>> loss = lambda model, b: a.denoise(model, b.sample, b.t, b.cond).pow(2).mean()
    >>> run = prune_and_finetune(m, loss, batches, PruneConfig(scheme="1:2"),
    ...                          prune_steps=2, finetune_steps=1, progress=False)
    >>> len(run.model.decoder.layers), run.result.depth()
    (2, {'decoder': 2})
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from ..adapter import Adapter
from ..progress import step_bar
from .gates import PruneConfig, insert_gates
from .surgery import PruneResult, finalize

LossFn = Callable[[nn.Module, Any], Tensor]
OptimizerFactory = Callable[[Any], torch.optim.Optimizer]


@dataclass
class PruneRun:
    """What :func:`prune_and_finetune` returns: the pruned model, the result, loss history."""

    model: nn.Module
    result: PruneResult
    prune_losses: list[float] = field(default_factory=list)
    finetune_losses: list[float] = field(default_factory=list)


def _train(
    model: nn.Module,
    loss_fn: LossFn,
    batches: Iterator[Any],
    opt: torch.optim.Optimizer,
    steps: int,
    label: str,
    progress: bool,
    on_step: Callable[[int], None] | None = None,
    clip_grad: float | None = None,
) -> list[float]:
    losses: list[float] = []
    model.train()
    with step_bar(enabled=progress) as bar:
        task = bar.add_task(label, total=steps, loss=float("nan"))
        for step in range(steps):
            if on_step is not None:
                on_step(step)
            try:
                batch = next(batches)
            except StopIteration:
                raise ValueError(
                    f"batches: ran out after {step} of {steps} {label} steps; pass an endless "
                    "iterator (e.g. itertools.cycle over a DataLoader)"
                ) from None
            loss = loss_fn(model, batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if clip_grad is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), clip_grad)
            opt.step()
            losses.append(float(loss.detach()))
            bar.update(task, advance=1, loss=losses[-1])
    return losses


def prune_and_finetune(
    policy: nn.Module,
    loss_fn: LossFn,
    batches: Iterable[Any],
    config: PruneConfig,
    *,
    prune_steps: int,
    finetune_steps: int = 0,
    lr: float = 1e-4,
    weight_decay: float = 1e-3,
    adapter: Adapter | str | None = None,
    scores: Mapping[str, float] | None = None,
    optimizer: OptimizerFactory = torch.optim.AdamW,
    clip_grad: float | None = 1.0,
    progress: bool = True,
) -> PruneRun:
    """Train weights and gates jointly for ``prune_steps``, finalize, fine-tune the cut model.

    ``loss_fn(model, batch)`` is the user's own training loss (e.g. DP-T's epsilon MSE);
    ``batches`` is an iterator yielding batches. ``policy`` ends up ungated at full depth, with
    the jointly trained weights (usable as a distillation teacher); the pruned copy is returned.

    >>> # run = prune_and_finetune(policy, my_loss, batches, PruneConfig("2:8"), prune_steps=2000)
    >>> # run.model, run.result.kept  (full example in the module docstring)
    """
    if prune_steps < 1:
        raise ValueError(f"prune_steps: expected >= 1, got {prune_steps}")
    if finetune_steps < 0:
        raise ValueError(f"finetune_steps: expected >= 0, got {finetune_steps}")
    batches = iter(batches)
    gates = insert_gates(policy, config, adapter, scores)
    opt = optimizer(gates.param_groups(lr=lr, weight_decay=weight_decay))
    denom = max(prune_steps - 1, 1)
    prune_losses = _train(
        policy,
        loss_fn,
        batches,
        opt,
        prune_steps,
        "prune (joint gates + weights)",
        progress,
        on_step=lambda s: gates.step(s / denom),
        clip_grad=clip_grad,
    )
    pruned, result = finalize(policy, gates)
    finetune_losses: list[float] = []
    if finetune_steps:
        opt = optimizer(
            [{"params": list(pruned.parameters()), "lr": lr, "weight_decay": weight_decay}]
        )
        finetune_losses = _train(
            pruned,
            loss_fn,
            batches,
            opt,
            finetune_steps,
            "fine-tune (pruned)",
            progress,
            clip_grad=clip_grad,
        )
    return PruneRun(pruned, result, prune_losses, finetune_losses)
