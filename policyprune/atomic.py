"""Atomic outputs: a file or a whole directory appears complete, or not at all.

Every writer uses :func:`atomic_path` (or :func:`atomic_dir`): pruned models, distillation
checkpoints, exported graphs, reports. Readers of multi-file artefacts use :func:`reading`.

The guarantee
    After a kill at any point of a save (SIGKILL, power loss after the data reached the disk),
    the next load returns the old save or the new one, completely, never a mix; and the next
    save (or load) of the same target removes what the killed one left behind.

How (names beside a target ``X`` with stem ``S`` and suffix ``.e``):

* the writer fills ``.S.<token>.tmp.e`` (a file or a directory), then fsyncs every file and
  directory in it;
* a file is then moved onto ``X`` with one ``os.replace`` (atomic on POSIX);
* a directory cannot be replaced by ``rename`` while ``X`` is a non-empty directory, so it is
  swapped: ``X -> .S.<token>.old.e``, then ``tmp -> X``, then the old copy is deleted. The swap
  runs under an exclusive ``flock`` on the parent directory (concurrent savers of one target
  take turns; :func:`reading` holds the same lock, so a reader never sees the gap);
* :func:`recover` repairs a kill between the two renames: ``X`` is missing while ``.old`` and
  ``.tmp`` of the same token both exist, which proves the ``.tmp`` was complete (the swap
  starts only after the write and its fsync), so the ``.tmp`` -- the new save -- is moved into
  place. Every save and every :func:`reading` calls it first.

``<token>`` is ``<host>-<pid>-<random>``: clean-up removes only leftovers whose process is gone
(same host, pid not running), so a write in progress in another process is never touched;
leftovers of another host are left alone. Leftovers of the previous naming (``.S.<8 hex>.tmp.e``)
are removed too.

Missing parent directories of an output are created (like ``mkdir -p``), everywhere; a parent
that cannot be a directory (a file in the way) is an :class:`~policyprune.errors.InvalidValue`.
An OS refusal while writing (disk full, read-only file system) is a
:class:`~policyprune.errors.WriteFailed` naming the path and saying nothing was changed.

:func:`write_manifest` / :func:`verify_manifest` record and check a directory's files (names,
sizes, sha256); artefacts that want content verification at load write one last.

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_path(d / "m.onnx") as tmp:
    ...     _ = tmp.write_bytes(b"x")
    >>> with atomic_dir(d / "run" / "model") as tmp:  # missing parents are created
    ...     _ = (tmp / "a.bin").write_bytes(b"1")
    >>> sorted(p.name for p in d.iterdir()), sorted(p.name for p in (d / "run/model").iterdir())
    (['m.onnx', 'run'], ['a.bin'])
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import socket
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .errors import CorruptArtifact, InvalidValue, WriteFailed

MANIFEST = "manifest.json"
#: OS errors that mean "this machine cannot take the write", reported as WriteFailed.
_REFUSED = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG}


# ---- output paths -------------------------------------------------------------------------
def check_output_path(path: str | os.PathLike, what: str = "output path") -> Path:
    """``path`` as a Path when it can be written: a file name whose parent directory exists or
    can be created (nothing is created here; :func:`atomic_path` does it when writing).

    >>> check_output_path("/no/such/dir/m.onnx").name
    'm.onnx'
    >>> check_output_path("/dev/null/m.onnx")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: output path: expected a path whose parent is a directory or can be created, got /dev/null/m.onnx (/dev/null is not a directory)
    """
    out = Path(path)
    if out.name in ("", ".", ".."):
        raise InvalidValue(what, "a file or directory name", f"{out} (no name)")
    ancestor = out.parent if str(out.parent) else Path(".")
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InvalidValue(
            what,
            "a path whose parent is a directory or can be created",
            f"{out} ({ancestor} is not a directory)",
        )
    return out


def make_parent(path: str | os.PathLike, what: str = "output path") -> Path:
    """Create the parent directories of ``path`` (the one policy for a missing parent).

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> make_parent(d / "a" / "b" / "m.json").parent.is_dir()
    True
    """
    out = check_output_path(path, what)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        if err.errno in _REFUSED:
            raise WriteFailed(out.parent, err) from err
        raise InvalidValue(
            what, "a path whose parent is a directory or can be created", f"{out} ({err})"
        ) from err
    return out


# ---- owners of temp names -----------------------------------------------------------------
_HOST = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]


def _token() -> str:
    return f"{_HOST}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def _temp_name(final: Path, token: str, kind: str) -> Path:
    return final.with_name(f".{final.stem}.{token}.{kind}{final.suffix}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a killed child that was not reaped yet is a zombie: it writes nothing any more
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rpartition(")")[2].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        return True


def _leftovers(final: Path) -> list[tuple[Path, str, str, bool]]:
    """``(path, token, kind, owner_gone)`` for every temp name of ``final`` in its folder."""
    stem, suffix = re.escape(final.stem), re.escape(final.suffix)
    current = re.compile(
        rf"^\.{stem}\.(([0-9a-f]{{8}})-(\d+)-[0-9a-f]{{6}})\.(tmp|old){suffix}$"
    )
    legacy = re.compile(rf"^\.{stem}\.[0-9a-f]{{8}}\.(tmp|old){suffix}$")
    found = []
    try:
        entries = list(final.parent.iterdir())
    except OSError:
        return []
    for entry in entries:
        m = current.match(entry.name)
        if m:
            gone = m.group(2) == _HOST and not _pid_alive(int(m.group(3)))
            found.append((entry, m.group(1), m.group(4), gone))
            continue
        m = legacy.match(entry.name)
        if m:  # the previous scheme named no owner: nothing to wait for
            found.append((entry, "", m.group(1), True))
    return found


# ---- the parent-directory lock --------------------------------------------------------------
_locks: dict[str, tuple[threading.RLock, list[Any]]] = {}
_locks_guard = threading.Lock()


def _forget_locks_after_fork() -> None:
    # A forked child shares the parent's flock (same open file description) but must not
    # believe it holds it: it takes its own on its next write.
    global _locks, _locks_guard
    _locks, _locks_guard = {}, threading.Lock()


os.register_at_fork(after_in_child=_forget_locks_after_fork)


@contextmanager
def _parent_lock(final: Path) -> Iterator[int | None]:
    """Exclusive ``flock`` on ``final``'s parent directory, re-entrant inside one process
    (flock would deadlock against a second descriptor of the same process). Yields the
    directory's descriptor (for fsync), or None where the directory cannot be opened/locked."""
    parent = os.path.realpath(final.parent)
    with _locks_guard:
        rlock, state = _locks.setdefault(parent, (threading.RLock(), [0, None]))
    with rlock:
        if state[0] == 0:
            fd = None
            try:
                fd = os.open(parent, os.O_RDONLY)
                fcntl.flock(fd, fcntl.LOCK_EX)
            except OSError:  # no flock on this file system: single-writer use still atomic
                pass
            state[1] = fd
        state[0] += 1
        try:
            yield state[1]
        finally:
            state[0] -= 1
            if state[0] == 0 and state[1] is not None:
                with contextlib.suppress(OSError):
                    fcntl.flock(state[1], fcntl.LOCK_UN)
                os.close(state[1])
                state[1] = None


