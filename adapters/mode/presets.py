"""Built-in MoDE model for ``policyprune analyze`` -- the paper config with **random weights**.

* ``mode``: MoDE on CALVIN: the ``MoDeDiT`` denoiser with the ``calvin_paper`` fixture's kwargs
  (12 blocks of width 1024, 4 SwiGLU experts per block, top-2 noise-conditioned routing;
  685.9 M params, of which the adapter's ``active_parameters`` counts those a call reads with
  only the top-2 experts) inside its EDM ``GCDenoiser`` (sigma_data 0.5); EDM teacher,
  exponential sigma grid [0.001, 80], 10 steps. MoDE's router and every block read the noise
  embedding, so nothing is hoisted out of the loop.

The real model loads pretrained encoders; here they are **stand-ins** (architecture-equivalent,
random weights), labelled as such in the notes and component names:

* image encoder stand-in (:class:`ResNet50Encoder`): one ResNet-50 trunk (bottleneck blocks
  [3, 4, 6, 3], BatchNorm in eval) + global average pool per camera -- static 224x224, gripper
  84x84 -- giving the denoiser's ``state_images`` (B, 2, 2048) (MoDE's CALVIN ``obs_dim``).
  2 x 23.5 M params.
* goal encoder stand-in: CLIP ViT-B/32's text tower (shared with the ``mdt-v`` preset's
  :class:`~policyprune.adapters.mdtv.presets.CLIPTextLikeEncoder`) -> goal (B, 1, 512).

The weights are random: the preset measures cost (params, FLOPs, latency), not behaviour.

Example:
    Sketch, not run as a doctest (it builds the 686 M-parameter model)::

        spec = PRESETS["mode"](); spec.nfe, spec.sampler_kind == (10, "EDMSampler")
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from .adapter import MoDEAdapter
from .model import GCDenoiser, MoDeDiT

RANDOM_WEIGHTS = "random weights: architecture and cost only, not a trained policy"
STAND_INS = (
    "stand-in encoders (not the pretrained models): a ResNet-50 trunk + average pool per camera "
    "(static 224x224, gripper 84x84) -> 2 x 2048 features; CLIP ViT-B/32 text tower for the "
    "language goal (63.4 M)"
)

#: ``case.json`` kwargs of the upstream fixture (intuitive-robots/MoDE_Diffusion_Policy, CALVIN).
CALVIN: dict[str, Any] = {
    "action_dim": 7,
    "goal_dim": 512,
    "obs_dim": 2048,
    "goal_conditioned": True,
    "causal": True,
    "use_custom_attn_mask": False,
    "use_proprio": False,
    "state_dim": 7,
    "embed_dim": 1024,
    "n_layers": 12,
    "goal_seq_len": 1,
    "obs_seq_len": 1,
    "action_seq_len": 10,
    "embed_pdrob": 0,
    "goal_drop": 0.1,
    "attn_pdrop": 0.3,
    "mlp_pdrop": 0.1,
    "n_heads": 8,
    "device": "cpu",
    "linear_output": True,
    "cond_router": True,
    "num_experts": 4,
    "top_k": 2,
    "router_normalize": True,
    "use_goal_in_routing": False,
    "use_argmax": False,
    "use_shared_expert": False,
    "use_noise_token_as_input": True,
    "init_style": "olmoe",
}
#: ``case.json`` kwargs of the ``small`` fixture (tests, export).
SMALL: dict[str, Any] = {**CALVIN, "embed_dim": 64, "n_layers": 2, "n_heads": 4}
SIGMA_DATA = 0.5
STATIC_SIZE, GRIPPER_SIZE = 224, 84  # CALVIN camera resolutions fed to the encoders


class Bottleneck(nn.Module):
    """ResNet bottleneck: 1x1 -> 3x3 (stride) -> 1x1 (x4 channels), BatchNorm, projection shortcut.

    >>> Bottleneck(64, 64, stride=1)(torch.zeros(1, 64, 8, 8)).shape
    torch.Size([1, 256, 8, 8])
    """

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1) -> None:
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.downsample: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: Tensor) -> Tensor:
        h = torch.relu(self.bn1(self.conv1(x)))  # (N, W, H, W)
        h = torch.relu(self.bn2(self.conv2(h)))  # (N, W, H', W')
        h = self.bn3(self.conv3(h))  # (N, 4W, H', W')
        return torch.relu(h + self.downsample(x))


class ResNet50Trunk(nn.Module):
    """ResNet-50 with global average pooling, no classifier: (N, 3, H, W) -> (N, 2048).

    >>> ResNet50Trunk().eval()(torch.zeros(1, 3, 64, 64)).shape
    torch.Size([1, 2048])
    """

    def __init__(self) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, 2, 3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(),
            nn.MaxPool2d(3, 2, 1),
        )
        stages, cin = [], 64
        for width, blocks, stride in ((64, 3, 1), (128, 4, 2), (256, 6, 2), (512, 3, 2)):
            layers = [Bottleneck(cin, width, stride)]
            cin = width * Bottleneck.expansion
            layers += [Bottleneck(cin, width) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layers))
        self.layers = nn.Sequential(*stages)

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(self.stem(x)).mean(dim=(-2, -1))  # (N, 2048)


class ResNet50Encoder(nn.Module):
    """**Stand-in** for MoDE's per-camera image encoders: a ResNet-50 per camera.

    ``forward(rgb_static (B, 3, 224, 224), rgb_gripper (B, 3, 84, 84))`` -> ``state_images``
    (B, 2, 2048), static token first (the adapter's order).

    >>> enc = ResNet50Encoder().eval()
    >>> enc(torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 32, 32)).shape
    torch.Size([1, 2, 2048])
    """

    def __init__(self) -> None:
        super().__init__()
        self.static = ResNet50Trunk()
        self.gripper = ResNet50Trunk()

    def forward(self, rgb_static: Tensor, rgb_gripper: Tensor) -> Tensor:
        return torch.stack([self.static(rgb_static), self.gripper(rgb_gripper)], dim=1)


def build_denoiser(kwargs: dict[str, Any] | None = None, seed: int = 0) -> GCDenoiser:
    """``GCDenoiser(MoDeDiT(**kwargs))`` (default: the CALVIN paper config), eval mode.

    >>> sum(p.numel() for p in build_denoiser(SMALL).parameters()) > 0
    True
    """
    torch.manual_seed(seed)
    return GCDenoiser(MoDeDiT(**(kwargs or CALVIN)), sigma_data=SIGMA_DATA).eval()


def mode(batch: int = 1, seed: int = 0) -> Any:
    """MoDE, CALVIN: ResNet-50 and CLIP-text stand-ins + the 685.9 M MoE denoiser, EDM 10 steps.

    Sketch, not run as a doctest (it builds the 686 M-parameter model)::

        [c.name for c in mode().components()]
        ['image encoder (ResNet-50 stand-in)', 'goal encoder (CLIP text stand-in)', 'denoiser']
    """
    from policyprune.adapters.mdtv.presets import CLIPTextLikeEncoder, example_tokens
    from policyprune.bench.spec import Component, PolicySpec

    policy = build_denoiser(CALVIN, seed)
    torch.manual_seed(seed + 1)
    image_enc = ResNet50Encoder().eval()
    goal_enc = CLIPTextLikeEncoder(out_dim=CALVIN["goal_dim"]).eval()
    images = {
        "rgb_static": torch.rand(batch, 3, STATIC_SIZE, STATIC_SIZE),
        "rgb_gripper": torch.rand(batch, 3, GRIPPER_SIZE, GRIPPER_SIZE),
    }
    encoders = [
        Component.from_module(
            "image encoder (ResNet-50 stand-in)", image_enc, images, output_names=("state_images",)
        ),
        Component.from_module(
            "goal encoder (CLIP text stand-in)",
            goal_enc,
            {"tokens": example_tokens(batch)},
            output_names=("goal",),
        ),
    ]
    return PolicySpec.from_policy(
        policy,
        MoDEAdapter(),
        name="mode",
        batch=batch,
        encoders=encoders,
        notes=[
            RANDOM_WEIGHTS,
            STAND_INS,
            "CALVIN: static + gripper camera -> 2 state tokens of 2048; language goal via CLIP text",
            "EDM exponential sigma grid [0.001, 80], sigma_data 0.5; routing (top-2 of 4 experts "
            "per block) depends on sigma only",
        ],
    )


PRESETS: dict[str, Callable[..., Any]] = {"mode": mode}

__all__ = [
    "CALVIN",
    "PRESETS",
    "SMALL",
    "ResNet50Encoder",
    "ResNet50Trunk",
    "build_denoiser",
    "mode",
]
