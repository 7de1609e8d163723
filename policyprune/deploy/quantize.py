"""Quantised copies of an exported fp32 ONNX sampler: fp16, int8 dynamic, int8 static (QDQ).

``quantize_onnx(src, dst, precision)`` post-processes a file written by
:func:`policyprune.export` (inputs: conditioning tensors, ``noise``, maybe ``step_noise``;
output ``action``) with ONNX Runtime's own tools, keeps the graph's inputs and outputs as they
are (float32 in and out, same names and shapes), and reports how far the copy is from the fp32
graph on random feeds. The error is *reported*, not bounded: quantisation error depends on the
model, and a sampler compounds it over its steps, so judge it with a rollout, not with this
number alone.

* ``"fp16"``: weights and compute in half (``onnxruntime.transformers.float16``); about half
  the size. ONNX Runtime's CPU provider runs it (often no faster than fp32); GPU providers gain.
* ``"int8-dynamic"``: int8 weights, activations quantised at run time (``quantize_dynamic``:
  ``DynamicQuantizeLinear`` + ``MatMulInteger``, u8 activations x s8 weights, ORT's x86 pair).
* ``"int8-static"``: QDQ graph (``QuantizeLinear`` / ``DequantizeLinear`` around MatMul / Gemm /
  Conv) with activation ranges calibrated on feeds you pass: build them from your own
  observation windows with :func:`calibration_feeds`.

The file is written atomically: the copy is quantised, loaded and measured at a temp path, and
only then moved onto ``dst``; a failure at any step leaves ``dst`` as it was.

Example (a one-MatMul graph standing in for an exported sampler):
    >>> import tempfile, numpy as np, onnx
    >>> from onnx import TensorProto, helper, numpy_helper
    >>> w = numpy_helper.from_array(
    ...     np.random.default_rng(0).standard_normal((64, 64)).astype(np.float32), "w")
    >>> io = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["batch", 64])
    ...       for n in ("cond", "noise", "action")]
    >>> g = helper.make_graph([helper.make_node("MatMul", ["cond", "w"], ["h"]),
    ...     helper.make_node("Add", ["h", "noise"], ["action"])], "toy", io[:2], io[2:], [w])
    >>> d = tempfile.mkdtemp()
    >>> onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)],
    ...     ir_version=9), d + "/toy.onnx")
    >>> windows = {"cond": np.random.default_rng(1).standard_normal((32, 64))}
    >>> feeds = calibration_feeds(d + "/toy.onnx", windows)  # windows + seeded noise
    >>> r = quantize_onnx(d + "/toy.onnx", d + "/toy.int8.onnx", "int8-static", calibration=feeds)
    >>> r.size_bytes < r.source_size_bytes, 0 < r.rel_err < 0.1, "DequantizeLinear" in r.ops
    (True, True, True)
    >>> quantize_onnx(d + "/toy.onnx", d + "/toy.int4.onnx", "int4")
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: precision: expected one of ['fp16', 'int8-dynamic', 'int8-static'], got 'int4'
"""

from __future__ import annotations

import inspect
import math
import os
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..atomic import atomic_path, check_output_path
from ..errors import CorruptArtifact, InvalidType, InvalidValue, check_choice, check_int
from .onnx import ExportError, TensorInfo, onnx_spec, ort_session, root_cause

PRECISIONS: tuple[str, ...] = ("fp16", "int8-dynamic", "int8-static")
#: What int8-static quantises by default: the weight-carrying ops. Quantising every op ORT can
#: (Add, Mul, Where, ...) also puts QDQ on the attention mask, whose -inf entries give an
#: infinite scale; the linear layers hold nearly all the weights and compute anyway.
STATIC_OP_TYPES: tuple[str, ...] = ("MatMul", "Gemm", "Conv")
#: Inputs that :func:`calibration_feeds` draws itself (the rest are conditioning).
NOISE_INPUTS: tuple[str, ...] = ("noise", "step_noise")
#: Ops that mark a graph as quantised already.
_QUANT_OPS = frozenset(
    {
        "QuantizeLinear",
        "DequantizeLinear",
        "DynamicQuantizeLinear",
        "MatMulInteger",
        "ConvInteger",
        "QLinearMatMul",
        "QLinearConv",
        "MatMulNBits",
    }
)
_BATCHES = (1, 3)  # error-report batches when the graph has a dynamic axis (as export's parity)


