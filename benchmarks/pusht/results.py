"""Write the Table-2-style results (markdown + JSON) and the Pareto plot from a sweep folder.

Columns: Method, Depth, Params (M), NFE, GFLOPs, latency (ms; ONNX Runtime CPU, batch 1, all
rows measured in one process), score ± std, success rate. ``score`` is the mean over eval
states of the per-episode max reward, averaged over seeds; ``±`` is the std over seeds when
there are several, else over states (the JSON has both).

Example:
    python -m benchmarks.pusht.results benchmarks/pusht/runs/full --out benchmarks/pusht/results
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from .measure import machine_info
from .policy import write_json

COLUMNS = (
    "Method",
    "Depth",
    "Params (M)",
    "NFE",
    "GFLOPs",
    "Latency (ms)",
    "Score ± std",
    "Success",
)


def collect(run_dir: Path) -> list[dict[str, Any]]:
    """One row per finished cell, in plan order, with its latency when measured."""
    from .sweep import plan_cells

    run_dir = Path(run_dir)
    lat_path = run_dir / "latency.json"
    latency = json.loads(lat_path.read_text())["cells"] if lat_path.is_file() else {}
    cfg_path = run_dir / "sweep_config.json"
    sweep_cfg = json.loads(cfg_path.read_text()) if cfg_path.is_file() else {}
    order = {
        c.name: i
        for i, c in enumerate(
            plan_cells(
                n_layer=sweep_cfg.get("teacher", {}).get("n_layer", 8),
                teacher_nfe=sweep_cfg.get("teacher_nfe", 100),
            )
        )
    }
    rows = []
    for path in sorted((run_dir / "cells").glob("*.json")):
        r = json.loads(path.read_text())
        ev = r["eval"]
        std = (
            ev["std_over_seeds"] if ev.get("std_over_seeds") is not None else ev["std_over_states"]
        )
        rows.append(
            {
                "cell": r["name"],
                "method": r["method"],
                "group": r["group"],
                "depth": r["depth"],
                "params_m": r["params_m"],
                "nfe": r["nfe"],
                "gflops": r["gflops"],
                "latency_ms": latency.get(r["name"], {}).get("median_ms"),
                "latency_extrapolated_from_nfe": latency.get(r["name"], {}).get(
                    "extrapolated_from_nfe"
                ),
                "score": ev["mean_score"],
                "score_std": std,
                "std_kind": "seeds" if ev.get("std_over_seeds") is not None else "states",
                "std_over_states": ev["std_over_states"],
                "success_rate": ev["success_rate"],
                "n_states": ev["n_states"],
                "seeds": ev["seeds"],
                "sampler": r["sampler"],
                "selection": r.get("selection"),
                "scheme": r.get("scheme"),
                "kept": (r.get("meta", {}).get("prune") or {}).get("kept"),
            }
        )
    return sorted(rows, key=lambda x: (x["group"] != "main", order.get(x["cell"], 99)))


def _fmt(v: Any, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def markdown(rows: list[dict[str, Any]], header: dict[str, Any], cap: int = 10) -> str:
    """The table as markdown, main rows then ablations, with the provenance above it."""
    lines = ["# Push-T (low-dim keypoints): LightDP compression of DP-T on CPU", ""]
    for k, v in header.items():
        lines.append(f"- **{k}**: {v}")
    for group, title in (("main", "Table 2 layout"), ("ablation", "Ablations")):
        sub = [r for r in rows if r["group"] == group]
        if not sub:
            continue
        lines += [
            "",
            f"## {title}",
            "",
            "| " + " | ".join(COLUMNS) + " |",
            "|" + "---|" * len(COLUMNS),
        ]
        for r in sub:
            sampler = {"cm": "CM", "ddim": "DDIM", "ddpm": "DDPM"}[r["sampler"]]
            lines.append(
                "| "
                + " | ".join(
                    [
                        r["method"],
                        str(r["depth"]),
                        _fmt(r["params_m"], ".2f"),
                        f"{r['nfe']} ({sampler})",
                        _fmt(r["gflops"], ".3f"),
                        ("≈" if r["latency_extrapolated_from_nfe"] else "")
                        + _fmt(r["latency_ms"], ".2f"),
                        f"{r['score']:.3f} ± {r['score_std']:.3f}",
                        f"{r['success_rate']:.2f}",
                    ]
                )
                + " |"
            )
    lines += [
        "",
        "± is the std over eval seeds (sampling noise) when there are several seeds, "
        "else over eval states. GFLOPs: whole sampler, batch 1, 2 FLOPs per "
        "multiply-add. Latency: whole sampler in ONNX Runtime (CPU, batch 1, 1 thread), "
        "median; rows measured back to back in one process. ≈: a sampler with more steps than "
        f"{cap} is timed as its {cap}-step graph and scaled linearly (the per-step graph is "
        "identical; an unrolled 100-step graph costs CPU-minutes and GBs to export).",
        "",
    ]
    return "\n".join(lines)


def write_results(
    run_dir: Path,
    out_dir: Path,
    config: dict[str, Any] | None = None,
    provenance: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """``pusht_table2.md`` / ``.json`` and ``pusht_pareto.png`` into ``out_dir``."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = collect(run_dir)
    lat_path = run_dir / "latency.json"
    lat = json.loads(lat_path.read_text()) if lat_path.is_file() else {}
    teacher_cfg = run_dir / "teacher" / "config.json"
    teacher = json.loads(teacher_cfg.read_text()) if teacher_cfg.is_file() else {}
    prov_path = run_dir / "provenance.json"
    if provenance is None and prov_path.is_file():
        provenance = json.loads(prov_path.read_text())
    prov = dict(provenance or {})
    header = {
        "commands (UTC start / end)": "; ".join(
            f"`{c['command']}` ({c.get('started_at', '?')} / "
            f"{c.get('finished_at') or 'running or interrupted'})"
            for c in prov.get("invocations", [])
        )
        or "—",
        "run folder": str(run_dir),
        "machine": json.dumps(lat.get("machine") or machine_info()),
        "latency measured at": lat.get("measured_at", "not measured"),
        "teacher": f"{teacher.get('model', {})}; {teacher.get('step', '?')} steps, "
        f"{teacher.get('train_minutes', 0):.0f} min",
        "eval": (f"{rows[0]['n_states']} test states x seeds {rows[0]['seeds']}" if rows else "—"),
    }
    md = out_dir / "pusht_table2.md"
    md.write_text(markdown(rows, header, (config or {}).get("latency_max_graph_nfe", 10)))
    js = out_dir / "pusht_table2.json"
    write_json(
        js,
        {
            "rows": rows,
            "provenance": prov,
            "header": header,
            "config": config,
            "latency": lat,
            "teacher": teacher,
        },
    )
    paths = {"markdown": md, "json": js}
    try:
        from .plot import pareto_plot

        paths["plot"] = pareto_plot(rows, out_dir / "pusht_pareto.png")
    except ImportError:  # matplotlib is optional ([plot] extra)
        pass
    return paths


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Write the Push-T results table and plot")
    p.add_argument("run", type=Path)
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    a = p.parse_args(argv)
    cfg = a.run / "sweep_config.json"
    print(write_results(a.run, a.out, json.loads(cfg.read_text()) if cfg.is_file() else None))


if __name__ == "__main__":
    main()
