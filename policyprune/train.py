"""The one optimisation loop: the convenience on top of your own training loop.

policyprune is used first inside the user's loop (``gates.step(p)``, ``distiller.loss(batch)``,
``distiller.update_target()``; see docs/training-loop.md). :func:`fit` is that loop written once,
for the drivers (:func:`~policyprune.prune.finetune.prune_and_finetune`,
:func:`~policyprune.distill.distill`), the benchmarks, and users who want it. One step is::

    before_step hooks (step)        # gate annealing, LR by hand, per-step seeds
    batch = next(batches)           # endless: re-iterables are re-iterated
    loss = loss_fn(batch); loss.backward()
    check finite (loss, then every gradient)   # NonFiniteError naming the step
    clip gradients (clip_grad_norm)            # the only gradient clipping in the library
    optimizer.step(); lr_scheduler.step()
    after_step hooks (step)         # EMA update, distiller.update_target()
    callbacks (steps done, loss); progress bar; checkpoint every ``checkpoint_every`` steps

``checkpoint=dir`` saves through :mod:`policyprune.checkpoint`: the objects in ``state`` (by
default the model), the optimizer, the scheduler, the data position (:class:`BatchStream`), the
global random states, the step and the losses so far. ``resume=dir`` (or ``resume=True``: the
``checkpoint`` directory when it exists) continues a killed run to the same result, bit for bit,
as an uninterrupted one; what that needs from the data is said in :class:`BatchStream`.

Example:
    >>> import torch
    >>> model = torch.nn.Linear(3, 1)
    >>> data = [(torch.randn(4, 3), torch.randn(4, 1)) for _ in range(2)]  # re-iterated
    >>> loss_fn = lambda b: torch.nn.functional.mse_loss(model(b[0]), b[1])
    >>> opt = torch.optim.SGD(model.parameters(), lr=0.1)
    >>> losses = fit(model, loss_fn, data, opt, 5, clip_grad_norm=1.0, progress=False)
    >>> len(losses)
    5
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .atomic import recover
from .checkpoint import Stateful, load_state, read_extra, rng_state, save_state, set_rng_state
from .errors import InvalidValue, check_int, check_real
from .progress import step_bar

Hook = Callable[[int], Any]
Callback = Callable[[int, float], Any]


class _Unset:
    """The default of a deprecated keyword: "not passed" (its repr keeps signatures stable)."""

    def __repr__(self) -> str:
        return "UNSET"


#: default of deprecated keyword aliases (``clip_grad=``, ``grad_clip=``)
UNSET: Any = _Unset()


class NonFiniteError(FloatingPointError, ValueError):
    """A loss or gradient became NaN or infinite; ``step`` (1-based) and ``what`` say where.

    >>> str(NonFiniteError(3, "the loss", "nan"))
    'step 3: the loss is nan; lower the learning rate, check the batch, or pass check_finite=False'
    """

    def __init__(self, step: int, what: str, value: str) -> None:
        self.step, self.what = step, what
        super().__init__(
            f"step {step}: {what} is {value}; lower the learning rate, check the batch, or pass "
            "check_finite=False"
        )


class RanOut(ValueError):
    """Raised inside :class:`BatchStream` when a one-shot iterator (or an empty pass) ends."""


class BatchStream:
    """Endless batches from ``batches``, with a position that a checkpoint can restore.

    * an iterator (a generator, ``iter(loader)``) is read once; its end is an error;
    * a re-iterable (a list, a ``DataLoader``) is iterated again at each end (an empty pass is an
      error);
    * an iterator with ``state_dict()`` / ``load_state_dict()`` (``__iter__`` returning itself)
      is restored exactly from its own state;
    * otherwise the position is the number of passes and of batches drawn in the current pass:
      a resume restores the global random states of the moment the pass began (and the
      source's ``state_dict()`` then, when it has one, e.g. an epoch counter), starts the pass
      again and skips the batches already drawn. This repeats what a shuffling ``DataLoader``
      draws at ``iter()``; a source must not draw from the global RNG lazily between batches.

    >>> s = BatchStream([1, 2])
    >>> [next(s) for _ in range(3)], s.state_dict()["consumed"]
    ([1, 2, 1], 1)
    """

    def __init__(self, batches: Iterable[Any]) -> None:
        if isinstance(batches, BatchStream):
            raise InvalidValue("batches", "an iterable of batches", "a BatchStream (pass it on)")
        if not isinstance(batches, Iterable):
            raise InvalidValue("batches", "an iterable of batches", type(batches).__name__)
        self.source = batches
        self.one_shot = isinstance(batches, Iterator)
        self.exact = self.one_shot and isinstance(batches, Stateful)
        self.passes = 0  # iter() calls on the source
        self.consumed = 0  # batches drawn in the current pass
        self.total = 0
        self._it: Iterator[Any] | None = batches if self.exact else None
        self._start: dict[str, Any] | None = None  # states when the current pass began

    def __iter__(self) -> BatchStream:
        return self

    def __next__(self) -> Any:
        while True:
            if self._it is None:
                if self.one_shot and self.passes:
                    raise RanOut("a one-shot iterator")
                self._start = {"rng": rng_state(), "source": self._source_state()}
                self._it = iter(self.source)
                self.passes, self.consumed = self.passes + 1, 0
            try:
                batch = next(self._it)
            except StopIteration:
                empty = self.consumed == 0
                self._it = None
                if self.one_shot or empty:
                    raise RanOut("an empty pass" if empty else "a one-shot iterator") from None
                continue
            self.consumed += 1
            self.total += 1
            return batch

    def _source_state(self) -> Any:
        return self.source.state_dict() if isinstance(self.source, Stateful) else None

    def state_dict(self) -> dict[str, Any]:
        """The position: counters, and the states to restart the current pass from."""
        state: dict[str, Any] = {"total": self.total, "passes": self.passes}
        if self.exact:
            return {
                **state,
                "mode": "exact",
                "consumed": self.total,
                "source": self._source_state(),
            }
        return {**state, "mode": "replay", "consumed": self.consumed, "start": self._start}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Move to the saved position (replay: re-run the current pass up to it)."""
        mode = "exact" if self.exact else "replay"
        if state.get("mode") != mode:
            raise InvalidValue(
                "batches",
                f"a source of the kind checkpointed ({state.get('mode')!r} position)",
                f"one with a {mode!r} position ({type(self.source).__name__})",
            )
        self.total, self.passes = int(state["total"]), int(state["passes"])
        if self.exact:
            self.source.load_state_dict(state["source"])  # type: ignore[union-attr]
            self.consumed = self.total
            return
        self.consumed, self._start, self._it = 0, state["start"], None
        want = int(state["consumed"])
        if self._start is None or (want == 0 and not self.one_shot):
            return  # no pass begun, or the next batch begins a new one anyway
        now = rng_state()
        set_rng_state(self._start["rng"])
        if self._start["source"] is not None:
            self.source.load_state_dict(self._start["source"])  # type: ignore[union-attr]
        self._it = iter(self.source)
        for i in range(want):
            try:
                next(self._it)
            except StopIteration:
                raise InvalidValue(
                    "batches",
                    f"the data the checkpoint was made with ({want} batches in this pass)",
                    f"a pass of only {i} batches",
                ) from None
        self.consumed = want
        set_rng_state(now)


# ---- helpers -----------------------------------------------------------------------------------
def to_device(obj: Any, device: torch.device | str | None) -> Any:
    """Tensors in ``obj`` (nested dicts, lists, tuples) moved to ``device`` (``None``: as is).

    >>> to_device({"a": torch.zeros(1), "b": [torch.ones(1)]}, "cpu")["b"][0].device.type
    'cpu'
    """
    if device is None:
        return obj
    if isinstance(obj, Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, Mapping):
        return {k: to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)) and not hasattr(obj, "_fields"):
        return type(obj)(to_device(v, device) for v in obj)
    return obj