#: ops whose bodies are subgraphs (ORT's int8 quantisers do not enter them)
_SUBGRAPH_OPS = frozenset({"Loop", "Scan", "If"})


class QuantizeError(ExportError):
    """ONNX Runtime's quantiser failed, or its copy does not load, changes the graph's inputs /
    outputs, or gives non-finite numbers; ``dst`` was not changed.

    >>> raise QuantizeError("int8-static quantisation of m.onnx failed: ...")
    Traceback (most recent call last):
    ...
    policyprune.deploy.quantize.QuantizeError: int8-static quantisation of m.onnx failed: ...
    """


@dataclass(frozen=True)
class QuantizeResult:
    """Where the quantised copy went, its size, and its error vs the fp32 graph.

    ``max_abs_err`` / ``mean_abs_err`` are over every output element of ``draws`` random feeds
    (the same feeds to both graphs; batches ``batches``); ``rel_err`` is ``max_abs_err`` over
    the largest magnitude of the fp32 output. ``note`` says how the graph was prepared.

    >>> r = QuantizeResult(Path("m.int8.onnx"), Path("m.onnx"), "int8-dynamic", 100, 400, 8,
    ...     (1, 3), 0.01, 0.002, 0.03, {"MatMulInteger": 4}, 0.5)
    >>> r.compression, r.to_json()["rel_err"]
    (4.0, 0.03)
    """

    path: Path
    source: Path
    precision: str
    size_bytes: int
    source_size_bytes: int
    draws: int
    batches: tuple[int, ...]
    max_abs_err: float
    mean_abs_err: float
    rel_err: float
    ops: dict[str, int]
    seconds: float
    note: str = ""

    @property
    def compression(self) -> float:
        """fp32 size / quantised size."""
        return self.source_size_bytes / self.size_bytes

    def to_json(self) -> dict[str, Any]:
        """Plain-data form (for reports)."""
        return {
            "path": str(self.path),
            "source": str(self.source),
            "precision": self.precision,
            "size_bytes": self.size_bytes,
            "source_size_bytes": self.source_size_bytes,
            "compression": round(self.compression, 3),
            "draws": self.draws,
            "batches": list(self.batches),
            "max_abs_err": self.max_abs_err,
            "mean_abs_err": self.mean_abs_err,
            "rel_err": self.rel_err,
            "ops": dict(sorted(self.ops.items(), key=lambda kv: -kv[1])),
            "seconds": round(self.seconds, 2),
            "note": self.note,
        }


# ---- shapes and feeds ---------------------------------------------------------------------
def _dynamic(dim: int | str) -> bool:
    # onnx_spec gives a named axis as its name and an unnamed unknown one as 0
    return isinstance(dim, str) or dim == 0


def _shape_text(info: TensorInfo) -> str:
    dims = [d if isinstance(d, str) else ("?" if d == 0 else str(d)) for d in info.shape]
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


def _batch_axis(info: TensorInfo) -> int | None:
    return next((i for i, d in enumerate(info.shape) if _dynamic(d)), None)


