"""Read a Diffusion Policy workspace checkpoint (``.ckpt``) without running any of its code.

real-stanford/diffusion_policy saves ``torch.save(payload, f, pickle_module=dill)`` with
``payload = {'cfg': OmegaConf DictConfig, 'state_dicts': {'model', 'ema_model', 'optimizer'},
'pickles': {name: dill bytes}}``. ``torch.load`` would unpickle it with arbitrary code
execution; ``torch.load(weights_only=True)`` refuses the OmegaConf classes. This module opens
torch's zip archive itself (``data.pkl`` plus ``data/<storage id>`` files) with a restricted
unpickler that resolves ONLY these globals:

* ``collections.OrderedDict`` / ``defaultdict``, builtins ``set``, ``frozenset``, ``slice``,
  ``complex``; ``_codecs.encode`` (latin-1 only: protocol 2's ``bytes``);
* ``torch._utils._rebuild_tensor_v2`` / ``_rebuild_parameter`` and the ``torch.*Storage`` types
  (tensors are rebuilt by this module from the raw storage bytes, nothing of torch's pickle
  machinery runs);
* omegaconf ``DictConfig`` / ``ListConfig`` / ``ContainerMetadata`` / ``Metadata`` and the leaf
  nodes (``AnyNode``, ``StringNode``, ...): stand-ins record their state, which is turned into
  plain ``dict`` / ``list`` / values (omegaconf is not imported, nothing is resolved);
* ``typing.Any``; a few builtin types (``dict``, ``list``, ``str``, ...), by name or through
  ``dill._dill._load_type``.

Anything else raises :class:`UnsafeCheckpoint` naming the global. ``pickles`` entries (nested
dill pickles: ``global_step``, ``epoch``, ``_output_dir``) are dropped unread; their names are
listed in ``meta.skipped_pickles``.

:func:`load_checkpoint` then builds our :class:`~policyprune.adapters.dpt.TransformerForDiffusion`
from ``cfg.policy.model`` (EMA weights by default), the DDPM schedule from
``cfg.policy.noise_scheduler``, and the normaliser from ``normalizer.params_dict.*``. Low-dim
transformer policies are supported; image (hybrid) policies are refused with a clear error (their
observation encoder is not mapped yet), U-Net policies too (depth pruning needs a transformer).

:func:`write_checkpoint` writes a compressed student back in the same layout, for Diffusion
Policy's own eval scripts: the source's config with the student's depth and a diffusers
``DDIMScheduler`` that visits the student's positions, the source's policy state with the
student's ``model.*`` weights; no optimizer state and no pickles.

Example:
    >>> import tempfile, torch
    >>> path = tempfile.mktemp(suffix=".ckpt")
    >>> torch.save({"state_dicts": {}}, path)
    >>> load_checkpoint(path)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: checkpoint: expected a Diffusion Policy workspace (keys 'cfg', 'state_dicts', 'pickles'), got a dict with keys ['state_dicts']
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import pickle
import re
import warnings
import zipfile
from collections import OrderedDict, defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from policyprune.errors import InvalidType, InvalidValue
from policyprune.sampling.schedules import DiscreteSchedule

from .model import TransformerForDiffusion

if TYPE_CHECKING:
    from policyprune.prune import PruneResult

__all__ = [
    "CheckpointMeta",
    "DiffusionPolicyCheckpoint",
    "Normalizer",
    "UnsafeCheckpoint",
    "ddim_steps_offset",
    "load_checkpoint",
    "load_diffusion_policy",
    "read_workspace",
    "write_checkpoint",
    "write_diffusion_policy",
]


class UnsafeCheckpoint(InvalidValue):
    """The checkpoint's pickle asks for a global outside the allow-list (never resolved)."""


# ---- the restricted unpickler --------------------------------------------------------------
_STORAGE_DTYPES = {
    "FloatStorage": torch.float32,
    "DoubleStorage": torch.float64,
    "HalfStorage": torch.float16,
    "BFloat16Storage": torch.bfloat16,
    "LongStorage": torch.int64,
    "IntStorage": torch.int32,
    "ShortStorage": torch.int16,
    "CharStorage": torch.int8,
    "ByteStorage": torch.uint8,
    "BoolStorage": torch.bool,
    "ComplexFloatStorage": torch.complex64,
    "ComplexDoubleStorage": torch.complex128,
}
# dill pickles some builtin types by name; only these harmless ones are mapped.
_DILL_TYPES = {
    "dict": dict,
    "list": list,
    "tuple": tuple,
    "set": set,
    "frozenset": frozenset,
    "str": str,
    "int": int,
    "float": float,
    "bool": bool,
    "bytes": bytes,
    "NoneType": type(None),
    "object": object,
}
_OMEGACONF_CONTAINERS = {"omegaconf.dictconfig.DictConfig", "omegaconf.listconfig.ListConfig"}
_OMEGACONF_NODES = {
    "omegaconf.base.ContainerMetadata",
    "omegaconf.base.Metadata",
    *(
        f"omegaconf.nodes.{n}"
        for n in (
            "AnyNode",
            "StringNode",
            "IntegerNode",
            "FloatNode",
            "BooleanNode",
            "BytesNode",
            "PathNode",
        )
    ),
}


class _Recorded:
    """Stand-in for an omegaconf class: keeps the state ``BUILD`` gives it, runs nothing."""

    qualname = ""

    def __init__(self, *args: Any) -> None:
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state


def _stand_in(qualname: str) -> type:
    return type(qualname.rsplit(".", 1)[1], (_Recorded,), {"qualname": qualname})


_STAND_INS = {q: _stand_in(q) for q in sorted(_OMEGACONF_CONTAINERS | _OMEGACONF_NODES)}


def _latin1_encode(obj: Any, encoding: str = "utf-8") -> bytes:
    # Protocol 2 writes bytes as _codecs.encode(str, 'latin1'); no other codec is looked up.
    if not isinstance(obj, str) or encoding.lower() not in ("latin1", "latin-1"):
        raise UnsafeCheckpoint(
            "_codecs.encode", "a (str, 'latin1') bytes literal", f"({type(obj).__name__}, ...)"
        )
    return obj.encode("latin-1")


def _load_type(name: Any) -> type:
    if name not in _DILL_TYPES:
        raise UnsafeCheckpoint("dill._dill._load_type", f"one of {sorted(_DILL_TYPES)}", repr(name))
    return _DILL_TYPES[name]


