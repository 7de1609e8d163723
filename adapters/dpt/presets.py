"""Built-in DP-T models for ``policyprune analyze`` -- paper configs with **random weights**.

* ``dp-t``: Push-T image (hybrid) policy as in Diffusion Policy / LightDP Table 1: a
  ResNet-18 observation encoder (GroupNorm instead of BatchNorm, spatial-softmax keypoints, as
  Diffusion Policy's robomimic encoder) giving 64 features per camera frame, plus the 2-d agent
  position => ``cond_dim`` 66 per observation step; the DP-T denoiser with the
  ``pusht_image_paper`` fixture's kwargs (8 layers, width 256, horizon 10); DDPM, 100 steps.
* ``dp-t-lowdim``: Push-T keypoint policy (``pusht_lowdim_paper`` kwargs, ``cond_dim`` 20, horizon
  16); no image encoder; DDPM, 100 steps.

The weights are random: the presets measure cost (params, FLOPs, latency), not behaviour.

Example:
    >>> spec = PRESETS["dp-t-lowdim"]()
    >>> spec.nfe, round(spec.policy.pos_emb.shape[1])
    (100, 16)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from .adapter import DPTAdapter
from .model import TransformerForDiffusion

RANDOM_WEIGHTS = "random weights: architecture and cost only, not a trained policy"

#: ``case.json`` kwargs of the upstream fixtures (real-stanford/diffusion_policy configs).
PUSHT_IMAGE: dict[str, Any] = {
    "input_dim": 2,
    "output_dim": 2,
    "horizon": 10,
    "n_obs_steps": 2,
    "cond_dim": 66,
    "n_layer": 8,
    "n_head": 4,
    "n_emb": 256,
    "p_drop_emb": 0.0,
    "p_drop_attn": 0.3,
    "causal_attn": True,
    "time_as_cond": True,
    "obs_as_cond": True,
    "n_cond_layers": 0,
}
PUSHT_LOWDIM: dict[str, Any] = {**PUSHT_IMAGE, "horizon": 16, "cond_dim": 20, "p_drop_attn": 0.01}
IMAGE_SIZE = 96  # Push-T camera frames
CROP = 84  # Diffusion Policy's crop; evaluation takes the center crop


def _group_norm(channels: int) -> nn.GroupNorm:
    # Diffusion Policy swaps every BatchNorm for GroupNorm(num_features // 16 groups).
    return nn.GroupNorm(channels // 16, channels)


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convs with GroupNorm and an identity/1x1 shortcut.

    >>> BasicBlock(64, 128, stride=2)(torch.zeros(1, 64, 8, 8)).shape
    torch.Size([1, 128, 4, 4])
    """

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _group_norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _group_norm(cout)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), _group_norm(cout)
            )

    def forward(self, x: Tensor) -> Tensor:
        h = torch.relu(self.norm1(self.conv1(x)))  # (N, C', H', W')
        h = self.norm2(self.conv2(h))  # (N, C', H', W')
        return torch.relu(h + self.shortcut(x))  # (N, C', H', W')


class ResNet18Trunk(nn.Module):
    """ResNet-18 without its average pool and classifier (robomimic's ``ResNet18Conv``).

    >>> ResNet18Trunk()(torch.zeros(1, 3, 84, 84)).shape
    torch.Size([1, 512, 3, 3])
    """

    def __init__(self, in_channels: int = 3) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, 64, 7, 2, 3, bias=False),
            _group_norm(64),
            nn.ReLU(),
            nn.MaxPool2d(3, 2, 1),
        )
        layers, cin = [], 64
        for cout, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            layers.append(nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout)))
            cin = cout
        self.layers = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(self.stem(x))  # (N, 512, H/32, W/32)


