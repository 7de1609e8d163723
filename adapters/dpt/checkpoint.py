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
import io
import os
import pickle
import warnings
import zipfile
from collections import OrderedDict, defaultdict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from policyprune.errors import InvalidType, InvalidValue
from policyprune.sampling.schedules import DiscreteSchedule

from .model import TransformerForDiffusion

__all__ = [
    "CheckpointMeta",
    "DiffusionPolicyCheckpoint",
    "Normalizer",
    "UnsafeCheckpoint",
    "load_checkpoint",
    "load_diffusion_policy",
    "read_workspace",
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
