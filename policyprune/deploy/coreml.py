"""Core ML export: ``torch.export(...).run_decompositions({})`` -> ``coremltools.convert``.

An ``mlprogram`` package in FP16 (the Neural Engine's precision, what the paper ran on an
iPhone 13) or FP32, with named inputs/outputs of explicit float32 type (integer inputs as
int32: Core ML has no int64). Conversion works on Linux; running a model needs macOS, so on
other systems :func:`coreml_unavailable_reason` says why and only the spec is reported.

Example:
    >>> import tempfile, torch
    >>> from policyprune.deploy.wrap import TensorCall
    >>> g = TensorCall(torch.nn.Linear(4, 2), {"x": torch.zeros(1, 4)}, output_names=("y",))
    >>> spec = export_coreml(g, tempfile.mkdtemp() + "/lin.mlpackage", precision="fp32")
    >>> [(t.name, t.dtype) for t in spec.inputs + spec.outputs]
    [('x', 'float32'), ('y', 'float32')]
"""

from __future__ import annotations

import os
import platform
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..atomic import atomic_path
from .onnx import ExportError, TensorInfo, root_cause
from .tracing import quiet, traceable
from .wrap import GraphModule

#: ``fp16`` / ``fp32`` compute; the others are fp16 compute with compressed weights (post-training,
#: ``coremltools.optimize.coreml``): ``int8`` linear symmetric per output channel, ``palettize-6``
#: / ``palettize-4`` a uniform 64 / 16-entry lookup table per tensor (coremltools' k-means mode
#: needs scikit-learn, not a dependency here)
PRECISIONS = ("fp16", "fp32", "int8", "palettize-6", "palettize-4")
#: the MIL ops that hold compressed weights (dequantised at load, on device)
COMPRESSED_OPS = (
    "constexpr_affine_dequantize",
    "constexpr_lut_to_dense",
    "constexpr_blockwise_shift_scale",
)
_ML_DTYPES = {"FLOAT32": "float32", "FLOAT16": "float16", "INT32": "int32", "DOUBLE": "float64"}


@dataclass(frozen=True)
class CoreMLSpec:
    """What an ``.mlpackage`` holds: I/O, MIL ops by type, size, precision, target.

    >>> CoreMLSpec("m.mlpackage", 1, "fp16", "iOS16", {"linear": 3, "const": 5}, (), ()).n_ops
    8
    """

    path: str
    size_bytes: int
    precision: str
    deployment_target: str
    ops: dict[str, int]
    inputs: tuple[TensorInfo, ...]
    outputs: tuple[TensorInfo, ...]
    weight_dtypes: dict[str, int] = field(default_factory=dict)
    prediction: str = ""
    #: weight tensors stored compressed (int8 / palette ops, see :data:`COMPRESSED_OPS`)
    compressed_weights: int = 0
    format: str = field(default="coreml")

    @property
    def n_ops(self) -> int:
        """Number of MIL operations (``const`` included)."""
        return sum(self.ops.values())

    def to_json(self) -> dict[str, Any]:
        """Plain-data form (for reports)."""
        return {
            "format": self.format,
            "path": self.path,
            "size_bytes": self.size_bytes,
            "precision": self.precision,
            "deployment_target": self.deployment_target,
            "n_ops": self.n_ops,
            "ops": dict(sorted(self.ops.items(), key=lambda kv: -kv[1])),
            "weight_dtypes": self.weight_dtypes,
            "compressed_weights": self.compressed_weights,
            "inputs": [t.to_json() for t in self.inputs],
            "outputs": [t.to_json() for t in self.outputs],
            "prediction": self.prediction,
        }


def coreml_unavailable_reason() -> str | None:
    """Why Core ML models cannot run here (``None`` on macOS with the native runtime).

    >>> coreml_unavailable_reason() is None or "macOS" in coreml_unavailable_reason()
    True
    """
    if platform.system() != "Darwin":
        return (
            f"Core ML prediction needs macOS (this is {platform.system()}); coremltools "
            "converts here but cannot run the model"
        )
    try:
        with quiet():
            import coremltools.libcoremlpython  # noqa: F401
    except ImportError as err:
        return f"coremltools or its native runtime is missing ({err})"
    return None


