"""The whole policy in one graph: raw observations in, the executed action chunk out.

:func:`policyprune.export` writes the K-step sampler alone, so the observation normaliser, the
encoder and the action un-normaliser stay in Python and the graph cannot ship as the policy.
:class:`PolicyGraph` composes them around the sampler (:class:`~.wrap.SamplerGraph`)::

    observations -> [normaliser] -> [encoder(s)] -> sampler -> [un-normaliser] -> [executed steps]

Inputs are the raw observation tensors (in the order given), ``noise`` and, when the sampler
re-noises, ``step_noise``; the output is ``action``. The graph has no random ops, so it matches
torch exactly for the same inputs. :func:`export_policy` writes it (ONNX, unrolled or as an ONNX
``Loop``; Core ML) atomically after a parity check on 20 draws. Diffusion Policy's
``predict_action`` convention is :func:`executed_steps`: of the ``horizon`` predicted steps the
robot runs ``n_action_steps`` from ``n_obs_steps - 1``.

Nothing here imports a model family: a Diffusion Policy checkpoint is read by its attributes
(:meth:`PolicyGraph.from_diffusion_policy`), a :class:`~policyprune.bench.spec.PolicySpec` by
its encoder components (:meth:`PolicyGraph.from_spec`).

Example:
    >>> import torch
    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling import DDIMSampler
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=5, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True).eval()
    >>> sampler = DDIMSampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=2)
    >>> scale, offset = torch.full((5,), 0.5), torch.zeros(5)  # x * scale + offset
    >>> g = PolicyGraph(sampler, {"obs": torch.zeros(1, 2, 5)}, encoders="obs",
    ...     normalizer={"obs": (scale, offset)},
    ...     unnormalizer=(torch.full((2,), 2.0), torch.ones(2)),  # inverted: (x - 1) / 2
    ...     action_steps=executed_steps(n_obs_steps=2, n_action_steps=4))
    >>> g.input_names, g.output_names
    (('obs', 'noise'), ('action',))
    >>> tuple(g(*g.example_inputs(batch=3).values()).shape)
    (3, 4, 2)

    Sketch, not run as a doctest (it exports and checks 20 draws, seconds)::

        result = export_policy(g, "policy.onnx")  # or loop=True, or format="coreml"
        result.parity.max_abs_err < 1e-4
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..adapter import Conditioning
from ..atomic import atomic_path, check_output_path
from ..errors import InvalidType, InvalidValue, ValidationError
from ..inputs import resize_batch
from .api import FORMATS, ExportResult, Format, _coreml, _onnx, check_not_gated, ort_parity
from .onnx import (
    OnnxSpec,
    export_onnx,
    root_cause,
)
from .parity import TOLERANCE, Parity
from .tracing import quiet, traceable
from .wrap import (
    RESERVED,
    GraphModule,
    SamplerGraph,
    TensorCall,
    _unique_names,
    check_sampler,
    split_condition,
)

#: What a normaliser / encoder / un-normaliser must be for the graph to hold it.
TRACEABLE = (
    "a traceable module or function (tensor operations only: torch.export traces it into the "
    "graph, so no .numpy(), .item(), .tolist() or Python branches on tensor values)"
)
_POLICY, _POST = "policy/", "post/"  # prefixes that keep the merged loop graph's names apart


def executed_steps(n_obs_steps: int, n_action_steps: int) -> tuple[int, int]:
    """``(start, stop)`` of the action steps a Diffusion Policy executes: ``n_action_steps``
    from ``n_obs_steps - 1`` (the step of the latest observation), as its ``predict_action``.

    >>> executed_steps(n_obs_steps=2, n_action_steps=8)
    (1, 9)
    """
    for name, v in (("n_obs_steps", n_obs_steps), ("n_action_steps", n_action_steps)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise InvalidValue(name, "an int >= 1", repr(v))
    return n_obs_steps - 1, n_obs_steps - 1 + n_action_steps


class AffineNormalizer(nn.Module):
    """``x * scale + offset`` over the last axis, or its inverse ``(x - offset) / scale``
    (``inverse=True``): Diffusion Policy's ``LinearNormalizer`` field as a module of buffers,
    so it traces into the graph as two constants.

    >>> n = AffineNormalizer(torch.tensor([2.0, 4.0]), torch.tensor([1.0, 0.0]))
    >>> n(torch.tensor([[1.0, 1.0]])), n.inverted()(torch.tensor([[3.0, 4.0]]))
    (tensor([[3., 4.]]), tensor([[1., 1.]]))
    """

    scale: Tensor
    offset: Tensor

    def __init__(self, scale: Any, offset: Any, inverse: bool = False) -> None:
        super().__init__()
        scale, offset = torch.as_tensor(scale), torch.as_tensor(offset)
        if scale.shape != offset.shape:
            raise InvalidValue(
                "offset", f"a tensor of the scale's shape {tuple(scale.shape)}", tuple(offset.shape)
            )
        dtype = scale.dtype if scale.is_floating_point() else torch.float32
        self.register_buffer("scale", scale.detach().clone().to(dtype))
        self.register_buffer("offset", offset.detach().clone().to(dtype))
        self.inverse = bool(inverse)

    def inverted(self) -> AffineNormalizer:
        """The inverse map (normalise <-> un-normalise)."""
        return AffineNormalizer(self.scale, self.offset, not self.inverse)

    def forward(self, x: Tensor) -> Tensor:
        if self.inverse:
            return (x - self.offset.to(x)) / self.scale.to(x)
        return x * self.scale.to(x) + self.offset.to(x)

    def extra_repr(self) -> str:
        return f"dim={tuple(self.scale.shape)}, inverse={self.inverse}"


class _Call(nn.Module):
    """A plain function as a module (a module is what the graph and torch.export hold)."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        super().__init__()
        self.fn = fn

    def forward(self, *args: Tensor) -> Any:
        return self.fn(*args)


