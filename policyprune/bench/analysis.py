"""``analyze(spec)``: params, GFLOPs and per-backend latency of every component, in the layout
of the paper's Table 1, plus the whole sampler measured as one graph; ``compare`` runs an
original and a compressed spec in the same process and reports the speedup.

Totals (per backend):

* ``denoiser total`` = denoiser latency per call x NFE (the paper's "Total Latency" for DT);
* ``sampler`` = the whole K-step sampler timed as one call (one graph on ONNX Runtime /
  Core ML / ExecuTorch; the eager loop in torch). Up to ``max_graph_nfe`` steps the graph is
  unrolled; above it ONNX Runtime gets the loop form (one step graph inside an ONNX ``Loop``,
  :mod:`policyprune.deploy.loop`: export time independent of the steps) where the sampler has
  one, and the other exporting backends (whose unrolled export grows linearly with NFE, ~30 s
  per step for DP-T on a small CPU) report the total as per call x NFE; ``loop=`` overrides;
* ``total`` = encoders + sampler when measured, else encoders + prepare + denoiser total.

Usage (it times every component, seconds to minutes, so it is not run here)::

    from policyprune.bench import analyze, PolicySpec
    result = analyze(PolicySpec.from_policy(model), backends=["torch"])
    result.to_json()["total_latency_ms"]["torch"]
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from ..adapter import DenoiserInputs
from ..deploy.tracing import traceable
from ..deploy.wrap import GraphModule
from ..errors import InvalidType
from .flops import FLOPS_NOTE, count_flops
from .latency import Backend, LatencyStats, get_backend, parse_backends
from .params import params_read
from .spec import Component, PolicySpec

Progress = Callable[[str], None]
EXPORTING = ("onnxruntime", "coreml", "executorch")  # backends that trace the graph first


@dataclass
class Timed:
    """Latency of one graph per backend (``None`` with a reason where it could not run).

    >>> Timed().ms("torch") is None
    True
    """

    latency: dict[str, LatencyStats | None] = field(default_factory=dict)
    unavailable: dict[str, str] = field(default_factory=dict)
    #: seconds spent preparing (exporting + loading) the graph per backend, outside timing.
    prepare_s: dict[str, float] = field(default_factory=dict)

    def ms(self, backend: str) -> float | None:
        """Median ms on ``backend`` or ``None``."""
        stats = self.latency.get(backend)
        return None if stats is None else stats.median_ms

    def min_ms(self, backend: str) -> float | None:
        """Fastest call in ms on ``backend`` (the least disturbed by other load) or ``None``."""
        stats = self.latency.get(backend)
        return None if stats is None else stats.min_ms

    def latency_json(self, backends: Sequence[str]) -> dict[str, Any]:
        """``{"latency_ms": {b: ms|null}, "latency_p90_ms": ..., "unavailable": ...}``."""
        return {
            "latency_ms": {b: _round(self.ms(b)) for b in backends},
            "latency_p90_ms": {
                b: _round(s.p90_ms) if (s := self.latency.get(b)) else None for b in backends
            },
            "latency_min_ms": {b: _round(self.min_ms(b)) for b in backends},
            "repeats": {b: s.repeats if (s := self.latency.get(b)) else 0 for b in backends},
            "unavailable": dict(self.unavailable),
            "prepare_s": {b: round(v, 2) for b, v in self.prepare_s.items()},
        }


@dataclass
class ComponentResult(Timed):
    """One Table-1 column: params, GFLOPs per call, calls and latency per call.

    >>> from policyprune.bench.latency import summarize
    >>> c = ComponentResult(name="denoiser", calls=100)
    >>> c.latency["torch"] = summarize([0.001], 0, 1)
    >>> c.total_ms("torch")
    100.0
    """

    name: str = ""
    role: str = "encoder"
    params: int = 0
    active_params: int | None = None
    gflops_per_call: float = 0.0
    calls: int = 1

    def total_ms(self, backend: str) -> float | None:
        """Latency per call x calls."""
        ms = self.ms(backend)
        return None if ms is None else ms * self.calls

    def to_json(self, backends: Sequence[str]) -> dict[str, Any]:
        """The schema's component entry."""
        return {
            "name": self.name,
            "role": self.role,
            "params": self.params,
            "active_params": self.active_params,
            "gflops_per_call": round(self.gflops_per_call, 6),
            "calls": self.calls,
            **self.latency_json(backends),
            "total_ms": {b: _round(self.total_ms(b)) for b in backends},
        }


@dataclass
class SamplerResult(Timed):
    """The whole sampler timed as one call.

    >>> SamplerResult(kind="DDPMSampler", nfe=100).latency_json(["torch"])["latency_ms"]
    {'torch': None}
    """

    kind: str = ""
    nfe: int = 0
    #: per exporting backend, how the timed graph was built: "unrolled" or "loop"
    graph_form: dict[str, str] = field(default_factory=dict)


