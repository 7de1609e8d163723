"""Toy policy with a known answer: a conditional 2-D Gaussian mixture and a tiny MLP teacher.

The action is a 2-D point; the condition ``c`` in [0, 1] sets the mode weights:
``P(mode A | c) = 0.15 + 0.7 c`` (mode A at (-0.5, 0.5), mode B at (0.5, -0.5), std 0.05).

The teacher is a DDPM epsilon predictor on 100 timesteps with a ``scaled_linear`` schedule
(betas 0.0085 .. 0.12: Stable Diffusion's schedule rescaled from 1000 to 100 steps,
``alpha_bar_99 ~ 0.004``) and x0 clipping to [-1, 1]. DP-T's ``squaredcos_cap_v2`` schedule ends
at ``alpha_bar_99 ~ 2e-7``, where an epsilon teacher's x0 estimate is amplified ~2000x: coarse
DDIM steps from timestep 99 are then ill-posed for every solver, which would hide what the
distillation test wants to see.

Used by ``tests/test_distill_toy.py``, ``tests/test_cd_options.py``,
``benchmarks/toy/make_gmm_teacher.py`` and ``benchmarks/toy/cd_options.py``; not part of the
library. :func:`distill_student` / :func:`score_student` are the shared distillation run and its
metrics (sliced Wasserstein to the teacher's DDPM-100 samples).

Example:
    >>> g = torch.Generator().manual_seed(0)
    >>> sample_actions(torch.full((4, 1), 0.5), g).shape
    torch.Size([4, 2])
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from policyprune.adapter import Adapter, Conditioning, DenoiserInputs
from policyprune.sampling.schedules import DiscreteSchedule

MODES = torch.tensor([[-0.5, 0.5], [0.5, -0.5]])  # (2, 2)
STD = 0.05
CHECKPOINT = Path(__file__).with_name("gmm_teacher.safetensors")
RECIPE = {"steps": 12000, "batch": 512, "lr": 2e-3, "seed": 0, "width": 128, "depth": 3}


def weight_a(c: Tensor) -> Tensor:
    """P(mode A | c) for c (B,) in [0, 1]."""
    return 0.15 + 0.7 * c


def sample_actions(c: Tensor, gen: torch.Generator) -> Tensor:
    """Exact samples (B, 2) of the policy for conditions c (B, 1)."""
    pick_a = torch.rand(c.shape[0], generator=gen) < weight_a(c[:, 0])  # (B,)
    mu = torch.where(pick_a[:, None], MODES[0], MODES[1])  # (B, 2)
    return mu + STD * torch.randn(c.shape[0], 2, generator=gen)  # (B, 2)


def schedule() -> DiscreteSchedule:
    """The teacher's DDPM schedule (see the module docstring)."""
    return DiscreteSchedule.make(100, "scaled_linear", 0.0085, 0.12, clip_sample=1.0)


class GMMDenoiser(nn.Module):
    """MLP ``(x (B, 2), t (B,), c (B, 1)) -> (B, 2)``; ``body`` is a ModuleList (prunable)."""

    def __init__(self, width: int = 128, depth: int = 3, temb: int = 16) -> None:
        super().__init__()
        self.temb = temb
        self.inp = nn.Linear(2 + 1 + temb, width)
        self.body = nn.ModuleList(nn.Linear(width, width) for _ in range(depth - 1))
        self.head = nn.Linear(width, 2)

    def forward(self, x: Tensor, t: Tensor, c: Tensor) -> Tensor:
        half = self.temb // 2
        freqs = torch.exp(
            -math.log(1000.0) * torch.arange(half, device=x.device, dtype=x.dtype) / half
        )  # (F,)
        ang = t.to(x.dtype)[:, None] * freqs[None]  # (B, F)
        h = nn.functional.silu(self.inp(torch.cat([x, c, ang.sin(), ang.cos()], dim=1)))
        for layer in self.body:
            h = nn.functional.silu(layer(h))  # (B, W)
        return self.head(h)  # (B, 2)


class GMMAdapter(Adapter):
    """Adapter of :class:`GMMDenoiser`; conditioning ``{"c": (B, 1)}`` (not registered)."""

    name = "toy-gmm"
    time_kind = "discrete"

    def match(self, policy: nn.Module) -> str | None:
        return None if isinstance(policy, GMMDenoiser) else "not a GMMDenoiser"

    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        return policy(sample, t, cond["c"])  # (B, 2)

    def example_inputs(
        self, policy: nn.Module, batch: int = 1, generator: torch.Generator | None = None
    ) -> DenoiserInputs:
        return DenoiserInputs(
            torch.randn(batch, 2, generator=generator),
            torch.zeros(batch, dtype=torch.long),
            {"c": torch.rand(batch, 1, generator=generator)},
        )