def _as_array(field: str, value: Any, info: TensorInfo) -> np.ndarray:
    """``value`` as a contiguous array of the input's dtype and shape, or a clear error."""
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as err:
        raise InvalidType(field, f"an array {_shape_text(info)}", type(value).__name__) from err
    want = np.dtype(info.dtype)
    kinds = {"f": "fiu", "i": "iu", "u": "iu", "b": "b"}.get(want.kind, want.kind)
    if arr.dtype.kind not in kinds:
        raise InvalidType(
            field, f"a {want.name} array {_shape_text(info)}", f"an array of dtype {arr.dtype}"
        )
    if arr.ndim != len(info.shape) or any(
        not _dynamic(d) and d != n for d, n in zip(info.shape, arr.shape)
    ):
        raise InvalidValue(field, f"an array {_shape_text(info)}", f"shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=want)
    if want.kind == "f" and not np.isfinite(arr).all():
        raise InvalidValue(field, "finite values", "an array with nan or inf")
    return arr


def _check_names(field: str, keys: Iterable[Any], names: Sequence[str], what: str) -> None:
    got = list(keys)
    bad = [k for k in got if not isinstance(k, str)]
    missing = [n for n in names if n not in got]
    extra = [k for k in got if k not in names]
    if bad or missing or extra:
        parts = [f"missing {missing}"] if missing else []
        parts += [f"unexpected {extra}"] if extra else []
        raise InvalidValue(
            field, f"{what} {list(names)}", f"keys {got} ({', '.join(parts) or 'non-string'})"
        )


def _check_batch(field: str, arrays: Mapping[str, np.ndarray], infos: Sequence[TensorInfo]) -> int:
    """The common size of every dynamic axis (one batch per feed); raises when they differ."""
    seen: dict[str, tuple[str, int]] = {}
    for info in infos:
        if info.name not in arrays:
            continue
        for d, n in zip(info.shape, arrays[info.name].shape):
            if not _dynamic(d):
                continue
            axis = str(d) if d else "batch"
            if axis in seen and seen[axis][1] != n:
                first, size = seen[axis]
                raise InvalidValue(
                    f"{field}[{info.name!r}]",
                    f"{axis} {size} on its {axis} axis (as {first!r} has)",
                    f"{n} (shape {arrays[info.name].shape})",
                )
            seen.setdefault(axis, (info.name, int(n)))
    sizes = {n for _, n in seen.values()}
    if 0 in sizes:
        raise InvalidValue(field, "at least one sample on the batch axis", "0")
    return max(sizes, default=1)


def _check_feed(field: str, feed: Any, inputs: Sequence[TensorInfo]) -> dict[str, np.ndarray]:
    if not isinstance(feed, Mapping):
        raise InvalidType(field, "a dict {input name: array}", type(feed).__name__)
    _check_names(field, feed.keys(), [t.name for t in inputs], "a feed with the graph's inputs")
    arrays = {t.name: _as_array(f"{field}[{t.name!r}]", feed[t.name], t) for t in inputs}
    _check_batch(field, arrays, inputs)
    return arrays


def _split(feed: Mapping[str, np.ndarray], inputs: Sequence[TensorInfo], chunk: int) -> list:
    """Cut a feed stacked on its batch axes into feeds of at most ``chunk`` samples."""
    axes = {t.name: _batch_axis(t) for t in inputs}
    n = next((feed[k].shape[a] for k, a in axes.items() if a is not None), 1)
    out = []
    for start in range(0, n, chunk):
        part = {}
        for k, a in axes.items():
            index = [slice(None)] * feed[k].ndim
            if a is not None:
                index[a] = slice(start, start + chunk)
            part[k] = np.ascontiguousarray(feed[k][tuple(index)])
        out.append(part)
    return out


def _calibration_set(calibration: Any, inputs: Sequence[TensorInfo], chunk: int) -> list:
    """Every calibration feed checked and converted, before anything is written."""
    form = "a list of {input name: array} feeds, or a dict of arrays stacked on the batch axis"
    if calibration is None:
        raise InvalidValue(
            "calibration",
            f"feeds for 'int8-static' ({form})",
            "None",
            "build them from your observation windows with calibration_feeds(src, cond)",
        )
    if isinstance(calibration, Mapping):
        return _split(_check_feed("calibration", calibration, inputs), inputs, chunk)
    if isinstance(calibration, (str, bytes)) or not isinstance(calibration, Iterable):
        raise InvalidType("calibration", form, type(calibration).__name__)
    feeds = [_check_feed(f"calibration[{i}]", f, inputs) for i, f in enumerate(calibration)]
    if not feeds:
        raise InvalidValue("calibration", f"at least one feed ({form})", "an empty iterable")
    return feeds


def calibration_feeds(
    onnx_path: str | os.PathLike,
    cond: Mapping[str, Any],
    *,
    seed: int = 0,
    batch: int = 16,
) -> list[dict[str, np.ndarray]]:
    """Calibration feeds for ``"int8-static"``: your conditioning windows, each paired with
    seeded standard-normal ``noise`` (and ``step_noise`` when the graph takes it).

    Args:
        onnx_path: the fp32 graph (its inputs name what is needed).
        cond: every conditioning input of the graph -> an array stacked on the input's batch
            axis, e.g. ``{"cond": windows}`` with ``windows`` (N, n_obs_steps, obs_dim) for DP-T.
        seed: the noise draw (the same seed gives the same feeds).
        batch: samples per feed (the calibration run's batch size).

    Returns:
        ``ceil(N / batch)`` feeds ``{input name: array}`` covering the N windows in order.

    >>> import tempfile, onnx
    >>> from onnx import TensorProto, helper
    >>> io = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["batch", 4])
    ...       for n in ("cond", "noise", "action")]
    >>> g = helper.make_graph([helper.make_node("Add", ["cond", "noise"], ["action"])],
    ...     "toy", io[:2], io[2:])
    >>> path = tempfile.mkdtemp() + "/toy.onnx"
    >>> onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), path)
    >>> feeds = calibration_feeds(path, {"cond": np.zeros((40, 4))})
    >>> [f["noise"].shape for f in feeds]
    [(16, 4), (16, 4), (8, 4)]
    >>> calibration_feeds(path, {"obs": np.zeros((40, 4))})
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: cond: expected the graph's conditioning inputs ['cond'], got keys ['obs'] (missing ['cond'], unexpected ['obs'])
    """
    check_int("seed", seed, low=0)
    check_int("batch", batch, low=1)
    inputs = _source_spec(onnx_path).inputs
    conditioning = [t for t in inputs if t.name not in NOISE_INPUTS]
    if not isinstance(cond, Mapping):
        raise InvalidType("cond", "a dict {conditioning input name: array}", type(cond).__name__)
    if not conditioning:
        raise InvalidValue(
            "cond",
            "a graph with conditioning inputs",
            f"{onnx_path} (inputs {[t.name for t in inputs]})",
            "pass calibration feeds to quantize_onnx directly",
        )
    _check_names(
        "cond", cond.keys(), [t.name for t in conditioning], "the graph's conditioning inputs"
    )
    arrays = {t.name: _as_array(f"cond[{t.name!r}]", cond[t.name], t) for t in conditioning}
    n = _check_batch("cond", arrays, conditioning)
    rng = np.random.default_rng(seed)
    for t in inputs:
        if t.name in NOISE_INPUTS:
            shape = tuple(n if _dynamic(d) else int(d) for d in t.shape)
            arrays[t.name] = rng.standard_normal(shape).astype(np.dtype(t.dtype))
    return _split({t.name: arrays[t.name] for t in inputs}, inputs, batch)


class _FeedReader:
    """ORT's ``CalibrationDataReader`` protocol (``get_next``; ORT checks it structurally, so
    onnxruntime need not be imported to define it) over a list of feeds."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self.feeds = feeds
        self._it: Iterator[dict[str, np.ndarray]] = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)

    def __len__(self) -> int:
        return len(self.feeds)

    def set_range(self, start_index: int, end_index: int) -> None:
        self._it = iter(self.feeds[start_index:end_index])


# ---- the error report -----------------------------------------------------------------------
def _random_feed(inputs: Sequence[TensorInfo], batch: int, rng: np.random.Generator) -> dict:
    feed = {}
    for t in inputs:
        shape = tuple(batch if _dynamic(d) else int(d) for d in t.shape)
        dtype = np.dtype(t.dtype)
        # conditioning of another kind (ids, flags) gets zeros: a valid value of any int/bool
        feed[t.name] = (
            rng.standard_normal(shape).astype(dtype)
            if dtype.kind == "f"
            else np.zeros(shape, dtype)
        )
    return feed


def _error_report(
    src: Path, copy: Path, inputs: Sequence[TensorInfo], draws: int, seed: int, what: str
) -> tuple[tuple[int, ...], float, float, float]:
    try:
        ref, got = ort_session(src, threads=1), ort_session(copy, threads=1)
    except Exception as err:  # onnxruntime raises its own pybind classes (Fail, InvalidGraph)
        raise QuantizeError(
            f"{what}: the quantised graph does not load in ONNX Runtime ({root_cause(err)})"
        ) from err
    batches = _BATCHES if any(_dynamic(d) for t in inputs for d in t.shape) else (1,)
    rng = np.random.default_rng(seed)
    max_err, ref_max, means, used = 0.0, 0.0, [], []
    for i in range(draws):
        batch = batches[i % len(batches)]
        feed = _random_feed(inputs, batch, rng)
        want = [np.asarray(x, np.float64) for x in ref.run(None, feed)]
        try:
            have = [np.asarray(x, np.float64) for x in got.run(None, feed)]
        except Exception as err:
            raise QuantizeError(
                f"{what}: the quantised graph fails on batch {batch} ({root_cause(err)})"
            ) from err
        if [a.shape for a in have] != [b.shape for b in want]:
            raise QuantizeError(
                f"{what}: the quantised graph gives shapes {[a.shape for a in have]}, the fp32 "
                f"one {[b.shape for b in want]} (batch {batch})"
            )
        for name, a, b in zip((o.name for o in got.get_outputs()), have, want):
            if not np.isfinite(a).all():
                source = "fp32 graph itself" if not np.isfinite(b).all() else "quantised graph"
                raise QuantizeError(
                    f"{what}: the {source} gives non-finite {name!r} on draw {i} (batch {batch})"
                )
        diffs = [np.abs(a - b) for a, b in zip(have, want)]
        max_err = max(max_err, *(float(d.max(initial=0.0)) for d in diffs))
        ref_max = max(ref_max, *(float(np.abs(b).max(initial=0.0)) for b in want))
        means.append(float(np.mean([d.mean() for d in diffs])))
        used.append(batch)
    rel = max_err / ref_max if ref_max > 0 else (0.0 if max_err == 0 else math.inf)
    numbers = {"max_abs_err": max_err, "mean_abs_err": float(np.mean(means)), "rel_err": rel}
    for key, value in numbers.items():
        if not math.isfinite(value):
            raise QuantizeError(f"{what}: {key} is {value} (fp32 output max |x| {ref_max})")
    return tuple(dict.fromkeys(used)), max_err, numbers["mean_abs_err"], rel


# ---- the quantisers ------------------------------------------------------------------------
def _source_spec(src: str | os.PathLike) -> Any:
    path = Path(src)
    if not path.is_file():
        raise FileNotFoundError(f"src: no ONNX file at {path}")
    try:
        return onnx_spec(path)
    except Exception as err:  # protobuf's DecodeError and friends: not an ONNX file
        raise CorruptArtifact(
            path,
            f"not an ONNX model ({root_cause(err)})",
            "pass the .onnx file written by policyprune.export",
        ) from err


def _pre_process(src: Path, work: Path) -> tuple[Path, str]:
    """``quant_pre_process``: symbolic shape inference + ORT's basic optimizer. Why: ORT
    quantises a MatMul / Gemm only when it knows the weight is a constant and the activation's
    shape; on the exported DP-T sampler that is 37 weight products with it, 29 without (some
    weights sit behind a Transpose the optimizer folds). A graph it cannot process is
    quantised as it is (said in the note)."""
    from onnxruntime.quantization.shape_inference import quant_pre_process

    out = work / "pre.onnx"
    try:
        quant_pre_process(str(src), str(out))
        return out, "pre-processed (quant_pre_process)"
    except Exception as err:
        first = root_cause(err)
    try:  # symbolic shape inference is the usual failure (an op it does not know)
        quant_pre_process(str(src), str(out), skip_symbolic_shape=True)
        return out, f"pre-processed without symbolic shape inference ({first})"
    except Exception as err:
        return src, f"not pre-processed ({root_cause(err)})"


def _check_options(fn: Any, options: Mapping[str, Any], taken: Iterable[str]) -> dict:
    allowed = set(inspect.signature(fn).parameters) - {"model_input", "model_output", *taken}
    bad = sorted(k for k in options if k not in allowed)
    if bad:
        raise InvalidValue(
            "ort_options", f"keywords of onnxruntime {fn.__name__} ({sorted(allowed)})", bad
        )
    return dict(options)


def _check_scales(path: Path, what: str) -> None:
    """Every QDQ scale is finite and > 0 (a tensor with an infinite range gives inf, ORT only
    warns)."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    inits = {i.name: i for i in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type in ("QuantizeLinear", "DequantizeLinear") and node.input[1] in inits:
            scale = numpy_helper.to_array(inits[node.input[1]])
            if not (np.isfinite(scale).all() and (scale > 0).all()):
                raise QuantizeError(
                    f"{what}: {node.input[0]!r} has quantisation scale {scale.ravel()[:4]} (its "
                    "range is infinite or empty); leave its op out of op_types or name the node "
                    f"{node.name!r} in ort_options={{'nodes_to_exclude': [...]}}"
                )


def _fp16(src: Path, tmp: Path, options: dict) -> str:
    import onnx
    from onnxruntime.transformers.float16 import convert_float_to_float16

    # keep_io_types: the graph still takes and returns float32 (Cast nodes at its edges), so
    # callers feed it exactly what they feed the fp32 graph.
    model = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True, **options)
    onnx.save(model, str(tmp))
    return "onnxruntime.transformers.float16, float32 I/O"