def _params(obj: Any) -> Mapping[str, Any] | None:
    # Diffusion Policy's Normalizer (and anything like it): ``params[field] = (scale, offset)``.
    params = getattr(obj, "params", None)
    if isinstance(obj, nn.Module) or not isinstance(params, Mapping):
        return None
    return params


def _affine(field: str, value: Any, inverse: bool) -> AffineNormalizer:
    if not (isinstance(value, (tuple, list)) and len(value) == 2):
        raise InvalidType(field, "a (scale, offset) pair", type(value).__name__)
    return AffineNormalizer(value[0], value[1], inverse=inverse)


def _as_module(field: str, value: Any, inverse: bool = False) -> nn.Module:
    """A normaliser / un-normaliser entry as a module: a module, a (scale, offset) pair (the
    normalisation ``x * scale + offset``; inverted for the un-normaliser) or a function."""
    if isinstance(value, nn.Module):
        return value
    if isinstance(value, (tuple, list)):
        return _affine(field, value, inverse)
    if callable(value):
        return _Call(value)
    raise InvalidType(
        field,
        "an nn.Module, a (scale, offset) pair or a function of tensors",
        type(value).__name__,
    )


def _shape(x: Tensor) -> str:
    return f"shape {tuple(x.shape)} {str(x.dtype).removeprefix('torch.')}"


@dataclasses.dataclass(frozen=True)
class _Route:
    """One conditioning producer: ``module`` (index into the encoder list; ``None`` passes the
    observation through) reads observations ``reads`` and writes conditioning keys ``writes``."""

    field: str
    module: int | None
    reads: tuple[int, ...]
    writes: tuple[str, ...]


class _Front(nn.Module):
    """Observations -> the sampler's conditioning tensors (normalise, then encode)."""

    def __init__(
        self,
        n_obs: int,
        per_field: dict[int, nn.Module],
        joint: nn.Module | None,
        encoders: list[nn.Module],
        routes: list[_Route],
        out_keys: tuple[str, ...],
    ) -> None:
        super().__init__()
        self.n_obs = n_obs
        self.fields = sorted(per_field)
        # ModuleDict keys must be strings; the observation's index is enough here.
        self.per_field = nn.ModuleDict({str(i): m for i, m in per_field.items()})
        self.joint = joint
        self.encoders = nn.ModuleList(encoders)
        self.routes = list(routes)
        self.out_keys = out_keys

    def normalize(self, *obs: Tensor) -> list[Tensor]:
        out = list(self.joint(*obs)) if self.joint is not None else list(obs)
        for i in self.fields:
            out[i] = self.per_field[str(i)](out[i])
        return out

    def forward(self, *obs: Tensor) -> tuple[Tensor, ...]:
        normed = self.normalize(*obs)
        values: dict[str, Tensor] = {}
        for route in self.routes:
            args = [normed[i] for i in route.reads]
            if route.module is None:
                values[route.writes[0]] = args[0]
                continue
            out = self.encoders[route.module](*args)
            values.update(zip(route.writes, out if isinstance(out, (tuple, list)) else (out,)))
        return tuple(values[k] for k in self.out_keys)


class _Back(nn.Module):
    """The sampler's action -> the policy's: un-normalise, then keep the executed steps."""

    def __init__(self, unnormalizer: nn.Module | None, steps: tuple[int, int] | None) -> None:
        super().__init__()
        self.unnormalizer = unnormalizer
        self.steps = steps

    def forward(self, action: Tensor) -> Tensor:
        if self.unnormalizer is not None:
            action = self.unnormalizer(action)  # (B, T, Da)
        if self.steps is not None:
            action = action[:, self.steps[0] : self.steps[1]]  # (B, Ta, Da)
        return action

    @property
    def empty(self) -> bool:
        return self.unnormalizer is None and self.steps is None


Encoder = nn.Module | Callable[..., Any] | str | tuple[Any, Sequence[str]]


