"""Atomic output paths: write to a temp name in the target's directory, then ``os.replace``.

Every writer uses it: pruned models, distillation checkpoints, exported graphs, reports.

A reader never sees a half-written model: the final name appears only once the file (or the
``.mlpackage`` directory) is complete, and a failure removes the temp copy.

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_path(d / "m.onnx") as tmp:
    ...     _ = tmp.write_bytes(b"x")
    >>> sorted(p.name for p in d.iterdir())
    ['m.onnx']
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def check_output_path(path: str | os.PathLike, what: str = "output path") -> Path:
    """``path`` as a Path; a clear error when its directory does not exist.

    >>> check_output_path("/no/such/dir/m.onnx")
    Traceback (most recent call last):
    ...
    FileNotFoundError: output path /no/such/dir/m.onnx: directory /no/such/dir does not exist
    """
    out = Path(path)
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise FileNotFoundError(f"{what} {out}: directory {parent} does not exist")
    if out.name in ("", ".", ".."):
        raise ValueError(f"{what} {out}: expected a file name, got a directory")
    return out


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextmanager
def atomic_path(path: str | os.PathLike, what: str = "output path") -> Iterator[Path]:
    """Yield a temp path beside ``path``; on success move it onto ``path`` (file or directory).

    The temp name keeps the suffix (``.mlpackage`` matters to coremltools). An existing
    directory at ``path`` is moved aside first, since ``os.replace`` cannot overwrite a
    non-empty directory, and removed only after the new one is in place.

    >>> # with atomic_path("model.onnx") as tmp: write(tmp)  # appears only on success
    """
    final = check_output_path(path, what)
    token = uuid.uuid4().hex[:8]
    tmp = final.with_name(f".{final.stem}.{token}.tmp{final.suffix}")
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"{what} {final}: the writer produced no file at {tmp}")
        old = None
        if final.is_dir() and not final.is_symlink():
            old = final.with_name(f".{final.stem}.{token}.old{final.suffix}")
            os.replace(final, old)
        try:
            os.replace(tmp, final)
        except BaseException:
            if old is not None:
                os.replace(old, final)
            raise
        if old is not None:
            _remove(old)
    finally:
        _remove(tmp)


__all__ = ["atomic_path", "check_output_path"]
