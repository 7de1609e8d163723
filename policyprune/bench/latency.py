"""Latency per backend: one class per runtime, one interface.

``backend.prepare(graph, workdir)`` builds a runner for a :mod:`policyprune.deploy.wrap` graph
(ONNX Runtime and Core ML export it first; that time is reported apart), and
``backend.measure(runner, inputs, ...)`` times it: warm-up calls, then up to ``repeats`` timed
calls (fewer when ``budget_s`` runs out, never fewer than ``min_repeats``), median and p90.

* :class:`TorchBackend` -- eager PyTorch, CPU (CUDA when available);
* :class:`OnnxRuntimeBackend` -- ONNX Runtime, CPU EP (CUDA EP when installed and a GPU is there);
* :class:`CoreMLBackend` -- Core ML, macOS only; elsewhere ``unavailable_reason()`` says why;
* :class:`ExecuTorchBackend` -- ExecuTorch with the XNNPACK delegate (fp32, or int8), CPU; an
  optional install (``pip install 'policyprune[executorch]'``), else ``unavailable_reason()``.

A backend runs in one precision; a name ``"backend:precision"`` (``"onnxruntime:int8-dynamic"``,
``"executorch:int8"``) picks another than its default (:data:`PRECISIONS`), and each such name
is its own column in ``analyze``'s tables. ONNX Runtime's quantised precisions export the fp32
graph and quantise it with :func:`policyprune.deploy.quantize.quantize_onnx` (``int8-static``
calibrated on the graph's random example inputs: enough for latency, not for accuracy).

Example:
    >>> import torch
    >>> from policyprune.deploy.wrap import TensorCall
    >>> g = TensorCall(torch.nn.Linear(8, 8), {"x": torch.zeros(1, 8)})
    >>> b = TorchBackend(threads=1)
    >>> stats = b.measure(b.prepare(g), g.example_inputs(1), warmup=1, repeats=3)
    >>> stats.repeats, stats.threads
    (3, 1)
"""

from __future__ import annotations

import contextlib
import copy
import os
import statistics
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from ..deploy.coreml import PRECISIONS as COREML_PRECISIONS
from ..deploy.executorch import PRECISIONS as EXECUTORCH_PRECISIONS
from ..deploy.quantize import PRECISIONS as ONNX_QUANTIZED
from ..deploy.tracing import traceable
from ..deploy.wrap import GraphModule


@dataclass(frozen=True)
class Runner:
    """One prepared graph: ``call(feeds)`` runs it; ``module`` (torch) is put in eval mode
    for the timed region and restored after.

    >>> Runner(lambda feeds: feeds["x"] * 2)({"x": 3})
    6
    """

    call: Callable[[Any], Any]
    module: torch.nn.Module | None = None

    def __call__(self, feeds: Any) -> Any:
        return self.call(feeds)


@dataclass(frozen=True)
class LatencyStats:
    """Timing of one graph on one backend, in milliseconds.

    >>> summarize([0.002, 0.004], warmup=1, threads=1).to_json()["median_ms"]
    3.0
    """

    median_ms: float
    p90_ms: float
    mean_ms: float
    min_ms: float
    repeats: int
    warmup: int
    threads: int | None

    def to_json(self) -> dict[str, Any]:
        """Plain-data form."""
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in vars(self).items()}


