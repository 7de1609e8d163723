"""ExecuTorch export (XNNPACK delegate, fp32 or int8) of a graph module, and its runtime.

``export_executorch(graph, path, precision)`` traces a :mod:`policyprune.deploy.wrap` graph
with ``torch.export`` (under :func:`~policyprune.deploy.tracing.traceable`, as the ONNX path
does), lowers it with ``to_edge_transform_and_lower(..., partitioner=[XnnpackPartitioner()])``
and writes the ``.pte`` program atomically, after checking it against torch on the temp file:
a program that fails to load, gives non-finite outputs or (fp32) misses the tolerance never
appears at ``path``.

* ``"fp32"``: parity asserted (``tol``, default 1e-4 max abs error, as for ONNX).
* ``"int8"``: PT2E static quantisation with XNNPACK's quantizer (symmetric int8 weights, per
  channel by default, int8 activations), calibrated on ``graph.example_inputs`` draws or on
  feeds you pass. Its error is *reported* (``spec.parity``), not asserted: it depends on the
  model and compounds over a sampler's steps, so judge it with a rollout.

Shapes are static: the program is traced at a fixed ``batch`` (default 1) and runs only that
batch; :func:`load_executorch` checks the inputs' shapes and says so.

ExecuTorch is an optional dependency (``pip install 'policyprune[executorch]'``);
:func:`executorch_unavailable_reason` says why it cannot be used here (``None`` when it can).
It was checked with executorch 1.5.1 (pulling torchao 0.18.0) on torch 2.13.0.

Example (the argument checks and the availability answer run without ExecuTorch):
    >>> reason = executorch_unavailable_reason()
    >>> reason is None or "pip install 'policyprune[executorch]'" in reason
    True
    >>> from policyprune.deploy.wrap import TensorCall
    >>> g = TensorCall(torch.nn.Linear(4, 2), {"x": torch.zeros(1, 4)})
    >>> export_executorch(g, "lin.pte", precision="int4")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: precision: expected one of ['fp32', 'int8'], got 'int4'

    Sketch, not run as a doctest (it needs executorch; a sampler exports in seconds)::

        spec = export_executorch(SamplerGraph(sampler), "dp.pte", precision="int8")
        run = load_executorch("dp.pte", threads=1); action = run(graph.example_inputs(1))[0]
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..atomic import atomic_path, check_output_path
from ..errors import InvalidType, InvalidValue, check_choice, check_int
from .onnx import ExportError, TensorInfo, root_cause
from .parity import TOLERANCE, Parity, check_parity
from .tracing import quiet, traceable
from .wrap import GraphModule

PRECISIONS = ("fp32", "int8")
EXTRA = "pip install 'policyprune[executorch]'"
#: the method every program written here holds
METHOD = "forward"
# Loggers that print at import / lowering time (torchao warns about its CUDA-only libraries).
_NOISY = ("torchao", "executorch")
# Process-wide ExecuTorch threadpool: every reset here bumps the generation, and a loaded
# program reloads its method when the generation changed (see ``set_executorch_threads``).
_POOL: dict[str, int] = {"generation": 0}


# ---- availability -------------------------------------------------------------------------
@contextlib.contextmanager
def _silenced() -> Iterator[None]:
    # quiet() covers stdout/stderr and the exporters' loggers; torchao/executorch log on
    # their own loggers at import (e.g. "Failed to load .../_C_mxfp8...so" on CPU builds).
    levels = {n: logging.getLogger(n).level for n in _NOISY}
    try:
        for n in _NOISY:
            logging.getLogger(n).setLevel(logging.ERROR)
        with quiet():
            yield
    finally:
        for n, level in levels.items():
            logging.getLogger(n).setLevel(level)


@contextlib.contextmanager
def _native_quiet() -> Iterator[None]:
    # The runtime's first threadpool use prints cpuinfo probing lines from C++ straight to
    # file descriptor 2 (not sys.stderr); hold them back, and show them if the call fails.
    try:
        fd = os.dup(2)
    except OSError:  # no usable stderr: nothing to silence
        yield
        return
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        except BaseException:
            os.dup2(fd, 2)
            sink.seek(0)
            os.write(2, sink.read())
            raise
        finally:
            os.dup2(fd, 2)
            os.close(fd)


def _modules() -> dict[str, Any]:
    # Every ExecuTorch import in one place: the availability check and the users see the same
    # failure. Imported lazily: executorch (and torchao) take seconds to import.
    with _silenced():
        from executorch.backends.xnnpack.partition.xnnpack_partitioner import (
            XnnpackPartitioner,
        )
        from executorch.exir import to_edge_transform_and_lower
        from executorch.exir.passes.constant_prop_pass import constant_prop_pass
        from executorch.extension.pybindings import portable_lib
        from executorch.runtime import Runtime
    return {
        "XnnpackPartitioner": XnnpackPartitioner,
        "to_edge_transform_and_lower": to_edge_transform_and_lower,
        "constant_prop_pass": constant_prop_pass,
        "portable_lib": portable_lib,
        "Runtime": Runtime,
    }


def _quantization() -> dict[str, Any]:
    # The PT2E flow moved out of torch: torch 2.13 has no torch.ao.quantization.quantize_pt2e,
    # and XNNPACK's quantizer (in executorch) builds on torchao's PT2E Quantizer base, so
    # prepare/convert come from torchao.quantization.pt2e.
    with _silenced():
        from executorch.backends.xnnpack.quantizer.xnnpack_quantizer import (
            XNNPACKQuantizer,
            get_symmetric_quantization_config,
        )
        from torchao.quantization.pt2e.quantize_pt2e import convert_pt2e, prepare_pt2e
    return {
        "XNNPACKQuantizer": XNNPACKQuantizer,
        "get_symmetric_quantization_config": get_symmetric_quantization_config,
        "prepare_pt2e": prepare_pt2e,
        "convert_pt2e": convert_pt2e,
    }


def executorch_unavailable_reason() -> str | None:
    """``None`` when ExecuTorch can export and run XNNPACK programs here, else why not (one
    line naming the extra to install).

    >>> r = executorch_unavailable_reason()
    >>> r is None or r.endswith("pip install 'policyprune[executorch]'")
    True
    """
    try:
        mods = _modules()
    except ImportError as err:
        return f"ExecuTorch is not installed or does not import ({root_cause(err)}): {EXTRA}"
    except Exception as err:  # noqa: BLE001 - a broken install fails with anything at import
        return f"ExecuTorch does not import ({root_cause(err)}): {EXTRA}"
    try:
        with _native_quiet():
            registry = mods["Runtime"].get().backend_registry
            has_xnnpack = registry.is_available("XnnpackBackend")
    except Exception as err:  # noqa: BLE001 - the native runtime failing to start
        return f"ExecuTorch's runtime does not start ({root_cause(err)}): {EXTRA}"
    if not has_xnnpack:
        return (
            "ExecuTorch is installed without the XNNPACK backend (registered: "
            f"{registry.registered_backend_names}): {EXTRA}"
        )
    return None


def require_executorch() -> dict[str, Any]:
    """The ExecuTorch entry points, or :class:`ImportError` with the reason and the extra.

    >>> try:
    ...     _ = require_executorch()
    ... except ImportError as err:
    ...     assert "policyprune[executorch]" in str(err)
    """
    reason = executorch_unavailable_reason()
    if reason is not None:
        raise ImportError(reason)
    return _modules()


def executorch_version() -> str | None:
    """The installed executorch version (``None`` when it is not installed).

    >>> v = executorch_version()
    >>> v is None or v[0].isdigit()
    True
    """
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("executorch")
    except PackageNotFoundError:
        return None


# ---- threads -------------------------------------------------------------------------------
def executorch_threads() -> int:
    """The size of ExecuTorch's process-wide threadpool (what XNNPACK runs on).

    Sketch, not run as a doctest (it needs executorch)::

        executorch_threads()  # the core count until set_executorch_threads is called
    """
    pl = require_executorch()["portable_lib"]
    with _native_quiet():
        return int(pl._threadpool_get_thread_count())


def set_executorch_threads(threads: int) -> int:
    """Resize ExecuTorch's process-wide threadpool to ``threads``; returns the new size.

    The pool is global to the process, and an XNNPACK method keeps a pointer to the pool it
    was loaded with, so a resize (``_unsafe_reset_threadpool``: the only knob the pybindings
    expose, marked experimental) invalidates methods loaded before it. Programs from
    :func:`load_executorch` notice (a generation counter) and reload their method before
    their next call; methods loaded by other code do not.

    >>> set_executorch_threads(0)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: threads: expected an int >= 1, got 0
    """
    check_int("threads", threads, low=1)
    pl = require_executorch()["portable_lib"]
    with _native_quiet():
        if int(pl._threadpool_get_thread_count()) != threads:
            pl._unsafe_reset_threadpool(int(threads))
            _POOL["generation"] += 1
        return int(pl._threadpool_get_thread_count())


# ---- the loaded program --------------------------------------------------------------------
class ExecuTorchProgram:
    """A loaded ``.pte`` program: ``program(feeds)`` runs its ``forward`` on CPU tensors.

    ``feeds`` is a dict of tensors in the graph's input order (``graph.example_inputs(b)``)
    or a sequence of tensors; the result is the list of output tensors (the runtime copies
    them out, so they outlive the next call). Shapes are checked against the program's static
    input shapes first.

    Sketch, not run as a doctest (it needs executorch and a ``.pte``)::

        run = ExecuTorchProgram("dp.pte", threads=1); run.input_shapes; run(feeds)[0]
    """

    def __init__(self, path: str | os.PathLike, threads: int | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise InvalidValue("ExecuTorch path", "an existing .pte file", str(self.path))
        if threads is not None:
            check_int("threads", threads, low=1)
        self.threads = threads
        self._mods = require_executorch()
        self._load()

    def _load(self) -> None:
        if self.threads is not None:
            set_executorch_threads(self.threads)
        with _native_quiet():
            program = self._mods["Runtime"].get().load_program(self.path)
            if METHOD not in program.method_names:
                raise InvalidValue(
                    "ExecuTorch program",
                    f"a program with a {METHOD!r} method",
                    f"{self.path} (methods {sorted(program.method_names)})",
                )
            method = program.load_method(METHOD)
            self.pool_threads = int(self._mods["portable_lib"]._threadpool_get_thread_count())
        meta = method.metadata
        self.input_shapes = tuple(
            tuple(int(s) for s in meta.input_tensor_meta(i).sizes())
            for i in range(meta.num_inputs())
        )
        self.output_shapes = tuple(
            tuple(int(s) for s in meta.output_tensor_meta(i).sizes())
            for i in range(meta.num_outputs())
        )
        self._program, self._method = program, method  # the method needs its program alive
        self._generation = _POOL["generation"]

    def __call__(self, feeds: Mapping[str, Tensor] | Sequence[Tensor]) -> list[Tensor]:
        tensors = list(feeds.values()) if isinstance(feeds, Mapping) else list(feeds)
        shapes = tuple(tuple(t.shape) for t in tensors)
        if shapes != self.input_shapes:
            raise InvalidValue(
                "inputs",
                f"{len(self.input_shapes)} tensors of the program's static shapes "
                f"{list(self.input_shapes)} (ExecuTorch programs here have a fixed batch: "
                "export again with batch=...)",
                f"shapes {list(shapes)}",
            )
        if self._generation != _POOL["generation"]:
            self._load()  # the threadpool was resized: the old method's pool is gone
        return list(self._method.execute([t.detach().cpu().contiguous() for t in tensors]))


def load_executorch(path: str | os.PathLike, threads: int | None = None) -> ExecuTorchProgram:
    """Load a ``.pte`` written by :func:`export_executorch` as a callable.

    Args:
        path: the program file.
        threads: resize ExecuTorch's (process-wide) threadpool to this many threads before
            loading (``None``: leave it; its default is the number of cores).

    >>> load_executorch("/no/such/file.pte")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: ExecuTorch path: expected an existing .pte file, got ...
    """
    return ExecuTorchProgram(path, threads=threads)


# ---- export --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ExecuTorchSpec:
    """What a ``.pte`` holds: precision, fixed batch, I/O, top-level ops and parity.

    ``ops`` counts the lowered graph's top-level calls: ``executorch_call_delegate`` is one
    XNNPACK subgraph; anything else runs on ExecuTorch's portable kernels (slower).

    >>> s = ExecuTorchSpec("m.pte", 10, "fp32", 1, {"executorch_call_delegate": 2}, (), ())
    >>> s.n_delegates, s.to_json()["format"]
    (2, 'executorch')
    """

    path: str
    size_bytes: int
    precision: str
    batch: int
    ops: dict[str, int]
    inputs: tuple[TensorInfo, ...]
    outputs: tuple[TensorInfo, ...]
    parity: Parity | None = None
    seconds: float = 0.0
    version: str | None = None
    format: str = field(default="executorch")

    @property
    def n_delegates(self) -> int:
        """XNNPACK-delegated subgraphs."""
        return int(self.ops.get("executorch_call_delegate", 0))

    def to_json(self) -> dict[str, Any]:
        """Plain-data form (for reports)."""
        return {
            "format": self.format,
            "path": self.path,
            "size_bytes": self.size_bytes,
            "precision": self.precision,
            "batch": self.batch,
            "backend": "XnnpackBackend",
            "n_delegates": self.n_delegates,
            "ops": dict(sorted(self.ops.items(), key=lambda kv: -kv[1])),
            "inputs": [t.to_json() for t in self.inputs],
            "outputs": [t.to_json() for t in self.outputs],
            "parity": None if self.parity is None else self.parity.to_json(),
            "seconds": round(self.seconds, 2),
            "version": self.version,
        }


def _op_name(target: Any) -> str:
    name = getattr(target, "__name__", None) or str(target)
    return name.removeprefix("aten::").replace("::", ".")


def _lowered_ops(edge: Any) -> dict[str, int]:
    ops: dict[str, int] = {}
    for node in edge.exported_program().graph_module.graph.nodes:
        if node.op == "call_function":
            key = _op_name(node.target)
            ops[key] = ops.get(key, 0) + 1
    return ops


def _tensor_info(name: str, shape: Sequence[int], dtype: torch.dtype) -> TensorInfo:
    return TensorInfo(name, str(dtype).removeprefix("torch."), tuple(int(s) for s in shape))


def _calibration(
    graph: GraphModule,
    calibration: Iterable[Mapping[str, Tensor]] | None,
    draws: int,
    batch: int,
    seed: int,
) -> list[list[Tensor]]:
    template = graph.example_inputs(batch=batch)
    if calibration is None:
        gen = torch.Generator().manual_seed(seed + 1)  # not the parity draws
        return [list(graph.example_inputs(batch, gen).values()) for _ in range(draws)]
    if isinstance(calibration, Mapping):
        calibration = [calibration]
    feeds = []
    for i, feed in enumerate(calibration):
        if not isinstance(feed, Mapping):
            raise InvalidType(
                f"calibration[{i}]", "a dict {input name: tensor}", type(feed).__name__
            )
        if sorted(feed) != sorted(graph.input_names):
            raise InvalidValue(
                f"calibration[{i}]", f"the graph's inputs {list(graph.input_names)}", sorted(feed)
            )
        row = []
        for name in graph.input_names:
            value = torch.as_tensor(feed[name])
            if tuple(value.shape) != tuple(template[name].shape):
                raise InvalidValue(
                    f"calibration[{i}][{name!r}]",
                    f"shape {tuple(template[name].shape)} (the export's fixed batch {batch})",
                    tuple(value.shape),
                )
            row.append(value.to(template[name].dtype))
        feeds.append(row)
    if not feeds:
        raise InvalidValue("calibration", "at least one feed", "an empty list")
    return feeds


def _capture(graph: GraphModule, args: tuple[Tensor, ...], fold: Any) -> Any:
    # nn.MultiheadAttention slices its packed in_proj weight at run time (cross-attention's
    # separate q / kv projections); XNNPACK takes a linear only when its weight is a static
    # parameter, and without folding those slices each one is left on the portable kernels
    # (and, for int8, leaves a dequantize_per_channel the runtime has no kernel for).
    return _own_storage(fold(torch.export.export(graph, args)))


def _own_storage(program: Any) -> Any:
    # The folded slices are views into the packed weight (storage offset > 0); executorch
    # 1.5.1's XNNPACK serializer writes such a constant from the start of its storage, so the
    # kv projection silently got the q weights (max abs error 0.7 on one cross-attention).
    # A copy that owns its storage is written correctly.
    for table in (program.constants, program.state_dict):
        for name, value in list(table.items()):
            if isinstance(value, Tensor) and (
                value.storage_offset() != 0
                or not value.is_contiguous()
                or value.untyped_storage().nbytes() != value.numel() * value.element_size()
            ):
                copy = value.detach().clone(memory_format=torch.contiguous_format)
                if isinstance(value, torch.nn.Parameter):
                    copy = torch.nn.Parameter(copy, requires_grad=value.requires_grad)
                table[name] = copy
    return program


def _quantize(
    program: Any,
    args: tuple[Tensor, ...],
    feeds: list[list[Tensor]],
    per_channel: bool,
) -> Any:
    q = _quantization()
    quantizer = q["XNNPACKQuantizer"]().set_global(
        q["get_symmetric_quantization_config"](is_per_channel=per_channel)
    )
    captured = program.module()
    prepared = q["prepare_pt2e"](captured, quantizer)
    for row in feeds:  # observers record activation ranges
        prepared(*row)
    converted = q["convert_pt2e"](prepared)
    # Re-export the quantised module: to_edge wants an ExportedProgram, and the QDQ pairs
    # it holds are what XNNPACK's partitioner fuses into int8 kernels.
    return torch.export.export(converted, args)


def export_executorch(
    graph: GraphModule,
    path: str | os.PathLike,
    precision: str = "fp32",
    *,
    batch: int = 1,
    calibration: Iterable[Mapping[str, Tensor]] | Mapping[str, Tensor] | None = None,
    calibration_draws: int = 8,
    per_channel: bool = True,
    parity_draws: int = 2,
    tol: float | None = None,
    strict: bool = True,
    seed: int = 0,
) -> ExecuTorchSpec:
    """Export ``graph`` to an ExecuTorch ``.pte`` at ``path`` (XNNPACK), atomically.

    Args:
        graph: a :mod:`policyprune.deploy.wrap` module (positional tensor inputs, names).
        path: the ``.pte`` file; missing parent directories are created.
        precision: ``"fp32"`` or ``"int8"`` (PT2E static quantisation, XNNPACK quantizer).
        batch: the program's fixed batch size (shapes are static).
        calibration: int8 only: feeds ``{input name: tensor}`` at ``batch`` (e.g. your
            observation windows with seeded noise); default ``calibration_draws`` random
            ``graph.example_inputs`` draws -- random conditioning, so ranges may not match
            real observations.
        per_channel: int8 only: one weight scale per output channel.
        parity_draws: seeded random draws compared with torch on the written program.
        tol: max abs error allowed; default 1e-4 for fp32 and none (reported only) for int8.
        strict: raise :class:`~policyprune.deploy.parity.ParityError` when ``tol`` is missed
            (nothing is written then).
        seed: seed of the parity draws (calibration draws use ``seed + 1``).

    Returns:
        An :class:`ExecuTorchSpec` with ``parity`` measured on the file that was written.

    Raises :class:`ImportError` naming the extra when ExecuTorch is missing, and
    :class:`~policyprune.deploy.onnx.ExportError` when tracing, quantising, lowering or
    loading fails or an output is not finite; ``path`` is left as it was in every case.

    >>> export_executorch(torch.nn.Linear(2, 2), "m.pte")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidType: graph: expected a policyprune.deploy.wrap graph module ...
    """
    check_choice("precision", precision, PRECISIONS)
    if not isinstance(graph, GraphModule):
        raise InvalidType(
            "graph",
            "a policyprune.deploy.wrap graph module (SamplerGraph, DenoiserGraph, TensorCall)",
            type(graph).__name__,
        )
    check_int("batch", batch, low=1)
    check_int("calibration_draws", calibration_draws, low=1)
    check_int("parity_draws", parity_draws, low=1)
    check_int("seed", seed, low=0)
    if calibration is not None and precision != "int8":
        raise InvalidValue("calibration", f"None for precision {precision!r} (int8 only)", "feeds")
    out = check_output_path(path, "ExecuTorch path")
    mods = require_executorch()
    tol = (TOLERANCE["fp32"] if precision == "fp32" else None) if tol is None else float(tol)
    what = (
        f"ExecuTorch {precision} export of {type(graph).__name__}({', '.join(graph.input_names)})"
    )
    start = time.perf_counter()
    examples = graph.example_inputs(batch=batch)
    args = tuple(examples.values())
    feeds = _calibration(graph, calibration, calibration_draws, batch, seed)
    with atomic_path(out, "ExecuTorch path") as tmp:
        try:
            with traceable(graph), _silenced():
                program = _capture(graph, args, mods["constant_prop_pass"])
                if precision == "int8":
                    # no folding after this: it would fold the weights' dequantize back to fp32
                    program = _quantize(program, args, feeds, per_channel)
                edge = mods["to_edge_transform_and_lower"](
                    program, partitioner=[mods["XnnpackPartitioner"]()]
                )
                ops = _lowered_ops(edge)
                tmp.write_bytes(edge.to_executorch().buffer)
        except Exception as err:
            raise ExportError(f"{what} failed: {root_cause(err)}") from err
        try:
            run = ExecuTorchProgram(tmp)
        except Exception as err:
            raise ExportError(
                f"{what}: the written program does not load in the ExecuTorch runtime "
                f"({root_cause(err)}); nothing was written"
            ) from err
        parity = check_parity(graph, run, draws=parity_draws, batches=(batch,), tol=tol, seed=seed)
        if not np.isfinite(parity.max_abs_err):
            raise ExportError(f"{what}: non-finite outputs against torch; nothing was written")
        if strict:
            parity.check(f"{what} to {out}")
        outputs = [_tensor_info(n, t.shape, t.dtype) for n, t in zip(graph.output_names, run(args))]
        size = tmp.stat().st_size
    return ExecuTorchSpec(
        path=str(out),
        size_bytes=size,
        precision=precision,
        batch=batch,
        ops=ops,
        inputs=tuple(_tensor_info(n, v.shape, v.dtype) for n, v in examples.items()),
        outputs=tuple(outputs),
        parity=parity,
        seconds=time.perf_counter() - start,
        version=executorch_version(),
    )


__all__ = [
    "EXTRA",
    "PRECISIONS",
    "ExecuTorchProgram",
    "ExecuTorchSpec",
    "executorch_threads",
    "executorch_unavailable_reason",
    "executorch_version",
    "export_executorch",
    "load_executorch",
    "require_executorch",
    "set_executorch_threads",
]