class PolicyGraph(GraphModule):
    """The policy as one tensor-only module: ``(*observations, noise[, step_noise]) -> action``.

    ``forward`` normalises the observations, encodes them into the sampler's conditioning,
    runs the sampler (all its steps; :class:`~.wrap.SamplerGraph`'s ``noise`` / ``step_noise``
    inputs), un-normalises the action and keeps ``action_steps``.

    Args:
        sampler: a :mod:`policyprune.sampling` sampler.
        observations: example raw observations ``{name: tensor}`` (batch first unless
            ``batch_axes`` says), in graph input order; the names may not be
            ``noise``/``step_noise``/``sample``/``t``/``action``.
        encoders: what produces each conditioning tensor of the sampler: a dict
            ``{cond key: producer}``, or one producer when the sampler reads one tensor. A
            producer is the name of an observation (passed on after normalisation), a module or
            function called with every observation (``encoder(*obs)``), or ``(module, [names])``
            called with the named ones; a tuple of keys takes a module's tuple of outputs. A
            conditioning key with no producer takes the observation of the same name.
        normalizer: applied to the raw observations first: ``{name: module | function |
            (scale, offset)}``, one module / function (of the only observation, or of all of
            them returning as many), or an object with ``params = {field: (scale, offset)}``
            (Diffusion Policy's normaliser: its fields named like observations apply).
        unnormalizer: applied to the sampler's action: a module / function, the normalisation's
            ``(scale, offset)`` (inverted here), or an object with ``params`` (field
            ``action_field``, inverted).
        action_steps: ``(start, stop)`` on the action's time axis, e.g.
            :func:`executed_steps`; ``None`` keeps the whole horizon.
        cond: the sampler's conditioning template (keys, per-sample shapes, static values such
            as MDT-V's ``modality``); default: the adapter's example inputs. Encoder outputs are
            checked against it.
        batch_axes: ``{observation name: batch axis}`` where it is not 0.
        action_field: the un-normaliser's field when it has ``params``.

    >>> import torch
    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling import ConsistencySampler
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> s = ConsistencySampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=2)
    >>> enc = torch.nn.Linear(3, 4)  # (B, 2, 3) observations -> (B, 2, 4) conditioning
    >>> PolicyGraph(s, {"state": torch.zeros(1, 2, 3)}, encoders=enc).input_names
    ('state', 'noise', 'step_noise')
    >>> PolicyGraph(s, {"state": torch.zeros(1, 2, 3)}, encoders=torch.nn.Linear(3, 5))
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: encoders['cond']: expected an output of shape (B, 2, 4) float32 (the sampler's conditioning 'cond'), got shape (1, 2, 5) float32
    """

    def __init__(
        self,
        sampler: nn.Module,
        observations: Mapping[str, Tensor],
        *,
        encoders: Mapping[str | tuple[str, ...], Encoder] | Encoder | None = None,
        normalizer: Any = None,
        unnormalizer: Any = None,
        action_steps: tuple[int, int] | None = None,
        cond: Conditioning | None = None,
        batch_axes: Mapping[str, int] | None = None,
        action_field: str = "action",
    ) -> None:
        super().__init__()
        check_sampler(sampler)
        obs = _check_observations(observations)
        keys = tuple(obs)
        names = _unique_names(keys, RESERVED)
        axes = dict(batch_axes or {})
        unknown = sorted(set(axes) - set(keys))
        if unknown:
            raise InvalidValue("batch_axes", f"keys among the observations {list(keys)}", unknown)
        obs_axes = [int(axes.get(k, 0)) for k in keys]
        batch = _common_batch(obs, obs_axes)
        reference = _reference_condition(sampler, cond)
        ref_tensors, static = split_condition(reference) if reference is not None else ({}, {})
        # -- normaliser: run it once here, so a wrong one fails with its own name -----------
        per_field, joint = _resolve_normalizer(normalizer, keys)
        # (field, module, example args, their batch axes): what _blame re-traces on failure
        self._pieces: list[tuple[str, nn.Module, tuple[Tensor, ...], tuple[int, ...]]] = []
        example = [obs[k] for k in keys]
        normed = self._run_normalizer(per_field, joint, keys, example, obs_axes)
        # -- encoders ----------------------------------------------------------------------
        modules, routes = _resolve_encoders(encoders, keys, tuple(ref_tensors), reference is None)
        produced: dict[str, Tensor] = {}
        for route in routes:
            args = tuple(normed[i] for i in route.reads)
            if route.module is None:
                produced[route.writes[0]] = args[0]
                continue
            module = modules[route.module]
            self._pieces.append(
                (route.field, module, args, tuple(obs_axes[i] for i in route.reads))
            )
            out = _run_piece(route.field, module, args)
            outs = out if isinstance(out, (tuple, list)) else (out,)
            if len(outs) != len(route.writes):
                raise InvalidValue(
                    route.field,
                    f"{len(route.writes)} output tensor(s) (for {list(route.writes)})",
                    f"{len(outs)}",
                )
            produced.update(zip(route.writes, outs))
        for key, value in produced.items():
            _check_condition_entry(_field_of(routes, key), key, value, ref_tensors.get(key), batch)
        tensor_keys = tuple(sorted(produced))
        self.sampler_graph = SamplerGraph(sampler, {**produced, **static})
        self.front = _Front(
            len(keys), per_field, joint, modules, routes, self.sampler_graph.cond_keys
        )
        # -- un-normaliser and the executed steps ------------------------------------------
        action_shape = tuple(self.sampler_graph._examples["noise"].shape[1:])
        unnorm = _resolve_unnormalizer(unnormalizer, action_field)
        sampled = torch.zeros(
            batch, *action_shape, dtype=self.sampler_graph._examples["noise"].dtype
        )
        if unnorm is not None:
            self._pieces.append(("unnormalizer", unnorm, (sampled,), (0,)))
            out = _run_piece("unnormalizer", unnorm, (sampled,))
            if not isinstance(out, Tensor) or out.shape != sampled.shape:
                got = _shape(out) if isinstance(out, Tensor) else type(out).__name__
                raise InvalidValue(
                    "unnormalizer", f"a tensor of the action's {_shape(sampled)}", got
                )
        steps = _check_steps(action_steps, action_shape)
        self.back = _Back(unnorm, steps)
        self.action_shape = (
            action_shape if steps is None else (steps[1] - steps[0], *action_shape[1:])
        )
        # -- graph interface ----------------------------------------------------------------
        self.obs_keys = keys
        self.cond_keys = tensor_keys
        self.static = static
        noise_names = self.sampler_graph.input_names[len(self.sampler_graph.cond_keys) :]
        self._examples = {
            **dict(zip(names, example)),
            **{n: self.sampler_graph._examples[n] for n in noise_names},
        }
        self.batch_axes = {
            **dict(zip(names, obs_axes)),
            **{n: self.sampler_graph.batch_axes[n] for n in noise_names},
        }
        self.obs_names = names
        self.input_names = tuple(self._examples)
        self.output_names = ("action",)

    # ---- construction helpers ------------------------------------------------------------
    def _run_normalizer(
        self,
        per_field: dict[int, nn.Module],
        joint: nn.Module | None,
        keys: tuple[str, ...],
        example: list[Tensor],
        axes: list[int],
    ) -> list[Tensor]:
        normed = list(example)
        if joint is not None:
            self._pieces.append(("normalizer", joint, tuple(example), tuple(axes)))
            out = _run_piece("normalizer", joint, tuple(example))
            outs = out if isinstance(out, (tuple, list)) else (out,)
            want = ", ".join(_shape(x) for x in example)
            got = ", ".join(_shape(x) if isinstance(x, Tensor) else type(x).__name__ for x in outs)
            if len(outs) != len(example) or any(
                not isinstance(o, Tensor) or o.shape != x.shape for o, x in zip(outs, example)
            ):
                raise InvalidValue(
                    "normalizer",
                    f"one tensor per observation, each of its observation's shape ({want})",
                    got,
                )
            normed = list(outs)
        for i, module in per_field.items():
            field = f"normalizer[{keys[i]!r}]"
            self._pieces.append((field, module, (normed[i],), (axes[i],)))
            out = _run_piece(field, module, (normed[i],))
            if not isinstance(out, Tensor) or out.shape != normed[i].shape:
                got = _shape(out) if isinstance(out, Tensor) else type(out).__name__
                raise InvalidValue(field, f"a tensor of the observation's {_shape(normed[i])}", got)
            normed[i] = out
        return normed

    # ---- what the exporters and callers read ---------------------------------------------
    @property
    def sampler(self) -> nn.Module:
        """The wrapped sampler."""
        return self.sampler_graph.sampler

    @property
    def nfe(self) -> int:
        """The sampler's network evaluations."""
        return self.sampler_graph.nfe

    def sampler_condition(self) -> Conditioning:
        """The sampler's example conditioning (the encoders' outputs on the example
        observations, and the static values)."""
        sg = self.sampler_graph
        n = len(sg.cond_keys)
        return {**dict(zip(sg.cond_keys, list(sg._examples.values())[:n])), **sg.static}

    def front_graph(self) -> TensorCall:
        """Normaliser + encoders as a graph: observations -> the conditioning tensors (outputs
        ``enc_<cond input name>``, so none is named like an observation)."""
        outs, taken = [], set(self.obs_names)
        for name in self.sampler_graph.input_names[: len(self.sampler_graph.cond_keys)]:
            out = f"enc_{name}"
            while out in taken:
                out += "_"
            outs.append(out)
            taken.add(out)
        n = len(self.obs_names)
        inputs = dict(zip(self.obs_names, list(self._examples.values())[:n]))
        axes = {k: self.batch_axes[k] for k in self.obs_names}
        return TensorCall(self.front, inputs, output_names=outs, batch_axes=axes)

    def back_graph(self) -> TensorCall | None:
        """Un-normaliser + executed steps as a graph ``sampled -> action`` (``None`` when there
        is neither)."""
        if self.back.empty:
            return None
        sampled = self.sampler_graph._examples["noise"]
        return TensorCall(self.back, {"sampled": sampled}, output_names=("action",))

    def parity_scale(self) -> np.ndarray | None:
        """Per action dimension, what turns an error in the policy's action units into one in
        the sampler's normalised units (the un-normaliser's ``scale``), so parity reads the same
        for actions in pixels or in [-1, 1]: float32 rounding of a 500-pixel action is ~5e-5
        absolute. ``None`` (raw units) for an un-normaliser that is not affine.

        >>> from policyprune.bench.spec import PolicySpec
        >>> from policyprune.adapters.dpt import TransformerForDiffusion
        >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
        ...     n_head=2, n_emb=16, causal_attn=True)
        >>> spec = PolicySpec.from_policy(m, sampler="consistency", nfe=1)
        >>> g = PolicyGraph.from_spec(spec, unnormalizer=(torch.tensor([0.5, 4.0]), torch.zeros(2)))
        >>> g.parity_scale().tolist()
        [0.5, 4.0]
        """
        unnorm = self.back.unnormalizer
        if isinstance(unnorm, AffineNormalizer) and unnorm.inverse:
            return unnorm.scale.detach().cpu().numpy().astype(np.float64)
        return None

    def forward(self, *inputs: Tensor) -> Tensor:
        n = len(self.obs_names)
        cond = self.front(*inputs[:n])
        action = self.sampler_graph(*cond, *inputs[n:])  # (B, T, Da)
        return self.back(action)  # (B, Ta, Da)

    # ---- convenience constructors ---------------------------------------------------------
    @classmethod
    def from_spec(
        cls,
        spec: Any,
        normalizer: Any = None,
        unnormalizer: Any = None,
        *,
        action_steps: tuple[int, int] | None = None,
        action_field: str = "action",
    ) -> PolicyGraph:
        """The policy of a :class:`~policyprune.bench.spec.PolicySpec`: its encoder components
        (each a graph whose inputs are raw observations and whose outputs are conditioning keys)
        in front of its sampler; a conditioning tensor no encoder produces is an observation of
        its own name (the spec's example value).

        >>> from policyprune.bench.spec import PolicySpec
        >>> from policyprune.adapters.dpt import TransformerForDiffusion
        >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
        ...     n_head=2, n_emb=16, causal_attn=True)
        >>> spec = PolicySpec.from_policy(m, sampler="consistency", nfe=1)
        >>> PolicyGraph.from_spec(spec).input_names  # no encoder: the conditioning is the input
        ('cond', 'noise')
        """
        for attr in ("sampler", "encoders", "condition"):
            if not hasattr(spec, attr):
                raise InvalidType(
                    "spec", "a PolicySpec (sampler, encoders, condition())", type(spec).__name__
                )
        observations: dict[str, Tensor] = {}
        axes: dict[str, int] = {}
        encoders: dict[str | tuple[str, ...], Encoder] = {}
        for comp in spec.encoders:
            graph = comp.graph
            if not isinstance(graph, GraphModule):
                raise InvalidType(
                    f"spec.encoders[{comp.name!r}].graph",
                    "a policyprune.deploy.wrap graph module",
                    type(graph).__name__,
                )
            for name in graph.input_names:
                ex = graph._examples[name]
                seen = observations.get(name)
                if seen is not None and seen.shape[1:] != ex.shape[1:]:
                    raise InvalidValue(
                        f"spec.encoders[{comp.name!r}] input {name!r}",
                        f"the shape another encoder gives it ({_shape(seen)})",
                        _shape(ex),
                    )
                observations.setdefault(name, ex)
                if graph.batch_axes[name] != 0:
                    axes[name] = graph.batch_axes[name]
            outs = tuple(graph.output_names)
            encoders[outs if len(outs) > 1 else outs[0]] = (graph, graph.input_names)
        cond = spec.condition()
        tensors, _ = split_condition(cond)
        for key, value in tensors.items():
            produced = any(key == k or (isinstance(k, tuple) and key in k) for k in encoders)
            if not produced and key not in observations:
                observations[key] = value
        return cls(
            spec.sampler,
            observations,
            encoders=encoders,
            normalizer=normalizer,
            unnormalizer=unnormalizer,
            action_steps=action_steps,
            cond=cond,
            batch_axes=axes,
            action_field=action_field,
        )

    @classmethod
    def from_diffusion_policy(
        cls,
        ckpt: Any,
        sampler: nn.Module,
        observations: Mapping[str, Tensor] | None = None,
        *,
        encoder: Any = None,
        executed_only: bool = True,
    ) -> PolicyGraph:
        """A Diffusion Policy as its ``predict_action``: the checkpoint's normaliser on the
        observations, the (image policies') observation encoder, ``sampler``, the action
        un-normaliser and the executed steps (:func:`executed_steps`; all of the horizon with
        ``executed_only=False`` or a ``pred_action_steps_only`` policy).

        ``ckpt`` is read by attributes (``normalizer.params``, ``meta.n_obs_steps`` /
        ``n_action_steps`` / ``obs_as_cond`` / ``pred_action_steps_only``, ``obs_encoder``):
        :func:`policyprune.adapters.dpt.load_checkpoint`'s result. Low-dim: the observation
        ``obs`` (B, n_obs_steps, obs_dim) is normalised and conditions the sampler.
        Image: ``encoder`` (default ``ckpt.obs_encoder``) is called with the normalised
        ``observations`` (example tensors, which the checkpoint does not record) and returns
        the conditioning (B, n_obs_steps, cond_dim).

        >>> PolicyGraph.from_diffusion_policy(object(), None)
        Traceback (most recent call last):
        ...
        policyprune.errors.InvalidType: ckpt: expected a Diffusion Policy checkpoint (normalizer.params, meta.n_obs_steps, meta.n_action_steps), got object
        """
        normalizer = getattr(ckpt, "normalizer", None)
        meta = getattr(ckpt, "meta", None)
        if _params(normalizer) is None or not all(
            hasattr(meta, a) for a in ("n_obs_steps", "n_action_steps")
        ):
            raise InvalidType(
                "ckpt",
                "a Diffusion Policy checkpoint (normalizer.params, meta.n_obs_steps, "
                "meta.n_action_steps)",
                type(ckpt).__name__,
            )
        params = _params(normalizer)
        encoder = encoder if encoder is not None else getattr(ckpt, "obs_encoder", None)
        n_obs = int(meta.n_obs_steps)
        if encoder is None:
            if not getattr(meta, "obs_as_cond", True):
                raise InvalidValue(
                    "ckpt.meta.obs_as_cond",
                    "True (observations condition the denoiser; inpainting policies are "
                    "not supported)",
                    False,
                )
            if "obs" not in params:
                raise InvalidValue("ckpt.normalizer.params", "an 'obs' field", sorted(params))
            if observations is None:
                dim = int(torch.as_tensor(params["obs"][0]).numel())
                observations = {"obs": torch.zeros(1, n_obs, dim)}
            encoders: Any = "obs"
        else:
            if observations is None:
                raise InvalidValue(
                    "observations",
                    "example raw observations {name: (B, n_obs_steps, ...)} for an image "
                    "policy (the checkpoint does not record their shapes)",
                    None,
                )
            encoders = encoder
        steps = None
        if executed_only and not getattr(meta, "pred_action_steps_only", False):
            steps = executed_steps(n_obs, int(meta.n_action_steps))
        return cls(
            sampler,
            observations,
            encoders=encoders,
            normalizer=normalizer,
            unnormalizer=normalizer,
            action_steps=steps,
        )