def summarize(times_s: list[float], warmup: int, threads: int | None) -> LatencyStats:
    """Median / p90 / mean / min (ms) of per-call times in seconds.

    >>> summarize([0.001, 0.002, 0.003], 0, 1).median_ms
    2.0
    """
    ms = sorted(t * 1e3 for t in times_s)
    return LatencyStats(
        median_ms=float(statistics.median(ms)),
        p90_ms=float(np.percentile(ms, 90)),
        mean_ms=float(statistics.fmean(ms)),
        min_ms=ms[0],
        repeats=len(ms),
        warmup=warmup,
        threads=threads,
    )


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """PyTorch uses ``threads`` intra-op threads inside the block (``None``: unchanged); the
    caller's setting is back afterwards, also after an error.

    >>> before = torch.get_num_threads()
    >>> with torch_threads(1):
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
    """
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def time_calls(
    call: Callable[[], Any],
    *,
    warmup: int = 2,
    repeats: int = 10,
    budget_s: float | None = None,
    min_repeats: int = 3,
    sync: Callable[[], None] | None = None,
) -> list[float]:
    """Seconds per call of ``call()`` after ``warmup`` untimed calls.

    Stops after ``repeats`` calls, or once ``budget_s`` seconds of timed calls are spent and
    at least ``min_repeats`` ran (slow graphs get fewer repeats, not a longer run).

    >>> len(time_calls(lambda: None, warmup=0, repeats=4))
    4
    """
    if repeats < 1 or warmup < 0:
        raise ValueError(f"repeats >= 1 and warmup >= 0 expected, got {repeats}, {warmup}")
    sync = sync or (lambda: None)
    for _ in range(warmup):
        call()
    sync()
    times: list[float] = []
    spent = 0.0
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        sync()
        times.append(time.perf_counter() - start)
        spent += times[-1]
        if budget_s is not None and spent >= budget_s and len(times) >= min_repeats:
            break
    return times


def time_interleaved(
    calls: Mapping[str, Callable[[], Any]],
    *,
    rounds: int = 10,
    per_round: int = 5,
    warmup: int = 2,
) -> dict[str, list[float]]:
    """Seconds per call of every ``calls[name]()``, timed in ``rounds`` round-robin rounds.

    Each round runs every call ``per_round`` times, starting at a rotating position. A slowdown
    of a shared machine then falls on every call alike, so ratios between them stay meaningful,
    which timing each call in one block does not give.

    >>> t = time_interleaved({"a": lambda: None, "b": lambda: None}, rounds=3, per_round=2)
    >>> {k: len(v) for k, v in t.items()}
    {'a': 6, 'b': 6}
    """
    if rounds < 1 or per_round < 1 or warmup < 0:
        raise ValueError(
            f"rounds >= 1, per_round >= 1 and warmup >= 0 expected, got {rounds}, {per_round}, "
            f"{warmup}"
        )
    names = list(calls)
    for name in names:
        for _ in range(warmup):
            calls[name]()
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        k = r % max(len(names), 1)
        for name in names[k:] + names[:k]:
            for _ in range(per_round):
                start = time.perf_counter()
                calls[name]()
                times[name].append(time.perf_counter() - start)
    return times


