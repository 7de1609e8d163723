"""The one training-state format: a directory holding ``tensors.safetensors`` + ``state.json``.

Anything with ``state_dict()`` / ``load_state_dict()`` joins a checkpoint by name (modules,
optimizers, LR schedulers, a :class:`~policyprune.distill.ConsistencyDistiller`, a resumable
data source), and so does a ``torch.Generator`` (``get_state`` / ``set_state``). Their states
are split once, here: every tensor goes to ``tensors.safetensors`` under
``<name>/<path inside the state>``, everything else to ``state.json``, where a tensor is a
reference ``{"__tensor__": key}``, a tuple ``{"__tuple__": [...]}`` and a dict with non-string
keys (an optimizer's parameter ids) ``{"__items__": [[key, value], ...]}``, so a state comes
back with the same types. ``state.json`` also keeps the caller's JSON-able ``extra`` and, with
``rng=True``, the global random states (Python ``random``, NumPy, torch CPU and CUDA).

The directory is written with :func:`policyprune.atomic.atomic_path` (a reader sees the old
checkpoint or the new one, complete); ``state.json`` records the SHA-256 of the tensor file,
checked on load. Loading never unpickles: safetensors and JSON only.

Example:
    >>> import tempfile, torch
    >>> model = torch.nn.Linear(2, 2)
    >>> opt = torch.optim.Adam(model.parameters(), lr=0.1)
    >>> model(torch.ones(1, 2)).sum().backward(); opt.step()
    >>> path = save_state(tempfile.mkdtemp() + "/ckpt", {"model": model, "opt": opt},
    ...                   extra={"step": 1})
    >>> sorted(p.name for p in path.iterdir())
    ['state.json', 'tensors.safetensors']
    >>> model2 = torch.nn.Linear(2, 2)
    >>> opt2 = torch.optim.Adam(model2.parameters(), lr=0.1)
    >>> load_state(path, {"model": model2, "opt": opt2})
    {'step': 1}
    >>> torch.equal(model2.weight, model.weight), opt2.state_dict()["param_groups"][0]["betas"]
    (True, (0.9, 0.999))
"""

from __future__ import annotations

import hashlib
import json
import os
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from .atomic import atomic_path, recover
from .errors import InvalidType, InvalidValue

FORMAT = "policyprune.checkpoint/1"
TENSORS = "tensors.safetensors"
STATE = "state.json"

_TENSOR, _TUPLE, _ITEMS, _ARRAY = "__tensor__", "__tuple__", "__items__", "__ndarray__"
_TAGS = (_TENSOR, _TUPLE, _ITEMS, _ARRAY)


@runtime_checkable
class Stateful(Protocol):
    """What joins a checkpoint: ``state_dict()`` and ``load_state_dict(state)``."""

    def state_dict(self) -> Any: ...

    def load_state_dict(self, state: Any) -> Any: ...


# ---- encoding: tensors out, the rest as tagged JSON ------------------------------------------
def _plain(value: Tensor, key: str) -> Tensor:
    # clone: safetensors refuses tensors sharing storage (tied weights, views).
    return value.detach().cpu().contiguous().clone()


