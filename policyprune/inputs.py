"""Example inputs for models whose adapter cannot build them (the generic fallback).

Shapes cannot be read from weights, so every API that needs them -- ``PolicySpec.from_policy``,
``analyze``, ``export``, ``insert_gates`` -- takes ``example_inputs=``: one
:class:`~policyprune.DenoiserInputs` (``sample`` (B, *action_shape), ``t`` (B,), ``cond`` a dict
of named tensors and static values). :func:`with_example_inputs` turns an adapter into one that
answers ``example_inputs`` / ``action_shape`` from them, so samplers and graphs built on it work
unchanged.

Example:
    >>> import torch
    >>> import policyprune as pp
    >>> from policyprune.generic import GenericAdapter
    >>> ex = pp.DenoiserInputs(torch.zeros(1, 8, 2), torch.tensor([5]), {"obs": torch.zeros(1, 4)})
    >>> adapter = with_example_inputs(GenericAdapter(), ex)
    >>> adapter.name, adapter.action_shape(None), adapter.example_inputs(None, batch=3).cond["obs"].shape
    ('generic', (8, 2), torch.Size([3, 4]))
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from .adapter import Adapter, DenoiserInputs
from .errors import InvalidType, InvalidValue, check_type

EXAMPLE_INPUTS_HINT = (
    "pass example_inputs=policyprune.DenoiserInputs(sample, t, cond) (one denoiser call's "
    "inputs; see docs/adapters.md)"
)


def check_example_inputs(inputs: Any, field: str = "example_inputs") -> DenoiserInputs:
    """``inputs`` when it is a usable :class:`DenoiserInputs`; else a clear error.

    >>> check_example_inputs(DenoiserInputs(torch.zeros(2, 4), torch.zeros(3), {}))
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: example_inputs.t: expected a scalar or a (2,) tensor (one time per sample), got shape (3,)
    """
    check_type(field, inputs, DenoiserInputs, "a policyprune.DenoiserInputs(sample, t, cond)")
    if not isinstance(inputs.sample, Tensor) or inputs.sample.ndim < 2:
        got = inputs.sample.shape if isinstance(inputs.sample, Tensor) else inputs.sample
        raise InvalidValue(
            f"{field}.sample", "a tensor (B, *action_shape) with a batch axis", repr(got)
        )
    batch = inputs.sample.shape[0]
    if not isinstance(inputs.t, Tensor):
        raise InvalidType(f"{field}.t", "a tensor (B,)", type(inputs.t).__name__)
    if inputs.t.ndim > 1 or (inputs.t.ndim == 1 and inputs.t.shape[0] != batch):
        raise InvalidValue(
            f"{field}.t",
            f"a scalar or a ({batch},) tensor (one time per sample)",
            f"shape {tuple(inputs.t.shape)}",
        )
    if not isinstance(inputs.cond, Mapping):
        raise InvalidType(
            f"{field}.cond", "a dict of tensors and static values", type(inputs.cond).__name__
        )
    return inputs


def resize_batch(
    x: Tensor, batch: int, axis: int = 0, generator: torch.Generator | None = None
) -> Tensor:
    """``x`` with ``batch`` entries along ``axis``: fresh ``randn`` for float tensors, the
    first entry repeated for the rest (token ids, masks), so values stay valid.

    >>> resize_batch(torch.tensor([[7, 8]]), 3).tolist()
    [[7, 8], [7, 8], [7, 8]]
    """
    shape = list(x.shape)
    shape[axis] = batch
    if x.is_floating_point():
        gdev = generator.device if generator is not None else x.device
        out = torch.randn(shape, generator=generator, device=gdev, dtype=x.dtype)
        return out.to(x.device)
    first = x.narrow(axis, 0, 1)
    return first.expand(*shape).contiguous()


def resize_inputs(
    inputs: DenoiserInputs, batch: int, generator: torch.Generator | None = None
) -> DenoiserInputs:
    """``inputs`` at ``batch`` samples: unchanged at their own batch; otherwise float tensors
    are fresh ``randn`` of the same per-sample shape, integer tensors repeat the first sample,
    and ``t`` takes values from the given times (so they stay valid DDPM steps / EDM sigmas).

    >>> ex = DenoiserInputs(torch.zeros(1, 8, 2), torch.tensor([7]), {"ids": torch.tensor([[3]])})
    >>> big = resize_inputs(ex, 4)
    >>> tuple(big.sample.shape), big.t.tolist(), big.cond["ids"].tolist()
    ((4, 8, 2), [7, 7, 7, 7], [[3], [3], [3], [3]])
    """

    if batch < 1:
        raise InvalidValue("batch", "an int >= 1", repr(batch))
    if inputs.sample.shape[0] == batch:
        return DenoiserInputs(inputs.sample, inputs.t, dict(inputs.cond))
    times = inputs.t.reshape(-1)
    gdev = generator.device if generator is not None else torch.device("cpu")
    pick = torch.randint(0, times.numel(), (batch,), generator=generator, device=gdev)
    cond = {
        k: resize_batch(v, batch, 0, generator) if isinstance(v, Tensor) and v.ndim else v
        for k, v in inputs.cond.items()
    }
    return DenoiserInputs(
        resize_batch(inputs.sample, batch, 0, generator), times[pick.to(times.device)], cond
    )


_WITH_INPUTS: dict[type, type] = {}


def _class_with_inputs(base: type[Adapter]) -> type[Adapter]:
    # One subclass per adapter class, named like it (error messages stay familiar); it keeps
    # every other method, so prepare_condition overrides, presets, time kind etc. still hold.
    cls = _WITH_INPUTS.get(base)
    if cls is None:

        def example_inputs(
            self: Any, policy: nn.Module, batch: int = 1, generator: torch.Generator | None = None
        ) -> DenoiserInputs:
            return resize_inputs(self.given_inputs, batch, generator)

        def action_shape(self: Any, policy: nn.Module) -> tuple[int, ...]:
            return tuple(self.given_inputs.sample.shape[1:])

        cls = type(
            base.__name__,
            (base,),
            {
                "example_inputs": example_inputs,
                "action_shape": action_shape,
                "__module__": base.__module__,
                "__qualname__": base.__qualname__,
                "__doc__": f"{base.__name__} answering example_inputs from given ones.",
                "_inputs_base": base,
            },
        )
        _WITH_INPUTS[base] = cls
    return cls


def with_example_inputs(adapter: Adapter, inputs: DenoiserInputs) -> Adapter:
    """A copy of ``adapter`` whose ``example_inputs`` (at any batch, see :func:`resize_inputs`)
    and ``action_shape`` come from ``inputs``; everything else is the adapter's own.

    >>> from policyprune.generic import GenericAdapter
    >>> ex = DenoiserInputs(torch.zeros(2, 8, 2), torch.zeros(2), {})
    >>> a = with_example_inputs(GenericAdapter(), ex)
    >>> isinstance(a, GenericAdapter), a.example_inputs(None, batch=2).sample is ex.sample
    (True, True)
    """
    check_type("adapter", adapter, Adapter, "a policyprune.Adapter")
    inputs = check_example_inputs(inputs)
    base = getattr(type(adapter), "_inputs_base", type(adapter))
    made = copy.copy(adapter)
    made.__class__ = _class_with_inputs(base)
    made.given_inputs = inputs  # type: ignore[attr-defined]
    return made


__all__ = [
    "EXAMPLE_INPUTS_HINT",
    "check_example_inputs",
    "resize_batch",
    "resize_inputs",
    "with_example_inputs",
]