class Backend:
    """Base class: ``name``, ``unavailable_reason()``, ``prepare(graph)``, ``measure(runner)``.

    >>> sorted(BACKENDS)
    ['coreml', 'executorch', 'onnxruntime', 'torch']
    """

    name: ClassVar[str] = ""
    #: the precisions the backend can run in, its default first
    precisions: ClassVar[tuple[str, ...]] = ("fp32",)

    def __init__(
        self, threads: int | None = None, device: str | None = None, precision: str | None = None
    ) -> None:
        if threads is not None and threads < 1:
            raise ValueError(f"threads: expected an integer >= 1, got {threads}")
        precision = self.precisions[0] if precision is None else precision
        if precision not in self.precisions:
            raise ValueError(
                f"precision: expected one of {list(self.precisions)} for {self.name}, "
                f"got {precision!r}"
            )
        self.threads = threads
        self.device = device or self.default_device()
        self.precision = precision
        self.export_seconds: dict[str, float] = {}

    @property
    def key(self) -> str:
        """The column name: ``name``, or ``name:precision`` when not the default precision.

        >>> OnnxRuntimeBackend(precision="int8-dynamic").key, TorchBackend().key
        ('onnxruntime:int8-dynamic', 'torch')
        """
        return backend_key(self.name, self.precision)

    @staticmethod
    def default_device() -> str:
        """The device the backend runs on when none is named."""
        return "cpu"

    def unavailable_reason(self) -> str | None:
        """``None`` when the backend can run here, else why not (one line)."""
        return None

    def describe(self) -> dict[str, Any]:
        """Name, device, threads, precision and runtime version (the report's machine section)."""
        return {
            "name": self.key,
            "device": self.device,
            "threads": self.threads,
            "precision": self.precision,
        }

    def prepare(self, graph: GraphModule, workdir: str | os.PathLike | None = None) -> Runner:
        """A runner for ``graph``: ``runner(backend_inputs)`` runs one call."""
        raise NotImplementedError

    def convert_inputs(self, inputs: Mapping[str, Tensor]) -> Any:
        """Inputs in the runner's own form (done once, outside the timed region)."""
        return dict(inputs)

    def sync(self) -> None:
        """Wait for queued device work (CUDA) so timings include it."""

    def measure(
        self,
        runner: Runner,
        inputs: Mapping[str, Tensor],
        *,
        warmup: int = 2,
        repeats: int = 10,
        budget_s: float | None = None,
    ) -> LatencyStats:
        """Time ``runner`` on ``inputs`` (see :func:`time_calls`)."""
        feeds = self.convert_inputs(inputs)
        mode = traceable(runner.module) if runner.module is not None else contextlib.nullcontext()
        with self.threads_set(), mode:
            times = time_calls(
                lambda: runner(feeds),
                warmup=warmup,
                repeats=repeats,
                budget_s=budget_s,
                sync=self.sync,
            )
        return summarize(times, warmup, self.effective_threads())

    def threads_set(self) -> Any:
        """Context in which the runtime uses ``threads`` (a no-op by default)."""
        return contextlib.nullcontext()

    def effective_threads(self) -> int | None:
        """The thread count the timed calls ran with."""
        return self.threads


class TorchBackend(Backend):
    """Eager PyTorch in eval mode under ``inference_mode``; CPU, or CUDA when available.

    >>> TorchBackend(threads=1).unavailable_reason() is None
    True
    """

    name = "torch"

    @staticmethod
    def default_device() -> str:
        return "cuda" if torch.cuda.is_available() else "cpu"

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "version": torch.__version__}

    def prepare(self, graph: GraphModule, workdir: str | os.PathLike | None = None) -> Runner:
        module: GraphModule = graph
        if self.device != "cpu":
            module = copy.deepcopy(graph).to(self.device)  # leave the caller's model in place

        def run(feeds: dict[str, Tensor]) -> Any:
            with torch.inference_mode():
                return module(*feeds.values())

        return Runner(run, module)

    def convert_inputs(self, inputs: Mapping[str, Tensor]) -> Any:
        return {k: v.to(self.device) for k, v in inputs.items()}

    def sync(self) -> None:
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()

    def threads_set(self) -> Any:
        return torch_threads(self.threads)

    def effective_threads(self) -> int | None:
        return self.threads if self.threads is not None else torch.get_num_threads()