# ---- construction checks ---------------------------------------------------------------------
def _check_observations(observations: Any) -> dict[str, Tensor]:
    if not isinstance(observations, Mapping) or not observations:
        raise InvalidType(
            "observations",
            "a non-empty dict {name: example tensor (batch first)}",
            type(observations).__name__,
        )
    bad = [k for k, v in observations.items() if not isinstance(v, Tensor) or v.ndim == 0]
    if bad:
        got = {k: type(observations[k]).__name__ for k in bad}
        raise InvalidType("observations", "a tensor with a batch axis under every name", got)
    return {str(k): v for k, v in observations.items()}


def _common_batch(obs: dict[str, Tensor], axes: list[int]) -> int:
    sizes = {k: int(v.shape[a]) for (k, v), a in zip(obs.items(), axes)}
    if len(set(sizes.values())) != 1:
        raise InvalidValue("observations", "the same batch size in every observation", sizes)
    return next(iter(sizes.values()))


def _reference_condition(sampler: nn.Module, cond: Conditioning | None) -> Conditioning | None:
    if cond is not None:
        if not isinstance(cond, Mapping):
            raise InvalidType("cond", "a conditioning dict", type(cond).__name__)
        return dict(cond)
    try:
        with torch.random.fork_rng(devices=[]):  # adapters draw random examples
            return sampler.adapter.example_inputs(sampler.policy, batch=1).cond
    except NotImplementedError:  # the generic fallback: the encoders' outputs define it
        return None


