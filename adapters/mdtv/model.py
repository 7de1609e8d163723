"""MDT-V denoiser: the ``MDTVTransformer`` score network and its EDM wrapper ``GCDenoiser``.

An independent re-implementation of the architecture published in intuitive-robots/mdt_policy
(``mdt/models/networks/mdtv_transformer.py`` and ``mdt/models/edm_diffusion/score_wrappers.py``,
commit e7a78e7). The ``state_dict`` keys, their order and shapes are those of the upstream classes,
so upstream checkpoints load with ``strict=True``; outputs agree with the upstream reference
fixtures to float32 round-off.

The network is an encoder-decoder transformer:

* **encoder** (``encoder.blocks``, non-causal, pre-LN): reads ``[goal token, state tokens]``. It
  sees neither the noise level nor the action, so :meth:`MDTVTransformer.encode` can run once per
  action chunk and be reused for every denoising step.
* **decoder** (``decoder.blocks``): causal self-attention over the action tokens with AdaLN
  modulation from the sigma embedding, then causal cross-attention to the encoder output, then an
  AdaLN-modulated MLP.

Example:
    >>> import torch
    >>> inner = MDTVTransformer(obs_dim=16, goal_dim=12, device="cpu", n_obs_token=3,
    ...     goal_conditioned=True, action_dim=7, proprio_dim=8, embed_dim=32, embed_pdrob=0.0,
    ...     attn_pdrop=0.0, resid_pdrop=0.0, mlp_pdrop=0.0, n_dec_layers=2, n_enc_layers=2,
    ...     n_heads=4, goal_seq_len=1, obs_seq_len=1, action_seq_len=10,
    ...     use_ada_conditioning=True, use_modality_encoder=True, use_mlp_goal=True)
    >>> model = GCDenoiser(inner, sigma_data=0.5).eval()
    >>> state = {"state_images": torch.randn(2, 3, 16), "modality": "lang"}
    >>> model(state, torch.randn(2, 10, 7), torch.randn(2, 1, 12), torch.tensor([0.1, 5.0])).shape
    torch.Size([2, 10, 7])
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._kwargs import records_init_kwargs

__all__ = [
    "MDTVMLP",
    "AdaLNZero",
    "GCDenoiser",
    "MDTVAttention",
    "MDTVDecoder",
    "MDTVDecoderBlock",
    "MDTVEncoder",
    "MDTVEncoderBlock",
    "MDTVNoiseDecoderBlock",
    "MDTVTransformer",
    "SinusoidalSigmaEmbedding",
    "UnsupportedOptionError",
]


class UnsupportedOptionError(NotImplementedError, ValueError):
    """An upstream option (or input) this re-implementation deliberately does not provide.

    It is both a ``NotImplementedError`` and a ``ValueError`` so either ``except`` catches it.
    """


# ---------------------------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------------------------


def _tracing() -> bool:
    """True under torch.export / torch.compile / TorchScript, where value checks must not run."""
    return (
        torch.compiler.is_compiling()
        or torch.compiler.is_exporting()
        or torch.jit.is_tracing()
        or torch.jit.is_scripting()
    )


def _check_tensor(name: str, value: Any, expected: tuple[Any, ...]) -> Tensor:
    """Check ``value`` is a floating tensor of shape ``expected`` (``None`` entries match any)."""
    if not isinstance(value, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got dtype {value.dtype}")
    shape = tuple(value.shape)
    ok = len(shape) == len(expected) and all(
        e is None or s == e for s, e in zip(shape, expected, strict=True)
    )
    if not ok:
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {shape}")
    return value


def _check_sigma(sigma: Any, batch: int) -> Tensor:
    """Check ``sigma`` is a (B,) float tensor and, when cheap, that every value is > 0."""
    sigma = _check_tensor("sigma", sigma, (batch,))
    # A value check reads the data back to the host: free on CPU, a device sync on an
    # accelerator (skipped there to keep latency measurements honest), impossible while tracing.
    if not _tracing() and sigma.device.type == "cpu" and not bool((sigma > 0).all()):
        raise ValueError(
            "sigma: every EDM noise level must be > 0 (the network embeds log(sigma)), "
            f"got min {sigma.min().item():.3g}"
        )
    return sigma


def _check_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value}")
    return value


def _check_prob(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name}: expected a float in [0, 1], got {type(value).__name__}")
    if not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name}: expected a probability in [0, 1], got {value}")
    return float(value)


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name}: expected a bool, got {type(value).__name__}")
    return value


# ---------------------------------------------------------------------------------------------
# building blocks
# ---------------------------------------------------------------------------------------------


class SinusoidalSigmaEmbedding(nn.Module):
    """Parameter-free sinusoidal features of a scalar per sample: ``[sin(t*f), cos(t*f)]``.

    Frequencies run geometrically from 1 down to 1/10000 over ``dim // 2`` entries.

    >>> SinusoidalSigmaEmbedding(8)(torch.zeros(2, 1)).shape
    torch.Size([2, 1, 8])
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        """``t`` (B, 1) -> (B, 1, dim)."""
        half = self.dim // 2
        step = math.log(10000.0) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=t.device) * -step)  # (half,)
        angles = t[..., None] * freqs  # (B, 1, half)
        return torch.cat((angles.sin(), angles.cos()), dim=-1)  # (B, 1, dim)


