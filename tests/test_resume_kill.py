"""kill -9 in the middle of a run, then ``resume=``: bit-identical weights (issues #14, #17).

A child process (this file run as a script) trains a tiny DP-T with dropout 0.1 on 8 shuffled
batches (a ``DataLoader`` re-iterated), default configs and periodic checkpoints; the test
SIGKILLs it once a checkpoint exists, reruns it with ``resume=True`` and compares every final
weight with an uninterrupted run (computed here, on the same single thread).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).resolve()
PRUNE_STEPS, FINETUNE_STEPS, DISTILL_STEPS, EVERY = 9, 9, 12, 3


def _policy():
    from policyprune.adapters.dpt import TransformerForDiffusion

    torch.manual_seed(0)
    return TransformerForDiffusion(
        input_dim=2,
        output_dim=2,
        horizon=8,
        n_obs_steps=2,
        cond_dim=6,
        n_layer=4,
        n_head=2,
        n_emb=16,
        p_drop_emb=0.1,
        p_drop_attn=0.1,
        causal_attn=True,
        obs_as_cond=True,
    )


class _Pairs(torch.utils.data.Dataset):
    def __init__(self) -> None:
        g = torch.Generator().manual_seed(7)
        self.action, self.cond = (
            torch.randn(32, 8, 2, generator=g),
            torch.randn(32, 2, 6, generator=g),
        )

    def __len__(self) -> int:
        return 32

    def __getitem__(self, i: int):
        return {"action": self.action[i], "cond": {"cond": self.cond[i]}}


def _loader():  # 8 batches of 4, reshuffled (from the global RNG) at every pass
    return torch.utils.data.DataLoader(_Pairs(), batch_size=4, shuffle=True)


def _eps_loss(sleep: float):
    from policyprune.sampling.schedules import DiscreteSchedule

    abar = torch.as_tensor(DiscreteSchedule.make(100).alphas_cumprod, dtype=torch.float32)

    def loss(model, batch):
        if sleep:
            time.sleep(sleep)  # slow enough for the parent to kill it mid-run
        x0, cond = batch["action"], batch["cond"]["cond"]
        t = torch.randint(0, 100, (x0.shape[0],))  # global RNG, like dropout and Gumbel noise
        noise = torch.randn_like(x0)
        a = abar[t][:, None, None]
        return torch.nn.functional.mse_loss(
            model(a.sqrt() * x0 + (1 - a).sqrt() * noise, t, cond), noise
        )

    return loss


def prune_job(ckpt: Path | None, sleep: float) -> dict[str, torch.Tensor]:
    import policyprune as pp

    policy = _policy()
    torch.manual_seed(1)
    run = pp.prune_and_finetune(
        policy,
        _eps_loss(sleep),
        _loader(),
        pp.PruneConfig(scheme="2:4"),
        prune_steps=PRUNE_STEPS,
        finetune_steps=FINETUNE_STEPS,
        checkpoint=ckpt,
        checkpoint_every=EVERY,
        resume=True if ckpt is not None else None,
        progress=False,
    )
    out = {f"pruned/{k}": v for k, v in run.model.state_dict().items()}
    out.update({f"policy/{k}": v for k, v in policy.state_dict().items()})
    out["losses"] = torch.tensor(run.prune_losses + run.finetune_losses, dtype=torch.float64)
    return out


def distill_job(ckpt: Path | None, sleep: float) -> dict[str, torch.Tensor]:
    import copy

    from policyprune.distill import ConsistencyDistiller, distill
    from policyprune.sampling.schedules import DiscreteSchedule

    teacher = _policy().eval()
    student = copy.deepcopy(teacher).train()  # dropout 0.1 on
    d = ConsistencyDistiller(teacher, student, DiscreteSchedule.make(100))  # default config
    torch.manual_seed(1)
    losses = distill(
        d,
        _loader(),
        DISTILL_STEPS,
        torch.optim.AdamW(student.parameters(), lr=1e-4),
        checkpoint=ckpt,
        checkpoint_every=EVERY,
        resume=True if ckpt is not None else None,
        progress=False,
        callback=(lambda *_: time.sleep(sleep)) if sleep else None,
    )
    out = {f"student/{k}": v for k, v in d.student.state_dict().items()}
    out.update({f"target/{k}": v for k, v in d.target.state_dict().items()})
    out["losses"] = torch.tensor(losses, dtype=torch.float64)
    return out


JOBS = {"prune": prune_job, "distill": distill_job}


def _child(job: str, ckpt: Path, out: Path, sleep: float) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(HERE), job, str(ckpt), str(out), str(sleep)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _extra(ckpt: Path) -> dict | None:
    try:
        return json.loads((ckpt / "state.json").read_text())["extra"]
    except (OSError, ValueError, KeyError):
        return None  # not written yet, or in the middle of the directory swap


def _kill_when(proc: subprocess.Popen, ckpt: Path, ready, timeout: float = 240.0) -> dict:
    end = time.time() + timeout
    while time.time() < end:
        extra = _extra(ckpt)
        if extra is not None and ready(extra):
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            assert proc.returncode == -signal.SIGKILL, "the child finished before the kill"
            return extra
        if proc.poll() is not None:
            pytest.fail(f"child exited ({proc.returncode}): {proc.stdout.read().decode()[-2000:]}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail("no checkpoint appeared in time")


def _finish(proc: subprocess.Popen, out: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    log = proc.communicate(timeout=300)[0].decode()
    assert proc.returncode == 0, log[-2000:]
    return load_file(str(out))


def _uninterrupted(job: str) -> dict[str, torch.Tensor]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the children
    try:
        return JOBS[job](None, 0.0)
    finally:
        torch.set_num_threads(threads)


def _assert_identical(ref: dict[str, torch.Tensor], got: dict[str, torch.Tensor]) -> None:
    assert ref.keys() == got.keys()
    different = [k for k in ref if not torch.equal(ref[k], got[k])]
    assert not different, different


@pytest.mark.slow
def test_prune_and_finetune_killed_in_each_phase_resumes_bit_identically(tmp_path):
    ckpt, out = tmp_path / "ckpt", tmp_path / "weights.safetensors"
    # killed while pruning, after its first checkpoint...
    seen = _kill_when(
        _child("prune", ckpt, out, 0.3),
        ckpt,
        lambda e: e["prune_and_finetune"]["phase"] == "prune" and e["fit"]["step"] >= EVERY,
    )
    assert seen["fit"]["step"] < PRUNE_STEPS  # mid-phase
    # ...resumed, and killed again while fine-tuning...
    seen = _kill_when(
        _child("prune", ckpt, out, 0.3),
        ckpt,
        lambda e: e["prune_and_finetune"]["phase"] == "finetune" and e["fit"]["step"] >= EVERY,
    )
    assert seen["fit"]["step"] < FINETUNE_STEPS
    # ...resumed to the end: the same weights, bit for bit, as a run never killed
    got = _finish(_child("prune", ckpt, out, 0.0), out)
    _assert_identical(_uninterrupted("prune"), got)


@pytest.mark.slow
def test_distillation_killed_mid_run_resumes_bit_identically(tmp_path):
    ckpt, out = tmp_path / "ckpt", tmp_path / "weights.safetensors"
    seen = _kill_when(_child("distill", ckpt, out, 0.3), ckpt, lambda e: e["fit"]["step"] >= EVERY)
    assert seen["fit"]["step"] < DISTILL_STEPS
    got = _finish(_child("distill", ckpt, out, 0.0), out)
    _assert_identical(_uninterrupted("distill"), got)


if __name__ == "__main__":  # the child: job, checkpoint dir, output file, seconds per step
    from safetensors.torch import save_file

    torch.set_num_threads(1)
    name, ckpt_dir, out_file, pause = (
        sys.argv[1],
        Path(sys.argv[2]),
        sys.argv[3],
        float(sys.argv[4]),
    )
    result = JOBS[name](ckpt_dir, pause)
    save_file({k: v.contiguous() for k, v in result.items()}, out_file)