@dataclass
class Analysis:
    """Everything ``analyze`` measured for one spec; :meth:`to_json` is the schema's form.

    For example ``a = analyze(spec)`` then ``a.total_latency_ms("onnxruntime")`` and
    ``a.total_basis("onnxruntime")`` (what that total sums).
    """

    model: str
    backends: list[str]
    batch: int
    params_total: int
    components: list[ComponentResult]
    sampler: SamplerResult
    machine: dict[str, Any]
    settings: dict[str, Any]
    notes: list[str] = field(default_factory=list)

    def component(self, role: str) -> ComponentResult | None:
        """The first component with ``role`` (``"denoiser"``, ``"encoder"``, ``"prepare"``)."""
        return next((c for c in self.components if c.role == role), None)

    def denoiser_total_ms(self, backend: str) -> float | None:
        """Denoiser per call x NFE."""
        den = self.component("denoiser")
        return None if den is None else den.total_ms(backend)

    def total_basis(self, backend: str) -> str:
        """How :meth:`total_latency_ms` was formed on ``backend``."""
        if self.sampler.ms(backend) is not None:
            return "encoders + whole sampler"
        return "encoders + denoiser/call x NFE"

    def total_latency_ms(self, backend: str) -> float | None:
        """Encoders + sampler (measured), or encoders + per-call x NFE when not measured."""
        parts = [c.total_ms(backend) for c in self.components if c.role == "encoder"]
        sampler = self.sampler.ms(backend)
        if sampler is not None:
            parts.append(sampler)
        else:
            parts += [c.total_ms(backend) for c in self.components if c.role != "encoder"]
        return None if any(p is None for p in parts) else float(sum(parts))

    def to_json(self) -> dict[str, Any]:
        """The document ``analysis.schema.json`` describes."""
        bs = self.backends
        den = self.component("denoiser")
        return {
            "model": self.model,
            "backends": list(bs),
            "batch": self.batch,
            "params_total": self.params_total,
            "flops_note": FLOPS_NOTE,
            "components": [c.to_json(bs) for c in self.components],
            "sampler": {
                "kind": self.sampler.kind,
                "nfe": self.sampler.nfe,
                "gflops_total": round(
                    sum(
                        c.gflops_per_call * c.calls for c in self.components if c.role != "encoder"
                    ),
                    6,
                ),
                **self.sampler.latency_json(bs),
                "graph_form": dict(self.sampler.graph_form),
            },
            "denoiser_total_ms": {b: _round(self.denoiser_total_ms(b)) for b in bs} if den else {},
            "total_latency_ms": {b: _round(self.total_latency_ms(b)) for b in bs},
            "total_basis": {b: self.total_basis(b) for b in bs},
            "settings": dict(self.settings),
            "machine": dict(self.machine),
            "notes": list(self.notes),
        }


@dataclass
class Comparison:
    """Original vs compressed, measured in the same process with the same settings.

    For example ``compare(spec, spec.pruned("2:8").with_sampler("consistency", 4))`` then
    ``.speedup("torch")``.
    """

    original: Analysis
    compressed: Analysis

    def speedup(self, backend: str, what: str = "total") -> float | None:
        """original / compressed latency on ``backend``; ``what``: ``total`` or ``denoiser``."""
        get = (
            (lambda a: a.total_latency_ms(backend))
            if what == "total"
            else (lambda a: a.denoiser_total_ms(backend))
        )
        a, b = get(self.original), get(self.compressed)
        return None if a is None or b is None or b == 0 else a / b

    def to_json(self) -> dict[str, Any]:
        """The original's document with a ``compare`` section (the compressed one + speedups)."""
        doc = self.original.to_json()
        bs = self.original.backends
        doc["compare"] = {
            "compressed": self.compressed.to_json(),
            "speedup": {b: _round(self.speedup(b)) for b in bs},
            "denoiser_speedup": {b: _round(self.speedup(b, "denoiser")) for b in bs},
        }
        return doc


def _round(x: float | None, nd: int = 4) -> float | None:
    return None if x is None else round(float(x), nd)


def machine_info(threads: int | None = None) -> dict[str, Any]:
    """Platform, CPU, cores, load, library versions and date (for reproducibility).

    >>> "cpu_count" in machine_info()
    True
    """
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "system": platform.system(),
        "machine": platform.machine(),
        "processor": _cpu_name(),
        "cpu_count": os.cpu_count(),
        "threads": threads,
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    try:
        info["loadavg_1m"] = round(os.getloadavg()[0], 2)
    except OSError:
        info["loadavg_1m"] = None
    try:
        import onnxruntime

        info["onnxruntime"] = onnxruntime.__version__
    except ImportError:
        info["onnxruntime"] = None
    return info


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _failure(err: BaseException) -> str:
    # ExportError already names the graph and the root cause; others get theirs.
    from ..deploy.onnx import ExportError, root_cause

    return str(err) if isinstance(err, ExportError) else root_cause(err)


