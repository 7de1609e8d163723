"""Pruned models on disk: ``model.safetensors`` + ``prune.json`` (no pickle), rebuilt from an
unpruned model of the same architecture, or from the description the directory carries.

The directory is written as a whole (:func:`policyprune.atomic.atomic_dir`): after a kill at
any moment the next load sees the previous save or the new one, never a mix. ``prune.json``
holds ``digest``, the sha256 of ``model.safetensors``, and the weights file holds a copy of
``kept`` in its metadata: :func:`load_pruned` refuses weights of another save and a hand-edited
``kept``. Version-1 directories (no digest) still load, unchecked as before.

Self-describing (format version 3): ``prune.json`` also holds ``model`` (the adapter's
:meth:`~policyprune.Adapter.model_spec`: the constructor arguments of the unpruned model, or
``null``), ``schedule`` (the schedule's ``to_dict()``, or ``null``) and ``sampler`` (sampler
settings ``{"kind", "nfe", ...options}``, or ``null``); ``adapter`` names the family. The
weights' metadata holds the sha256 of that block, so an edit of it is refused like an edit of
``kept``. Then ``load_pruned(directory)`` rebuilds the model alone for the bundled families,
and :func:`read_prune_meta` gives the schedule and sampler settings back.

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
    >>> rebuilt, _ = load_pruned(out)  # the bundled families need no model
    >>> len(rebuilt.decoder.layers)
    2
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import struct
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from ..adapter import Adapter, available_adapters, get_adapter
from ..atomic import atomic_dir, check_output_path, reading
from ..errors import (
    CorruptArtifact,
    InvalidType,
    InvalidValue,
    ValidationError,
    WriteFailed,
    check_int,
    check_type,
)
from .result import FORMAT_VERSION, META_FIELDS, PruneResult
from .surgery import apply_prune, resolve_adapter

if TYPE_CHECKING:  # imported where used: `import policyprune` stays free of the samplers
    from ..sampling.schedules import Schedule

WEIGHTS, RESULT = "model.safetensors", "prune.json"
_KEPT_KEY = "policyprune.kept"
#: weights metadata: sha256 of prune.json's model / schedule / sampler block (version 3)
_META_KEY = "policyprune.meta"
_PASS_MODEL = "pass the unpruned model: load_pruned(model, dir)"
#: saved models up to this many elements are rebuilt on the CPU to check their description
_PROBE_ON_CPU = 10_000_000
#: files of the previous per-file atomic writes that a killed save could leave in the folder
_LEGACY_TEMP = re.compile(r"^\.(model|prune)\..*\.tmp(\.safetensors|\.json)?$|^\.tmp\w+$")
_RESAVE = "save the model again with save_pruned (or restore the directory from a backup)"


def _digest(blob: bytes) -> str:
    return "sha256:" + hashlib.sha256(blob).hexdigest()


def _check_depth(
    model: nn.Module, result: PruneResult, adapter: Adapter | str | None
) -> Adapter:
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
    return found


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
    schedule: Schedule | None = None,
    sampler: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``model.safetensors`` and ``prune.json`` into ``directory``, atomically as a whole.

    Missing parent directories are created. ``model`` must be the pruned model (its depth is
    checked against ``result``); an existing ``directory`` must hold only a previous save. On
    failure (e.g. a full disk, :class:`~policyprune.errors.WriteFailed`) nothing is changed.
    ``adapter``: the one that pruned the model, when it is not a registered family. Returns the
    directory.

    The directory describes itself (see the module doc): the adapter's
    :meth:`~policyprune.Adapter.model_spec` (checked at save: it must rebuild a model these
    weights fit, else it is left out with a warning), ``schedule`` (its ``to_dict()``) and
    ``sampler``: ``{"kind": "consistency", "nfe": 4, ...}``, a sampler kind of
    :data:`policyprune.sampling.registry.SAMPLERS`, its NFE and options of that sampler class
    (``skip=``, ``positions=``, ...), checked by building it on ``model``.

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
    found = _check_depth(model, result, adapter)
    _check_target(out)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    block = _describe(model, result, found, state, schedule, sampler)
    metadata = {
        "format": "pt",
        _KEPT_KEY: json.dumps(result.kept, sort_keys=True),
        _META_KEY: _digest(_canonical(block).encode()),
    }
    try:
        blob = save(state, metadata=metadata)
    except SafetensorError as err:  # shared / non-contiguous storage the format cannot hold
        raise InvalidValue("model", "tensors safetensors can store", str(err)) from None
    stored = dataclasses.replace(result, digest=_digest(blob), version=FORMAT_VERSION)
    try:
        with atomic_dir(out, "pruned model directory") as tmp:
            (tmp / WEIGHTS).write_bytes(blob)
            (tmp / RESULT).write_text(_result_json(stored, block))
    except WriteFailed:
        raise
    except OSError as err:  # anything else the OS refused: say what stayed as it was
        raise WriteFailed(out, err, f"nothing was changed ({out} holds the previous save)") from err
    return out


def _canonical(block: Mapping[str, Any]) -> str:
    # The hashed form: key order and spacing fixed (JSON floats round-trip exactly).
    return json.dumps(block, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _result_json(stored: PruneResult, block: Mapping[str, Any]) -> str:
    data = json.loads(stored.to_json())
    data.update(block, version=FORMAT_VERSION)
    return json.dumps(data, sort_keys=True, indent=2)


def _describe(
    model: nn.Module,
    result: PruneResult,
    adapter: Adapter,
    state: Mapping[str, Tensor],
    schedule: Schedule | None,
    sampler: Mapping[str, Any] | None,
) -> dict[str, Any]:
    """prune.json's version-3 block: ``{"model", "schedule", "sampler"}``, each checked."""
    spec = adapter.model_spec(model, dict(result.original_depth))
    if spec is not None:
        check_type(f"adapter {adapter.name!r} model_spec", spec, dict, "a dict or None")
        try:
            _canonical({"model": spec})
        except (TypeError, ValueError) as err:
            raise InvalidType(
                f"adapter {adapter.name!r} model_spec", "a JSON-ready dict", f"{err}"
            ) from None
        problem = _spec_problem(adapter, spec, result, state)
        if problem is not None:
            warnings.warn(
                f"save_pruned: the {adapter.name!r} adapter's model description does not rebuild "
                f"this model ({problem}); it is not saved, so loading needs the unpruned "
                "model: load_pruned(model, dir)",
                stacklevel=3,
            )
            spec = None
    settings = None
    if schedule is not None:
        settings = schedule_to_dict(schedule)
        if schedule.kind != adapter.time_kind:
            raise InvalidValue(
                "schedule",
                f"a {adapter.time_kind} schedule (adapter {adapter.name!r})",
                f"{type(schedule).__name__} (kind {schedule.kind!r})",
            )
    return {
        "model": spec,
        "schedule": settings,
        "sampler": _check_sampler(sampler, model, adapter, schedule),
    }


