"""``export(sampler, path, format)``: the whole K-step sampler as one graph, parity-checked.

Example:
    Sketch, not run as a doctest (it exports a sampler graph, seconds)::

        from policyprune.sampling import ConsistencySampler
        result = export(ConsistencySampler(policy, adapter, schedule, nfe=4), "dp.onnx")
        result.parity.max_abs_err < 1e-4, result.spec.inputs[0].name
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from torch import nn

from ..adapter import Conditioning, DenoiserInputs
from ..atomic import atomic_path, check_output_path
from ..errors import InvalidValue
from ..inputs import EXAMPLE_INPUTS_HINT, check_example_inputs
from .coreml import CoreMLSpec, coreml_unavailable_reason, export_coreml, load_coreml
from .onnx import ExportError, OnnxSpec, export_onnx, onnx_spec, ort_session, run_session
from .parity import TOLERANCE, Parity, check_parity
from .wrap import SamplerGraph

Format = Literal["onnx", "coreml"]
FORMATS: tuple[str, ...] = ("onnx", "coreml")
SUFFIX = {"onnx": ".onnx", "coreml": ".mlpackage"}


@dataclass(frozen=True)
class ExportResult:
    """Where the graph went, what it holds and how close it is to torch.

    ``parity`` is ``None`` when the format cannot run here (Core ML off macOS); ``note`` says
    why.

    Sketch, not run as a doctest (it exports a sampler graph, seconds)::

        r = export(sampler, "dp.onnx"); r.path, r.spec.size_bytes, r.parity.max_abs_err
    """

    path: Path
    format: str
    spec: OnnxSpec | CoreMLSpec
    parity: Parity | None
    nfe: int
    seconds: float
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        """Plain-data form."""
        return {
            "path": str(self.path),
            "format": self.format,
            "nfe": self.nfe,
            "seconds": round(self.seconds, 2),
            "spec": self.spec.to_json(),
            "parity": None if self.parity is None else self.parity.to_json(),
            "note": self.note,
        }


def _onnx(
    graph: SamplerGraph,
    path: Path,
    draws: int,
    tol: float,
    strict: bool,
    optimize: bool,
    opset: int | None,
) -> tuple[OnnxSpec, Parity, str]:
    # Parity runs on the temp file, so a graph that fails it never appears under `path`.
    with atomic_path(path, "ONNX path") as tmp:
        spec = export_onnx(graph, tmp, optimize=optimize, opset=opset)
        try:
            session = ort_session(tmp, threads=1)
        except Exception as err:  # onnxruntime raises its own pybind classes (Fail, InvalidGraph)
            raise ExportError(
                f"ONNX export to {path}: the exported graph does not load in ONNX Runtime "
                f"({type(err).__name__}: {err}); nothing was written. torch.export and the ONNX "
                "conversion succeeded, so this is a converter/runtime mismatch: try another "
                "opset= or optimize=False"
            ) from err
        parity = check_parity(
            graph, lambda feeds: run_session(session, feeds), draws=draws, tol=tol
        )
        if strict:
            parity.check(f"ONNX export to {path}")
    return dataclasses.replace(spec, path=str(path)), parity, "onnxruntime CPU vs torch"


def ort_parity(
    path: Path, graph: Any, draws: int, tol: float, strict: bool, what: str
) -> tuple[OnnxSpec, Parity]:
    """The ONNX file at ``path`` run in ONNX Runtime against ``graph`` (its torch reference,
    same inputs) on ``draws`` draws; raises :class:`ParityError` above ``tol`` when ``strict``.
    Callers run it on the temp file, so a graph that fails never appears at its final path."""
    session = ort_session(path, threads=1)
    parity = check_parity(graph, lambda feeds: run_session(session, feeds), draws=draws, tol=tol)
    if strict:
        parity.check(what)
    return onnx_spec(path), parity


def _onnx_loop(
    sampler: nn.Module,
    cond: Conditioning | None,
    path: Path,
    draws: int,
    tol: float,
    strict: bool,
    optimize: bool,
    opset: int | None,
) -> tuple[OnnxSpec, Parity, str, SamplerGraph]:
    from .loop import export_loop_onnx

    with atomic_path(path, "ONNX path") as tmp:
        try:
            graph = export_loop_onnx(sampler, tmp, cond, optimize=optimize, opset=opset)
        except NotImplementedError as err:
            raise InvalidValue("loop", "a sampler with a loop form", "True", str(err)) from err
        spec, parity = ort_parity(tmp, graph, draws, tol, strict, f"ONNX loop export to {path}")
    note = "onnxruntime CPU vs torch; the steps as an ONNX Loop over one step graph"
    return dataclasses.replace(spec, path=str(path)), parity, note, graph


def _coreml(
    graph: SamplerGraph,
    path: Path,
    precision: str,
    batch: int,
    draws: int,
    tol: float,
    strict: bool,
    target: str,
) -> tuple[CoreMLSpec, Parity | None, str]:
    reason = coreml_unavailable_reason()
    with atomic_path(path, "Core ML path") as tmp:
        spec = export_coreml(graph, tmp, precision=precision, batch=batch, deployment_target=target)
        parity = None
        if reason is None:
            model = load_coreml(tmp)

            def predict(feeds: dict) -> list:
                # Core ML takes float32 / int32 arrays and returns a dict keyed by output name.
                arrays = {
                    k: v.numpy().astype(np.float32 if v.is_floating_point() else np.int32)
                    for k, v in feeds.items()
                }
                out = model.predict(arrays)
                return [out[name] for name in graph.output_names]

            parity = check_parity(
                graph,
                predict,
                draws=draws,
                batches=(batch,),
                tol=tol,
            )
            if strict:
                parity.check(f"Core ML export to {path}")
    note = "Core ML vs torch" if reason is None else f"parity not run: {reason}"
    return dataclasses.replace(spec, path=str(path)), parity, note


def check_not_gated(sampler: nn.Module) -> None:
    """Refuse a sampler whose policy still carries prune gates: gates only mask blocks, so the
    graph would hold every block at full depth (3.4x the finalized size on DP-T), silently.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> from policyprune import PruneConfig, insert_gates
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> _ = insert_gates(m, PruneConfig(scheme="1:2"))
    >>> check_not_gated(m)
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: sampler: expected a finalized (physically pruned) policy, got a policy with prune gates attached (an export would keep every block); call policyprune.finalize(policy) and export the pruned copy, or policyprune.remove_gates(policy) to export the unpruned model
    """
    from ..prune.gates import GateSet

    modules = list(sampler.modules())
    policy = getattr(sampler, "policy", None)
    if isinstance(policy, nn.Module):
        modules += list(policy.modules())
    if any(isinstance(m, GateSet) for m in modules):
        raise InvalidValue(
            "sampler",
            "a finalized (physically pruned) policy",
            "a policy with prune gates attached (an export would keep every block)",
            "call policyprune.finalize(policy) and export the pruned copy, or "
            "policyprune.remove_gates(policy) to export the unpruned model",
        )


def export(
    sampler: nn.Module,
    path: str | os.PathLike,
    format: Format = "onnx",
    *,
    cond: Conditioning | None = None,
    example_inputs: DenoiserInputs | None = None,
    precision: str | None = None,
    batch: int = 1,
    parity_draws: int = 4,
    tol: float | None = None,
    strict: bool = True,
    optimize: bool = True,
    opset: int | None = None,
    deployment_target: str = "iOS16",
    loop: bool = False,
) -> ExportResult:
    """Export a whole sampler (all its K steps) as one graph with tensor-only inputs.

    Inputs are the conditioning tensors (sorted by key), ``noise`` and, when the sampler
    re-noises, ``step_noise``; the output is ``action``. The graph has no random ops, so it
    matches torch exactly for the same inputs; parity is checked on ``parity_draws`` random
    draws before the file appears (``strict``: raise :class:`ParityError` above ``tol``).

    Args:
        sampler: a :mod:`policyprune.sampling` sampler (its policy in any mode; traced in eval).
        path: ``.onnx`` file or ``.mlpackage`` directory; missing parent directories are
            created. Written atomically: no half-written file on failure.
        format: ``"onnx"`` (dynamic batch axis, ONNX Runtime parity on batches 1 and 3) or
            ``"coreml"`` (mlprogram at fixed ``batch``; parity only on macOS).
        cond: example conditioning (keys, static values, per-sample shapes); default:
            ``example_inputs.cond``, else the adapter's example inputs.
        example_inputs: one denoiser call's inputs (:class:`policyprune.DenoiserInputs`), for
            policies whose adapter cannot build them (the generic fallback): its ``cond`` is the
            example conditioning and its ``sample`` must have the sampler's action shape.
        precision: ``"fp32"`` (ONNX; Core ML option) or ``"fp16"`` (Core ML default).
        tol: max abs error allowed (default 1e-4 for FP32, 5e-2 for FP16; none for Core ML's
            compressed weights, whose parity is reported, not asserted).
        loop: ONNX only: the steps as an ONNX ``Loop`` over one traced step graph
            (:mod:`policyprune.deploy.loop`) instead of unrolled, so export time and file size
            do not grow with the steps (a 100-step DDPM teacher exports in seconds); same
            inputs and output.

    Usage (it traces and converts, seconds, so it is not run here):
    ``export(sampler, "policy.onnx").parity.max_abs_err``. Arguments are checked before
    anything is traced:

    >>> export(None, "policy.onnx", format="tflite")
    Traceback (most recent call last):
        ...
    ValueError: format: expected one of ['onnx', 'coreml'], got 'tflite'
    """
    if format not in FORMATS:
        raise ValueError(f"format: expected one of {list(FORMATS)}, got {format!r}")
    if batch < 1:
        raise ValueError(f"batch: expected an integer >= 1, got {batch}")
    out = check_output_path(path, "export path")
    if isinstance(sampler, nn.Module):  # other objects get check_sampler's error below
        check_not_gated(sampler)
    precision = precision or ("fp32" if format == "onnx" else "fp16")
    if format == "onnx" and precision != "fp32":
        raise ValueError(f"precision: ONNX export is fp32 only, got {precision!r}")
    if not isinstance(loop, bool):
        raise TypeError(f"loop: expected a bool, got {type(loop).__name__}")
    if loop and format != "onnx":
        raise ValueError(f"loop: the loop export is ONNX only, got format {format!r}")
    # compressed Core ML weights: parity reported (on macOS), not asserted (no default bound)
    tol = TOLERANCE.get(precision) if tol is None else tol
    action_shape = None
    if example_inputs is not None:
        example_inputs = check_example_inputs(example_inputs)
        action_shape = tuple(example_inputs.sample.shape[1:])
        own = getattr(sampler, "action_shape", None)
        if own is not None and tuple(own) != action_shape:
            raise InvalidValue(
                "example_inputs.sample",
                f"a tensor (B, {', '.join(map(str, own))}) (the sampler's action shape)",
                f"shape {tuple(example_inputs.sample.shape)}",
            )
        cond = example_inputs.cond if cond is None else cond
    if loop:
        if example_inputs is not None:
            raise ValueError("loop: example_inputs is not supported with loop=True (pass cond=)")
        start = time.perf_counter()
        spec, parity, note, graph = _onnx_loop(
            sampler, cond, out, parity_draws, tol, strict, optimize, opset
        )
        return ExportResult(out, format, spec, parity, graph.nfe, time.perf_counter() - start, note)
    try:
        graph = SamplerGraph(sampler, cond, action_shape)
    except NotImplementedError as err:  # the adapter cannot build inputs: say what to pass
        raise InvalidValue(
            "example_inputs",
            "one denoiser call's inputs (the sampler's adapter "
            f"{getattr(sampler.adapter, 'name', '?')!r} cannot build them)",
            "None",
            EXAMPLE_INPUTS_HINT,
        ) from err
    start = time.perf_counter()
    if format == "onnx":
        spec, parity, note = _onnx(graph, out, parity_draws, tol, strict, optimize, opset)
    else:
        spec, parity, note = _coreml(
            graph, out, precision, batch, parity_draws, tol, strict, deployment_target
        )
    return ExportResult(out, format, spec, parity, graph.nfe, time.perf_counter() - start, note)


__all__ = ["FORMATS", "SUFFIX", "ExportResult", "check_not_gated", "export"]