class _Runner:
    """Times graphs on the chosen backends, turning failures into 'unavailable' reasons."""

    def __init__(
        self,
        backends: list[Backend],
        warmup: int,
        repeats: int,
        budget_s: float | None,
        workdir: str,
        progress: Progress,
        seed: int,
    ) -> None:
        self.backends = backends
        self.warmup, self.repeats, self.budget_s = warmup, repeats, budget_s
        self.workdir, self.progress = workdir, progress
        self.reasons = {b.key: b.unavailable_reason() for b in backends}
        self.seed = seed

    def time(
        self,
        label: str,
        graph: GraphModule,
        batch: int,
        out: Timed,
        skip: dict[str, str] | None = None,
        loop: frozenset[str] = frozenset(),
    ) -> None:
        """Time ``graph`` on every backend into ``out``; backends whose key is in ``loop`` get
        the sampler's loop form (:meth:`OnnxRuntimeBackend.prepare_loop`)."""
        gen = torch.Generator().manual_seed(self.seed)
        inputs = graph.example_inputs(batch=batch, generator=gen)
        for b in self.backends:
            key = b.key
            reason = self.reasons[key] or (skip or {}).get(key)
            if reason:
                out.latency[key], out.unavailable[key] = None, reason
                continue
            how = " (exporting a loop graph)" if key in loop else " (exporting)"
            self.progress(f"{label}: {key}" + (how if b.name in EXPORTING else ""))
            try:
                start = time.perf_counter()
                prepare = b.prepare_loop if key in loop else b.prepare
                runner = prepare(graph, self.workdir)
                out.prepare_s[key] = time.perf_counter() - start
                out.latency[key] = b.measure(
                    runner, inputs, warmup=self.warmup, repeats=self.repeats, budget_s=self.budget_s
                )
                if isinstance(out, SamplerResult) and b.name in EXPORTING:
                    out.graph_form[key] = "loop" if key in loop else "unrolled"
            except Exception as err:  # noqa: BLE001 - one backend failing must not stop the rest
                out.latency[key], out.unavailable[key] = None, _failure(err)


def _has_loop_form(sampler: torch.nn.Module) -> bool:
    try:
        sampler.loop_table()
    except (NotImplementedError, AttributeError):
        return False
    return True


def _component_result(comp: Component, batch: int, seed: int) -> ComponentResult:
    gen = torch.Generator().manual_seed(seed)
    inputs = list(comp.graph.example_inputs(batch=batch, generator=gen).values())
    with traceable(comp.graph):  # eval mode: what deployment runs (dropout off)
        flops = count_flops(comp.graph, *inputs)
        params = params_read(lambda: comp.graph(*inputs), comp.params_root or comp.graph)
    return ComponentResult(
        name=comp.name,
        role=comp.role,
        params=params,
        active_params=comp.active_params,
        gflops_per_call=flops.gflops / batch,
        calls=comp.calls,
    )


