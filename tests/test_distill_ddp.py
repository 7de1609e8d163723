"""DDP: two CPU processes (gloo) keep student and EMA target identical across ranks."""

from __future__ import annotations

import copy
import sys

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

STEPS = 3


def _worker(rank: int, world: int, init_file: str, out_dir: str) -> None:
    from safetensors.torch import save_file
    from torch.nn.parallel import DistributedDataParallel as DDP

    from policyprune import get_adapter
    from policyprune.adapters.dpt import TransformerForDiffusion
    from policyprune.distill import ConsistencyDistiller, DistillConfig
    from policyprune.sampling.schedules import DiscreteSchedule

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        torch.manual_seed(0)  # same teacher on every rank
        teacher = TransformerForDiffusion(
            input_dim=2,
            output_dim=2,
            horizon=4,
            n_obs_steps=2,
            cond_dim=3,
            n_layer=2,
            n_head=2,
            n_emb=16,
            p_drop_emb=0.0,
            p_drop_attn=0.0,
            causal_attn=True,
        )
        # DP-T keeps upstream's unused `_dummy_variable` parameter, hence find_unused_parameters
        student = DDP(copy.deepcopy(teacher), find_unused_parameters=True)
        d = ConsistencyDistiller(
            teacher,
            student,
            DiscreteSchedule.make(100),
            get_adapter(teacher),
            DistillConfig(total_steps=STEPS),
        )
        opt = torch.optim.Adam(student.parameters(), lr=1e-2)
        losses = []
        for step in range(STEPS):
            g = torch.Generator().manual_seed(1000 * rank + step)  # each rank its own data
            batch = {
                "action": torch.randn(4, 4, 2, generator=g),
                "cond": {"cond": torch.randn(4, 2, 3, generator=g)},
            }
            opt.zero_grad(set_to_none=True)
            loss = d.loss(batch)
            loss.backward()
            opt.step()
            d.update_target()
            losses.append(loss.detach())
        out = {f"student.{k}": v.detach().clone() for k, v in student.module.state_dict().items()}
        out.update({f"target.{k}": v.detach().clone() for k, v in d.target.state_dict().items()})
        out["losses"] = torch.stack(losses)
        save_file(out, f"{out_dir}/rank{rank}.safetensors")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
@pytest.mark.skipif(not dist.is_available(), reason="torch.distributed unavailable")
@pytest.mark.skipif(sys.platform == "win32", reason="file:// init with gloo")
def test_ddp_student_and_target_stay_identical(tmp_path):
    from safetensors.torch import load_file

    mp.spawn(_worker, args=(2, str(tmp_path / "init"), str(tmp_path)), nprocs=2, join=True)
    r0 = load_file(str(tmp_path / "rank0.safetensors"))
    r1 = load_file(str(tmp_path / "rank1.safetensors"))
    # ranks saw different data and noise ...
    assert not torch.equal(r0["losses"], r1["losses"])
    # ... yet gradients were synced, so both networks agree exactly
    for key in r0:
        if key != "losses":
            assert torch.equal(r0[key], r1[key]), key
    # and training moved the target away from the teacher's copy
    assert not torch.equal(r0["target.head.weight"], r0["student.head.weight"])