class OnnxRuntimeBackend(Backend):
    """ONNX Runtime on the exported graph: CPU EP, or CUDA EP when installed with a GPU.

    >>> OnnxRuntimeBackend(threads=1).device
    'cpu'
    """

    name = "onnxruntime"
    precisions = ("fp32", *ONNX_QUANTIZED)  # quantised copies of the fp32 export

    @staticmethod
    def default_device() -> str:
        try:
            import onnxruntime as ort
        except ImportError:
            return "cpu"
        has_ep = "CUDAExecutionProvider" in ort.get_available_providers()
        return "cuda" if has_ep and torch.cuda.is_available() else "cpu"

    def unavailable_reason(self) -> str | None:
        try:
            import onnx  # noqa: F401
            import onnxruntime  # noqa: F401
        except ImportError as err:
            return f"onnxruntime backend needs onnx and onnxruntime ({err})"
        return None

    def describe(self) -> dict[str, Any]:
        import onnxruntime as ort

        return {**super().describe(), "version": ort.__version__}

    def prepare(self, graph: GraphModule, workdir: str | os.PathLike | None = None) -> Runner:
        from ..deploy.onnx import export_onnx

        path = Path(workdir or ".") / f"{type(graph).__name__}_{id(graph):x}.onnx"
        start = time.perf_counter()
        export_onnx(graph, path)
        if self.precision != "fp32":
            path = self._quantized(graph, path)
        return self._session(path, start)

    def prepare_loop(self, graph: GraphModule, workdir: str | os.PathLike | None = None) -> Runner:
        """Like :meth:`prepare` for a :class:`~policyprune.deploy.wrap.SamplerGraph`, exported in
        loop form (:func:`policyprune.deploy.loop.export_loop_onnx`): one step graph inside an
        ONNX ``Loop``, same inputs. Raises ``NotImplementedError`` for a sampler without one."""
        from ..deploy.loop import export_loop_onnx

        path = Path(workdir or ".") / f"{type(graph).__name__}_{id(graph):x}.loop.onnx"
        start = time.perf_counter()
        # the step graph is quantised before it goes into the loop body (ORT's quantiser
        # would leave a Loop body in fp32)
        export_loop_onnx(graph.sampler, path, graph.condition(), precision=self.precision)
        return self._session(path, start)

    def _quantized(self, graph: GraphModule, path: Path) -> Path:
        """A ``self.precision`` copy of the fp32 graph at ``path`` (a sibling file)."""
        from ..deploy.quantize import quantize_onnx

        out = path.with_suffix(f".{self.precision}.onnx")
        calibration = None
        if self.precision == "int8-static":  # random example inputs: latency, not accuracy
            calibration = [
                self.convert_inputs(
                    graph.example_inputs(batch=1, generator=torch.Generator().manual_seed(i))
                )
                for i in range(4)
            ]
        quantize_onnx(path, out, self.precision, calibration=calibration, draws=2)
        return out

    def _session(self, path: Path, start: float) -> Runner:
        from ..deploy.onnx import ort_session

        self.export_seconds[str(path)] = time.perf_counter() - start
        session = ort_session(path, threads=self.threads, device=self.device)
        return Runner(lambda feeds: session.run(None, feeds))

    def convert_inputs(self, inputs: Mapping[str, Tensor]) -> Any:
        from ..deploy.onnx import to_numpy_feeds

        return to_numpy_feeds(inputs)


class CoreMLBackend(Backend):
    """Core ML (FP16 mlprogram by default) through coremltools; runs on macOS only.

    >>> import platform
    >>> (CoreMLBackend().unavailable_reason() is None) == (platform.system() == "Darwin")
    True
    """

    name = "coreml"
    precisions = COREML_PRECISIONS

    def __init__(
        self,
        threads: int | None = None,
        device: str | None = None,
        precision: str | None = None,
        compute_units: str = "ALL",
    ) -> None:
        super().__init__(threads, device or "ane/gpu/cpu (compute_units=ALL)", precision)
        self.compute_units = compute_units

    def unavailable_reason(self) -> str | None:
        from ..deploy.coreml import coreml_unavailable_reason, import_coremltools

        reason = coreml_unavailable_reason()  # checks the OS first: no import off macOS
        if reason is not None:
            return reason
        try:
            import_coremltools()
        except ImportError as err:
            return f"coreml backend needs coremltools ({err})"
        return None

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "threads": None}

    def prepare(self, graph: GraphModule, workdir: str | os.PathLike | None = None) -> Runner:
        from ..deploy.coreml import export_coreml, load_coreml

        reason = self.unavailable_reason()
        if reason is not None:
            raise RuntimeError(reason)
        path = Path(workdir or ".") / f"{type(graph).__name__}_{id(graph):x}.mlpackage"
        start = time.perf_counter()
        export_coreml(graph, path, precision=self.precision)
        self.export_seconds[str(path)] = time.perf_counter() - start
        model = load_coreml(path, self.compute_units)
        return Runner(lambda feeds: model.predict(feeds))

    def convert_inputs(self, inputs: Mapping[str, Tensor]) -> Any:
        return {
            k: v.numpy().astype(np.float32 if v.is_floating_point() else np.int32)
            for k, v in inputs.items()
        }

    def effective_threads(self) -> int | None:
        return None  # Core ML schedules its own compute units


