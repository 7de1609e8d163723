"""ONNX export of a graph module (``torch.onnx.export(..., dynamo=True)``) and ONNX Runtime.

One self-contained file (weights inside, so < 2 GB), a batch axis that is really dynamic (the
trace uses batch 2, so it is not specialised to 1), ``onnx.checker`` run on the result, and the
file written atomically.

Example:
    >>> import tempfile, torch
    >>> from policyprune.deploy.wrap import TensorCall
    >>> g = TensorCall(torch.nn.Linear(4, 2), {"x": torch.zeros(1, 4)}, output_names=("y",))
    >>> spec = export_onnx(g, tempfile.mkdtemp() + "/lin.onnx")
    >>> spec.inputs[0].shape, spec.outputs[0].name
    (('batch', 4), 'y')
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..atomic import atomic_path
from .tracing import quiet, traceable
from .wrap import GraphModule

MAX_PROTO_BYTES = 2**31  # protobuf's limit on one serialized ONNX file
TRACE_BATCH = 2  # batch 1 would let torch.export specialise the batch axis to a constant


class ExportError(RuntimeError):
    """An exporter failed; the message names the graph and the exporter's own error.

    >>> raise ExportError("ONNX export of SamplerGraph(cond, noise) failed: ...")
    Traceback (most recent call last):
    ...
    policyprune.deploy.onnx.ExportError: ONNX export of SamplerGraph(cond, noise) failed: ...
    """


@dataclass(frozen=True)
class TensorInfo:
    """A graph input or output: name, element type and shape (``"batch"`` for dynamic axes).

    >>> TensorInfo("noise", "float32", ("batch", 10, 2)).to_json()["shape"]
    ['batch', 10, 2]
    """

    name: str
    dtype: str
    shape: tuple[int | str, ...]

    def to_json(self) -> dict[str, Any]:
        """Plain-data form."""
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


@dataclass(frozen=True)
class OnnxSpec:
    """What an ONNX file holds: I/O, ops by type, size and precision.

    >>> OnnxSpec("m.onnx", 10, 18, {"MatMul": 2}, (), ()).n_nodes
    2
    """

    path: str
    size_bytes: int
    opset: int
    ops: dict[str, int]
    inputs: tuple[TensorInfo, ...]
    outputs: tuple[TensorInfo, ...]
    precision: str = "fp32"
    format: str = field(default="onnx")

    @property
    def n_nodes(self) -> int:
        """Total number of nodes."""
        return sum(self.ops.values())

    def to_json(self) -> dict[str, Any]:
        """Plain-data form (for reports)."""
        return {
            "format": self.format,
            "path": self.path,
            "size_bytes": self.size_bytes,
            "opset": self.opset,
            "precision": self.precision,
            "n_nodes": self.n_nodes,
            "ops": dict(sorted(self.ops.items(), key=lambda kv: -kv[1])),
            "inputs": [t.to_json() for t in self.inputs],
            "outputs": [t.to_json() for t in self.outputs],
        }


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def root_cause(err: BaseException) -> str:
    """``"Type: first line"`` of the innermost cause (the exporters wrap the real error in
    several layers of advice).

    >>> try:
    ...     try:
    ...         raise KeyError("inner")
    ...     except KeyError as e:
    ...         raise RuntimeError("outer") from e
    ... except RuntimeError as e:
    ...     root_cause(e)
    "KeyError: 'inner'"
    """
    while err.__cause__ is not None:
        err = err.__cause__
    lines = [ln.strip() for ln in _ANSI.sub("", str(err)).splitlines() if ln.strip()]
    return f"{type(err).__name__}: {lines[0][:300] if lines else ''}"


def _dynamic_shapes(graph: GraphModule, batch: Any) -> tuple[tuple[dict[int, Any], ...]]:
    # The wrappers take ``*inputs``: torch.export wants one spec per positional tensor,
    # nested under the single varargs parameter.
    # (an input whose batch axis is None, e.g. a loop step's constants row, stays static)
    axes = [graph.batch_axes[n] for n in graph.input_names]
    return (tuple({} if a is None else {a: batch} for a in axes),)


def export_onnx(
    graph: GraphModule,
    path: str | os.PathLike,
    *,
    dynamic_batch: bool = True,
    optimize: bool = True,
    opset: int | None = None,
    check: bool = True,
    strip_metadata: bool = True,
) -> OnnxSpec:
    """Export ``graph`` to one ONNX file at ``path`` (atomically) and return its spec.

    Args:
        graph: a :mod:`policyprune.deploy.wrap` module (tensor inputs, names, batch axes).
        path: the ``.onnx`` file; its directory must exist.
        dynamic_batch: mark every input's batch axis dynamic (else batch 1 is baked in).
        optimize: run the exporter's graph optimizer (constant folding; ~30% faster in ORT).
        opset: ONNX opset (the exporter's default when None).
        check: run ``onnx.checker`` on the result.
        strip_metadata: drop the exporter's per-node debug metadata (stack traces, FX node
            names): about 70 % of the file of a small unrolled sampler, unused at run time.

    Sketch, not run as a doctest (it exports a sampler graph, seconds)::

        spec = export_onnx(SamplerGraph(sampler), "sampler.onnx"); spec.ops["MatMul"]
    """
    import onnx

    batch = TRACE_BATCH if dynamic_batch else 1
    args = tuple(graph.example_inputs(batch=batch).values())
    dims = None
    if dynamic_batch:
        dims = _dynamic_shapes(graph, torch.export.Dim("batch", min=1, max=65536))
    with atomic_path(path, "ONNX path") as tmp:
        try:
            with traceable(graph), quiet():
                program = torch.onnx.export(
                    graph,
                    args,
                    input_names=list(graph.input_names),
                    output_names=list(graph.output_names),
                    dynamo=True,
                    external_data=False,
                    dynamic_shapes=dims,
                    optimize=optimize,
                    opset_version=opset,
                    verbose=False,
                )
                program.save(str(tmp), external_data=False)
            if strip_metadata:
                model = onnx.load(str(tmp))
                strip_node_metadata(model)
                onnx.save(model, str(tmp))
        except Exception as err:
            raise ExportError(
                f"ONNX export of {type(graph).__name__}({', '.join(graph.input_names)}) "
                f"failed: {root_cause(err)}"
            ) from err
        size = tmp.stat().st_size
        if size >= MAX_PROTO_BYTES:
            raise ExportError(f"ONNX export: {size} bytes is over the 2 GB single-file limit")
        if check:
            onnx.checker.check_model(str(tmp), full_check=False)
    return onnx_spec(path)


def strip_node_metadata(model: Any) -> int:
    """Clear ``metadata_props`` of every node (graph, subgraphs, local functions) in place;
    returns how many nodes had some.

    >>> import onnx
    >>> m = onnx.helper.make_model(
    ...     onnx.helper.make_graph([onnx.helper.make_node("Relu", ["x"], ["y"])], "g", [], []))
    >>> _ = m.graph.node[0].metadata_props.add(key="pkg.torch.onnx.stack_trace", value="...")
    >>> strip_node_metadata(m), len(m.graph.node[0].metadata_props)
    (1, 0)
    """
    import onnx

    def nodes(graph: Any) -> Any:
        for node in graph.node:
            yield node
            for attr in node.attribute:  # If / Loop / Scan bodies
                if attr.type == onnx.AttributeProto.GRAPH:
                    yield from nodes(attr.g)
                for sub in attr.graphs:
                    yield from nodes(sub)

    stripped = 0
    for node in [*nodes(model.graph), *(n for f in model.functions for n in f.node)]:
        if len(node.metadata_props):
            stripped += 1
            del node.metadata_props[:]
    return stripped


def _dtype_name(elem_type: int) -> str:
    import onnx

    return onnx.helper.tensor_dtype_to_np_dtype(elem_type).name


def _value_info(v: Any) -> TensorInfo:
    tt = v.type.tensor_type
    shape = tuple(d.dim_param if d.dim_param else int(d.dim_value) for d in tt.shape.dim)
    return TensorInfo(v.name, _dtype_name(tt.elem_type), shape)


def onnx_spec(path: str | os.PathLike) -> OnnxSpec:
    """Read the spec of an ONNX file: I/O, ops by type (local functions included), size.

    Sketch, not run as a doctest (it exports a sampler graph, seconds)::

        onnx_spec("sampler.onnx").ops["MatMul"]
    """
    import onnx

    model = onnx.load(str(path))
    ops: dict[str, int] = {}
    for node in model.graph.node:
        ops[node.op_type] = ops.get(node.op_type, 0) + 1
    for fn in model.functions:
        for node in fn.node:
            ops[node.op_type] = ops.get(node.op_type, 0) + 1
    opset = next((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), 0)
    float_types = {
        _dtype_name(init.data_type)
        for init in model.graph.initializer
        if init.data_type
        in (
            onnx.TensorProto.FLOAT,
            onnx.TensorProto.FLOAT16,
            onnx.TensorProto.BFLOAT16,
            onnx.TensorProto.DOUBLE,
        )
    }
    precision = {"float32": "fp32", "float16": "fp16", "float64": "fp64"}
    return OnnxSpec(
        path=str(path),
        size_bytes=Path(path).stat().st_size,
        opset=int(opset),
        ops=ops,
        inputs=tuple(_value_info(v) for v in model.graph.input),
        outputs=tuple(_value_info(v) for v in model.graph.output),
        precision="+".join(sorted(precision.get(t, t) for t in float_types)) or "fp32",
    )


def ort_providers(device: str = "cpu") -> list[str]:
    """ONNX Runtime execution providers for ``device``: ``"cuda"`` needs the CUDA EP.

    >>> ort_providers("cpu")
    ['CPUExecutionProvider']
    """
    import onnxruntime as ort

    if device == "cuda":
        if "CUDAExecutionProvider" not in ort.get_available_providers():
            raise RuntimeError("onnxruntime: the CUDA execution provider is not installed")
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    return ["CPUExecutionProvider"]


def ort_session(path: str | os.PathLike, threads: int | None = None, device: str = "cpu") -> Any:
    """An ONNX Runtime session with all graph optimizations and ``threads`` intra-op threads.

    Sketch, not run as a doctest (it exports a sampler graph, seconds)::

        sess = ort_session("sampler.onnx", threads=1); sess.run(None, feeds)
    """
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3  # errors only: ORT warns about every CastLike it cannot fold
    if threads is not None:
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=ort_providers(device))


def to_numpy_feeds(inputs: Mapping[str, Tensor | np.ndarray]) -> dict[str, np.ndarray]:
    """Tensors as contiguous numpy arrays, keyed by input name.

    >>> to_numpy_feeds({"x": torch.ones(1, 2)})["x"].dtype
    dtype('float32')
    """
    return {
        k: np.ascontiguousarray(v.detach().cpu().numpy() if isinstance(v, Tensor) else v)
        for k, v in inputs.items()
    }


def run_session(
    session: Any,
    inputs: Mapping[str, Tensor | np.ndarray],
    output_names: Sequence[str] | None = None,
) -> list[np.ndarray]:
    """``session.run`` on torch or numpy inputs.

    Sketch, not run as a doctest (it exports a sampler graph, seconds)::

        run_session(ort_session("sampler.onnx"), graph.example_inputs(1))[0].shape
    """
    return session.run(list(output_names) if output_names else None, to_numpy_feeds(inputs))


__all__ = [
    "ExportError",
    "OnnxSpec",
    "TensorInfo",
    "export_onnx",
    "onnx_spec",
    "ort_providers",
    "ort_session",
    "root_cause",
    "run_session",
    "to_numpy_feeds",
]
