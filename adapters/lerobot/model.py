"""Stand-ins for LeRobot's diffusion and flow-matching policies (``multi_task_dit``, ``pi0``,
``pi0.5``): same module tree, attribute names and call patterns, small configs, random weights.

LeRobot (huggingface/lerobot 0.6.x) needs Python >= 3.12 and torch < 2.12, so it cannot be
imported next to this package's torch. These classes were written from reading its source at
commit ``7427f31801f944f5ec9ce53cda02862ce7d1638b`` (``src/lerobot/policies/multi_task_dit/``,
``pi0/``, ``pi05/``, ``pi_gemma.py``, ``common/vla_utils.py``, ``common/flow_matching.py``) so that
the adapters in :mod:`policyprune.adapters.lerobot.adapter` are tested on the structure they
will meet. They are not checked against upstream outputs (no fixtures can be made here), and
the pretrained encoders (CLIP, SigLIP, PaliGemma's vocabulary) are small random stand-ins.

Two families:

* **multi_task_dit** (:class:`MultiTaskDiTPolicy`): ``observation_encoder.encode(batch)`` gives
  one conditioning vector per chunk; ``noise_predictor`` (:class:`DiffusionTransformer`) is a
  DiT whose ``transformer_blocks`` are AdaLN-Zero blocks with RoPE self-attention; the
  ``objective`` is DDPM (100 steps, ``squaredcos_cap_v2``, epsilon) or flow matching
  (``x_t = t x + (1 - t) noise``, data at ``t = 1``).
* **pi0 / pi0.5** (:class:`PI0Policy`, :class:`PI05Policy`): ``model.paligemma_with_expert``
  holds a PaliGemma VLM (``paligemma.model.language_model.layers``) and a Gemma action expert
  (``gemma_expert.model.layers``) of the same depth. The prefix (images + language) runs once
  through the VLM and leaves a key/value cache; each of the 10 Euler steps runs the expert on
  the suffix (state + noisy actions + time), expert layer ``i`` attending to the cache slot
  its ``self_attn.layer_idx`` names (the prefix keys/values of VLM layer ``i``). Training
  (``PI0Pytorch.forward``) walks both towers in lock step instead, in one joint attention per
  layer (:func:`compute_layer_complete`), calling the layers' submodules, not the layers.

Example:
    >>> import torch
    >>> from policyprune.adapters.lerobot.presets import build_pi0, build_multi_task_dit
    >>> pi0 = build_pi0("small")
    >>> batch = pi0_batch(pi0, batch=2)
    >>> loss, info = pi0(batch)
    >>> loss.ndim, pi0.predict_action_chunk(batch).shape
    (0, torch.Size([2, 4, 2]))
    >>> dit = build_multi_task_dit("small")
    >>> dit(multi_task_dit_batch(dit, batch=2))[0].ndim
    0
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from policyprune.errors import InvalidType, InvalidValue, check_choice, check_int, check_real

#: The LeRobot commit these stand-ins were written from.
LEROBOT_COMMIT = "7427f31801f944f5ec9ce53cda02862ce7d1638b"

# LeRobot's batch keys (lerobot/utils/constants.py).
OBS_STATE = "observation.state"
OBS_IMAGES = "observation.images"
OBS_LANGUAGE_TOKENS = "observation.language.tokens"
OBS_LANGUAGE_ATTENTION_MASK = "observation.language.attention_mask"
ACTION = "action"
#: openpi's additive mask value for blocked attention (lerobot/utils/constants.py).
OPENPI_ATTENTION_MASK_VALUE = -2.3819763e38

__all__ = [
    "ACTION",
    "LEROBOT_COMMIT",
    "OBS_IMAGES",
    "OBS_LANGUAGE_ATTENTION_MASK",
    "OBS_LANGUAGE_TOKENS",
    "OBS_STATE",
    "DDPMScheduler",
    "DiffusionObjective",
    "DiffusionTransformer",
    "FlowMatchingObjective",
    "GemmaConfig",
    "KVCache",
    "MultiTaskDiTConfig",
    "MultiTaskDiTPolicy",
    "ObservationEncoder",
    "PI05Policy",
    "PI05Pytorch",
    "PI0Config",
    "PI0Policy",
    "PI0Pytorch",
    "PaliGemmaWithExpertModel",
    "PiGemmaModel",
    "PolicyFeature",
    "TransformerBlock",
    "clone_past_key_values",
    "compute_layer_complete",
    "create_sinusoidal_pos_embedding",
    "make_att_2d_masks",
    "multi_task_dit_batch",
    "pad_vector",
    "pi0_batch",
    "prepare_attention_masks_4d",
    "reduce_losses",
]


# ---------------------------------------------------------------------------------------------
# configuration (the fields of LeRobot's config dataclasses these models read)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PolicyFeature:
    """One input or output feature, as LeRobot's ``PolicyFeature``: ``type`` and ``shape``.

    >>> PolicyFeature("VISUAL", (3, 32, 32)).shape
    (3, 32, 32)
    """

    type: str
    shape: tuple[int, ...]

    def __post_init__(self) -> None:
        check_choice("feature type", self.type, ("STATE", "VISUAL", "ACTION", "ENV"))
        if not (isinstance(self.shape, tuple) and all(isinstance(s, int) and s > 0 for s in self.shape)):
            raise InvalidValue("feature shape", "a tuple of positive ints", repr(self.shape))


class _Features:
    # LeRobot's PreTrainedConfig properties over input_features / output_features.
    input_features: dict[str, PolicyFeature]
    output_features: dict[str, PolicyFeature]

    @property
    def image_features(self) -> dict[str, PolicyFeature]:
        return {k: f for k, f in self.input_features.items() if f.type == "VISUAL"}

    @property
    def robot_state_feature(self) -> PolicyFeature | None:
        return self.input_features.get(OBS_STATE)

    @property
    def action_feature(self) -> PolicyFeature:
        return self.output_features[ACTION]


def _features(state: int, action: int, cameras: int, image: tuple[int, int, int]) -> Any:
    inputs = {OBS_STATE: PolicyFeature("STATE", (state,))}
    for i in range(cameras):
        inputs[f"{OBS_IMAGES}.cam{i}"] = PolicyFeature("VISUAL", image)
    return field(default_factory=lambda: dict(inputs)), field(
        default_factory=lambda: {ACTION: PolicyFeature("ACTION", (action,))}
    )


_MTD_IN, _MTD_OUT = _features(7, 7, 1, (3, 224, 224))


@dataclass
class MultiTaskDiTConfig(_Features):
    """The ``MultiTaskDiTConfig`` fields the model reads (LeRobot defaults), plus stand-in sizes
    for the CLIP encoders (``vision_*``, ``text_*``: CLIP ViT-B/16's by default).

    >>> MultiTaskDiTConfig().num_layers, MultiTaskDiTConfig().num_train_timesteps
    (6, 100)
    >>> MultiTaskDiTConfig(objective="score")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: objective: expected one of ['diffusion', 'flow_matching'], got 'score'
    """

    n_obs_steps: int = 2
    horizon: int = 32
    n_action_steps: int = 24
    objective: str = "diffusion"
    noise_scheduler_type: str = "DDPM"
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    num_inference_steps: int | None = None
    sigma_min: float = 0.0
    num_integration_steps: int = 100
    integration_method: str = "euler"
    timestep_sampling_strategy: str = "beta"
    timestep_sampling_s: float = 0.999
    timestep_sampling_alpha: float = 1.5
    timestep_sampling_beta: float = 1.0
    hidden_dim: int = 512
    num_layers: int = 6
    num_heads: int = 8
    dropout: float = 0.1
    use_positional_encoding: bool = False
    timestep_embed_dim: int = 256
    use_rope: bool = True
    rope_base: float = 10000.0
    tokenizer_max_length: int = 77
    do_mask_loss_for_padding: bool = False
    input_features: dict[str, PolicyFeature] = _MTD_IN
    output_features: dict[str, PolicyFeature] = _MTD_OUT
    # stand-in encoder sizes (upstream loads CLIP ViT-B/16 for both)
    vision_embed_dim: int = 768
    vision_patch_size: int = 16
    text_embed_dim: int = 512
    text_vocab_size: int = 49408

    def __post_init__(self) -> None:
        check_choice("objective", self.objective, ("diffusion", "flow_matching"))
        check_choice("noise_scheduler_type", self.noise_scheduler_type, ("DDPM",))
        check_choice("prediction_type", self.prediction_type, ("epsilon", "sample"))
        check_choice("integration_method", self.integration_method, ("euler", "rk4"))
        check_choice(
            "timestep_sampling_strategy", self.timestep_sampling_strategy, ("uniform", "beta")
        )
        for name in ("n_obs_steps", "horizon", "num_train_timesteps", "hidden_dim", "num_layers",
                     "num_heads", "timestep_embed_dim", "num_integration_steps",
                     "tokenizer_max_length", "vision_embed_dim", "vision_patch_size",
                     "text_embed_dim", "text_vocab_size"):
            check_int(name, getattr(self, name), low=1)
        if self.hidden_dim % self.num_heads:
            raise InvalidValue("hidden_dim", f"a multiple of num_heads={self.num_heads}",
                               self.hidden_dim)
        check_real("dropout", self.dropout, low=0, high=1)
        check_real("sigma_min", self.sigma_min, low=0, high=1)
        if self.timestep_embed_dim % 2:
            raise InvalidValue("timestep_embed_dim", "an even int", self.timestep_embed_dim)

    @property
    def is_diffusion(self) -> bool:
        return self.objective == "diffusion"

    @property
    def is_flow_matching(self) -> bool:
        return self.objective == "flow_matching"


@dataclass(frozen=True)
class GemmaConfig:
    """A Gemma tower's size, as LeRobot's ``GemmaConfig`` (openpi ``gemma.py: Config``).

    >>> GEMMA_VARIANTS["gemma_300m"].width
    1024
    """

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self) -> None:
        for name in ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim"):
            check_int(f"GemmaConfig.{name}", getattr(self, name), low=1)
        if self.num_heads % self.num_kv_heads:
            raise InvalidValue("GemmaConfig.num_kv_heads", "a divisor of num_heads",
                               self.num_kv_heads)
        if self.head_dim % 2:
            raise InvalidValue("GemmaConfig.head_dim", "an even int (RoPE)", self.head_dim)


GEMMA_VARIANTS = {
    "gemma_300m": GemmaConfig(1024, 18, 4096, 8, 1, 256),
    "gemma_2b": GemmaConfig(2048, 18, 16_384, 8, 1, 256),
}


def get_gemma_config(variant: str | GemmaConfig) -> GemmaConfig:
    """A variant name's size (LeRobot's ``get_gemma_config``), or a given :class:`GemmaConfig`.

    >>> get_gemma_config("gemma_2b").depth
    18
    """
    if isinstance(variant, GemmaConfig):
        return variant
    return GEMMA_VARIANTS[check_choice("gemma variant", variant, tuple(GEMMA_VARIANTS))]


_PI_IN, _PI_OUT = _features(8, 7, 1, (3, 224, 224))


@dataclass
class PI0Config(_Features):
    """The ``PI0Config`` / ``PI05Config`` fields the model reads (LeRobot's pi0 defaults).

    ``paligemma_variant`` / ``action_expert_variant`` take a name or, for small stand-ins, a
    :class:`GemmaConfig`. ``vocab_size`` and ``vision_*`` size the stand-in PaliGemma
    vocabulary and SigLIP tower (upstream: 257152 tokens, SigLIP so400m/14).

    >>> c = PI0Config()
    >>> c.chunk_size, c.num_inference_steps, get_gemma_config(c.action_expert_variant).depth
    (50, 10, 18)
    """

    paligemma_variant: str | GemmaConfig = "gemma_2b"
    action_expert_variant: str | GemmaConfig = "gemma_300m"
    dtype: str = "float32"
    n_obs_steps: int = 1
    chunk_size: int = 50
    n_action_steps: int = 50
    max_state_dim: int = 32
    max_action_dim: int = 32
    num_inference_steps: int = 10
    time_sampling_beta_alpha: float = 1.5
    time_sampling_beta_beta: float = 1.0
    time_sampling_scale: float = 0.999
    time_sampling_offset: float = 0.001
    min_period: float = 4e-3
    max_period: float = 4.0
    image_resolution: tuple[int, int] = (224, 224)
    tokenizer_max_length: int = 48
    input_features: dict[str, PolicyFeature] = _PI_IN
    output_features: dict[str, PolicyFeature] = _PI_OUT
    # stand-in sizes (upstream: PaliGemma's 257152-token vocabulary, SigLIP so400m/14)
    vocab_size: int = 257_152
    vision_width: int = 1152
    vision_layers: int = 27
    vision_heads: int = 16
    vision_mlp_dim: int = 4304
    vision_patch_size: int = 14

    def __post_init__(self) -> None:
        get_gemma_config(self.paligemma_variant)
        get_gemma_config(self.action_expert_variant)
        check_choice("dtype", self.dtype, ("float32",))  # bfloat16 is not modelled
        for name in ("chunk_size", "n_action_steps", "max_state_dim", "max_action_dim",
                     "num_inference_steps", "tokenizer_max_length", "vocab_size",
                     "vision_width", "vision_heads", "vision_mlp_dim", "vision_patch_size"):
            check_int(name, getattr(self, name), low=1)
        check_int("vision_layers", self.vision_layers, low=0)
        if self.n_action_steps > self.chunk_size:
            raise InvalidValue("n_action_steps", f"<= chunk_size ({self.chunk_size})",
                               self.n_action_steps)
        res = self.image_resolution
        if not (isinstance(res, tuple) and len(res) == 2 and res[0] == res[1]
                and res[0] % self.vision_patch_size == 0):
            raise InvalidValue("image_resolution",
                               f"a square (H, H) with H a multiple of {self.vision_patch_size}",
                               repr(res))


# ---------------------------------------------------------------------------------------------
# multi_task_dit
# ---------------------------------------------------------------------------------------------
def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """AdaLN-Zero modulation ``x (1 + scale) + shift``.

    >>> modulate(torch.ones(1, 2), torch.zeros(1, 2), torch.ones(1, 2)).tolist()
    [[2.0, 2.0]]
    """
    return x * (1 + scale) + shift


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal timestep embedding: (B,) -> (B, dim), ``[sin, cos]``.

    >>> SinusoidalPosEmb(8)(torch.tensor([0, 99])).shape
    torch.Size([2, 8])
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, x: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=x.device) * -(math.log(10000) / (half - 1)))
        emb = x[:, None] * freqs[None, :]  # (B, half)
        return torch.cat((emb.sin(), emb.cos()), dim=-1)  # (B, dim)


class RotaryPositionalEmbedding(nn.Module):
    """RoPE with the cos/sin tables precomputed as (non-persistent) buffers, as upstream.

    >>> q = torch.randn(1, 2, 5, 8)
    >>> [t.shape for t in RotaryPositionalEmbedding(8, 16)(q, q)][0]
    torch.Size([1, 2, 5, 8])
    """

    def __init__(self, head_dim: int, max_seq_len: int = 512, base: float = 10000.0) -> None:
        super().__init__()
        if head_dim % 2:
            raise InvalidValue("head_dim", "an even int (RoPE)", head_dim)
        self.head_dim, self.max_seq_len, self.base = head_dim, max_seq_len, base
        inv_freq = 1.0 / (base ** (torch.arange(0, head_dim, 2).float() / head_dim))
        self.register_buffer("inv_freq", inv_freq, persistent=False)
        t = torch.arange(max_seq_len, dtype=inv_freq.dtype)
        emb = torch.cat([torch.outer(t, inv_freq)] * 2, dim=-1)  # (T, Dh)
        self.register_buffer("_cos_cached", emb.cos()[None, None], persistent=False)
        self.register_buffer("_sin_cached", emb.sin()[None, None], persistent=False)

    @staticmethod
    def _rotate_half(x: Tensor) -> Tensor:
        x1, x2 = x[..., : x.shape[-1] // 2], x[..., x.shape[-1] // 2 :]
        return torch.cat((-x2, x1), dim=-1)

    def forward(self, q: Tensor, k: Tensor) -> tuple[Tensor, Tensor]:
        seq_len = q.shape[2]  # q, k: (B, H, T, Dh)
        cos = self._cos_cached[:, :, :seq_len].to(q.dtype)
        sin = self._sin_cached[:, :, :seq_len].to(q.dtype)
        return q * cos + self._rotate_half(q) * sin, k * cos + self._rotate_half(k) * sin


class RoPEAttention(nn.Module):
    """Self-attention with a fused ``qkv_proj`` (rows q, k, v), RoPE and ``out_proj``.

    >>> RoPEAttention(16, 2, max_seq_len=8)(torch.randn(2, 8, 16)).shape
    torch.Size([2, 8, 16])
    """

    def __init__(self, hidden_size: int, num_heads: int, dropout: float = 0.0,
                 max_seq_len: int = 512, rope_base: float = 10000.0) -> None:
        super().__init__()
        self.hidden_size, self.num_heads = hidden_size, num_heads
        self.head_dim = hidden_size // num_heads
        self.qkv_proj = nn.Linear(hidden_size, 3 * hidden_size, bias=True)
        self.out_proj = nn.Linear(hidden_size, hidden_size, bias=True)
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.rope = RotaryPositionalEmbedding(self.head_dim, max_seq_len, rope_base)

    def forward(self, x: Tensor) -> Tensor:
        b, t, _ = x.shape
        qkv = self.qkv_proj(x).reshape(b, t, 3, self.num_heads, self.head_dim)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # 3 x (B, H, T, Dh)
        q, k = self.rope(q, k)
        p = self.dropout.p if isinstance(self.dropout, nn.Dropout) and self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=p)  # (B, H, T, Dh)
        return self.out_proj(out.transpose(1, 2).reshape(b, t, self.hidden_size))


class TransformerBlock(nn.Module):
    """DiT block with AdaLN-Zero: ``adaLN_modulation`` (SiLU, Linear -> 6D) drives shift / scale /
    gate of the attention and MLP branches; attention is :class:`RoPEAttention` (``attn``) or
    ``nn.MultiheadAttention`` (``multihead_attn``).

    >>> TransformerBlock(16, 2, num_features=12, max_seq_len=8)(torch.randn(2, 8, 16),
    ...     torch.randn(2, 12)).shape
    torch.Size([2, 8, 16])
    """

    def __init__(self, hidden_size: int = 128, num_heads: int = 4, num_features: int = 128,
                 dropout: float = 0.0, use_rope: bool = False, max_seq_len: int = 512,
                 rope_base: float = 10000.0) -> None:
        super().__init__()
        self.use_rope = use_rope
        if use_rope:
            self.attn = RoPEAttention(hidden_size, num_heads, dropout, max_seq_len, rope_base)
        else:
            self.multihead_attn = nn.MultiheadAttention(
                hidden_size, num_heads=num_heads, batch_first=True, dropout=dropout
            )
        self.norm1 = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.norm2 = nn.LayerNorm(hidden_size, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(hidden_size, hidden_size * 4),
            nn.GELU(approximate="tanh"),
            nn.Linear(hidden_size * 4, hidden_size),
        )
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(num_features, 6 * hidden_size))

    def forward(self, x: Tensor, features: Tensor) -> Tensor:  # x (B, T, D), features (B, F)
        mods = self.adaLN_modulation(features).chunk(6, dim=1)  # 6 x (B, D)
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = (m[:, None] for m in mods)
        h = modulate(self.norm1(x), shift_msa, scale_msa)
        if self.use_rope:
            attn_out = self.attn(h)
        else:
            attn_out, _ = self.multihead_attn(h, h, h)
        x = x + gate_msa * attn_out  # (B, T, D)
        return x + gate_mlp * self.mlp(modulate(self.norm2(x), shift_mlp, scale_mlp))


class DiffusionTransformer(nn.Module):
    """The noise (or velocity) predictor: ``forward(x (B, T, A), timestep (B,), conditioning_vec
    (B, C)) -> (B, T, A)``; ``transformer_blocks`` is the prunable ``nn.ModuleList``.

    >>> cfg = MultiTaskDiTConfig(horizon=8, hidden_dim=16, num_layers=2, num_heads=2,
    ...     timestep_embed_dim=8)
    >>> net = DiffusionTransformer(cfg, conditioning_dim=10)
    >>> net(torch.randn(2, 8, 7), torch.tensor([0, 99]), conditioning_vec=torch.randn(2, 10)).shape
    torch.Size([2, 8, 7])
    """

    def __init__(self, config: MultiTaskDiTConfig, conditioning_dim: int) -> None:
        super().__init__()
        self.config = config
        self.conditioning_dim = conditioning_dim
        self.action_dim = config.action_feature.shape[0]
        self.horizon = config.horizon
        self.hidden_size = config.hidden_dim
        self.num_layers = config.num_layers
        self.num_heads = config.num_heads
        self.dropout = config.dropout
        self.use_rope = config.use_rope
        self.timestep_embed_dim = e = config.timestep_embed_dim
        self.time_mlp = nn.Sequential(
            SinusoidalPosEmb(e), nn.Linear(e, 2 * e), nn.GELU(), nn.Linear(2 * e, e), nn.GELU()
        )
        self.cond_dim = e + conditioning_dim
        self.input_proj = nn.Linear(self.action_dim, self.hidden_size)
        self.pos_embedding = (
            nn.Parameter(torch.empty(1, self.horizon, self.hidden_size).normal_(std=0.02))
            if config.use_positional_encoding
            else None
        )
        self.transformer_blocks = nn.ModuleList(
            TransformerBlock(self.hidden_size, self.num_heads, self.cond_dim, self.dropout,
                             self.use_rope, self.horizon, config.rope_base)
            for _ in range(self.num_layers)
        )
        self.output_proj = nn.Linear(self.hidden_size, self.action_dim)
        for block in self.transformer_blocks:  # AdaLN-Zero: every block starts as the identity
            nn.init.constant_(block.adaLN_modulation[-1].weight, 0)
            nn.init.constant_(block.adaLN_modulation[-1].bias, 0)

    def forward(self, x: Tensor, timestep: Tensor, conditioning_vec: Tensor) -> Tensor:
        cond = torch.cat([self.time_mlp(timestep), conditioning_vec], dim=-1)  # (B, E + C)
        h = self.input_proj(x)  # (B, T, D)
        if self.pos_embedding is not None:
            h = h + self.pos_embedding[:, : x.shape[1]]
        for block in self.transformer_blocks:
            h = block(h, cond)  # (B, T, D)
        return self.output_proj(h)  # (B, T, A)


class CLIPVisionEncoder(nn.Module):
    """**Stand-in** for the CLIP vision tower's CLS token: patch conv + mean pool + LayerNorm;
    (N, 3, H, W) -> (N, embed_dim, 1, 1) as upstream's wrapper returns it.

    >>> CLIPVisionEncoder(8, 4)(torch.randn(2, 3, 8, 8)).shape
    torch.Size([2, 8, 1, 1])
    """

    def __init__(self, embed_dim: int, patch_size: int) -> None:
        super().__init__()
        self.model = nn.Sequential(nn.Conv2d(3, embed_dim, patch_size, patch_size),
                                   nn.Flatten(2))
        self.post_layernorm = nn.LayerNorm(embed_dim)
        self.num_non_spatial_tokens = 1
        self.embed_dim = embed_dim

    def forward(self, x: Tensor) -> Tensor:
        cls = self.post_layernorm(self.model(x).mean(-1))  # (N, E)
        return cls.reshape(cls.shape[0], self.embed_dim, 1, 1)

    def get_output_shape(self) -> tuple[int, int, int]:
        return (self.embed_dim, 1, 1)


class _TextTower(nn.Module):
    # Stand-in for CLIPTextModel: token embedding, masked mean as the pooled output.
    def __init__(self, vocab: int, dim: int) -> None:
        super().__init__()
        self.embeddings = nn.Embedding(vocab, dim)
        self.config = SimpleNamespace(hidden_size=dim, vocab_size=vocab)

    def forward(self, input_ids: Tensor, attention_mask: Tensor) -> SimpleNamespace:
        m = attention_mask.to(self.embeddings.weight.dtype)[..., None]  # (B, L, 1)
        pooled = (self.embeddings(input_ids) * m).sum(1) / m.sum(1).clamp(min=1)  # (B, E)
        return SimpleNamespace(pooler_output=pooled)


class CLIPTextEncoder(nn.Module):
    """**Stand-in** for upstream's frozen CLIP text tower + trainable ``projection``:
    (B, L) tokens and mask -> (B, projection_dim).

    >>> enc = CLIPTextEncoder(vocab=10, text_embed_dim=6, projection_dim=4)
    >>> enc(torch.tensor([[1, 2]]), torch.ones(1, 2, dtype=torch.long)).shape
    torch.Size([1, 4])
    """

    def __init__(self, vocab: int, text_embed_dim: int, projection_dim: int) -> None:
        super().__init__()
        self.text_encoder = _TextTower(vocab, text_embed_dim)
        for p in self.text_encoder.parameters():  # frozen, as upstream
            p.requires_grad = False
        self.text_embed_dim = text_embed_dim
        self.projection = nn.Linear(text_embed_dim, projection_dim)

    def forward(self, input_ids: Tensor, attention_mask: Tensor) -> Tensor:
        with torch.no_grad():
            pooled = self.text_encoder(input_ids=input_ids,
                                       attention_mask=attention_mask).pooler_output
        return self.projection(pooled)  # (B, P)


class ObservationEncoder(nn.Module):
    """``encode(batch) -> (B, n_obs_steps * (state + cameras * E + hidden))``: state, CLIP CLS per
    camera and the projected text feature per observation step, flattened (upstream's order).
    Image resizing / cropping is not modelled: images come at their final size.

    >>> from policyprune.adapters.lerobot.presets import build_multi_task_dit
    >>> p = build_multi_task_dit("small")  # 2 steps x (state 2 + camera 16 + text 32)
    >>> p.observation_encoder.encode(p._prepare_batch(multi_task_dit_batch(p, 2))).shape
    torch.Size([2, 100])
    """

    def __init__(self, config: MultiTaskDiTConfig) -> None:
        super().__init__()
        self.config = config
        self.camera_names = list(config.image_features)
        self.num_cameras = len(self.camera_names)
        self.vision_encoder = (
            CLIPVisionEncoder(config.vision_embed_dim, config.vision_patch_size)
            if self.num_cameras else None
        )
        self.vision_encoders = None
        state = config.robot_state_feature
        self.robot_state_dim = state.shape[0] if state is not None else 0
        self.text_dim = config.hidden_dim
        self.text_encoder = CLIPTextEncoder(config.text_vocab_size, config.text_embed_dim,
                                            self.text_dim)
        total = self.robot_state_dim + self.text_dim
        if self.vision_encoder is not None:
            c, h, w = self.vision_encoder.get_output_shape()
            total += c * h * w * self.num_cameras
        self.conditioning_dim = total * config.n_obs_steps

    def encode(self, batch: dict[str, Tensor]) -> Tensor:
        b, s = batch[OBS_STATE].shape[:2]
        feats = [batch[OBS_STATE]]  # (B, S, state)
        if self.vision_encoder is not None:
            images = batch[OBS_IMAGES]  # (B, S, N, 3, H, W)
            if images.ndim == 5:
                images = images.unsqueeze(1)
            flat = self.vision_encoder(images.flatten(0, 2)).flatten(1)  # (B*S*N, E)
            feats.append(flat.reshape(b, s, -1))  # (B, S, N*E)
        if self.text_encoder is not None and OBS_LANGUAGE_TOKENS in batch:
            text = self.text_encoder(batch[OBS_LANGUAGE_TOKENS],
                                     batch[OBS_LANGUAGE_ATTENTION_MASK])  # (B, hidden)
            feats.append(text[:, None].expand(-1, s, -1))
        return torch.cat(feats, dim=-1).flatten(1)  # (B, S * per-step)


class DDPMScheduler:
    """**Stand-in** for the diffusers ``DDPMScheduler`` pieces multi_task_dit uses: ``config``,
    ``alphas_cumprod``, ``add_noise``, ``set_timesteps`` ("leading" spacing), ``timesteps``,
    ``step`` (ancestral, "fixed_small" variance, x0 clipping).

    >>> s = DDPMScheduler(100)
    >>> s.set_timesteps(100); int(s.timesteps[0]), s.config.prediction_type
    (99, 'epsilon')
    """

    def __init__(self, num_train_timesteps: int = 100, beta_start: float = 1e-4,
                 beta_end: float = 0.02, beta_schedule: str = "squaredcos_cap_v2",
                 clip_sample: bool = True, clip_sample_range: float = 1.0,
                 prediction_type: str = "epsilon") -> None:
        from policyprune.sampling.schedules import make_betas

        self.config = SimpleNamespace(
            num_train_timesteps=num_train_timesteps, beta_start=beta_start, beta_end=beta_end,
            beta_schedule=beta_schedule, clip_sample=clip_sample,
            clip_sample_range=clip_sample_range, prediction_type=prediction_type,
        )
        self.betas = make_betas(beta_schedule, num_train_timesteps, beta_start, beta_end,
                                dtype=torch.float32)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)  # (T,)
        self.set_timesteps(num_train_timesteps)

    def set_timesteps(self, num_inference_steps: int) -> None:
        t = self.config.num_train_timesteps
        check_int("num_inference_steps", num_inference_steps, low=1, high=t)
        self.num_inference_steps = num_inference_steps
        ratio = t // num_inference_steps
        self.timesteps = (torch.arange(num_inference_steps) * ratio).flip(0).long()

    def add_noise(self, original: Tensor, noise: Tensor, timesteps: Tensor) -> Tensor:
        ab = self.alphas_cumprod.to(original.device, original.dtype)[timesteps]  # (B,)
        ab = ab.reshape(-1, *([1] * (original.ndim - 1)))
        return ab.sqrt() * original + (1 - ab).sqrt() * noise

    def step(self, model_output: Tensor, timestep: int | Tensor, sample: Tensor,
             generator: torch.Generator | None = None) -> SimpleNamespace:
        t = int(timestep)
        prev = t - self.config.num_train_timesteps // self.num_inference_steps
        ac = self.alphas_cumprod
        ab_t, ab_prev = float(ac[t]), float(ac[prev]) if prev >= 0 else 1.0
        alpha_t = ab_t / ab_prev
        if self.config.prediction_type == "epsilon":
            x0 = (sample - (1 - ab_t) ** 0.5 * model_output) / ab_t**0.5
        else:
            x0 = model_output
        if self.config.clip_sample:
            r = self.config.clip_sample_range
            x0 = x0.clamp(-r, r)
        mean = (ab_prev**0.5 * (1 - alpha_t) / (1 - ab_t)) * x0 + (
            alpha_t**0.5 * (1 - ab_prev) / (1 - ab_t)
        ) * sample
        if t > 0:
            var = max((1 - ab_prev) / (1 - ab_t) * (1 - alpha_t), 1e-20)
            noise = torch.randn(sample.shape, generator=generator, dtype=sample.dtype)
            mean = mean + var**0.5 * noise.to(sample.device)
        return SimpleNamespace(prev_sample=mean, pred_original_sample=x0)


def _masked_mean(loss: Tensor, batch: dict[str, Tensor], use_mask: bool) -> Tensor:
    if use_mask and "action_is_pad" in batch:
        mask = ~batch["action_is_pad"].unsqueeze(-1)  # (B, T, 1)
        return (loss * mask).sum() / (mask.sum() * loss.shape[-1]).clamp_min(1)
    return loss.mean()


class DiffusionObjective(nn.Module):
    """DDPM objective: ``compute_loss(model, batch, conditioning_vec)`` (epsilon or sample MSE)
    and ``conditional_sample(model, batch_size, conditioning_vec)`` (the full DDPM loop).

    >>> from policyprune.adapters.lerobot.presets import build_multi_task_dit
    >>> p = build_multi_task_dit("small", num_inference_steps=10)
    >>> b = p._prepare_batch(multi_task_dit_batch(p, 2))
    >>> c = p.observation_encoder.encode(b)
    >>> p.objective.compute_loss(p.noise_predictor, b, c).ndim
    0
    >>> p.objective.conditional_sample(p.noise_predictor, 2, c).shape
    torch.Size([2, 4, 2])
    """

    def __init__(self, config: MultiTaskDiTConfig, action_dim: int, horizon: int,
                 do_mask_loss_for_padding: bool = False) -> None:
        super().__init__()
        self.config, self.action_dim, self.horizon = config, action_dim, horizon
        self.do_mask_loss_for_padding = do_mask_loss_for_padding
        self.noise_scheduler = DDPMScheduler(
            config.num_train_timesteps, config.beta_start, config.beta_end,
            config.beta_schedule, config.clip_sample, config.clip_sample_range,
            config.prediction_type,
        )
        self.num_inference_steps = config.num_inference_steps or config.num_train_timesteps

    def compute_loss(self, model: nn.Module, batch: dict[str, Tensor],
                     conditioning_vec: Tensor) -> Tensor:
        clean = batch[ACTION]  # (B, T, A)
        noise = torch.randn_like(clean)
        timesteps = torch.randint(0, self.noise_scheduler.config.num_train_timesteps,
                                  (clean.shape[0],), device=clean.device).long()
        noisy = self.noise_scheduler.add_noise(clean, noise, timesteps)
        target = noise if self.noise_scheduler.config.prediction_type == "epsilon" else clean
        predicted = model(noisy, timesteps, conditioning_vec=conditioning_vec)  # (B, T, A)
        loss = F.mse_loss(predicted, target, reduction="none")
        return _masked_mean(loss, batch, self.do_mask_loss_for_padding)

    @torch.no_grad()
    def conditional_sample(self, model: nn.Module, batch_size: int,
                           conditioning_vec: Tensor) -> Tensor:
        p = next(model.parameters())
        sample = torch.randn(batch_size, self.horizon, self.action_dim, dtype=p.dtype,
                             device=p.device)
        self.noise_scheduler.set_timesteps(self.num_inference_steps)
        for t in self.noise_scheduler.timesteps:
            ts = torch.full(sample.shape[:1], int(t), dtype=torch.long, device=sample.device)
            out = model(sample, ts, conditioning_vec=conditioning_vec)
            sample = self.noise_scheduler.step(out, t, sample).prev_sample
        return sample


class FlowMatchingObjective(nn.Module):
    """Flow-matching objective, data at ``t = 1``: ``x_t = t x + (1 - (1 - sigma_min) t) noise``,
    target ``x - (1 - sigma_min) noise``; Euler or RK4 from t = 0 to 1.

    >>> from policyprune.adapters.lerobot.presets import build_multi_task_dit
    >>> p = build_multi_task_dit("small", objective="flow_matching", num_integration_steps=4,
    ...     integration_method="rk4")
    >>> c = p.observation_encoder.encode(p._prepare_batch(multi_task_dit_batch(p, 2)))
    >>> p.objective.conditional_sample(p.noise_predictor, 2, c).shape
    torch.Size([2, 4, 2])
    """

    def __init__(self, config: MultiTaskDiTConfig, action_dim: int, horizon: int,
                 do_mask_loss_for_padding: bool = False) -> None:
        super().__init__()
        self.config, self.action_dim, self.horizon = config, action_dim, horizon
        self.do_mask_loss_for_padding = do_mask_loss_for_padding

    def _sample_timesteps(self, batch_size: int, device: torch.device) -> Tensor:
        c = self.config
        if c.timestep_sampling_strategy == "uniform":
            return torch.rand(batch_size, device=device)
        u = torch.distributions.Beta(c.timestep_sampling_alpha, c.timestep_sampling_beta)
        return c.timestep_sampling_s * (1.0 - u.sample((batch_size,)).to(device))

    def compute_loss(self, model: nn.Module, batch: dict[str, Tensor],
                     conditioning_vec: Tensor) -> Tensor:
        data = batch[ACTION]  # (B, T, A)
        noise = torch.randn_like(data)
        t = self._sample_timesteps(data.shape[0], data.device)
        te, smin = t.view(-1, 1, 1), self.config.sigma_min
        x_t = te * data + (1 - (1 - smin) * te) * noise
        predicted = model(x_t, t, conditioning_vec=conditioning_vec)  # (B, T, A) velocity
        loss = F.mse_loss(predicted, data - (1 - smin) * noise, reduction="none")
        return _masked_mean(loss, batch, self.do_mask_loss_for_padding)

    @torch.no_grad()
    def conditional_sample(self, model: nn.Module, batch_size: int,
                           conditioning_vec: Tensor) -> Tensor:
        p = next(model.parameters())
        x = torch.randn(batch_size, self.horizon, self.action_dim, dtype=p.dtype, device=p.device)
        grid = torch.linspace(0, 1, self.config.num_integration_steps + 1).tolist()

        def v(x_: Tensor, t: float) -> Tensor:
            tb = torch.full((x_.shape[0],), t, dtype=x_.dtype, device=x_.device)
            return model(x_, tb, conditioning_vec=conditioning_vec)

        for t0, t1 in zip(grid[:-1], grid[1:]):
            dt = t1 - t0
            if self.config.integration_method == "euler":
                x = x + dt * v(x, t0)
            else:
                k1 = v(x, t0)
                k2 = v(x + dt * k1 / 2, t0 + dt / 2)
                k3 = v(x + dt * k2 / 2, t0 + dt / 2)
                x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + v(x + dt * k3, t1))
        return x


class MultiTaskDiTPolicy(nn.Module):
    """LeRobot's ``MultiTaskDiTPolicy`` (stand-in): ``forward(batch) -> (loss, None)`` and
    ``predict_action_chunk`` on stacked observations (the observation queues of
    ``select_action`` are not modelled).

    The loss does not call the denoiser through the policy's forward: it calls
    ``objective.compute_loss(self.noise_predictor, batch, conditioning_vec)``.

    >>> from policyprune.adapters.lerobot.presets import build_multi_task_dit
    >>> p = build_multi_task_dit("small", num_inference_steps=10)
    >>> p.predict_action_chunk(multi_task_dit_batch(p, 2, actions=False)).shape
    torch.Size([2, 2, 2])
    """

    name = "multi_task_dit"

    def __init__(self, config: MultiTaskDiTConfig) -> None:
        super().__init__()
        if not isinstance(config, MultiTaskDiTConfig):
            raise InvalidType("config", "a MultiTaskDiTConfig", type(config).__name__)
        self.config = config
        self.observation_encoder = ObservationEncoder(config)
        self.noise_predictor = DiffusionTransformer(
            config, conditioning_dim=self.observation_encoder.conditioning_dim
        )
        objective = DiffusionObjective if config.is_diffusion else FlowMatchingObjective
        self.objective = objective(config, config.action_feature.shape[0], config.horizon,
                                   config.do_mask_loss_for_padding)
        self.reset()

    def reset(self) -> None:
        """Clear the observation and action queues (``env.reset()``)."""
        self._queues: dict[str, deque] = {
            OBS_STATE: deque(maxlen=self.config.n_obs_steps),
            ACTION: deque(maxlen=self.config.n_action_steps),
        }
        if self.config.image_features:
            self._queues[OBS_IMAGES] = deque(maxlen=self.config.n_obs_steps)

    def _prepare_batch(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        if self.config.image_features:  # (B, S, N, 3, H, W): cameras stacked, as upstream
            batch = dict(batch)
            batch[OBS_IMAGES] = torch.stack([batch[k] for k in self.config.image_features], -4)
        return batch

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, None]:
        batch = self._prepare_batch(batch)
        conditioning_vec = self.observation_encoder.encode(batch)  # (B, C)
        return self.objective.compute_loss(self.noise_predictor, batch, conditioning_vec), None

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor]) -> Tensor:
        """Actions (B, n_action_steps, A) for stacked observations (B, n_obs_steps, ...)."""
        self.eval()
        batch = self._prepare_batch(batch)
        b, s = batch[OBS_STATE].shape[:2]
        cond = self.observation_encoder.encode(batch)
        actions = self.objective.conditional_sample(self.noise_predictor, b, cond)
        return actions[:, s - 1 : s - 1 + self.config.n_action_steps]


# ---------------------------------------------------------------------------------------------
# pi0 / pi0.5: shared helpers (LeRobot's common/vla_utils.py and common/flow_matching.py)
# ---------------------------------------------------------------------------------------------
def create_sinusoidal_pos_embedding(time: Tensor, dimension: int, min_period: float,
                                    max_period: float, device: torch.device | str = "cpu"
                                    ) -> Tensor:
    """pi0's time embedding (computed in float64): (B,) -> (B, dimension), ``[sin, cos]``.

    >>> create_sinusoidal_pos_embedding(torch.tensor([0.5]), 8, 4e-3, 4.0).shape
    torch.Size([1, 8])
    """
    if dimension % 2:
        raise InvalidValue("dimension", "an even int", dimension)
    fraction = torch.linspace(0.0, 1.0, dimension // 2, dtype=torch.float64, device=device)
    period = min_period * (max_period / min_period) ** fraction  # (D/2,)
    sin_input = time[..., None] * (1.0 / period * 2 * math.pi)  # (B, D/2)
    return torch.cat([torch.sin(sin_input), torch.cos(sin_input)], dim=-1)


def make_att_2d_masks(pad_masks: Tensor, att_masks: Tensor) -> Tensor:
    """big_vision's prefix-LM masks: token i attends to j when ``cumsum(att)[j] <= cumsum(att)[i]``
    and both are real tokens; (B, N), (B, N) -> (B, N, N) bool.

    >>> make_att_2d_masks(torch.ones(1, 3, dtype=torch.bool), torch.tensor([[0, 1, 1]]))[0].int()
    tensor([[1, 0, 0],
            [1, 1, 0],
            [1, 1, 1]], dtype=torch.int32)
    """
    if att_masks.ndim != 2 or pad_masks.ndim != 2:
        raise InvalidValue("masks", "2-D (B, N) tensors",
                           f"{tuple(pad_masks.shape)}, {tuple(att_masks.shape)}")
    cumsum = torch.cumsum(att_masks, dim=1)
    att_2d = cumsum[:, None, :] <= cumsum[:, :, None]
    return att_2d & (pad_masks[:, None, :] * pad_masks[:, :, None])


def prepare_attention_masks_4d(att_2d_masks: Tensor) -> Tensor:
    """Bool (B, Q, K) -> additive float (B, 1, Q, K): 0 where allowed, openpi's large negative.

    >>> prepare_attention_masks_4d(torch.tensor([[[True, False]]]))[0, 0, 0, 0].item()
    0.0
    """
    return torch.where(att_2d_masks[:, None], 0.0, OPENPI_ATTENTION_MASK_VALUE)


def pad_vector(vector: Tensor, new_dim: int) -> Tensor:
    """Zero-pad the last dimension to ``new_dim`` (unchanged when already that wide or wider).

    >>> pad_vector(torch.ones(2, 3), 5).tolist()[0]
    [1.0, 1.0, 1.0, 0.0, 0.0]
    """
    if vector.shape[-1] >= new_dim:
        return vector
    return F.pad(vector, (0, new_dim - vector.shape[-1]))


class KVCache:
    """**Stand-in** for the parts of transformers' ``DynamicCache`` pi0 uses: ``update(k, v,
    layer_idx)`` appends along the sequence and returns the layer's keys / values; iterating
    yields ``(keys, values, sliding_window)`` per layer (what LeRobot's
    ``clone_past_key_values`` reads); built from such triples.

    >>> c = KVCache()
    >>> k, v = c.update(torch.zeros(1, 1, 3, 4), torch.zeros(1, 1, 3, 4), 0)
    >>> c.update(torch.ones(1, 1, 2, 4), torch.ones(1, 1, 2, 4), 0)[0].shape, len(c)
    (torch.Size([1, 1, 5, 4]), 1)
    """

    def __init__(self, entries: Iterable[Sequence[Any]] = ()) -> None:
        self.layers: list[tuple[Tensor, Tensor] | None] = [(e[0], e[1]) for e in entries]

    def update(self, key_states: Tensor, value_states: Tensor, layer_idx: int,
               cache_kwargs: dict[str, Any] | None = None) -> tuple[Tensor, Tensor]:
        while len(self.layers) <= layer_idx:  # transformers creates layers lazily too
            self.layers.append(None)
        old = self.layers[layer_idx]
        if old is not None:
            key_states = torch.cat([old[0], key_states], dim=-2)  # (B, Hkv, S + T, Dh)
            value_states = torch.cat([old[1], value_states], dim=-2)
        self.layers[layer_idx] = (key_states, value_states)
        return key_states, value_states

    def get_seq_length(self, layer_idx: int = 0) -> int:
        if layer_idx >= len(self.layers) or self.layers[layer_idx] is None:
            return 0
        return int(self.layers[layer_idx][0].shape[-2])

    def __len__(self) -> int:
        return len(self.layers)

    def __iter__(self) -> Iterator[tuple[Tensor, Tensor, None]]:
        for i, entry in enumerate(self.layers):
            if entry is None:
                raise InvalidValue(
                    f"past_key_values layer {i}", "a filled cache slot", "an empty slot",
                    "a layer's self_attn.layer_idx skips this slot: renumber the layer_idx of "
                    "the remaining layers after removing some",
                )
            yield entry[0], entry[1], None


def clone_past_key_values(past_key_values: Iterable[Sequence[Any]]) -> KVCache:
    """A fresh cache with cloned tensors, so a denoising step's appends leave the prefix's alone.

    >>> clone_past_key_values([(torch.zeros(1, 1, 2, 4), torch.zeros(1, 1, 2, 4), None)]
    ...     ).get_seq_length()
    2
    """
    return KVCache((e[0].clone(), e[1].clone(), None) for e in past_key_values)


def sample_beta(alpha: float, beta: float, bsize: int, device: torch.device) -> Tensor:
    """``Beta(alpha, beta)`` draws (sampled on the CPU, as upstream).

    >>> sample_beta(1.5, 1.0, 3, torch.device("cpu")).shape
    torch.Size([3])
    """
    dist = torch.distributions.Beta(torch.tensor(alpha), torch.tensor(beta))
    return dist.sample((bsize,)).to(device)


# ---------------------------------------------------------------------------------------------
# Gemma stand-ins (transformers' Gemma pieces + LeRobot's pi_gemma.py)
# ---------------------------------------------------------------------------------------------
@dataclass
class GemmaTextConfig:
    """The transformers ``GemmaConfig`` fields the towers read (``num_hidden_layers`` is kept
    equal to the depth by the adapter after a cut).

    >>> GemmaTextConfig.from_gemma(GEMMA_VARIANTS["gemma_300m"], 100, use_adarms=True
    ...     ).adarms_cond_dim
    1024
    """

    hidden_size: int
    intermediate_size: int
    num_attention_heads: int
    num_key_value_heads: int
    head_dim: int
    num_hidden_layers: int
    vocab_size: int = 257_152
    rms_norm_eps: float = 1e-6
    rope_theta: float = 10000.0
    use_adarms: bool = False
    adarms_cond_dim: int | None = None
    _attn_implementation: str = "eager"

    @classmethod
    def from_gemma(cls, g: GemmaConfig, vocab_size: int, use_adarms: bool) -> GemmaTextConfig:
        return cls(g.width, g.mlp_dim, g.num_heads, g.num_kv_heads, g.head_dim, g.depth,
                   vocab_size, use_adarms=use_adarms,
                   adarms_cond_dim=g.width if use_adarms else None)


class PiGemmaRMSNorm(nn.Module):
    """Gemma RMSNorm ``x / rms(x) * (1 + weight)``, or adaptive (AdaRMS) with ``dense`` (cond ->
    scale, shift, gate) when ``cond_dim`` is set; returns ``(normed, gate or None)``.

    >>> y, gate = PiGemmaRMSNorm(4)(torch.randn(2, 3, 4))
    >>> y.shape, gate
    (torch.Size([2, 3, 4]), None)
    >>> PiGemmaRMSNorm(4, cond_dim=2)(torch.randn(2, 3, 4), torch.randn(2, 2))[1].shape
    torch.Size([2, 1, 4])
    """

    def __init__(self, dim: int, eps: float = 1e-6, cond_dim: int | None = None) -> None:
        super().__init__()
        self.eps, self.dim, self.cond_dim = eps, dim, cond_dim
        if cond_dim is not None:
            self.dense = nn.Linear(cond_dim, dim * 3, bias=True)
            nn.init.zeros_(self.dense.weight)
        else:
            self.weight = nn.Parameter(torch.zeros(dim))
            self.dense = None

    def forward(self, x: Tensor, cond: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        normed = x * torch.rsqrt(x.float().square().mean(-1, keepdim=True) + self.eps)
        if cond is None or self.dense is None:
            return (normed * (1.0 + self.weight.float())).type_as(x), None
        mod = self.dense(cond)  # (B, 3D)
        if x.ndim == 3 and mod.ndim == 2:
            mod = mod.unsqueeze(1)  # one modulation for every token
        scale, shift, gate = mod.chunk(3, dim=-1)
        return (normed * (1 + scale.float()) + shift.float()).to(x.dtype), gate.to(x.dtype)


def _gated_residual(x: Tensor, y: Tensor, gate: Tensor | None) -> Tensor:
    return x + y if gate is None else x + y * gate


def layernorm_forward(layernorm: nn.Module, x: Tensor, cond: Tensor | None = None
                      ) -> tuple[Tensor, Tensor | None]:
    """``layernorm(x, cond=cond)`` when conditioned, else ``layernorm(x)`` (pi_gemma.py).

    >>> layernorm_forward(PiGemmaRMSNorm(4), torch.randn(1, 3, 4))[1] is None
    True
    """
    return layernorm(x, cond=cond) if cond is not None else layernorm(x)


class GemmaMLP(nn.Module):
    """Gated GELU MLP: ``down_proj(gelu_tanh(gate_proj(x)) * up_proj(x))``.

    >>> cfg = GemmaTextConfig(16, 32, 2, 1, 8, 2, vocab_size=10)
    >>> GemmaMLP(cfg)(torch.randn(1, 3, 16)).shape
    torch.Size([1, 3, 16])
    """

    def __init__(self, config: GemmaTextConfig) -> None:
        super().__init__()
        d, m = config.hidden_size, config.intermediate_size
        self.gate_proj = nn.Linear(d, m, bias=False)
        self.up_proj = nn.Linear(d, m, bias=False)
        self.down_proj = nn.Linear(m, d, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


class GemmaRotaryEmbedding(nn.Module):
    """RoPE tables from position ids: ``(x, position_ids (B, T)) -> cos, sin (B, T, Dh)``.

    >>> cfg = GemmaTextConfig(16, 32, 2, 1, 8, 2, vocab_size=10)
    >>> GemmaRotaryEmbedding(cfg)(torch.zeros(1), torch.arange(3)[None])[0].shape
    torch.Size([1, 3, 8])
    """

    def __init__(self, config: GemmaTextConfig) -> None:
        super().__init__()
        dh = config.head_dim
        inv = 1.0 / (config.rope_theta ** (torch.arange(0, dh, 2, dtype=torch.float32) / dh))
        self.register_buffer("inv_freq", inv, persistent=False)

    def forward(self, x: Tensor, position_ids: Tensor) -> tuple[Tensor, Tensor]:
        freqs = position_ids[..., None].float() * self.inv_freq  # (B, T, Dh/2)
        emb = torch.cat((freqs, freqs), dim=-1)
        return emb.cos().to(x.dtype), emb.sin().to(x.dtype)


def _rotate_half(x: Tensor) -> Tensor:
    x1, x2 = x[..., : x.shape[-1] // 2], x[..., x.shape[-1] // 2 :]
    return torch.cat((-x2, x1), dim=-1)


def apply_rotary_pos_emb(q: Tensor, k: Tensor, cos: Tensor, sin: Tensor,
                         unsqueeze_dim: int = 1) -> tuple[Tensor, Tensor]:
    """RoPE on (B, H, T, Dh) queries and keys (transformers' ``apply_rotary_pos_emb``).

    >>> q, c = torch.randn(1, 2, 3, 8), torch.ones(1, 3, 8)
    >>> torch.equal(apply_rotary_pos_emb(q, q, c, torch.zeros(1, 3, 8))[0], q)
    True
    """
    cos, sin = cos.unsqueeze(unsqueeze_dim), sin.unsqueeze(unsqueeze_dim)
    return q * cos + _rotate_half(q) * sin, k * cos + _rotate_half(k) * sin


def eager_attention_forward(module: nn.Module, query: Tensor, key: Tensor, value: Tensor,
                            attention_mask: Tensor | None, scaling: float, dropout: float = 0.0,
                            **kwargs: Any) -> tuple[Tensor, Tensor]:
    """Softmax attention with grouped kv heads and an additive mask: (B, T, H, Dh), weights.

    >>> att = GemmaAttention(GemmaTextConfig(16, 32, 2, 1, 8, 2, vocab_size=10), 0)
    >>> q, k = torch.randn(1, 2, 3, 8), torch.randn(1, 1, 5, 8)
    >>> eager_attention_forward(att, q, k, k, None, 8**-0.5)[0].shape
    torch.Size([1, 3, 2, 8])
    """
    groups = module.num_key_value_groups
    key = key.repeat_interleave(groups, dim=1)  # (B, H, S, Dh)
    value = value.repeat_interleave(groups, dim=1)
    scores = query @ key.transpose(2, 3) * scaling  # (B, H, T, S)
    if attention_mask is not None:
        scores = scores + attention_mask[:, :, :, : key.shape[-2]]
    weights = torch.softmax(scores, dim=-1, dtype=torch.float32).to(query.dtype)
    weights = F.dropout(weights, p=dropout, training=module.training)
    return (weights @ value).transpose(1, 2).contiguous(), weights


class GemmaAttention(nn.Module):
    """Gemma self-attention (q/k/v/o projections, grouped kv heads, RoPE); with a cache it
    appends its keys / values at slot ``layer_idx`` and attends to everything there.

    >>> cfg = GemmaTextConfig(16, 32, 2, 1, 8, 2, vocab_size=10)
    >>> x = torch.randn(1, 3, 16)
    >>> pe = GemmaRotaryEmbedding(cfg)(x, torch.arange(3)[None])
    >>> cache = KVCache()
    >>> GemmaAttention(cfg, 1)(x, pe, None, cache)[0].shape, cache.get_seq_length(1)
    (torch.Size([1, 3, 16]), 3)
    """

    def __init__(self, config: GemmaTextConfig, layer_idx: int) -> None:
        super().__init__()
        self.config, self.layer_idx = config, layer_idx
        self.head_dim = config.head_dim
        self.num_key_value_groups = config.num_attention_heads // config.num_key_value_heads
        self.scaling = self.head_dim**-0.5
        self.attention_dropout = 0.0
        d, h, hkv = config.hidden_size, config.num_attention_heads, config.num_key_value_heads
        self.q_proj = nn.Linear(d, h * self.head_dim, bias=False)
        self.k_proj = nn.Linear(d, hkv * self.head_dim, bias=False)
        self.v_proj = nn.Linear(d, hkv * self.head_dim, bias=False)
        self.o_proj = nn.Linear(h * self.head_dim, d, bias=False)

    def forward(self, hidden_states: Tensor, position_embeddings: tuple[Tensor, Tensor],
                attention_mask: Tensor | None, past_key_values: KVCache | None = None,
                **kwargs: Any) -> tuple[Tensor, Tensor]:
        shape = (*hidden_states.shape[:-1], -1, self.head_dim)
        q = self.q_proj(hidden_states).view(shape).transpose(1, 2)  # (B, H, T, Dh)
        k = self.k_proj(hidden_states).view(shape).transpose(1, 2)  # (B, Hkv, T, Dh)
        v = self.v_proj(hidden_states).view(shape).transpose(1, 2)
        q, k = apply_rotary_pos_emb(q, k, *position_embeddings)
        if past_key_values is not None:  # as transformers: update whenever a cache is given
            k, v = past_key_values.update(k, v, self.layer_idx)
        out, weights = eager_attention_forward(self, q, k, v, attention_mask, self.scaling)
        return self.o_proj(out.reshape(*hidden_states.shape[:-1], -1)), weights


class PiGemmaDecoderLayer(nn.Module):
    """Gemma decoder layer with (optionally adaptive) RMSNorm and gated residuals; returns the
    new residual stream (B, T, D).

    >>> cfg = GemmaTextConfig(16, 32, 2, 1, 8, 2, vocab_size=10)
    >>> x = torch.randn(1, 3, 16)
    >>> pe = GemmaRotaryEmbedding(cfg)(x, torch.arange(3)[None])
    >>> PiGemmaDecoderLayer(cfg, 0)(x, position_embeddings=pe).shape
    torch.Size([1, 3, 16])
    """

    def __init__(self, config: GemmaTextConfig, layer_idx: int) -> None:
        super().__init__()
        self.hidden_size = config.hidden_size
        self.self_attn = GemmaAttention(config, layer_idx)
        self.mlp = GemmaMLP(config)
        cond_dim = config.adarms_cond_dim if config.use_adarms else None
        self.input_layernorm = PiGemmaRMSNorm(config.hidden_size, config.rms_norm_eps, cond_dim)
        self.post_attention_layernorm = PiGemmaRMSNorm(config.hidden_size, config.rms_norm_eps,
                                                       cond_dim)

    def forward(self, hidden_states: Tensor, attention_mask: Tensor | None = None,
                position_ids: Tensor | None = None, past_key_values: KVCache | None = None,
                use_cache: bool = False, cache_position: Tensor | None = None,
                position_embeddings: tuple[Tensor, Tensor] | None = None,
                adarms_cond: Tensor | None = None, **kwargs: Any) -> Tensor:
        residual = hidden_states  # (B, T, D)
        h, gate = self.input_layernorm(hidden_states, cond=adarms_cond)
        h, _ = self.self_attn(h, position_embeddings=position_embeddings,
                              attention_mask=attention_mask, past_key_values=past_key_values)
        h = _gated_residual(residual, h, gate)
        residual = h
        h, gate = self.post_attention_layernorm(h, cond=adarms_cond)
        return _gated_residual(residual, self.mlp(h), gate)  # (B, T, D)


class PiGemmaModel(nn.Module):
    """A Gemma tower (``embed_tokens``, ``layers``, ``norm``, ``rotary_emb``, ``config``);
    ``forward(inputs_embeds=..., attention_mask=4-D additive, position_ids=..., past_key_values,
    use_cache, adarms_cond)`` loops over ``layers[: config.num_hidden_layers]`` calling each
    layer, and returns ``last_hidden_state`` and the cache.

    >>> out = PiGemmaModel(GemmaTextConfig(16, 32, 2, 1, 8, 2, vocab_size=10))(
    ...     input_ids=torch.tensor([[1, 2, 3]]), use_cache=True)
    >>> out.last_hidden_state.shape, len(out.past_key_values)
    (torch.Size([1, 3, 16]), 2)
    """

    def __init__(self, config: GemmaTextConfig, embed: bool = True) -> None:
        super().__init__()
        self.config = config
        self.embed_tokens = nn.Embedding(config.vocab_size, config.hidden_size) if embed else None
        self.layers = nn.ModuleList(
            PiGemmaDecoderLayer(config, i) for i in range(config.num_hidden_layers)
        )
        cond_dim = config.adarms_cond_dim if config.use_adarms else None
        self.norm = PiGemmaRMSNorm(config.hidden_size, config.rms_norm_eps, cond_dim)
        self.rotary_emb = GemmaRotaryEmbedding(config)
        self.gradient_checkpointing = False

    def get_input_embeddings(self) -> nn.Module:
        return self.embed_tokens

    def forward(self, input_ids: Tensor | None = None, attention_mask: Tensor | None = None,
                position_ids: Tensor | None = None, past_key_values: KVCache | None = None,
                inputs_embeds: Tensor | None = None, use_cache: bool | None = None,
                adarms_cond: Tensor | None = None, **kwargs: Any) -> SimpleNamespace:
        if (input_ids is None) == (inputs_embeds is None):
            raise InvalidValue("input_ids / inputs_embeds", "exactly one of them",
                               "both" if input_ids is not None else "neither")
        h = self.embed_tokens(input_ids) if inputs_embeds is None else inputs_embeds  # (B, T, D)
        if use_cache and past_key_values is None:
            past_key_values = KVCache()
        if position_ids is None:
            seen = past_key_values.get_seq_length() if past_key_values is not None else 0
            position_ids = torch.arange(seen, seen + h.shape[1], device=h.device)[None]
        # a 4-D additive mask is used as given (transformers' create_causal_mask does the same)
        position_embeddings = self.rotary_emb(h, position_ids)
        for layer in self.layers[: self.config.num_hidden_layers]:
            h = layer(h, attention_mask=attention_mask, position_ids=position_ids,
                      past_key_values=past_key_values, use_cache=use_cache,
                      position_embeddings=position_embeddings, adarms_cond=adarms_cond)
        h, _ = self.norm(h, adarms_cond)
        return SimpleNamespace(last_hidden_state=h,
                               past_key_values=past_key_values if use_cache else None)


class SiglipVisionStandIn(nn.Module):
    """**Stand-in** for PaliGemma's SigLIP tower: patch embedding + position embedding +
    ``vision_layers`` encoder layers + post LayerNorm; (B, 3, H, W) -> (B, N, width).

    >>> from policyprune.adapters.lerobot.presets import build_pi0
    >>> tower = build_pi0("small", vision_layers=1).model.paligemma_with_expert.paligemma.model
    >>> tower.vision_tower(torch.zeros(1, 3, 8, 8)).last_hidden_state.shape
    torch.Size([1, 4, 16])
    """

    def __init__(self, config: PI0Config) -> None:
        super().__init__()
        w, p = config.vision_width, config.vision_patch_size
        n = (config.image_resolution[0] // p) ** 2
        self.patch_embedding = nn.Conv2d(3, w, p, p)
        self.position_embedding = nn.Parameter(torch.randn(1, n, w) * 0.02)
        self.encoder = nn.ModuleList(
            nn.TransformerEncoderLayer(w, config.vision_heads, config.vision_mlp_dim, 0.0,
                                       activation="gelu", batch_first=True, norm_first=True)
            for _ in range(config.vision_layers)
        )
        self.post_layernorm = nn.LayerNorm(w)

    def forward(self, pixel_values: Tensor) -> SimpleNamespace:
        h = self.patch_embedding(pixel_values).flatten(2).transpose(1, 2)  # (B, N, W)
        h = h + self.position_embedding
        for layer in self.encoder:
            h = layer(h)
        return SimpleNamespace(last_hidden_state=self.post_layernorm(h))


class PaliGemmaModel(nn.Module):
    """``vision_tower``, ``multi_modal_projector`` and ``language_model`` (a :class:`PiGemmaModel`).

    >>> from policyprune.adapters.lerobot.presets import build_pi0
    >>> vlm = build_pi0("small").model.paligemma_with_expert.paligemma.model
    >>> vlm.get_image_features(torch.zeros(1, 3, 8, 8)).pooler_output.shape
    torch.Size([1, 4, 32])
    """

    def __init__(self, config: PI0Config, text: GemmaTextConfig) -> None:
        super().__init__()
        self.vision_tower = SiglipVisionStandIn(config)
        self.multi_modal_projector = nn.Linear(config.vision_width, text.hidden_size)
        self.language_model = PiGemmaModel(text)
        self._scale = text.hidden_size**-0.5

    def get_image_features(self, pixel_values: Tensor) -> SimpleNamespace:
        feats = self.vision_tower(pixel_values).last_hidden_state  # (B, N, Wv)
        return SimpleNamespace(pooler_output=self.multi_modal_projector(feats) * self._scale)


class PaliGemmaForConditionalGeneration(nn.Module):
    """``model`` (:class:`PaliGemmaModel`); ``language_model`` is ``model.language_model``.

    >>> from policyprune.adapters.lerobot.presets import build_pi0
    >>> pg = build_pi0("small").model.paligemma_with_expert.paligemma
    >>> pg.language_model is pg.model.language_model
    True
    """

    def __init__(self, config: PI0Config, text: GemmaTextConfig) -> None:
        super().__init__()
        self.model = PaliGemmaModel(config, text)

    @property
    def language_model(self) -> PiGemmaModel:
        return self.model.language_model


class PiGemmaForCausalLM(nn.Module):
    """The action expert: ``model`` (a :class:`PiGemmaModel` without ``embed_tokens``).

    >>> PiGemmaForCausalLM(GemmaTextConfig(16, 32, 2, 1, 8, 2)).model.embed_tokens is None
    True
    """

    def __init__(self, config: GemmaTextConfig) -> None:
        super().__init__()
        self.config = config
        self.model = PiGemmaModel(config, embed=False)


def compute_layer_complete(inputs_embeds: list[Tensor], attention_mask: Tensor,
                           position_ids: Tensor, adarms_cond: list[Tensor | None],
                           layers: Sequence[nn.Module], rotary_emb: nn.Module) -> list[Tensor]:
    """One joint layer of both towers (training): each tower's q/k/v, one attention over the
    concatenated tokens, each tower's o_proj / MLP. The layers' submodules are called, never the
    layers themselves (as LeRobot's function of the same name).

    >>> from policyprune.adapters.lerobot.presets import build_pi0
    >>> pwe = build_pi0("small").model.paligemma_with_expert
    >>> vlm, expert = pwe.paligemma.language_model, pwe.gemma_expert.model
    >>> out = compute_layer_complete([torch.randn(1, 3, 32), torch.randn(1, 2, 16)],
    ...     torch.zeros(1, 1, 5, 5), torch.arange(5)[None], [None, None],
    ...     [vlm.layers[0], expert.layers[0]], vlm.rotary_emb)
    >>> [o.shape[-1] for o in out]
    [32, 16]
    """
    qs, ks, vs, gates = [], [], [], []
    for i, (layer, h) in enumerate(zip(layers, inputs_embeds)):
        h, gate = layernorm_forward(layer.input_layernorm, h, adarms_cond[i])
        gates.append(gate)
        shape = (*h.shape[:-1], -1, layer.self_attn.head_dim)
        qs.append(layer.self_attn.q_proj(h).view(shape).transpose(1, 2))
        ks.append(layer.self_attn.k_proj(h).view(shape).transpose(1, 2))
        vs.append(layer.self_attn.v_proj(h).view(shape).transpose(1, 2))
    q, k, v = torch.cat(qs, 2), torch.cat(ks, 2), torch.cat(vs, 2)  # (B, H, P + S, Dh)
    cos, sin = rotary_emb(q[:, 0], position_ids)
    q, k = apply_rotary_pos_emb(q, k, cos, sin, unsqueeze_dim=1)
    first = layers[0].self_attn
    att, _ = eager_attention_forward(first, q, k, v, attention_mask, first.scaling)
    att = att.reshape(q.shape[0], -1, q.shape[1] * first.head_dim)  # (B, P + S, H * Dh)
    out, start = [], 0
    for i, (layer, h) in enumerate(zip(layers, inputs_embeds)):
        end = start + h.shape[1]
        y = _gated_residual(h, layer.self_attn.o_proj(att[:, start:end]), gates[i])
        z, gate = layernorm_forward(layer.post_attention_layernorm, y, adarms_cond[i])
        out.append(_gated_residual(y, layer.mlp(z), gate))
        start = end
    return out


class PaliGemmaWithExpertModel(nn.Module):
    """PaliGemma (``paligemma``) + the Gemma action expert (``gemma_expert``).

    ``forward(attention_mask, position_ids, past_key_values, inputs_embeds=[prefix, suffix],
    use_cache, adarms_cond)``: prefix only (``[x, None]``: the VLM, returns the cache), suffix
    only (``[None, x]``: the expert reading ``past_key_values``) or both (training: the towers
    in lock step, :func:`compute_layer_complete`, zipped with ``strict=True``).

    >>> from policyprune.adapters.lerobot.presets import build_pi0
    >>> pwe = build_pi0("small").model.paligemma_with_expert
    >>> _, cache = pwe.forward(inputs_embeds=[torch.randn(1, 3, 32), None], use_cache=True)
    >>> len(cache), cache.get_seq_length()
    (4, 3)
    """

    def __init__(self, config: PI0Config, use_adarms: Sequence[bool] = (False, False)) -> None:
        super().__init__()
        vlm, expert = (get_gemma_config(config.paligemma_variant),
                       get_gemma_config(config.action_expert_variant))
        if (vlm.num_heads, vlm.head_dim) != (expert.num_heads, expert.head_dim):
            raise InvalidValue("action_expert_variant",
                               f"num_heads={vlm.num_heads}, head_dim={vlm.head_dim} (the VLM's: "
                               "the towers share one attention)",
                               f"{expert.num_heads}, {expert.head_dim}")
        if vlm.depth != expert.depth:
            raise InvalidValue("action_expert_variant", f"depth {vlm.depth} (the VLM's)",
                               expert.depth)
        text = GemmaTextConfig.from_gemma(vlm, config.vocab_size, use_adarms[0])
        self.paligemma = PaliGemmaForConditionalGeneration(config, text)
        self.gemma_expert = PiGemmaForCausalLM(
            GemmaTextConfig.from_gemma(expert, config.vocab_size, use_adarms[1])
        )

    def embed_image(self, image: Tensor) -> Tensor:
        return self.paligemma.model.get_image_features(image).pooler_output  # (B, N, D)

    def embed_language_tokens(self, tokens: Tensor) -> Tensor:
        return self.paligemma.model.language_model.get_input_embeddings()(tokens)  # (B, L, D)

    def forward(self, attention_mask: Tensor | None = None, position_ids: Tensor | None = None,
                past_key_values: KVCache | None = None,
                inputs_embeds: list[Tensor | None] | None = None, use_cache: bool | None = None,
                adarms_cond: list[Tensor | None] | None = None
                ) -> tuple[list[Tensor | None], KVCache | None]:
        adarms_cond = adarms_cond or [None, None]
        vlm = self.paligemma.model.language_model
        expert = self.gemma_expert.model
        if inputs_embeds[1] is None:
            out = vlm.forward(inputs_embeds=inputs_embeds[0], attention_mask=attention_mask,
                              position_ids=position_ids, past_key_values=past_key_values,
                              use_cache=use_cache, adarms_cond=adarms_cond[0])
            return [out.last_hidden_state, None], out.past_key_values
        if inputs_embeds[0] is None:
            out = expert.forward(inputs_embeds=inputs_embeds[1], attention_mask=attention_mask,
                                 position_ids=position_ids, past_key_values=past_key_values,
                                 use_cache=use_cache, adarms_cond=adarms_cond[1])
            return [None, out.last_hidden_state], None
        embeds = list(inputs_embeds)
        for layers in zip(vlm.layers, expert.layers, strict=True):
            embeds = compute_layer_complete(embeds, attention_mask, position_ids, adarms_cond,
                                            layers=list(layers), rotary_emb=vlm.rotary_emb)
        outs = [layernorm_forward(n, h, c)[0]
                for n, h, c in zip((vlm.norm, expert.norm), embeds, adarms_cond)]
        return outs, None


class PI0Pytorch(nn.Module):
    """The pi0 network: ``paligemma_with_expert`` + the action / state / time projections.

    ``sample_actions`` computes the prefix cache once and integrates 10 Euler steps from
    ``t = 1`` (noise) to 0 of ``denoise_step(state, prefix_pad_masks, past_key_values, x_t,
    timestep)``; ``forward(...)`` is the training loss (per element) through the joint layers.

    >>> from policyprune.adapters.lerobot.presets import build_pi0
    >>> m = build_pi0("small").model
    >>> pad, cache = m.prefix_cache([torch.zeros(1, 3, 8, 8)], [torch.ones(1, dtype=torch.bool)],
    ...     torch.tensor([[1, 2]]), torch.ones(1, 2, dtype=torch.bool))
    >>> m.denoise_step(torch.zeros(1, 4), pad, cache, torch.randn(1, 4, 4), torch.tensor([0.5])).shape
    torch.Size([1, 4, 4])
    """

    use_adarms: tuple[bool, bool] = (False, False)

    def __init__(self, config: PI0Config) -> None:
        super().__init__()
        if not isinstance(config, PI0Config):
            raise InvalidType("config", "a PI0Config", type(config).__name__)
        self.config = config
        self.paligemma_with_expert = PaliGemmaWithExpertModel(config, self.use_adarms)
        w = get_gemma_config(config.action_expert_variant).width
        self.action_in_proj = nn.Linear(config.max_action_dim, w)
        self.action_out_proj = nn.Linear(w, config.max_action_dim)
        self._time_layers(config, w)

    def _time_layers(self, config: PI0Config, w: int) -> None:
        self.state_proj = nn.Linear(config.max_state_dim, w)
        self.action_time_mlp_in = nn.Linear(2 * w, w)
        self.action_time_mlp_out = nn.Linear(w, w)

    def sample_noise(self, shape: Sequence[int], device: torch.device) -> Tensor:
        return torch.normal(0.0, 1.0, size=tuple(shape), dtype=torch.float32, device=device)

    def sample_time(self, bsize: int, device: torch.device) -> Tensor:
        c = self.config
        t = sample_beta(c.time_sampling_beta_alpha, c.time_sampling_beta_beta, bsize, device)
        return (t * c.time_sampling_scale + c.time_sampling_offset).to(torch.float32)

    def embed_prefix(self, images: Sequence[Tensor], img_masks: Sequence[Tensor],
                     lang_tokens: Tensor, lang_masks: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        embs, pads, atts = [], [], []
        for img, mask in zip(images, img_masks, strict=True):
            emb = self.paligemma_with_expert.embed_image(img)  # (B, N, D)
            embs.append(emb)
            pads.append(mask[:, None].expand(emb.shape[0], emb.shape[1]))
            atts += [0] * emb.shape[1]
        lang = self.paligemma_with_expert.embed_language_tokens(lang_tokens)  # (B, L, D)
        embs.append(lang)
        pads.append(lang_masks)
        atts += [0] * lang.shape[1]
        pad_masks = torch.cat(pads, dim=1)  # (B, P) bool
        att_masks = torch.tensor(atts, dtype=torch.bool, device=pad_masks.device)
        return torch.cat(embs, dim=1), pad_masks, att_masks[None].expand(pad_masks.shape[0], -1)

    def _time_emb(self, timestep: Tensor) -> Tensor:
        emb = create_sinusoidal_pos_embedding(timestep, self.action_in_proj.out_features,
                                              self.config.min_period, self.config.max_period,
                                              device=timestep.device)
        return emb.type(dtype=timestep.dtype)  # (B, W)

    def embed_suffix(self, state: Tensor, noisy_actions: Tensor, timestep: Tensor
                     ) -> tuple[Tensor, Tensor, Tensor, None]:
        state_emb = self.state_proj(state.to(torch.float32))  # (B, W)
        b, device = state_emb.shape[0], state_emb.device
        action_emb = self.action_in_proj(noisy_actions)  # (B, T, W)
        time_emb = self._time_emb(timestep)[:, None].expand_as(action_emb)
        x = self.action_time_mlp_in(torch.cat([action_emb, time_emb], dim=2))
        x = self.action_time_mlp_out(F.silu(x))  # (B, T, W)
        embs = torch.cat([state_emb[:, None], x], dim=1)  # (B, 1 + T, W)
        pad_masks = torch.ones(b, embs.shape[1], dtype=torch.bool, device=device)
        atts = [1] + [1] + [0] * (self.config.chunk_size - 1)  # state, then the action block
        att_masks = torch.tensor(atts, dtype=embs.dtype, device=device)[None].expand(b, -1)
        return embs, pad_masks, att_masks, None

    def _suffix(self, state: Tensor | None, x_t: Tensor, timestep: Tensor
                ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        return self.embed_suffix(state, x_t, timestep)

    def forward(self, images: Sequence[Tensor], img_masks: Sequence[Tensor], lang_tokens: Tensor,
                lang_masks: Tensor, state: Tensor | None, actions: Tensor, noise: Tensor,
                time: Tensor) -> Tensor:
        te = time[:, None, None]
        x_t = te * noise + (1 - te) * actions  # (B, T, A): noise at t = 1
        u_t = noise - actions
        prefix, prefix_pad, prefix_att = self.embed_prefix(images, img_masks, lang_tokens,
                                                           lang_masks)
        suffix, suffix_pad, suffix_att, adarms = self._suffix(state, x_t, time)
        pad = torch.cat([prefix_pad, suffix_pad], dim=1)
        att = torch.cat([prefix_att, suffix_att], dim=1)
        mask = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
        (_, suffix_out), _ = self.paligemma_with_expert.forward(
            attention_mask=mask, position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None, inputs_embeds=[prefix, suffix], use_cache=False,
            adarms_cond=[None, adarms],
        )
        v_t = self.action_out_proj(suffix_out[:, -self.config.chunk_size :].to(torch.float32))
        return F.mse_loss(u_t, v_t, reduction="none")  # (B, T, A)

    def prefix_cache(self, images: Sequence[Tensor], img_masks: Sequence[Tensor],
                     lang_tokens: Tensor, lang_masks: Tensor) -> tuple[Tensor, KVCache]:
        """``(prefix_pad_masks, past_key_values)``: the VLM run once on the prefix (the first
        half of upstream's ``sample_actions``)."""
        prefix, pad, att = self.embed_prefix(images, img_masks, lang_tokens, lang_masks)
        mask = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
        _, past = self.paligemma_with_expert.forward(
            attention_mask=mask, position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None, inputs_embeds=[prefix, None], use_cache=True,
        )
        return pad, past

    @torch.no_grad()
    def sample_actions(self, images: Sequence[Tensor], img_masks: Sequence[Tensor],
                       lang_tokens: Tensor, lang_masks: Tensor, state: Tensor | None = None,
                       noise: Tensor | None = None, num_steps: int | None = None) -> Tensor:
        num_steps = num_steps or self.config.num_inference_steps
        b = lang_tokens.shape[0]
        if noise is None:
            noise = self.sample_noise((b, self.config.chunk_size, self.config.max_action_dim),
                                      lang_tokens.device)
        pad, past = self.prefix_cache(images, img_masks, lang_tokens, lang_masks)
        dt, x_t = -1.0 / num_steps, noise
        for step in range(num_steps):  # openpi's Euler loop: t = 1, 1 - 1/K, ..., 1/K
            t = torch.full((b,), 1.0 + step * dt, dtype=torch.float32, device=noise.device)
            x_t = x_t + dt * self._denoise(state, pad, past, x_t, t)
        return x_t

    def _denoise(self, state: Tensor | None, pad: Tensor, past: KVCache, x_t: Tensor,
                 t: Tensor) -> Tensor:
        return self.denoise_step(state, pad, past, x_t, t)

    def _suffix_call(self, prefix_pad_masks: Tensor, past_key_values: Any, suffix: Tensor,
                     suffix_pad: Tensor, suffix_att: Tensor, adarms: Tensor | None) -> Tensor:
        b, s, p = prefix_pad_masks.shape[0], suffix_pad.shape[1], prefix_pad_masks.shape[1]
        full = torch.cat([prefix_pad_masks[:, None, :].expand(b, s, p),
                          make_att_2d_masks(suffix_pad, suffix_att)], dim=2)  # (B, S, P + S)
        position_ids = prefix_pad_masks.sum(-1)[:, None] + torch.cumsum(suffix_pad, dim=1) - 1
        outs, _ = self.paligemma_with_expert.forward(
            attention_mask=prepare_attention_masks_4d(full), position_ids=position_ids,
            past_key_values=clone_past_key_values(past_key_values),
            inputs_embeds=[None, suffix], use_cache=False, adarms_cond=[None, adarms],
        )
        out = outs[1][:, -self.config.chunk_size :].to(torch.float32)
        return self.action_out_proj(out)  # (B, T, A) velocity

    def denoise_step(self, state: Tensor, prefix_pad_masks: Tensor, past_key_values: Any,
                     x_t: Tensor, timestep: Tensor) -> Tensor:
        """One velocity evaluation of the expert on the suffix, reading the prefix cache."""
        suffix, pad, att, adarms = self.embed_suffix(state, x_t, timestep)
        return self._suffix_call(prefix_pad_masks, past_key_values, suffix, pad, att, adarms)


class PI05Pytorch(PI0Pytorch):
    """The pi0.5 network: no state token (the state is in the prompt), the time drives the
    expert's adaptive RMSNorms (``time_mlp_in`` / ``time_mlp_out`` -> ``adarms_cond``);
    ``denoise_step(prefix_pad_masks, past_key_values, x_t, timestep)``.

    >>> from policyprune.adapters.lerobot.presets import build_pi05
    >>> m = build_pi05("small").model
    >>> pad, cache = m.prefix_cache([torch.zeros(1, 3, 8, 8)], [torch.ones(1, dtype=torch.bool)],
    ...     torch.tensor([[1, 2]]), torch.ones(1, 2, dtype=torch.bool))
    >>> m.denoise_step(pad, cache, torch.randn(1, 4, 4), torch.tensor([0.5])).shape
    torch.Size([1, 4, 4])
    """

    use_adarms = (False, True)

    def _time_layers(self, config: PI0Config, w: int) -> None:
        self.time_mlp_in = nn.Linear(w, w)
        self.time_mlp_out = nn.Linear(w, w)

    def embed_suffix(self, noisy_actions: Tensor, timestep: Tensor  # type: ignore[override]
                     ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        t = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(self._time_emb(timestep)))))
        action_emb = self.action_in_proj(noisy_actions)  # (B, T, W)
        b, n = action_emb.shape[:2]
        pad = torch.ones(b, n, dtype=torch.bool, device=action_emb.device)
        atts = [1] + [0] * (self.config.chunk_size - 1)
        att = torch.tensor(atts, dtype=action_emb.dtype, device=action_emb.device)
        return action_emb, pad, att[None].expand(b, -1), t

    def _suffix(self, state: Tensor | None, x_t: Tensor, timestep: Tensor
                ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        return self.embed_suffix(x_t, timestep)

    def _denoise(self, state: Tensor | None, pad: Tensor, past: KVCache, x_t: Tensor,
                 t: Tensor) -> Tensor:
        return self.denoise_step(pad, past, x_t, t)

    def denoise_step(self, prefix_pad_masks: Tensor, past_key_values: Any,  # type: ignore[override]
                     x_t: Tensor, timestep: Tensor) -> Tensor:
        suffix, pad, att, adarms = self.embed_suffix(x_t, timestep)
        return self._suffix_call(prefix_pad_masks, past_key_values, suffix, pad, att, adarms)


class PI0Policy(nn.Module):
    """LeRobot's ``PI0Policy`` (stand-in): ``model`` (:class:`PI0Pytorch`),
    ``forward(batch, reduction) -> (loss, info)``, ``predict_action_chunk``, ``select_action``.

    Batches use LeRobot's keys: one ``observation.images.<camera>`` (B, 3, H, W) in [0, 1] per
    configured camera, ``observation.state`` (B, S), ``observation.language.tokens`` /
    ``.attention_mask`` (B, L), ``action`` (B, chunk_size, A). Resizing is not modelled:
    images come at ``image_resolution``.

    >>> from policyprune.adapters.lerobot.presets import build_pi0
    >>> p = build_pi0("small")
    >>> p.select_action(pi0_batch(p, 2, actions=False)).shape, len(p._action_queue)
    (torch.Size([2, 2]), 3)
    """

    name = "pi0"
    model_class: type[PI0Pytorch] = PI0Pytorch

    def __init__(self, config: PI0Config) -> None:
        super().__init__()
        self.config = config
        self.model = self.model_class(config)
        self.reset()

    def reset(self) -> None:
        """Clear the action queue (``env.reset()``)."""
        self._action_queue: deque = deque(maxlen=self.config.n_action_steps)

    def _preprocess_images(self, batch: dict[str, Tensor]) -> tuple[list[Tensor], list[Tensor]]:
        keys = list(self.config.image_features)
        present = [k for k in keys if k in batch]
        if not present:
            raise InvalidValue("batch", f"at least one of the image keys {keys}",
                               f"keys {sorted(batch)}")
        images, masks = [], []
        for k in present:
            img = batch[k].to(torch.float32)  # (B, 3, H, W) in [0, 1]
            if tuple(img.shape[-2:]) != tuple(self.config.image_resolution):
                raise InvalidValue(f"batch[{k!r}]", f"images of {self.config.image_resolution} "
                                   "(the stand-in does not resize)", tuple(img.shape))
            images.append(img * 2.0 - 1.0)  # SigLIP's [-1, 1]
            masks.append(torch.ones(img.shape[0], dtype=torch.bool, device=img.device))
        for _ in range(len(keys) - len(present)):  # missing cameras: -1 images, masked out
            images.append(torch.full_like(images[0], -1.0))
            masks.append(torch.zeros_like(masks[0]))
        return images, masks

    def prepare_state(self, batch: dict[str, Tensor]) -> Tensor:
        return pad_vector(batch[OBS_STATE], self.config.max_state_dim)

    def prepare_action(self, batch: dict[str, Tensor]) -> Tensor:
        return pad_vector(batch[ACTION], self.config.max_action_dim)

    def _model_inputs(self, batch: dict[str, Tensor]) -> tuple[Any, ...]:
        images, masks = self._preprocess_images(batch)
        return (images, masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK],
                self.prepare_state(batch))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor]) -> Tensor:
        """Actions (B, chunk_size, A): 10 Euler steps, the prefix cache computed once."""
        self.eval()
        actions = self.model.sample_actions(*self._model_inputs(batch))
        return actions[:, :, : self.config.action_feature.shape[0]]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor]) -> Tensor:
        """The next action (B, A), sampling a new chunk when the queue is empty."""
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean"
                ) -> tuple[Tensor, dict[str, Any]]:
        check_choice("reduction", reduction, ("mean", "none"))
        images, masks, tokens, lang_masks, state = self._model_inputs(batch)
        actions = self.prepare_action(batch)
        noise = self.model.sample_noise(actions.shape, actions.device)
        time = self.model.sample_time(actions.shape[0], actions.device)
        losses = self.model.forward(images, masks, tokens, lang_masks, state, actions, noise, time)
        return reduce_losses(losses, self.config.action_feature.shape[0], reduction)