def import_coremltools() -> Any:
    """``import coremltools`` without its import-time warnings (torch version, native libs).

    >>> import_coremltools().__name__
    'coremltools'
    """
    with quiet():
        import coremltools as ct
    return ct


def _strip_aliases(program: Any) -> Any:
    # Full-range slices (``pos_emb[:, :T]`` with T the full length) export as aten.alias,
    # which coremltools has no converter for; an alias is the identity at inference, and the
    # metadata asserts produce nothing.
    graph = program.graph_module.graph
    for node in list(graph.nodes):
        if node.op != "call_function":
            continue
        if node.target is torch.ops.aten.alias.default:
            node.replace_all_uses_with(node.args[0])
            graph.erase_node(node)
        elif node.target is torch.ops.aten._assert_tensor_metadata.default and not node.users:
            graph.erase_node(node)
    program.graph_module.recompile()
    return program


def _ml_input_dtype(x: torch.Tensor) -> Any:
    return np.float32 if x.is_floating_point() else np.int32


def export_coreml(
    graph: GraphModule,
    path: str | os.PathLike,
    *,
    precision: str = "fp16",
    batch: int = 1,
    deployment_target: str = "iOS16",
) -> CoreMLSpec:
    """Convert ``graph`` to an ``.mlpackage`` at ``path`` (atomically); returns its spec.

    Args:
        graph: a :mod:`policyprune.deploy.wrap` module.
        path: the ``.mlpackage`` directory to write (missing parents are created; the package
            appears complete or not at all).
        precision: ``"fp16"`` (compute and weights in half; I/O stays float32), ``"fp32"``, or
            fp16 compute with compressed weights: ``"int8"``, ``"palettize-6"``,
            ``"palettize-4"`` (:data:`PRECISIONS`; the spec's ``compressed_weights`` counts them).
        batch: the fixed batch size of the package (Core ML shapes are static here).
        deployment_target: a ``coremltools.target`` name, e.g. ``"iOS16"``, ``"macOS13"``.

    Sketch, not run as a doctest (it converts with coremltools, seconds; prediction needs macOS)::

        spec = export_coreml(SamplerGraph(sampler), "dp.mlpackage"); spec.inputs[0].dtype
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {list(PRECISIONS)}, got {precision!r}")
    if not str(path).endswith(".mlpackage"):
        raise ValueError(f"Core ML path {path}: expected a name ending in .mlpackage")
    ct = import_coremltools()
    target = getattr(ct.target, deployment_target, None)
    if target is None:
        raise ValueError(f"deployment_target: {deployment_target!r} is not a coremltools.target")
    inputs = graph.example_inputs(batch=batch)
    ml_inputs = [
        ct.TensorType(name=n, shape=tuple(v.shape), dtype=_ml_input_dtype(v))
        for n, v in inputs.items()
    ]
    ml_outputs = [ct.TensorType(name=n, dtype=np.float32) for n in graph.output_names]
    compute = ct.precision.FLOAT32 if precision == "fp32" else ct.precision.FLOAT16
    with atomic_path(path, "Core ML path") as tmp:
        try:
            with traceable(graph), quiet():
                program = torch.export.export(graph, tuple(inputs.values()))
                program = _strip_aliases(program.run_decompositions({}))
                model = ct.convert(
                    program,
                    inputs=ml_inputs,
                    outputs=ml_outputs,
                    convert_to="mlprogram",
                    compute_precision=compute,
                    minimum_deployment_target=target,
                    skip_model_load=coreml_unavailable_reason() is not None,
                )
                model = _compress_weights(model, precision)
                model.save(str(tmp))
        except Exception as err:
            raise ExportError(
                f"Core ML export of {type(graph).__name__}({', '.join(graph.input_names)}) "
                f"failed: {root_cause(err)}"
            ) from err
    return coreml_spec(path, precision=precision, deployment_target=deployment_target)


def _compress_weights(model: Any, precision: str) -> Any:
    """``model`` with its weights compressed for ``precision`` (unchanged for fp16 / fp32).
    Every weight tensor qualifies (``weight_threshold=0``): the small ones are few bytes."""
    if precision in ("fp16", "fp32"):
        return model
    import coremltools.optimize.coreml as cto

    if precision == "int8":
        op = cto.OpLinearQuantizerConfig(
            mode="linear_symmetric", dtype="int8", granularity="per_channel", weight_threshold=0
        )
        return cto.linear_quantize_weights(model, cto.OptimizationConfig(global_config=op))
    nbits = int(precision.split("-")[1])
    op = cto.OpPalettizerConfig(mode="uniform", nbits=nbits, weight_threshold=0)
    return cto.palettize_weights(model, cto.OptimizationConfig(global_config=op))


def _feature_info(feature: Any, ct: Any) -> TensorInfo:
    arr = feature.type.multiArrayType
    kind = ct.proto.FeatureTypes_pb2.ArrayFeatureType.ArrayDataType.Name(arr.dataType)
    return TensorInfo(
        feature.name, _ML_DTYPES.get(kind, kind.lower()), tuple(int(s) for s in arr.shape)
    )


def _dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def coreml_spec(
    path: str | os.PathLike, precision: str = "", deployment_target: str = ""
) -> CoreMLSpec:
    """Read the spec of an ``.mlpackage``: I/O names and dtypes, MIL ops by type, size.

    Sketch, not run as a doctest (it converts with coremltools, seconds; prediction needs macOS)::

        coreml_spec("sampler.mlpackage").ops["linear"]
    """
    ct = import_coremltools()
    with quiet():
        model = ct.models.MLModel(str(path), skip_model_load=True)
    spec = model.get_spec()
    ops: Counter[str] = Counter()
    weights: Counter[str] = Counter()
    for fn in spec.mlProgram.functions.values():
        for block in fn.block_specializations.values():
            for op in block.operations:
                ops[op.type] += 1
                if op.type == "const":
                    val = op.attributes.get("val")
                    if val is not None and val.type.HasField("tensorType"):
                        kind = ct.proto.MIL_pb2.DataType.Name(val.type.tensorType.dataType)
                        if kind.startswith(("FLOAT", "BFLOAT")):  # weights, not shapes/axes
                            weights[kind.lower()] += 1
    reason = coreml_unavailable_reason()
    return CoreMLSpec(
        path=str(path),
        size_bytes=_dir_size(Path(path)),
        precision=precision,
        deployment_target=deployment_target,
        ops=dict(ops),
        inputs=tuple(_feature_info(f, ct) for f in spec.description.input),
        outputs=tuple(_feature_info(f, ct) for f in spec.description.output),
        weight_dtypes=dict(weights),
        prediction="available" if reason is None else f"unavailable: {reason}",
        compressed_weights=sum(ops.get(name, 0) for name in COMPRESSED_OPS),
    )


def load_coreml(path: str | os.PathLike, compute_units: str = "ALL") -> Any:
    """A loaded ``MLModel`` for prediction (macOS only; raises elsewhere with the reason).

    Sketch, not run as a doctest (it converts with coremltools, seconds; prediction needs macOS)::

        load_coreml("dp.mlpackage").predict(feeds)  # macOS only
    """
    reason = coreml_unavailable_reason()
    if reason is not None:
        raise RuntimeError(reason)
    ct = import_coremltools()
    return ct.models.MLModel(str(path), compute_units=getattr(ct.ComputeUnit, compute_units))


__all__ = [
    "COMPRESSED_OPS",
    "PRECISIONS",
    "CoreMLSpec",
    "coreml_spec",
    "coreml_unavailable_reason",
    "export_coreml",
    "import_coremltools",
    "load_coreml",
]
