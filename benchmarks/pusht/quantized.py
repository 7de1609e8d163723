"""Closed-loop Push-T scores of quantised students (issue #18 item 4, the quality half).

Each student of Table 2 is exported to ONNX (fp32, parity-checked) and quantised with
:func:`policyprune.deploy.quantize.quantize_onnx`; the ONNX Runtime graph then drives the
Push-T rollouts on Table 2's states and seeds (50 test + 50 held-out, seeds 0-2), its noise drawn
from the same seeded generator as the torch policy's. Retention is against the teacher's
DDPM-100 row of ``pusht_table2.json`` (paired bootstrap over states, as Table 2), next to the
student's own fp32 torch row from the same file: the issue asks for the quantised students'
retention to stay within the paired interval of their fp32 rows.

Usage::

    python -m benchmarks.pusht.quantized --students \\
        benchmarks/pusht/results/students/4-8-learned+ddpm6000-traj-4 --precisions fp32 int8-dynamic
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import shlex
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policyprune.bench import machine_info
from policyprune.deploy import export, ort_session
from policyprune.deploy.quantize import quantize_onnx

from .env_runner import evaluate
from .policy import ChunkPolicy, atomic_write, write_json
from .table2 import (
    STATES_FILE,
    Teacher,
    bootstrap_retention,
    load_states,
    load_student_info,
    load_student_model,
    student_sampler,
)

HERE = Path(__file__).resolve().parent
TABLE = HERE / "results" / "pusht_table2.json"


class OrtSampler:
    """An exported sampler graph behind the ``sample(cond, generator)`` a :class:`ChunkPolicy`
    calls: the noise is drawn as :meth:`policyprune.sampling.Sampler.sample` draws it."""

    def __init__(self, path: Path, action_shape: tuple[int, ...]) -> None:
        self.session = ort_session(path, threads=1)
        self.names = [i.name for i in self.session.get_inputs()]
        if set(self.names) != {"cond", "noise"}:
            raise ValueError(f"{path}: expected inputs cond and noise, got {self.names}")
        self.action_shape = action_shape

    def eval(self) -> OrtSampler:
        return self

    def sample(self, cond: dict[str, torch.Tensor], generator: torch.Generator) -> torch.Tensor:
        c = cond["cond"]
        noise = torch.randn((c.shape[0], *self.action_shape), generator=generator)
        feeds = {"cond": c.numpy(), "noise": noise.numpy()}
        (out,) = self.session.run(None, feeds)
        return torch.from_numpy(out)


def score(sampler: Any, teacher: Teacher, states: dict[str, np.ndarray], seeds: list[int]) -> dict:
    cfg = teacher.cfg
    out = {}
    for split, st in states.items():
        ev = evaluate(
            lambda s: ChunkPolicy(
                sampler, teacher.normalizer, cfg.n_obs_steps, cfg.n_action_steps, s
            ),
            st,
            seeds,
            progress=False,
            n_obs_steps=cfg.n_obs_steps,
            n_action_steps=cfg.n_action_steps,
        )
        out[split] = np.array([r["scores"] for r in ev["per_seed"]])  # (seeds, states)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--students", nargs="+", type=Path, required=True)
    p.add_argument("--precisions", nargs="+", default=["fp32", "int8-dynamic"])
    p.add_argument("--teacher", type=Path, default=HERE / "results" / "teacher")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    command = "python -m benchmarks.pusht.quantized " + " ".join(
        map(shlex.quote, sys.argv[1:] if argv is None else argv)
    )
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    table = json.loads(TABLE.read_text())
    rows_by_student = {r.get("student"): r for r in table["rows"]}
    teacher_row = table["rows"][0]
    splits = ["test", "held_out"]
    t_scores = np.concatenate(
        [np.asarray(teacher_row["splits"][s]["per_seed_scores"]) for s in splits], 1
    )
    teacher = Teacher.load(a.teacher)
    states = load_states(STATES_FILE, splits)
    results = []
    for d in a.students:
        info = load_student_info(d)
        model, _ = load_student_model(d, teacher.cfg)
        nfe = int(info["nfes"][0])
        sampler = student_sampler(model, teacher.cfg, info, nfe)
        base = rows_by_student.get(str(d))
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / "fp32.onnx"
            cond = {"cond": torch.zeros(1, teacher.cfg.n_obs_steps, teacher.cfg.obs_dim)}
            export(sampler, src, cond=cond, parity_draws=2)
            for prec in a.precisions:
                path, q = src, None
                if prec != "fp32":
                    path = Path(tmp) / f"{prec}.onnx"
                    q = quantize_onnx(src, path, prec)
                got = score(OrtSampler(path, tuple(sampler.action_shape)), teacher, states, a.seeds)
                s = np.concatenate([got[k] for k in splits], 1)
                b = bootstrap_retention(s, t_scores)
                row = {
                    "student": str(d),
                    "nfe": nfe,
                    "precision": prec,
                    "runtime": "onnxruntime",
                    "score": float(s.mean()),
                    "splits": {k: float(got[k].mean()) for k in splits},
                    "retention": b["retention"],
                    "retention_ci95": b["ci95"],
                    "fp32_torch_row": None
                    if base is None
                    else {
                        "cell": base["cell"],
                        "retention": base["retention"],
                        "ci95": base["retention_ci95"],
                    },
                    "quantize": None if q is None else q.to_json(),
                }
                if base is not None:
                    lo, hi = base["retention_ci95"]
                    row["within_fp32_interval"] = bool(lo <= b["retention"] <= hi)
                results.append(row)
                print(
                    json.dumps({k: row[k] for k in ("student", "precision", "score", "retention")}),
                    flush=True,
                )
    data = {
        "command": command,
        "started": started,
        "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "load_avg_1m": {"start": load0[0], "end": os.getloadavg()[0]},
        "machine": machine_info(),
        "states": "Table 2's: 50 test + 50 held-out",
        "seeds": a.seeds,
        "rows": results,
    }
    a.out.mkdir(parents=True, exist_ok=True)
    write_json(a.out / "pusht_quantized.json", data)
    lines = [
        "# Push-T closed loop: quantised students (ONNX Runtime) vs their fp32 torch rows",
        "",
        f"- **command**: `{command}`",
        f"- **measured (UTC)**: {started} to {data['finished']}",
        f"- **states / seeds**: Table 2's 100 states x seeds {a.seeds}; retention vs the teacher's "
        "DDPM-100 row of pusht_table2.json, paired bootstrap over states",
        "",
        "| student | precision | score | retention [95 % CI] | fp32 torch row (Table 2) | within its interval | rel err vs fp32 graph |",
        "|---|---|---:|---|---|---|---:|",
    ]
    for r in results:
        base = r["fp32_torch_row"]
        ref = (
            "—"
            if base is None
            else f"{base['cell']} {100 * base['retention']:.1f} % [{100 * base['ci95'][0]:.1f}, {100 * base['ci95'][1]:.1f}]"
        )
        err = "—" if r["quantize"] is None else f"{r['quantize']['rel_err']:.3f}"
        lines.append(
            f"| {Path(r['student']).name} | {r['precision']} | {r['score']:.3f} | "
            f"{100 * r['retention']:.1f} % [{100 * r['retention_ci95'][0]:.1f}, {100 * r['retention_ci95'][1]:.1f}] | "
            f"{ref} | {r.get('within_fp32_interval', '—')} | {err} |"
        )
    text = "\n".join(lines) + "\n"
    atomic_write(a.out / "pusht_quantized.md", lambda tmp: Path(tmp).write_text(text))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