def _resolve_normalizer(
    normalizer: Any, keys: tuple[str, ...]
) -> tuple[dict[int, nn.Module], nn.Module | None]:
    if normalizer is None:
        return {}, None
    params = _params(normalizer)
    if params is not None:
        per_field = {i: _affine(f"normalizer.params[{k!r}]", params[k], False)
                     for i, k in enumerate(keys) if k in params}  # fmt: skip
        if not per_field:
            raise InvalidValue(
                "normalizer",
                f"a field named like one of the observations {list(keys)}",
                f"fields {sorted(params)}",
            )
        return per_field, None
    if isinstance(normalizer, Mapping):
        per_field = {}
        for k, value in normalizer.items():
            if k not in keys:
                raise InvalidValue(
                    f"normalizer[{k!r}]", f"one of the observations {list(keys)}", repr(k)
                )
            per_field[keys.index(k)] = _as_module(f"normalizer[{k!r}]", value)
        return per_field, None
    if isinstance(normalizer, nn.Module) or callable(normalizer):
        module = _as_module("normalizer", normalizer)
        return ({0: module}, None) if len(keys) == 1 else ({}, module)
    raise InvalidType(
        "normalizer",
        "a dict {observation: module | function | (scale, offset)}, a module / function, or "
        "an object with params {field: (scale, offset)}",
        type(normalizer).__name__,
    )


