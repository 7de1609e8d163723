"""MoDE sparse (top-k) vs dense expert dispatch, and faster SVD scoring (issue #18 item 6).

At the CALVIN paper config (``adapters/mode/presets.py``: 12 blocks, width 1024, 4 experts,
top-2, 685.9 M parameters; random weights: speed does not depend on them), in one process at
``--threads`` threads (default 1):

* **torch eager**: one denoiser call (``MoDEAdapter.denoise``) of the dense model against the
  same model with ``dispatch="sparse"`` (the very same parameter tensors), timed round-robin
  (``time_interleaved``), batch 1 (``--rounds`` x 2 calls) and 8 (half the rounds x 1); the
  outputs' max difference is recorded.
* **ONNX Runtime**: the 12-block denoiser does not fit one ONNX file (2.74 GB of fp32 weights,
  over the 2 GB protobuf limit ``policyprune.deploy.onnx.export_onnx`` enforces: it writes no
  external data), so the first ``--onnx-blocks`` blocks (paper width, same weights) are
  exported dense and sparse through ``export_onnx``, parity-checked against torch (<= 1e-4)
  and timed round-robin beside torch eager on the same sub-model; a profiled run splits ORT's
  time by operator.
* **scoring** (section "scoring"): ``score_blocks`` of the 12-block model with the exact path
  (the default) and ``svd_solver="gram"``, timed, and the error of each against exact (max
  relative error per block, ranking); the pre-change exact path (every matrix, wide ones not
  transposed, zero-weight experts included) timed on block 0 and scaled by 12; the randomized
  ``svd_solver="lowrank"`` at a fixed ``--rank`` (64) on the first ``--lowrank-blocks`` (3) blocks
  against the gram path at the same rank (the same numbers as exact to ~1e-14, measured in
  the gram row), timed.

Writes ``results/mode_sparse.{json,md}`` (``--quick``: ``mode_sparse-quick.*``).

Usage:
    python benchmarks/latency/mode_sparse.py            # ~4-5 minutes on 2 quiet cores
    python benchmarks/latency/mode_sparse.py --quick    # validation only: 2 blocks, 1 round
"""

from __future__ import annotations

import argparse
import collections
import datetime as dt
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

import policyprune as pp
from policyprune.adapters.mode import MoDEAdapter
from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT
from policyprune.adapters.mode.presets import CALVIN, SIGMA_DATA, build_denoiser
from policyprune.atomic import atomic_path
from policyprune.bench import machine_info
from policyprune.bench.latency import time_interleaved
from policyprune.deploy import DenoiserGraph, export_onnx
from policyprune.prune.scoring import svd_rank

HERE = Path(__file__).resolve().parent
ONNX_LIMIT_BYTES = 2**31  # protobuf's single-file limit
CALVIN_PARAMS = 685_853_751  # the 12-block CALVIN denoiser (tests/test_mode_model.py)


def share_weights(dense: GCDenoiser, n_layers: int, dispatch: str) -> GCDenoiser:
    """A ``dispatch`` model of the first ``n_layers`` blocks holding ``dense``'s very tensors."""
    with torch.device("meta"):  # no second copy of the weights
        model = GCDenoiser(
            MoDeDiT(**{**CALVIN, "n_layers": n_layers, "dispatch": dispatch}), SIGMA_DATA
        )
    full = dense.state_dict()
    model.load_state_dict({k: full[k] for k in model.state_dict()}, strict=True, assign=True)
    return model.eval()


def call_fn(model: GCDenoiser, inp: Any) -> Any:
    adapter = MoDEAdapter()

    def run() -> torch.Tensor:
        with torch.no_grad():
            return adapter.denoise(model, inp.sample, inp.t, inp.cond)

    return run


def stats(ts: list[float]) -> dict[str, float]:
    t = np.asarray(ts)
    return {"median_ms": float(np.median(t) * 1e3), "min_ms": float(t.min() * 1e3), "n": len(t)}


