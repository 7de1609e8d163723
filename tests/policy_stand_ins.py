"""Policies written the way other people write them, for the generic-path and finalize tests.

None uses policyprune's names: blocks with inline attention (fused qkv + SDPA), nn.Transformer*
stacks, a head that reads a block's submodule after the loop (diffusers' DiT), a stack whose
widths change, blocks whose role alternates with their index (GR00T's action head), and
wrappers that cache graph tensors as attributes during a training forward (MDT-V, MoDE).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from policyprune import DenoiserInputs


def example(batch: int = 2, horizon: int = 6, action: int = 3, obs: int = 5, seed: int = 0):
    """DenoiserInputs for the ``(sample, t, obs)`` stand-ins."""
    g = torch.Generator().manual_seed(seed)
    return DenoiserInputs(
        torch.randn(batch, horizon, action, generator=g),
        torch.randint(0, 100, (batch,), generator=g),
        {"obs": torch.randn(batch, obs, generator=g)},
    )


class TrunkLayer(nn.Module):
    """A DiT block computing attention inline: fused qkv, F.scaled_dot_product_attention."""

    def __init__(self, dim: int, heads: int = 2) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.fc1, self.fc2 = nn.Linear(dim, 2 * dim), nn.Linear(2 * dim, dim)
        self.mod = nn.Linear(dim, 2 * dim)  # AdaLN-style modulation from the condition

    def forward(self, x, c):
        scale, shift = self.mod(c)[:, None].chunk(2, dim=-1)
        h = self.norm1(x) * (1 + scale) + shift
        q, k, v = self.qkv(h).unflatten(-1, (3, self.heads, -1)).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(q, k, v)
        x = x + self.proj(att.transpose(1, 2).flatten(2))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x))))


class InlineDiT(nn.Module):
    """A self-written DiT: a ``trunk`` list of :class:`TrunkLayer`."""

    def __init__(self, depth: int = 4, dim: int = 16, action: int = 3, obs: int = 5) -> None:
        super().__init__()
        self.inp = nn.Linear(action, dim)
        self.cond = nn.Linear(obs + 1, dim)
        self.trunk = nn.ModuleList(TrunkLayer(dim) for _ in range(depth))
        self.out = nn.Linear(dim, action)

    def forward(self, sample, t, obs):
        c = self.cond(torch.cat([obs, t.float()[:, None] / 100], dim=-1))
        x = self.inp(sample)
        for layer in self.trunk:
            x = layer(x, c)
        return self.out(x)


class SequentialEncoderPolicy(nn.Module):
    """``nn.Sequential`` of ``nn.TransformerEncoderLayer`` between an embedding and a head."""

    def __init__(self, depth: int = 4, dim: int = 16, action: int = 3, obs: int = 5) -> None:
        super().__init__()
        self.embed = nn.Linear(action + obs + 1, dim)
        self.stack = nn.Sequential(
            *(
                nn.TransformerEncoderLayer(dim, 2, 2 * dim, dropout=0.0, batch_first=True)
                for _ in range(depth)
            )
        )
        self.head = nn.Linear(dim, action)

    def forward(self, sample, t, obs):
        b, h, _ = sample.shape
        ctx = torch.cat([obs, t.float()[:, None] / 100], -1)[:, None].expand(b, h, -1)
        return self.head(self.stack(self.embed(torch.cat([sample, ctx], -1))))


class TransformerEncoderPolicy(nn.Module):
    """An ``nn.TransformerEncoder`` (its ``layers`` list and ``num_layers``)."""

    def __init__(self, depth: int = 4, dim: int = 16, action: int = 3, obs: int = 5) -> None:
        super().__init__()
        self.embed = nn.Linear(action, dim)
        self.cond = nn.Linear(obs + 1, dim)
        layer = nn.TransformerEncoderLayer(dim, 2, 2 * dim, dropout=0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, depth, enable_nested_tensor=False)
        self.head = nn.Linear(dim, action)

    def forward(self, sample, t, obs):
        c = self.cond(torch.cat([obs, t.float()[:, None] / 100], dim=-1))
        return self.head(self.encoder(self.embed(sample) + c[:, None]))


class PartialListPolicy(nn.Module):
    """One ``nn.Sequential`` holding the embedding, the blocks and the head: the block group
    covers part of the list (``stack[1:5]``)."""

    def __init__(self, depth: int = 4, dim: int = 16, action: int = 3, obs: int = 5) -> None:
        super().__init__()
        self.dim = dim
        self.cond = nn.Linear(obs + 1, action)
        layers = [
            nn.TransformerEncoderLayer(dim, 2, 2 * dim, dropout=0.0, batch_first=True)
            for _ in range(depth)
        ]
        self.stack = nn.Sequential(nn.Linear(action, dim), *layers, nn.Linear(dim, action))

    def forward(self, sample, t, obs):
        c = self.cond(torch.cat([obs, t.float()[:, None] / 100], dim=-1))
        return self.stack(sample + c[:, None])


class AdaNorm(nn.Module):
    """A norm whose modulation comes from an embedding (diffusers' AdaLayerNormZero: ``emb``)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.emb = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)

    def forward(self, x, c):
        return self.norm(x) * (1 + self.emb(c)[:, None])


class HeadBlock(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm1 = AdaNorm(dim)
        self.attn = nn.MultiheadAttention(dim, 2, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x, c):
        h = self.norm1(x, c)
        x = x + self.attn(h, h, h, need_weights=False)[0]
        return x + self.ff(x)


class HeadReadsBlock0(nn.Module):
    """diffusers' DiT pattern: after the block loop the head calls ``blocks[0].norm1.emb``."""

    def __init__(self, depth: int = 4, dim: int = 16, action: int = 3, obs: int = 5) -> None:
        super().__init__()
        self.inp = nn.Linear(action, dim)
        self.cond = nn.Linear(obs + 1, dim)
        self.blocks = nn.ModuleList(HeadBlock(dim) for _ in range(depth))
        self.out = nn.Linear(dim, action)

    def forward(self, sample, t, obs):
        c = self.cond(torch.cat([obs, t.float()[:, None] / 100], dim=-1))
        x = self.inp(sample)
        for block in self.blocks:
            x = block(x, c)
        shift = self.blocks[0].norm1.emb(c)  # read after the loop
        return self.out(x + shift[:, None])


class WidthBlock(nn.Module):
    def __init__(self, din: int, dout: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(din, 2, batch_first=True)
        self.up = nn.Linear(din, dout)
        self.down = nn.Linear(dout, dout)

    def forward(self, x):
        x = x + self.attn(x, x, x, need_weights=False)[0]
        return self.down(F.gelu(self.up(x)))


class MixedWidths(nn.Module):
    """Same-class blocks whose width changes half-way (16 -> 32)."""

    def __init__(self, action: int = 3, obs: int = 5) -> None:
        super().__init__()
        self.inp = nn.Linear(action + obs + 1, 16)
        self.blocks = nn.ModuleList(
            [WidthBlock(16, 16), WidthBlock(16, 32), WidthBlock(32, 32), WidthBlock(32, 32)]
        )
        self.out = nn.Linear(32, action)

    def forward(self, sample, t, obs):
        b, h, _ = sample.shape
        ctx = torch.cat([obs, t.float()[:, None] / 100], -1)[:, None].expand(b, h, -1)
        x = self.inp(torch.cat([sample, ctx], -1))
        for block in self.blocks:
            x = block(x)
        return self.out(x)


class AltAttention(nn.Module):
    """q/k/v/out projections; keys and values read ``context`` when given (cross-attention)."""

    def __init__(self, dim: int, context_dim: int | None) -> None:
        super().__init__()
        kv = context_dim or dim
        self.to_q, self.to_k, self.to_v = nn.Linear(dim, dim), nn.Linear(kv, dim), nn.Linear(kv, dim)
        self.to_out = nn.Linear(dim, dim)

    def forward(self, x, context=None):
        src = x if context is None else context
        q, k, v = self.to_q(x), self.to_k(src), self.to_v(src)
        heads = lambda z: z.unflatten(-1, (2, -1)).transpose(1, 2)  # noqa: E731
        att = F.scaled_dot_product_attention(heads(q), heads(k), heads(v))
        return self.to_out(att.transpose(1, 2).flatten(2))


class AltBlock(nn.Module):
    def __init__(self, dim: int, context_dim: int | None) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.attn = AltAttention(dim, context_dim)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x, context=None):
        x = x + self.attn(self.norm(x), context)
        return x + self.ff(x)


class ParityDiT(nn.Module):
    """GR00T's action head pattern: even blocks cross-attend to the observation tokens, odd
    blocks self-attend; the role is chosen by the block's index in the loop. With
    ``context_dim == dim`` both kinds have the same shapes (a cut changes roles silently)."""

    def __init__(
        self, depth: int = 8, dim: int = 16, context_dim: int = 16, action: int = 3, obs: int = 5
    ) -> None:
        super().__init__()
        self.inp = nn.Linear(action, dim)
        self.t_emb = nn.Linear(1, dim)
        self.obs_tokens = nn.Linear(obs, 4 * context_dim)
        self.context_dim = context_dim
        self.blocks = nn.ModuleList(
            AltBlock(dim, context_dim if i % 2 == 0 else None) for i in range(depth)
        )
        self.out = nn.Linear(dim, action)

    def forward(self, sample, t, obs):
        ctx = self.obs_tokens(obs).unflatten(-1, (4, self.context_dim))
        x = self.inp(sample) + self.t_emb(t.float()[:, None] / 100)[:, None]
        for i, block in enumerate(self.blocks):
            x = block(x, ctx if i % 2 == 0 else None)
        return self.out(x)


class CachingInner(nn.Module):
    """An inner model that keeps graph tensors on itself, as upstream MDT-V (its latent
    encoder embedding) and MoDE (router logits/probs) do during a training forward."""

    def __init__(self, depth: int = 4, dim: int = 16, action: int = 3, obs: int = 5) -> None:
        super().__init__()
        self.goal_enc = nn.Linear(obs, dim)
        self.sigma_emb = nn.Linear(1, dim)
        self.inp = nn.Linear(action, dim)
        self.router = nn.Linear(dim, 2)
        self.layers = nn.ModuleList(TrunkLayer(dim) for _ in range(depth))
        self.out = nn.Linear(dim, action)

    def forward(self, sample, sigma, obs):
        self.latent_encoder_emb = self.goal_enc(obs)  # graph tensor kept as an attribute
        c = self.latent_encoder_emb + self.sigma_emb(sigma.float().log()[:, None] / 4)
        self.router.logits = self.router(c)  # and one on a submodule
        self.cache = {"probs": self.router.logits.softmax(-1)}  # and one in a dict
        x = self.inp(sample)
        for layer in self.layers:
            x = layer(x, c)
        return self.out(x)


class CachingWrapper(nn.Module):
    """An EDM wrapper (``inner_model``) around :class:`CachingInner`."""

    def __init__(self, **kwargs) -> None:
        super().__init__()
        self.inner_model = CachingInner(**kwargs)

    def forward(self, sample, sigma, obs):
        return self.inner_model(sample, sigma, obs)

    def loss(self, sample, obs):
        # Like upstream GCDenoiser.loss: calls inner_model directly, bypassing forward.
        sigma = torch.rand(sample.shape[0]) + 0.1
        noised = sample + torch.randn_like(sample) * sigma[:, None, None]
        return (self.inner_model(noised, sigma, obs) - sample).pow(2).mean()


class ExpertLayer(nn.Module):
    """An action-expert layer that attends to the matching VLM layer's output (pi0's layout)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, 2, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x, vlm):
        x = x + self.attn(x, vlm, vlm, need_weights=False)[0]
        return x + self.ff(x)


class TwoTowers(nn.Module):
    """A VLM tower and an action expert walked in lock step: expert layer i reads VLM layer i,
    so layer i of both towers is one pruning unit across two containers."""

    def __init__(self, depth: int = 4, dim: int = 16, action: int = 3, obs: int = 5) -> None:
        super().__init__()
        self.obs_tokens = nn.Linear(obs, 4 * dim)
        self.inp = nn.Linear(action, dim)
        self.t_emb = nn.Linear(1, dim)
        self.dim = dim
        self.vlm = nn.Module()
        self.vlm.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(dim, 2, 2 * dim, dropout=0.0, batch_first=True)
            for _ in range(depth)
        )
        self.expert = nn.Module()
        self.expert.layers = nn.ModuleList(ExpertLayer(dim) for _ in range(depth))
        self.out = nn.Linear(dim, action)

    def forward(self, sample, t, obs):
        v = self.obs_tokens(obs).unflatten(-1, (4, self.dim))
        x = self.inp(sample) + self.t_emb(t.float()[:, None] / 100)[:, None]
        for vlm_layer, expert_layer in zip(self.vlm.layers, self.expert.layers):
            v = vlm_layer(v)
            x = expert_layer(x, v)
        return self.out(x)
