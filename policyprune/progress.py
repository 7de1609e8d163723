"""The one rich progress bar of every optimisation loop (pruning, fine-tuning, distillation,
and the benchmarks' training stages).

Example:
    >>> bar = step_bar(enabled=False)
    >>> with bar:
    ...     task = bar.add_task("finetune", total=2, loss=float("nan"))
    ...     bar.update(task, advance=1, loss=0.5)
    >>> bar.tasks[0].completed, bar.tasks[0].fields["loss"]
    (1, 0.5)
"""

from __future__ import annotations

from typing import Any

#: the default per-step fields: the task's ``loss`` field
LOSS_FIELDS = "loss {task.fields[loss]:.4f}"


def step_bar(fields: str = LOSS_FIELDS, *, enabled: bool = True) -> Any:
    """A ``rich.progress.Progress``: task description, bar, done/total, ``fields`` (a rich
    format string over ``task.fields``), elapsed and remaining time; a no-op when disabled."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn(fields),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        disable=not enabled,
    )