def rank() -> int:
    """This process's ``torch.distributed`` rank (0 when not distributed)."""
    dist = torch.distributed
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _check_finite(step: int, loss: Tensor, named: Sequence[tuple[str, nn.Parameter]]) -> None:
    grads = [(n, p.grad) for n, p in named if p.grad is not None]
    if not grads:
        return
    ok = torch.stack([torch.isfinite(g).all() for _, g in grads])
    if bool(ok.all()):
        return
    name, grad = grads[int((~ok).nonzero()[0])]
    bad = grad[~torch.isfinite(grad)].flatten()[0].item()
    raise NonFiniteError(step, f"the gradient of {name!r}", f"{bad} (loss {float(loss):.6g})")


def resume_path(
    resume: str | os.PathLike | bool | None, checkpoint: str | os.PathLike | None
) -> Path | None:
    """The checkpoint a run resumes from: ``resume`` itself (it must exist), or with
    ``resume=True`` the ``checkpoint`` directory when it exists (else ``None``: a fresh start).

    >>> resume_path(True, "/no/such/run") is None
    True
    """
    if resume is None or resume is False:
        return None
    if resume is True:
        if checkpoint is None:
            raise InvalidValue(
                "resume", "a checkpoint path (or checkpoint= with resume=True)", True
            )
        # recover(): a save killed between its renames must not look like "no checkpoint yet"
        found = recover(checkpoint)
        return found if found.exists() else None
    path = recover(resume)
    if not path.exists():
        raise FileNotFoundError(f"resume: checkpoint {path} does not exist")
    return path