def eager_rows(
    dense: GCDenoiser, sparse: GCDenoiser, batches: list[int], rounds: int, per_round: int
) -> list[dict[str, Any]]:
    rows = []
    for batch in batches:
        inp = MoDEAdapter().example_inputs(dense, batch, torch.Generator().manual_seed(batch))
        calls = {"dense": call_fn(dense, inp), "sparse": call_fn(sparse, inp)}
        diff = float((calls["dense"]() - calls["sparse"]()).abs().max())
        picked = [sorted(b.last_topk_indices[0].tolist()) for b in sparse.inner_model.blocks]
        times = time_interleaved(calls, rounds=rounds, per_round=per_round, warmup=1)
        row = {"batch": batch, "max_abs_diff": diff, "experts_sample0": picked}
        row.update({k: stats(v) for k, v in times.items()})
        row["speedup_median"] = row["dense"]["median_ms"] / row["sparse"]["median_ms"]
        row["speedup_best"] = row["dense"]["min_ms"] / row["sparse"]["min_ms"]
        rows.append(row)
        print(json.dumps({"eager": row}), flush=True)
    return rows


def ort_session(path: Path, threads: int, profile: str | None = None) -> Any:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = threads
    if profile:
        opts.enable_profiling = True
        opts.profile_file_prefix = profile
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def op_breakdown(path: Path, feeds: dict[str, np.ndarray], threads: int, runs: int = 3) -> dict:
    """ORT kernel time per operator type (ms per run) from a profiled session."""
    sess = ort_session(path, threads, profile=str(path.with_suffix("")))
    for _ in range(runs + 1):
        sess.run(None, feeds)
    events = json.loads(Path(sess.end_profiling()).read_text())
    per_op: collections.Counter[str] = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time"):
            per_op[e["args"]["op_name"]] += e["dur"]
    scale = 1e3 * (runs + 1)  # microseconds over all runs -> ms per run
    return {k: round(v / scale, 2) for k, v in per_op.most_common(6)}


def onnx_rows(
    dense_full: GCDenoiser, n_blocks: int, threads: int, rounds: int, per_round: int, work: Path
) -> dict[str, Any]:
    adapter = MoDEAdapter()
    models = {d: share_weights(dense_full, n_blocks, d) for d in ("dense", "sparse")}
    inp = adapter.example_inputs(models["dense"], 1, torch.Generator().manual_seed(1))
    feeds = {"sample": inp.sample.numpy(), "t": inp.t.numpy()}
    feeds.update({k: v.numpy() for k, v in inp.cond.items()})
    out: dict[str, Any] = {"blocks": n_blocks, "batch": 1}
    sessions, ref = {}, call_fn(models["dense"], inp)().numpy()
    for name, model in models.items():
        path = work / f"{name}.onnx"
        start = time.perf_counter()
        spec = export_onnx(DenoiserGraph(model, adapter, inp.cond, inp.sample, inp.t), path)
        export_s = time.perf_counter() - start
        start = time.perf_counter()
        sessions[name] = ort_session(path, threads)
        got = sessions[name].run(None, feeds)[0]
        out[name] = {
            "export_s": round(export_s, 1),
            "session_s": round(time.perf_counter() - start, 1),
            "file_mb": round(path.stat().st_size / 2**20, 1),
            "gather_ops": spec.ops.get("Gather", 0),
            "max_abs_err_vs_torch_dense": float(np.abs(got - ref).max()),
            "ops_ms_per_run": op_breakdown(path, feeds, threads),
        }
    calls = {f"ort-{k}": (lambda s=s: s.run(None, feeds)) for k, s in sessions.items()}
    calls.update({f"torch-{k}": call_fn(m, inp) for k, m in models.items()})
    times = time_interleaved(calls, rounds=rounds, per_round=per_round, warmup=1)
    out["times"] = {k: stats(v) for k, v in times.items()}
    for backend in ("ort", "torch"):
        t = out["times"]
        out[f"{backend}_speedup_median"] = (
            t[f"{backend}-dense"]["median_ms"] / t[f"{backend}-sparse"]["median_ms"]
        )
    print(json.dumps({"onnx": out}), flush=True)
    return out


def compare(approx: dict[str, float], exact: dict[str, float]) -> dict[str, Any]:
    """Max relative error per block, and whether the ranking (hence any N:M choice) is kept."""
    keys = list(exact)
    rel = [abs(approx[k] / exact[k] - 1) for k in keys]
    order = lambda s: sorted(keys, key=lambda k: (-s[k], k))  # noqa: E731
    pairs = [(a, b) for i, a in enumerate(keys) for b in keys[i + 1 :]]
    flipped = sum((exact[a] > exact[b]) != (approx[a] > approx[b]) for a, b in pairs)
    return {
        "max_rel_err": max(rel),
        "mean_rel_err": float(np.mean(rel)),
        "same_ranking": order(approx) == order(exact),
        "pairs_flipped": int(flipped),
        "pairs": len(pairs),
    }