class MDTVAttention(nn.Module):
    """Multi-head attention with separate ``query``/``key``/``value`` projections.

    Self-attention when ``context`` is None, else cross-attention (queries from ``x``, keys and
    values from ``context``). ``causal`` applies a lower-triangular mask aligned at the top left,
    also when the query and key lengths differ (as ``scaled_dot_product_attention(is_causal=True)``
    does). The q/k/v projections always carry a bias; ``bias`` only affects ``c_proj`` (as
    upstream).

    >>> MDTVAttention(32, 4, causal=True)(torch.randn(2, 5, 32)).shape
    torch.Size([2, 5, 32])
    """

    def __init__(
        self,
        embed_dim: int,
        n_heads: int,
        attn_pdrop: float = 0.0,
        resid_pdrop: float = 0.0,
        causal: bool = False,
        bias: bool = False,
    ) -> None:
        super().__init__()
        if embed_dim % n_heads:
            raise ValueError(f"embed_dim ({embed_dim}) must be divisible by n_heads ({n_heads})")
        # Registration order key, query, value, c_proj fixes the state_dict order.
        self.key = nn.Linear(embed_dim, embed_dim)
        self.query = nn.Linear(embed_dim, embed_dim)
        self.value = nn.Linear(embed_dim, embed_dim)
        self.c_proj = nn.Linear(embed_dim, embed_dim, bias=bias)
        self.attn_dropout = nn.Dropout(attn_pdrop)
        self.resid_dropout = nn.Dropout(resid_pdrop)
        self.n_head = n_heads
        self.n_embd = embed_dim
        self.causal = causal

    def forward(self, x: Tensor, context: Tensor | None = None) -> Tensor:
        """``x`` (B, T, D), ``context`` (B, S, D) or None -> (B, T, D)."""
        b, t, d = x.shape
        hd = d // self.n_head
        src = x if context is None else context
        q = self.query(x).view(b, t, self.n_head, hd).transpose(1, 2)  # (B, H, T, hd)
        k = self.key(src).view(b, -1, self.n_head, hd).transpose(1, 2)  # (B, H, S, hd)
        v = self.value(src).view(b, -1, self.n_head, hd).transpose(1, 2)  # (B, H, S, hd)
        p = self.attn_dropout.p if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=self.causal)
        y = y.transpose(1, 2).contiguous().view(b, t, d)  # (B, T, D): heads side by side
        return self.resid_dropout(self.c_proj(y))  # (B, T, D)


class MDTVMLP(nn.Module):
    """``c_fc`` (D -> 4D), exact GELU, ``c_proj`` (4D -> D), dropout.

    >>> MDTVMLP(32)(torch.randn(2, 5, 32)).shape
    torch.Size([2, 5, 32])
    """

    def __init__(self, embed_dim: int, bias: bool = False, dropout: float = 0.0) -> None:
        super().__init__()
        self.c_fc = nn.Linear(embed_dim, 4 * embed_dim, bias=bias)
        self.gelu = nn.GELU()
        self.c_proj = nn.Linear(4 * embed_dim, embed_dim, bias=bias)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        """(B, T, D) -> (B, T, D)."""
        return self.dropout(self.c_proj(self.gelu(self.c_fc(x))))


class MDTVEncoderBlock(nn.Module):
    """Pre-LN transformer block, non-causal self-attention then MLP.

    ``block(x)`` maps the residual stream (B, T, D) to (B, T, D), so replacing a block by the
    identity is ``x``.

    >>> MDTVEncoderBlock(32, 4)(torch.randn(2, 4, 32)).shape
    torch.Size([2, 4, 32])
    """

    def __init__(
        self,
        embed_dim: int,
        n_heads: int,
        attn_pdrop: float = 0.0,
        resid_pdrop: float = 0.0,
        mlp_pdrop: float = 0.0,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(embed_dim, bias=bias)
        self.attn = MDTVAttention(embed_dim, n_heads, attn_pdrop, resid_pdrop, False, bias)
        self.ln_2 = nn.LayerNorm(embed_dim, bias=bias)
        self.mlp = MDTVMLP(embed_dim, bias, mlp_pdrop)

    def forward(self, x: Tensor) -> Tensor:
        """(B, T, D) -> (B, T, D)."""
        x = x + self.attn(self.ln_1(x))  # (B, T, D)
        return x + self.mlp(self.ln_2(x))  # (B, T, D)


class AdaLNZero(nn.Module):
    """``SiLU -> Linear(D, 6D)`` on the condition, split into six (B, 1, D) chunks.

    Chunk order: shift/scale/gate for self-attention, then shift/scale/gate for the MLP.

    >>> [c.shape[-1] for c in AdaLNZero(8)(torch.randn(2, 1, 8))]
    [8, 8, 8, 8, 8, 8]
    """

    def __init__(self, hidden_size: int) -> None:
        super().__init__()
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_size, 6 * hidden_size))

    def forward(self, c: Tensor) -> tuple[Tensor, ...]:
        """(B, 1, D) -> six tensors (B, 1, D)."""
        return self.modulation(c).chunk(6, dim=-1)


