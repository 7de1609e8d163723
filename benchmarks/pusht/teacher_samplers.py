"""Teacher sampler audit (#15 item 1): the Push-T teacher under every sampler the library has.

Rolls out one teacher checkpoint on the Diffusion Policy test states with DDPM-100, DDIM at
100/20/10/4 steps with the network's epsilon ("as diffusers' default") and with epsilon
re-derived from the clipped x0 (``clipped_eps``), stochastic DDIM (eta 0.5 / 1) at 100 steps and
DPM-Solver++(2M) at 10 and 20 steps (both epsilon variants). Same states, same seeds for every
row. Seeds run in the outer loop and the result file is rewritten after every (seed, row), so a
run cut short keeps a whole table on its first seeds; a rerun skips what is already measured on
the same teacher step. Disjoint ``--rows`` can run as parallel processes and be joined with
``--merge``; ratios to DDPM-100 are paired (on the seeds both rows measured).

Usage::

    python -m benchmarks.pusht.teacher_samplers --threads 1            # the full audit
    python -m benchmarks.pusht.teacher_samplers --rows ddpm-100 ddim-10 --states 5 --seeds 0 \\
        --out /tmp/smoke                                                # a quick look
    python -m benchmarks.pusht.teacher_samplers --merge /tmp/part_a /tmp/part_b   # join parts

Writes ``<out>.json`` (rows + header: command, date, machine load, teacher step) and
``<out>.md`` (the table and what it says).

Example:
    >>> [r.name for r in ROWS][:3]
    ['ddpm-100', 'ddim-100', 'ddim-100-clipeps']
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from policyprune import get_adapter
from policyprune.bench.latency import torch_threads
from policyprune.sampling import DDIMSampler, DDPMSampler, DPMSolverSampler

from .env_runner import evaluate, load_eval_states
from .measure import machine_info
from .policy import ChunkPolicy, load_checkpoint, write_json

HERE = Path(__file__).resolve().parent
VENDORED_STATES = HERE / "data" / "pusht_eval_states.json"
DEFAULT_TEACHER = HERE / "runs" / "full" / "teacher"
DEFAULT_OUT = HERE / "results" / "teacher_samplers"
#: within this fraction of DDPM-100 counts as "as good as the stochastic sampler" (#15)
TOLERANCE = 0.03


@dataclass(frozen=True)
class Row:
    """One sampler setting: ``kind`` (``ddpm`` / ``ddim`` / ``dpmpp_2m``), steps, options."""

    name: str
    kind: str
    nfe: int
    clipped_eps: bool = False
    eta: float = 0.0

    @property
    def deterministic(self) -> bool:
        return self.kind != "ddpm" and self.eta == 0

    def sampler(self, model: torch.nn.Module, schedule: Any) -> torch.nn.Module:
        """The sampler of this row on ``model``."""
        adapter = get_adapter(model)
        if self.kind == "ddpm":
            return DDPMSampler(model, adapter, schedule, self.nfe)
        if self.kind == "ddim":
            return DDIMSampler(
                model, adapter, schedule, self.nfe, eta=self.eta, clipped_eps=self.clipped_eps
            )
        return DPMSolverSampler(model, adapter, schedule, self.nfe, clipped_eps=self.clipped_eps)

    def label(self) -> str:
        name = {"ddpm": "DDPM", "ddim": "DDIM", "dpmpp_2m": "DPM-Solver++(2M)"}[self.kind]
        if self.kind == "ddpm":
            return f"{name}-{self.nfe} (stochastic)"
        eps = "eps from clipped x0" if self.clipped_eps else "network eps"
        eta = f", eta {self.eta:g} (stochastic)" if self.eta else ""
        return f"{name}-{self.nfe}, {eps}{eta}"


def _rows() -> list[Row]:
    rows = [Row("ddpm-100", "ddpm", 100)]
    rows += [Row("ddim-100", "ddim", 100), Row("ddim-100-clipeps", "ddim", 100, True)]
    for nfe in (10, 20):
        rows += [
            Row(f"dpmpp2m-{nfe}", "dpmpp_2m", nfe),
            Row(f"dpmpp2m-{nfe}-clipeps", "dpmpp_2m", nfe, True),
        ]
    for nfe in (20, 10, 4):
        rows += [Row(f"ddim-{nfe}", "ddim", nfe), Row(f"ddim-{nfe}-clipeps", "ddim", nfe, True)]
    rows += [
        Row("ddim-100-eta0.5", "ddim", 100, eta=0.5),
        Row("ddim-100-eta1", "ddim", 100, eta=1.0),
    ]
    return rows


#: The audit's rows, cheapest-to-decide first after the references (a cut-short run keeps them).
ROWS: list[Row] = _rows()


def default_states() -> Path:
    """The vendored eval states (committed in ``benchmarks/pusht/data/``)."""
    return VENDORED_STATES


def _load(out: Path, step: int | None) -> dict[str, Any]:
    path = out.with_suffix(".json")
    if path.is_file():
        data = json.loads(path.read_text())
        if data.get("teacher", {}).get("step") == step:
            return data
    return {}


def paired_ratio(row: dict[str, Any], ref: dict[str, Any]) -> tuple[float, int]:
    """``row``'s mean score over ``ref``'s on the seeds both measured, and how many.

    >>> paired_ratio({"seeds": [0, 1], "per_seed_mean": [0.4, 0.6]},
    ...              {"seeds": [1], "per_seed_mean": [0.5]})
    (1.2, 1)
    """
    common = [s for s in row["seeds"] if s in ref["seeds"]]
    if not common:
        return float("nan"), 0
    mine = sum(row["per_seed_mean"][row["seeds"].index(s)] for s in common)
    theirs = sum(ref["per_seed_mean"][ref["seeds"].index(s)] for s in common)
    return (mine / theirs if theirs > 0 else float("nan")), len(common)


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The best deterministic row by its paired ratio to DDPM-100 (same seeds), and whether it
    is within :data:`TOLERANCE`.

    >>> summarize([{"row": "ddpm-100", "seeds": [0], "per_seed_mean": [0.5],
    ...             "deterministic": False},
    ...            {"row": "ddim-10", "seeds": [0], "per_seed_mean": [0.49],
    ...             "deterministic": True}])["within"]
    True
    """
    ref = next((r for r in rows if r["row"] == "ddpm-100" and r["seeds"]), None)
    if ref is None:
        return {}
    scored = []
    for r in rows:
        if r["deterministic"] and r["seeds"]:
            ratio, n = paired_ratio(r, ref)
            if n:
                scored.append((ratio, n, r))
    if not scored:
        return {}
    ratio, n, best = max(scored, key=lambda t: t[0])
    return {
        "reference": "ddpm-100",
        "reference_score": sum(ref["per_seed_mean"]) / len(ref["per_seed_mean"]),
        "best_deterministic": best["row"],
        "best_deterministic_score": sum(best["per_seed_mean"]) / len(best["per_seed_mean"]),
        "best_vs_reference": ratio,
        "paired_seeds": n,
        "tolerance": TOLERANCE,
        "within": bool(ratio >= 1 - TOLERANCE),
        "ranking": [[r["row"], round(q, 4), k] for q, k, r in sorted(scored, key=lambda t: -t[0])],
    }


