"""The DP-T adapter: Diffusion Policy's ``TransformerForDiffusion``, ours or upstream's.

Matching is structural (``input_emb``/``pos_emb``/``head`` and a ``torch.nn`` transformer decoder
or encoder), so an instance of real-stanford/diffusion_policy's class matches without importing
that project.

Block groups, in forward order:
    ``encoder``  ``encoder.layers`` when the condition encoder is a transformer
                 (``n_cond_layers > 0``) or the model is encoder-only;
    ``decoder``  ``decoder.layers``.

Scored matrices per block: self-attention q/k/v (rows of the packed ``in_proj_weight``),
cross-attention q/k/v (decoder), ``linear1`` and ``linear2``.

Example:
    >>> from policyprune.adapters.dpt import TransformerForDiffusion, DPTAdapter
    >>> m = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
    ...     cond_dim=10, n_layer=2, n_head=2, n_emb=32, obs_as_cond=True, causal_attn=True)
    >>> sorted(DPTAdapter().score_matrices(m, DPTAdapter().block_groups(m)[0].blocks[0]))[:3]
    ['linear1', 'linear2', 'multihead_attn.k']
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor, nn

from policyprune.adapter import (
    Adapter,
    Block,
    BlockGroup,
    Conditioning,
    DenoiserInputs,
    as_time_tensor,
    attention_matrices,
    get_submodule,
)

NUM_TRAIN_TIMESTEPS = 100  # Diffusion Policy's DDPM teachers use 100 steps.


def _layers_of(module: Any, layer_type: type) -> nn.ModuleList | None:
    layers = getattr(module, "layers", None)
    if (
        isinstance(layers, nn.ModuleList)
        and len(layers)
        and all(isinstance(b, layer_type) for b in layers)
    ):
        return layers
    return None


class DPTAdapter(Adapter):
    """Adapter for DP-T (``TransformerForDiffusion``); conditioning is ``{"cond": (B, To, Dc)}``."""

    name = "dpt"
    time_kind = "discrete"

    def match(self, policy: nn.Module) -> str | None:
        for attr, kind in (("input_emb", nn.Linear), ("head", nn.Linear), ("ln_f", nn.LayerNorm)):
            if not isinstance(getattr(policy, attr, None), kind):
                return f"no `{attr}` of type {kind.__name__}"
        pos = getattr(policy, "pos_emb", None)
        if not isinstance(pos, nn.Parameter) or pos.ndim != 3:
            return "no `pos_emb` parameter of shape (1, T, D)"
        if getattr(policy, "time_emb", None) is None:
            return "no `time_emb` module"
        has_dec = _layers_of(getattr(policy, "decoder", None), nn.TransformerDecoderLayer)
        has_enc = _layers_of(getattr(policy, "encoder", None), nn.TransformerEncoderLayer)
        if has_dec is None and not (getattr(policy, "encoder_only", False) and has_enc is not None):
            return "no `decoder.layers` of nn.TransformerDecoderLayer (nor an encoder-only model)"
        return None

    def block_groups(self, policy: nn.Module) -> list[BlockGroup]:
        groups = []
        for name, layer_type in (
            ("encoder", nn.TransformerEncoderLayer),
            ("decoder", nn.TransformerDecoderLayer),
        ):
            layers = _layers_of(getattr(policy, name, None), layer_type)
            if layers is not None:
                container = f"{name}.layers"
                blocks = tuple(Block(f"{container}.{i}", i) for i in range(len(layers)))
                groups.append(BlockGroup(name, container, blocks))
        return groups

    def score_matrices(self, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        layer = get_submodule(policy, block.path)
        out = attention_matrices(layer.self_attn, "self_attn")
        if isinstance(getattr(layer, "multihead_attn", None), nn.MultiheadAttention):
            out.update(attention_matrices(layer.multihead_attn, "multihead_attn"))
        out["linear1"] = layer.linear1.weight  # (F, D)
        out["linear2"] = layer.linear2.weight  # (D, F)
        return out

    def mlp_pairs(self, policy: nn.Module, block: Block) -> list[tuple[nn.Linear, nn.Linear]]:
        layer = get_submodule(policy, block.path)
        return [(layer.linear1, layer.linear2)]

    # ---- shapes read off the module, so upstream instances work too ---------------------------
    @staticmethod
    def horizon(policy: nn.Module) -> int:
        """Action-chunk length T: ``policy.horizon`` (upstream and ours store it), else read
        off ``pos_emb`` (1, T', D), whose T' is T + 1 in the encoder-only layout
        (``time_as_cond=False``: the time token is the trunk's first token).

        >>> from policyprune.adapters.dpt import TransformerForDiffusion
        >>> m = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
        ...     cond_dim=0, n_layer=1, n_head=2, n_emb=16, time_as_cond=False)
        >>> DPTAdapter.horizon(m), tuple(m.pos_emb.shape)
        (8, (1, 9, 16))
        """
        stored = getattr(policy, "horizon", None)
        if isinstance(stored, int) and not isinstance(stored, bool) and stored >= 1:
            return stored
        tokens = int(policy.pos_emb.shape[1])
        return tokens - (0 if getattr(policy, "time_as_cond", True) else 1)

    @staticmethod
    def uses_cond(policy: nn.Module) -> bool:
        """True when observations enter as condition tokens (``obs_as_cond``)."""
        return isinstance(getattr(policy, "cond_obs_emb", None), nn.Linear)

    @staticmethod
    def n_obs_steps(policy: nn.Module) -> int:
        """Number of observation tokens (``cond_pos_emb`` holds them plus the time token)."""
        t_cond = int(policy.cond_pos_emb.shape[1])
        return t_cond - int(bool(getattr(policy, "time_as_cond", True)))

    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        if self.uses_cond(policy):
            if "cond" not in cond:
                raise ValueError(f"cond: expected a dict with key 'cond', got keys {sorted(cond)}")
            return policy(sample, t, cond["cond"])  # (B, T, Da)
        return policy(sample, t)  # (B, T, Da)

    def example_inputs(
        self, policy: nn.Module, batch: int = 1, generator: torch.Generator | None = None
    ) -> DenoiserInputs:
        device = policy.pos_emb.device
        input_dim = policy.input_emb.in_features
        sample = torch.randn(batch, self.horizon(policy), input_dim, generator=generator)
        t = torch.randint(0, NUM_TRAIN_TIMESTEPS, (batch,), generator=generator)
        cond: Conditioning = {}
        if self.uses_cond(policy):
            cond_dim = policy.cond_obs_emb.in_features
            cond["cond"] = torch.randn(
                batch, self.n_obs_steps(policy), cond_dim, generator=generator
            ).to(device)
        return DenoiserInputs(sample.to(device), as_time_tensor(t, batch, device), cond)

    def presets(self) -> dict[str, Callable[..., Any]]:
        """Built-in paper-config models for ``policyprune analyze`` (random weights)."""
        from .presets import PRESETS

        return PRESETS

    def model_spec(
        self, policy: nn.Module, depth: Mapping[str, int] | None = None
    ) -> dict[str, Any] | None:
        """``{"class": "TransformerForDiffusion", "kwargs": {...}}`` for our reference class
        (its recorded constructor arguments, the depth from ``depth``); ``None`` for other
        classes (upstream's, subclasses).

        >>> from policyprune.adapters.dpt import TransformerForDiffusion
        >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
        ...     n_head=2, n_emb=16, causal_attn=True)
        >>> spec = DPTAdapter().model_spec(m, {"decoder": 4})
        >>> spec["kwargs"]["n_layer"], len(DPTAdapter().build_model(spec).decoder.layers)
        (4, 4)
        """
        # absolute imports: the class identity check must see the installed module's class
        from policyprune.adapters._kwargs import init_kwargs, json_ready, with_depth
        from policyprune.adapters.dpt.model import TransformerForDiffusion

        kwargs = init_kwargs(policy, TransformerForDiffusion)
        if kwargs is None:
            return None
        # encoder-only: the trunk is the encoder (n_layer); else a transformer condition
        # encoder has n_cond_layers blocks.
        names = {"decoder": "n_layer"}
        names["encoder"] = "n_layer" if policy.encoder_only else "n_cond_layers"
        kwargs = with_depth(kwargs, depth, names, self.name)
        return {"class": "TransformerForDiffusion", "kwargs": json_ready(kwargs, "model spec")}

    def build_model(self, spec: Mapping[str, Any]) -> nn.Module:
        """``TransformerForDiffusion(**spec["kwargs"])`` (see :meth:`model_spec`)."""
        from policyprune.adapters._kwargs import spec_kwargs
        from policyprune.adapters.dpt.model import TransformerForDiffusion

        return TransformerForDiffusion(**spec_kwargs(spec, TransformerForDiffusion))