def reduce_losses(losses: Tensor, action_dim: int, reduction: str) -> tuple[Tensor, dict[str, Any]]:
    """LeRobot's pi0 loss reduction: the real action dims of (B, T, A) losses, mean or per sample.

    >>> loss, info = reduce_losses(torch.ones(2, 3, 4), 2, "none")
    >>> loss.tolist(), info["loss"]
    ([1.0, 1.0], 1.0)
    """
    losses = losses[:, :, :action_dim]
    info: dict[str, Any] = {"loss_per_dim": losses.mean(dim=(0, 1)).detach().cpu().tolist()}
    loss = losses.mean(dim=(1, 2)) if reduction == "none" else losses.mean()
    info["loss"] = loss.mean().item()
    return loss, info


class PI05Policy(PI0Policy):
    """LeRobot's ``PI05Policy`` (stand-in): as :class:`PI0Policy` without the state input (pi0.5
    puts the discretised state into the language prompt).

    >>> from policyprune.adapters.lerobot.presets import build_pi05
    >>> p = build_pi05("small")
    >>> p(pi0_batch(p, 2))[0].ndim
    0
    """

    name = "pi05"
    model_class = PI05Pytorch

    def _model_inputs(self, batch: dict[str, Tensor]) -> tuple[Any, ...]:
        images, masks = self._preprocess_images(batch)
        return (images, masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK],
                None)