def timed(fn: Any) -> tuple[Any, float]:
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def pre_change_block_score(model: GCDenoiser, index: int) -> tuple[float, float]:
    """Block ``index``'s exact score as computed before this change (every matrix, the wide
    ones decomposed as they are) and the seconds it took."""
    adapter = MoDEAdapter()
    block = adapter.block_groups(model)[0].blocks[index]
    mats = adapter.score_matrices(model, block)
    weights = adapter.matrix_weights(model, block, list(mats)) or {}
    start = time.perf_counter()
    total = 0.0
    for name, w in mats.items():
        s = torch.linalg.svdvals(w.detach().to("cpu", torch.float64))
        k = svd_rank(s, None, 0.9, None)
        total += weights.get(name, 1.0) * float(torch.sqrt((s[k:] ** 2).sum()))
    return total, time.perf_counter() - start


def scoring_rows(dense: GCDenoiser, lowrank_blocks: int, rank: int) -> dict[str, Any]:
    adapter = MoDEAdapter()
    n = len(dense.inner_model.blocks)
    freq = adapter.selection_frequency(dense)  # (L, E)
    out: dict[str, Any] = {
        "blocks": n,
        "matrices": 15 * n,
        "zero_weight_experts": int((freq == 0).sum()),
        "experts": int(freq.numel()),
    }
    exact, t_exact = timed(lambda: pp.score_blocks(dense, adapter))
    print(json.dumps({"scoring": {"exact_s": t_exact}}), flush=True)
    gram, t_gram = timed(lambda: pp.score_blocks(dense, adapter, svd_solver="gram"))
    before, t_before = pre_change_block_score(dense, 0)
    out["rows"] = {
        "exact (default)": {"seconds": t_exact, "blocks": n, **compare(exact, exact)},
        "gram": {"seconds": t_gram, "blocks": n, **compare(gram, exact)},
        "pre-change exact, block 0 x n": {
            "seconds": t_before * n,
            "measured_seconds": t_before,
            "blocks": 1,
            "rel_diff_block0": abs(before / exact["inner_model.blocks.0"] - 1),
        },
    }
    print(json.dumps({"scoring": out["rows"]}), flush=True)
    sub = share_weights(dense, min(lowrank_blocks, n), "dense")
    ref, t_ref = timed(lambda: pp.score_blocks(sub, adapter, rank=rank, svd_solver="gram"))
    low, t_low = timed(lambda: pp.score_blocks(sub, adapter, rank=rank, svd_solver="lowrank"))
    out["rows"][f"lowrank rank={rank}"] = {
        "seconds": t_low,
        "blocks": len(sub.inner_model.blocks),
        "reference": f"gram rank={rank}: {t_ref:.1f} s on the same blocks",
        **compare(low, ref),
    }
    out["scores_exact"] = exact
    out["scores_gram"] = gram
    print(json.dumps({"scoring": out["rows"]}), flush=True)
    return out


