"""Deployment: whole-sampler export to ONNX Runtime and Core ML, with parity checks.

``export(sampler, path, format="onnx" | "coreml", loop=False)`` wraps a K-step sampler as one module with
tensor-only inputs (conditioning tensors, initial noise, step noise when the sampler re-noises),
writes it atomically and checks it against torch; ``loop=True`` (ONNX) traces one step and
runs it in an ONNX ``Loop`` (:mod:`.loop`); :func:`quantize_onnx` makes fp16 / int8 copies of
an exported graph with their error reported (:mod:`.quantize`); :func:`export_policy` writes the
whole policy, observation in and action chunk out (:mod:`.policy_graph`). onnx / onnxruntime / coremltools are imported
only by the functions that use them.

Example:
    >>> import policyprune as pp
    >>> pp.export is export  # the top-level name is this package's function
    True

    Sketch, not run as a doctest (it exports a sampler graph, seconds)::

        result = pp.export(sampler, "policy.onnx"); result.parity.max_abs_err
"""

from __future__ import annotations

from .api import FORMATS, ExportResult, export
from .coreml import CoreMLSpec, coreml_spec, coreml_unavailable_reason, export_coreml
from .executorch import (
    ExecuTorchSpec,
    executorch_unavailable_reason,
    export_executorch,
    load_executorch,
)
from .loop import LoopStepGraph, export_loop_onnx, run_loop
from .onnx import ExportError, OnnxSpec, TensorInfo, export_onnx, onnx_spec, ort_session
from .parity import Parity, ParityError, check_parity
from .policy_graph import AffineNormalizer, PolicyGraph, executed_steps, export_policy
from .quantize import QuantizeResult, calibration_feeds, quantize_onnx
from .wrap import DenoiserGraph, PrepareGraph, SamplerGraph, TensorCall

__all__ = [
    "FORMATS",
    "AffineNormalizer",
    "CoreMLSpec",
    "DenoiserGraph",
    "ExportError",
    "ExecuTorchSpec",
    "ExportResult",
    "LoopStepGraph",
    "OnnxSpec",
    "Parity",
    "ParityError",
    "PolicyGraph",
    "PrepareGraph",
    "QuantizeResult",
    "SamplerGraph",
    "TensorCall",
    "TensorInfo",
    "calibration_feeds",
    "check_parity",
    "coreml_spec",
    "coreml_unavailable_reason",
    "export",
    "executorch_unavailable_reason",
    "export_coreml",
    "export_executorch",
    "export_loop_onnx",
    "export_policy",
    "load_executorch",
    "executed_steps",
    "export_onnx",
    "onnx_spec",
    "ort_session",
    "quantize_onnx",
    "run_loop",
]