@dataclasses.dataclass(frozen=True)
class _Storage:
    """A storage read from the archive: a flat tensor of ``dtype``."""

    flat: Tensor


def _rebuild_tensor(
    storage: Any,
    offset: int,
    size: tuple,
    stride: tuple,
    requires_grad: bool = False,
    backward_hooks: Any = None,
    metadata: Any = None,
) -> Tensor:
    if not isinstance(storage, _Storage):
        raise UnsafeCheckpoint("_rebuild_tensor_v2 storage", "a storage of the archive", storage)
    if not (isinstance(offset, int) and all(isinstance(v, int) for v in (*size, *stride))):
        raise UnsafeCheckpoint("_rebuild_tensor_v2", "int offset/size/stride", (offset, size))
    flat = storage.flat
    if all(n > 0 for n in size):  # the last element must lie inside the storage
        last = offset + sum((n - 1) * st for n, st in zip(size, stride))
        if offset < 0 or last >= flat.numel():
            raise InvalidValue(
                "checkpoint tensor", f"inside its storage of {flat.numel()} elements", size
            )
    return torch.as_strided(flat, tuple(size), tuple(stride), offset)


def _rebuild_parameter(data: Any, requires_grad: bool = False, backward_hooks: Any = None) -> Any:
    if not isinstance(data, Tensor):
        raise UnsafeCheckpoint("_rebuild_parameter data", "a tensor", type(data).__name__)
    return data  # kept a plain tensor: these are weights to copy, not module parameters


_ALLOWED: dict[str, Any] = {
    "collections.OrderedDict": OrderedDict,
    "collections.defaultdict": defaultdict,
    "builtins.set": set,
    "builtins.frozenset": frozenset,
    "builtins.slice": slice,
    "builtins.complex": complex,
    "_codecs.encode": _latin1_encode,
    "typing.Any": Any,
    "dill._dill._load_type": _load_type,
    "torch._utils._rebuild_tensor_v2": _rebuild_tensor,
    "torch._utils._rebuild_parameter": _rebuild_parameter,
    **_STAND_INS,
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, data: bytes, archive: zipfile.ZipFile, prefix: str) -> None:
        super().__init__(io.BytesIO(data))
        self.archive = archive
        self.prefix = prefix
        self.storages: dict[str, _Storage] = {}

    def find_class(self, module: str, name: str) -> Any:
        qualname = f"{module}.{name}"
        if qualname in _ALLOWED:
            return _ALLOWED[qualname]
        if module in ("builtins", "__builtin__") and name in _DILL_TYPES:
            return _DILL_TYPES[name]  # a plain pickle names the config's types directly
        if module == "__builtin__" and name in ("long", "unicode"):
            return int if name == "long" else str  # protocol 2's Python 2 spellings
        if module == "torch" and name in _STORAGE_DTYPES:
            return ("storage type", name)  # a marker; persistent_load reads its dtype
        raise UnsafeCheckpoint(
            "checkpoint pickle",
            "only tensors, plain containers and the OmegaConf config",
            f"a reference to the global {qualname!r} (refused, nothing was run)",
        )

    def persistent_load(self, pid: Any) -> Any:
        # torch's zip format: ('storage', storage type, key, location, numel)
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise UnsafeCheckpoint("persistent id", "('storage', type, key, location, n)", pid)
        _, kind, key, _location, numel = pid
        if not (isinstance(kind, tuple) and kind[0] == "storage type"):
            raise UnsafeCheckpoint("storage type", "a torch.*Storage", kind)
        if not (isinstance(key, str) and key.isalnum() and isinstance(numel, int)):
            raise UnsafeCheckpoint("storage key", "an alphanumeric key and an int size", key)
        if key not in self.storages:
            dtype = _STORAGE_DTYPES[kind[1]]
            raw = self.archive.read(f"{self.prefix}data/{key}")
            size = torch.empty((), dtype=dtype).element_size()
            if len(raw) != numel * size:
                raise InvalidValue(
                    f"checkpoint storage {key}", f"{numel * size} bytes", f"{len(raw)} bytes"
                )
            flat = (
                torch.frombuffer(bytearray(raw), dtype=dtype)
                if raw
                else torch.empty(0, dtype=dtype)
            )
            self.storages[key] = _Storage(flat)
        return self.storages[key]


def _plain(obj: Any) -> Any:
    """omegaconf stand-ins -> plain dict / list / values (``_content`` / ``_val``); the
    ``_parent`` back-references are not followed."""
    if isinstance(obj, _Recorded):
        state = obj.state if isinstance(obj.state, Mapping) else {}
        if obj.qualname in _OMEGACONF_CONTAINERS:
            content = state.get("_content")
            if isinstance(content, Mapping):
                return {k: _plain(v) for k, v in content.items()}
            if isinstance(content, list):
                return [_plain(v) for v in content]
            return content  # None, "???" (missing) or an interpolation string
        return _plain(state.get("_val"))
    if isinstance(obj, (dict, OrderedDict)):
        return type(obj)((k, _plain(v)) for k, v in obj.items())
    if isinstance(obj, list):
        return [_plain(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_plain(v) for v in obj)
    return obj


def read_workspace(path: str | os.PathLike) -> dict[str, Any]:
    """The payload of a workspace ``.ckpt`` as plain data, read with the restricted unpickler.

    Returns ``{'cfg': dict, 'state_dicts': {...}, 'skipped_pickles': [names]}``; tensors are
    rebuilt from the archive's storages. Raises :class:`UnsafeCheckpoint` naming any global
    outside the allow-list, and ``InvalidValue`` when the file is not a torch zip archive or
    not a workspace payload.
    """
    path = Path(path)
    if not path.is_file():
        raise InvalidValue("checkpoint", "an existing .ckpt file", str(path))
    if not zipfile.is_zipfile(path):
        raise InvalidValue(
            "checkpoint",
            "a torch.save zip archive (Diffusion Policy workspace .ckpt)",
            f"{path.name}: not a zip archive (a legacy torch.save file or something else)",
        )
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkl) != 1:
            raise InvalidValue("checkpoint", "one data.pkl in the archive", f"{len(pkl)} in {path}")
        prefix = pkl[0][: -len("data.pkl")]
        order = prefix + "byteorder"
        if order in names and archive.read(order).decode().strip() != "little":
            raise InvalidValue("checkpoint byteorder", "little", archive.read(order).decode())
        try:
            payload = _RestrictedUnpickler(archive.read(pkl[0]), archive, prefix).load()
        except InvalidValue:
            raise
        except Exception as err:  # a malformed pickle or archive, not a refused global
            raise InvalidValue(
                "checkpoint", "a readable torch.save pickle", f"{type(err).__name__}: {err}"
            ) from err
    if not isinstance(payload, Mapping) or not {"cfg", "state_dicts"} <= set(payload):
        found = (
            f"a dict with keys {sorted(map(str, payload))}"
            if isinstance(payload, Mapping)
            else f"a {type(payload).__name__}"
        )
        raise InvalidValue(
            "checkpoint",
            "a Diffusion Policy workspace (keys 'cfg', 'state_dicts', 'pickles')",
            found,
        )
    pickles = payload.get("pickles") or {}
    return {
        "cfg": _plain(payload["cfg"]),
        "state_dicts": payload["state_dicts"],
        # Nested dill pickles: never unpickled, only their names are kept.
        "skipped_pickles": sorted(map(str, pickles)) if isinstance(pickles, Mapping) else [],
    }