def _encode(value: Any, key: str, tensors: dict[str, Tensor]) -> Any:
    if isinstance(value, Tensor):
        tensors[key] = _plain(value, key)
        return {_TENSOR: key}
    if isinstance(value, np.ndarray):
        return {_ARRAY: value.tolist(), "dtype": str(value.dtype)}
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, tuple):
        return {_TUPLE: [_encode(v, f"{key}/{i}", tensors) for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, f"{key}/{i}", tensors) for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        if all(isinstance(k, str) for k in value) and not any(t in value for t in _TAGS):
            return {k: _encode(v, f"{key}/{k}", tensors) for k, v in value.items()}
        return {_ITEMS: [[k, _encode(v, f"{key}/{k}", tensors)] for k, v in value.items()]}
    raise InvalidType(
        key,
        "tensors, numbers, strings, None, lists, tuples or dicts in a checkpointed state",
        f"{type(value).__name__}",
    )


def _decode(value: Any, tensors: Mapping[str, Tensor]) -> Any:
    if isinstance(value, list):
        return [_decode(v, tensors) for v in value]
    if not isinstance(value, dict):
        return value
    if _TENSOR in value:
        return tensors[value[_TENSOR]]
    if _TUPLE in value:
        return tuple(_decode(v, tensors) for v in value[_TUPLE])
    if _ITEMS in value:
        return {k: _decode(v, tensors) for k, v in value[_ITEMS]}
    if _ARRAY in value:
        return np.asarray(value[_ARRAY], dtype=value["dtype"])
    return {k: _decode(v, tensors) for k, v in value.items()}


# ---- random states -----------------------------------------------------------------------------
def rng_state() -> dict[str, Any]:
    """The global random states: Python ``random``, NumPy, torch CPU (and CUDA when present).

    >>> s = rng_state(); a = torch.rand(1); set_rng_state(s); torch.equal(a, torch.rand(1))
    True
    """
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore :func:`rng_state`'s output (CUDA only when both sides have it)."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    np_state = state["numpy"]
    np.random.set_state(tuple(np_state))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


def _state_of(name: str, obj: Any) -> Any:
    if isinstance(obj, torch.Generator):
        return obj.get_state()
    if not isinstance(obj, Stateful):
        raise InvalidType(
            f"objects[{name!r}]",
            "an object with state_dict() and load_state_dict(), or a torch.Generator",
            type(obj).__name__,
        )
    return obj.state_dict()


def _restore(name: str, obj: Any, state: Any) -> None:
    if isinstance(obj, torch.Generator):
        obj.set_state(state)
    else:
        _state_of(name, obj)  # the same type check as on save
        obj.load_state_dict(state)


# ---- save / load ---------------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_state(
    path: str | os.PathLike,
    objects: Mapping[str, Any] | None = None,
    *,
    extra: Mapping[str, Any] | None = None,
    rng: bool = True,
) -> Path:
    """Write ``objects`` (name -> stateful object), ``extra`` (JSON-able) and, with ``rng``, the
    global random states to the checkpoint directory ``path``, atomically; returns the path.

    The parent directory is created when missing (a run folder that does not exist yet).

    >>> import tempfile, torch
    >>> model = torch.nn.Linear(2, 2)
    >>> path = save_state(tempfile.mkdtemp() + "/ckpt", {"model": model}, extra={"step": 3})
    >>> sorted(p.name for p in path.iterdir())
    ['state.json', 'tensors.safetensors']
    """
    from safetensors.torch import save_file

    path = Path(path)
    tensors: dict[str, Tensor] = {}
    encoded = {}
    for name, obj in (objects or {}).items():
        if not isinstance(name, str) or "/" in name or not name:
            raise InvalidValue("objects", "names without '/'", repr(name))
        encoded[name] = _encode(_state_of(name, obj), name, tensors)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "objects": encoded,
        "extra": _encode(dict(extra or {}), "extra", tensors),
        "rng": _encode(rng_state(), "rng", tensors) if rng else None,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, "checkpoint") as tmp:
        tmp.mkdir()
        save_file(tensors, str(tmp / TENSORS), metadata={"format": FORMAT})
        doc["tensors_sha256"] = _sha256(tmp / TENSORS)
        (tmp / STATE).write_text(json.dumps(doc, indent=1))
    return path