class _ExecuTorchCall:
    """The runner's call: the program exported at the feeds' batch (static shapes), built by
    ``ensure`` outside the timed region."""

    def __init__(self, backend: ExecuTorchBackend, graph: GraphModule, workdir: Path) -> None:
        self.backend, self.graph, self.workdir = backend, graph, workdir
        self.programs: dict[int, Any] = {}

    def ensure(self, batch: int) -> Any:
        if batch not in self.programs:
            from ..deploy.executorch import export_executorch, load_executorch

            name = f"{type(self.graph).__name__}_{id(self.graph):x}_b{batch}"
            path = self.workdir / f"{name}.{self.backend.precision}.pte"
            start = time.perf_counter()
            export_executorch(self.graph, path, self.backend.precision, batch=batch)
            self.backend.export_seconds[str(path)] = time.perf_counter() - start
            self.programs[batch] = load_executorch(path, threads=self.backend.threads)
        return self.programs[batch]

    def __call__(self, feeds: list[Tensor]) -> Any:
        batch = int(feeds[0].shape[self.graph.batch_axes[self.graph.input_names[0]]])
        return self.ensure(batch)(feeds)


class ExecuTorchBackend(Backend):
    """ExecuTorch, XNNPACK delegate, CPU: fp32 (what ``analyze`` runs) or ``precision="int8"``
    (PT2E, calibrated on random example inputs).

    Programs have static shapes: ``prepare`` exports at batch 1 and ``measure`` exports again
    (outside timing) when the inputs have another batch. ``threads`` sizes ExecuTorch's
    process-wide threadpool before a program is loaded (XNNPACK keeps the pool it was loaded
    with; ``None`` leaves the default, one thread per core); ops XNNPACK does not take run on
    the single-threaded portable kernels.

    >>> b = ExecuTorchBackend(threads=1)
    >>> r = b.unavailable_reason()
    >>> r is None or "pip install 'policyprune[executorch]'" in r
    True
    """

    name = "executorch"
    precisions = EXECUTORCH_PRECISIONS

    def __init__(
        self, threads: int | None = None, device: str | None = None, precision: str | None = None
    ) -> None:
        super().__init__(threads, device or "cpu (xnnpack)", precision)

    def unavailable_reason(self) -> str | None:
        from ..deploy.executorch import executorch_unavailable_reason

        return executorch_unavailable_reason()

    def describe(self) -> dict[str, Any]:
        from ..deploy.executorch import executorch_version

        return {**super().describe(), "version": executorch_version()}

    def prepare(self, graph: GraphModule, workdir: str | os.PathLike | None = None) -> Runner:
        reason = self.unavailable_reason()
        if reason is not None:
            raise RuntimeError(reason)
        call = _ExecuTorchCall(self, graph, Path(workdir or "."))
        call.ensure(1)  # export errors surface here, and the export is timed as preparation
        return Runner(call)

    def convert_inputs(self, inputs: Mapping[str, Tensor]) -> Any:
        return [v.detach().cpu().contiguous() for v in inputs.values()]

    def measure(
        self,
        runner: Runner,
        inputs: Mapping[str, Tensor],
        *,
        warmup: int = 2,
        repeats: int = 10,
        budget_s: float | None = None,
    ) -> LatencyStats:
        call = runner.call
        if isinstance(call, _ExecuTorchCall) and inputs:
            first = call.graph.input_names[0]
            call.ensure(int(inputs[first].shape[call.graph.batch_axes[first]]))
        return super().measure(runner, inputs, warmup=warmup, repeats=repeats, budget_s=budget_s)

    def effective_threads(self) -> int | None:
        if self.threads is not None:
            return self.threads
        from ..deploy.executorch import executorch_threads

        return executorch_threads()