def to_markdown(data: dict[str, Any]) -> str:
    """The result file as a markdown table with its header and verdict."""
    t = data["teacher"]
    lines = [
        "# Push-T teacher: sampler audit (#15 item 1)",
        "",
        f"- **command**: `{data['command']}`",
        f"- **measured**: {data['started']} to {data.get('finished', '(running)')}",
        f"- **teacher**: `{t['path']}`"
        + (f" (a copy of `{t['source']}`)" if t.get("source") else "")
        + f", training step {t['step']} of {t['planned_steps']}"
        + ("" if t["finished"] else " (**intermediate checkpoint**: training was still running)"),
        f"- **states**: {data['n_states']} Diffusion Policy test states (`{data['states_file']}`)"
        f" x seeds {data['seeds']}; torch threads {data['threads']}",
        f"- **machine**: {json.dumps(data['machine'])}; load average (1 min) at the start "
        f"{data['load_start']:.2f}, at the end {data.get('load_end', float('nan')):.2f}",
        "",
        "| row | sampler | NFE | seeds | score (mean over seeds) | std over seeds | success | "
        "vs DDPM-100 | wall s |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    ref = next((r for r in data["rows"] if r["row"] == "ddpm-100" and r["seeds"]), None)
    for r in data["rows"]:
        if not r["seeds"]:
            continue
        ratio, n = paired_ratio(r, ref) if ref else (float("nan"), 0)
        rel = f"{100 * ratio:.1f} % ({n} seeds)" if n else "—"
        lines.append(
            f"| `{r['row']}` | {r['label']} | {r['nfe']} | {len(r['seeds'])} | "
            f"{r['mean_score']:.3f} | "
            f"{r['std_over_seeds']:.3f} | {r['success_rate']:.2f} | {rel} | {r['wall_s']:.0f} |"
        )
    s = data.get("summary") or {}
    if s:
        verdict = "within" if s["within"] else "NOT within"
        lines += [
            "",
            f"Best deterministic sampler: `{s['best_deterministic']}` "
            f"({s['best_deterministic_score']:.3f}; {100 * s['best_vs_reference']:.1f} % of "
            f"DDPM-100 on the {s['paired_seeds']} seed(s) both measured; DDPM-100 "
            f"{s['reference_score']:.3f}): {verdict} {100 * s['tolerance']:.0f} % of DDPM-100.",
        ]
    lines += [
        "",
        "Score: max coverage reward per episode (Diffusion Policy protocol, 300 steps), mean over "
        "states then over seeds; success: coverage > 0.95. DDIM eta = 1 with epsilon from the "
        "clipped x0 is DDPM itself (tests/test_sampling.py), so the eta rows use the network's "
        "epsilon. Every row uses the same states and seeds; seed s seeds the sampler's noise.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Push-T teacher sampler audit")
    p.add_argument("--teacher", type=Path, default=DEFAULT_TEACHER)
    p.add_argument(
        "--source", default=None, help="where --teacher was copied from (a snapshot of a run)"
    )
    p.add_argument("--states-file", type=Path, default=None)
    p.add_argument("--states", type=int, default=50)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--rows", nargs="+", default=None, choices=[r.name for r in ROWS])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--max-steps", type=int, default=300)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="result path without suffix")
    p.add_argument("--merge", type=Path, nargs="+", default=None, help="join these results")
    a = p.parse_args(argv)
    if a.merge:
        merge(a.merge, a.out)
        return
    command = "python -m benchmarks.pusht.teacher_samplers " + shlex.join(
        argv if argv is not None else sys.argv[1:]
    )
    states_file = a.states_file or default_states()
    states = load_eval_states(states_file, "test")[: a.states]
    model, normalizer, cfg, meta = load_checkpoint(a.teacher)
    schedule = cfg.schedule()
    step = meta.get("step")
    data = _load(a.out, step) or {
        "command": command,
        "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "teacher": {
            "path": str(a.teacher),
            "source": a.source,
            "step": step,
            "planned_steps": meta.get("train", {}).get("steps"),
            "finished": bool(meta.get("finished")),
            "train_minutes": meta.get("train_minutes"),
        },
        "states_file": os.path.relpath(states_file, HERE.parents[1])
        if states_file.is_relative_to(HERE.parents[1])
        else str(states_file),
        "n_states": int(len(states)),
        "seeds": list(a.seeds),
        "threads": a.threads,
        "max_steps": a.max_steps,
        "machine": machine_info(),
        "load_start": os.getloadavg()[0],
        "rows": [],
    }
    rows = {r["row"]: r for r in data["rows"]}
    todo = [r for r in ROWS if a.rows is None or r.name in a.rows]
    for row in todo:
        if row.name not in rows:
            rows[row.name] = _entry(row, step)
            data["rows"].append(rows[row.name])
    samplers = {row.name: row.sampler(model, schedule) for row in todo}
    # seed-major, written after every (seed, row): a cut-short run keeps a whole table on the
    # first seeds rather than all seeds of the first rows
    with torch_threads(a.threads):
        for seed in a.seeds:
            for row in todo:
                entry = rows[row.name]
                if seed in entry["seeds"]:
                    continue
                t0 = time.time()
                ev = evaluate(
                    lambda sd, sampler=samplers[row.name]: ChunkPolicy(
                        sampler, normalizer, cfg.n_obs_steps, cfg.n_action_steps, sd
                    ),
                    states,
                    [seed],
                    progress=False,
                    n_obs_steps=cfg.n_obs_steps,
                    n_action_steps=cfg.n_action_steps,
                    max_steps=a.max_steps,
                )
                _add_seed(entry, seed, ev["per_seed"][0], time.time() - t0)
                data["summary"] = summarize(data["rows"])
                data["load_end"] = os.getloadavg()[0]
                data["finished"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
                _write(a.out, data)
                print(
                    f"{row.name:>20} seed {seed}: score {entry['per_seed_mean'][-1]:.3f}; "
                    f"row so far {entry['mean_score']:.3f} over {len(entry['seeds'])} seed(s)",
                    flush=True,
                )
    _write(a.out, data)


def _entry(row: Row, step: int | None) -> dict[str, Any]:
    return {
        "row": row.name,
        "label": row.label(),
        "kind": row.kind,
        "nfe": row.nfe,
        "clipped_eps": row.clipped_eps,
        "eta": row.eta,
        "deterministic": row.deterministic,
        "teacher_step": step,
        "seeds": [],
        "per_seed_mean": [],
        "per_seed_success": [],
        "per_seed_scores": [],
        "mean_score": None,
        "std_over_seeds": None,
        "success_rate": None,
        "wall_s": 0.0,
    }


def _add_seed(entry: dict[str, Any], seed: int, run: dict[str, Any], wall: float) -> None:
    import numpy as np

    entry["seeds"].append(seed)
    entry["per_seed_mean"].append(run["mean_score"])
    entry["per_seed_success"].append(run["success_rate"])
    entry["per_seed_scores"].append(run["scores"])
    means = np.array(entry["per_seed_mean"])
    entry["mean_score"] = float(means.mean())
    entry["std_over_seeds"] = float(means.std())
    entry["success_rate"] = float(np.mean(entry["per_seed_success"]))
    entry["wall_s"] += wall


def merge(parts: list[Path], out: Path) -> dict[str, Any]:
    """Join result files of one teacher step measured by parallel runs (disjoint rows) into
    ``out``, rows in :data:`ROWS` order."""
    datas = [json.loads(p.with_suffix(".json").read_text()) for p in parts]
    steps = {d["teacher"]["step"] for d in datas}
    if len(steps) != 1:
        raise ValueError(f"merge: the parts hold different teacher steps {sorted(steps)}")
    merged = dict(datas[0])
    by_name = {r["row"]: r for d in datas for r in d["rows"]}
    merged["rows"] = [by_name[r.name] for r in ROWS if r.name in by_name]
    merged["command"] = " ; ".join(d["command"] for d in datas)
    merged["started"] = min(d["started"] for d in datas)
    merged["finished"] = max(d.get("finished", d["started"]) for d in datas)
    merged["load_start"] = max(d["load_start"] for d in datas)
    merged["load_end"] = max(d.get("load_end", float("nan")) for d in datas)
    merged["parallel_runs"] = len(datas)
    merged["summary"] = summarize(merged["rows"])
    _write(out, merged)
    return merged


def _write(out: Path, data: dict[str, Any]) -> None:
    from .policy import atomic_write

    write_json(out.with_suffix(".json"), data)
    atomic_write(out.with_suffix(".md"), lambda p: Path(p).write_text(to_markdown(data)))


if __name__ == "__main__":
    main()