def _read(path: str | os.PathLike) -> tuple[Path, dict[str, Any]]:
    # A save killed between its two renames leaves the new copy under a temp name: finish it
    # first, so a reader sees the old or the new checkpoint, never none.
    path = recover(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path}: does not exist")
    if not (path / STATE).is_file() or not (path / TENSORS).is_file():
        raise InvalidValue(
            "checkpoint",
            f"a directory with {STATE} and {TENSORS} (written by policyprune.checkpoint)",
            f"{path} ({'a file' if path.is_file() else 'a directory without them'})",
        )
    try:
        doc = json.loads((path / STATE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InvalidValue("checkpoint", f"valid JSON in {path / STATE}", f"{err}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise InvalidValue("checkpoint", f"format {FORMAT!r} in {path / STATE}", repr(got))
    return path, doc


def read_extra(path: str | os.PathLike) -> dict[str, Any]:
    """The ``extra`` of a checkpoint, without loading its objects (only the tensors of
    ``extra`` are read).

    >>> import tempfile
    >>> read_extra(save_state(tempfile.mkdtemp() + "/c", extra={"phase": "prune"}))
    {'phase': 'prune'}
    """
    from safetensors import safe_open

    path, doc = _read(path)
    keys: list[str] = []
    _tensor_keys(doc["extra"], keys)
    tensors: dict[str, Tensor] = {}
    if keys:
        with safe_open(str(path / TENSORS), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in keys}
    return _decode(doc["extra"], tensors)


def _tensor_keys(value: Any, out: list[str]) -> None:
    if isinstance(value, list):
        for v in value:
            _tensor_keys(v, out)
    elif isinstance(value, dict):
        if _TENSOR in value:
            out.append(value[_TENSOR])
        for v in value.values():
            _tensor_keys(v, out)


def load_state(
    path: str | os.PathLike,
    objects: Mapping[str, Any] | None = None,
    *,
    rng: bool = True,
    strict: bool = True,
) -> dict[str, Any]:
    """Restore :func:`save_state`'s directory into ``objects``; returns its ``extra``.

    Every name in ``objects`` must be in the checkpoint; with ``strict`` the checkpoint may hold
    no other. The random states are restored last (with ``rng``, when saved), so what an
    object's ``load_state_dict`` draws while restoring does not leak into the run.

    >>> import tempfile, torch
    >>> a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    >>> path = save_state(tempfile.mkdtemp() + "/ckpt", {"model": a}, extra={"step": 3})
    >>> load_state(path, {"model": b})["step"], torch.equal(a.weight, b.weight)
    (3, True)
    """
    from safetensors import SafetensorError, safe_open

    path, doc = _read(path)
    objects = dict(objects or {})
    saved = doc["objects"]
    missing = sorted(set(objects) - set(saved))
    if missing:
        raise InvalidValue(
            "checkpoint",
            f"states for {missing}",
            f"{path} holding only {sorted(saved)} (saved without them?)",
        )
    unexpected = sorted(set(saved) - set(objects))
    if strict and unexpected:
        raise InvalidValue(
            "objects",
            f"every state in {path}: {sorted(saved)}",
            f"{sorted(objects)}; pass strict=False to leave {unexpected} out",
        )
    digest = _sha256(path / TENSORS)
    if doc.get("tensors_sha256") != digest:
        raise InvalidValue(
            "checkpoint",
            f"{path / TENSORS} with the SHA-256 recorded in {STATE}",
            "a different file (corrupted, or mixed with another checkpoint)",
        )
    try:
        with safe_open(str(path / TENSORS), framework="pt") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    except SafetensorError as err:
        raise InvalidValue("checkpoint", f"a readable {path / TENSORS}", str(err)) from None
    for name, obj in objects.items():
        _restore(name, obj, _decode(saved[name], tensors))
    if rng and doc.get("rng") is not None:
        set_rng_state(_decode(doc["rng"], tensors))
    return _decode(doc["extra"], tensors)


def state_digest(module: torch.nn.Module, salt: str = "") -> str:
    """SHA-256 of ``salt`` and every entry of ``module.state_dict()`` (names and bytes): which
    weights a saved artefact was made from, checked when work resumes.

    >>> a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    >>> state_digest(a) == state_digest(a), state_digest(a) == state_digest(b)
    (True, False)
    """
    h = hashlib.sha256(salt.encode())
    for name, value in module.state_dict().items():
        h.update(name.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


__all__ = [
    "FORMAT",
    "Stateful",
    "state_digest",
    "load_state",
    "read_extra",
    "rng_state",
    "save_state",
    "set_rng_state",
]