def _resolve_unnormalizer(unnormalizer: Any, field: str) -> nn.Module | None:
    if unnormalizer is None:
        return None
    params = _params(unnormalizer)
    if params is None and isinstance(unnormalizer, Mapping):
        params = unnormalizer
    if params is not None:
        if field not in params:
            raise InvalidValue("unnormalizer", f"a field {field!r}", f"fields {sorted(params)}")
        return _affine(f"unnormalizer.params[{field!r}]", params[field], True)
    return _as_module("unnormalizer", unnormalizer, inverse=True)


def _resolve_encoders(
    encoders: Any, keys: tuple[str, ...], cond_keys: tuple[str, ...], open_keys: bool
) -> tuple[list[nn.Module], list[_Route]]:
    """The producers of every conditioning tensor; ``open_keys``: the sampler's keys are not
    known (no template), so the encoders' keys are taken as they are."""
    if encoders is None:
        spec: dict[Any, Any] = {}
    elif isinstance(encoders, Mapping):
        spec = dict(encoders)
    else:  # one producer for the sampler's only conditioning tensor
        if len(cond_keys) != 1:
            raise InvalidValue(
                "encoders",
                f"a dict {{cond key: encoder}} (the sampler reads {list(cond_keys)})",
                type(encoders).__name__,
            )
        spec = {cond_keys[0]: encoders}
    modules: list[nn.Module] = []
    routes: list[_Route] = []
    for target, producer in spec.items():
        writes = tuple(target) if isinstance(target, tuple) else (target,)
        field = f"encoders[{target!r}]"
        for key in writes:
            if not isinstance(key, str) or (not open_keys and key not in cond_keys):
                raise InvalidValue(
                    field, f"a conditioning key of the sampler, one of {list(cond_keys)}", key
                )
        if isinstance(producer, str):
            if producer not in keys or len(writes) != 1:
                raise InvalidValue(
                    field, f"the name of one observation, one of {list(keys)}", repr(producer)
                )
            routes.append(_Route(field, None, (keys.index(producer),), writes))
            continue
        reads = tuple(range(len(keys)))
        if isinstance(producer, tuple) and not isinstance(producer, nn.Module):
            if len(producer) != 2 or isinstance(producer[1], str):
                raise InvalidType(field, "(module, [observation names])", repr(producer))
            producer, names = producer
            missing = [n for n in names if n not in keys]
            if missing:
                raise InvalidValue(
                    field, f"observation names among {list(keys)}", f"also {missing}"
                )
            reads = tuple(keys.index(n) for n in names)
        if not (isinstance(producer, nn.Module) or callable(producer)):
            raise InvalidType(
                field,
                "an observation name, a module / function, or (module, [observation names])",
                type(producer).__name__,
            )
        modules.append(producer if isinstance(producer, nn.Module) else _Call(producer))
        routes.append(_Route(field, len(modules) - 1, reads, writes))
    written = [k for r in routes for k in r.writes]
    twice = sorted({k for k in written if written.count(k) > 1})
    if twice:
        raise InvalidValue("encoders", "one producer per conditioning key", f"twice: {twice}")
    for key in cond_keys:  # no producer: the observation of the same name, if any
        if key not in written:
            if key not in keys:
                raise InvalidValue(
                    "encoders",
                    f"a producer for every conditioning tensor of the sampler {list(cond_keys)} "
                    f"(or an observation of the key's name; observations: {list(keys)})",
                    f"none for {key!r}",
                )
            routes.append(_Route(f"observations[{key!r}]", None, (keys.index(key),), (key,)))
    read = {i for r in routes for i in r.reads}
    unused = [k for i, k in enumerate(keys) if i not in read]
    if unused:
        raise InvalidValue(
            "observations",
            "only observations an encoder reads or that pass on as conditioning",
            f"unused {unused}",
        )
    return modules, routes


def _field_of(routes: list[_Route], key: str) -> str:
    return next(r.field for r in routes if key in r.writes)


def _run_piece(field: str, module: nn.Module, args: tuple[Tensor, ...]) -> Any:
    """``module(*args)`` in eval / no-grad, its error re-raised naming the field."""
    try:
        with traceable(module):
            return module(*args)
    except (InvalidValue, InvalidType):
        raise
    except Exception as err:
        shapes = ", ".join(_shape(a) for a in args)
        raise InvalidValue(
            field, f"a module / function of tensors ({shapes})", f"an error: {root_cause(err)}"
        ) from err


def _check_condition_entry(
    field: str, key: str, value: Any, ref: Tensor | None, batch: int
) -> None:
    if not isinstance(value, Tensor):
        raise InvalidType(field, f"a tensor (the conditioning {key!r})", type(value).__name__)
    if ref is None:
        want_shape, want_dtype = None, None
    else:
        want_shape, want_dtype = tuple(ref.shape[1:]), ref.dtype
    ok = value.ndim >= 1 and value.shape[0] == batch
    ok = ok and (want_shape is None or tuple(value.shape[1:]) == want_shape)
    ok = ok and (want_dtype is None or value.dtype == want_dtype)
    if not ok:
        per_sample = "" if want_shape is None else "".join(f", {d}" for d in want_shape)
        dtype = "" if want_dtype is None else " " + str(want_dtype).removeprefix("torch.")
        raise InvalidValue(
            field,
            f"an output of shape (B{per_sample}){dtype} (the sampler's conditioning {key!r})",
            _shape(value),
        )


