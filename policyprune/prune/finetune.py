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

With ``checkpoint=dir`` both phases checkpoint into ``dir`` (the phase, the weights, the gates,
the optimizer, the data position, the random states and, in the fine-tune phase, the finalize
result); ``resume=dir`` (or ``resume=True``) continues a killed run to the same weights, bit for
bit, as an uninterrupted one (see :func:`policyprune.train.fit` for what the data must allow).
"""

from __future__ import annotations

import copy
import os
import warnings
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from ..adapter import Adapter
from ..errors import check_int, check_real
from ..train import UNSET, BatchStream, fit, read_extra, resume_path
from .gates import PruneConfig, insert_gates
from .surgery import PruneResult, apply_prune, finalize

LossFn = Callable[[nn.Module, Any], Tensor]
OptimizerFactory = Callable[[Any], torch.optim.Optimizer]

_KEY = "prune_and_finetune"


@dataclass
class PruneRun:
    """What :func:`prune_and_finetune` returns: the pruned model, the result, loss history."""

    model: nn.Module
    result: PruneResult
    prune_losses: list[float] = field(default_factory=list)
    finetune_losses: list[float] = field(default_factory=list)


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
    clip_grad_norm: float | None = 1.0,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int | None = None,
    resume: str | os.PathLike | bool | None = None,
    check_finite: bool = True,
    progress: bool = True,
    clip_grad: Any = UNSET,
) -> PruneRun:
    """Train weights and gates jointly for ``prune_steps``, finalize, fine-tune the cut model.

    ``loss_fn(model, batch)`` is the user's own training loss (e.g. DP-T's epsilon MSE);
    ``batches`` an endless iterator or a re-iterable (a DataLoader, re-iterated as needed; both
    phases read one stream). ``policy`` ends up ungated at full depth, with the jointly trained
    weights (usable as a distillation teacher); the pruned copy is returned. Both phases run
    through :func:`policyprune.train.fit`; ``clip_grad`` is the deprecated name of
    ``clip_grad_norm``. On resume, pass the same (untrained) ``policy`` and data as the first
    call.

    >>> prune_and_finetune(None, None, [], PruneConfig(scheme="1:2"), prune_steps=1, lr=-1)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: lr: expected a finite float > 0, got -1.0
    """
    prune_steps = check_int("prune_steps", prune_steps, low=1)  # type: ignore[assignment]
    finetune_steps = check_int("finetune_steps", finetune_steps, low=0)  # type: ignore[assignment]
    lr = check_real("lr", lr, low=0, low_open=True)  # type: ignore[assignment]
    weight_decay = check_real("weight_decay", weight_decay, low=0)  # type: ignore[assignment]
    if clip_grad is not UNSET:
        if clip_grad_norm != 1.0:
            raise ValueError("clip_grad: deprecated alias of clip_grad_norm; pass only one")
        warnings.warn(
            "prune_and_finetune(clip_grad=...) is deprecated; use clip_grad_norm=",
            DeprecationWarning,
            stacklevel=2,
        )
        clip_grad_norm = clip_grad
    source = resume_path(resume, checkpoint)
    saved = read_extra(source)[_KEY] if source is not None else {"phase": "prune"}
    stream = BatchStream(batches)
    common: dict[str, Any] = dict(
        clip_grad_norm=clip_grad_norm,
        checkpoint=checkpoint,
        checkpoint_every=checkpoint_every,
        check_finite=check_finite,
        progress=progress,
    )
    if saved["phase"] == "prune":
        gates = insert_gates(policy, config, adapter, scores)
        opt = optimizer(gates.param_groups(lr=lr, weight_decay=weight_decay))
        denom = max(prune_steps - 1, 1)
        prune_losses = fit(
            policy,
            lambda batch: loss_fn(policy, batch),
            stream,
            opt,
            prune_steps,
            before_step=[lambda step: gates.step(step / denom)],
            state={"policy": policy},
            extra={_KEY: {"phase": "prune"}},
            resume=source,
            label="prune (joint gates + weights)",
            **common,
        )
        pruned, result = finalize(policy, gates)
        source = None  # the fine-tune starts afresh
    else:  # killed while fine-tuning: the checkpoint holds policy, result and pruned weights
        result = PruneResult.from_json(saved["result"])
        prune_losses = [float(v) for v in saved["prune_losses"]]
        pruned = apply_prune(copy.deepcopy(policy), result)
    finetune_losses: list[float] = []
    if finetune_steps:
        opt = optimizer(
            [{"params": list(pruned.parameters()), "lr": lr, "weight_decay": weight_decay}]
        )
        phase = {"phase": "finetune", "result": result.to_json(), "prune_losses": prune_losses}
        finetune_losses = fit(
            pruned,
            lambda batch: loss_fn(pruned, batch),
            stream,
            opt,
            finetune_steps,
            state={"policy": policy, "pruned": pruned},
            extra={_KEY: phase},
            resume=source,
            label="fine-tune (pruned)",
            **common,
        )
    return PruneRun(pruned, result, prune_losses, finetune_losses)
