"""Reports of an :class:`~policyprune.bench.analysis.Analysis`: rich tables in the layout of the
paper's Table 1, JSON (validated against the schema) and stacked-bar plots.

Example:
    Sketch, not run as a doctest (needs an analyze() result)::

        from rich.console import Console
        Console().print(*tables(analysis))
        write_json(analysis, "result.json"); write_plot(analysis, "result.png")
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ..atomic import atomic_path, check_output_path
from .analysis import Analysis, Comparison
from .flops import FLOPS_NOTE

NA = "n/a"


def fmt_ms(x: float | None) -> str:
    """Milliseconds with 3 significant digits, ``n/a`` for None.

    >>> fmt_ms(90.6), fmt_ms(0.9061), fmt_ms(None)
    ('90.6', '0.906', 'n/a')
    """
    if x is None:
        return NA
    return f"{x:.3g}" if x < 1000 else f"{x:,.0f}"


def _params(n: int) -> str:
    return f"{n / 1e6:.2f}"


def tables(result: Analysis | Comparison) -> list[Any]:
    """Rich renderables: Table 1 per analysis, then totals (and speedups when comparing).

    Sketch, not run as a doctest (needs an analyze() result)::

        Console().print(*tables(analyze(spec)))
    """
    if isinstance(result, Comparison):
        return [*tables(result.original), *tables(result.compressed), speedup_table(result)]
    return [component_table(result), totals_table(result)]


def component_table(a: Analysis) -> Any:
    """Table 1 layout: a column per component; params, GFLOPs, calls, latency per backend.

    Sketch, not run as a doctest (needs an analyze() result)::

        Console().print(component_table(result))
    """
    from rich.table import Table

    threads = a.settings.get("threads")
    table = Table(
        title=f"{a.model}  (batch {a.batch}, threads {threads})",
        caption=FLOPS_NOTE,
        title_justify="left",
    )
    table.add_column("")
    for c in a.components:
        table.add_column(c.name, justify="right")
    table.add_row("Parameter (M)", *[_params(c.params) for c in a.components])
    if any(c.active_params is not None for c in a.components):
        table.add_row(
            "Active param (M)",
            *[
                _params(c.active_params) if c.active_params is not None else ""
                for c in a.components
            ],
        )
    table.add_row("GFLOPs / call", *[f"{c.gflops_per_call:.4g}" for c in a.components])
    table.add_row("NFE (calls)", *[str(c.calls) for c in a.components])
    for b in a.backends:
        table.add_row(f"Latency / call (ms), {b}", *[fmt_ms(c.ms(b)) for c in a.components])
    for b in a.backends:
        table.add_row(f"Total latency (ms), {b}", *[fmt_ms(c.total_ms(b)) for c in a.components])
    return table


def totals_table(a: Analysis) -> Any:
    """Per backend: denoiser total (per call x NFE), whole sampler measured, total, reasons.

    Sketch, not run as a doctest (needs an analyze() result)::

        Console().print(totals_table(result))
    """
    from rich.table import Table

    table = Table(
        title=f"{a.model}: sampler {a.sampler.kind}, NFE {a.sampler.nfe}", title_justify="left"
    )
    for col in ("backend", "denoiser total (ms)", "whole sampler (ms)", "total (ms)", "basis"):
        table.add_column(col, justify="left" if col in ("backend", "basis") else "right")
    for b in a.backends:
        table.add_row(
            b,
            fmt_ms(a.denoiser_total_ms(b)),
            fmt_ms(a.sampler.ms(b)),
            fmt_ms(a.total_latency_ms(b)),
            a.total_basis(b),
        )
    reasons = _reasons(a)
    if reasons:
        table.caption = "\n".join(reasons)
    return table


def _reasons(a: Analysis) -> list[str]:
    seen: dict[str, list[str]] = {}
    for name, timed in [*((c.name, c) for c in a.components), ("sampler", a.sampler)]:
        for b, why in timed.unavailable.items():
            seen.setdefault(f"{b}: {why}", []).append(name)
    return [f"n/a {', '.join(names)} on {why}" for why, names in seen.items()]


def speedup_table(c: Comparison) -> Any:
    """Original vs compressed totals per backend and the speedup, measured in this run.

    Sketch, not run as a doctest (needs an analyze() result)::

        Console().print(speedup_table(compare(spec, small)))
    """
    from rich.table import Table

    table = Table(
        title=f"speedup: {c.original.model} -> {c.compressed.model}", title_justify="left"
    )
    for col in (
        "backend",
        "original (ms)",
        "compressed (ms)",
        "speedup",
        "denoiser orig (ms)",
        "denoiser comp (ms)",
        "denoiser speedup",
    ):
        table.add_column(col, justify="left" if col == "backend" else "right")
    for b in c.original.backends:
        s, d = c.speedup(b), c.speedup(b, "denoiser")
        table.add_row(
            b,
            fmt_ms(c.original.total_latency_ms(b)),
            fmt_ms(c.compressed.total_latency_ms(b)),
            NA if s is None else f"{s:.1f}x",
            fmt_ms(c.original.denoiser_total_ms(b)),
            fmt_ms(c.compressed.denoiser_total_ms(b)),
            NA if d is None else f"{d:.1f}x",
        )
    return table


def to_document(result: Analysis | Comparison) -> dict[str, Any]:
    """The JSON document (schema-checked).

    Sketch, not run as a doctest (needs an analyze() result)::

        to_document(result)["total_latency_ms"]
    """
    from .schema import check

    return check(result.to_json())


def write_json(result: Analysis | Comparison, path: str | os.PathLike) -> Path:
    """Write the schema-checked JSON document atomically; returns the path.

    Sketch, not run as a doctest (needs an analyze() result)::

        write_json(result, "analysis.json")
    """
    doc = to_document(result)
    with atomic_path(path, "--json path") as tmp:
        tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return Path(path)


def _bars(result: Analysis | Comparison) -> list[tuple[str, Analysis, str]]:
    if isinstance(result, Comparison):
        return [
            (f"{b}\n{tag}", a, b)
            for b in result.original.backends
            for tag, a in (("original", result.original), ("compressed", result.compressed))
        ]
    return [(b, result, b) for b in result.backends]


def _segment(a: Analysis, backend: str, name: str, encoders: list[str]) -> float:
    # Encoders draw their own totals; the last segment is the rest of the total, so each bar
    # is exactly the reported total (whole sampler when measured, else per call x NFE).
    if name in encoders:
        comp = next((c for c in a.components if c.name == name), None)
        return (comp.total_ms(backend) or 0.0) if comp else 0.0
    total = a.total_latency_ms(backend)
    if total is None:
        return 0.0
    return max(0.0, total - sum(_segment(a, backend, n, encoders) for n in encoders))


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend, or a ``RuntimeError`` naming the extra."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise RuntimeError(
            f"--plot needs matplotlib ({err}); install it with: pip install 'policyprune[plot]'"
        ) from None
    return plt


def save_png(fig: Any, out: Path) -> Path:
    """Lay out ``fig``, write it to ``out`` as a PNG atomically and close it; returns ``out``."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(out, "--plot path") as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return out