def analyze(
    spec: PolicySpec | torch.nn.Module,
    backends: str | Sequence[str] = ("torch", "onnxruntime", "coreml"),
    *,
    example_inputs: DenoiserInputs | None = None,
    warmup: int = 2,
    repeats: int = 10,
    budget_s: float | None = 5.0,
    threads: int | None = 1,
    max_graph_nfe: int = 8,
    loop: bool | None = None,
    workdir: str | os.PathLike | None = None,
    progress: Progress | None = None,
    seed: int = 0,
) -> Analysis:
    """Measure ``spec``: params and GFLOPs per component, latency per component and backend,
    and the whole sampler as one call.

    Args:
        spec: what to analyze (a preset or :meth:`PolicySpec.from_policy`), or a bare
            ``nn.Module`` (analyzed as ``PolicySpec.from_policy(module, example_inputs=...)``).
        example_inputs: one denoiser call's inputs (:class:`policyprune.DenoiserInputs`), for
            policies whose adapter cannot build them (the generic fallback).
        backends: names from :data:`policyprune.bench.latency.BACKENDS` (or a comma string).
        warmup, repeats, budget_s: per graph: untimed calls, max timed calls, and the time
            after which timing stops early (never below 3 timed calls).
        threads: intra-op threads for torch and ONNX Runtime (None: the runtime's default).
        max_graph_nfe: the largest NFE whose whole sampler is exported unrolled for ONNX
            Runtime / Core ML / ExecuTorch (torch always times the eager loop).
        loop: ONNX Runtime's whole-sampler graph in loop form: ``None`` (default) above
            ``max_graph_nfe`` when the sampler has a loop form, ``True`` always (a sampler
            without one is reported unavailable there), ``False`` never.
        workdir: where exported graphs go (default: a temporary directory, removed after).
        progress: called with a short line before each measurement.

    GFLOPs are per sample (divided by the batch), 2 x MACs.

    Usage: ``analyze(PRESETS["dp-t"](), "torch,onnxruntime").to_json()`` (timing takes
    seconds to minutes). The spec is checked before anything is measured:

    >>> analyze("dp-t")  # a preset's name is not a spec: PRESETS["dp-t"]() is
    Traceback (most recent call last):
        ...
    policyprune.errors.InvalidType: spec: expected a PolicySpec or an nn.Module, got str
    """
    if isinstance(spec, torch.nn.Module):
        spec = PolicySpec.from_policy(spec, example_inputs=example_inputs)
    elif not isinstance(spec, PolicySpec):
        raise InvalidType("spec", "a PolicySpec or an nn.Module", type(spec).__name__)
    elif example_inputs is not None:
        spec = spec.with_example_inputs(example_inputs)
    names = parse_backends(list(backends) if not isinstance(backends, str) else backends)
    if max_graph_nfe < 0:
        raise ValueError(f"max_graph_nfe: expected an integer >= 0, got {max_graph_nfe}")
    if loop is not None and not isinstance(loop, bool):
        raise InvalidType("loop", "True, False or None", type(loop).__name__)
    progress = progress or (lambda _msg: None)
    objs = [get_backend(n, threads=threads) for n in names]
    with tempfile.TemporaryDirectory(prefix="policyprune-analyze-") as tmp:
        runner = _Runner(objs, warmup, repeats, budget_s, str(workdir or tmp), progress, seed)
        results = []
        for comp in spec.components():
            progress(f"{comp.name}: params and FLOPs")
            res = _component_result(comp, spec.batch, seed)
            runner.time(comp.name, comp.graph, spec.batch, res)
            results.append(res)
        sampler = SamplerResult(kind=spec.sampler_kind, nfe=spec.network_calls)
        too_long = spec.network_calls > max_graph_nfe
        has_loop = _has_loop_form(spec.sampler)
        looped = loop is True or (loop is None and too_long and has_loop)
        loop_keys = frozenset(b.key for b in objs if looped and b.name == "onnxruntime")
        skip = {}
        if too_long:
            for b in objs:
                if b.name in EXPORTING and b.key not in loop_keys:
                    skip[b.key] = (
                        f"whole-sampler graph not built for NFE {spec.network_calls} > "
                        f"max_graph_nfe {max_graph_nfe} (the unrolled export grows linearly with "
                        "NFE); the total uses denoiser per call x NFE"
                    )
        if not has_loop:
            for key in loop_keys:
                skip[key] = f"loop=True: {type(spec.sampler).__name__} has no loop form"
        runner.time(
            f"sampler ({spec.network_calls} steps)",
            spec.sampler_graph(),
            spec.batch,
            sampler,
            skip,
            loop_keys,
        )
    return Analysis(
        model=spec.name,
        backends=names,
        batch=spec.batch,
        params_total=sum(p.numel() for p in _all_params(spec)),
        components=results,
        sampler=sampler,
        machine={
            **machine_info(threads),
            "backends": [b.describe() for b in objs if runner.reasons[b.key] is None],
        },
        settings={
            "warmup": warmup,
            "repeats": repeats,
            "budget_s": budget_s,
            "threads": threads,
            "max_graph_nfe": max_graph_nfe,
            "loop": loop,
            "seed": seed,
        },
        notes=list(spec.notes),
    )


def _all_params(spec: PolicySpec) -> list[torch.nn.Parameter]:
    # Policy and encoders, each parameter once (an encoder may share the policy's).
    seen: dict[int, torch.nn.Parameter] = {}
    for module in [spec.policy, *(c.params_root or c.graph for c in spec.encoders)]:
        for p in module.parameters():
            seen.setdefault(id(p), p)
    return list(seen.values())


def compare(original: PolicySpec, compressed: PolicySpec, **kwargs: Any) -> Comparison:
    """``analyze`` both specs in this process with the same settings; see :class:`Comparison`.

    Usage (times both specs, so not run here):
    ``compare(spec, spec.pruned("2:8").with_sampler("consistency", 4)).speedup("onnxruntime")``.
    Each spec is checked as :func:`analyze` checks it:

    >>> compare("dp-t", "dp-t-lowdim")
    Traceback (most recent call last):
        ...
    policyprune.errors.InvalidType: spec: expected a PolicySpec or an nn.Module, got str
    """
    return Comparison(analyze(original, **kwargs), analyze(compressed, **kwargs))


__all__ = [
    "Analysis",
    "Comparison",
    "ComponentResult",
    "SamplerResult",
    "analyze",
    "compare",
    "machine_info",
]