def _spec_problem(
    adapter: Adapter, spec: Any, result: PruneResult, state: Mapping[str, Tensor]
) -> str | None:
    # Built and cut as load_pruned will. A large model is built on the meta device (no memory,
    # no init); a small one on the CPU, which is faster than the meta path's first use (it
    # imports torch._dynamo, ~1.5 s).
    size = sum(v.numel() for v in state.values())
    device = torch.device("meta" if size > _PROBE_ON_CPU else "cpu")
    try:
        # fork_rng: a save must not move the caller's random stream (the probe's init draws)
        with warnings.catch_warnings(), torch.random.fork_rng(devices=[]), device:
            warnings.simplefilter("ignore")
            probe = adapter.build_model(spec)
        apply_prune(probe, result, adapter)
    except Exception as err:  # noqa: BLE001 - any failure means the spec cannot be used
        return f"{type(err).__name__}: {err}"
    want = {k: tuple(v.shape) for k, v in probe.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    if want == got:
        return None
    diff = sorted(set(want) ^ set(got)) or sorted(k for k in want if want[k] != got[k])
    k = diff[0]
    return f"{k}: rebuilt {want.get(k, 'missing')}, saved {got.get(k, 'missing')}"


def schedule_to_dict(schedule: Schedule) -> dict[str, Any]:
    """``schedule.to_dict()``, checked to be read back by :func:`schedule_from_dict`.

    >>> from policyprune.sampling.schedules import EDMSchedule
    >>> schedule_to_dict(EDMSchedule([0.5, 2.0]))
    {'type': 'EDMSchedule', 'sigmas': [0.5, 2.0], 'sigma_data': 0.5}
    """
    from ..sampling.schedules import Schedule

    check_type("schedule", schedule, Schedule, "a Schedule (or None)")
    to_dict = getattr(schedule, "to_dict", None)
    if not callable(to_dict):
        classes = _schedule_classes().items()
        savable = sorted(k for k, c in classes if callable(getattr(c, "to_dict", None)))
        expected = f"a schedule with to_dict() / from_dict() (one of {savable})"
        raise InvalidValue("schedule", expected, type(schedule).__name__)
    data = to_dict()
    try:
        _canonical(data)
    except (TypeError, ValueError) as err:
        raise InvalidType("schedule.to_dict()", "JSON values", str(err)) from None
    # fails here, at save, rather than at the next load; a subclass must name its own class
    back = schedule_from_dict(data)
    if type(back) is not type(schedule):
        raise InvalidValue(
            "schedule",
            f"a schedule whose to_dict() rebuilds its own class ({type(schedule).__name__})",
            f"settings that rebuild a {type(back).__name__}",
        )
    return data


def _schedule_classes() -> dict[str, type[Schedule]]:
    from ..sampling.schedules import Schedule

    found: dict[str, type[Schedule]] = {}
    todo = [Schedule]
    while todo:
        cls = todo.pop()
        for sub in cls.__subclasses__():
            found.setdefault(sub.__name__, sub)
            todo.append(sub)
    return found


def schedule_from_dict(data: Any) -> Schedule:
    """The schedule of :func:`schedule_to_dict` settings (its class named by ``"type"``).

    >>> schedule_from_dict({"type": "EDMSchedule", "sigmas": [0.5, 2.0], "sigma_data": 0.5})
    EDMSchedule(num_steps=2, sigma_min=0.5, sigma_max=2, sigma_data=0.5)
    """
    classes = _schedule_classes()
    name = data.get("type") if isinstance(data, Mapping) else None
    cls = classes.get(name) if isinstance(name, str) else None
    from_dict = getattr(cls, "from_dict", None)
    if not callable(from_dict):
        raise InvalidValue(
            "schedule",
            f"settings {{'type': <one of {sorted(classes)} with from_dict>, ...}}",
            repr(name if isinstance(data, Mapping) else data),
        )
    try:
        return from_dict(data)
    except ValidationError:
        raise
    except (TypeError, ValueError) as err:
        raise InvalidValue("schedule", f"valid {name} settings", str(err)) from None


def _check_sampler(
    sampler: Mapping[str, Any] | None,
    model: nn.Module,
    adapter: Adapter,
    schedule: Schedule | None,
) -> dict[str, Any] | None:
    if sampler is None:
        return None
    from ..sampling.registry import SAMPLERS, build_sampler

    check_type("sampler", sampler, Mapping, "sampler settings {'kind': ..., 'nfe': ..., ...}")
    if sampler.get("kind") not in SAMPLERS:
        raise InvalidValue("sampler['kind']", f"one of {list(SAMPLERS)}", repr(sampler.get("kind")))
    check_int("sampler['nfe']", sampler.get("nfe"), low=1)
    settings = {str(k): v for k, v in sampler.items()}
    try:
        _canonical(settings)
    except (TypeError, ValueError) as err:
        raise InvalidType("sampler", "JSON values (numbers, strings, lists)", str(err)) from None
    options = {k: v for k, v in settings.items() if k not in ("kind", "nfe")}
    try:  # the settings must make a sampler of this model, now rather than at load
        build_sampler(model, adapter, settings["kind"], settings["nfe"], schedule, **options)
    except NotImplementedError:  # the adapter cannot build example inputs: shapes unknown
        pass
    except ValidationError:
        raise
    except (TypeError, ValueError) as err:
        raise InvalidValue(
            "sampler", "settings that build a sampler of this model", str(err)
        ) from None
    return settings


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


@dataclass(frozen=True)
class PruneMeta:
    """What a saved directory says about itself (:func:`read_prune_meta`).

    ``result``: the :class:`PruneResult` (``result.adapter`` names the family); ``model``: the
    adapter's description of the unpruned model (``None`` when the save has none: a generic
    model, or a directory older than format version 3); ``schedule``: the saved schedule or
    ``None``; ``sampler``: the saved sampler settings (``{"kind", "nfe", ...}``) or ``None``.

    >>> PruneMeta(PruneResult("dpt", "1:2", {"decoder": [0]}, {"decoder": 2}), None, None,
    ...           None).family
    'dpt'
    """

    result: PruneResult
    model: dict[str, Any] | None
    schedule: Schedule | None
    sampler: dict[str, Any] | None

    @property
    def family(self) -> str:
        """The adapter (model family) name the directory was saved with."""
        return self.result.adapter


def _read_files(directory: str | os.PathLike) -> tuple[Path, dict[str, bytes]]:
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
    return src, blobs


def _read_block(path: Path, text: bytes, result: PruneResult) -> dict[str, Any] | None:
    # The version-3 block (None before version 3); from_json already parsed the JSON.
    if result.version < 3:
        return None
    data = json.loads(text.decode("utf-8"))
    block = {k: data.get(k) for k in META_FIELDS}
    for key in ("model", "sampler"):
        if block[key] is not None and not isinstance(block[key], dict):
            problem = f"{key!r} is {type(block[key]).__name__}, expected an object or null"
            raise CorruptArtifact(path, problem, _RESAVE)
    return block


def _check_block(src: Path, block: dict[str, Any] | None, meta: Mapping[str, str]) -> None:
    saved = meta.get(_META_KEY)
    if saved is None:  # weights of a save before version 3: nothing to compare
        if block is not None and any(v is not None for v in block.values()):
            raise CorruptArtifact(
                src / RESULT,
                "a model / schedule / sampler block the weights were not saved with",
                _RESAVE,
            )
        return
    if block is None:
        raise CorruptArtifact(
            src / RESULT,
            "no model / schedule / sampler block, but the weights were saved with one "
            "(replaced by an older prune.json?)",
            _RESAVE,
        )
    if _digest(_canonical(block).encode()) != saved:
        raise CorruptArtifact(
            src / RESULT,
            "its model / schedule / sampler block differs from the one the weights were saved "
            "with (edited by hand?)",
            _RESAVE,
        )


def read_prune_meta(directory: str | os.PathLike) -> PruneMeta:
    """The family, model description, schedule and sampler settings of a saved directory,
    without building the model (:func:`load_pruned` checks the weights themselves).

    >>> import tempfile
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> from policyprune import PruneConfig, finalize, insert_gates
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> _ = insert_gates(m, PruneConfig(scheme="1:2"))
    >>> pruned, result = finalize(m)
    >>> out = save_pruned(pruned, result, tempfile.mkdtemp() + "/p",
    ...     schedule=DiscreteSchedule.make(100, clip_sample=1.0),
    ...     sampler={"kind": "consistency", "nfe": 2, "skip": 10})
    >>> meta = read_prune_meta(out)
    >>> meta.family, meta.model["kwargs"]["n_layer"], meta.schedule.num_steps, meta.sampler["nfe"]
    ('dpt', 2, 100, 2)
    """
    src, blobs = _read_files(directory)
    result, block, _, _ = _parse(src, blobs, check_digest=False)
    if block is None:
        return PruneMeta(result, None, None, None)
    schedule = None
    if block["schedule"] is not None:
        try:
            schedule = schedule_from_dict(block["schedule"])
        except ValidationError as err:
            problem = f"its schedule is not usable ({err})"
            raise CorruptArtifact(src / RESULT, problem, _RESAVE) from None
    return PruneMeta(result, block["model"], schedule, block["sampler"])


def _parse(
    src: Path, blobs: dict[str, bytes], check_digest: bool = True
) -> tuple[PruneResult, dict[str, Any] | None, dict[str, Tensor], dict[str, str]]:
    result = _read_result(src / RESULT, blobs[RESULT])
    state, meta = _read_weights(src / WEIGHTS, blobs[WEIGHTS])
    if result.version >= 2 and check_digest:
        if result.digest is None:
            problem = f"version {result.version} without the weights digest"
            raise CorruptArtifact(src / RESULT, problem, _RESAVE)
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
    block = _read_block(src / RESULT, blobs[RESULT], result)
    _check_block(src, block, meta)
    return result, block, state, meta


def load_pruned(
    unpruned: nn.Module | str | os.PathLike,
    directory: str | os.PathLike | None = None,
    *,
    adapter: Adapter | str | None = None,
) -> tuple[nn.Module, PruneResult]:
    """Rebuild a pruned model from a saved directory: ``load_pruned(dir)`` (the directory
    describes its model: the bundled families) or ``load_pruned(unpruned, dir)``.

    ``unpruned``, when given, is an unpruned model of the saved architecture: it is cut in
    place and loaded strictly from ``model.safetensors``. Without it the adapter named in
    ``prune.json`` builds the model from the saved description (in the saved weights' dtype,
    in training mode as any new module: ``.eval()`` it before sampling); a directory without one (a generic model, or saved before format version 3) is an
    :class:`~policyprune.errors.InvalidValue` saying to pass the model. Checked first (nothing
    is cut when they fail): both files readable, the weights' digest equals the one in
    ``prune.json`` (version 2 and later), ``kept`` and the model / schedule / sampler block
    equal the ones the weights were saved with. Any problem is a
    :class:`~policyprune.errors.CorruptArtifact` (a ``ValueError``) naming the file, or an
    :class:`~policyprune.errors.InvalidValue` when ``unpruned`` is not the saved architecture.
    ``adapter``: as for :func:`save_pruned`. The saved schedule: :func:`read_prune_meta`.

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
    >>> rebuilt, _ = load_pruned(out)  # or built from prune.json's description
    >>> type(rebuilt).__name__, len(rebuilt.decoder.layers)
    ('TransformerForDiffusion', 1)
    """
    if directory is None:
        if isinstance(unpruned, nn.Module):
            raise TypeError("load_pruned(unpruned, directory): missing the directory")
        check_type("directory", unpruned, (str, os.PathLike), "a directory written by save_pruned")
        directory, model = unpruned, None
    else:
        check_type("unpruned", unpruned, nn.Module, "a fresh, unpruned nn.Module")
        model = unpruned
    src, blobs = _read_files(directory)  # type: ignore[arg-type]
    result, block, state, _ = _parse(src, blobs)
    if model is None:
        model = _rebuild(src, result, block, state, adapter)
    _cut(model, result, src, adapter)
    _load_state(model, state, src / WEIGHTS)
    return model, result


def _rebuild(
    src: Path,
    result: PruneResult,
    block: dict[str, Any] | None,
    state: Mapping[str, Tensor],
    adapter: Adapter | str | None,
) -> nn.Module:
    spec = None if block is None else block["model"]
    if spec is None:
        why = (
            f"version {result.version} (written before saves described their model)"
            if block is None
            else f"none: adapter {result.adapter!r} records no constructor arguments"
        )
        raise InvalidValue(
            "unpruned", f"a model description in {src / RESULT}", why, _PASS_MODEL
        )
    if isinstance(adapter, Adapter):
        found = adapter
    elif adapter is not None or result.adapter in available_adapters():
        found = get_adapter(adapter or result.adapter)
    else:
        raise InvalidValue(
            "adapter", f"the registered adapter {result.adapter!r}", "not registered", _PASS_MODEL
        )
    if found.name != result.adapter:
        raise InvalidValue("adapter", f"the adapter {result.adapter!r}", repr(found.name))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the constructor warned when the model was made
            model = found.build_model(spec)
    except ValidationError:
        raise
    except (TypeError, ValueError, NotImplementedError) as err:
        raise InvalidValue(
            "unpruned", f"a model built from {src / RESULT}", f"{type(err).__name__}: {err}",
            _PASS_MODEL,
        ) from None
    dtypes = {v.dtype for v in state.values() if v.is_floating_point()}
    if len(dtypes) == 1:  # saved in half precision: rebuild in it
        model = model.to(dtypes.pop())
    return model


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


__all__ = [
    "RESULT",
    "WEIGHTS",
    "PruneMeta",
    "load_pruned",
    "read_prune_meta",
    "save_pruned",
    "schedule_from_dict",
    "schedule_to_dict",
]
