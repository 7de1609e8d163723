"""Open-loop action error of a sampler on held-out windows, in pixels of the 512-px workspace.

Closed-loop scores of a weak policy are noisy and mix many effects. This measures two plain
things on the same validation windows, from the same initial (and step) noise for every sampler:

* ``data_px``: distance of the sampled actions to the demonstrated ones;
* ``ode_px``: distance to the teacher's probability-flow ODE endpoint (its DDIM sampler with all
  steps), which consistency distillation learns to reach. For a deterministic one-step sampler
  (CM NFE 1) this is the distillation error itself; stochastic samplers (DDPM, CM with NFE > 1,
  which re-noise between steps) add their own sampling spread.

Both are the mean Euclidean distance over the executed actions (``[To - 1 : To - 1 + Ta]``)
after unnormalising.

Example:
    >>> import torch
    >>> from benchmarks.pusht.fidelity import OpenLoopSet
    >>> s = OpenLoopSet.make({"action": torch.zeros(3, 16, 2), "cond": {"cond": torch.zeros(3, 2, 20)}})
    >>> s.noise.shape, s.step_noise(4).shape
    (torch.Size([3, 16, 2]), torch.Size([4, 3, 16, 2]))
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

#: windows drawn from the validation episodes (all of them when there are fewer).
N_WINDOWS = 512


@dataclass(frozen=True)
class OpenLoopSet:
    """Fixed validation windows with fixed initial and per-step noise."""

    batch: dict[str, Any]  # {"action": (B, T, 2) normalised, "cond": {"cond": (B, To, 20)}}
    noise: Tensor  # (B, T, 2)
    seed: int = 0

    @classmethod
    def make(cls, batch: dict[str, Any], seed: int = 0) -> OpenLoopSet:
        """Seeded noise for ``batch`` (one :class:`~benchmarks.pusht.train_teacher.Data` batch)."""
        g = torch.Generator().manual_seed(seed)
        return cls(batch, torch.randn(tuple(batch["action"].shape), generator=g), seed)

    def step_noise(self, k: int) -> Tensor:
        """(k, B, T, 2) seeded noise for a stochastic sampler's ``k`` re-noising steps."""
        g = torch.Generator().manual_seed(self.seed + 1)
        return torch.randn((k, *self.noise.shape), generator=g)

    @classmethod
    def from_data(cls, data: Any, n: int = N_WINDOWS, seed: int = 0) -> OpenLoopSet:
        """``n`` windows of ``data.val`` (seeded choice), or ``data.train`` without a split."""
        split = "val" if data.val is not None and len(data.val) else "train"
        total = len(data.val if split == "val" else data.train)
        idx = np.random.default_rng(seed).choice(total, min(n, total), replace=False)
        return cls.make(data.batch(np.sort(idx), split), seed)


@torch.no_grad()
def sample_actions(sampler: nn.Module, windows: OpenLoopSet, normalizer: Any) -> Tensor:
    """The sampler's unnormalised action chunks (B, T, 2) for the fixed noise."""
    step_noise = windows.step_noise(sampler.nfe - 1) if sampler.needs_step_noise else None
    was = sampler.training
    sampler.eval()
    try:
        out = sampler(windows.noise, windows.batch["cond"], step_noise)
    finally:
        sampler.train(was)
    return torch.as_tensor(normalizer.unnormalize("action", out.numpy()))


def action_error_px(a: Tensor, b: Tensor, n_obs_steps: int, n_action_steps: int) -> float:
    """Mean distance (px) between two unnormalised chunks over the executed steps.

    >>> a = torch.zeros(1, 16, 2); b = a.clone(); b[..., 0] = 3.0; b[..., 1] = 4.0
    >>> action_error_px(a, b, 2, 8)
    5.0
    """
    sl = slice(n_obs_steps - 1, n_obs_steps - 1 + n_action_steps)
    return float((a[:, sl] - b[:, sl]).norm(dim=-1).mean())


def open_loop_errors(
    sampler: nn.Module,
    reference: Tensor,
    windows: OpenLoopSet,
    normalizer: Any,
    n_obs_steps: int,
    n_action_steps: int,
) -> dict[str, float]:
    """``{"ode_px", "data_px"}`` of ``sampler`` (see the module docstring)."""
    actions = sample_actions(sampler, windows, normalizer)
    demo = torch.as_tensor(normalizer.unnormalize("action", windows.batch["action"].numpy()))
    return {
        "ode_px": action_error_px(actions, reference, n_obs_steps, n_action_steps),
        "data_px": action_error_px(actions, demo, n_obs_steps, n_action_steps),
    }
