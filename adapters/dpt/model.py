"""DP-T: the transformer denoiser of Diffusion Policy, re-implemented for pruning and export.

:class:`TransformerForDiffusion` is an independent re-implementation of the DP-T denoiser from
real-stanford/diffusion_policy. It keeps the upstream constructor arguments, attribute names and
``state_dict`` layout (keys, order, shapes), so upstream checkpoints load with ``strict=True`` and
the structural DP-T adapter recognises both classes alike.

Three layouts, chosen by the constructor arguments exactly as upstream does:

- **decoder with observation condition** (``cond_dim > 0``): memory = [time token, obs tokens]
  encoded by a small MLP (``n_cond_layers == 0``) or an ``nn.TransformerEncoder``; the action
  tokens go through an ``nn.TransformerDecoder`` that cross-attends to it.
- **decoder with time only** (``cond_dim == 0`` and ``time_as_cond``): memory is the time token.
- **encoder only** (``cond_dim == 0`` and not ``time_as_cond``): a BERT-style
  ``nn.TransformerEncoder`` over [time token, action tokens]; ``encoder_only`` is True.

Example:
    >>> import torch
    >>> model = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
    ...     cond_dim=10, n_layer=2, n_head=4, n_emb=64, causal_attn=True, obs_as_cond=True)
    >>> model(torch.randn(3, 8, 2), 5, torch.randn(3, 2, 10)).shape
    torch.Size([3, 8, 2])
"""

from __future__ import annotations

import math
import numbers
import warnings
from typing import Any

import torch
from torch import Tensor, nn

from .._kwargs import records_init_kwargs

__all__ = ["SinusoidalPosEmb", "TransformerForDiffusion"]


# ---- argument checks ------------------------------------------------------------------------
def _check_int(name: str, value: Any, minimum: int) -> int:
    """``value`` as an ``int`` >= ``minimum``; bools are refused (``True`` is not a size)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(
            f"{name}: expected an int >= {minimum}, got {type(value).__name__} {value!r}"
        )
    if value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value}")
    return int(value)


def _check_prob(name: str, value: Any) -> float:
    """``value`` as a ``float`` in [0, 1] (a dropout probability)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name}: expected a float in [0, 1], got {type(value).__name__} {value!r}")
    if not 0.0 <= float(value) <= 1.0:
        raise ValueError(f"{name}: expected a float in [0, 1], got {value}")
    return float(value)


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name}: expected a bool, got {type(value).__name__} {value!r}")
    return value


def _additive_mask(allowed: Tensor) -> Tensor:
    """Boolean "may attend" matrix -> float mask of 0 (allowed) / -inf (blocked).

    ``nn.MultiheadAttention`` adds a float mask to the attention logits, so blocked pairs get -inf.
    """
    return torch.zeros(allowed.shape).masked_fill(~allowed, float("-inf"))


