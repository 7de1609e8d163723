"""LeRobot stand-in configs, small (tests, docs) and LeRobot-default (``policyprune analyze``).

* ``small``: seconds-fast models for tests and examples: a 4-block width-32 multi_task_dit
  (horizon 4, 2-D actions, one 16x16 camera); a pi0 / pi0.5 with a 4-layer width-32 VLM and a
  4-layer width-16 expert (2 heads of 16, one kv head), chunk 4, 2-D state and action padded
  to 4, one 8x8 camera (4 image tokens), 2 language tokens.
* ``lerobot``: LeRobot's default configs (``MultiTaskDiTConfig()``: 6 blocks of width 512,
  horizon 32; ``PI0Config()``: PaliGemma gemma_2b + gemma_300m expert, 18 layers each, chunk
  50), with stand-in CLIP / SigLIP encoders of the real sizes.

Analyze presets (random weights: cost only, not behaviour): ``lerobot-multi-task-dit`` (DDPM,
100 steps), ``lerobot-multi-task-dit-flow`` (100 Euler steps), ``lerobot-pi0`` and
``lerobot-pi05`` (10 Euler steps; about 3.3 B parameters, ~13 GB in float32).

Example:
    >>> build_pi0("small").config.chunk_size, len(build_multi_task_dit("small").noise_predictor.transformer_blocks)
    (4, 4)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from policyprune.errors import InvalidValue

from .model import (
    ACTION,
    OBS_IMAGES,
    OBS_STATE,
    GemmaConfig,
    MultiTaskDiTConfig,
    MultiTaskDiTPolicy,
    PI0Config,
    PI0Policy,
    PI05Policy,
    PolicyFeature,
)

RANDOM_WEIGHTS = "random weights: architecture and cost only, not a trained policy"


def _features(state: int, action: int, image: tuple[int, int, int]) -> dict[str, Any]:
    return {
        "input_features": {OBS_STATE: PolicyFeature("STATE", (state,)),
                           f"{OBS_IMAGES}.cam0": PolicyFeature("VISUAL", image)},
        "output_features": {ACTION: PolicyFeature("ACTION", (action,))},
    }


#: ``MultiTaskDiTConfig`` overrides of each size (``lerobot``: LeRobot's defaults).
MULTI_TASK_DIT: dict[str, dict[str, Any]] = {
    "small": {
        "n_obs_steps": 2, "horizon": 4, "n_action_steps": 2, "hidden_dim": 32, "num_layers": 4,
        "num_heads": 2, "timestep_embed_dim": 16, "dropout": 0.0, "tokenizer_max_length": 2,
        "vision_embed_dim": 16, "vision_patch_size": 8, "text_embed_dim": 16,
        "text_vocab_size": 16, **_features(2, 2, (3, 16, 16)),
    },
    "lerobot": {},
}
#: ``PI0Config`` overrides of each size (``lerobot``: LeRobot's defaults).
PI0: dict[str, dict[str, Any]] = {
    "small": {
        "paligemma_variant": GemmaConfig(32, 4, 64, 2, 1, 16),
        "action_expert_variant": GemmaConfig(16, 4, 32, 2, 1, 16),
        "chunk_size": 4, "n_action_steps": 4, "max_state_dim": 4, "max_action_dim": 4,
        "image_resolution": (8, 8), "tokenizer_max_length": 2, "vocab_size": 16,
        "vision_width": 16, "vision_layers": 0, "vision_heads": 2, "vision_mlp_dim": 32,
        "vision_patch_size": 4, **_features(2, 2, (3, 8, 8)),
    },
    "lerobot": {},
}


def _config(table: dict[str, dict[str, Any]], size: str, overrides: dict[str, Any],
            cls: type) -> Any:
    if size not in table:
        raise InvalidValue("size", f"one of {sorted(table)}", repr(size))
    return cls(**{**table[size], **overrides})


def build_multi_task_dit(size: str = "small", seed: int = 0, **overrides: Any
                         ) -> MultiTaskDiTPolicy:
    """A :class:`MultiTaskDiTPolicy` of ``size`` (``MultiTaskDiTConfig`` fields in
    ``overrides``, e.g. ``objective="flow_matching"``), seeded, in eval mode.

    >>> build_multi_task_dit("small", objective="flow_matching").config.is_flow_matching
    True
    >>> build_multi_task_dit("huge")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: size: expected one of ['lerobot', 'small'], got 'huge'
    """
    config = _config(MULTI_TASK_DIT, size, overrides, MultiTaskDiTConfig)
    torch.manual_seed(seed)
    return MultiTaskDiTPolicy(config).eval()


def build_pi0(size: str = "small", seed: int = 0, **overrides: Any) -> PI0Policy:
    """A :class:`PI0Policy` of ``size`` (``PI0Config`` fields in ``overrides``), seeded, eval.

    >>> len(build_pi0("small").model.paligemma_with_expert.gemma_expert.model.layers)
    4
    """
    config = _config(PI0, size, overrides, PI0Config)
    torch.manual_seed(seed)
    return PI0Policy(config).eval()


def build_pi05(size: str = "small", seed: int = 0, **overrides: Any) -> PI05Policy:
    """A :class:`PI05Policy` of ``size``, seeded, eval (pi0.5's default prompt is longer).

    >>> hasattr(build_pi05("small").model, "state_proj")
    False
    """
    extra = {"tokenizer_max_length": 200} if size == "lerobot" else {}
    config = _config(PI0, size, {**extra, **overrides}, PI0Config)
    torch.manual_seed(seed)
    return PI05Policy(config).eval()


def _spec(policy: Any, adapter: Any, name: str, notes: list[str], sampler: Any = None,
          batch: int = 1) -> Any:
    from policyprune.bench.spec import PolicySpec

    if sampler is None:
        return PolicySpec.from_policy(policy, adapter, name=name, batch=batch, notes=notes)
    return PolicySpec(name, policy, adapter, sampler, batch=batch, notes=notes,
                      keep_schedule=True)


def lerobot_multi_task_dit(batch: int = 1, seed: int = 0) -> Any:
    """``multi_task_dit`` at LeRobot's defaults, DDPM 100 steps (stand-in CLIP encoders).

    Sketch, not run as a doctest (it builds the default-size model)::

        lerobot_multi_task_dit().network_calls == 100
    """
    from .adapter import LeRobotMultiTaskDiTAdapter

    policy = build_multi_task_dit("lerobot", seed)
    return _spec(policy, LeRobotMultiTaskDiTAdapter(), "lerobot-multi-task-dit", [
        RANDOM_WEIGHTS,
        "stand-in CLIP ViT-B/16 vision CLS and text pooled output (patch conv / token mean)",
        "observation_encoder.encode runs once per chunk (prepare_condition)",
    ], batch=batch)


def lerobot_multi_task_dit_flow(batch: int = 1, seed: int = 0) -> Any:
    """``multi_task_dit`` with ``objective="flow_matching"``: 100 Euler steps, data at t = 1.

    Sketch, not run as a doctest (it builds the default-size model)::

        lerobot_multi_task_dit_flow().sampler.schedule.time_convention == "data_at_1"
    """
    from policyprune.sampling import FlowSampler, FlowSchedule

    from .adapter import LeRobotMultiTaskDiTFlowAdapter

    policy = build_multi_task_dit("lerobot", seed, objective="flow_matching")
    adapter = LeRobotMultiTaskDiTFlowAdapter()
    steps = policy.config.num_integration_steps
    sampler = FlowSampler(policy, adapter, FlowSchedule(steps, "data_at_1"), steps)
    return _spec(policy, adapter, "lerobot-multi-task-dit-flow", [
        RANDOM_WEIGHTS, "flow matching, Euler, data at t = 1 (LeRobot's convention)",
    ], sampler, batch)


def lerobot_pi0(batch: int = 1, seed: int = 0) -> Any:
    """pi0 at LeRobot's defaults (gemma_2b VLM + gemma_300m expert): 10 Euler steps.

    Sketch, not run as a doctest (about 3.3 B parameters)::

        lerobot_pi0().network_calls == 10
    """
    from .adapter import LeRobotPi0Adapter

    return _spec(build_pi0("lerobot", seed), LeRobotPi0Adapter(), "lerobot-pi0", [
        RANDOM_WEIGHTS,
        "stand-in SigLIP (so400m/14 sizes) and a 257152-token embedding",
        "the VLM prefix (key/value cache) runs once per chunk; the expert at every step",
    ], batch=batch)


def lerobot_pi05(batch: int = 1, seed: int = 0) -> Any:
    """pi0.5 at LeRobot's defaults: AdaRMS time conditioning, no state token, 10 Euler steps.

    Sketch, not run as a doctest (about 3.3 B parameters)::

        lerobot_pi05().network_calls == 10
    """
    from .adapter import LeRobotPi0Adapter

    return _spec(build_pi05("lerobot", seed), LeRobotPi0Adapter(), "lerobot-pi05", [
        RANDOM_WEIGHTS, "stand-in SigLIP (so400m/14 sizes) and a 257152-token embedding",
    ], batch=batch)


PRESETS: dict[str, Callable[..., Any]] = {
    "lerobot-multi-task-dit": lerobot_multi_task_dit,
    "lerobot-multi-task-dit-flow": lerobot_multi_task_dit_flow,
    "lerobot-pi0": lerobot_pi0,
    "lerobot-pi05": lerobot_pi05,
}

__all__ = [
    "MULTI_TASK_DIT",
    "PI0",
    "PRESETS",
    "build_multi_task_dit",
    "build_pi0",
    "build_pi05",
    "lerobot_multi_task_dit",
    "lerobot_multi_task_dit_flow",
    "lerobot_pi0",
    "lerobot_pi05",
]