def _int8(
    src: Path,
    tmp: Path,
    work: Path,
    precision: str,
    feeds: list | None,
    op_types: Sequence[str] | None,
    per_channel: bool,
    options: dict,
) -> str:
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_dynamic, quantize_static

    model, note = _pre_process(src, work)
    ops = list(op_types) if op_types is not None else None
    if precision == "int8-dynamic":
        # Activations are u8 in ORT's dynamic mode; s8 weights make the u8s8 MatMulInteger
        # ORT's x86 kernels are built for.
        quantize_dynamic(
            model,
            tmp,
            op_types_to_quantize=ops,
            per_channel=per_channel,
            weight_type=QuantType.QInt8,
            **options,
        )
        return f"{note}; u8 activations (dynamic), s8 weights"
    # QDQ is ORT's recommended static format for CPU; u8 activations x s8 weights is its x86
    # choice (ARM kernels prefer s8 activations: ort_options={"activation_type": ...}).
    options.setdefault("activation_type", QuantType.QUInt8)
    quantize_static(
        model,
        tmp,
        _FeedReader(feeds or []),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=ops if ops is not None else list(STATIC_OP_TYPES),
        per_channel=per_channel,
        weight_type=QuantType.QInt8,
        **options,
    )
    return f"{note}; QDQ, u8 activations calibrated on {len(feeds or [])} feeds, s8 weights"


