"""Cost of one gated (joint prune + retrain) training step vs one plain step, and SVD scoring time.

DP-T at the paper's Push-T low-dim config (8 layers, width 256), the same batch for both, timed
side by side in one run (interleaved, median of repeats). Writes
benchmarks/results/prune_cost.{md,json}.

    python benchmarks/prune_cost.py [--batch 64] [--repeats 20] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

import policyprune as pp
from policyprune.adapters.dpt import TransformerForDiffusion

PAPER_LOWDIM = dict(
    input_dim=2,
    output_dim=2,
    horizon=16,
    n_obs_steps=2,
    cond_dim=20,
    n_layer=8,
    n_head=4,
    n_emb=256,
    p_drop_emb=0.0,
    p_drop_attn=0.01,
    causal_attn=True,
    time_as_cond=True,
    obs_as_cond=True,
    n_cond_layers=0,
)
RESULTS = Path(__file__).parent / "results"


def train_step(model, adapter, opt, inp, target) -> None:
    loss = (adapter.denoise(model, inp.sample, inp.t, inp.cond) - target).pow(2).mean()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--scheme", default="2:8")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    plain = TransformerForDiffusion(**PAPER_LOWDIM).train()
    gated = TransformerForDiffusion(**PAPER_LOWDIM).train()
    gated.load_state_dict(plain.state_dict())
    adapter = pp.get_adapter(plain)

    t0 = time.perf_counter()
    scores = pp.score_blocks(plain, adapter)
    svd_ms = (time.perf_counter() - t0) * 1e3

    gates = pp.insert_gates(gated, pp.PruneConfig(scheme=args.scheme), scores=scores)
    opt_plain = torch.optim.AdamW(plain.parameters(), lr=1e-4)
    opt_gated = torch.optim.AdamW(gates.param_groups(lr=1e-4))
    inp = adapter.example_inputs(plain, args.batch, torch.Generator().manual_seed(0))
    target = torch.randn_like(inp.sample)

    times = {"plain": [], "gated": []}
    for i in range(args.repeats + 3):  # 3 warm-up rounds, then interleave the two
        for name, model, opt in (("plain", plain, opt_plain), ("gated", gated, opt_gated)):
            t0 = time.perf_counter()
            train_step(model, adapter, opt, inp, target)
            if i >= 3:
                times[name].append((time.perf_counter() - t0) * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {
        "benchmark": "prune_cost",
        "command": "python benchmarks/prune_cost.py " + " ".join(argv or sys.argv[1:]),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
        },
        "config": {
            "model": "DP-T Push-T low-dim paper config",
            **PAPER_LOWDIM,
            "batch": args.batch,
            "scheme": args.scheme,
            "repeats": args.repeats,
        },
        "plain_step_ms": med["plain"],
        "gated_step_ms": med["gated"],
        "gated_over_plain": med["gated"] / med["plain"],
        "svd_scoring_ms": svd_ms,
    }
    table = Table(title="Joint prune + retrain step cost (DP-T paper config)")
    for col in ("plain step (ms)", "gated step (ms)", "ratio", "SVD scoring (ms)"):
        table.add_column(col, justify="right")
    table.add_row(
        f"{med['plain']:.1f}",
        f"{med['gated']:.1f}",
        f"{result['gated_over_plain']:.3f}x",
        f"{svd_ms:.1f}",
    )
    Console().print(table)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "prune_cost.json").write_text(json.dumps(result, indent=2) + "\n")
    (RESULTS / "prune_cost.md").write_text(
        "# Joint prune + retrain step cost\n\n"
        f"Command: `{result['command']}`  \nDate: {result['date']}  \n"
        f"Machine: {result['machine']['platform']}, torch {result['machine']['torch']}, "
        f"{result['machine']['threads']} threads (shared machine)\n\n"
        f"DP-T paper low-dim config (8 layers, width 256), batch {args.batch}, scheme "
        f"{args.scheme}, median of {args.repeats} interleaved steps.\n\n"
        "| plain step (ms) | gated step (ms) | gated / plain | SVD scoring, 8 blocks (ms) |\n"
        "|---:|---:|---:|---:|\n"
        f"| {med['plain']:.1f} | {med['gated']:.1f} | {result['gated_over_plain']:.3f} | "
        f"{svd_ms:.1f} |\n\n"
        "The gated step still computes every block (a dropped block's output is replaced by its "
        "input), so its extra cost is the Gumbel draw and the per-block blend, not saved compute.\n"
    )
    return result


if __name__ == "__main__":
    main()