def _fsync_dir(fd: int | None, directory: Path) -> None:
    try:
        if fd is not None:
            os.fsync(fd)
            return
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # some file systems cannot fsync a directory; rename order still holds
        pass


def sync_tree(path: str | os.PathLike) -> None:
    """fsync a file, or every file and directory under a directory (children first).

    >>> import tempfile, pathlib
    >>> sync_tree(tempfile.mkdtemp())
    """
    root = Path(path)
    if root.is_file():
        fd = os.open(root, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        return
    for dirpath, _, files in os.walk(root, topdown=False):
        for name in files:
            p = Path(dirpath) / name
            if not p.is_symlink():
                sync_tree(p)
        _fsync_dir(None, Path(dirpath))


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        with contextlib.suppress(OSError):
            path.unlink()


@contextmanager
def update_lock(path: str | os.PathLike) -> Iterator[Path]:
    """Hold the lock the atomic writers take (``flock`` on ``path``'s parent directory) for a
    read-modify-write of ``path``: processes that update one file this way lose no update.
    Re-entrant in one process, so :func:`atomic_path` can be used inside. Creates the parent.

    >>> import tempfile, pathlib
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "log.txt"
    >>> with update_lock(f):
    ...     with atomic_path(f) as tmp:
    ...         _ = tmp.write_text("one entry")
    >>> f.read_text()
    'one entry'
    """
    final = make_parent(path, "path")
    with _parent_lock(final):
        yield final


# ---- recovery -----------------------------------------------------------------------------
def recover(path: str | os.PathLike) -> Path:
    """Finish or undo what a killed save of ``path`` left: if ``path`` is missing and a dead
    writer was between its two renames, move its (complete) new copy into place; then remove
    the temp names of dead writers. Best effort: never raises for a file system it cannot
    change (a read-only mount is simply left as it is). Returns ``Path(path)``.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> (d / ".m.0badbeef.tmp.onnx").write_bytes(b"half")  # a killed writer's file
    4
    >>> _ = recover(d / "m.onnx"); list(d.iterdir())
    []
    """
    final = Path(path)
    found = _leftovers(final)
    if not found:
        return final
    with _parent_lock(final) as fd:
        found = _leftovers(final)
        if not (final.exists() or final.is_symlink()):
            kinds: dict[str, set[str]] = {}
            for _, token, kind, gone in found:
                if gone and token:
                    kinds.setdefault(token, set()).add(kind)
            swapped = [t for t, k in kinds.items() if k == {"tmp", "old"}]
            if swapped:
                with contextlib.suppress(OSError):
                    os.replace(_temp_name(final, swapped[0], "tmp"), final)
                    _fsync_dir(fd, final.parent)
            else:  # a first save (no old copy): its temp is complete only if its manifest says so
                for entry, _, kind, gone in found:
                    if gone and kind == "tmp" and entry.is_dir() and _manifest_ok(entry):
                        with contextlib.suppress(OSError):
                            os.replace(entry, final)
                            _fsync_dir(fd, final.parent)
                        break
        for entry, _, _, gone in _leftovers(final):
            if gone:
                _remove(entry)
    return final


@contextmanager
def reading(path: str | os.PathLike) -> Iterator[Path]:
    """Read a multi-file artefact consistently: :func:`recover` first, then hold the parent's
    lock so no save swaps the directory while the caller reads it.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_dir(d / "ckpt") as tmp:
    ...     _ = (tmp / "a.txt").write_text("new")
    >>> with reading(d / "ckpt") as src:
    ...     (src / "a.txt").read_text()
    'new'
    """
    final = recover(path)
    with _parent_lock(final):
        yield final


# ---- manifests ----------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _files(directory: Path) -> list[str]:
    return sorted(
        p.relative_to(directory).as_posix()
        for p in directory.rglob("*")
        if p.is_file() and p.relative_to(directory).as_posix() != MANIFEST
    )


def write_manifest(directory: str | os.PathLike) -> Path:
    """Write ``manifest.json`` (every file's relative name, size and sha256) into
    ``directory``; call it last, after every other file is written.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp()); _ = (d / "w.bin").write_bytes(b"abc")
    >>> json.loads(write_manifest(d).read_text())["files"]["w.bin"]["size"]
    3
    """
    root = Path(directory)
    files = {
        name: {"size": (root / name).stat().st_size, "sha256": _sha256(root / name)}
        for name in _files(root)
    }
    out = root / MANIFEST
    out.write_text(json.dumps({"version": 1, "files": files}, indent=2, sort_keys=True))
    sync_tree(out)
    return out


def verify_manifest(directory: str | os.PathLike, *, required: bool = False) -> dict | None:
    """Check ``directory`` against its ``manifest.json``; returns the manifest, or ``None``
    when there is none and ``required`` is false. A missing, extra, resized or changed file is
    a :class:`~policyprune.errors.CorruptArtifact` naming it.

    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp()); _ = (d / "w.bin").write_bytes(b"abc")
    >>> _ = write_manifest(d); _ = (d / "w.bin").write_bytes(b"abd")
    >>> verify_manifest(d)
    Traceback (most recent call last):
    ...
    policyprune.errors.CorruptArtifact: .../w.bin: content differs from manifest.json (sha256 ...); the directory was changed after it was saved: save it again
    """
    root = Path(directory)
    path = root / MANIFEST
    fix = "the directory was changed after it was saved: save it again"
    if not path.is_file():
        if required:
            raise CorruptArtifact(path, "missing", "the save did not finish: save it again")
        return None
    try:
        manifest = json.loads(path.read_text())
        files = manifest["files"]
        assert isinstance(files, dict)
    except (ValueError, KeyError, TypeError, AssertionError, UnicodeDecodeError) as err:
        raise CorruptArtifact(path, f"not a manifest ({type(err).__name__})", fix) from None
    present = set(_files(root))
    for name in sorted(set(files) - present):
        raise CorruptArtifact(root / name, "listed in manifest.json but missing", fix)
    for name in sorted(present - set(files)):
        raise CorruptArtifact(root / name, "not listed in manifest.json", fix)
    for name, want in sorted(files.items()):
        size = (root / name).stat().st_size
        if size != want.get("size"):
            raise CorruptArtifact(
                root / name, f"{size} bytes, manifest.json says {want.get('size')}", fix
            )
        digest = _sha256(root / name)
        if digest != want.get("sha256"):
            raise CorruptArtifact(
                root / name, f"content differs from manifest.json (sha256 {digest[:12]})", fix
            )
    return manifest


def _manifest_ok(directory: Path) -> bool:
    try:
        return verify_manifest(directory, required=True) is not None
    except (CorruptArtifact, OSError):
        return False


# ---- writers ------------------------------------------------------------------------------
def _commit(tmp: Path, final: Path, token: str, what: str) -> None:
    sync_tree(tmp)
    with _parent_lock(final) as fd:
        old = None
        if (final.exists() and not final.is_symlink()) and (final.is_dir() or tmp.is_dir()):
            old = _temp_name(final, token, "old")
            os.replace(final, old)
        try:
            os.replace(tmp, final)
        except BaseException:
            if old is not None:
                os.replace(old, final)
            raise
        _fsync_dir(fd, final.parent)
        if old is not None:
            _remove(old)


@contextmanager
def _writing(path: str | os.PathLike, what: str, make_dir: bool, manifest: bool) -> Iterator[Path]:
    final = make_parent(path, what)
    recover(final)
    token = _token()
    tmp = _temp_name(final, token, "tmp")
    try:
        if make_dir:
            tmp.mkdir()
        yield tmp
        if not (tmp.exists() or tmp.is_symlink()):
            raise FileNotFoundError(f"{what} {final}: the writer produced nothing at {tmp}")
        if manifest and tmp.is_dir():
            write_manifest(tmp)
        _commit(tmp, final, token, what)
    except OSError as err:
        if err.errno in _REFUSED and not isinstance(err, WriteFailed):
            _remove(tmp)
            raise WriteFailed(
                final, err, f"nothing was changed ({final} holds the previous save, if any)"
            ) from err
        raise
    finally:
        _remove(tmp)


@contextmanager
def atomic_path(path: str | os.PathLike, what: str = "output path") -> Iterator[Path]:
    """Yield a temp path beside ``path``; on success move what the caller wrote there (a file
    or a directory) onto ``path``, atomically (see the module docstring). On failure the temp
    copy is removed and ``path`` is unchanged. The temp name keeps the suffix (``.mlpackage``
    matters to coremltools); missing parent directories are created.

    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "model.onnx"
    >>> with atomic_path(out) as tmp:
    ...     _ = tmp.write_bytes(b"graph")
    >>> out.read_bytes()
    b'graph'
    """
    with _writing(path, what, make_dir=False, manifest=False) as tmp:
        yield tmp


@contextmanager
def atomic_dir(
    path: str | os.PathLike, what: str = "output directory", *, manifest: bool = False
) -> Iterator[Path]:
    """Like :func:`atomic_path` for a directory: yields an empty temp directory to fill.
    ``manifest=True`` writes :func:`write_manifest` last (check it with
    :func:`verify_manifest` at load).

    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "ckpt"
    >>> with atomic_dir(out, manifest=True) as tmp:
    ...     _ = (tmp / "w.bin").write_bytes(b"w")
    >>> sorted(p.name for p in out.iterdir()), verify_manifest(out)["files"]["w.bin"]["size"]
    (['manifest.json', 'w.bin'], 1)
    """
    with _writing(path, what, make_dir=True, manifest=manifest) as tmp:
        yield tmp


__all__ = [
    "MANIFEST",
    "atomic_dir",
    "atomic_path",
    "check_output_path",
    "make_parent",
    "reading",
    "recover",
    "sync_tree",
    "update_lock",
    "verify_manifest",
    "write_manifest",
]