def write_plot(result: Analysis | Comparison, path: str | os.PathLike) -> Path:
    """Stacked bars per backend: one segment per encoder, then the sampler, summing to the
    reported total. Backends with no measurement are drawn empty and labelled ``n/a``.

    Sketch, not run as a doctest (needs an analyze() result)::

        write_plot(result, "latency.png")
    """
    out = check_output_path(path, "--plot path")
    plt = pyplot()
    bars = _bars(result)
    first = bars[0][1]
    names = [c.name for c in first.components if c.role == "encoder"]
    segments = [*names, "sampler (denoiser x NFE)"]
    fig, ax = plt.subplots(figsize=(max(4.0, 1.3 * len(bars) + 2), 4.0))
    bottoms = [0.0] * len(bars)
    for i, name in enumerate(segments):
        heights = [_segment(a, b, name, names) for _, a, b in bars]
        ax.bar(range(len(bars)), heights, bottom=bottoms, label=name, color=f"C{i}")
        bottoms = [x + h for x, h in zip(bottoms, heights)]
    for x, (_, a, b) in enumerate(bars):
        total = a.total_latency_ms(b)
        ax.annotate(
            fmt_ms(total) + ("" if total is None else " ms"),
            (x, bottoms[x]),
            ha="center",
            va="bottom",
            fontsize=8,
        )
    ax.set_xticks(range(len(bars)), [label for label, _, _ in bars], fontsize=8)
    ax.set_ylabel("latency per action chunk (ms)")
    ax.set_title(
        first.model
        if isinstance(result, Analysis)
        else f"{result.original.model} vs {result.compressed.model}",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    return save_png(fig, out)


__all__ = [
    "component_table",
    "fmt_ms",
    "speedup_table",
    "tables",
    "to_document",
    "totals_table",
    "write_json",
    "write_plot",
]
