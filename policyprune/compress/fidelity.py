"""Open-loop fidelity of a student: its action chunks against the teacher's on held-out windows.

For ``n`` held-out windows and one noise draw each, the student's sampler and the teacher's
deterministic ODE (DPM-Solver++(2M), epsilon from the clipped x0: the trajectory distiller's
target) start from the **same noise**; the report gives their mean squared difference (normalised
units, and the environment's units when an un-normaliser is given), per horizon step, and each
one's error to the demonstrated actions. Same-noise agreement is the quantity distillation
optimises; the demonstration error shows how much of it matters (a policy's samples differ from
the one demonstrated chunk even at a perfect fit). Closed-loop success needs a simulator: this is
the check that runs everywhere.

Writes ``fidelity.json``, ``fidelity.md`` and (with matplotlib) ``fidelity.png``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..adapter import Adapter
from ..atomic import atomic_path
from ..sampling import DPMSolverSampler
from ..sampling.schedules import DiscreteSchedule


def _mse(a: Tensor, b: Tensor) -> float:
    return float((a - b).pow(2).mean())


@torch.no_grad()
def fidelity_report(
    teacher: nn.Module,
    sampler: nn.Module,
    schedule: DiscreteSchedule,
    adapter: Adapter,
    windows: Any,
    out: str | Path,
    *,
    n: int = 256,
    teacher_nfe: int = 20,
    seed: int = 0,
    unnormalize_action: Callable[[Tensor], Tensor] | None = None,
) -> dict[str, Any]:
    """Compare ``sampler`` (the student's) with the teacher's ODE on the first ``n`` windows
    (evenly strided over ``windows``) and write the report into ``out``; returns its dict.

    Every number is checked finite (a ``ValueError`` names the one that is not)."""
    total = len(windows)
    idx = np.unique(np.linspace(0, total - 1, min(n, total)).round().astype(np.int64))
    batch = windows.batch(idx)
    x_demo, cond = batch["action"], batch["cond"]
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(x_demo.shape, generator=g)
    teacher_ode = DPMSolverSampler(teacher, adapter, schedule, teacher_nfe, clipped_eps=True)
    teacher.eval()
    sampler.eval()
    x_t = teacher_ode(noise, cond)
    x_s = sampler(noise, cond)
    per_step = (x_s - x_t).pow(2).mean(dim=(0, *range(2, x_s.ndim))).tolist()  # (T,)
    report: dict[str, Any] = {
        "windows": int(len(idx)),
        "of_windows": int(total),
        "seed": seed,
        "teacher_sampler": f"DPM-Solver++(2M)-{teacher_nfe}, eps from clipped x0",
        "student_network_calls": int(getattr(sampler, "network_calls", 0)),
        "mse_student_vs_teacher": _mse(x_s, x_t),
        "mse_student_vs_teacher_per_step": per_step,
        "mse_teacher_vs_demo": _mse(x_t, x_demo),
        "mse_student_vs_demo": _mse(x_s, x_demo),
        "units": "normalised",
    }
    if unnormalize_action is not None:
        a_s, a_t, a_d = (unnormalize_action(x) for x in (x_s, x_t, x_demo))
        report["env_units"] = {
            "rmse_student_vs_teacher": _mse(a_s, a_t) ** 0.5,
            "rmse_teacher_vs_demo": _mse(a_t, a_d) ** 0.5,
            "rmse_student_vs_demo": _mse(a_s, a_d) ** 0.5,
        }
    for key, value in _numbers(report):
        if not np.isfinite(value):
            raise ValueError(f"fidelity report: {key} is {value} (expected a finite number)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "fidelity.json") as tmp:
        Path(tmp).write_text(json.dumps(report, indent=2))
    lines = [
        "# Open-loop fidelity (held-out windows, same noise)",
        "",
        f"{report['windows']} of {total} held-out windows; teacher: {report['teacher_sampler']}; "
        f"student: {report['student_network_calls']} network calls.",
        "",
        "| quantity | MSE (normalised actions) |",
        "|---|---:|",
        f"| student vs teacher (same noise) | {report['mse_student_vs_teacher']:.5f} |",
        f"| teacher vs demonstration | {report['mse_teacher_vs_demo']:.5f} |",
        f"| student vs demonstration | {report['mse_student_vs_demo']:.5f} |",
    ]
    if "env_units" in report:
        e = report["env_units"]
        lines += [
            "",
            f"In the environment's units (RMSE): student vs teacher {e['rmse_student_vs_teacher']:.4g}, "
            f"teacher vs demonstration {e['rmse_teacher_vs_demo']:.4g}, student vs demonstration "
            f"{e['rmse_student_vs_demo']:.4g}.",
        ]
    with atomic_path(out / "fidelity.md") as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    _plot(report, out / "fidelity.png")
    return report


def _numbers(d: Any, prefix: str = "") -> list[tuple[str, float]]:
    out: list[tuple[str, float]] = []
    if isinstance(d, dict):
        for k, v in d.items():
            out += _numbers(v, f"{prefix}{k}.")
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out += _numbers(v, f"{prefix}{i}.")
    elif isinstance(d, float):
        out.append((prefix.rstrip("."), d))
    return out


def _plot(report: dict[str, Any], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the plot is optional (the [plot] extra)
        return
    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = report["mse_student_vs_teacher_per_step"]
    ax.plot(range(len(steps)), steps, marker="o", label="student vs teacher (same noise)")
    ax.axhline(report["mse_teacher_vs_demo"], ls="--", color="gray", label="teacher vs demo")
    ax.set_xlabel("action step in the chunk")
    ax.set_ylabel("MSE (normalised)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


__all__ = ["fidelity_report"]