def _check_steps(steps: Any, action_shape: tuple[int, ...]) -> tuple[int, int] | None:
    if steps is None:
        return None
    horizon = action_shape[0]
    expected = f"(start, stop) ints with 0 <= start < stop <= {horizon} (the sampler's horizon)"
    if isinstance(steps, slice):
        steps = (steps.start or 0, horizon if steps.stop is None else steps.stop)
    if (
        not isinstance(steps, (tuple, list))
        or len(steps) != 2
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in steps)
    ):
        raise InvalidType("action_steps", expected, repr(steps))
    start, stop = int(steps[0]), int(steps[1])
    if not 0 <= start < stop <= horizon:
        raise InvalidValue("action_steps", expected, repr(tuple(steps)))
    return start, stop


# ---- export ----------------------------------------------------------------------------------
def _blame(graph: PolicyGraph, tol: float) -> None:
    """Raise :class:`InvalidValue` naming the first piece (normaliser, encoder, un-normaliser)
    that does not trace faithfully on its own, as the exporters trace it (batch 2, the batch
    axis dynamic): torch.export fails on it, or its trace does not give eager's output at
    another batch (it left torch and baked the example's values or batch in); return when every
    piece does."""

    class Piece(nn.Module):
        def __init__(self, module: nn.Module) -> None:
            super().__init__()
            self.module = module

        def forward(self, *args: Tensor) -> Any:
            return self.module(*args)

    gen = torch.Generator().manual_seed(0)
    batch = torch.export.Dim("batch", min=1, max=65536)
    for field, module, args, axes in graph._pieces:
        piece = Piece(module)
        traced_args = tuple(resize_batch(a, 2, ax, gen) for a, ax in zip(args, axes))
        dims = (tuple({ax: batch} for ax in axes),)  # one spec per positional tensor
        diff = 0.0
        try:
            with traceable(piece), quiet():
                program = torch.export.export(piece, traced_args, dynamic_shapes=dims)
                traced = program.module()
                # two draws at other batches: a piece that keeps state outside torch (or reads
                # globals) can match the trace once and drift on the next call
                for n in (3, 1):
                    fresh = tuple(resize_batch(a, n, ax, gen) for a, ax in zip(args, axes))
                    diff = max(diff, _max_diff(piece(*fresh), traced(*fresh)))
        except Exception as err:
            raise InvalidValue(
                field, TRACEABLE, f"one that does not trace ({root_cause(err)})"
            ) from err
        if diff > tol:
            raise InvalidValue(
                field,
                TRACEABLE,
                f"one whose trace ignores its input (max abs difference {diff:.3g} from eager on "
                "new inputs: the graph would hold values fixed at trace time)",
            )


def _max_diff(want: Any, got: Any) -> float:
    pairs = zip(
        want if isinstance(want, (tuple, list)) else (want,),
        got if isinstance(got, (tuple, list)) else (got,),
    )
    return max(float((a.float() - b.float()).abs().max()) for a, b in pairs)


def _rename_output(model: Any, old: str, new: str) -> None:
    # The top graph's output `old` (produced by a top-level node) becomes `new`.
    for node in model.graph.node:
        for i, name in enumerate(node.output):
            if name == old:
                node.output[i] = new
    for out in model.graph.output:
        if out.name == old:
            out.name = new


def _loop_model(graph: PolicyGraph, optimize: bool, opset: int | None) -> Any:
    """The policy with the sampler as an ONNX ``Loop``: the front graph (normaliser +
    encoders), :func:`~.loop.export_loop_onnx`'s model, the back graph, merged by
    ``onnx.compose`` (prefixes keep their names apart)."""
    import onnx

    from .loop import _inline, export_loop_onnx

    front, back = graph.front_graph(), graph.back_graph()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            export_loop_onnx(
                graph.sampler, Path(tmp) / "sampler.onnx", graph.sampler_condition(),
                optimize=optimize, opset=opset,
            )  # fmt: skip
        except NotImplementedError as err:
            raise InvalidValue("loop", "a sampler with a loop form", "True", str(err)) from err
        export_onnx(front, Path(tmp) / "front.onnx", optimize=optimize, opset=opset)
        sampler_m = onnx.load(str(Path(tmp) / "sampler.onnx"))
        front_m = _inline(onnx.load(str(Path(tmp) / "front.onnx")))
        back_m = None
        if back is not None:
            export_onnx(back, Path(tmp) / "back.onnx", optimize=optimize, opset=opset)
            back_m = _inline(onnx.load(str(Path(tmp) / "back.onnx")))
    # front: every name but its inputs (the observations) gets the prefix
    front_m = onnx.compose.add_prefix(front_m, _POLICY, rename_inputs=False)
    cond_inputs = graph.sampler_graph.input_names[: len(graph.sampler_graph.cond_keys)]
    io_map = [(_POLICY + o, c) for o, c in zip(front.output_names, cond_inputs)]
    model = onnx.compose.merge_models(front_m, sampler_m, io_map=io_map)
    if back_m is not None:
        sampled = _POLICY + "sampled"
        _rename_output(model, "action", sampled)
        back_m = onnx.compose.add_prefix(back_m, _POST, rename_outputs=False)
        model = onnx.compose.merge_models(model, back_m, io_map=[(sampled, _POST + "sampled")])
    # merge_models lists each domain once per model; one opset import per domain is the rule
    imports = {(o.domain, o.version) for o in model.opset_import}
    del model.opset_import[:]
    model.opset_import.extend(onnx.helper.make_opsetid(d, v) for d, v in sorted(imports))
    model.graph.name = "policyprune_loop_policy"
    return model


