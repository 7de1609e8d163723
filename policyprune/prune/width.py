"""Optional width stage: shrink the MLP hidden width of (kept) blocks with torch-pruning.

For every (up, down) ``nn.Linear`` pair an adapter lists in :meth:`Adapter.mlp_pairs`, hidden
unit j is scored by magnitude ``||up.weight[j]|| * ||down.weight[:, j]||`` and the lowest
``ratio`` of the units are removed from both layers (``torch_pruning.prune_linear_out_channels`` /
``prune_linear_in_channels``), so the block computes the same function of its remaining units and
stays runnable and exportable. It composes with depth pruning: run it after :func:`finalize`.

What it does not prune: attention. In ``nn.MultiheadAttention`` the heads live in one packed
``in_proj_weight`` and torch-pruning (1.6.x) treats head pruning of that module as a no-op, so
q/k/v/out widths are left unchanged; MoE experts with fused SwiGLU up-projections are not listed
by their adapter either.

Example:
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
    ...     cond_dim=10, n_layer=2, n_head=2, n_emb=32, obs_as_cond=True, causal_attn=True)
    >>> prune_mlp_width(m, ratio=0.5)
    {'decoder.layers.0': (128, 64), 'decoder.layers.1': (128, 64)}
    >>> m.decoder.layers[0].linear1.out_features
    64
"""

from __future__ import annotations

import torch
from torch import nn

from ..adapter import Adapter, get_adapter


def prune_mlp_width(
    policy: nn.Module,
    adapter: Adapter | str | None = None,
    ratio: float = 0.25,
    round_to: int = 8,
) -> dict[str, tuple[int, int]]:
    """Remove ``ratio`` of every listed MLP's hidden units in place; returns path -> (old, new).

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> prune_mlp_width(m, ratio=0.25)["decoder.layers.0"]
    (64, 48)
    """
    import torch_pruning as tp

    if not 0.0 <= ratio < 1.0:
        raise ValueError(f"ratio: expected a fraction in [0, 1), got {ratio}")
    if round_to < 1:
        raise ValueError(f"round_to: expected >= 1, got {round_to}")
    adapter = adapter if isinstance(adapter, Adapter) else get_adapter(adapter or policy)
    changed: dict[str, tuple[int, int]] = {}
    for group in adapter.block_groups(policy):
        for block in group.blocks:
            for up, down in adapter.mlp_pairs(policy, block):
                hidden = up.out_features
                if down.in_features != hidden:
                    raise ValueError(
                        f"{block.path}: MLP pair widths disagree (up.out_features={hidden}, "
                        f"down.in_features={down.in_features})"
                    )
                keep = max(round_to, int(round(hidden * (1 - ratio) / round_to)) * round_to)
                keep = min(keep, hidden)
                if keep == hidden:
                    continue
                with torch.no_grad():
                    importance = up.weight.norm(dim=1) * down.weight.norm(dim=0)  # (hidden,)
                drop = importance.argsort()[: hidden - keep].tolist()
                tp.prune_linear_out_channels(up, drop)
                tp.prune_linear_in_channels(down, drop)
                changed[block.path] = (hidden, keep)
    return changed