# ---- what the checkpoint holds ---------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Normalizer:
    """Diffusion Policy's ``LinearNormalizer``: per field ``x * scale + offset``.

    ``params[field] = (scale, offset)`` over the last dimension; ``stats[field]`` holds the
    input statistics (``min``/``max``/``mean``/``std``) where the checkpoint has them.

    >>> n = Normalizer({"action": (torch.tensor([2.0]), torch.tensor([1.0]))}, {})
    >>> n.unnormalize("action", n.normalize("action", torch.tensor([[3.0]])))
    tensor([[3.]])
    """

    params: dict[str, tuple[Tensor, Tensor]]
    stats: dict[str, dict[str, Tensor]]

    def _get(self, field: str) -> tuple[Tensor, Tensor]:
        if field not in self.params:
            raise InvalidValue("normalizer field", f"one of {sorted(self.params)}", repr(field))
        return self.params[field]

    def normalize(self, field: str, x: Tensor) -> Tensor:
        """``x * scale + offset`` (x (..., D))."""
        scale, offset = self._get(field)
        return x * scale.to(x) + offset.to(x)

    def unnormalize(self, field: str, x: Tensor) -> Tensor:
        """``(x - offset) / scale`` (x (..., D))."""
        scale, offset = self._get(field)
        return (x - offset.to(x)) / scale.to(x)

    def normalize_obs(self, obs: Tensor) -> Tensor:
        """Low-dim observations (B, To, Do) into the denoiser's condition space."""
        return self.normalize("obs", obs)

    def unnormalize_action(self, action: Tensor) -> Tensor:
        """Denoiser actions (B, T, Da) back to the environment's units."""
        return self.unnormalize("action", action)


@dataclasses.dataclass(frozen=True)
class CheckpointMeta:
    """Sizes and names read from the config."""

    horizon: int
    n_obs_steps: int
    n_action_steps: int
    obs_as_cond: bool
    pred_action_steps_only: bool
    num_inference_steps: int | None
    workspace_class: str
    policy_class: str
    model_class: str
    scheduler_class: str
    weights: str  # "ema_model" or "model"
    skipped_pickles: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class DiffusionPolicyCheckpoint:
    """:func:`load_checkpoint`'s result."""

    denoiser: TransformerForDiffusion
    schedule: DiscreteSchedule
    normalizer: Normalizer
    obs_encoder: Any  # image policies only (not supported yet: always None)
    meta: CheckpointMeta
    config: dict[str, Any]  # the whole workspace config, plain
    model_kwargs: dict[str, Any]  # TransformerForDiffusion(**model_kwargs) rebuilds the denoiser

    def dataset_hints(self) -> dict[str, Any]:
        """How the workspace's ``task.dataset`` built observations and its split, as
        ``{"obs_keys": "keypoint,state:2" | None, "action_key": str, "val_ratio": float,
        "split_seed": int}`` (:func:`policyprune.compress.windows.parse_obs_keys` syntax).
        Push-T's ``PushTLowdimDataset`` concatenates the flattened ``obs_key`` (keypoints) with
        the first two columns of ``state_key`` (the agent position); a dataset class not known
        here gives ``obs_keys=None`` (the caller must say).

        >>> from types import SimpleNamespace
        >>> cfg = {"task": {"dataset": {"_target_": "x.PushTLowdimDataset", "obs_key": "keypoint",
        ...        "state_key": "state", "action_key": "action", "val_ratio": 0.02, "seed": 42}}}
        >>> DiffusionPolicyCheckpoint.dataset_hints(SimpleNamespace(config=cfg))["obs_keys"]
        'keypoint,state:2'
        """
        task = self.config.get("task") if isinstance(self.config, Mapping) else None
        ds = task.get("dataset") if isinstance(task, Mapping) else None
        ds = ds if isinstance(ds, Mapping) else {}
        target = _short(ds.get("_target_")) if ds else ""
        obs_keys = None
        if target == "PushTLowdimDataset":
            obs_keys = f"{ds.get('obs_key', 'keypoint')},{ds.get('state_key', 'state')}:2"
        elif isinstance(ds.get("obs_key"), str) and "state_key" not in ds:
            obs_keys = ds["obs_key"]
        return {
            "obs_keys": obs_keys,
            "action_key": str(ds.get("action_key", "action")),
            "val_ratio": float(ds.get("val_ratio", 0.02)),
            "split_seed": int(ds.get("seed", 42)),
            "dataset_class": target or None,
        }


_MODEL_FIELDS = {
    "input_dim",
    "output_dim",
    "horizon",
    "n_obs_steps",
    "cond_dim",
    "n_layer",
    "n_head",
    "n_emb",
    "p_drop_emb",
    "p_drop_attn",
    "causal_attn",
    "time_as_cond",
    "obs_as_cond",
    "n_cond_layers",
}
_SCHEDULER_FIELDS = {
    "num_train_timesteps",
    "beta_start",
    "beta_end",
    "beta_schedule",
    "trained_betas",
    "variance_type",
    "clip_sample",
    "clip_sample_range",
    "prediction_type",
    "thresholding",
    "dynamic_thresholding_ratio",
    "sample_max_value",
    "timestep_spacing",
    "steps_offset",
    "rescale_betas_zero_snr",
    "set_alpha_to_one",
}
_SCHEDULERS = ("DDPMScheduler", "DDIMScheduler")
_PLACEHOLDERS = ("_dummy_variable", "mask_generator._dummy_variable")


