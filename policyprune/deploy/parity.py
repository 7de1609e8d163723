"""Parity of an exported graph against the torch module it came from, on random draws.

Example:
    >>> import torch
    >>> from policyprune.deploy.wrap import TensorCall
    >>> g = TensorCall(torch.nn.Linear(3, 2), {"x": torch.zeros(1, 3)})
    >>> p = check_parity(g, lambda feeds: g(*feeds.values()).detach().numpy(), draws=2, tol=1e-6)
    >>> p.passed, p.batches
    (True, (1, 3))
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .tracing import traceable
from .wrap import GraphModule

#: Default tolerances (max abs error) by precision: FP32 graphs must match torch to 1e-4.
TOLERANCE = {"fp32": 1e-4, "fp16": 5e-2}

Candidate = Callable[[Mapping[str, Tensor]], Any]


class ParityError(AssertionError):
    """The exported graph's outputs differ from torch's by more than the tolerance.

    >>> Parity(1, (1,), 0.5, 0.5, 1e-4, (0.5,)).check()  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    policyprune.deploy.parity.ParityError: export: max abs error 0.5 (output units) over 1 draws ...
    """


@dataclass(frozen=True)
class Parity:
    """Max / mean abs error of exported vs torch outputs over ``draws`` random inputs.

    >>> Parity(2, (1, 3), 2e-7, 1e-7, 1e-4, (2e-7, 1e-7)).passed
    True
    """

    draws: int
    batches: tuple[int, ...]
    max_abs_err: float
    mean_abs_err: float
    tol: float | None
    per_draw: tuple[float, ...]
    #: what the errors are measured in: the graph's output, or (a graph with
    #: ``parity_scale()``, e.g. a policy whose un-normaliser is affine) the normalised action
    units: str = "output"

    @property
    def passed(self) -> bool | None:
        """``max_abs_err <= tol`` (``None`` when no tolerance was set)."""
        return None if self.tol is None else bool(self.max_abs_err <= self.tol)

    def to_json(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            "draws": self.draws,
            "batches": list(self.batches),
            "max_abs_err": self.max_abs_err,
            "mean_abs_err": self.mean_abs_err,
            "tol": self.tol,
            "passed": self.passed,
            "per_draw": list(self.per_draw),
            "units": self.units,
        }

    def check(self, what: str = "export") -> Parity:
        """Raise :class:`ParityError` when it did not pass; returns ``self``."""
        if self.passed is False:
            raise ParityError(
                f"{what}: max abs error {self.max_abs_err:.3g} ({self.units} units) over "
                f"{self.draws} draws "
                f"(batches {list(self.batches)}) exceeds the tolerance {self.tol:g}"
            )
        return self


def _as_numpy(out: Any) -> list[np.ndarray]:
    items = out if isinstance(out, (list, tuple)) else [out]
    return [
        (x.detach().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x)).astype(np.float64)
        for x in items
    ]


def check_parity(
    graph: GraphModule,
    candidate: Candidate,
    *,
    draws: int = 4,
    batches: Sequence[int] = (1, 3),
    tol: float | None = TOLERANCE["fp32"],
    seed: int = 0,
) -> Parity:
    """Compare ``candidate(inputs)`` with ``graph(*inputs)`` on ``draws`` random inputs.

    Draw ``i`` uses batch ``batches[i % len(batches)]``, so a dynamic batch axis is exercised
    on the same file. Inputs are seeded (``seed``) for reproducibility. A graph with a
    ``parity_scale()`` (per last-axis scale, e.g. a policy's affine un-normaliser) has its
    first output's errors multiplied by it: parity in the sampler's normalised units.

    Sketch, not run as a doctest (it needs an exported graph and its session)::

        check_parity(graph, lambda feeds: run_session(session, feeds)).max_abs_err
    """
    if draws < 1:
        raise ValueError(f"draws: expected an integer >= 1, got {draws}")
    gen = torch.Generator().manual_seed(seed)
    scale = getattr(graph, "parity_scale", lambda: None)()
    errs, means, used = [], [], []
    for i in range(draws):
        batch = int(batches[i % len(batches)])
        inputs = graph.example_inputs(batch=batch, generator=gen)
        with traceable(graph):
            ref = _as_numpy(graph(*inputs.values()))
        got = _as_numpy(candidate(inputs))
        if len(got) != len(ref) or any(a.shape != b.shape for a, b in zip(got, ref)):
            raise ParityError(
                f"parity: exported outputs have shapes {[a.shape for a in got]}, torch's "
                f"{[b.shape for b in ref]} (batch {batch})"
            )
        diffs = [np.abs(a - b) for a, b in zip(got, ref)]
        if scale is not None:
            diffs[0] = diffs[0] * np.abs(scale)  # (..., D) * (D,): normalised units
        errs.append(float(max(d.max(initial=0.0) for d in diffs)))
        means.append(float(np.mean([d.mean() for d in diffs])))
        used.append(batch)
    return Parity(
        draws=draws,
        batches=tuple(dict.fromkeys(used)),
        max_abs_err=max(errs),
        mean_abs_err=float(np.mean(means)),
        tol=tol,
        per_draw=tuple(errs),
        units="output" if scale is None else "normalised action",
    )


__all__ = ["TOLERANCE", "Parity", "ParityError", "check_parity"]
