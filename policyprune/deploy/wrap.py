"""Tensor-only graph modules: what export and the latency backends trace.

Conditioning is a dict of tensors and static Python values; graph formats take positional
tensors. These wrappers flatten the tensor entries (sorted by key, each a named input, batch
first) and bake the static ones, so every module here is called as ``module(*inputs.values())``:

* :class:`SamplerGraph` -- the whole K-step sampler: ``(*cond, noise[, step_noise]) -> action``;
* :class:`DenoiserGraph` -- one denoiser call on prepared conditioning: ``(sample, t, *cond)``;
* :class:`PrepareGraph` -- the adapter's once-per-chunk ``prepare_condition``;
* :class:`TensorCall` -- any module with positional tensor arguments, under input names.

Each one carries ``input_names``, ``output_names`` and ``batch_axes`` (input name -> the axis
that holds the batch) for the exporters, and ``example_inputs(batch)`` for parity and timing.
Every ``forward`` takes ``*inputs`` so the exporters can give one dynamic-shape spec per input.

Example:
    >>> import torch
    >>> from torch import nn
    >>> g = TensorCall(nn.Linear(4, 2), {"x": torch.zeros(1, 4)}, output_names=("y",))
    >>> g.input_names, tuple(g.example_inputs(batch=3)["x"].shape)
    (('x',), (3, 4))
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ..adapter import Adapter, Conditioning
from ..inputs import resize_batch  # re-exported: deploy.wrap.resize_batch is public

_NAME_RE = re.compile(r"[^0-9A-Za-z_]")
RESERVED = ("noise", "step_noise", "sample", "t", "action")


def split_condition(cond: Mapping[str, Any]) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """``(tensors sorted by key, static values)`` of a conditioning dict.

    >>> split_condition({"b": torch.zeros(1), "mode": "lang", "a": torch.ones(1)})[0].keys()
    dict_keys(['a', 'b'])
    """
    if not isinstance(cond, Mapping):
        raise TypeError(f"cond: expected a dict of tensors and static values, got {type(cond)!r}")
    tensors = {k: cond[k] for k in sorted(cond) if isinstance(cond[k], Tensor)}
    static = {k: v for k, v in cond.items() if not isinstance(v, Tensor)}
    return tensors, static


def graph_name(key: str) -> str:
    """A conditioning key as a graph input name (letters, digits and ``_``; Core ML needs it).

    >>> graph_name("obs.image-0")
    'obs_image_0'
    """
    name = _NAME_RE.sub("_", str(key))
    return name if name[:1].isalpha() or name[:1] == "_" else f"in_{name}"


def _unique_names(keys: Sequence[str], taken: Sequence[str]) -> tuple[str, ...]:
    names = tuple(graph_name(k) for k in keys)
    clash = sorted({n for n in names if names.count(n) > 1 or n in taken})
    if clash:
        raise ValueError(
            f"cond keys {list(keys)}: give the graph input names {clash} twice or clash with "
            f"the reserved names {list(taken)}; rename those conditioning entries"
        )
    return names


class GraphModule(nn.Module):
    """Base of the wrappers: names, batch axes and example inputs of positional tensors.

    >>> TensorCall(nn.Identity(), {"x": torch.zeros(1, 2)}).example_inputs(4)["x"].shape
    torch.Size([4, 2])
    """

    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    batch_axes: dict[str, int]
    _examples: dict[str, Tensor]

    def example_inputs(
        self, batch: int = 1, generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        """Random inputs at ``batch`` (the template's per-sample shapes), keyed by input name."""
        if batch < 1:
            raise ValueError(f"batch: expected an integer >= 1, got {batch}")
        return {
            n: resize_batch(self._examples[n], batch, self.batch_axes[n], generator)
            for n in self.input_names
        }


class TensorCall(GraphModule):
    """``module(*tensors)`` under input names (batch axis 0 unless ``batch_axes`` says).

    >>> TensorCall(nn.Identity(), {"x": torch.zeros(2, 3)})(torch.ones(2, 3)).shape
    torch.Size([2, 3])
    """

    def __init__(
        self,
        module: nn.Module,
        inputs: Mapping[str, Tensor],
        output_names: Sequence[str] = ("output",),
        batch_axes: Mapping[str, int] | None = None,
    ) -> None:
        super().__init__()
        self.module = module
        self.input_names = _unique_names(list(inputs), ())
        self.output_names = tuple(output_names)
        self._examples = dict(zip(self.input_names, inputs.values()))
        given = dict(batch_axes or {})
        self.batch_axes = {n: given.get(k, 0) for n, k in zip(self.input_names, inputs)}

    def forward(self, *inputs: Tensor) -> Any:
        return self.module(*inputs)


class DenoiserGraph(GraphModule):
    """One denoiser call, ``adapter.denoise_prepared(policy, sample, t, prepared)``.

    ``prepared`` is the output of ``adapter.prepare_condition``: its tensor entries become the
    inputs after ``sample`` and ``t``; its static values are baked in.

    Sketch, not run as a doctest (``policy``, ``adapter`` and ``cond`` are the user's)::

        g = DenoiserGraph(policy, adapter, adapter.prepare_condition(policy, ex.cond))
    """

    def __init__(
        self,
        policy: nn.Module,
        adapter: Adapter,
        prepared: Conditioning,
        sample: Tensor,
        t: Tensor,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.adapter = adapter
        tensors, self.static = split_condition(prepared)
        self.cond_keys = tuple(tensors)
        names = _unique_names(self.cond_keys, ("sample", "t"))
        self.input_names = ("sample", "t", *names)
        self.output_names = ("denoised",)
        self.batch_axes = dict.fromkeys(self.input_names, 0)
        self._examples = {"sample": sample, "t": t, **dict(zip(names, tensors.values()))}

    def example_inputs(
        self, batch: int = 1, generator: torch.Generator | None = None
    ) -> dict[str, Tensor]:
        """As the base class, but ``t`` is drawn from the template's own values: a fresh
        ``randn`` would give negative EDM sigmas (invalid) and non-grid DDPM steps."""
        out = super().example_inputs(batch, generator)
        template = self._examples["t"].reshape(-1)
        gdev = generator.device if generator is not None else torch.device("cpu")
        idx = torch.randint(0, template.numel(), (batch,), generator=generator, device=gdev)
        out["t"] = template[idx.to(template.device)]
        return out

    def forward(self, *inputs: Tensor) -> Tensor:
        # One varargs signature for every wrapper: the exporters give one spec per input.
        sample, t, *cond = inputs
        prepared = {**dict(zip(self.cond_keys, cond)), **self.static}
        return self.adapter.denoise_prepared(self.policy, sample, t, prepared)  # (B, *A)


class PrepareGraph(GraphModule):
    """The tensor entries ``adapter.prepare_condition(policy, cond)`` adds or changes.

    Entries passed through unchanged (MDT-V keeps ``goal`` and ``state_images`` beside its
    ``context``) are not outputs: a graph may not name one tensor as both input and output.

    Sketch, not run as a doctest (``policy``, ``adapter`` and ``cond`` are the user's)::

        PrepareGraph(policy, adapter, cond).output_names == ("context", ...)
    """

    def __init__(self, policy: nn.Module, adapter: Adapter, cond: Conditioning) -> None:
        super().__init__()
        self.policy = policy
        self.adapter = adapter
        tensors, self.static = split_condition(cond)
        self.cond_keys = tuple(tensors)
        self.input_names = _unique_names(self.cond_keys, ())
        self.batch_axes = dict.fromkeys(self.input_names, 0)
        self._examples = dict(zip(self.input_names, tensors.values()))
        with torch.no_grad():
            out, _ = split_condition(adapter.prepare_condition(policy, dict(cond)))
        self.out_keys = tuple(k for k, v in out.items() if tensors.get(k) is not v)
        if not self.out_keys:
            raise ValueError(
                f"{type(adapter).__name__}.prepare_condition: expected at least one new or "
                f"changed tensor entry, got the inputs back unchanged ({sorted(out)})"
            )
        self.output_names = _unique_names(self.out_keys, ())

    def forward(self, *cond: Tensor) -> tuple[Tensor, ...]:
        prepared = self.adapter.prepare_condition(
            self.policy, {**dict(zip(self.cond_keys, cond)), **self.static}
        )
        return tuple(prepared[k] for k in self.out_keys)


def _step_noise_axis(sampler: nn.Module) -> int:
    # The axis of step_noise_shape that follows the batch; the samplers put it second.
    a, b = sampler.step_noise_shape(2), sampler.step_noise_shape(3)
    diff = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
    if len(diff) != 1:
        raise ValueError(
            f"sampler.step_noise_shape: expected exactly one axis to follow the batch, got "
            f"{tuple(a)} for batch 2 and {tuple(b)} for batch 3"
        )
    return diff[0]


def check_sampler(sampler: Any) -> None:
    """Raise unless ``sampler`` has the sampler interface export relies on.

    >>> check_sampler(nn.Linear(2, 2))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    TypeError: sampler: expected an nn.Module with the policyprune sampler interface ...
    """
    missing = [
        a
        for a in ("policy", "adapter", "nfe", "needs_step_noise", "step_noise_shape")
        if not hasattr(sampler, a)
    ]
    if not isinstance(sampler, nn.Module) or missing:
        raise TypeError(
            f"sampler: expected an nn.Module with the policyprune sampler interface "
            f"(forward(noise, cond, step_noise), policy, adapter, nfe, needs_step_noise, "
            f"step_noise_shape); {type(sampler).__name__} lacks {missing or ['nn.Module']}"
        )


class SamplerGraph(GraphModule):
    """The whole sampler as one tensor-only module: ``(*cond, noise[, step_noise]) -> action``.

    ``step_noise`` is an input only when the sampler consumes it and it is not empty (a 1-step
    consistency sampler has none), so the exported graph has no random ops and matches torch
    exactly for the same inputs.

    Args:
        sampler: a policyprune sampler (see :mod:`policyprune.sampling`).
        cond: example conditioning; its tensor keys (sorted) become inputs, the rest is baked.
            ``None``: the adapter's example inputs.
        action_shape: one sample's action shape; default: the sampler's ``action_shape``
            (fixed at its construction), else the adapter's.

    >>> from policyprune import get_adapter
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune.sampling import ConsistencySampler
    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> g = SamplerGraph(ConsistencySampler(m, get_adapter(m), DiscreteSchedule.make(100), nfe=4))
    >>> g.input_names, g.output_names
    (('cond', 'noise', 'step_noise'), ('action',))
    """

    def __init__(
        self,
        sampler: nn.Module,
        cond: Conditioning | None = None,
        action_shape: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        check_sampler(sampler)
        self.sampler = sampler
        policy, adapter = sampler.policy, sampler.adapter
        if cond is None:
            cond = adapter.example_inputs(policy, batch=1).cond
        tensors, self.static = split_condition(cond)
        self.cond_keys = tuple(tensors)
        names = _unique_names(self.cond_keys, RESERVED)
        batch = next(iter(tensors.values())).shape[0] if tensors else 1
        if action_shape is None:
            # The sampler fixed its shape when built; asking the adapter again would fail for
            # adapters that cannot build inputs (the generic fallback).
            action_shape = getattr(sampler, "action_shape", None) or adapter.action_shape(policy)
        action_shape = tuple(action_shape)
        like = next(iter(tensors.values()), None)
        dtype = like.dtype if like is not None and like.is_floating_point() else torch.float32
        self._examples = {
            **dict(zip(names, tensors.values())),
            "noise": torch.zeros(batch, *action_shape, dtype=dtype),
        }
        self.batch_axes = {**dict.fromkeys(names, 0), "noise": 0}
        shape = tuple(sampler.step_noise_shape(batch))
        self.uses_step_noise = bool(sampler.needs_step_noise) and all(s > 0 for s in shape)
        if self.uses_step_noise:
            self._examples["step_noise"] = torch.zeros(shape, dtype=dtype)
            self.batch_axes["step_noise"] = _step_noise_axis(sampler)
        self.input_names = tuple(self._examples)
        self.output_names = ("action",)

    @property
    def nfe(self) -> int:
        """The wrapped sampler's network evaluations."""
        return int(getattr(self.sampler, "network_calls", self.sampler.nfe))

    def condition(self) -> Conditioning:
        """The example condition the graph was built with (tensors and static entries): what
        another export of the same sampler (e.g. the loop form) needs to get the same inputs."""
        return {**dict(zip(self.cond_keys, self._examples.values())), **self.static}

    def forward(self, *inputs: Tensor) -> Tensor:
        n = len(self.cond_keys)
        cond = {**dict(zip(self.cond_keys, inputs[:n])), **self.static}
        step_noise = inputs[n + 1] if self.uses_step_noise else None
        return self.sampler(inputs[n], cond, step_noise)  # (B, *A)


__all__ = [
    "DenoiserGraph",
    "GraphModule",
    "PrepareGraph",
    "SamplerGraph",
    "TensorCall",
    "check_sampler",
    "graph_name",
    "resize_batch",
    "split_condition",
]