def _short(target: Any) -> str:
    return str(target).rsplit(".", 1)[-1] if target else "?"


def _section(cfg: Mapping[str, Any], path: str) -> dict[str, Any]:
    node: Any = cfg
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise InvalidValue(f"cfg.{path}", "a section of the workspace config", "missing")
        node = node[part]
    if not isinstance(node, Mapping):
        raise InvalidValue(f"cfg.{path}", "a mapping", type(node).__name__)
    return dict(node)


def _known(section: dict[str, Any], fields: set[str], where: str) -> dict[str, Any]:
    out = {}
    for key, value in section.items():
        if key == "_target_":
            continue
        if key not in fields:
            warnings.warn(
                f"cfg.{where}.{key}: unknown field (not one of {where}'s arguments), ignored",
                stacklevel=3,
            )
            continue
        if isinstance(value, str) and "${" in value:
            raise InvalidValue(f"cfg.{where}.{key}", "a resolved value", repr(value))
        out[key] = value
    return out


def _schedule(cfg: Mapping[str, Any]) -> tuple[DiscreteSchedule, str]:
    section = _section(cfg, "policy.noise_scheduler")
    cls = _short(section.get("_target_"))
    if cls not in _SCHEDULERS:
        raise InvalidValue("cfg.policy.noise_scheduler._target_", f"one of {_SCHEDULERS}", cls)
    kw = _known(section, _SCHEDULER_FIELDS, "policy.noise_scheduler")
    for field, harmless in (
        ("trained_betas", None),
        ("thresholding", False),
        ("rescale_betas_zero_snr", False),
    ):
        if kw.get(field, harmless) not in (harmless,):
            raise InvalidValue(
                f"cfg.policy.noise_scheduler.{field}",
                f"{harmless!r} (the only value DiscreteSchedule models)",
                repr(kw[field]),
            )
    clip = kw.get("clip_sample", True)  # diffusers' default
    clip_range = float(kw.get("clip_sample_range", 1.0))
    schedule = DiscreteSchedule.make(
        num_train_timesteps=int(kw.get("num_train_timesteps", 1000)),
        beta_schedule=str(kw.get("beta_schedule", "linear")),
        beta_start=float(kw.get("beta_start", 1e-4)),
        beta_end=float(kw.get("beta_end", 0.02)),
        prediction_type=str(kw.get("prediction_type", "epsilon")),
        clip_sample=clip_range if clip else None,
    )
    return schedule, cls


def _normalizer(state: Mapping[str, Tensor]) -> tuple[Normalizer, set[str]]:
    prefix = "normalizer.params_dict."
    fields: dict[str, dict[str, Tensor]] = {}
    used = set()
    for key, value in state.items():
        if key.startswith(prefix):
            field, _, rest = key[len(prefix) :].partition(".")
            fields.setdefault(field, {})[rest] = value
            used.add(key)
    params, stats = {}, {}
    for field, entries in fields.items():
        if "scale" not in entries or "offset" not in entries:
            raise InvalidValue(
                f"normalizer.params_dict.{field}", "'scale' and 'offset'", sorted(entries)
            )
        params[field] = (entries["scale"].clone(), entries["offset"].clone())
        stats[field] = {
            k.removeprefix("input_stats."): v.clone()
            for k, v in entries.items()
            if k.startswith("input_stats.")
        }
    return Normalizer(params, stats), used


