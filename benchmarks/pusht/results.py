"""Write the Table-2-style results (markdown + JSON) and the Pareto plot from a sweep folder.

Columns: Method, Depth, Params (M), NFE, GFLOPs, latency (ms; ONNX Runtime CPU, batch 1, all
rows measured in one process), score ± std, retention (score / the teacher's), success rate;
then the issue's targets, checked against the measured rows (:func:`check_targets`). ``score`` is the mean over eval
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

from .measure import LATENCY_PER_ROUND, machine_info
from .policy import atomic_write, write_json

COLUMNS = (
    "Method",
    "Depth",
    "Params (M)",
    "NFE",
    "GFLOPs",
    "Latency (ms)",
    "Score ± std",
    "Retention",
    "Success",
    "px to ODE / data",
)
#: The issue's targets: (label, cell, minimum retention of the teacher's score).
RETENTION_TARGETS = (
    ("D4/4-8 x NFE 4 keeps >= 99 % of the teacher's score", "lightdp-4-8-cm4", 0.99),
    ("D2/2-8 x NFE 4 keeps >= 97 % of the teacher's score", "lightdp-2-8-cm4", 0.97),
)
#: Selection ablations that should order learned >= SVD-only >= first-N.
ORDER_TARGETS = (
    (
        "D4: learned gates >= SVD-only >= first-N",
        ("lightdp-4-8-cm4", "svd-4-8-cm4", "first-4-8-cm4"),
    ),
    (
        "D2: learned gates >= SVD-only >= first-N",
        ("lightdp-2-8-cm4", "svd-2-8-cm4", "first-2-8-cm4"),
    ),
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
        ol_path = run_dir / "fidelity" / path.name
        ol = json.loads(ol_path.read_text()) if ol_path.is_file() else {}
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
                "ode_px": ol.get("ode_px"),
                "data_px": ol.get("data_px"),
            }
        )
    teacher = teacher_row(rows)
    for r in rows:  # retention = score / the teacher's (as trained: DDPM, all steps)
        r["retention"] = r["score"] / teacher["score"] if teacher and teacher["score"] else None
    return sorted(rows, key=lambda x: (x["group"] != "main", order.get(x["cell"], 99)))


def teacher_row(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The teacher as trained (DDPM, all steps): the row every retention is relative to.

    >>> teacher_row([{"cell": "teacher-ddim4"}, {"cell": "teacher-ddpm100"}])["cell"]
    'teacher-ddpm100'
    """
    return next((r for r in rows if r["cell"].startswith("teacher-ddpm")), None)


def check_targets(rows: list[dict[str, Any]], floor: float | None = None) -> list[dict[str, Any]]:
    """The issue's targets against the measured rows: ``met`` is None while a cell is missing.

    ``within_noise`` marks comparisons whose gap is smaller than the summed seed stds. With the
    no-op ``floor`` score (:mod:`.floor`), the retention cells are also shown above that floor.

    >>> rows = [{"cell": "lightdp-4-8-cm4", "retention": 0.995, "score": 0.5, "score_std": 0.01}]
    >>> [t["met"] for t in check_targets(rows)]
    [True, None, None, None]
    """
    by = {r["cell"]: r for r in rows}
    out = []
    for label, cell, minimum in RETENTION_TARGETS:
        r = by.get(cell)
        ret = r.get("retention") if r else None
        out.append(
            {
                "target": label,
                "measured": None if ret is None else f"{100 * ret:.1f} %",
                "met": None if ret is None else bool(ret >= minimum),
                "within_noise": None,
            }
        )
    for label, cells in ORDER_TARGETS:
        rs = [by.get(c) for c in cells]
        if any(r is None for r in rs):
            out.append({"target": label, "measured": None, "met": None, "within_noise": None})
            continue
        scores = [r["score"] for r in rs]
        broken = [(a, b) for a, b in zip(rs, rs[1:]) if a["score"] < b["score"]]
        out.append(
            {
                "target": label,
                "measured": " vs ".join(f"{v:.3f}" for v in scores),
                "met": not broken,
                # True only when every broken pair's gap is below the summed seed stds
                "within_noise": bool(broken)
                and all(
                    b["score"] - a["score"] < a["score_std"] + b["score_std"] for a, b in broken
                ),
                "broken": [
                    f"{a['method']} < {b['method']} by {b['score'] - a['score']:.3f} "
                    f"(seed stds {a['score_std']:.3f} + {b['score_std']:.3f})"
                    for a, b in broken
                ],
            }
        )
    # Pruning alone, compared at the same sampler (DDIM 4), separates what depth pruning keeps
    # from what distillation and the ODE reading of the teacher cost.
    ddim4 = by.get("teacher-ddim4")
    for depth, cell in (("D4/4-8", "gates-4-8-ddim4"), ("D2/2-8", "gates-2-8-ddim4")):
        r = by.get(cell)
        if r is not None and ddim4 is not None and ddim4["score"]:
            out.append(
                _reference(
                    f"{depth} pruned, not distilled, vs. the teacher, both sampled with DDIM 4",
                    r["score"] / ddim4["score"],
                )
            )
    teacher = teacher_row(rows)
    if floor is not None and teacher is not None and teacher["score"] > floor:
        for label, cell, _ in RETENTION_TARGETS:
            r = by.get(cell)
            if r is not None:
                out.append(
                    _reference(
                        f"{label.split(' keeps')[0]}: its gain over the no-op floor "
                        f"({floor:.3f}) vs. the teacher's",
                        (r["score"] - floor) / (teacher["score"] - floor),
                    )
                )
    ode = by.get("teacher-ddim100")
    if ode is not None and ode.get("retention") is not None:
        # Consistency distillation follows the teacher's probability-flow ODE (DDIM), so the
        # teacher sampled with that ODE is the level a distilled student is expected to reach.
        out.append(
            _reference(
                "the teacher's ODE (DDIM, all steps), which distillation follows, vs. its DDPM "
                "sampler",
                ode["retention"],
            )
        )
    return out


