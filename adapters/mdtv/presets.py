"""Built-in MDT-V model for ``policyprune analyze`` -- the paper config with **random weights**.

* ``mdt-v``: MDT-V on CALVIN as in LightDP Table 1(b): the ``MDTVTransformer`` denoiser with the
  ``calvin_paper`` fixture's kwargs (4 encoder + 4 decoder layers, width 384; 22.52 M params as
  Table 1's DT) inside its EDM ``GCDenoiser`` (sigma_data 0.5); EDM teacher, exponential sigma
  grid [0.001, 80], 10 steps. The encoder half of the denoiser sees neither sigma nor the action,
  so the adapter hoists it out of the loop (``prepare_condition``): it runs once per chunk.

The real model loads its observation and goal encoders from model hubs (Voltron, CLIP). Here they
are **stand-ins**, architecture-equivalent in shape and kind of computation, never the real
networks, and labelled as such in the spec's notes and the component names:

* image encoder stand-in (:class:`VoltronLikeEncoder`): a ViT-S/16 (width 384, 12 layers,
  6 heads, 224x224, as Voltron's V-Cond backbone) run on both cameras (static + gripper), and a
  perceiver-style attention pooling (3 learned queries over both cameras' patch tokens) to the
  denoiser's (B, 3, 384) state latents. 23.4 M params -- Table 1 lists 111.05 M for MDT-V's IE
  (Voltron with its language-conditioning parts); the stand-in keeps the vision path only.
* goal encoder stand-in (:class:`CLIPTextLikeEncoder`): CLIP ViT-B/32's text tower (vocabulary
  49408, 77 tokens, width 512, 12 causal layers, 8 heads, EOT pooling, 512-d projection): 63.4 M
  params -> (B, 1, 512). Table 1's GLE 151.28 M counts the whole CLIP model (both towers); only
  the text tower runs for a language goal.

The weights are random: the preset measures cost (params, FLOPs, latency), not behaviour.

Example:
    >>> spec = PRESETS["mdt-v"]()
    >>> spec.nfe, spec.sampler_kind, [c.name for c in spec.components()][-2:]
    (10, 'EDMSampler', ['condition encoder (prepare_condition)', 'denoiser'])
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .adapter import MDTVAdapter
from .model import GCDenoiser, MDTVTransformer

RANDOM_WEIGHTS = "random weights: architecture and cost only, not a trained policy"
STAND_INS = (
    "stand-in encoders (not the hub models): ViT-S/16 + perceiver pooling for Voltron "
    "(23.4 M vs Table 1's 111.05 M), CLIP ViT-B/32 text tower for the CLIP goal encoder "
    "(63.4 M; Table 1's 151.28 M counts both CLIP towers)"
)

#: ``case.json`` kwargs of the upstream fixture (intuitive-robots/mdt_policy, CALVIN config).
CALVIN: dict[str, Any] = {
    "action_dim": 7,
    "obs_dim": 384,
    "goal_dim": 512,
    "proprio_dim": 8,
    "goal_conditioned": True,
    "embed_dim": 384,
    "n_dec_layers": 4,
    "n_enc_layers": 4,
    "n_obs_token": 3,
    "goal_seq_len": 1,
    "obs_seq_len": 1,
    "action_seq_len": 10,
    "embed_pdrob": 0,
    "goal_drop": 0,
    "attn_pdrop": 0.3,
    "resid_pdrop": 0.1,
    "mlp_pdrop": 0.05,
    "n_heads": 8,
    "device": "cpu",
    "linear_output": True,
    "use_rot_embed": False,
    "use_abs_pos_emb": True,
    "bias": False,
    "use_ada_conditioning": True,
    "use_noise_encoder": False,
    "use_modality_encoder": True,
    "use_mlp_goal": True,
}
#: ``case.json`` kwargs of the ``small`` fixture (tests, export).
SMALL: dict[str, Any] = {
    **CALVIN,
    "embed_dim": 64,
    "n_dec_layers": 2,
    "n_enc_layers": 2,
    "n_heads": 4,
}
SIGMA_DATA = 0.5
IMAGE_SIZE = 224  # Voltron's input resolution (both CALVIN cameras resized to it)
N_CAMERAS = 2  # static, gripper
CONTEXT_LEN = 77  # CLIP's text context
VOCAB = 49408  # CLIP's BPE vocabulary


class TransformerLayer(nn.Module):
    """Pre-LN transformer layer (ViT / CLIP style): ``x + attn(ln(x))``, ``x + mlp(ln(x))``.

    >>> TransformerLayer(32, 4)(torch.zeros(2, 5, 32)).shape
    torch.Size([2, 5, 32])
    """

    def __init__(self, width: int, heads: int, causal: bool = False) -> None:
        super().__init__()
        self.causal = causal
        self.ln_1 = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.ln_2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width)
        )

    def forward(self, x: Tensor) -> Tensor:
        h = self.ln_1(x)  # (B, N, D)
        mask = None
        if self.causal:
            n = x.shape[1]
            mask = torch.full((n, n), float("-inf"), device=x.device, dtype=x.dtype).triu(1)
        x = x + self.attn(h, h, h, attn_mask=mask, need_weights=False)[0]  # (B, N, D)
        return x + self.mlp(self.ln_2(x))  # (B, N, D)


class ViTS16(nn.Module):
    """ViT-S/16 trunk: 16x16 patches, class token, 12 pre-LN layers of width 384 -> tokens.

    >>> ViTS16(depth=1)(torch.zeros(1, 3, 224, 224)).shape
    torch.Size([1, 197, 384])
    """

    def __init__(
        self,
        image_size: int = IMAGE_SIZE,
        patch: int = 16,
        width: int = 384,
        depth: int = 12,
        heads: int = 6,
    ) -> None:
        super().__init__()
        self.patch_embed = nn.Conv2d(3, width, patch, patch)
        n = (image_size // patch) ** 2
        self.cls_token = nn.Parameter(torch.zeros(1, 1, width))
        self.pos_embed = nn.Parameter(torch.randn(1, n + 1, width) * 0.02)
        self.blocks = nn.Sequential(*[TransformerLayer(width, heads) for _ in range(depth)])
        self.norm = nn.LayerNorm(width)

    def forward(self, images: Tensor) -> Tensor:
        x = self.patch_embed(images).flatten(2).transpose(1, 2)  # (N, P, D)
        cls = self.cls_token.expand(x.shape[0], -1, -1)  # (N, 1, D)
        x = torch.cat([cls, x], dim=1) + self.pos_embed  # (N, P+1, D)
        return self.norm(self.blocks(x))  # (N, P+1, D)


class PerceiverPool(nn.Module):
    """``n_tokens`` learned latent queries cross-attend to the tokens, then an MLP (perceiver /
    MAP pooling): (B, N, D) -> (B, n_tokens, D).

    >>> PerceiverPool(3, 32, 4)(torch.zeros(2, 7, 32)).shape
    torch.Size([2, 3, 32])
    """

    def __init__(self, n_tokens: int, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.latents = nn.Parameter(torch.randn(1, n_tokens, width) * 0.02)
        self.ln_kv = nn.LayerNorm(width)
        self.query = nn.Linear(width, width)
        self.key = nn.Linear(width, width)
        self.value = nn.Linear(width, width)
        self.proj = nn.Linear(width, width)
        self.norm = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, 4 * width), nn.GELU(), nn.Linear(4 * width, width)
        )

    def forward(self, tokens: Tensor) -> Tensor:
        b, n, d = tokens.shape
        h, hd = self.heads, d // self.heads
        kv = self.ln_kv(tokens)  # (B, N, D)
        # The latents go through F.linear, not the module: a module call on a view of a
        # parameter trips torch's module tracker (FLOP counting) under no_grad.
        q = F.linear(self.latents, self.query.weight, self.query.bias).expand(b, -1, -1)
        q = q.reshape(b, -1, h, hd).transpose(1, 2)  # (B, h, Q, hd)
        z = self.latents.expand(b, -1, -1)  # (B, Q, D)
        k = self.key(kv).reshape(b, n, h, hd).transpose(1, 2)  # (B, h, N, hd)
        v = self.value(kv).reshape(b, n, h, hd).transpose(1, 2)  # (B, h, N, hd)
        att = torch.softmax(q @ k.transpose(-2, -1) * hd**-0.5, dim=-1)  # (B, h, Q, N)
        z = z + self.proj((att @ v).transpose(1, 2).reshape(b, -1, d))  # (B, Q, D)
        return z + self.mlp(self.norm(z))  # (B, Q, D)


class VoltronLikeEncoder(nn.Module):
    """**Stand-in** for MDT-V's Voltron image encoder: a ViT-S/16 per camera (shared weights),
    then ``n_tokens`` learned queries attend over both cameras' tokens (perceiver pooling).

    Input ``images`` (B, 2, 3, 224, 224) (static, gripper); output the denoiser's
    ``state_images`` (B, 3, 384).

    >>> VoltronLikeEncoder(depth=1)(torch.zeros(1, 2, 3, 224, 224)).shape
    torch.Size([1, 3, 384])
    """

    def __init__(
        self, n_tokens: int = 3, width: int = 384, depth: int = 12, heads: int = 6
    ) -> None:
        super().__init__()
        self.vit = ViTS16(width=width, depth=depth, heads=heads)
        self.pool = PerceiverPool(n_tokens, width, heads)

    def forward(self, images: Tensor) -> Tensor:
        b, cams = images.shape[:2]
        tokens = self.vit(images.flatten(0, 1))  # (B*C, P+1, D): every camera through the ViT
        tokens = tokens.reshape(b, cams * tokens.shape[1], -1)  # (B, C*(P+1), D)
        return self.pool(tokens)  # (B, 3, D)


class CLIPTextLikeEncoder(nn.Module):
    """**Stand-in** for CLIP's text encoder (ViT-B/32 text tower): token + position embedding,
    12 causal pre-LN layers of width 512, final LN, the EOT token (the largest id, as CLIP)
    projected to 512. Input ``tokens`` (B, 77) int64; output the goal (B, 1, 512).

    >>> enc = CLIPTextLikeEncoder(depth=1)
    >>> enc(torch.zeros(2, 77, dtype=torch.long)).shape
    torch.Size([2, 1, 512])
    """

    def __init__(
        self,
        vocab: int = VOCAB,
        context: int = CONTEXT_LEN,
        width: int = 512,
        depth: int = 12,
        heads: int = 8,
        out_dim: int = 512,
    ) -> None:
        super().__init__()
        self.token_embedding = nn.Embedding(vocab, width)
        self.positional_embedding = nn.Parameter(torch.randn(context, width) * 0.01)
        self.transformer = nn.Sequential(
            *[TransformerLayer(width, heads, causal=True) for _ in range(depth)]
        )
        self.ln_final = nn.LayerNorm(width)
        self.text_projection = nn.Parameter(torch.randn(width, out_dim) * width**-0.5)

    def forward(self, tokens: Tensor) -> Tensor:
        x = self.token_embedding(tokens) + self.positional_embedding  # (B, L, W)
        x = self.ln_final(self.transformer(x))  # (B, L, W)
        eot = tokens.argmax(dim=-1)  # (B,): CLIP pools the end-of-text token
        pooled = x[torch.arange(x.shape[0], device=x.device), eot]  # (B, W)
        return (pooled @ self.text_projection).unsqueeze(1)  # (B, 1, 512)


def example_tokens(batch: int = 1) -> Tensor:
    """CLIP-like token ids (B, 77): SOT, a few words, EOT (the largest id), zero padding.

    >>> example_tokens(2).shape
    torch.Size([2, 77])
    """
    ids = torch.zeros(batch, CONTEXT_LEN, dtype=torch.long)
    ids[:, 0] = VOCAB - 2  # start of text
    ids[:, 1:9] = torch.arange(400, 408)
    ids[:, 9] = VOCAB - 1  # end of text
    return ids


def build_denoiser(kwargs: dict[str, Any] | None = None, seed: int = 0) -> GCDenoiser:
    """``GCDenoiser(MDTVTransformer(**kwargs))`` (default: the CALVIN paper config), eval mode.

    >>> sum(p.numel() for p in build_denoiser(SMALL).parameters()) > 0
    True
    """
    torch.manual_seed(seed)
    return GCDenoiser(MDTVTransformer(**(kwargs or CALVIN)), sigma_data=SIGMA_DATA).eval()


def mdt_v(batch: int = 1, seed: int = 0) -> Any:
    """MDT-V, CALVIN: image and goal encoder stand-ins + the 22.5 M denoiser, EDM 10 steps.

    >>> [c.name for c in mdt_v().encoders]
    ['image encoder (Voltron stand-in)', 'goal encoder (CLIP text stand-in)']
    """
    from policyprune.bench.spec import Component, PolicySpec

    policy = build_denoiser(CALVIN, seed)
    torch.manual_seed(seed + 1)
    image_enc = VoltronLikeEncoder(n_tokens=CALVIN["n_obs_token"]).eval()
    goal_enc = CLIPTextLikeEncoder(out_dim=CALVIN["goal_dim"]).eval()
    images = {"images": torch.rand(batch, N_CAMERAS, 3, IMAGE_SIZE, IMAGE_SIZE)}
    encoders = [
        Component.from_module(
            "image encoder (Voltron stand-in)", image_enc, images, output_names=("state_images",)
        ),
        Component.from_module(
            "goal encoder (CLIP text stand-in)",
            goal_enc,
            {"tokens": example_tokens(batch)},
            output_names=("goal",),
        ),
    ]
    spec = PolicySpec.from_policy(
        policy,
        MDTVAdapter(),
        name="mdt-v",
        batch=batch,
        encoders=encoders,
        notes=[
            RANDOM_WEIGHTS,
            STAND_INS,
            "CALVIN: 2 cameras at 224x224 -> 3 state tokens of 384; language goal via CLIP text",
            "EDM exponential sigma grid [0.001, 80], sigma_data 0.5; the denoiser's encoder runs "
            "once per chunk (prepare_condition), its decoder NFE times",
        ],
    )
    return spec


PRESETS: dict[str, Callable[..., Any]] = {"mdt-v": mdt_v}

__all__ = [
    "CALVIN",
    "PRESETS",
    "SMALL",
    "CLIPTextLikeEncoder",
    "VoltronLikeEncoder",
    "ViTS16",
    "build_denoiser",
    "example_tokens",
    "mdt_v",
]
