"""Score vs latency of every sweep row, with the Pareto front (needs matplotlib).

Example:
    Sketch, not run as a doctest (it needs a finished sweep folder)::

        pareto_plot(collect(run_dir), Path("pusht_pareto.png"))
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of points no other point beats (lower latency and higher-or-equal score).

    >>> pareto_front([(1.0, 0.5), (2.0, 0.9), (3.0, 0.8)])
    [0, 1]
    """
    order = sorted(range(len(points)), key=lambda i: (points[i][0], -points[i][1]))
    front, best = [], float("-inf")
    for i in order:
        if points[i][1] > best:
            front.append(i)
            best = points[i][1]
    return sorted(front, key=lambda i: points[i][0])


def pareto_plot(rows: list[dict[str, Any]], path: Path) -> Path:
    """Scatter (log latency, score ± std) with the front drawn; rows without latency skipped."""
    import matplotlib

    matplotlib.use("Agg")  # headless
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r.get("latency_ms")]
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    colors = {"main": "tab:blue", "ablation": "tab:gray"}
    for r in rows:
        ax.errorbar(
            r["latency_ms"],
            r["score"],
            yerr=r["score_std"],
            fmt="o",
            capsize=2,
            color=colors.get(r["group"], "k"),
            alpha=0.85,
        )
        ax.annotate(
            f"{r['method']} NFE{r['nfe']}",
            (r["latency_ms"], r["score"]),
            fontsize=6,
            xytext=(3, 3),
            textcoords="offset points",
        )
    if rows:
        front = pareto_front([(r["latency_ms"], r["score"]) for r in rows])
        ax.plot(
            [rows[i]["latency_ms"] for i in front],
            [rows[i]["score"] for i in front],
            "--",
            color="tab:red",
            label="Pareto front",
        )
        ax.legend(loc="lower right")
    ax.set_xscale("log")
    ax.set_xlabel("latency per action chunk (ms, ONNX Runtime CPU, batch 1)")
    ax.set_ylabel("Push-T score (mean max coverage reward)")
    ax.set_title("Push-T: score vs latency (blue: Table 2 rows, grey: ablations)")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=150)
    plt.close(fig)
    return path
