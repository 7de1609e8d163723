"""The Push-T DP-T policy: model config, schedule, checkpoints and the chunked action policy.

A checkpoint directory holds ``config.json`` (the :class:`ModelConfig` and how it was trained)
and ``model.safetensors`` (``model.*`` weights to sample with, i.e. the EMA weights for a
teacher, plus ``normalizer.*``). Pruned / distilled cells store their network with
:func:`policyprune.save_pruned` and load it on top of the teacher architecture.

Example:
    >>> cfg = ModelConfig(n_layer=2, n_emb=32, n_head=2)
    >>> cfg.build().n_layer, cfg.schedule().num_train_timesteps
    (2, 100)
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from policyprune.adapters.dpt import TransformerForDiffusion
from policyprune.atomic import atomic_path
from policyprune.data import MinMaxNormalizer
from policyprune.sampling.schedules import DiscreteSchedule

from .obs import ACTION_DIM, OBS_DIM


@dataclass(frozen=True)
class ModelConfig:
    """DP-T low-dim (Diffusion Policy's ``train_diffusion_transformer_lowdim_pusht``), except
    the width: ``n_emb = 64`` (paper / upstream: 256). Training is compute-bound on a CPU, so
    the narrower model sees more samples per hour (see ``benchmarks/pusht/README.md``). Everything else is upstream's: 8 layers, 4 heads, causal attention, MLP
    condition encoder, DDPM epsilon, 100 steps, squaredcos_cap_v2, x0 clipped
    to [-1, 1]. Attention dropout is 0 (upstream 0.01): drawing its masks took a quarter of a
    CPU training step, for regularisation that a 0.01 rate hardly gives."""

    n_layer: int = 8
    n_head: int = 4
    n_emb: int = 64
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    obs_dim: int = OBS_DIM
    action_dim: int = ACTION_DIM
    p_drop_emb: float = 0.0
    p_drop_attn: float = 0.0
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"

    def build(self) -> TransformerForDiffusion:
        """A fresh (randomly initialised) denoiser."""
        return TransformerForDiffusion(
            input_dim=self.action_dim,
            output_dim=self.action_dim,
            horizon=self.horizon,
            n_obs_steps=self.n_obs_steps,
            cond_dim=self.obs_dim,
            n_layer=self.n_layer,
            n_head=self.n_head,
            n_emb=self.n_emb,
            p_drop_emb=self.p_drop_emb,
            p_drop_attn=self.p_drop_attn,
            causal_attn=True,
            time_as_cond=True,
            obs_as_cond=True,
            n_cond_layers=0,
        )

    def schedule(self) -> DiscreteSchedule:
        """The teacher's DDPM schedule (diffusers' ``clip_sample=True``, range 1)."""
        return DiscreteSchedule.make(
            self.num_train_timesteps,
            self.beta_schedule,
            prediction_type="epsilon",
            clip_sample=1.0,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"ModelConfig: unknown fields {unknown}")
        return cls(**data)


# ---- EMA (Diffusion Policy's power-law warmup) -----------------------------------------------
def ema_decay(
    step: int,
    power: float = 0.75,
    inv_gamma: float = 1.0,
    max_value: float = 0.9999,
    update_after_step: int = 0,
) -> float:
    """Decay at optimisation step ``step``: ``1 - (1 + s / inv_gamma) ** -power`` clamped to
    [0, max_value], 0 for the first steps (Diffusion Policy's ``EMAModel``).

    >>> ema_decay(0), round(ema_decay(10_001), 4)
    (0.0, 0.999)
    """
    s = max(0, step - update_after_step - 1)
    if s <= 0:
        return 0.0
    return max(0.0, min(1.0 - (1.0 + s / inv_gamma) ** -power, max_value))


@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, decay: float) -> None:
    """``ema = decay * ema + (1 - decay) * model`` (buffers copied)."""
    for pe, pm in zip(ema.parameters(), model.parameters()):
        pe.lerp_(pm.detach(), 1.0 - decay)
    for be, bm in zip(ema.buffers(), model.buffers()):
        be.copy_(bm)


# ---- files -------------------------------------------------------------------------------------
def atomic_write(path: Path, write: Callable[[str], Any]) -> None:
    """``write(tmp)`` then move it onto ``path`` (:func:`policyprune.atomic.atomic_path`),
    creating the folder first: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        write(str(tmp))


def write_json(path: Path, data: Any) -> None:
    """Atomic, stable JSON."""
    atomic_write(Path(path), lambda p: Path(p).write_text(json.dumps(data, indent=2, default=str)))


def save_checkpoint(
    directory: str | os.PathLike,
    model: nn.Module,
    normalizer: MinMaxNormalizer,
    config: ModelConfig,
    extra: dict[str, Any] | None = None,
) -> Path:
    """``config.json`` + ``model.safetensors`` (``model.*`` + ``normalizer.*``), atomically."""
    from safetensors.torch import save_file

    out = Path(directory)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tensors.update(normalizer.to_tensors())
    atomic_write(out / "model.safetensors", lambda p: save_file(tensors, p))
    write_json(out / "config.json", {"model": config.to_dict(), **(extra or {})})
    return out


def load_checkpoint(
    directory: str | os.PathLike,
) -> tuple[nn.Module, MinMaxNormalizer, ModelConfig, dict[str, Any]]:
    """Inverse of :func:`save_checkpoint`: (model in eval mode, normaliser, config, meta)."""
    from safetensors.torch import load_file

    src = Path(directory)
    for name in ("config.json", "model.safetensors"):
        if not (src / name).is_file():
            raise ValueError(f"checkpoint {src}: missing {name}")
    meta = json.loads((src / "config.json").read_text())
    config = ModelConfig.from_dict(meta["model"])
    tensors = load_file(str(src / "model.safetensors"))
    model = config.build()
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    return model.eval(), MinMaxNormalizer.from_tensors(tensors), config, meta


# ---- the policy the env runner calls ------------------------------------------------------------
class ChunkPolicy:
    """Raw observations (B, To, 20) -> raw actions (B, Ta, 2) through any policyprune sampler.

    Normalises the observation, samples a horizon-long chunk, unnormalises it and returns
    actions ``[To - 1 : To - 1 + Ta]`` (Diffusion Policy's ``predict_action``). Noise comes from
    a seeded generator, so a rollout is reproducible.

    Sketch, not run as a doctest (it needs a trained model and its normaliser)::

        policy = ChunkPolicy(DDIMSampler(model, adapter, schedule, 10), normalizer, 2, 8, 0)
    """

    def __init__(
        self,
        sampler: nn.Module,
        normalizer: MinMaxNormalizer,
        n_obs_steps: int,
        n_action_steps: int,
        seed: int = 0,
    ) -> None:
        self.sampler = sampler.eval()
        self.normalizer = normalizer
        self.n_obs_steps, self.n_action_steps = n_obs_steps, n_action_steps
        self.generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if obs.ndim != 3 or obs.shape[1] != self.n_obs_steps:
            raise ValueError(f"obs: expected (B, {self.n_obs_steps}, D), got {obs.shape}")
        cond = torch.from_numpy(self.normalizer.normalize("obs", obs.astype(np.float32)))
        chunk = self.sampler.sample({"cond": cond}, generator=self.generator)  # (B, T, 2)
        actions = self.normalizer.unnormalize("action", chunk.numpy())
        start = self.n_obs_steps - 1
        return actions[:, start : start + self.n_action_steps]  # (B, Ta, 2)
