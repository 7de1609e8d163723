"""The adapter layer: what the generic code needs to know about one model family.

An :class:`Adapter` answers four questions about a policy, structurally (attribute names, types,
shapes) so that an upstream instance of the same architecture matches without importing its code:

a. where the repeated transformer blocks are (ordered :class:`BlockGroup` s of :class:`Block` s)
   and how a block is bypassed (the identity: its residual-stream input);
b. which weight matrices of a block an importance score reads (packed q/k/v sliced apart);
c. how one denoiser call is made from ``(noisy_action, t_or_sigma, conditioning)`` and how to
   build example inputs of the right shapes;
d. how blocks are removed physically while keeping the module consistent.

Conditioning is always a ``dict`` of named entries: tensors (batch first) and static Python values
(e.g. MDT-V's ``modality`` string). Export flattens the tensor entries and bakes the static ones.

Example:
    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> model = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
    ...     cond_dim=10, n_layer=2, n_head=2, n_emb=32, obs_as_cond=True, causal_attn=True)
    >>> adapter = get_adapter(model)
    >>> adapter.name, [g.name for g in adapter.block_groups(model)]
    ('dpt', ['decoder'])
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import torch
from torch import Tensor, nn

Conditioning = dict[str, Any]
TimeKind = Literal["discrete", "sigma"]


@dataclass(frozen=True)
class Block:
    """One repeated block: its module path in the policy and its index inside its group.

    >>> Block("decoder.layers.3", 3).index
    3
    """

    path: str
    index: int


@dataclass(frozen=True)
class BlockGroup:
    """An ordered run of repeated blocks held by one container (``nn.ModuleList``).

    ``name`` is the key schemes and results use (``"decoder"``); ``container`` is the module path
    of the list itself (``"decoder.layers"``).

    >>> g = BlockGroup("decoder", "decoder.layers", (Block("decoder.layers.0", 0),))
    >>> len(g), g.blocks[0].path
    (1, 'decoder.layers.0')
    """

    name: str
    container: str
    blocks: tuple[Block, ...]

    def __len__(self) -> int:
        return len(self.blocks)


@dataclass
class DenoiserInputs:
    """The arguments of one denoiser call: ``sample`` (B, ...), ``t`` (B,), ``cond`` (a dict).

    >>> inp = DenoiserInputs(torch.zeros(2, 8, 2), torch.tensor([0, 99]), {"cond": torch.zeros(2, 2, 4)})
    >>> inp.sample.shape[0] == inp.t.shape[0]
    True
    """

    sample: Tensor
    t: Tensor
    cond: Conditioning


def get_submodule(root: nn.Module, path: str) -> nn.Module:
    """``root.get_submodule(path)`` with an error that names the missing part."""
    if path == "":
        return root
    try:
        return root.get_submodule(path)
    except AttributeError as err:
        raise ValueError(
            f"module path {path!r}: not found in {type(root).__name__} ({err})"
        ) from None


def split_packed_qkv(weight: Tensor, prefix: str) -> dict[str, Tensor]:
    """Split an ``in_proj_weight`` (3D, D) into its q, k, v row blocks.

    >>> w = torch.arange(12.).reshape(6, 2)
    >>> {k: v.shape for k, v in split_packed_qkv(w, "attn").items()}
    {'attn.q': torch.Size([2, 2]), 'attn.k': torch.Size([2, 2]), 'attn.v': torch.Size([2, 2])}
    """
    if weight.ndim != 2 or weight.shape[0] % 3:
        raise ValueError(
            f"{prefix}.in_proj_weight: expected shape (3*D, D), got {tuple(weight.shape)}"
        )
    q, k, v = weight.chunk(3, dim=0)
    return {f"{prefix}.q": q, f"{prefix}.k": k, f"{prefix}.v": v}


def attention_matrices(attn: nn.Module, prefix: str) -> dict[str, Tensor]:
    """The q/k/v matrices of an attention module, packed (``nn.MultiheadAttention``) or not."""
    if isinstance(attn, nn.MultiheadAttention):
        if attn.in_proj_weight is not None:
            return split_packed_qkv(attn.in_proj_weight, prefix)
        return {
            f"{prefix}.q": attn.q_proj_weight,
            f"{prefix}.k": attn.k_proj_weight,
            f"{prefix}.v": attn.v_proj_weight,
        }
    out: dict[str, Tensor] = {}
    for name, mod in attn.named_children():
        if isinstance(mod, nn.Linear):
            out[f"{prefix}.{name}"] = mod.weight
    return out


class Adapter:
    """Base class of family adapters; subclass it and :func:`register_adapter` the subclass.

    Required: :attr:`name`, :meth:`match`, :meth:`block_groups`, :meth:`score_matrices`,
    :meth:`denoise`, :meth:`example_inputs`. The rest have generic defaults that fit any block
    list whose blocks take the residual stream as their first positional argument.

    >>> class Mine(Adapter):
    ...     name = "mine"
    ...     def match(self, policy): return None if hasattr(policy, "blocks") else "no `blocks`"
    >>> Mine().match(torch.nn.Linear(2, 2))
    'no `blocks`'
    """

    name: ClassVar[str] = ""
    #: "discrete" (integer DDPM step index, as DP-T) or "sigma" (continuous EDM noise level).
    time_kind: ClassVar[TimeKind] = "discrete"

    # ---- (a) discovery -------------------------------------------------------------------
    def match(self, policy: nn.Module) -> str | None:
        """``None`` when the adapter handles ``policy``, else the reason it does not."""
        raise NotImplementedError

    def matches(self, policy: nn.Module) -> bool:
        """True when :meth:`match` finds no reason to refuse ``policy``."""
        return self.match(policy) is None

    def block_groups(self, policy: nn.Module) -> list[BlockGroup]:
        """Ordered groups of repeated blocks."""
        raise NotImplementedError

    def denoiser_module(self, policy: nn.Module) -> nn.Module:
        """The module whose every call is one denoiser call (gates resample per call)."""
        return policy

    def block_identity(self, args: tuple, kwargs: Mapping[str, Any]) -> Tensor:
        """The tensor a bypassed block returns: by default its first positional argument."""
        if args:
            return args[0]
        return next(iter(kwargs.values()))

    def apply_block_mask(self, x: Tensor, out: Tensor, mask: Tensor) -> Tensor:
        """``x + m * (out - x)`` for a binary per-sample mask ``m`` (B,), broadcast batch-first.

        Written as ``where(m, out, x) + (m - m.detach()) * (out - x)``: the same value and the
        same gradients (the straight-through estimator reaches ``m``), but a kept block returns
        its output bit for bit, so "all gates on" is exactly the original model.
        """
        m = mask.to(out.dtype).reshape((-1,) + (1,) * (out.ndim - 1))  # (B, 1, 1)
        return torch.where(m > 0.5, out, x) + (m - m.detach()) * (out - x)

    # ---- (b) what scores read ------------------------------------------------------------
    def score_matrices(self, policy: nn.Module, block: Block) -> dict[str, Tensor]:
        """Named 2-D weight matrices of ``block`` read by the importance score."""
        raise NotImplementedError

    def matrix_weights(
        self, policy: nn.Module, block: Block, names: list[str]
    ) -> dict[str, float] | None:
        """Optional per-matrix weights of the score sum (MoE: expert selection frequency)."""
        return None

    def mlp_pairs(self, policy: nn.Module, block: Block) -> list[tuple[nn.Linear, nn.Linear]]:
        """(up, down) linear pairs whose hidden width the optional width stage may shrink."""
        return []

    # ---- (c) one denoiser call -----------------------------------------------------------
    def denoise(self, policy: nn.Module, sample: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        """One denoiser call; returns the raw network output, shaped like ``sample``."""
        raise NotImplementedError

    def prepare_condition(self, policy: nn.Module, cond: Conditioning) -> Conditioning:
        """Work that depends only on the conditioning, done once per action chunk.

        Samplers call it once and pass its result to :meth:`denoise_prepared` every step. The
        default does nothing (DP-T's condition encoder sees the timestep, so it cannot be hoisted).
        """
        return cond

    def denoise_prepared(
        self, policy: nn.Module, sample: Tensor, t: Tensor, prepared: Conditioning
    ) -> Tensor:
        """:meth:`denoise` on the output of :meth:`prepare_condition`."""
        return self.denoise(policy, sample, t, prepared)

    def example_inputs(
        self, policy: nn.Module, batch: int = 1, generator: torch.Generator | None = None
    ) -> DenoiserInputs:
        """Random inputs of the right shapes for one denoiser call."""
        raise NotImplementedError

    def action_shape(self, policy: nn.Module) -> tuple[int, ...]:
        """Shape of one sample's action chunk, e.g. ``(horizon, action_dim)``."""
        return tuple(self.example_inputs(policy, batch=1).sample.shape[1:])

    # ---- (d) physical removal ------------------------------------------------------------
    def remove_blocks(self, policy: nn.Module, group: BlockGroup, keep: list[int]) -> None:
        """Keep only the blocks ``keep`` (indices into ``group``) of the group's container."""
        container = get_submodule(policy, group.container)
        if not isinstance(container, (nn.ModuleList, nn.Sequential)):
            raise TypeError(
                f"{group.container}: expected nn.ModuleList or nn.Sequential, "
                f"got {type(container).__name__}"
            )
        bad = [i for i in keep if not 0 <= i < len(container)]
        if bad or len(set(keep)) != len(keep) or not keep:
            raise ValueError(
                f"keep for group {group.name!r}: expected distinct indices in "
                f"[0, {len(container)}), at least one, got {keep}"
            )
        kept = [container[i] for i in sorted(keep)]
        parent_path, _, attr = group.container.rpartition(".")
        parent = get_submodule(policy, parent_path)
        rebuilt = (
            nn.Sequential(*kept) if isinstance(container, nn.Sequential) else nn.ModuleList(kept)
        )
        setattr(parent, attr, rebuilt)
        self.on_depth_changed(policy, group, len(kept))

    def on_depth_changed(self, policy: nn.Module, group: BlockGroup, depth: int) -> None:
        """Keep depth attributes consistent after removal (by default a ``num_layers`` int on
        the container's parent, as ``nn.TransformerEncoder``/``Decoder`` have)."""
        parent = get_submodule(policy, group.container.rpartition(".")[0])
        if isinstance(getattr(parent, "num_layers", None), int):
            parent.num_layers = depth


# ---- registry -------------------------------------------------------------------------------
_REGISTRY: dict[str, Adapter] = {}
_ENTRY_POINTS_LOADED = False
_LOAD_FAILURES: dict[str, str] = {}
ENTRY_POINT_GROUP = "policyprune.adapters"


def register_adapter(adapter: Adapter | type[Adapter], *, override: bool = False) -> Adapter:
    """Register an adapter (class or instance) under its ``name``; returns the instance.

    Third-party packages can also declare one in the ``policyprune.adapters`` entry-point group.

    >>> class MyAdapter(Adapter):
    ...     name = "my-policy"
    ...     def match(self, policy): return "never"
    >>> _ = register_adapter(MyAdapter, override=True)
    >>> "my-policy" in available_adapters()
    True
    """
    inst = adapter() if isinstance(adapter, type) else adapter
    if not isinstance(inst, Adapter):
        raise TypeError(f"adapter: expected an Adapter subclass or instance, got {type(inst)!r}")
    if not inst.name:
        raise ValueError(f"adapter {type(inst).__name__}: `name` must be a non-empty string")
    if inst.name in _REGISTRY and not override and type(_REGISTRY[inst.name]) is not type(inst):
        raise ValueError(
            f"adapter name {inst.name!r} is already registered by "
            f"{type(_REGISTRY[inst.name]).__name__}; pass override=True to replace it"
        )
    _REGISTRY[inst.name] = inst
    return inst


def _load_entry_points() -> None:
    # Bundled families are declared as entry points too, so the generic code never names them.
    global _ENTRY_POINTS_LOADED
    if _ENTRY_POINTS_LOADED:
        return
    _ENTRY_POINTS_LOADED = True
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in _REGISTRY:
            continue
        try:
            register_adapter(ep.load())
        except Exception as err:  # a broken plug-in must not take the others down
            _LOAD_FAILURES[ep.name] = f"{ep.value}: {type(err).__name__}: {err}"


def available_adapters() -> list[str]:
    """Names of every registered adapter, bundled and user-registered, in lookup order.

    >>> {"dpt", "mdtv", "mode"} <= set(available_adapters())
    True
    """
    _load_entry_points()
    return list(_REGISTRY)


def get_adapter(policy_or_name: nn.Module | str, *, fallback: bool = True) -> Adapter:
    """The adapter for a policy (structural match) or by name.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> get_adapter(TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,
    ...     n_head=2, n_emb=16, causal_attn=True)).name
    'dpt'
    >>> get_adapter("mdtv").time_kind
    'sigma'

    Adapters are asked in registration order; when none matches, the generic fallback (which
    finds a container of >= 2 same-class attention blocks) is tried unless ``fallback=False``.
    """
    _load_entry_points()
    if isinstance(policy_or_name, str):
        try:
            return _REGISTRY[policy_or_name]
        except KeyError:
            raise ValueError(
                f"adapter name: expected one of {sorted(_REGISTRY)}, got {policy_or_name!r}"
            ) from None
    if not isinstance(policy_or_name, nn.Module):
        raise TypeError(
            f"policy: expected an nn.Module or an adapter name, got {type(policy_or_name)!r}"
        )
    reasons: list[str] = []
    for name, adapter in _REGISTRY.items():
        why = adapter.match(policy_or_name)
        if why is None:
            return adapter
        reasons.append(f"  - {name}: {why}")
    reasons += [f"  - {name}: failed to load ({why})" for name, why in _LOAD_FAILURES.items()]
    if fallback:
        from .generic import GenericAdapter

        generic = GenericAdapter()
        why = generic.match(policy_or_name)
        if why is None:
            return generic
        reasons.append(f"  - generic fallback: {why}")
    raise ValueError(
        f"no adapter matches {type(policy_or_name).__module__}.{type(policy_or_name).__name__}.\n"
        "Adapters tried:\n" + "\n".join(reasons) + "\n"
        "Write an Adapter subclass (see docs/adapters.md) and call "
        "policyprune.register_adapter(MyAdapter), or declare it in the "
        f"{ENTRY_POINT_GROUP!r} entry-point group."
    )


def check_tensor_entries(cond: Any, wanted: Mapping[str, str], expected: str) -> None:
    """Raise naming the entry when ``cond`` is not a dict holding a tensor under each key of
    ``wanted`` (key -> shape description); ``expected`` describes the dict for the type error.

    >>> check_tensor_entries({"goal": 1}, {"goal": "(B, 1, D)"}, "a dict with 'goal'")
    Traceback (most recent call last):
    ...
    TypeError: cond['goal']: expected a tensor (B, 1, D), got int
    """
    if not isinstance(cond, Mapping):
        raise TypeError(f"cond: expected {expected}, got {type(cond).__name__}")
    for key, want in wanted.items():
        if key not in cond:
            raise ValueError(
                f"cond['{key}']: missing (expected a {want} tensor); got keys "
                f"{sorted(map(str, cond))}"
            )
        if not isinstance(cond[key], Tensor):
            raise TypeError(
                f"cond['{key}']: expected a tensor {want}, got {type(cond[key]).__name__}"
            )


def check_denoiser_output(sample: Tensor, out: Tensor, who: str) -> Tensor:
    """Raise when a denoiser's output does not have the sample's shape."""
    if out.shape != sample.shape:
        raise ValueError(
            f"{who} output: expected shape {tuple(sample.shape)} (the sample's), "
            f"got {tuple(out.shape)}"
        )
    return out


def as_time_tensor(t: Tensor | float | int, batch: int, device: torch.device) -> Tensor:
    """Broadcast a scalar / 0-d / (B,) time to a (B,) tensor."""
    t = torch.as_tensor(t, device=device)
    if t.ndim == 0:
        t = t.expand(batch)
    if t.shape != (batch,):
        raise ValueError(f"t: expected a scalar or shape ({batch},), got {tuple(t.shape)}")
    return t


DenoiseFn = Callable[[Tensor, Tensor], Tensor]