def _onnx_loop(
    graph: PolicyGraph,
    path: Path,
    draws: int,
    tol: float,
    strict: bool,
    optimize: bool,
    opset: int | None,
) -> tuple[OnnxSpec, Parity, str]:
    import onnx

    model = _loop_model(graph, optimize, opset)
    with atomic_path(path, "ONNX path") as tmp:
        onnx.save(model, str(tmp))
        onnx.checker.check_model(str(tmp), full_check=False)
        spec, parity = ort_parity(
            tmp, graph, draws, tol, strict, f"ONNX loop export of the policy to {path}"
        )
    note = "onnxruntime CPU vs torch; the sampler's steps as an ONNX Loop over one step graph"
    return dataclasses.replace(spec, path=str(path)), parity, note


def _as_policy_graph(policy: Any) -> PolicyGraph:
    if isinstance(policy, PolicyGraph):
        return policy
    from ..bench.spec import PolicySpec  # not a model family: the generic spec

    if isinstance(policy, PolicySpec):
        return PolicyGraph.from_spec(policy)
    raise InvalidType(
        "policy",
        "a PolicyGraph (PolicyGraph(...), .from_spec(spec), .from_diffusion_policy(ckpt, "
        "sampler)) or a PolicySpec",
        type(policy).__name__,
    )


def export_policy(
    policy: PolicyGraph | Any,
    path: str | os.PathLike,
    format: Format = "onnx",
    *,
    loop: bool = False,
    precision: str | None = None,
    batch: int = 1,
    parity_draws: int = 20,
    tol: float | None = None,
    strict: bool = True,
    optimize: bool = True,
    opset: int | None = None,
    deployment_target: str = "iOS16",
) -> ExportResult:
    """Export the whole policy (observations in, action out) as one graph, parity-checked.

    The graph's inputs are :class:`PolicyGraph`'s (observations, ``noise``, ``step_noise``
    when the sampler re-noises); it has no random ops, so it is compared with the torch
    policy on the same inputs, ``parity_draws`` random draws (batches 1 and 3 for ONNX),
    before the file appears (``strict``: raise :class:`~.parity.ParityError` above ``tol``).
    A piece that does not trace (a normaliser calling ``.numpy()``, branching on values) is
    named in an :class:`~policyprune.errors.InvalidValue`.

    Args:
        policy: a :class:`PolicyGraph`, or a :class:`~policyprune.bench.spec.PolicySpec`
            (:meth:`PolicyGraph.from_spec` without normalisers).
        path: ``.onnx`` file or ``.mlpackage`` directory, written atomically.
        format: ``"onnx"`` (dynamic batch) or ``"coreml"`` (mlprogram at ``batch``; converted
            here, run and parity-checked only on macOS).
        loop: ONNX only: the sampler's steps as an ONNX ``Loop`` (:mod:`.loop`), the
            normaliser and encoders before it, the un-normaliser after; same inputs/output.
        precision: ``"fp32"`` (ONNX; Core ML option), ``"fp16"`` (Core ML default), or Core ML's
            compressed weights ``"int8"`` / ``"palettize-6"`` / ``"palettize-4"``.
        tol: max abs error allowed (default 1e-4 for FP32, 5e-2 for FP16).
        optimize, opset, deployment_target: as :func:`policyprune.export`.

    Arguments are checked before anything is traced:

    >>> export_policy(None, "policy.onnx", format="tflite")
    Traceback (most recent call last):
    ...
    ValueError: format: expected one of ['onnx', 'coreml'], got 'tflite'
    """
    if format not in FORMATS:
        raise ValueError(f"format: expected one of {list(FORMATS)}, got {format!r}")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise InvalidValue("batch", "an int >= 1", repr(batch))
    if isinstance(parity_draws, bool) or not isinstance(parity_draws, int) or parity_draws < 1:
        raise InvalidValue("parity_draws", "an int >= 1", repr(parity_draws))
    if not isinstance(loop, bool):
        raise InvalidType("loop", "a bool", type(loop).__name__)
    if loop and format != "onnx":
        raise InvalidValue(
            "loop", "False with format 'coreml' (the loop export is ONNX only)", True
        )
    precision = precision or ("fp32" if format == "onnx" else "fp16")
    if format == "onnx" and precision != "fp32":
        raise InvalidValue("precision", "'fp32' (ONNX export is fp32 only)", repr(precision))
    out = check_output_path(path, "export path")
    graph = _as_policy_graph(policy)
    check_not_gated(graph.sampler)
    # compressed Core ML weights (int8, palettize-N): parity reported on macOS, not asserted
    tol = TOLERANCE.get(precision) if tol is None else float(tol)
    start = time.perf_counter()
    try:
        if format == "onnx" and loop:
            spec, parity, note = _onnx_loop(graph, out, parity_draws, tol, strict, optimize, opset)
        elif format == "onnx":
            spec, parity, note = _onnx(graph, out, parity_draws, tol, strict, optimize, opset)
        else:
            spec, parity, note = _coreml(
                graph, out, precision, batch, parity_draws, tol, strict, deployment_target
            )
    except Exception as err:
        if isinstance(err, (ValidationError, OSError)):  # bad arguments, a refused write
            raise
        # An exporter error, a parity failure or a runtime refusing the graph (a piece that
        # baked its example in can fix the batch axis): name the piece when one is the cause.
        try:
            # names the piece that does not trace
            _blame(graph, TOLERANCE["fp32"] if tol is None else min(tol, TOLERANCE["fp32"]))
        except InvalidValue as named:
            raise named from err
        raise
    note = f"{note}; the whole policy (observations -> action)"
    return ExportResult(out, format, spec, parity, graph.nfe, time.perf_counter() - start, note)


__all__ = ["TRACEABLE", "AffineNormalizer", "PolicyGraph", "executed_steps", "export_policy"]
