"""DDP smoke test: two CPU processes (gloo); gates stay identical across ranks after steps."""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, out_dir: str) -> None:
    sys.path.insert(0, str(Path(__file__).parent))
    import policyprune as pp
    from conftest import tiny_dpt

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.set_num_threads(1)
    try:
        model = tiny_dpt(4, seed=0).train()
        adapter = pp.get_adapter(model)
        gates = pp.insert_gates(model, pp.PruneConfig(scheme="2:4"))
        # DP-T (ours and upstream) carries a 0-element `_dummy_variable` no forward uses; the
        # gates themselves leave no parameter unused.
        ddp = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
        opt = torch.optim.AdamW(gates.param_groups(lr=1e-3))
        torch.manual_seed(100 + rank)  # each rank draws its own data and Gumbel noise
        for step in range(3):
            gates.step(step / 2)
            inp = adapter.example_inputs(model, batch=4)
            loss = ddp(inp.sample, inp.t, inp.cond["cond"]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        torch.save(
            {
                "logits": gates.logits[0].detach().clone(),
                "w": model.decoder.layers[0].linear1.weight.detach().clone(),
            },
            Path(out_dir) / f"rank{rank}.pt",
        )
    finally:
        dist.destroy_process_group()


def test_gates_identical_across_ddp_ranks(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert torch.equal(r0["logits"], r1["logits"])
    assert torch.equal(r0["w"], r1["w"])
    # And they did move (the gates learn under DDP too).
    import policyprune as pp
    from conftest import tiny_dpt

    fresh = pp.insert_gates(tiny_dpt(4, seed=0), pp.PruneConfig(scheme="2:4"))
    assert not torch.equal(fresh.logits[0].detach(), r0["logits"])