# ---------------------------------------------------------------------------------------------
# example batches
# ---------------------------------------------------------------------------------------------
def pi0_batch(policy: PI0Policy, batch: int = 2, generator: torch.Generator | None = None,
              actions: bool = True) -> dict[str, Tensor]:
    """A random LeRobot batch for a :class:`PI0Policy` / :class:`PI05Policy` (images in [0, 1],
    full language masks).

    >>> from policyprune.adapters.lerobot.presets import build_pi0
    >>> sorted(pi0_batch(build_pi0("small"), 1))[:2]
    ['action', 'observation.images.cam0']
    """
    c = policy.config
    out: dict[str, Tensor] = {}
    for k, f in c.image_features.items():
        out[k] = torch.rand(batch, *f.shape, generator=generator)
    out[OBS_STATE] = torch.randn(batch, c.robot_state_feature.shape[0], generator=generator)
    vocab = policy.model.paligemma_with_expert.paligemma.model.language_model.config.vocab_size
    out[OBS_LANGUAGE_TOKENS] = torch.randint(0, vocab, (batch, c.tokenizer_max_length),
                                             generator=generator)
    out[OBS_LANGUAGE_ATTENTION_MASK] = torch.ones(batch, c.tokenizer_max_length, dtype=torch.bool)
    if actions:
        out[ACTION] = torch.randn(batch, c.chunk_size, c.action_feature.shape[0],
                                  generator=generator)
    return out