BACKENDS: dict[str, type[Backend]] = {
    b.name: b for b in (TorchBackend, OnnxRuntimeBackend, CoreMLBackend, ExecuTorchBackend)
}


def backend_key(name: str, precision: str) -> str:
    """``name`` for the backend's default precision, else ``name:precision``.

    >>> backend_key("onnxruntime", "fp32"), backend_key("executorch", "int8")
    ('onnxruntime', 'executorch:int8')
    """
    return name if precision == BACKENDS[name].precisions[0] else f"{name}:{precision}"


def split_key(key: str) -> tuple[str, str]:
    """``(backend name, precision)`` of a column name from :func:`parse_backends`.

    >>> split_key("onnxruntime:int8-static"), split_key("coreml")
    (('onnxruntime', 'int8-static'), ('coreml', 'fp16'))
    """
    name, _, precision = key.partition(":")
    return name, precision or BACKENDS[name].precisions[0]


def parse_backends(spec: str | list[str]) -> list[str]:
    """``"torch,onnxruntime:int8-dynamic"`` -> column names, each a backend of
    :data:`BACKENDS` (aliases: ort) with an optional ``:precision`` of its ``precisions``
    (the default precision is dropped from the name).

    >>> parse_backends("torch, ort, ort:fp32, ORT:int8-dynamic")
    ['torch', 'onnxruntime', 'onnxruntime:int8-dynamic']
    >>> parse_backends("torch:int8")
    Traceback (most recent call last):
    ...
    ValueError: backend: precision 'int8' of 'torch:int8': expected one of ['fp32'] for torch
    """
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    aliases = {"ort": "onnxruntime", "onnx": "onnxruntime", "pytorch": "torch"}
    names = []
    for item in (s.strip().lower() for s in items):
        if not item:
            continue
        base, _, precision = item.partition(":")
        names.append((aliases.get(base.strip(), base.strip()), precision.strip(), item))
    unknown = [n for n, _, _ in names if n not in BACKENDS]
    if unknown or not names:
        raise ValueError(
            f"backend: expected a comma-separated list of {sorted(BACKENDS)} (each optionally "
            f"':precision'), got {spec!r}"
            + (f" (unknown: {', '.join(unknown)})" if unknown else "")
        )
    keys = []
    for name, precision, item in names:
        allowed = BACKENDS[name].precisions
        if precision and precision not in allowed:
            raise ValueError(
                f"backend: precision {precision!r} of {item!r}: expected one of {list(allowed)} "
                f"for {name}"
            )
        keys.append(backend_key(name, precision or allowed[0]))
    return list(dict.fromkeys(keys))


def get_backend(name: str, threads: int | None = None) -> Backend:
    """A backend instance by column name (``"onnxruntime:int8-dynamic"``: that precision).

    >>> b = get_backend("ort:fp16", threads=1)
    >>> b.name, b.precision, b.key
    ('onnxruntime', 'fp16', 'onnxruntime:fp16')
    """
    base, precision = split_key(parse_backends(name)[0])
    return BACKENDS[base](threads=threads, precision=precision)


__all__ = [
    "BACKENDS",
    "Backend",
    "CoreMLBackend",
    "ExecuTorchBackend",
    "LatencyStats",
    "OnnxRuntimeBackend",
    "Runner",
    "TorchBackend",
    "backend_key",
    "get_backend",
    "parse_backends",
    "split_key",
    "summarize",
    "time_calls",
    "time_interleaved",
    "torch_threads",
]