class MDTVDecoderBlock(nn.Module):
    """Decoder block with AdaLN conditioning on the noise embedding.

    ``x = x + g1 * attn(shift1 + LN1(x) * scale1)`` (causal self-attention),
    ``x = x + cross_att(LN3(x), context)`` (causal, top-left aligned, not modulated),
    ``x = x + g2 * mlp(shift2 + LN2(x) * scale2)``. The modulation has no ``1 +`` on the scale.

    ``block(x, c, context)``: residual stream ``x`` (B, T, D) first, condition ``c`` (B, 1, D),
    encoder output ``context`` (B, S, D); returns (B, T, D).

    >>> blk = MDTVDecoderBlock(32, 4)
    >>> blk(torch.randn(2, 10, 32), torch.randn(2, 1, 32), torch.randn(2, 4, 32)).shape
    torch.Size([2, 10, 32])
    """

    def __init__(
        self,
        embed_dim: int,
        n_heads: int,
        attn_pdrop: float = 0.0,
        resid_pdrop: float = 0.0,
        mlp_pdrop: float = 0.0,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(embed_dim, bias=bias)
        self.attn = MDTVAttention(embed_dim, n_heads, attn_pdrop, resid_pdrop, True, bias)
        self.cross_att = MDTVAttention(embed_dim, n_heads, attn_pdrop, resid_pdrop, True, bias)
        # Upstream uses a plain LayerNorm here, so it has a bias whatever ``bias`` says.
        self.ln3 = nn.LayerNorm(embed_dim)
        self.ln_2 = nn.LayerNorm(embed_dim, bias=bias)
        self.mlp = MDTVMLP(embed_dim, bias, mlp_pdrop)
        self.adaLN_zero = AdaLNZero(embed_dim)

    def forward(self, x: Tensor, c: Tensor, context: Tensor) -> Tensor:
        """``x`` (B, T, D), ``c`` (B, 1, D), ``context`` (B, S, D) -> (B, T, D)."""
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = self.adaLN_zero(c)  # 6 x (B, 1, D)
        h = shift_a + self.ln_1(x) * scale_a  # (B, T, D)
        x = x + gate_a * self.attn(h)  # (B, T, D)
        x = x + self.cross_att(self.ln3(x), context)  # (B, T, D)
        h = shift_m + self.ln_2(x) * scale_m  # (B, T, D)
        return x + gate_m * self.mlp(h)  # (B, T, D)


class MDTVNoiseDecoderBlock(nn.Module):
    """Decoder block for ``use_noise_encoder=True``: the condition is added to the normed input.

    ``x = x + attn(LN1(x) + c)``, ``x = x + cross_att(LN3(x) + c, context)``,
    ``x = x + mlp(LN2(x))``. Same call signature as :class:`MDTVDecoderBlock`; no AdaLN weights.
    (Not covered by the upstream fixtures, which use the AdaLN block.)

    >>> blk = MDTVNoiseDecoderBlock(32, 4)
    >>> blk(torch.randn(2, 10, 32), torch.randn(2, 1, 32), torch.randn(2, 4, 32)).shape
    torch.Size([2, 10, 32])
    """

    def __init__(
        self,
        embed_dim: int,
        n_heads: int,
        attn_pdrop: float = 0.0,
        resid_pdrop: float = 0.0,
        mlp_pdrop: float = 0.0,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(embed_dim, bias=bias)
        self.attn = MDTVAttention(embed_dim, n_heads, attn_pdrop, resid_pdrop, True, bias)
        self.cross_att = MDTVAttention(embed_dim, n_heads, attn_pdrop, resid_pdrop, True, bias)
        self.ln3 = nn.LayerNorm(embed_dim)
        self.ln_2 = nn.LayerNorm(embed_dim, bias=bias)
        self.mlp = MDTVMLP(embed_dim, bias, mlp_pdrop)

    def forward(self, x: Tensor, c: Tensor, context: Tensor) -> Tensor:
        """``x`` (B, T, D), ``c`` (B, 1, D), ``context`` (B, S, D) -> (B, T, D)."""
        x = x + self.attn(self.ln_1(x) + c)  # (B, T, D)
        x = x + self.cross_att(self.ln3(x) + c, context)  # (B, T, D)
        return x + self.mlp(self.ln_2(x))  # (B, T, D)


class MDTVPlainDecoderBlock(nn.Module):
    """Decoder block for ``use_ada_conditioning=False`` (upstream's plain pre-LN ``Block``).

    ``x = x + attn(LN1(x))`` (causal), ``x = x + cross_att(LN3(x), context)`` (causal, top-left
    aligned), ``x = x + mlp(LN2(x))``. The noise level reaches it only through the encoder
    context (its noise token). Same call signature as :class:`MDTVDecoderBlock`; ``c`` is
    ignored. No AdaLN weights, so its keys are upstream's ``Block`` keys.

    >>> blk = MDTVPlainDecoderBlock(32, 4)
    >>> blk(torch.randn(2, 10, 32), None, torch.randn(2, 5, 32)).shape
    torch.Size([2, 10, 32])
    """

    def __init__(
        self,
        embed_dim: int,
        n_heads: int,
        attn_pdrop: float = 0.0,
        resid_pdrop: float = 0.0,
        mlp_pdrop: float = 0.0,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(embed_dim, bias=bias)
        self.attn = MDTVAttention(embed_dim, n_heads, attn_pdrop, resid_pdrop, True, bias)
        self.cross_att = MDTVAttention(embed_dim, n_heads, attn_pdrop, resid_pdrop, True, bias)
        self.ln3 = nn.LayerNorm(embed_dim)  # a plain LayerNorm upstream too (always a bias)
        self.ln_2 = nn.LayerNorm(embed_dim, bias=bias)
        self.mlp = MDTVMLP(embed_dim, bias, mlp_pdrop)

    def forward(self, x: Tensor, c: Tensor | None, context: Tensor) -> Tensor:
        """``x`` (B, T, D), ``c`` unused, ``context`` (B, S, D) -> (B, T, D)."""
        x = x + self.attn(self.ln_1(x))  # (B, T, D)
        x = x + self.cross_att(self.ln3(x), context)  # (B, T, D)
        return x + self.mlp(self.ln_2(x))  # (B, T, D)


class MDTVEncoder(nn.Module):
    """``blocks`` (``nn.ModuleList`` of :class:`MDTVEncoderBlock`) then a final LayerNorm ``ln``.

    The forward iterates whatever ``blocks`` holds, so pruning may swap in a shorter list.

    >>> MDTVEncoder(32, 4, n_layers=2)(torch.randn(2, 4, 32)).shape
    torch.Size([2, 4, 32])
    """

    def __init__(
        self,
        embed_dim: int,
        n_heads: int,
        n_layers: int,
        attn_pdrop: float = 0.0,
        resid_pdrop: float = 0.0,
        mlp_pdrop: float = 0.0,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(
            MDTVEncoderBlock(embed_dim, n_heads, attn_pdrop, resid_pdrop, mlp_pdrop, bias)
            for _ in range(n_layers)
        )
        self.ln = nn.LayerNorm(embed_dim, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        """(B, S, D) -> (B, S, D)."""
        for block in self.blocks:
            x = block(x)  # (B, S, D)
        return self.ln(x)


class MDTVDecoder(nn.Module):
    """``blocks`` (``nn.ModuleList`` of decoder blocks) then a final LayerNorm ``ln``.

    >>> dec = MDTVDecoder(32, 4, n_layers=2)
    >>> dec(torch.randn(2, 10, 32), torch.randn(2, 1, 32), torch.randn(2, 4, 32)).shape
    torch.Size([2, 10, 32])
    """

    def __init__(
        self,
        embed_dim: int,
        n_heads: int,
        n_layers: int,
        attn_pdrop: float = 0.0,
        resid_pdrop: float = 0.0,
        mlp_pdrop: float = 0.0,
        bias: bool = False,
        use_noise_encoder: bool = False,
        use_ada_conditioning: bool = True,
    ) -> None:
        super().__init__()
        # As upstream: without AdaLN conditioning the decoder is made of plain blocks, and
        # use_noise_encoder has no effect.
        block_cls: type[nn.Module] = MDTVPlainDecoderBlock
        if use_ada_conditioning:
            block_cls = MDTVNoiseDecoderBlock if use_noise_encoder else MDTVDecoderBlock
        self.blocks = nn.ModuleList(
            block_cls(embed_dim, n_heads, attn_pdrop, resid_pdrop, mlp_pdrop, bias)
            for _ in range(n_layers)
        )
        self.ln = nn.LayerNorm(embed_dim, bias=bias)

    def forward(self, x: Tensor, c: Tensor, context: Tensor) -> Tensor:
        """``x`` (B, T, D), ``c`` (B, 1, D), ``context`` (B, S, D) -> (B, T, D)."""
        for block in self.blocks:
            x = block(x, c, context)  # (B, T, D)
        return self.ln(x)


def _goal_mlp(goal_dim: int, embed_dim: int, use_mlp: bool) -> nn.Module:
    if use_mlp:
        return nn.Sequential(
            nn.Linear(goal_dim, 2 * embed_dim), nn.GELU(), nn.Linear(2 * embed_dim, embed_dim)
        )
    return nn.Linear(goal_dim, embed_dim)


# ---------------------------------------------------------------------------------------------
# the score network
# ---------------------------------------------------------------------------------------------


@records_init_kwargs  # kept for Adapter.model_spec (self-describing saves)
class MDTVTransformer(nn.Module):
    """MDT-V score network: goal + state tokens -> encoder; noisy actions + sigma -> decoder.

    Constructor arguments are the upstream ones, with the upstream defaults. Options this
    re-implementation does not provide (``use_rot_embed``, ``rotary_xpos``) raise
    :class:`UnsupportedOptionError` naming the field.

    ``use_ada_conditioning=True`` (the MDT-V configuration): the decoder blocks are modulated by
    the noise embedding (AdaLN) and the encoder sees no sigma. ``False`` (upstream's default):
    the noise embedding is the encoder's first token (``[sigma, goal, states]``) and the decoder
    blocks are plain pre-LN blocks, so the encoder context depends on sigma and
    :meth:`encode` needs it.
    ``device`` only places the module. ``pos_emb`` and ``proprio_emb`` exist (they are in upstream
    checkpoints) but this forward does not use them, exactly as upstream; ``use_abs_pos_emb`` is
    stored and has no effect, as upstream.

    Call ``model(state, action, goal, sigma)`` with ``state = {"state_images": (B, N, obs_dim),
    "modality": str}``, ``action`` (B, action_seq_len, action_dim) already scaled by c_in,
    ``goal`` (B, goal_seq_len, goal_dim) and ``sigma`` (B,) the raw EDM noise level. Or split it:
    ``ctx = model.encode(state, goal)`` once, then ``model.decode(action, sigma, ctx)`` per step.

    >>> m = MDTVTransformer(obs_dim=16, goal_dim=12, device="cpu", n_obs_token=3,
    ...     goal_conditioned=True, action_dim=7, proprio_dim=8, embed_dim=32, embed_pdrob=0.0,
    ...     attn_pdrop=0.0, resid_pdrop=0.0, mlp_pdrop=0.0, n_dec_layers=1, n_enc_layers=1,
    ...     n_heads=4, goal_seq_len=1, obs_seq_len=1, action_seq_len=10,
    ...     use_ada_conditioning=True)
    >>> ctx = m.encode({"state_images": torch.randn(2, 3, 16)}, torch.randn(2, 1, 12))
    >>> ctx.shape, m.decode(torch.randn(2, 10, 7), torch.ones(2), ctx).shape
    (torch.Size([2, 4, 32]), torch.Size([2, 10, 7]))
    """

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        device: str | torch.device | None,
        n_obs_token: int,
        goal_conditioned: bool,
        action_dim: int,
        proprio_dim: int,
        embed_dim: int,
        embed_pdrob: float,
        attn_pdrop: float,
        resid_pdrop: float,
        mlp_pdrop: float,
        n_dec_layers: int,
        n_enc_layers: int,
        n_heads: int,
        goal_seq_len: int,
        obs_seq_len: int,
        action_seq_len: int,
        goal_drop: float = 0.1,
        bias: bool = False,
        use_mlp_goal: bool = False,
        use_abs_pos_emb: bool = True,
        use_rot_embed: bool = False,
        rotary_xpos: bool = False,
        linear_output: bool = True,
        use_ada_conditioning: bool = False,
        use_noise_encoder: bool = False,
        use_modality_encoder: bool = False,
    ) -> None:
        super().__init__()
        for name, value in (
            ("obs_dim", obs_dim),
            ("goal_dim", goal_dim),
            ("n_obs_token", n_obs_token),
            ("action_dim", action_dim),
            ("proprio_dim", proprio_dim),
            ("embed_dim", embed_dim),
            ("n_heads", n_heads),
            ("goal_seq_len", goal_seq_len),
            ("obs_seq_len", obs_seq_len),
            ("action_seq_len", action_seq_len),
        ):
            _check_int(name, value)
        # Zero blocks is legal: it is where depth pruning may end up.
        _check_int("n_enc_layers", n_enc_layers, minimum=0)
        _check_int("n_dec_layers", n_dec_layers, minimum=0)
        for name, value in (
            ("embed_pdrob", embed_pdrob),
            ("attn_pdrop", attn_pdrop),
            ("resid_pdrop", resid_pdrop),
            ("mlp_pdrop", mlp_pdrop),
            ("goal_drop", goal_drop),
        ):
            _check_prob(name, value)
        for name, value in (
            ("goal_conditioned", goal_conditioned),
            ("bias", bias),
            ("use_mlp_goal", use_mlp_goal),
            ("use_abs_pos_emb", use_abs_pos_emb),
            ("use_rot_embed", use_rot_embed),
            ("rotary_xpos", rotary_xpos),
            ("linear_output", linear_output),
            ("use_ada_conditioning", use_ada_conditioning),
            ("use_noise_encoder", use_noise_encoder),
            ("use_modality_encoder", use_modality_encoder),
        ):
            _check_bool(name, value)
        if embed_dim % n_heads:
            raise ValueError(f"embed_dim ({embed_dim}) must be divisible by n_heads ({n_heads})")
        if embed_dim % 2 or embed_dim < 4:
            # The sinusoidal sigma features need an even width with at least two frequencies.
            raise ValueError(f"embed_dim: expected an even int >= 4, got {embed_dim}")
        if use_rot_embed:
            raise UnsupportedOptionError(
                "use_rot_embed=True: rotary position embeddings are not implemented here"
            )
        if rotary_xpos:
            raise UnsupportedOptionError("rotary_xpos=True: not implemented (needs use_rot_embed)")

        self.device = device
        self.obs_dim = obs_dim
        self.goal_dim = goal_dim
        self.action_dim = action_dim
        self.proprio_dim = proprio_dim
        self.embed_dim = embed_dim
        self.n_heads = n_heads
        self.n_obs_token = n_obs_token
        self.goal_seq_len = goal_seq_len
        self.obs_seq_len = obs_seq_len
        self.action_seq_len = action_seq_len
        self.goal_conditioned = goal_conditioned
        self.cond_mask_prob = goal_drop
        self.use_abs_pos_emb = use_abs_pos_emb
        self.use_rot_embed = use_rot_embed
        self.use_ada_conditioning = use_ada_conditioning
        self.use_noise_encoder = use_noise_encoder
        self.use_modality_encoder = use_modality_encoder
        # Same definition as upstream (informational only).
        self.block_size = goal_seq_len + action_seq_len + obs_seq_len * n_obs_token + 2

        # Registration order below fixes the state_dict order (pos_emb, a direct parameter,
        # comes first regardless) and matches upstream's.
        self.tok_emb = nn.Linear(obs_dim, embed_dim)
        self.goal_emb = _goal_mlp(goal_dim, embed_dim, use_mlp_goal)
        # Without a modality encoder upstream aliases the two, so checkpoints hold both names.
        self.lang_emb = (
            _goal_mlp(goal_dim, embed_dim, use_mlp_goal) if use_modality_encoder else self.goal_emb
        )
        seq_size = goal_seq_len + obs_seq_len * n_obs_token + action_seq_len
        self.pos_emb = nn.Parameter(torch.zeros(1, seq_size, embed_dim))  # unused, kept
        self.drop = nn.Dropout(embed_pdrob)
        self.encoder = MDTVEncoder(
            embed_dim, n_heads, n_enc_layers, attn_pdrop, resid_pdrop, mlp_pdrop, bias
        )
        self.decoder = MDTVDecoder(
            embed_dim,
            n_heads,
            n_dec_layers,
            attn_pdrop,
            resid_pdrop,
            mlp_pdrop,
            bias,
            use_noise_encoder,
            use_ada_conditioning,
        )
        self.proprio_emb = nn.Sequential(  # unused (no 'state_obs' input), kept
            nn.Linear(proprio_dim, 2 * embed_dim), nn.Mish(), nn.Linear(2 * embed_dim, embed_dim)
        )
        self.sigma_emb = nn.Sequential(
            SinusoidalSigmaEmbedding(embed_dim),
            nn.Linear(embed_dim, 2 * embed_dim),
            nn.Mish(),
            nn.Linear(2 * embed_dim, embed_dim),
        )
        self.action_emb = nn.Linear(action_dim, embed_dim)
        if linear_output:
            self.action_pred: nn.Module = nn.Linear(embed_dim, action_dim)
        else:
            self.action_pred = nn.Sequential(
                nn.Linear(embed_dim, 100), nn.GELU(), nn.Linear(100, action_dim)
            )

        self.apply(self._init_weights)
        if device is not None:
            self.to(device)

    @property
    def n_state_tokens(self) -> int:
        """Number of state tokens ``state_images`` must hold: ``n_obs_token * obs_seq_len``."""
        return self.n_obs_token * self.obs_seq_len

    def _init_weights(self, module: nn.Module) -> None:
        # GPT-style init, as upstream: N(0, 0.02) matrices and position embedding, zero biases.
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif module is self:
            nn.init.normal_(module.pos_emb, mean=0.0, std=0.02)

    # ---- inputs ------------------------------------------------------------------------------
    def _state_images(self, state: Any) -> Tensor:
        if not isinstance(state, Mapping):
            raise TypeError(
                f"state: expected a dict with 'state_images', got {type(state).__name__}"
            )
        if "state_images" not in state:
            raise KeyError(f"state: missing key 'state_images' (keys: {sorted(state)})")
        if "modality" in state and not isinstance(state["modality"], str):
            raise TypeError(
                f"state['modality']: expected a str, got {type(state['modality']).__name__}"
            )
        if "state_obs" in state:
            raise UnsupportedOptionError(
                "state['state_obs']: proprioceptive input is not supported (MDT-V does not use it)"
            )
        return _check_tensor(
            "state['state_images']",
            state["state_images"],
            (None, self.n_state_tokens, self.obs_dim),
        )

    def _prepare_goal(self, goal: Any, batch: int, uncond: bool) -> Tensor:
        if isinstance(goal, Tensor) and goal.ndim == 2:
            goal = goal[:, None, :]  # (B, 1, goal_dim): a single goal vector per sample
        if (
            isinstance(goal, Tensor)
            and goal.ndim == 3
            and self.goal_seq_len == 1
            and goal.shape[1] == self.n_state_tokens
        ):
            goal = goal[:, :1]  # (B, 1, goal_dim): one goal per frame given, keep the first
        goal = _check_tensor("goal", goal, (batch, self.goal_seq_len, self.goal_dim))
        if self.training and self.cond_mask_prob > 0.0:
            # Classifier-free-guidance style dropout of single goal entries, as upstream.
            mask = torch.bernoulli(torch.full_like(goal, self.cond_mask_prob))
            goal = goal * (1.0 - mask)
        if uncond:
            goal = torch.zeros_like(goal)
        return goal  # (B, Tg, goal_dim)

    def embed_sigma(self, sigma: Tensor) -> Tensor:
        """The noise-level embedding the decoder is conditioned on: (B,) -> (B, 1, D)."""
        return self.sigma_emb((sigma.log() / 4)[:, None])  # (B, 1, D)

    # ---- forward -----------------------------------------------------------------------------
    def encode(
        self,
        state: Mapping[str, Any],
        goal: Tensor,
        uncond: bool = False,
        sigma: Tensor | None = None,
    ) -> Tensor:
        """Encoder output (B, [1 +] goal_seq_len + n_state_tokens, D).

        With ``use_ada_conditioning`` it is independent of sigma and action (``sigma`` is
        ignored); without it the noise token leads the sequence and ``sigma`` (B,) is required.
        ``state["modality"] == "lang"`` routes the goal through ``lang_emb``, any other value
        (or no modality) through ``goal_emb``. ``uncond=True`` zeroes the goal.
        """
        images = self._state_images(state)  # (B, N, obs_dim)
        noise_token = None
        if not self.use_ada_conditioning:
            if sigma is None:
                raise ValueError(
                    "sigma: required by encode() with use_ada_conditioning=False (the encoder's "
                    "first token is the noise embedding)"
                )
            noise_token = self.embed_sigma(_check_sigma(sigma, images.shape[0]))  # (B, 1, D)
        goal = self._prepare_goal(goal, images.shape[0], uncond)  # (B, Tg, goal_dim)
        state_tokens = self.tok_emb(images)  # (B, N, D)
        if self.use_modality_encoder and state.get("modality") == "lang":
            goal_tokens = self.lang_emb(goal)  # (B, Tg, D)
        else:
            goal_tokens = self.goal_emb(goal)  # (B, Tg, D)
        if self.goal_conditioned:
            seq = torch.cat([goal_tokens, state_tokens], dim=1)  # (B, Tg + N, D)
        else:
            # Upstream then appends the goal after the states (through the embedding dropout).
            seq = torch.cat([state_tokens, self.drop(goal_tokens)], dim=1)  # (B, N + Tg, D)
        if noise_token is not None:
            seq = torch.cat([noise_token, seq], dim=1)  # (B, 1 + Tg + N, D), as upstream
        return self.encoder(seq)  # (B, S, D)

    def decode(self, action: Tensor, sigma: Tensor, context: Tensor) -> Tensor:
        """Predict from the (c_in-scaled) noisy ``action`` (B, T, A), ``sigma`` (B,) and the
        encoder output ``context`` (B, S, D); returns (B, T, A)."""
        context = _check_tensor("context", context, (None, None, self.embed_dim))
        action = _check_tensor(
            "action", action, (context.shape[0], self.action_seq_len, self.action_dim)
        )
        sigma = _check_sigma(sigma, action.shape[0])
        emb_t = self.embed_sigma(sigma)  # (B, 1, D)
        x = self.drop(self.action_emb(action))  # (B, T, D)
        x = self.decoder(x, emb_t, context)  # (B, T, D)
        return self.action_pred(x)  # (B, T, A)

    def forward(
        self,
        state: Mapping[str, Any],
        action: Tensor,
        goal: Tensor,
        sigma: Tensor,
        uncond: bool = False,
    ) -> Tensor:
        """``decode(action, sigma, encode(state, goal[, sigma]))``: (B, T, A)."""
        return self.decode(action, sigma, self.encode(state, goal, uncond, sigma=sigma))


# ---------------------------------------------------------------------------------------------
# EDM wrapper
# ---------------------------------------------------------------------------------------------


class GCDenoiser(nn.Module):
    """EDM (Karras et al. 2022) preconditioning around a goal-conditioned score network.

    ``out = inner(state, action * c_in, goal, sigma) * c_out + action * c_skip`` with
    ``c_skip = sd^2 / (sigma^2 + sd^2)``, ``c_out = sigma * sd / sqrt(sigma^2 + sd^2)``,
    ``c_in = 1 / sqrt(sigma^2 + sd^2)``, ``sd = sigma_data``. The inner network gets the raw
    sigma. It holds ``inner_model`` as its only child, so its state_dict keys are the inner ones
    prefixed ``inner_model.``. (Upstream's default ``sigma_data`` is 1.0; MDT-V configs use 0.5,
    the default here.)

    Same name and EDM math as :class:`policyprune.adapters.mode.model.GCDenoiser` (upstream
    calls both ``GCDenoiser``); this one also splits a call into :meth:`encode` (the goal /
    state encoder, once per action chunk) and :meth:`denoise_encoded` (the decoder, every
    step), and its forward takes ``uncond=`` for the classifier-free path. MoDE's has neither.

    >>> class Echo(nn.Module):
    ...     def forward(self, state, action, goal, sigma):
    ...         return action
    >>> den = GCDenoiser(Echo(), sigma_data=0.5)
    >>> [round(float(s), 3) for s in den.get_scalings(torch.tensor(0.5))]
    [0.5, 0.354, 1.414]
    """

    def __init__(self, inner_model: nn.Module, sigma_data: float = 0.5) -> None:
        super().__init__()
        if not isinstance(inner_model, nn.Module):
            raise TypeError(
                f"inner_model: expected an nn.Module (the network itself), "
                f"got {type(inner_model).__name__}"
            )
        if isinstance(sigma_data, bool) or not isinstance(sigma_data, (int, float)):
            raise TypeError(f"sigma_data: expected a float, got {type(sigma_data).__name__}")
        if not sigma_data > 0:
            raise ValueError(f"sigma_data: expected > 0, got {sigma_data}")
        self.inner_model = inner_model
        self.sigma_data = float(sigma_data)

    def get_scalings(self, sigma: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(c_skip, c_out, c_in)``, each the shape of ``sigma``."""
        sd2 = self.sigma_data**2
        c_skip = sd2 / (sigma**2 + sd2)
        c_out = sigma * self.sigma_data / (sigma**2 + sd2) ** 0.5
        c_in = 1 / (sigma**2 + sd2) ** 0.5
        return c_skip, c_out, c_in

    def _broadcast_scalings(self, action: Tensor, sigma: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        action = _check_tensor("action", action, (None, None, None))
        sigma = _check_sigma(sigma, action.shape[0])
        c_skip, c_out, c_in = self.get_scalings(sigma)
        # (B,) -> (B, 1, 1) so each sample's scale multiplies its whole action chunk.
        return c_skip[:, None, None], c_out[:, None, None], c_in[:, None, None]

    def encode(
        self,
        state: Mapping[str, Any],
        goal: Tensor,
        uncond: bool = False,
        sigma: Tensor | None = None,
    ) -> Any:
        """The inner network's encoder context; reuse it across denoising steps (only with
        ``use_ada_conditioning``: otherwise it depends on ``sigma``, which is then required)."""
        if getattr(self.inner_model, "use_ada_conditioning", True):
            return self.inner_model.encode(state, goal, uncond)
        return self.inner_model.encode(state, goal, uncond, sigma=sigma)

    def denoise_encoded(self, action: Tensor, sigma: Tensor, context: Any) -> Tensor:
        """The denoised action (B, T, A) from the noisy ``action`` and a precomputed context."""
        c_skip, c_out, c_in = self._broadcast_scalings(action, sigma)  # 3 x (B, 1, 1)
        pred = self.inner_model.decode(action * c_in, sigma, context)  # (B, T, A)
        return pred * c_out + action * c_skip  # (B, T, A)

    def forward(
        self,
        state: Mapping[str, Any],
        action: Tensor,
        goal: Tensor,
        sigma: Tensor,
        uncond: bool = False,
    ) -> Tensor:
        """The denoised action (B, T, A) from the noisy, unscaled ``action`` (B, T, A)."""
        c_skip, c_out, c_in = self._broadcast_scalings(action, sigma)  # 3 x (B, 1, 1)
        if uncond:
            pred = self.inner_model(state, action * c_in, goal, sigma, uncond=True)
        else:
            pred = self.inner_model(state, action * c_in, goal, sigma)  # (B, T, A)
        return pred * c_out + action * c_skip  # (B, T, A)