def quantize_onnx(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    precision: str,
    *,
    calibration: Iterable[Mapping[str, Any]] | Mapping[str, Any] | None = None,
    draws: int = 8,
    seed: int = 0,
    op_types: Sequence[str] | None = None,
    per_channel: bool = False,
    calibration_batch: int = 16,
    ort_options: Mapping[str, Any] | None = None,
) -> QuantizeResult:
    """Write a quantised copy of the fp32 ONNX graph ``src`` to ``dst`` and report its error.

    Args:
        src: an fp32 ``.onnx`` file (as :func:`policyprune.export` writes); not changed.
        dst: where the copy goes (missing parent directories are created); written atomically.
        precision: ``"fp16"``, ``"int8-dynamic"`` or ``"int8-static"`` (see the module doc).
        calibration: ``"int8-static"`` only (and required there): feeds ``{input name: array}``
            with every graph input, as a list, or one dict of arrays stacked on the inputs'
            batch axes (cut into feeds of ``calibration_batch``). :func:`calibration_feeds`
            builds them from observation windows. All are checked before anything runs.
        draws: random feeds for the error report (batches 1 and 3 when the batch is dynamic).
        seed: seed of those feeds.
        op_types: int8 only: op types to quantise (default: ORT's list for dynamic,
            :data:`STATIC_OP_TYPES` for static).
        per_channel: int8 only: one weight scale per output channel.
        ort_options: further keywords for the ORT function (``quantize_dynamic``,
            ``quantize_static`` or ``convert_float_to_float16``), e.g. ``nodes_to_exclude``.

    Returns:
        A :class:`QuantizeResult`; its errors are measured, never asserted.

    Raises :class:`QuantizeError` (and leaves ``dst`` unchanged) when ORT fails or its copy does
    not load, has other inputs/outputs than ``src``, or gives non-finite outputs.

    Sketch, not run as a doctest (the module example runs a small one)::

        r = quantize_onnx("dp.onnx", "dp.int8.onnx", "int8-dynamic"); r.rel_err, r.size_bytes

    The precision is checked before any file is read:

    >>> quantize_onnx("dp.onnx", "dp.int4.onnx", "int4")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: precision: expected one of [...], got 'int4'
    """
    check_choice("precision", precision, PRECISIONS)
    check_int("draws", draws, low=1)
    check_int("seed", seed, low=0)
    check_int("calibration_batch", calibration_batch, low=1)
    if op_types is not None and (
        isinstance(op_types, str) or not all(isinstance(o, str) for o in op_types)
    ):
        raise InvalidType("op_types", "a list of ONNX op type names", repr(op_types))
    if op_types is not None and precision == "fp16":
        raise InvalidValue("op_types", "None for precision 'fp16' (int8 only)", list(op_types))
    source = Path(src)
    spec = _source_spec(source)
    out = check_output_path(dst, "dst")
    if out.resolve() == source.resolve():
        raise InvalidValue(
            "dst", "a path other than src (the fp32 graph is the reference)", str(out)
        )
    bodies = sorted(_SUBGRAPH_OPS & set(spec.ops))
    if bodies and precision != "fp16":
        # ORT's quantisers rewrite the top-level graph only: a Loop body would stay fp32
        raise InvalidValue(
            "src",
            "a graph without control-flow bodies for int8 (ONNX Runtime quantises the top-level "
            "graph only; for a loop sampler pass precision= to the loop export, which quantises "
            "the step graph)",
            f"{source} ({', '.join(bodies)} nodes)",
        )
    quantised = sorted(_QUANT_OPS & set(spec.ops))
    if quantised or spec.precision != "fp32":
        why = f"{quantised} ops" if quantised else f"{spec.precision} weights"
        raise InvalidValue(
            "src", "an fp32 ONNX graph (as policyprune.export writes)", f"{source} ({why})"
        )
    feeds = None
    if precision == "int8-static":
        feeds = _calibration_set(calibration, spec.inputs, calibration_batch)
    elif calibration is not None:
        raise InvalidValue(
            "calibration",
            f"None for precision {precision!r} (only 'int8-static' is calibrated)",
            type(calibration).__name__,
        )
    options = dict(ort_options or {})
    if precision == "fp16":
        from onnxruntime.transformers.float16 import convert_float_to_float16 as fn

        options = _check_options(fn, options, ("model", "keep_io_types"))
    else:
        from onnxruntime.quantization import quantize_dynamic, quantize_static

        fn = quantize_dynamic if precision == "int8-dynamic" else quantize_static
        taken = ("op_types_to_quantize", "per_channel", "weight_type", "quant_format")
        taken += ("calibration_data_reader",)
        options = _check_options(fn, options, taken)

    what = f"{precision} quantisation of {source}"
    start = time.perf_counter()
    with atomic_path(out, "dst") as tmp, tempfile.TemporaryDirectory(prefix="pp-quant-") as work:
        try:
            if precision == "fp16":
                note = _fp16(source, tmp, options)
            else:
                note = _int8(
                    source, tmp, Path(work), precision, feeds, op_types, per_channel, options
                )
        except OSError:
            raise  # disk full / read-only: atomic_path reports it as WriteFailed
        except Exception as err:
            raise QuantizeError(f"{what} failed: {root_cause(err)}; {out} was not changed") from err
        try:
            copy = onnx_spec(tmp)
        except Exception as err:
            raise QuantizeError(f"{what}: ORT wrote no readable ONNX ({root_cause(err)})") from err
        if (copy.inputs, copy.outputs) != (spec.inputs, spec.outputs):
            raise QuantizeError(
                f"{what}: the copy's inputs/outputs {[t.to_json() for t in copy.inputs]} -> "
                f"{[t.to_json() for t in copy.outputs]} differ from the fp32 graph's "
                f"{[t.to_json() for t in spec.inputs]} -> {[t.to_json() for t in spec.outputs]}"
            )
        if precision == "int8-static":
            _check_scales(tmp, what)
        batches, max_err, mean_err, rel = _error_report(source, tmp, spec.inputs, draws, seed, what)
    return QuantizeResult(
        path=out,
        source=source,
        precision=precision,
        size_bytes=copy.size_bytes,
        source_size_bytes=spec.size_bytes,
        draws=draws,
        batches=batches,
        max_abs_err=max_err,
        mean_abs_err=mean_err,
        rel_err=rel,
        ops=dict(copy.ops),
        seconds=time.perf_counter() - start,
        note=note,
    )


__all__ = [
    "NOISE_INPUTS",
    "PRECISIONS",
    "STATIC_OP_TYPES",
    "QuantizeError",
    "QuantizeResult",
    "calibration_feeds",
    "quantize_onnx",
]
