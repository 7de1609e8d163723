"""The generic fallback adapter for transformer policies no bundled adapter knows.

It finds the block containers of a model: an ``nn.ModuleList``/``nn.Sequential`` (which includes
``nn.TransformerEncoder.layers``/``nn.TransformerDecoder.layers``) of two or more children of one
class, each containing an attention module. Scores read every ``nn.Linear`` weight of a block
(``nn.MultiheadAttention`` packed q/k/v sliced apart). A denoiser call is ``policy(sample, t,
*cond.values())``; example inputs must be given, since shapes cannot be guessed from weights.

Example:
    >>> import torch
    >>> from torch import nn
    >>> class Tiny(nn.Module):
    ...     def __init__(self):
    ...         super().__init__()
    ...         layer = nn.TransformerEncoderLayer(16, 2, 32, batch_first=True)
    ...         self.blocks = nn.ModuleList([layer, nn.TransformerEncoderLayer(16, 2, 32, batch_first=True)])
    >>> [g.container for g in GenericAdapter().block_groups(Tiny())]
    ['blocks']
"""

from __future__ import annotations

from torch import Tensor, nn

from .adapter import (
    Adapter,
    Block,
    BlockGroup,
    Conditioning,
    DenoiserInputs,
    attention_matrices,
    get_submodule,
)


def _is_attention(module: nn.Module) -> bool:
    if isinstance(module, nn.MultiheadAttention):
        return True
    return "attn" in type(module).__name__.lower() or "attention" in type(module).__name__.lower()


def _has_attention(block: nn.Module) -> bool:
    return any(_is_attention(m) for m in block.modules())


def find_block_containers(policy: nn.Module) -> list[str]:
    """Module paths of containers of >= 2 same-class attention blocks, outermost first."""
    found: list[str] = []
    for path, module in policy.named_modules():
        if not isinstance(module, (nn.ModuleList, nn.Sequential)) or len(module) < 2:
            continue
        children = list(module)
        if len({type(c) for c in children}) != 1 or not all(_has_attention(c) for c in children):
            continue
        # A container nested inside an already found block belongs to that block.
        if any(path.startswith(f + ".") for f in found):
            continue
        found.append(path)
    return found


class GenericAdapter(Adapter):
    """Best-effort adapter: discovers block lists structurally (see module docstring)."""

    name = "generic"

    def match(self, policy: nn.Module) -> str | None:
        if not find_block_containers(policy):
            return (
                "found no nn.ModuleList/nn.Sequential of >= 2 same-class children "
                "that contain an attention module"
            )
        return None

    def block_groups(self, policy: nn.Module) -> list[BlockGroup]:
        groups = []
        for container in find_block_containers(policy):
            n = len(get_submodule(policy, container))
            blocks = tuple(Block(f"{container}.{i}", i) for i in range(n))
            groups.append(BlockGroup(container, container, blocks))
        return groups

    def score_matrices(self, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        module = get_submodule(policy, block.path)
        out: dict[str, Tensor] = {}
        for name, sub in module.named_modules():
            if _is_attention(sub) and isinstance(sub, nn.MultiheadAttention):
                out.update(attention_matrices(sub, name))
            elif isinstance(sub, nn.Linear) and not name.endswith("out_proj"):
                out[name] = sub.weight
        return out

    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        return policy(sample, t, *cond.values())

    def example_inputs(self, policy, batch=1, generator=None) -> DenoiserInputs:
        raise NotImplementedError(
            f"the generic adapter cannot infer the input shapes of {type(policy).__name__}; "
            "pass example inputs explicitly or write an adapter (docs/adapters.md)"
        )