def train_teacher(
    steps: int, batch: int, lr: float, seed: int, width: int, depth: int, log_every: int = 0
) -> GMMDenoiser:
    """DDPM epsilon training (uniform timesteps, Adam, cosine learning rate)."""
    from policyprune.train import fit

    sched = schedule()
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    model = GMMDenoiser(width, depth)
    opt = torch.optim.Adam(model.parameters(), lr)
    lrs = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)

    def batches() -> Iterator[tuple[Tensor, Tensor, Tensor, Tensor]]:
        while True:
            c = torch.rand(batch, 1, generator=gen)  # (B, 1)
            x0 = sample_actions(c, gen)  # (B, 2)
            n = torch.randint(1, sched.num_steps + 1, (batch,), generator=gen)  # positions
            yield c, x0, n, torch.randn(batch, 2, generator=gen)  # eps (B, 2)

    def loss_fn(b: tuple[Tensor, Tensor, Tensor, Tensor]) -> Tensor:
        c, x0, n, eps = b
        return (model(sched.add_noise(x0, eps, n), sched.t_model(n), c) - eps).pow(2).mean()

    def log(step: int, loss: float) -> None:
        if log_every and (step - 1) % log_every == 0:
            print(f"step {step - 1}: loss {loss:.4f}", flush=True)

    fit(model, loss_fn, batches(), opt, steps, lr_scheduler=lrs, callbacks=[log], progress=False)
    return model.eval()


def load_teacher(path: Path = CHECKPOINT) -> GMMDenoiser:
    """The checkpointed teacher (eval mode); trains it with :data:`RECIPE` if it is missing."""
    from safetensors.torch import load_file

    if not Path(path).exists():
        return train_teacher(**RECIPE)
    model = GMMDenoiser(RECIPE["width"], RECIPE["depth"])
    model.load_state_dict(load_file(str(path)))
    return model.eval()


# ---- metrics ----------------------------------------------------------------------------------
def sliced_wasserstein(a: Tensor, b: Tensor, n_proj: int = 128, seed: int = 0) -> float:
    """Sliced 1-Wasserstein distance between two equal-size point sets (N, 2)."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n_proj, a.shape[1], generator=g, dtype=a.dtype)
    d = d / d.norm(dim=1, keepdim=True)  # (P, 2)
    pa, pb = (a @ d.T).sort(0).values, (b @ d.T).sort(0).values  # (N, P)
    return (pa - pb).abs().mean().item()


def mass_a(x: Tensor) -> float:
    """Fraction of points (N, 2) nearer mode A than mode B."""
    return ((x - MODES[0]).norm(dim=1) < (x - MODES[1]).norm(dim=1)).float().mean().item()


def in_mode(x: Tensor, radius: float = 3 * STD) -> float:
    """Fraction of points within ``radius`` of a mode centre (a blurry sampler scores low)."""
    dist = (x[:, None, :] - MODES[None]).norm(dim=2).min(dim=1).values  # (N,)
    return (dist < radius).float().mean().item()


# ---- a distillation run and its score ---------------------------------------------------------
CONDITIONS = (0.1, 0.5, 0.9)


def policy_batches(batch: int, gen: torch.Generator) -> Iterator[dict[str, Any]]:
    """Endless distillation batches ``{"action": (B, 2), "cond": {"c": (B, 1)}}`` drawn from the
    exact policy with ``gen``."""
    while True:
        c = torch.rand(batch, 1, generator=gen)  # (B, 1)
        yield {"action": sample_actions(c, gen), "cond": {"c": c}}


def distill_student(
    teacher: GMMDenoiser,
    config: Any,
    steps: int,
    lr: float = 2e-3,
    batch: int = 512,
    seed: int = 0,
) -> Any:
    """Consistency-distil a same-size copy of ``teacher`` for ``steps`` Adam steps (cosine lr,
    data drawn from the exact policy); returns the :class:`ConsistencyDistiller`."""
    import copy

    from policyprune.distill import ConsistencyDistiller
    from policyprune.train import fit

    torch.manual_seed(seed)
    student = copy.deepcopy(teacher).train()
    d = ConsistencyDistiller(teacher, student, schedule(), GMMAdapter(), config)
    opt = torch.optim.Adam(student.parameters(), lr=lr)
    lrs = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    fit(
        student,
        d.loss,
        policy_batches(batch, torch.Generator().manual_seed(123 + seed)),
        opt,
        steps,
        lr_scheduler=lrs,
        after_step=[lambda _: d.update_target()],
        progress=False,
    )
    return d


@torch.no_grad()
def teacher_reference(teacher: GMMDenoiser, n: int = 2000, seed: int = 7) -> dict[float, Tensor]:
    """The teacher's DDPM-100 samples (n, 2) per condition of :data:`CONDITIONS`."""
    from policyprune.sampling import DDPMSampler

    sampler = DDPMSampler(teacher, GMMAdapter(), schedule(), 100)
    out = {}
    for cv in CONDITIONS:
        g = torch.Generator().manual_seed(seed)
        out[cv] = sampler.sample({"c": torch.full((n, 1), cv)}, generator=g)
    return out


@torch.no_grad()
def score_samplers(
    samplers: dict[str, Any], reference: dict[float, Tensor], seed: int = 11
) -> dict[str, float]:
    """Mean sliced Wasserstein (over :data:`CONDITIONS`) of each sampler to ``reference``."""
    out = {}
    for name, sampler in samplers.items():
        sw = []
        for cv, ref in reference.items():
            g = torch.Generator().manual_seed(seed)
            x = sampler.sample({"c": torch.full((ref.shape[0], 1), cv)}, generator=g)
            sw.append(sliced_wasserstein(x, ref))
        out[name] = sum(sw) / len(sw)
    return out


def score_student(
    d: Any, reference: dict[float, Tensor], nfes: tuple[int, ...] = (1, 2, 4)
) -> dict[str, float]:
    """``{"cm1": sw, "cm2": sw, ...}``: the EMA target's consistency samplers vs ``reference``."""
    return score_samplers({f"cm{k}": d.sampler(k) for k in nfes}, reference)