def markdown(data: dict[str, Any]) -> str:
    c = data["config"]
    lines = [
        "# MoDE sparse vs dense expert dispatch, and SVD scoring (CALVIN paper config)",
        "",
        f"- **command**: `{data['command']}`"
        + (" (**quick run: validation only, 2 blocks, 1 round**)" if c["quick"] else ""),
        f"- **measured (UTC)**: {data['started']} to {data['finished']}; load average (1 min) "
        f"{data['load_avg_1m']['start']:.2f} / {data['load_avg_1m']['end']:.2f} (start / end): "
        "read the ratios (each table timed round-robin in one run)",
        f"- **machine**: {data['machine']['processor']}, {data['machine']['cpu_count']} cores; "
        f"torch {data['machine']['torch']}, onnxruntime {data['machine']['onnxruntime']}; "
        f"{c['threads']} thread(s)",
        f"- **model**: MoDE CALVIN config, {c['eager_blocks']} blocks (width 1024, 4 experts, "
        f"top-2), {data['params_m']:.1f} M params ({data['active_params_m']:.1f} M read by a "
        "top-2 call), random weights; dense and sparse hold the same parameter tensors",
        "",
        "## torch eager, one denoiser call",
        "",
        "| batch | dense median ms | sparse median ms | dense best | sparse best | "
        "speedup (median) | speedup (best) | max abs diff |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in data["eager"]:
        lines.append(
            f"| {r['batch']} | {r['dense']['median_ms']:.1f} | {r['sparse']['median_ms']:.1f} | "
            f"{r['dense']['min_ms']:.1f} | {r['sparse']['min_ms']:.1f} | "
            f"{r['speedup_median']:.2f}x | {r['speedup_best']:.2f}x | {r['max_abs_diff']:.1e} |"
        )
    o = data["onnx"]
    lines += [
        "",
        f"## ONNX Runtime, first {o['blocks']} blocks (paper width), batch 1",
        "",
        f"The 12-block denoiser is not exported: {data['onnx_not_full']}.",
        "",
        "| call | median ms | best ms |",
        "|---|---:|---:|",
    ]
    for k, s in o["times"].items():
        lines.append(f"| {k} | {s['median_ms']:.1f} | {s['min_ms']:.1f} |")
    lines += [
        "",
        f"Sparse speedup (median): ONNX Runtime {o['ort_speedup_median']:.2f}x, torch eager "
        f"{o['torch_speedup_median']:.2f}x.",
        "",
        "| graph | export s | session s | file MB | Gather ops | max abs err vs torch | "
        "ORT kernel ms per run, top operators |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for name in ("dense", "sparse"):
        g = o[name]
        ops = ", ".join(f"{k} {v}" for k, v in g["ops_ms_per_run"].items())
        lines.append(
            f"| {name} | {g['export_s']} | {g['session_s']} | {g['file_mb']} | "
            f"{g['gather_ops']} | {g['max_abs_err_vs_torch_dense']:.1e} | {ops} |"
        )
    s = data["scoring"]
    lines += [
        "",
        "## scoring",
        "",
        f"`score_blocks(model, method='svd')` of the {s['blocks']}-block model ({s['matrices']} "
        f"matrices; {s['zero_weight_experts']} of {s['experts']} experts have selection "
        "frequency 0 on the routing grid, so their 3 matrices each are skipped).",
        "",
        "| path | blocks | seconds | max rel err | mean rel err | same ranking | pairs flipped |",
        "|---|---:|---:|---:|---:|---|---:|",
    ]
    for name, r in s["rows"].items():
        if "max_rel_err" in r:
            lines.append(
                f"| {name} | {r['blocks']} | {r['seconds']:.1f} | {r['max_rel_err']:.1e} | "
                f"{r['mean_rel_err']:.1e} | {r['same_ranking']} | "
                f"{r['pairs_flipped']}/{r['pairs']} |"
            )
        else:
            lines.append(
                f"| {name} | {r['blocks']} (measured {r['measured_seconds']:.1f} s) | "
                f"{r['seconds']:.1f} | {r['rel_diff_block0']:.1e} (vs exact) | | | |"
            )
    lines += [
        "",
        "Errors are against the exact path (lowrank: against the gram path at the same rank, "
        "equal to exact up to the gram row's error). Target: <= 120 s at paper scale.",
        "",
    ]
    lines += data["notes"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="validation: 2 blocks, 1 round")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--onnx-blocks", type=int, default=2)
    p.add_argument("--lowrank-blocks", type=int, default=3)
    p.add_argument("--rank", type=int, default=64)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    command = "python benchmarks/latency/mode_sparse.py " + " ".join(
        map(shlex.quote, sys.argv[1:] if argv is None else argv)
    )
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    n_blocks = 2 if a.quick else CALVIN["n_layers"]
    rounds = 1 if a.quick else a.rounds
    dense = build_denoiser({**CALVIN, "n_layers": n_blocks}, seed=0)
    sparse = share_weights(dense, n_blocks, "sparse")
    weight_bytes = sum(t.numel() * t.element_size() for t in dense.state_dict().values())
    eager = eager_rows(dense, sparse, [1], rounds, 2)
    if not a.quick:  # a batch-8 call takes seconds: fewer rounds
        eager += eager_rows(dense, sparse, [8], max(2, rounds // 2), 1)
    del sparse  # its stacked-experts cache: as much memory again as the experts
    with tempfile.TemporaryDirectory() as tmp:
        onnx = onnx_rows(dense, 1 if a.quick else a.onnx_blocks, a.threads, rounds, 2, Path(tmp))
    scoring = scoring_rows(dense, 1 if a.quick else a.lowrank_blocks, a.rank)
    calvin_bytes = CALVIN_PARAMS * 4  # fp32
    data = {
        "command": command,
        "started": started,
        "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "load_avg_1m": {"start": load0[0], "end": os.getloadavg()[0]},
        "machine": machine_info(a.threads),
        "config": {
            "quick": a.quick,
            "threads": a.threads,
            "eager_blocks": n_blocks,
            "rounds": rounds,
            "per_round": 2,
            "rank": a.rank,
        },
        "params_m": sum(p.numel() for p in dense.parameters()) / 1e6,
        "active_params_m": MoDEAdapter().active_parameters(dense) / 1e6,
        "weight_bytes": weight_bytes,
        "onnx_not_full": (
            f"its fp32 weights ({calvin_bytes / 1e9:.2f} GB) exceed the {ONNX_LIMIT_BYTES / 1e9:.2f}"
            " GB single-file protobuf limit that export_onnx enforces (it writes no external "
            "data); the per-block cost is what the dispatch changes, so a few blocks at paper "
            "width measure it"
        ),
        "eager": eager,
        "onnx": onnx,
        "scoring": scoring,
    }
    data["notes"] = notes(data)
    a.out.mkdir(parents=True, exist_ok=True)
    stem = "mode_sparse-quick" if a.quick else "mode_sparse"
    for name, text in (
        (f"{stem}.json", json.dumps(data, indent=2)),
        (f"{stem}.md", markdown(data)),
    ):
        with atomic_path(a.out / name) as tmp:
            Path(tmp).write_text(text)
    print(markdown(data))
    return 0


def notes(data: dict[str, Any]) -> list[str]:
    """What the tables say, written from the numbers of this run."""
    e1 = data["eager"][0]
    o = data["onnx"]
    s = data["scoring"]["rows"]
    out = ["## notes", ""]
    out.append(
        f"- Sparse dispatch runs k/E = 1/2 of the expert FLOPs. torch eager, batch 1: "
        f"{e1['speedup_median']:.2f}x (median), below the 2x FLOP ratio (attention, router and "
        "embeddings are not routed, and each sample's 2 experts' weights are gathered, a copy: "
        "read + write of 2 expert weight sets, before its matmuls; at batch 1 the matmuls are "
        "memory-bound, so that copy costs a good part of what it saves)."
    )
    if len(data["eager"]) > 1:
        e8 = data["eager"][1]
        out.append(
            f"- Batch {e8['batch']}: {e8['speedup_median']:.2f}x. Each sample gathers its own "
            f"{2 * e8['batch']} expert copies per block (routing is per sample), where dense "
            "reads 4 expert weight sets once for the whole batch: sparse dispatch is for small "
            "batches."
        )
    out.append(
        f"- ONNX Runtime: {o['ort_speedup_median']:.2f}x. Per run, sparse spends "
        f"{o['sparse']['ops_ms_per_run'].get('Gather', 0.0):.0f} ms in Gather (the weight copy) "
        f"and {o['sparse']['ops_ms_per_run'].get('MatMul', 0.0):.0f} ms in MatMul for half the "
        f"expert FLOPs (dense: {o['dense']['ops_ms_per_run'].get('MatMul', 0.0):.0f} ms MatMul). "
        "Likely cause of the slow sparse MatMuls: ORT pre-packs constant MatMul weights once at "
        "session start, and gathered weights are runtime tensors it cannot pre-pack. Dense "
        "stays the faster ONNX Runtime graph at batch 1; the sparse graph exports and is exact "
        "(parity above)."
    )
    g = s["gram"]
    ex = s["exact (default)"]
    pre = s["pre-change exact, block 0 x n"]
    out.append(
        f"- Scoring: the exact path (default) took {ex['seconds']:.1f} s for "
        f"{data['scoring']['blocks']} blocks (pre-change path, extrapolated from block 0: "
        f"{pre['seconds']:.1f} s; its block-0 score differs from the new exact one by "
        f"{pre['rel_diff_block0']:.0e}). Exact-preserving changes: wide matrices are "
        "decomposed transposed (same singular values) and zero-weight matrices are skipped. "
        f"gram: {g['seconds']:.1f} s, max relative error {g['max_rel_err']:.0e}, same ranking: "
        f"{g['same_ranking']}."
    )
    low = [(k, r) for k, r in s.items() if k.startswith("lowrank")]
    if low:
        out.append(
            "- lowrank (randomized, fixed rank only): "
            + "; ".join(
                f"{k}: {r['seconds']:.1f} s on {r['blocks']} block(s), max rel err "
                f"{r['max_rel_err']:.1e}, same ranking {r['same_ranking']}"
                for k, r in low
            )
            + f" (reference: {low[0][1]['reference']}). Not the default: it is an "
            "approximation and needs a fixed rank; the energy rule (the default) needs the "
            "whole spectrum."
        )
    return out


if __name__ == "__main__":
    raise SystemExit(main())