def _fields_format(fields: Mapping[str, Callable[[], float]]) -> str:
    return "  ".join(
        ["loss {task.fields[loss]:.4g}"] + [f"{k} {{task.fields[{k}]:.4g}}" for k in fields]
    )


# ---- the loop ------------------------------------------------------------------------------------
def fit(
    model: nn.Module | Iterable[nn.Parameter],
    loss_fn: Callable[[Any], Tensor],
    batches: Iterable[Any] | BatchStream,
    optimizer: torch.optim.Optimizer,
    steps: int,
    *,
    lr_scheduler: Any | None = None,
    clip_grad_norm: float | None = None,
    before_step: Sequence[Hook] = (),
    after_step: Sequence[Hook] = (),
    callbacks: Sequence[Callback] = (),
    state: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
    checkpoint: str | os.PathLike | None = None,
    checkpoint_every: int | None = None,
    resume: str | os.PathLike | bool | None = None,
    check_finite: bool = True,
    stop: Callable[[int], bool] | None = None,
    device: torch.device | str | None = None,
    label: str = "train",
    progress: bool = True,
    fields: Mapping[str, Callable[[], float]] | None = None,
) -> list[float]:
    """Run optimizer steps ``0 .. steps - 1`` (from the checkpoint's step when resuming);
    returns the losses of all steps, those before a resume included.

    Args:
        model: a module (put in train mode; its named parameters are clipped and checked) or
            the parameters themselves.
        loss_fn: ``loss_fn(batch) -> scalar tensor``.
        batches: an iterator or a re-iterable (see :class:`BatchStream`), or a
            :class:`BatchStream` shared by several calls (the phases of one run).
        steps: the run's total number of steps (not the number left).
        clip_grad_norm: max total gradient norm (``None``: no clipping).
        before_step / after_step: called with the 0-based step index, before the batch is
            drawn / after ``optimizer.step()`` (and the scheduler).
        callbacks: called with (steps done, loss) after the after-step hooks.
        state: named objects (``state_dict`` / ``load_state_dict``) the checkpoint holds; default
            ``{"model": model}`` for a module. The optimizer, scheduler, data position, random
            states and counters are always added.
        extra: JSON-able values stored with each checkpoint (read them with
            :func:`policyprune.checkpoint.read_extra`).
        checkpoint / checkpoint_every: the directory written every ``checkpoint_every`` steps,
            when ``stop`` ends the run, and at the end (rank 0 only).
        resume: a checkpoint directory to continue from, or ``True`` for ``checkpoint`` when
            it exists.
        check_finite: raise :class:`NonFiniteError` on a NaN/inf loss or gradient.
        stop: ``stop(steps_done) -> True`` ends the run early (checkpointed).
        device: batches are moved there (``None``: as they come).
        fields: extra progress-bar values, ``name -> callable`` read after each step.

    >>> import itertools, torch
    >>> _ = torch.manual_seed(0)
    >>> model = torch.nn.Linear(1, 1)
    >>> data = [(torch.tensor([[x]]), torch.tensor([[2.0 * x]])) for x in (1.0, 2.0, 3.0)]
    >>> mse = lambda b: (model(b[0]) - b[1]).pow(2).mean()
    >>> losses = fit(model, mse, itertools.cycle(data), torch.optim.SGD(model.parameters(), 0.05),
    ...              200, progress=False)
    >>> len(losses), losses[-1] < 1e-3 < losses[0]
    (200, True)
    """
    steps = int(check_int("steps", steps, low=0))  # type: ignore[arg-type]
    clip = check_real("clip_grad_norm", clip_grad_norm, low=0, low_open=True, optional=True)
    every = check_int("checkpoint_every", checkpoint_every, low=1, optional=True)
    if isinstance(model, nn.Module):
        named = list(model.named_parameters())
    else:
        named = [(f"parameter {i}", p) for i, p in enumerate(model)]
    params = [p for _, p in named]
    stream = batches if isinstance(batches, BatchStream) else BatchStream(batches)
    objects: dict[str, Any] = dict(
        state if state is not None else ({"model": model} if isinstance(model, nn.Module) else {})
    )
    objects.update(optimizer=optimizer, data=stream)
    if lr_scheduler is not None:
        objects["lr_scheduler"] = lr_scheduler
    fields = dict(fields or {})

    start, losses = 0, []
    source = resume_path(resume, checkpoint)
    if source is not None:
        saved = load_state(source, objects)["fit"]
        start = int(saved["step"])
        losses = [float(v) for v in torch.as_tensor(saved["losses"], dtype=torch.float64)]
        if start > steps:
            raise InvalidValue("steps", f">= the checkpoint's step {start} ({source})", steps)

    def save(done: int) -> None:
        if checkpoint is not None and rank() == 0:
            # float64 tensor: exact, and kept out of state.json (it grows with the run)
            curve = torch.tensor(losses, dtype=torch.float64)
            meta = {**dict(extra or {}), "fit": {"step": done, "steps": steps, "losses": curve}}
            save_state(checkpoint, objects, extra=meta)

    if isinstance(model, nn.Module):
        model.train()
    show = progress and rank() == 0
    saved_at = start if source is not None else -1
    bar = step_bar(_fields_format(fields), enabled=show) if show else contextlib.nullcontext()
    with bar as live:
        task = None
        if show:
            now = {k: float("nan") for k in fields}
            task = live.add_task(label, total=steps, completed=start, loss=float("nan"), **now)
        for step in range(start, steps):
            for hook in before_step:
                hook(step)
            try:
                batch = to_device(next(stream), device)
            except RanOut as why:
                raise InvalidValue(
                    "batches",
                    "an endless iterator or a re-iterable (e.g. a DataLoader)",
                    f"{why} that ran out after {step} of {steps} {label} steps",
                    message=f"batches: ran out after {step} of {steps} {label} steps ({why}); "
                    "pass a re-iterable such as a DataLoader or a list, or an endless iterator",
                ) from None
            optimizer.zero_grad(set_to_none=True)
            loss = loss_fn(batch)
            if check_finite and not bool(torch.isfinite(loss.detach()).all()):
                raise NonFiniteError(step + 1, "the loss", str(float(loss.detach())))
            loss.backward()
            if check_finite:
                _check_finite(step + 1, loss.detach(), named)
            if clip is not None:
                torch.nn.utils.clip_grad_norm_(params, clip)
            optimizer.step()
            if lr_scheduler is not None:
                lr_scheduler.step()
            for hook in after_step:
                hook(step)
            value = float(loss.detach())
            losses.append(value)
            for cb in callbacks:
                cb(step + 1, value)
            if show:
                live.update(task, advance=1, loss=value, **{k: f() for k, f in fields.items()})
            halt = stop is not None and stop(step + 1)
            if every is not None and (step + 1) % every == 0 or halt:
                save(step + 1)
                saved_at = step + 1
            if halt:
                return losses
    if saved_at != steps:
        save(steps)
    return losses


__all__ = [
    "UNSET",
    "BatchStream",
    "NonFiniteError",
    "fit",
    "read_extra",
    "resume_path",
    "to_device",
]