class SpatialSoftmax(nn.Module):
    """Keypoints: a 1x1 conv to ``num_kp`` maps, softmax over space, expected (x, y) in [-1, 1].

    >>> SpatialSoftmax(512, 32)(torch.zeros(2, 512, 3, 3)).shape
    torch.Size([2, 64])
    """

    def __init__(self, channels: int, num_kp: int = 32) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(channels, num_kp, 1)

    def forward(self, x: Tensor) -> Tensor:
        n, _, h, w = x.shape
        logits = self.keypoints(x).flatten(2)  # (N, K, H*W)
        attn = torch.softmax(logits, dim=-1)  # (N, K, H*W)
        ys, xs = torch.meshgrid(
            torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype),
            torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype),
            indexing="ij",
        )
        grid = torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=-1)  # (H*W, 2)
        return (attn @ grid).reshape(n, -1)  # (N, 2K)


class PushTObsEncoder(nn.Module):
    """Push-T observation encoder: per frame, ResNet-18 + spatial softmax + linear -> 64-d,
    concatenated with the agent position -> (B, To, 66).

    >>> enc = PushTObsEncoder()
    >>> enc(torch.zeros(1, 2, 3, 96, 96), torch.zeros(1, 2, 2)).shape
    torch.Size([1, 2, 66])
    """

    def __init__(self, feature_dim: int = 64, num_kp: int = 32, crop: int = CROP) -> None:
        super().__init__()
        self.crop = crop
        self.backbone = ResNet18Trunk()
        self.pool = SpatialSoftmax(512, num_kp)
        self.proj = nn.Linear(2 * num_kp, feature_dim)

    def forward(self, image: Tensor, agent_pos: Tensor) -> Tensor:
        b, t = image.shape[:2]
        frames = image.flatten(0, 1)  # (B*To, 3, H, W)
        top = (frames.shape[-2] - self.crop) // 2
        left = (frames.shape[-1] - self.crop) // 2
        frames = frames[..., top : top + self.crop, left : left + self.crop]  # center crop
        feat = self.proj(self.pool(self.backbone(frames)))  # (B*To, 64)
        return torch.cat([feat.reshape(b, t, -1), agent_pos], dim=-1)  # (B, To, 66)


def dp_t(batch: int = 1, seed: int = 0) -> Any:
    """DP-T, Push-T image: ResNet-18 observation encoder + 8-layer DP-T, DDPM 100 steps.

    >>> spec = dp_t()
    >>> [c.name for c in spec.components()], spec.nfe
    (['observation encoder', 'denoiser'], 100)
    """
    from policyprune.bench.spec import Component, PolicySpec

    torch.manual_seed(seed)
    policy = TransformerForDiffusion(**PUSHT_IMAGE)
    encoder = PushTObsEncoder().eval()
    to = PUSHT_IMAGE["n_obs_steps"]
    inputs = {
        "image": torch.rand(batch, to, 3, IMAGE_SIZE, IMAGE_SIZE),
        "agent_pos": torch.rand(batch, to, 2),
    }
    obs = Component.from_module("observation encoder", encoder, inputs, output_names=("cond",))
    return PolicySpec.from_policy(
        policy,
        DPTAdapter(),
        name="dp-t",
        batch=batch,
        encoders=[obs],
        notes=[RANDOM_WEIGHTS, "Push-T image: 2 frames of 96x96 (center crop 84), 2-d agent pos"],
    )


def dp_t_lowdim(batch: int = 1, seed: int = 0) -> Any:
    """DP-T, Push-T keypoints (``cond_dim`` 20): no encoder, DDPM 100 steps.

    >>> dp_t_lowdim().encoders
    []
    """
    from policyprune.bench.spec import PolicySpec

    torch.manual_seed(seed)
    policy = TransformerForDiffusion(**PUSHT_LOWDIM)
    return PolicySpec.from_policy(
        policy,
        DPTAdapter(),
        name="dp-t-lowdim",
        batch=batch,
        notes=[RANDOM_WEIGHTS, "Push-T keypoints: cond_dim 20"],
    )


PRESETS: dict[str, Callable[..., Any]] = {"dp-t": dp_t, "dp-t-lowdim": dp_t_lowdim}

__all__ = ["PRESETS", "PushTObsEncoder", "ResNet18Trunk", "SpatialSoftmax", "dp_t", "dp_t_lowdim"]
