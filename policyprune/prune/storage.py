"""Pruned models on disk: ``model.safetensors`` + ``prune.json`` (no pickle), rebuilt from an
unpruned model of the same architecture.

Example:
    >>> # save_pruned(pruned, result, "pruned-dpt"); load_pruned(fresh_model, "pruned-dpt")
"""

from __future__ import annotations

import os
from pathlib import Path

from torch import nn

from ..atomic import atomic_path
from .result import PruneResult
from .surgery import apply_prune


def save_pruned(model: nn.Module, result: PruneResult, directory: str | os.PathLike) -> Path:
    """Write ``model.safetensors`` and ``prune.json`` into ``directory`` (created if missing),
    each atomically (temp file + rename), so an interrupted save leaves the old files intact.

    >>> # save_pruned(pruned, result, "pruned-dpt")  -> pruned-dpt/{model.safetensors,prune.json}
    """
    from safetensors.torch import save_file

    out = Path(directory)
    if not out.parent.exists():
        raise ValueError(f"directory: parent {out.parent} does not exist")
    out.mkdir(exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    with atomic_path(out / "model.safetensors", "model file") as tmp:
        save_file(state, str(tmp))
    with atomic_path(out / "prune.json", "prune result") as tmp:
        tmp.write_text(result.to_json())
    return out


def load_pruned(unpruned: nn.Module, directory: str | os.PathLike) -> tuple[nn.Module, PruneResult]:
    """Rebuild a pruned model from an unpruned one of the same architecture + a saved directory.

    ``unpruned`` is cut in place and loaded strictly from ``model.safetensors``.

    >>> # pruned, result = load_pruned(TransformerForDiffusion(**same_kwargs), "pruned-dpt")
    """
    from safetensors.torch import load_file

    src = Path(directory)
    for name in ("model.safetensors", "prune.json"):
        if not (src / name).is_file():
            raise ValueError(f"directory {src}: expected file {name!r}, not found")
    result = PruneResult.from_json((src / "prune.json").read_text())
    apply_prune(unpruned, result)
    unpruned.load_state_dict(load_file(str(src / "model.safetensors")), strict=True)
    return unpruned, result


__all__ = ["load_pruned", "save_pruned"]