def _reference(label: str, ratio: float) -> dict[str, Any]:
    """A reference row of the targets table: a measured ratio, not a target."""
    return {
        "target": f"(diagnostic) {label}",
        "measured": f"{100 * ratio:.1f} %",
        "met": None,
        "within_noise": None,
        "diagnostic": True,
    }


def teacher_curve(log: Path) -> list[dict[str, Any]]:
    """The teacher's checkpoint log (step, minutes, losses, quick-eval scores); [] if absent."""
    if not Path(log).is_file():
        return []
    keep = ("step", "minutes", "loss", "val_loss_ema", "eval_mean_score", "eval_states")
    rows = [json.loads(line) for line in Path(log).read_text().splitlines() if line.strip()]
    return [{k: r[k] for k in keep if k in r} for r in rows if "val_loss_ema" in r]


def _fmt(v: Any, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def markdown(
    rows: list[dict[str, Any]], header: dict[str, Any], cap: int = 4, floor: float | None = None
) -> str:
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
                        _fmt(None if r["retention"] is None else 100 * r["retention"], ".1f")
                        + ("" if r["retention"] is None else " %"),
                        f"{r['success_rate']:.2f}",
                        f"{_fmt(r.get('ode_px'), '.1f')} / {_fmt(r.get('data_px'), '.1f')}",
                    ]
                )
                + " |"
            )
    lines += ["", "## Targets", "", "| Target | Measured | Met |", "|---|---|---|"]
    for t in check_targets(rows, floor):
        met = {None: "not measured yet", True: "yes", False: "**no**"}[t["met"]]
        if t.get("diagnostic"):
            met = "(reference, not a target)"
        if t.get("broken"):
            met += ": " + "; ".join(t["broken"])
            met += " (within seed noise)" if t["within_noise"] else " (beyond seed noise)"
        lines.append(f"| {t['target']} | {t['measured'] or '—'} | {met} |")
    lines += [
        "",
        "Retention: score / the teacher's score (DP-T as trained: DDPM, all steps). "
        "± is the std over eval seeds (sampling noise) when there are several seeds, "
        "else over eval states. GFLOPs: whole sampler, batch 1, 2 FLOPs per "
        "multiply-add. Latency: whole sampler in ONNX Runtime (CPU, batch 1, 1 thread), "
        "median; all rows loaded in one process and timed round-robin "
        f"({LATENCY_PER_ROUND} calls per row per round), so a slowdown of the machine hits every row alike. ≈: a sampler with more "
        "steps than "
        f"{cap} is timed as its {cap}-step graph and scaled linearly (the per-step graph is "
        "identical; an unrolled 100-step graph costs CPU-minutes and GBs to export). "
        "px to ODE / data: open-loop, on 512 validation windows with the same noise for every "
        "row, the mean distance (px of the 512-px workspace) of the executed actions to the "
        "teacher's DDIM endpoint with all steps (what distillation learns to reach; stochastic "
        "samplers, DDPM and CM with NFE > 1, add their own spread) and to the demonstrations.",
        "",
    ]
    return "\n".join(lines)


def write_results(
    run_dir: Path,
    out_dir: Path,
    config: dict[str, Any] | None = None,
    provenance: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """``pusht_table2.md`` / ``.json``, ``pusht_pareto.png`` and the rollout strips
    (``strips/*.png``, first test state) into ``out_dir``."""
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
    curve = teacher_curve(run_dir / "teacher" / "log.jsonl")
    floor_path = run_dir / "floor.json"
    floor_run = json.loads(floor_path.read_text()) if floor_path.is_file() else None
    floor = floor_run["mean_score"] if floor_run else None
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
        "teacher training curve (step: validation loss of the EMA weights (score on "
        f"{(teacher.get('train') or {}).get('eval_states', '?')} test states, DDIM "
        f"{(teacher.get('train') or {}).get('eval_nfe', '?')}))": "; ".join(
            f"{c['step']}: {c['val_loss_ema']:.4f}"
            + (f" ({c['eval_mean_score']:.3f})" if "eval_mean_score" in c else "")
            for c in curve
            if "eval_mean_score" in c or c is curve[-1]
        )
        or "—",
        "eval": (f"{rows[0]['n_states']} test states x seeds {rows[0]['seeds']}" if rows else "—"),
        "no-op floor (hold the agent still; `python -m benchmarks.pusht.floor`)": "—"
        if floor_run is None
        else f"score {floor:.3f}, success {floor_run['success_rate']:.2f} "
        "(test states whose block already overlaps the goal)",
    }
    md = out_dir / "pusht_table2.md"
    text = markdown(rows, header, (config or {}).get("latency_max_graph_nfe", 4), floor)
    atomic_write(md, lambda p: Path(p).write_text(text))
    js = out_dir / "pusht_table2.json"
    write_json(
        js,
        {
            "rows": rows,
            "targets": check_targets(rows, floor),
            "floor": floor_run,
            "provenance": prov,
            "header": header,
            "config": config,
            "latency": lat,
            "teacher": teacher,
            "teacher_curve": curve,
        },
    )
    paths = {"markdown": md, "json": js}
    for png in sorted((run_dir / "strips").glob("*.png")):  # rollout strips, for a look
        dest = out_dir / "strips" / png.name
        dest.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(dest, lambda p, src=png: Path(p).write_bytes(src.read_bytes()))
        paths[f"strip {png.stem}"] = dest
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
