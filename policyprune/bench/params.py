"""Parameter counts: a module's total, the parameters one call reads, and MoE's active ones.

"Reads" is exact rather than structural: a ``TorchFunctionMode`` records every parameter that
reaches a torch function during one call, so a component's count is what its computation
uses (an observation encoder's count excludes the denoiser even when both live in one module).

The MoE hook: an adapter (or a component) may define ``active_parameters(policy) -> int | None``,
the parameters one token uses when only ``top_k`` experts run; it is reported beside the total.

Example:
    >>> import torch
    >>> from torch import nn
    >>> m = nn.Sequential(nn.Linear(4, 3), nn.Linear(3, 2))
    >>> count_params(m).total, params_read(lambda: m[0](torch.zeros(1, 4)), m)
    (23, 15)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

from ..prune import count_parameters


@dataclass(frozen=True)
class ParamCount:
    """``total`` parameters and, when known, the ``active`` ones (MoE: per token).

    >>> ParamCount(8_975_362).millions
    8.975362
    """

    total: int
    active: int | None = None

    @property
    def millions(self) -> float:
        """``total`` in millions (the paper's unit)."""
        return self.total / 1e6


def count_params(
    module: nn.Module, active: Callable[[nn.Module], int | None] | None = None
) -> ParamCount:
    """Total parameters of ``module`` (shared ones once) and ``active(module)`` if given.

    >>> count_params(nn.Linear(2, 2), active=lambda m: 4)
    ParamCount(total=6, active=4)
    """
    return ParamCount(count_parameters(module), None if active is None else active(module))


class _ParamRecorder(TorchFunctionMode):
    def __init__(self, params: dict[int, nn.Parameter]) -> None:
        super().__init__()
        self.params = params
        self.seen: dict[int, int] = {}

    def __torch_function__(self, func, types, args=(), kwargs=None):
        leaves, _ = tree_flatten((args, kwargs or {}))
        for x in leaves:
            if id(x) in self.params:
                self.seen[id(x)] = x.numel()
        return func(*args, **(kwargs or {}))


def params_read(fn: Callable[[], Any], root: nn.Module) -> int:
    """Number of ``root``'s parameters that ``fn()`` passes to torch functions.

    >>> lin = nn.Linear(3, 3, bias=False)
    >>> params_read(lambda: lin(torch.zeros(1, 3)), lin)
    9
    """
    params = {id(p): p for p in root.parameters()}
    recorder = _ParamRecorder(params)
    with torch.no_grad(), recorder:
        fn()
    return sum(recorder.seen.values())


def __getattr__(name: str) -> Any:
    # ``active_hook`` was unused once Adapter.active_parameters became part of the contract.
    if name == "active_hook":
        import warnings

        warnings.warn(
            "policyprune.bench.params.active_hook is deprecated (unused); call "
            "adapter.active_parameters(policy) instead",
            DeprecationWarning,
            stacklevel=2,
        )
        return lambda obj: getattr(obj, "active_parameters", None)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ParamCount", "count_params", "params_read"]
