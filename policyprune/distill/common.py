"""What every distiller shares: DDP unwrapping, eval-mode calls of frozen networks, the process
rank, and seeds mixed from (seed, rank, call count) so that a resumed run redraws exactly.

Example:
    >>> from torch import nn
    >>> m = nn.Linear(1, 1).train()
    >>> with eval_mode(m):
    ...     m.training
    False
    >>> m.training, rank(), world_size()
    (True, 0, 1)
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn


def unwrap(module: nn.Module) -> nn.Module:
    """The module inside a ``DistributedDataParallel`` / ``DataParallel`` wrapper (or itself).

    >>> m = nn.Linear(1, 1)
    >>> unwrap(m) is m
    True
    """
    if isinstance(module, (nn.parallel.DistributedDataParallel, nn.DataParallel)):
        return module.module
    return module


@contextlib.contextmanager
def eval_mode(module: nn.Module) -> Iterator[None]:
    """Run the block with ``module`` in eval mode; its previous mode is restored after."""
    was = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was)


def rank() -> int:
    """This process's rank in the default process group (0 without one)."""
    dist = torch.distributed
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def world_size() -> int:
    """The default process group's size (1 without one)."""
    dist = torch.distributed
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def mix_seed(seed: int, rank: int, count: int, multipliers: tuple[int, int, int]) -> int:
    """A 63-bit seed for call ``count`` of process ``rank``: distinct streams per (seed, rank,
    call), so a run resumes from its call count alone. Each distiller passes its own odd
    ``multipliers``, so two distillers never share a stream.

    >>> mix_seed(0, 0, 1, (3, 5, 7)), mix_seed(0, 1, 1, (3, 5, 7))
    (7, 12)
    """
    a, b, c = multipliers
    return ((seed * a + rank * b + count * c) % (1 << 64)) % (1 << 63)


__all__ = ["eval_mode", "mix_seed", "rank", "unwrap", "world_size"]