def multi_task_dit_batch(policy: MultiTaskDiTPolicy, batch: int = 2,
                         generator: torch.Generator | None = None, actions: bool = True
                         ) -> dict[str, Tensor]:
    """A random LeRobot batch for a :class:`MultiTaskDiTPolicy` (``n_obs_steps`` stacked).

    >>> from policyprune.adapters.lerobot.presets import build_multi_task_dit
    >>> multi_task_dit_batch(build_multi_task_dit("small"), 3)["observation.state"].shape
    torch.Size([3, 2, 2])
    """
    c = policy.config
    s = c.n_obs_steps
    out: dict[str, Tensor] = {}
    for k, f in c.image_features.items():
        out[k] = torch.rand(batch, s, *f.shape, generator=generator)
    out[OBS_STATE] = torch.randn(batch, s, c.robot_state_feature.shape[0], generator=generator)
    out[OBS_LANGUAGE_TOKENS] = torch.randint(0, c.text_vocab_size, (batch, c.tokenizer_max_length),
                                             generator=generator)
    out[OBS_LANGUAGE_ATTENTION_MASK] = torch.ones(batch, c.tokenizer_max_length, dtype=torch.long)
    if actions:
        out[ACTION] = torch.randn(batch, c.horizon, c.action_feature.shape[0],
                                  generator=generator)
    return out