class SinusoidalPosEmb(nn.Module):
    """Sinusoidal embedding of a (B,) step tensor: ``[sin(t*f_0..f_{h-1}), cos(t*f_0..f_{h-1})]``.

    ``h = dim // 2`` frequencies ``f_i = 10000 ** (-i / (h - 1))``, from 1 down to 1e-4; the sine
    half comes first. Integer and continuous steps alike; computed in float32.

    >>> SinusoidalPosEmb(4)(torch.tensor([0.0]))
    tensor([[0., 0., 1., 1.]])
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        half = self.dim // 2
        # Same op order as upstream (exp of arange * -log(1e4)/(h-1)) so float32 results agree
        # bit for bit.
        freqs = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000.0) / (half - 1)))
        angles = t.to(freqs.dtype)[:, None] * freqs[None, :]  # (B, h)
        return torch.cat((angles.sin(), angles.cos()), dim=-1)  # (B, 2h)


@records_init_kwargs  # kept for Adapter.model_spec (self-describing saves)
class TransformerForDiffusion(nn.Module):
    """DP-T noise-prediction transformer: ``model(sample, timestep, cond) -> epsilon``.

    Args:
        input_dim: width of one sample step (action dim, or action+obs dim without obs cond).
        output_dim: width of one output step.
        horizon: number of sample steps T the position embedding covers.
        n_obs_steps: number of condition steps To; ``None`` means ``horizon``.
        cond_dim: width of one condition step; ``> 0`` turns observation conditioning on.
        n_layer: transformer blocks of the trunk (decoder, or encoder in encoder-only mode).
        n_head: attention heads; must divide ``n_emb``.
        n_emb: model width (even, >= 4, for the sinusoidal time embedding).
        p_drop_emb: dropout on the token + position embeddings.
        p_drop_attn: dropout inside the transformer layers.
        causal_attn: action token t sees action tokens <= t and condition tokens <= t + 1.
        time_as_cond: the time token goes into the condition memory (else it is prepended to the
            action tokens of an encoder-only trunk).
        obs_as_cond: kept for upstream compatibility. As upstream, the layout follows
            ``cond_dim > 0`` only; ``True`` with ``cond_dim == 0`` warns.
        n_cond_layers: ``0``: MLP condition encoder; ``> 0``: a transformer encoder of that depth.

    Deviation from upstream, on purpose: a Python ``float`` timestep is kept as a float
    (upstream truncates it to an integer); continuous-time distillation passes such steps.
    Integer steps give the same numbers as upstream.

    The trunk blocks live in ``decoder.layers`` (or ``encoder.layers`` when ``encoder_only``) and
    may be replaced by a shorter ``nn.ModuleList`` (depth pruning); ``forward`` follows the list.

    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=10, n_layer=3,
    ...     n_head=4, n_emb=64, causal_attn=True)
    >>> m.decoder.layers = nn.ModuleList([m.decoder.layers[0], m.decoder.layers[2]])
    >>> m.decoder.num_layers = 2
    >>> m(torch.zeros(1, 8, 2), torch.tensor([3]), torch.zeros(1, 2, 10)).shape
    torch.Size([1, 8, 2])
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int,
        horizon: int,
        n_obs_steps: int | None = None,
        cond_dim: int = 0,
        n_layer: int = 12,
        n_head: int = 12,
        n_emb: int = 768,
        p_drop_emb: float = 0.1,
        p_drop_attn: float = 0.1,
        causal_attn: bool = False,
        time_as_cond: bool = True,
        obs_as_cond: bool = False,
        n_cond_layers: int = 0,
    ) -> None:
        super().__init__()
        # Registered first so it is the first state_dict entry, as in upstream (its
        # ModuleAttrMixin uses this empty parameter to report the module's device and dtype).
        self._dummy_variable = nn.Parameter(torch.empty(0))

        input_dim = _check_int("input_dim", input_dim, 1)
        output_dim = _check_int("output_dim", output_dim, 1)
        horizon = _check_int("horizon", horizon, 1)
        n_obs_steps = horizon if n_obs_steps is None else _check_int("n_obs_steps", n_obs_steps, 1)
        cond_dim = _check_int("cond_dim", cond_dim, 0)
        n_layer = _check_int("n_layer", n_layer, 1)
        n_head = _check_int("n_head", n_head, 1)
        n_emb = _check_int("n_emb", n_emb, 4)
        if n_emb % 2:
            raise ValueError(f"n_emb: expected an even int (sin/cos time embedding), got {n_emb}")
        if n_emb % n_head:
            raise ValueError(f"n_emb: expected a multiple of n_head={n_head}, got {n_emb}")
        p_drop_emb = _check_prob("p_drop_emb", p_drop_emb)
        p_drop_attn = _check_prob("p_drop_attn", p_drop_attn)
        causal_attn = _check_bool("causal_attn", causal_attn)
        time_as_cond = _check_bool("time_as_cond", time_as_cond)
        obs_as_cond_arg = _check_bool("obs_as_cond", obs_as_cond)
        n_cond_layers = _check_int("n_cond_layers", n_cond_layers, 0)

        # Token counts. Upstream decides observation conditioning from cond_dim alone.
        obs_as_cond = cond_dim > 0
        if obs_as_cond_arg and not obs_as_cond:
            # obs_as_cond=False with cond_dim > 0 is upstream's own default usage: no warning.
            warnings.warn(
                "obs_as_cond=True ignored: as upstream, observation conditioning follows "
                "cond_dim > 0, and cond_dim is 0",
                stacklevel=2,
            )
        if obs_as_cond and not time_as_cond:
            raise ValueError(
                f"time_as_cond: expected True when cond_dim > 0 (cond_dim={cond_dim}), got False"
            )
        T = horizon if time_as_cond else horizon + 1  # trunk tokens (+1: time token, BERT mode)
        T_cond = (1 if time_as_cond else 0) + (n_obs_steps if obs_as_cond else 0)
        encoder_only = T_cond == 0

        # Registration order mirrors upstream, so the same seed gives the same initial weights.
        self.input_emb = nn.Linear(input_dim, n_emb)
        self.pos_emb = nn.Parameter(torch.zeros(1, T, n_emb))
        self.drop = nn.Dropout(p_drop_emb)
        self.time_emb = SinusoidalPosEmb(n_emb)
        self.cond_obs_emb: nn.Linear | None = nn.Linear(cond_dim, n_emb) if obs_as_cond else None

        self.cond_pos_emb: nn.Parameter | None
        self.decoder: nn.TransformerDecoder | None
        self.encoder: nn.Module
        if encoder_only:
            self.register_parameter("cond_pos_emb", None)
            self.encoder = self._transformer_encoder(n_emb, n_head, p_drop_attn, n_layer)
            self.decoder = None
        else:
            self.cond_pos_emb = nn.Parameter(torch.zeros(1, T_cond, n_emb))
            if n_cond_layers > 0:
                self.encoder = self._transformer_encoder(n_emb, n_head, p_drop_attn, n_cond_layers)
            else:
                self.encoder = nn.Sequential(
                    nn.Linear(n_emb, 4 * n_emb), nn.Mish(), nn.Linear(4 * n_emb, n_emb)
                )
            layer = nn.TransformerDecoderLayer(
                d_model=n_emb,
                nhead=n_head,
                dim_feedforward=4 * n_emb,
                dropout=p_drop_attn,
                activation="gelu",
                batch_first=True,
                norm_first=True,  # pre-norm: trains stably at depth
            )
            self.decoder = nn.TransformerDecoder(layer, num_layers=n_layer)

        # Float 0/-inf masks as buffers (state_dict entries, like upstream); None when unused.
        self.mask: Tensor | None
        self.memory_mask: Tensor | None
        if causal_attn:
            steps = torch.arange(T)
            self.register_buffer("mask", _additive_mask(steps[:, None] >= steps[None, :]))
            if time_as_cond and obs_as_cond:
                # Condition token s = 0 is the time step, s = k the k-th observation; action t
                # sees observations up to t, i.e. tokens s <= t + 1.
                cond_steps = torch.arange(T_cond)
                allowed = steps[:, None] >= cond_steps[None, :] - 1  # (T, T_cond)
                self.register_buffer("memory_mask", _additive_mask(allowed))
            else:
                self.register_buffer("memory_mask", None)
        else:
            self.register_buffer("mask", None)
            self.register_buffer("memory_mask", None)

        self.ln_f = nn.LayerNorm(n_emb)
        self.head = nn.Linear(n_emb, output_dim)

        # Constants (upstream names first).
        self.T = T
        self.T_cond = T_cond
        self.horizon = horizon
        self.time_as_cond = time_as_cond
        self.obs_as_cond = obs_as_cond
        self.encoder_only = encoder_only
        self.n_obs_steps = n_obs_steps
        self.input_dim = input_dim
        self.output_dim = output_dim
        self.cond_dim = cond_dim
        self.n_emb = n_emb
        self.n_head = n_head
        self.causal_attn = causal_attn
        self.n_cond_layers = n_cond_layers

        self.apply(self._init_weights)

    @staticmethod
    def _transformer_encoder(
        n_emb: int, n_head: int, p_drop: float, depth: int
    ) -> nn.TransformerEncoder:
        layer = nn.TransformerEncoderLayer(
            d_model=n_emb,
            nhead=n_head,
            dim_feedforward=4 * n_emb,
            dropout=p_drop,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        # Nested tensors are never used here (no padding masks; norm_first rules them out anyway);
        # turning them off only silences PyTorch's warning. Parameters are unchanged.
        return nn.TransformerEncoder(layer, num_layers=depth, enable_nested_tensor=False)

    def _init_weights(self, module: nn.Module) -> None:
        """Upstream's initial weights: N(0, 0.02) matrices and embeddings, zero biases, unit norms."""
        if isinstance(module, (nn.Linear, nn.Embedding)):  # out_proj is an nn.Linear too
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if isinstance(module, nn.Linear) and module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.MultiheadAttention):
            for name in ("in_proj_weight", "q_proj_weight", "k_proj_weight", "v_proj_weight"):
                weight = getattr(module, name)
                if weight is not None:
                    nn.init.normal_(weight, mean=0.0, std=0.02)
            for name in ("in_proj_bias", "bias_k", "bias_v"):
                bias = getattr(module, name)
                if bias is not None:
                    nn.init.zeros_(bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)
        elif module is self:
            nn.init.normal_(self.pos_emb, mean=0.0, std=0.02)
            # Upstream leaves cond_pos_emb at zero when there is no observation embedding.
            if self.cond_obs_emb is not None and self.cond_pos_emb is not None:
                nn.init.normal_(self.cond_pos_emb, mean=0.0, std=0.02)

    # ---- conveniences ------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self._dummy_variable.device

    @property
    def dtype(self) -> torch.dtype:
        return self._dummy_variable.dtype

    @property
    def n_layer(self) -> int:
        """Current trunk depth (follows pruning of ``decoder.layers`` / ``encoder.layers``)."""
        trunk = self.encoder if self.encoder_only else self.decoder
        return len(trunk.layers)

    def get_optim_groups(self, weight_decay: float = 1e-3) -> list[dict[str, Any]]:
        """Two AdamW groups: decayed Linear/attention matrices; everything else undecayed.

        Biases, LayerNorm/Embedding weights, position embeddings and ``_dummy_variable`` get no
        weight decay. Raises ``RuntimeError`` if some parameter falls in neither group.

        >>> m = TransformerForDiffusion(2, 2, horizon=4, cond_dim=3, n_layer=1, n_head=2, n_emb=8)
        >>> [g["weight_decay"] for g in m.get_optim_groups(0.1)]
        [0.1, 0.0]
        """
        decay: set[str] = set()
        no_decay = {"_dummy_variable", "pos_emb"}
        if self.cond_pos_emb is not None:
            no_decay.add("cond_pos_emb")
        for mod_name, mod in self.named_modules():
            for par_name, _ in mod.named_parameters(recurse=False):
                full = f"{mod_name}.{par_name}" if mod_name else par_name
                if par_name.endswith("bias") or par_name.startswith("bias"):
                    no_decay.add(full)  # includes MultiheadAttention's bias_k / bias_v
                elif par_name.endswith("weight"):
                    if isinstance(mod, (nn.Linear, nn.MultiheadAttention)):
                        decay.add(full)
                    elif isinstance(mod, (nn.LayerNorm, nn.Embedding)):
                        no_decay.add(full)
        params = dict(self.named_parameters())
        both = decay & no_decay
        missing = params.keys() - (decay | no_decay)
        if both or missing:
            raise RuntimeError(
                f"get_optim_groups: parameters in both groups {sorted(both)}, "
                f"in neither {sorted(missing)}"
            )
        return [
            {"params": [params[n] for n in sorted(decay)], "weight_decay": weight_decay},
            {"params": [params[n] for n in sorted(no_decay)], "weight_decay": 0.0},
        ]

    def configure_optimizers(
        self,
        learning_rate: float = 1e-4,
        weight_decay: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.95),
    ) -> torch.optim.AdamW:
        """AdamW over :meth:`get_optim_groups` (upstream's defaults)."""
        return torch.optim.AdamW(
            self.get_optim_groups(weight_decay=weight_decay), lr=learning_rate, betas=betas
        )

    # ---- forward -----------------------------------------------------------------------
    def _time_steps(self, timestep: Tensor | float, batch: int, device: torch.device) -> Tensor:
        """Scalar / 0-d / (1,) / (B,) step -> (B,) tensor on ``device`` (int or float kept)."""
        if isinstance(timestep, Tensor):
            if timestep.dtype == torch.bool or timestep.is_complex():
                raise TypeError(f"timestep: expected an int or float tensor, got {timestep.dtype}")
            if timestep.ndim == 0:
                timestep = timestep[None]  # (1,)
            elif timestep.ndim != 1 or timestep.shape[0] not in (1, batch):
                raise ValueError(
                    f"timestep: expected a scalar, shape () , (1,) or ({batch},), "
                    f"got {tuple(timestep.shape)}"
                )
            timestep = timestep.to(device)
        elif isinstance(timestep, bool) or not isinstance(timestep, numbers.Real):
            raise TypeError(
                f"timestep: expected an int, float or tensor, got {type(timestep).__name__}"
            )
        elif isinstance(timestep, numbers.Integral):
            timestep = torch.tensor([int(timestep)], dtype=torch.long, device=device)
        else:
            timestep = torch.tensor([float(timestep)], dtype=torch.float32, device=device)
        # expand (not repeat): a view, and it exports to ONNX / Core ML as a plain broadcast.
        return timestep.expand(batch)  # (B,)

    def _check_inputs(self, sample: Tensor, cond: Tensor | None) -> None:
        """Cheap static-shape checks (export-friendly: no data-dependent branches)."""
        max_t = self.horizon
        if not isinstance(sample, Tensor):
            raise TypeError(f"sample: expected a tensor, got {type(sample).__name__}")
        if not sample.is_floating_point():
            raise TypeError(f"sample: expected a floating-point tensor, got {sample.dtype}")
        if (
            sample.ndim != 3
            or sample.shape[-1] != self.input_dim
            or not (1 <= sample.shape[1] <= max_t)
        ):
            raise ValueError(
                f"sample: expected shape (B, T<={max_t}, {self.input_dim}), "
                f"got {tuple(sample.shape)}"
            )
        if not self.obs_as_cond:
            if cond is not None:
                raise ValueError(
                    "cond: expected None (this model has cond_dim=0, no observation condition), "
                    f"got a tensor of shape {tuple(cond.shape)}"
                )
            return
        if not isinstance(cond, Tensor):
            raise TypeError(
                f"cond: expected a tensor of shape (B, {self.n_obs_steps}, {self.cond_dim}), "
                f"got {type(cond).__name__}"
            )
        if (
            cond.ndim != 3
            or cond.shape[0] != sample.shape[0]
            or cond.shape[-1] != self.cond_dim
            or not 1 <= cond.shape[1] <= self.n_obs_steps
        ):
            raise ValueError(
                f"cond: expected shape ({sample.shape[0]}, To<={self.n_obs_steps}, "
                f"{self.cond_dim}) (B from sample), got {tuple(cond.shape)}"
            )

    @staticmethod
    def _run_stack(stack: nn.Module, *args: Any, **kwargs: Any) -> Tensor:
        # nn.TransformerEncoder/Decoder index layers[0] in forward; a stack pruned to zero
        # blocks is the identity on its input.
        if len(stack.layers) == 0:
            out = args[0] if args else next(iter(kwargs.values()))
            return out if stack.norm is None else stack.norm(out)
        return stack(*args, **kwargs)

    def forward(
        self,
        sample: Tensor,
        timestep: Tensor | float,
        cond: Tensor | None = None,
    ) -> Tensor:
        """Predict the noise of ``sample``.

        Args:
            sample: (B, T, input_dim) noisy action chunk, T <= horizon.
            timestep: diffusion step: Python int/float, 0-d tensor or (B,) tensor (int or float).
            cond: (B, To, cond_dim) observation features, To <= n_obs_steps; ``None`` when
                ``cond_dim == 0``.

        Returns:
            (B, T, output_dim) prediction.
        """
        self._check_inputs(sample, cond)
        batch, t = sample.shape[0], sample.shape[1]
        steps = self._time_steps(timestep, batch, sample.device)  # (B,)
        x = self.input_emb(sample)  # (B, T, D)
        time_tok = self.time_emb(steps).to(x.dtype).unsqueeze(1)  # (B, 1, D)

        if self.encoder_only:
            mask = None if self.mask is None else self.mask[: t + 1, : t + 1]
            tokens = torch.cat([time_tok, x], dim=1)  # (B, 1+T, D)
            h = self.drop(tokens + self.pos_emb[:, : t + 1, :])  # (B, 1+T, D)
            h = self._run_stack(self.encoder, h, mask=mask, is_causal=mask is not None)
            h = h[:, 1:, :]  # (B, T, D): drop the time token
        else:
            memory = time_tok  # (B, 1, D)
            if self.obs_as_cond:
                memory = torch.cat([memory, self.cond_obs_emb(cond)], dim=1)  # (B, 1+To, D)
            s = memory.shape[1]
            memory = self.drop(memory + self.cond_pos_emb[:, :s, :])  # (B, S, D)
            if isinstance(self.encoder, nn.TransformerEncoder):
                memory = self._run_stack(self.encoder, memory)  # (B, S, D)
            else:
                memory = self.encoder(memory)  # (B, S, D)
            h = self.drop(x + self.pos_emb[:, :t, :])  # (B, T, D)
            # Slicing keeps masks valid for T < horizon / To < n_obs_steps (upstream would fail
            # there with causal masks); the hint tgt_is_causal avoids PyTorch comparing the mask
            # against a fresh causal one, a data-dependent check that torch.export cannot trace.
            tgt_mask = None if self.mask is None else self.mask[:t, :t]
            mem_mask = None if self.memory_mask is None else self.memory_mask[:t, :s]
            h = self._run_stack(
                self.decoder,
                h,
                memory,
                tgt_mask=tgt_mask,
                memory_mask=mem_mask,
                tgt_is_causal=tgt_mask is not None,
            )  # (B, T, D)

        return self.head(self.ln_f(h))  # (B, T, output_dim)
