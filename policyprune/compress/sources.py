"""Checkpoint readers: a trained policy's file + its demonstrations -> what :func:`compress` needs.

Generic code knows no file format: a family registers a reader (:func:`register_reader`) for
the checkpoints it can open (the bundled DP-T family: Diffusion Policy workspace ``.ckpt``
files, :mod:`policyprune.adapters.dpt.checkpoint`), and :func:`read_source` asks every registered
reader, after loading the bundled families through their entry points.

Example:
    >>> from pathlib import Path
    >>> read_source(Path("policy.unknown"), Path("demo.zarr"))
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: checkpoint: expected a file one of the registered readers \
opens (diffusion-policy-workspace: a Diffusion Policy workspace .ckpt), got 'policy.unknown'
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from ..errors import InvalidValue


@dataclass
class Source:
    """A teacher ready to compress: the network, its schedule, training and held-out windows
    (``len`` + ``batch(index)``), the action un-normaliser, and a one-line description."""

    teacher: nn.Module
    schedule: Any
    windows: Any
    val_windows: Any
    unnormalize_action: Callable[[Tensor], Tensor] | None
    description: str
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Reader:
    """``accepts(path)`` -> bool; ``read(path, data, obs_keys)`` -> :class:`Source`;
    ``policy(path)`` -> ``(network, schedule)`` without data (``analyze`` / ``export``)."""

    name: str
    what: str
    accepts: Callable[[Path], bool]
    read: Callable[[Path, Path, str | None], Source]
    policy: Callable[[Path], tuple[nn.Module, Any]] | None = None


_READERS: dict[str, Reader] = {}


def register_reader(reader: Reader) -> None:
    """Add (or replace, by name) a checkpoint reader."""
    _READERS[reader.name] = reader


def readers() -> list[Reader]:
    """Every registered reader (the bundled families' included)."""
    from ..adapter import available_adapters

    available_adapters()  # imports the bundled families, which register their readers
    return list(_READERS.values())


def _reader(path: Path, need_policy: bool = False) -> Reader:
    found = readers()
    for r in found:
        if r.accepts(Path(path)) and (r.policy is not None or not need_policy):
            return r
    names = ", ".join(f"{r.name}: {r.what}" for r in found) or "none registered"
    raise InvalidValue(
        "checkpoint", f"a file one of the registered readers opens ({names})", repr(str(path))
    )


def read_policy(path: Path) -> tuple[nn.Module, Any]:
    """``(network, schedule)`` of a checkpoint file, through the reader that accepts it."""
    reader = _reader(Path(path), need_policy=True)
    assert reader.policy is not None
    return reader.policy(Path(path))


def read_source(path: Path, data: Path, obs_keys: str | None = None) -> Source:
    """The first registered reader that accepts ``path`` reads it with ``data``."""
    return _reader(Path(path)).read(Path(path), Path(data), obs_keys)


__all__ = ["Reader", "Source", "read_policy", "read_source", "readers", "register_reader"]