def load_checkpoint(path: str | os.PathLike, ema: bool = True) -> DiffusionPolicyCheckpoint:
    """Load a low-dim DP-T workspace checkpoint safely; see the module doc.

    Args:
        path: the workspace ``.ckpt`` (``torch.save(..., pickle_module=dill)``).
        ema: use ``state_dicts['ema_model']`` (the weights Diffusion Policy evaluates with);
            falls back to ``model`` with a warning when the checkpoint has no EMA copy.

    Raises ``InvalidValue`` for a file that is not a workspace (saying what it found), a
    U-Net policy ("depth pruning needs a transformer denoiser; found ConditionalUnet1D"), an
    image policy, or weights that do not fit the config; :class:`UnsafeCheckpoint` for a
    pickle that references any global outside the allow-list. Unknown config fields warn.

    >>> import pathlib, tempfile
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "latest.ckpt"
    >>> _ = path.write_bytes(b"not a zip")
    >>> try:
    ...     load_checkpoint(path)
    ... except ValueError as err:
    ...     print(str(err).split(": ")[-1])
    not a zip archive (a legacy torch.save file or something else)
    """
    if not isinstance(ema, bool):
        raise InvalidType("ema", "a bool", type(ema).__name__)
    payload = read_workspace(path)
    cfg = payload["cfg"]
    if not isinstance(cfg, Mapping):
        raise InvalidValue("cfg", "an OmegaConf mapping", type(cfg).__name__)
    policy = _section(cfg, "policy")
    policy_cls = _short(policy.get("_target_"))
    model_section = policy.get("model")
    model_cls = _short(model_section.get("_target_")) if isinstance(model_section, Mapping) else ""
    if "Unet" in policy_cls or "Unet" in model_cls:
        found = model_cls if model_cls not in ("", "?") else policy_cls
        raise InvalidValue(
            "cfg.policy",
            "a transformer denoiser",
            found,
            message=f"depth pruning needs a transformer denoiser; found {found}",
        )
    if "Image" in policy_cls or "Hybrid" in policy_cls or "obs_encoder" in policy:
        raise InvalidValue(
            "cfg.policy._target_",
            "a low-dim transformer policy (DiffusionTransformerLowdimPolicy)",
            policy_cls,
            "image policies' observation encoders are not supported yet",
        )
    if model_cls != "TransformerForDiffusion":
        raise InvalidValue("cfg.policy.model._target_", "TransformerForDiffusion", model_cls)
    kwargs = _known(dict(model_section), _MODEL_FIELDS, "policy.model")
    schedule, scheduler_cls = _schedule(cfg)

    state_dicts = payload["state_dicts"]
    if not isinstance(state_dicts, Mapping):
        raise InvalidValue("state_dicts", "a mapping", type(state_dicts).__name__)
    which = "ema_model" if ema and "ema_model" in state_dicts else "model"
    if ema and which == "model":
        warnings.warn("checkpoint has no 'ema_model' weights; using 'model'", stacklevel=2)
    if which not in state_dicts or not isinstance(state_dicts[which], Mapping):
        raise InvalidValue(
            "state_dicts", f"a '{which}' state_dict", f"keys {sorted(map(str, state_dicts))}"
        )
    state = state_dicts[which]
    weights = {k[len("model.") :]: v for k, v in state.items() if k.startswith("model.")}
    normalizer, used = _normalizer(state)
    # Upstream's ModuleAttrMixin gives the policy and its mask generator an empty
    # `_dummy_variable` parameter (a device probe); nothing else may be left unread.
    used |= {k for k in _PLACEHOLDERS if k in state and state[k].numel() == 0}
    left = [k for k in state if not k.startswith("model.") and k not in used]
    if left:
        raise InvalidValue(
            f"state_dicts['{which}']", "only model.* and normalizer.* keys", f"also {left[:5]}"
        )
    for field in ("action",) + (("obs",) if kwargs.get("obs_as_cond", False) else ()):
        if field not in normalizer.params:
            raise InvalidValue(
                "normalizer.params_dict", f"a '{field}' field", sorted(normalizer.params)
            )
    with torch.device("cpu"):
        denoiser = TransformerForDiffusion(**kwargs)
    result = denoiser.load_state_dict(weights, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise InvalidValue(
            f"state_dicts['{which}'] model.*",
            "the keys of TransformerForDiffusion(**cfg.policy.model)",
            f"missing {result.missing_keys[:5]}, unexpected {result.unexpected_keys[:5]}",
        )
    denoiser.eval()

    def num(name: str, default: Any = None) -> Any:
        # cfg.policy.<name>, else the top-level cfg.<name> (upstream sets both), else default
        value = policy.get(name, cfg.get(name, default))
        value = default if value is None else value
        if value is None or isinstance(value, str):
            raise InvalidValue(f"cfg.policy.{name}", "a resolved value", repr(value))
        return value

    meta = CheckpointMeta(
        horizon=int(num("horizon", kwargs.get("horizon"))),
        n_obs_steps=int(num("n_obs_steps", kwargs.get("n_obs_steps"))),
        n_action_steps=int(num("n_action_steps")),
        obs_as_cond=bool(num("obs_as_cond", kwargs.get("obs_as_cond", False))),
        pred_action_steps_only=bool(num("pred_action_steps_only", False)),
        num_inference_steps=policy.get("num_inference_steps"),
        workspace_class=_short(cfg.get("_target_")),
        policy_class=policy_cls,
        model_class=model_cls,
        scheduler_class=scheduler_cls,
        weights=which,
        skipped_pickles=tuple(payload["skipped_pickles"]),
    )
    return DiffusionPolicyCheckpoint(
        denoiser, schedule, normalizer, None, meta, dict(cfg), dict(kwargs)
    )


#: ``policyprune.load_diffusion_policy`` (a lazy alias).
load_diffusion_policy = load_checkpoint


# ---- writing a student back -----------------------------------------------------------------------
_DDIM_TARGET = "diffusers.schedulers.scheduling_ddim.DDIMScheduler"
_WRITE_FORMAT = "policyprune.dp-writeback/1"
# The named arguments of upstream's transformer policies: any other key of cfg.policy is passed
# on to ``noise_scheduler.step(...)`` (both classes keep their ``**kwargs`` for it).
_POLICY_ARGS = {
    "DiffusionTransformerLowdimPolicy": {
        "_target_", "model", "noise_scheduler", "horizon", "obs_dim", "action_dim",
        "n_action_steps", "n_obs_steps", "num_inference_steps", "obs_as_cond",
        "pred_action_steps_only",
    },
    "DiffusionTransformerHybridImagePolicy": {
        "_target_", "shape_meta", "noise_scheduler", "horizon", "n_action_steps", "n_obs_steps",
        "num_inference_steps", "crop_shape", "obs_encoder_group_norm", "eval_fixed_crop",
        "n_layer", "n_cond_layers", "n_head", "n_emb", "p_drop_emb", "p_drop_attn",
        "causal_attn", "time_as_cond", "obs_as_cond", "pred_action_steps_only",
    },
}  # fmt: skip
# keyword arguments of DDIMScheduler.step that a config may set (diffusers 0.11 to today)
_DDIM_STEP_KWARGS = {"eta", "use_clipped_model_output"}
# Carried over from the source's scheduler when it has them. Fields diffusers 0.11.1 (upstream's
# pinned version) lacks, such as ``timestep_spacing``, are written only where the source had
# them: that DDIMScheduler refuses unknown arguments.
_DDIM_CARRIED = ("trained_betas", "clip_sample_range", "thresholding", "rescale_betas_zero_snr")
_STACKS = ("decoder.layers.", "encoder.layers.")


def ddim_steps_offset(positions: Sequence[int], num_train_timesteps: int) -> int:
    """The ``steps_offset`` with which diffusers' ``DDIMScheduler`` (default "leading" spacing,
    ``set_alpha_to_one=True``) visits exactly ``positions`` (position ``n`` = timestep ``n - 1``)
    and then the clean sample, in ``K = len(positions)`` steps.

    ``set_timesteps(K)`` gives timesteps ``offset + r * (K - 1 - k)`` (``r = T // K``) and each
    step goes ``r`` timesteps down, the last one below 0 (alpha_bar 1): so the positions must be
    ``r`` apart with the last in ``[1, r]``. Others raise ``InvalidValue`` naming them.

    >>> ddim_steps_offset([95, 70, 45, 20], 100)
    19
    >>> ddim_steps_offset([100, 80, 50, 30], 100)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: positions: expected 4 positions 25 apart (num_train_timesteps // 4) with the last in [1, 25], as diffusers' DDIMScheduler steps (e.g. [100, 75, 50, 25]), got [100, 80, 50, 30]
    """
    if isinstance(positions, (str, bytes)) or not isinstance(positions, Sequence):
        raise InvalidType("positions", "a sequence of ints", type(positions).__name__)
    pos = list(positions)
    t = num_train_timesteps
    ints = all(isinstance(n, int) and not isinstance(n, bool) for n in pos)
    if not pos or not ints or any(not 1 <= n <= t for n in pos):
        raise InvalidValue(
            "positions", f"a non-empty list of ints in [1, {t}] (num_train_timesteps)", repr(pos)
        )
    k = len(pos)
    r = t // k
    if any(a - b != r for a, b in zip(pos, pos[1:])) or not 1 <= pos[-1] <= r:
        # the trailing grid, and the ones through the student's first / last position
        starts = (r * k, pos[0], pos[-1] + r * (k - 1))
        examples = [[s - r * i for i in range(k)] for s in dict.fromkeys(starts)]
        shown = " or ".join(repr(e) for e in examples if 1 <= e[-1] <= r)
        raise InvalidValue(
            "positions",
            f"{k} positions {r} apart (num_train_timesteps // {k}) with the last in [1, {r}], "
            f"as diffusers' DDIMScheduler steps (e.g. {shown})",
            repr(pos),
        )
    return pos[-1] - 1


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _split_stack(key: str) -> tuple[str, int, str] | None:
    for stack in _STACKS:
        if key.startswith(stack):
            index, _, rest = key[len(stack) :].partition(".")
            if index.isdigit():
                return stack, int(index), rest
    return None


def _student_depths(source: Mapping[str, Tensor], student: Mapping[str, Tensor]) -> dict[str, int]:
    """``{stack: depth}`` of the student, checked against the source's ``model.*`` layout:
    the same keys and shapes, fewer (or as many) blocks renumbered ``0 .. depth - 1``."""
    template: dict[str, dict[str, Tensor]] = {}  # stack -> rest -> tensor of the source's block 0
    plain: dict[str, Tensor] = {}
    for key, value in source.items():
        split = _split_stack(key)
        if split is None:
            plain[key] = value
        elif split[1] == 0:
            template.setdefault(split[0], {})[split[2]] = value
    seen: dict[str, dict[int, set[str]]] = {s: {} for s in template}
    problems = []
    for key, value in student.items():
        split = _split_stack(key)
        want = plain.get(key) if split is None else template.get(split[0], {}).get(split[2])
        if want is None:
            problems.append(f"unexpected {key}")
            continue
        if tuple(value.shape) != tuple(want.shape):
            problems.append(f"{key} of shape {tuple(value.shape)}, not {tuple(want.shape)}")
        if split is not None:
            seen[split[0]].setdefault(split[1], set()).add(split[2])
    problems += [f"missing {k}" for k in plain if k not in student]
    depths = {}
    for stack, blocks in seen.items():
        depth = len(blocks)
        if sorted(blocks) != list(range(depth)) or depth == 0:
            problems.append(f"{stack}* blocks numbered {sorted(blocks)}, not 0 .. n-1 (n >= 1)")
        for index, rests in sorted(blocks.items()):
            problems += [
                f"missing {stack}{index}.{r}" for r in sorted(set(template[stack]) - rests)
            ]
        depths[stack] = depth
    if problems:
        raise InvalidValue(
            "student",
            "the source's TransformerForDiffusion with fewer blocks (same keys and shapes, blocks "
            "renumbered 0 .. n-1)",
            "; ".join(problems[:6])
            + (f" (+{len(problems) - 6} more)" if len(problems) > 6 else ""),
        )
    return depths


def _literal(value: Any) -> Any:
    """A value for the config's record: plain types, ``${`` escaped (no interpolation)."""
    if isinstance(value, Mapping):
        return {str(k): _literal(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_literal(v) for v in value]
    if value is None or isinstance(value, (bool, int, float)):
        return value
    return re.sub(r"(?<!\\)\$\{", r"\\${", str(value))


def _resolve_student(
    student: Any,
    positions: Sequence[int] | None,
    clipped_eps: bool | None,
    result: Any,
    schedule: DiscreteSchedule | None,
) -> tuple[nn.Module, list[int], bool, Any, DiscreteSchedule | None]:
    from policyprune.prune import PruneResult, load_pruned, read_prune_meta

    if isinstance(student, (str, os.PathLike)):
        directory = Path(student)
        meta = read_prune_meta(directory)
        model, saved = load_pruned(directory)
        result = saved if result is None else result
        schedule = meta.schedule if schedule is None else schedule
        sampler = meta.sampler or {}
        if positions is None:
            if sampler.get("kind") != "ddim" or not sampler.get("positions"):
                raise InvalidValue(
                    "positions",
                    "the student's DDIM positions (pass positions=, or a directory whose "
                    "prune.json has a 'ddim' sampler with positions)",
                    f"{directory}: sampler {sampler or None}",
                )
            positions = list(sampler["positions"])
        if clipped_eps is None:
            clipped_eps = bool(sampler.get("clipped_eps", True))
        student = model
    if not isinstance(student, nn.Module):
        raise InvalidType(
            "student", "an nn.Module or a save_pruned directory", type(student).__name__
        )
    if positions is None:
        raise InvalidValue("positions", "the student's DDIM positions, largest first", None)
    clipped_eps = True if clipped_eps is None else clipped_eps
    if not isinstance(clipped_eps, bool):
        raise InvalidType("clipped_eps", "a bool", type(clipped_eps).__name__)
    if result is not None and not isinstance(result, PruneResult):
        raise InvalidType("result", "the student's PruneResult", type(result).__name__)
    if schedule is not None and not isinstance(schedule, DiscreteSchedule):
        raise InvalidType("schedule", "a DiscreteSchedule", type(schedule).__name__)
    return student, list(positions), clipped_eps, result, schedule


def _same_schedule(mine: DiscreteSchedule, source: DiscreteSchedule) -> bool:
    return (
        mine.num_steps == source.num_steps
        and mine.prediction_type == source.prediction_type
        and mine.clip_sample == source.clip_sample
        and torch.allclose(mine.alphas_cumprod, source.alphas_cumprod, rtol=0, atol=1e-6)
    )


def write_checkpoint(
    source: str | os.PathLike,
    student: nn.Module | str | os.PathLike,
    out: str | os.PathLike,
    *,
    positions: Sequence[int] | None = None,
    clipped_eps: bool | None = None,
    result: PruneResult | None = None,
    schedule: DiscreteSchedule | None = None,
    ema: bool = True,
) -> Path:
    """Write ``student`` as a Diffusion Policy workspace ``.ckpt`` that upstream's eval scripts
    load unchanged (``torch.load(f, pickle_module=dill)``, ``hydra.utils.instantiate``).

    Args:
        source: the teacher's workspace ``.ckpt`` (read with the restricted unpickler; its
            pickled objects are never run nor carried over).
        student: the depth-pruned, step-distilled ``TransformerForDiffusion`` (its blocks
            renumbered ``0 .. n-1``), or a :func:`policyprune.save_pruned` directory (then
            ``positions`` / ``clipped_eps`` / ``result`` / ``schedule`` default to its own).
        out: the new ``.ckpt``, written atomically; not ``source``.
        positions: the student's DDIM positions, largest first (e.g. ``[95, 70, 45, 20]``);
            they must be what diffusers' ``DDIMScheduler`` steps through
            (:func:`ddim_steps_offset`), else ``InvalidValue`` naming them.
        clipped_eps: the student's ``DDIMSampler(clipped_eps=...)`` (default True): written as
            the step kwarg ``use_clipped_model_output``.
        result: the student's :class:`~policyprune.PruneResult`, recorded in the config.
        schedule: the student's schedule, checked equal to the source's.
        ema: the non-model entries (normaliser, observation encoder) come from the source's
            ``ema_model`` state (``False``: ``model``).

    The config is the source's with ``n_layer`` (``n_cond_layers`` for a pruned condition
    encoder) set to the student's depth in ``policy.model`` (low-dim) or ``policy`` (hybrid
    image), ``policy.noise_scheduler`` a ``DDIMScheduler`` of the same betas, clipping and
    prediction type (``set_alpha_to_one``, ``steps_offset``), ``policy.num_inference_steps =
    len(positions)``, and a top-level ``policyprune`` block recording what was done (scheme,
    kept blocks, positions, the source's sha256). ``state_dicts``: ``model`` and (unless the
    workspace trains without EMA) ``ema_model``, both the source's policy state with the
    student's ``model.*``; no optimizer, no pickles. Needs omegaconf (``pip install 'policyprune[test]'``). Returns ``out``.
    """
    try:
        from omegaconf import OmegaConf
    except ImportError as err:
        raise ModuleNotFoundError(
            "write_checkpoint needs omegaconf to write the OmegaConf config Diffusion Policy "
            "reads: pip install 'policyprune[test]' (or pip install 'omegaconf>=2.3')",
            name="omegaconf",
        ) from err
    from policyprune.atomic import atomic_path, check_output_path

    if not isinstance(ema, bool):
        raise InvalidType("ema", "a bool", type(ema).__name__)
    source = Path(source)
    out_path = check_output_path(out, "out")
    if source.exists() and out_path.resolve() == source.resolve():
        raise InvalidValue("out", "a new file (not the source checkpoint)", str(out_path))
    student, positions, clipped_eps, result, schedule = _resolve_student(
        student, positions, clipped_eps, result, schedule
    )

    payload = read_workspace(source)
    cfg = payload["cfg"]
    if not isinstance(cfg, Mapping):
        raise InvalidValue("cfg", "an OmegaConf mapping", type(cfg).__name__)
    cfg = _plain(cfg)  # a fresh copy to edit
    policy = cfg.get("policy")
    if not isinstance(policy, dict):
        raise InvalidValue("cfg.policy", "a section of the workspace config", "missing")
    policy_cls = _short(policy.get("_target_"))
    model_cfg = policy.get("model")
    if isinstance(model_cfg, dict):  # low-dim: policy.model is the denoiser's own section
        where = "policy.model"
        if _short(model_cfg.get("_target_")) != "TransformerForDiffusion":
            found = _short(model_cfg.get("_target_"))
            raise InvalidValue(f"cfg.{where}._target_", "TransformerForDiffusion", found)
    elif "Transformer" in policy_cls and "n_layer" in policy:  # hybrid: arch args on the policy
        where, model_cfg = "policy", policy
    else:
        raise InvalidValue(
            "cfg.policy", "a transformer policy (policy.model or policy.n_layer)", policy_cls
        )
    source_schedule, _ = _schedule(cfg)
    if schedule is not None and not _same_schedule(schedule, source_schedule):
        raise InvalidValue(
            "schedule",
            f"the source checkpoint's ({source_schedule!r}): a DDIMScheduler of its config "
            "would not sample as the student does",
            repr(schedule),
        )
    steps_offset = ddim_steps_offset(positions, source_schedule.num_steps)
    nfe = len(positions)

    # ---- state dicts
    state_dicts = payload["state_dicts"]
    if not isinstance(state_dicts, Mapping):
        raise InvalidValue("state_dicts", "a mapping", type(state_dicts).__name__)
    which = "ema_model" if ema and "ema_model" in state_dicts else "model"
    if ema and which == "model":
        warnings.warn("source has no 'ema_model' weights; using 'model'", stacklevel=2)
    base = state_dicts.get(which)
    if not isinstance(base, Mapping):
        raise InvalidValue(
            "state_dicts", f"a '{which}' state_dict", f"keys {sorted(map(str, state_dicts))}"
        )
    source_model = {k[len("model.") :]: v for k, v in base.items() if k.startswith("model.")}
    mine = {k: v.detach() for k, v in student.state_dict().items()}
    depths = _student_depths(source_model, mine)

    def policy_state() -> OrderedDict:
        # the source's order, the student's model.* where the source's were (in its dtype)
        new: OrderedDict = OrderedDict()
        placed = False
        for key, value in base.items():
            if not key.startswith("model."):
                new[key] = value.clone()
            elif not placed:
                placed = True
                for k, v in mine.items():
                    new["model." + k] = v.to("cpu", source_model[_template_key(k)].dtype).clone()
        return new

    training = cfg.get("training")
    use_ema = training.get("use_ema") if isinstance(training, dict) else None
    written = {"model": policy_state()}
    # upstream's workspace loads every entry into its attribute of that name: ema_model is None
    # when training.use_ema is off, so it is written only where the source has the slot.
    if ("ema_model" in state_dicts) if use_ema is None else bool(use_ema):
        written["ema_model"] = policy_state()
    # Not written: the optimizer (workspace.load_payload calls optimizer.load_state_dict on it:
    # the source's moments are for the teacher's parameters, a size mismatch, and an empty dict
    # has no param_groups; without it the workspace keeps its fresh optimizer), other training
    # state, and every pickle (never unpickled here, so never carried).
    dropped = sorted(k for k in map(str, state_dicts) if k not in written)

    # ---- config
    source_depth = dict.fromkeys(depths, 0)
    for key in source_model:
        split = _split_stack(key)
        if split is not None:
            source_depth[split[0]] = max(source_depth[split[0]], split[1] + 1)
    fields = {}
    for stack, depth in depths.items():
        if stack == "decoder.layers." or "decoder.layers." not in depths:
            fields["n_layer"] = depth
        else:
            fields["n_cond_layers"] = depth  # the observation encoder's transformer
    model_cfg.update(fields)
    noise = dict(policy["noise_scheduler"])
    scheduler = {
        "_target_": _DDIM_TARGET,
        "num_train_timesteps": source_schedule.num_steps,
        "beta_start": noise.get("beta_start", 1e-4),
        "beta_end": noise.get("beta_end", 0.02),
        "beta_schedule": noise.get("beta_schedule", "linear"),
        "clip_sample": bool(noise.get("clip_sample", True)),
        "set_alpha_to_one": True,
        "steps_offset": steps_offset,
        "prediction_type": source_schedule.prediction_type,
    }
    scheduler.update((k, noise[k]) for k in _DDIM_CARRIED if k in noise)
    if "timestep_spacing" in noise:
        scheduler["timestep_spacing"] = "leading"
    policy["noise_scheduler"] = scheduler
    policy["num_inference_steps"] = nfe
    named = _POLICY_ARGS.get(policy_cls)
    if named is not None:
        other = sorted(k for k in policy if k not in named and k not in _DDIM_STEP_KWARGS)
        if other:
            raise InvalidValue(
                "cfg.policy",
                f"no scheduler.step keyword arguments but {sorted(_DDIM_STEP_KWARGS)} "
                "(DDIMScheduler.step takes no others)",
                f"also {other}",
            )
    if "eta" in policy:
        policy["eta"] = 0.0  # the student's DDIM is deterministic
    policy["use_clipped_model_output"] = clipped_eps
    timesteps = [n - 1 for n in positions]
    record: dict[str, Any] = {
        "format": _WRITE_FORMAT,
        "source": {"file": source.name, "sha256": _sha256_file(source), "weights": which},
        "depth": {
            s.split(".")[0]: {"source": source_depth[s], "student": d} for s, d in depths.items()
        },
        "prune": None
        if result is None
        else {
            "adapter": result.adapter,
            "scheme": result.scheme,
            "kept": result.kept,
            "original_depth": result.original_depth,
            "selection": result.selection,
        },
        "sampler": {
            "kind": "ddim",
            "nfe": nfe,
            "positions": positions,
            "timesteps": timesteps,
            "clipped_eps": clipped_eps,
        },
        "dropped": {"state_dicts": dropped, "pickles": list(payload["skipped_pickles"])},
    }
    if isinstance(cfg.get("policyprune"), dict):
        record["previous"] = cfg["policyprune"]  # the source was itself written back
    cfg["policyprune"] = _literal(record)
    config = OmegaConf.create(cfg)

    out_payload = {"cfg": config, "state_dicts": written, "pickles": {}}
    with atomic_path(out_path, "out") as tmp, tmp.open("wb") as f:
        torch.save(out_payload, f)  # the standard pickle module (dill reads it)
    return out_path


def _template_key(key: str) -> str:
    split = _split_stack(key)
    return key if split is None else f"{split[0]}0.{split[2]}"


#: ``write_checkpoint`` under the name of ``load_diffusion_policy``'s counterpart.
write_diffusion_policy = write_checkpoint


# ---- policyprune compress ------------------------------------------------------------------------
def compress_source(path: Path, data: Path, obs_keys: str | None = None) -> Any:
    """A workspace checkpoint + its zarr replay buffer as a :class:`policyprune.compress.sources.
    Source`: EMA weights, schedule, windows cut with the workspace's observation recipe
    (``obs_keys`` overrides it), normalised by the checkpoint's own normaliser, split by
    episode as the workspace's dataset did (``val_ratio``, ``seed``)."""
    from policyprune.compress.sources import Source
    from policyprune.compress.windows import Windows, parse_obs_keys
    from policyprune.data import ReplayBuffer, episode_split

    ckpt = load_checkpoint(path)
    hints = ckpt.dataset_hints()
    obs_text = obs_keys or hints["obs_keys"]
    if obs_text is None:
        raise InvalidValue(
            "--obs-keys",
            "the observation recipe (the checkpoint's dataset class "
            f"{hints['dataset_class']!r} does not say it)",
            "nothing",
        )
    keys = parse_obs_keys(obs_text)
    try:
        # the data layer reports a malformed store with plain ValueErrors: bad input here
        buf = ReplayBuffer.load(data, keys=sorted({k.key for k in keys} | {hints["action_key"]}))
        train_eps, val_eps = episode_split(buf.n_episodes, hints["val_ratio"], hints["split_seed"])
        common: dict[str, Any] = dict(
            horizon=ckpt.meta.horizon,
            n_obs_steps=ckpt.meta.n_obs_steps,
            n_action_steps=ckpt.meta.n_action_steps,
            normalize=ckpt.normalizer.normalize,
            action_key=hints["action_key"],
            obs_dim=ckpt.model_kwargs.get("cond_dim"),
        )
        windows = Windows(buf, keys, episodes=train_eps, **common)
        val = Windows(buf, keys, episodes=val_eps if len(val_eps) else train_eps, **common)
    except InvalidValue:
        raise
    except ValueError as err:
        raise InvalidValue(
            "--data", "a Diffusion Policy replay buffer for this policy", f"{data}: {err}"
        ) from None
    kw = ckpt.model_kwargs
    return Source(
        teacher=ckpt.denoiser,
        schedule=ckpt.schedule,
        windows=windows,
        val_windows=val,
        unnormalize_action=ckpt.normalizer.unnormalize_action,
        description=(
            f"{ckpt.meta.model_class} ({kw.get('n_layer')} layers, {ckpt.meta.weights} weights), "
            f"{ckpt.schedule!r}; {len(windows)} training / {len(val)} held-out windows "
            f"({len(train_eps)} / {len(val_eps)} episodes), obs = {obs_text}"
        ),
        # `policyprune compress` writes the student back in this checkpoint's own layout
        extra={"write_back": lambda student_dir, out: write_checkpoint(path, student_dir, out)},
    )


def _policy_only(path: Path) -> tuple[Any, DiscreteSchedule]:
    ckpt = load_checkpoint(path)
    return ckpt.denoiser, ckpt.schedule


def _register() -> None:
    # Only the installed module registers: the repository's ``adapters/`` folder can also be
    # imported as a top-level package (pytest's doctest collection does), and its second copy
    # of the model class would not be the one the ``dpt`` adapter knows.
    if not __name__.startswith("policyprune."):
        return
    from policyprune.compress.sources import Reader, register_reader

    register_reader(
        Reader(
            "diffusion-policy-workspace",
            "a Diffusion Policy workspace .ckpt",
            lambda p: p.suffix == ".ckpt",
            compress_source,
            policy=_policy_only,
        )
    )


_register()
