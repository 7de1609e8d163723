"""FLOPs of one call, counted by ``torch.utils.flop_counter.FlopCounterMode``.

Convention: **GFLOPs = 2 x MACs / 1e9** (one multiply-accumulate is two FLOPs), which is what
FlopCounterMode counts for matmuls and convolutions; element-wise ops, norms and softmax are
not counted. Two settings make attention visible to the counter:

* the SDPA *math* backend (``sdpa_kernel(SDPBackend.MATH)``): the fused CPU/CUDA kernels have
  no FLOP formula here, the math path decomposes into counted matmuls;
* the ``nn.MultiheadAttention`` / ``nn.TransformerEncoderLayer`` fast path off: in inference it
  calls one fused op the counter cannot see into.

Example:
    >>> import torch
    >>> count_flops(torch.nn.Linear(8, 4), torch.zeros(3, 8)).flops  # 2 * 3 * 8 * 4
    192
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel
from torch.utils.flop_counter import FlopCounterMode

FLOPS_NOTE = "GFLOPs = 2 x MACs (FlopCounterMode; matmul/conv only, SDPA math backend)"


@dataclass(frozen=True)
class FlopCount:
    """FLOPs of one call (``2 x MACs``) and their split by aten op.

    >>> FlopCount(2_000_000).gflops, FlopCount(2_000_000).macs
    (0.002, 1000000)
    """

    flops: int
    by_op: dict[str, int] = field(default_factory=dict)

    @property
    def gflops(self) -> float:
        """``flops / 1e9``."""
        return self.flops / 1e9

    @property
    def macs(self) -> int:
        """Multiply-accumulates, ``flops / 2``."""
        return self.flops // 2


@contextlib.contextmanager
def countable_attention() -> Iterator[None]:
    """SDPA on the math backend and the MHA fast path off, restored on exit.

    >>> with countable_attention():
    ...     torch.backends.mha.get_fastpath_enabled()
    False
    """
    mha = getattr(torch.backends, "mha", None)
    fast = mha.get_fastpath_enabled() if mha is not None else None
    try:
        if mha is not None:
            mha.set_fastpath_enabled(False)
        with sdpa_kernel(SDPBackend.MATH):
            yield
    finally:
        if mha is not None:
            mha.set_fastpath_enabled(fast)


def count_flops(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> FlopCount:
    """FLOPs of ``fn(*args, **kwargs)`` (a module or any callable), under ``no_grad``.

    >>> q = k = v = torch.zeros(1, 2, 5, 4)  # (B, H, L, E)
    >>> count_flops(torch.nn.functional.scaled_dot_product_attention, q, k, v).flops  # 2 x 400
    800
    """
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), countable_attention(), counter:
        fn(*args, **kwargs)
    by_op = {str(op): int(n) for op, n in counter.get_flop_counts().get("Global", {}).items()}
    return FlopCount(int(counter.get_total_flops()), by_op)


__all__ = ["FLOPS_NOTE", "FlopCount", "count_flops", "countable_attention"]
