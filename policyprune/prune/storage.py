"""Pruned models on disk: ``model.safetensors`` + ``prune.json`` (no pickle), rebuilt from an
unpruned model of the same architecture.

The directory is written as a whole (:func:`policyprune.atomic.atomic_dir`): after a kill at
any moment the next load sees the previous save or the new one, never a mix. ``prune.json``
(format version 2) holds ``digest``, the sha256 of ``model.safetensors``, and the weights file
holds a copy of ``kept`` in its metadata: :func:`load_pruned` refuses weights of another save and
a hand-edited ``kept``. Version-1 directories (no digest) still load, unchecked as before.

Example:
    >>> import tempfile
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune import PruneConfig, finalize, insert_gates
    >>> make = lambda: TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4,
    ...     n_layer=4, n_head=2, n_emb=16, causal_attn=True)
    >>> m = make(); _ = insert_gates(m, PruneConfig(scheme="1:2"))
    >>> pruned, result = finalize(m)
    >>> out = save_pruned(pruned, result, tempfile.mkdtemp() + "/runs/pruned")  # parents made
    >>> loaded, again = load_pruned(make(), out)
    >>> again.kept == result.kept, len(loaded.decoder.layers)
    (True, 2)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import struct
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from ..adapter import Adapter
from ..atomic import atomic_dir, check_output_path, reading
from ..errors import CorruptArtifact, InvalidValue, ValidationError, WriteFailed, check_type
from .result import FORMAT_VERSION, PruneResult
from .surgery import apply_prune, resolve_adapter

WEIGHTS, RESULT = "model.safetensors", "prune.json"
_KEPT_KEY = "policyprune.kept"
#: files of the previous per-file atomic writes that a killed save could leave in the folder
_LEGACY_TEMP = re.compile(r"^\.(model|prune)\..*\.tmp(\.safetensors|\.json)?$|^\.tmp\w+$")
_RESAVE = "save the model again with save_pruned (or restore the directory from a backup)"


def _digest(blob: bytes) -> str:
    return "sha256:" + hashlib.sha256(blob).hexdigest()


def _check_depth(model: nn.Module, result: PruneResult, adapter: Adapter | str | None) -> None:
    # A mismatch only surfaced at load before (issue #17 item 13): check it at save.
    found = resolve_adapter(model, result.adapter, adapter)
    groups = {g.name: len(g) for g in found.block_groups(model)}
    for name, keep in result.kept.items():
        if name not in groups:
            raise InvalidValue(
                "model", f"a model with block group {name!r} (from the result)", sorted(groups)
            )
        if groups[name] != len(keep):
            raise InvalidValue(
                "model",
                f"the pruned model: {len(keep)} blocks in {name!r} as the result keeps",
                f"{groups[name]} blocks",
                "pass the model finalize() returned, not the unpruned one",
            )


def _check_target(out: Path) -> None:
    # The directory is replaced as a whole: never delete files save_pruned did not write.
    if out.exists() and not out.is_dir():
        raise InvalidValue("directory", "a directory (or a new path)", f"the file {out}")
    if out.is_dir():
        other = sorted(
            p.name
            for p in out.iterdir()
            if p.name not in (WEIGHTS, RESULT) and not _LEGACY_TEMP.match(p.name)
        )
        if other:
            raise InvalidValue(
                "directory",
                "a new directory or one written by save_pruned",
                f"{out} holding other files {other[:5]}",
                "save the pruned model into its own directory",
            )


def save_pruned(
    model: nn.Module,
    result: PruneResult,
    directory: str | os.PathLike,
    *,
    adapter: Adapter | str | None = None,
) -> Path:
    """Write ``model.safetensors`` and ``prune.json`` into ``directory``, atomically as a whole.

    Missing parent directories are created. ``model`` must be the pruned model (its depth is
    checked against ``result``); an existing ``directory`` must hold only a previous save. On
    failure (e.g. a full disk, :class:`~policyprune.errors.WriteFailed`) nothing is changed.
    ``adapter``: the one that pruned the model, when it is not a registered family. Returns the
    directory.

    >>> import tempfile
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune import PruneConfig, finalize, insert_gates
    >>> make = lambda: TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4,
    ...     n_layer=2, n_head=2, n_emb=16, causal_attn=True)
    >>> m = make(); _ = insert_gates(m, PruneConfig(scheme="1:2"))
    >>> pruned, result = finalize(m)
    >>> out = save_pruned(pruned, result, tempfile.mkdtemp() + "/pruned-dpt")
    >>> sorted(p.name for p in Path(out).iterdir())
    ['model.safetensors', 'prune.json']
    """
    from safetensors import SafetensorError
    from safetensors.torch import save

    check_type("model", model, nn.Module, "the pruned nn.Module")
    check_type("result", result, PruneResult, "the PruneResult of finalize()")
    out = check_output_path(directory, "directory")
    _check_depth(model, result, adapter)
    _check_target(out)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    metadata = {"format": "pt", _KEPT_KEY: json.dumps(result.kept, sort_keys=True)}
    try:
        blob = save(state, metadata=metadata)
    except SafetensorError as err:  # shared / non-contiguous storage the format cannot hold
        raise InvalidValue("model", "tensors safetensors can store", str(err)) from None
    stored = dataclasses.replace(result, digest=_digest(blob), version=FORMAT_VERSION)
    try:
        with atomic_dir(out, "pruned model directory") as tmp:
            (tmp / WEIGHTS).write_bytes(blob)
            (tmp / RESULT).write_text(stored.to_json())
    except WriteFailed:
        raise
    except OSError as err:  # anything else the OS refused: say what stayed as it was
        raise WriteFailed(out, err, f"nothing was changed ({out} holds the previous save)") from err
    return out


def _read_result(path: Path, text: bytes) -> PruneResult:
    try:
        return PruneResult.from_json(text.decode("utf-8"))
    except UnicodeDecodeError:
        problem = "not text (binary data where the JSON belongs)"
    except ValidationError as err:
        problem = f"not a valid prune result ({err})"
    except (TypeError, ValueError) as err:  # a field of the wrong shape inside the JSON
        problem = f"not a valid prune result ({type(err).__name__}: {err})"
    raise CorruptArtifact(path, problem, _RESAVE)


def _read_weights(path: Path, blob: bytes) -> tuple[dict[str, Tensor], dict[str, str]]:
    from safetensors import SafetensorError
    from safetensors.torch import load

    # A safetensors file is an 8-byte little-endian header size, then the JSON header ("{").
    # Only a file that is not one is classified: its size's low byte may well be 0x80 or "P".
    if blob[8:9] != b"{" and (blob[:2] == b"PK" or blob[:1] == b"\x80"):
        # torch.save writes a zip (PK...) or a raw pickle (0x80 <protocol>): never unpickled here.
        raise CorruptArtifact(
            path,
            "a pickle / torch.save file, not safetensors (policyprune never unpickles files)",
            "convert it: safetensors.torch.save_file(torch.load(f, weights_only=True), path)",
        )
    try:
        state = load(blob)
        (size,) = struct.unpack("<Q", blob[:8])
        meta = json.loads(blob[8 : 8 + size]).get("__metadata__") or {}
    except (SafetensorError, ValueError, struct.error) as err:
        raise CorruptArtifact(
            path, f"not a readable safetensors file ({len(blob)} bytes: {err})", _RESAVE
        ) from None
    return state, meta


def load_pruned(
    unpruned: nn.Module,
    directory: str | os.PathLike,
    *,
    adapter: Adapter | str | None = None,
) -> tuple[nn.Module, PruneResult]:
    """Rebuild a pruned model from an unpruned one of the same architecture + a saved directory.

    ``unpruned`` is cut in place and loaded strictly from ``model.safetensors``. Checked first
    (nothing is cut when they fail): both files readable, the weights' digest equals the one in
    ``prune.json`` (version 2), ``kept`` equals the one the weights were saved with. Any problem
    is a :class:`~policyprune.errors.CorruptArtifact` (a ``ValueError``) naming the file, or an
    :class:`~policyprune.errors.InvalidValue` when ``unpruned`` is not the saved architecture.
    ``adapter``: as for :func:`save_pruned`.

    >>> import tempfile
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune import PruneConfig, finalize, insert_gates
    >>> make = lambda: TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4,
    ...     n_layer=2, n_head=2, n_emb=16, causal_attn=True)
    >>> m = make(); _ = insert_gates(m, PruneConfig(scheme="1:2"))
    >>> pruned, result = finalize(m)
    >>> out = save_pruned(pruned, result, tempfile.mkdtemp() + "/pruned-dpt")
    >>> loaded, again = load_pruned(make(), out)  # an unpruned model of the same kwargs
    >>> again.kept == result.kept, len(loaded.decoder.layers)
    (True, 1)
    """
    check_type("unpruned", unpruned, nn.Module, "a fresh, unpruned nn.Module")
    # reading(): repairs a killed save first, and no save swaps the folder between the reads
    with reading(directory) as src:
        if not src.is_dir():
            raise FileNotFoundError(f"pruned model directory {src}: not found (not a directory)")
        blobs: dict[str, bytes] = {}
        for name in (WEIGHTS, RESULT):
            if not (src / name).is_file():
                raise CorruptArtifact(
                    src / name,
                    f"expected file {name!r}, not found",
                    "pass a directory written by save_pruned",
                )
            blobs[name] = (src / name).read_bytes()
    result = _read_result(src / RESULT, blobs[RESULT])
    state, meta = _read_weights(src / WEIGHTS, blobs[WEIGHTS])
    if result.version >= 2:
        if result.digest is None:
            raise CorruptArtifact(src / RESULT, "version 2 without the weights digest", _RESAVE)
        got = _digest(blobs[WEIGHTS])
        if got != result.digest:
            raise CorruptArtifact(
                src / WEIGHTS,
                f"its sha256 ({got[7:19]}...) is not the digest in {RESULT} "
                f"({result.digest[7:19]}...): the two files come from different saves",
                _RESAVE,
            )
    if _KEPT_KEY in meta:
        saved = json.loads(meta[_KEPT_KEY])
        if saved != result.kept:
            raise CorruptArtifact(
                src / RESULT,
                f"kept {result.kept} differs from the kept {saved} the weights were saved with "
                "(edited by hand?)",
                f"restore kept to {saved} or save the model again",
            )
    _cut(unpruned, result, src, adapter)
    _load_state(unpruned, state, src / WEIGHTS)
    return unpruned, result


def _cut(
    unpruned: nn.Module, result: PruneResult, src: Path, adapter: Adapter | str | None
) -> None:
    check_type("unpruned", unpruned, nn.Module, "a fresh, unpruned nn.Module")
    try:
        apply_prune(unpruned, result, adapter)
    except (ValueError, TypeError) as err:
        raise InvalidValue(
            "unpruned",
            f"an unpruned model of the architecture saved in {src}",
            f"{type(unpruned).__name__} ({err})",
        ) from None


def _load_state(model: nn.Module, state: dict[str, Any], path: Path) -> None:
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        detail = "; ".join(lines[1:3]) or lines[0]
        raise InvalidValue(
            "unpruned",
            f"a model whose weights fit {path} (same constructor arguments as the saved one)",
            f"{type(model).__name__}: {detail}",
            "the model was already cut in place: build a fresh one to retry",
        ) from None


__all__ = ["RESULT", "WEIGHTS", "load_pruned", "save_pruned"]
