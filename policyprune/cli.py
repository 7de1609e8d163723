"""The ``policyprune`` command line: ``analyze`` (and ``export``); room for ``prune``/``distill``.

Each subcommand is one ``add_<name>(subparsers)`` function that registers its options and a
``run`` function; :func:`main` parses and dispatches. Exit codes:

* 0: done;
* 2: bad input -- a :class:`policyprune.errors.ValidationError` (every flag check raises
  :class:`CLIError`, one of them; the library raises ``InvalidValue`` / ``InvalidType`` /
  ``CorruptArtifact``) or a ``FileNotFoundError`` (an input path that does not exist): one line
  on stderr, no traceback;
* 1: the operation failed on good input (an export that does not convert, a parity failure,
  :class:`~policyprune.errors.WriteFailed` such as a full disk): one line; any other exception
  is a bug in policyprune: its traceback is printed, exit code 1.

Models are presets -- discovered by asking every registered adapter for ``presets()``, so no
family is named here -- or ``--model package.module:factory`` (the factory returns an
``nn.Module``, ``(nn.Module, adapter_name)``, ``(nn.Module, DenoiserInputs)`` or a
:class:`~policyprune.bench.PolicySpec`; the current directory is importable), or a directory
written by ``save_pruned`` (self-describing for the bundled families; else together with
``--model`` building its unpruned architecture).

Example (shell: ``policyprune analyze`` measures dp-t on torch, onnxruntime and coreml;
``policyprune analyze dp-t --scheme 2:8 --nfe 4 --compare --json out.json`` compares it with a
pruned, 4-step variant), and bad input in one line with exit code 2:

    >>> main(["analyze", "--backend", "tpu"])
    2
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .errors import ValidationError, WriteFailed

#: ``--sampler`` choices: the kinds of ``policyprune.sampling.registry.SAMPLERS`` (spelled out
#: so that building the parser imports no torch; a test keeps the two equal)
SAMPLER_KINDS = ("ddpm", "ddim", "dpmpp_2m", "edm", "consistency", "flow")

DEFAULT_MODEL = "dp-t"
EXIT_USAGE = 2
EXIT_FAILURE = 1


class CLIError(ValidationError, ValueError):
    """Bad input on the command line: printed as one line, exit code 2.

    >>> main(["analyze", "--nfe", "0"])
    2
    """

    def __init__(self, message: str) -> None:
        self.field, self.expected, self.got = "command line", "valid options", message
        ValueError.__init__(self, message)


class _Parser(argparse.ArgumentParser):
    # argparse prints usage plus the message and exits; raise instead, so main() prints one
    # line and returns 2 (and tests can call main() in-process).
    def error(self, message: str) -> None:  # type: ignore[override]
        raise CLIError(message)


def _int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type`` accepting integers >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text}")
        return value

    return parse


def _float_above(minimum: float) -> Callable[[str], float]:
    """An argparse ``type`` accepting finite floats > ``minimum`` (``nan`` and ``inf`` are
    refused: argparse's ``float`` accepts both)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or value <= minimum:
            raise argparse.ArgumentTypeError(f"expected a finite number > {minimum}, got {text}")
        return value

    return parse


_positive_int = _int_at_least(1)
_nonneg_int = _int_at_least(0)
_positive_float = _float_above(0)


def _one_line(err: BaseException) -> str:
    lines = [ln.strip() for ln in str(err).strip().splitlines() if ln.strip()]
    return lines[0] if lines else type(err).__name__


# ---- models ---------------------------------------------------------------------------------
def discover_presets(
    errors: list[str] | None = None,
) -> dict[str, tuple[str, Callable[..., Any]]]:
    """Preset name -> (adapter name, factory), asking each registered adapter's ``presets()``
    (``Adapter.presets`` returns none by default; one whose presets fail to load is skipped
    and its error appended to ``errors``).

    >>> "dp-t" in discover_presets()
    True
    """
    from .adapter import available_adapters, get_adapter

    found: dict[str, tuple[str, Callable[..., Any]]] = {}
    for name in available_adapters():
        presets: dict[str, Callable[..., Any]] = {}
        try:
            presets = get_adapter(name).presets() or {}
        except Exception as err:  # noqa: BLE001 - a broken family must not break the rest
            if errors is not None:
                errors.append(f"adapter {name!r} presets failed: {_one_line(err)}")
        for key, factory in presets.items():
            found.setdefault(key, (name, factory))
    return found


def load_factory(target: str) -> Any:
    """Call ``package.module:factory`` and return what it returns.

    The current directory is put on the import path first (as ``python -m`` does), so a
    ``mymodel.py`` next to where the command runs imports as ``mymodel:factory``.

    >>> load_factory("nope")
    Traceback (most recent call last):
    ...
    policyprune.cli.CLIError: --model: expected 'package.module:factory', got 'nope'
    """
    mod_name, sep, attr = target.partition(":")
    if not sep or not mod_name or not attr:
        raise CLIError(f"--model: expected 'package.module:factory', got {target!r}")
    cwd = os.getcwd()
    if cwd not in sys.path:
        # The console script's sys.path[0] is its own bin/ directory, not the user's.
        sys.path.insert(0, cwd)
        importlib.invalidate_caches()
    try:
        module = importlib.import_module(mod_name)
    except Exception as err:  # noqa: BLE001 - any import failure is bad input here
        raise CLIError(f"--model {target}: cannot import {mod_name!r} ({_one_line(err)})") from None
    factory = module
    for part in attr.split("."):
        factory = getattr(factory, part, None)
        if factory is None:
            raise CLIError(f"--model {target}: module {mod_name!r} has no attribute {attr!r}")
    if not callable(factory):
        raise CLIError(f"--model {target}: {attr!r} is not callable")
    try:
        return factory()
    except Exception as err:  # noqa: BLE001 - the user's factory failing is bad input
        raise CLIError(
            f"--model {target}: the factory raised {type(err).__name__}: {_one_line(err)}"
        ) from None


FACTORY_RETURNS = (
    "an nn.Module, (nn.Module, adapter name), (nn.Module, policyprune.DenoiserInputs) or a "
    "PolicySpec"
)


def _flat(err: BaseException) -> str:
    # Every line of a message joined into one: the adapters' reasons must survive one-line output.
    return " ".join(ln.strip() for ln in str(err).strip().splitlines() if ln.strip())


def _unpack_factory(made: Any, factory: str) -> tuple[Any, Any, Any]:
    """``(module or PolicySpec, adapter name or None, example inputs or None)``."""
    from torch import nn

    from .adapter import Adapter, DenoiserInputs
    from .bench.spec import PolicySpec

    adapter = inputs = None
    if isinstance(made, tuple) and len(made) == 2 and isinstance(made[0], nn.Module):
        made, extra = made
        if isinstance(extra, (str, Adapter)):
            adapter = extra
        elif isinstance(extra, DenoiserInputs):
            inputs = extra
        else:
            raise CLIError(
                f"--model {factory}: the factory returned (module, {type(extra).__name__}); "
                f"expected {FACTORY_RETURNS}"
            )
    if not isinstance(made, (nn.Module, PolicySpec)):
        raise CLIError(
            f"--model {factory}: the factory returned {type(made).__name__}; expected "
            f"{FACTORY_RETURNS}"
        )
    return made, adapter, inputs


def _spec_of(module: Any, adapter: Any, inputs: Any, label: str, batch: int, **kw: Any) -> Any:
    """``PolicySpec.from_policy`` with the CLI's one-line errors."""
    from .adapter import get_adapter
    from .bench.spec import PolicySpec

    try:
        found = get_adapter(adapter or module)
    except (ValueError, TypeError) as err:  # "no adapter matches" + one reason per adapter
        raise CLIError(f"--model {label}: {_flat(err)}") from None
    try:
        return PolicySpec.from_policy(
            module, found, name=label, batch=batch, example_inputs=inputs, **kw
        )
    except ValidationError as err:
        if getattr(err, "field", None) != "example_inputs":
            raise
        raise CLIError(
            f"--model {label}: cannot infer the input shapes of {type(module).__name__} "
            f"(adapter {found.name!r}); make the factory return (module, "
            "policyprune.DenoiserInputs(sample, t, cond)) or "
            "PolicySpec.from_policy(module, example_inputs=...)"
        ) from None


def checkpoint_spec(path: str, batch: int) -> Any:
    """The spec of a trained policy's checkpoint file (a Diffusion Policy workspace ``.ckpt``,
    or any format a family registered, :mod:`policyprune.compress.sources`), sampled as its own
    schedule's DDPM teacher."""
    from dataclasses import replace

    from .compress.sources import read_policy
    from .sampling.registry import TEACHERS, build_sampler

    policy, schedule = read_policy(Path(path))
    spec = _spec_of(policy, None, None, Path(path).name, batch)
    kind = TEACHERS[spec.adapter.time_kind][0]
    sampler = build_sampler(spec.policy, spec.adapter, kind, schedule.num_steps, schedule)
    notes = [*spec.notes, f"schedule from {Path(path).name}"]
    return replace(spec, sampler=sampler, notes=notes, keep_schedule=True)


def is_saved_dir(model: str | None) -> bool:
    """True when ``MODEL`` names a directory (a model written by ``save_pruned``), not a preset.

    >>> is_saved_dir("dp-t"), is_saved_dir(".")
    (False, True)
    """
    return bool(model) and Path(model).is_dir()


def pruned_spec(directory: str, factory: str | None, batch: int) -> Any:
    """The spec of a model saved by ``save_pruned`` in ``directory``: ``factory`` builds the
    unpruned architecture, which ``load_pruned`` cuts and loads; without ``factory`` the
    directory must describe its model (``prune.json`` format 3, a bundled family).

    >>> pruned_spec(".", None, 1)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    policyprune.cli.CLIError: MODEL .: expected a directory written by save_pruned ...
    """
    from torch import nn

    from .prune.storage import load_pruned

    src = Path(directory)
    if not (src / "prune.json").is_file():
        raise CLIError(
            f"MODEL {directory}: expected a directory written by save_pruned (prune.json and "
            "model.safetensors), found no prune.json"
        )
    label = f"{src.name or directory} (pruned)"
    if not factory:
        if saved_meta(directory).model is None:
            raise CLIError(
                f"MODEL {directory}: a saved pruned model needs its unpruned architecture: pass "
                "--model package.module:factory (a factory building the unpruned model; this "
                "prune.json records no constructor arguments)"
            )
        try:
            base, result = load_pruned(src)
        except ValidationError:
            raise
        except (ValueError, TypeError) as err:
            raise CLIError(f"MODEL {directory}: {_flat(err)}") from None
        return _spec_of(base, None, None, label, batch, notes=[_kept_note(directory, result)])
    made, adapter, inputs = _unpack_factory(load_factory(factory), factory)
    base = made if isinstance(made, nn.Module) else made.policy
    try:
        _, result = load_pruned(base, src)
    except ValidationError:
        raise
    except (ValueError, TypeError) as err:
        raise CLIError(f"MODEL {directory}: {_flat(err)}") from None
    note = _kept_note(directory, result)
    if not isinstance(made, nn.Module):  # a PolicySpec: its sampler holds the cut policy
        made.name, made.batch, made.notes = label, batch, [*made.notes, note]
        return made
    return _spec_of(base, adapter, inputs, label, batch, notes=[note])


def _kept_note(directory: str, result: Any) -> str:
    kept = ", ".join(f"{g}: {k}" for g, k in result.kept.items())
    return f"pruned model from {directory}: kept {kept}"


def saved_meta(directory: str) -> Any:
    """:func:`policyprune.read_prune_meta` of a saved directory, with the CLI's one-line
    errors.

    >>> saved_meta(".")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    policyprune.errors.CorruptArtifact: ...model.safetensors: expected file 'model.safetensors', ...
    """
    from .prune.storage import read_prune_meta

    try:
        return read_prune_meta(directory)
    except ValidationError:
        raise
    except (ValueError, TypeError) as err:
        raise CLIError(f"MODEL {directory}: {_flat(err)}") from None


def resolve_spec(model: str | None, factory: str | None, batch: int) -> Any:
    """A :class:`PolicySpec` from a preset name, a ``--model`` factory, or a directory
    written by ``save_pruned`` (with ``--model`` building the unpruned architecture, unless
    the directory describes its model).

    >>> resolve_spec("dp-t-lowdim", None, batch=1).network_calls
    100
    """
    from torch import nn

    if is_saved_dir(model):
        return pruned_spec(str(model), factory, batch)
    if model and Path(model).is_file():
        return checkpoint_spec(str(model), batch)
    if model and factory:
        raise CLIError(
            "give either a preset MODEL or --model package.module:factory, not both "
            "(both only when MODEL is a directory written by save_pruned)"
        )
    if factory:
        made, adapter, inputs = _unpack_factory(load_factory(factory), factory)
        if not isinstance(made, nn.Module):  # a PolicySpec
            made.batch = batch
            return made
        return _spec_of(made, adapter, inputs, factory, batch)
    name = model or DEFAULT_MODEL
    errors: list[str] = []
    presets = discover_presets(errors)
    if name not in presets:
        known = ", ".join(sorted(presets)) or "none registered"
        extra = f" ({'; '.join(errors)})" if errors else ""
        raise CLIError(
            f"unknown model {name!r}: presets are {known}; or pass --model "
            f"package.module:factory, or a directory written by save_pruned{extra}"
        )
    return presets[name][1](batch=batch)


def _check_what_if(scheme: str | None, score: str) -> None:
    """Check ``--scheme`` / ``--score`` before any model is built."""
    from .prune.scheme import parse_runs
    from .prune.scoring import METHODS

    if scheme is not None:
        try:
            parse_runs(scheme)
        except (ValueError, TypeError) as err:
            raise CLIError(f"--scheme: {_one_line(err)}") from None
    if score not in METHODS:
        raise CLIError(f"--score: expected one of {list(METHODS)}, got {score!r}")


def _what_if(
    spec: Any, scheme: str | None, score: str, sampler: str | None, nfe: int | None
) -> Any:
    # The flags are checked up front; what is left here is whether they fit this model
    # (a scheme that does not tile its blocks, a sampler its schedule lacks): input errors too.
    try:
        if scheme:
            spec = spec.pruned(scheme, method=score)
        if sampler or nfe:
            spec = spec.with_sampler(sampler or "consistency", nfe)
    except ValidationError:
        raise
    except (ValueError, TypeError) as err:
        flags = " ".join(
            f"{k} {v}"
            for k, v in (("--scheme", scheme), ("--sampler", sampler), ("--nfe", nfe))
            if v is not None
        )
        raise CLIError(f"{flags}: {_one_line(err)}") from None
    return spec


def _model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "model",
        nargs="?",
        metavar="MODEL",
        help=f"a preset name (default {DEFAULT_MODEL}; see --list-models), a directory "
        "written by save_pruned (give --model to build its unpruned architecture when its "
        "prune.json does not describe it), or a trained policy's checkpoint file (a Diffusion "
        "Policy workspace .ckpt)",
    )
    p.add_argument(
        "--model",
        dest="factory",
        metavar="PKG.MODULE:FACTORY",
        help=f"a factory returning {FACTORY_RETURNS}; the current directory is importable",
    )
    p.add_argument("--scheme", help="what-if depth: keep N of each M blocks, e.g. 2:8")
    p.add_argument(
        "--score",
        default="svd",
        help="block selection for --scheme: svd (default), magnitude, random, first",
    )
    p.add_argument(
        "--sampler",
        choices=SAMPLER_KINDS,
        help="sampler (default: the preset's teacher; consistency when --nfe is given)",
    )
    p.add_argument("--nfe", type=_positive_int, help="network evaluations per action chunk")
    p.add_argument("--batch", type=_positive_int, default=1, help="batch size (default 1)")


def _check_out(path: str | None, flag: str, suffix: str | None = None) -> None:
    if path is None:
        return
    from .atomic import check_output_path

    try:  # a missing directory is created when the file is written
        out = check_output_path(path, flag)
    except ValueError as err:
        raise CLIError(str(err)) from None
    if suffix and out.suffix.lower() != suffix:
        raise CLIError(f"{flag} {path}: expected a {suffix} file")


# ---- analyze --------------------------------------------------------------------------------
def add_analyze(sub: Any) -> None:
    """Register ``policyprune analyze``.

    >>> "analyze" in build_parser().format_help()
    True
    """
    p = sub.add_parser(
        "analyze",
        help="params, GFLOPs and per-backend latency (the paper's Table 1 layout)",
        description="Params, GFLOPs (2 x MACs) and latency per component and backend.",
    )
    _model_args(p)
    p.add_argument(
        "--backend",
        default="torch,onnxruntime,coreml",
        help="comma-separated: torch, onnxruntime, coreml, executorch (default: the first "
        "three; executorch needs the extra: pip install 'policyprune[executorch]'), each "
        "optionally with :precision, one column each: onnxruntime:fp16, onnxruntime:int8-dynamic, "
        "onnxruntime:int8-static, coreml:fp32, executorch:int8",
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="original vs --scheme/--nfe compressed, measured in the same run",
    )
    p.add_argument(
        "--threads",
        type=_positive_int,
        default=1,
        help="intra-op threads for torch and onnxruntime (default 1)",
    )
    p.add_argument("--warmup", type=_nonneg_int, default=2, help="untimed calls (default 2)")
    p.add_argument(
        "--repeats", type=_positive_int, default=10, help="max timed calls per graph (default 10)"
    )
    p.add_argument(
        "--budget",
        type=_positive_float,
        default=3.0,
        help="seconds after which a graph's timing stops early (min 3 calls)",
    )
    p.add_argument(
        "--max-graph-nfe",
        type=_nonneg_int,
        default=8,
        help="largest NFE whose whole sampler is exported unrolled for onnxruntime/coreml/"
        "executorch",
    )
    p.add_argument(
        "--loop",
        choices=["auto", "on", "off"],
        default="auto",
        help="onnxruntime's whole sampler as an ONNX Loop over one step graph: auto (default: "
        "above --max-graph-nfe, where the sampler has a loop form), on, off",
    )
    p.add_argument("--json", metavar="PATH", help="write the result (analysis.schema.json)")
    p.add_argument("--plot", metavar="PATH.png", help="stacked latency bars per backend")
    p.add_argument("--list-models", action="store_true", help="list the presets and exit")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run_analyze)


def run_analyze(args: argparse.Namespace) -> int:
    """``policyprune analyze``: measure, print the tables, write JSON / plot. Flags are
    checked before any model is built:

    >>> run_analyze(build_parser().parse_args(["analyze", "--compare"]))
    Traceback (most recent call last):
    ...
    policyprune.cli.CLIError: --compare needs a compressed variant: give --scheme and/or --nfe
    """
    from rich.console import Console

    from .bench.analysis import analyze, compare
    from .bench.latency import parse_backends
    from .bench.report import tables, write_json, write_plot

    if args.list_models:
        for name, (adapter, _) in sorted(discover_presets().items()):
            print(f"{name}\t(adapter {adapter})")
        return 0
    try:
        backends = parse_backends(args.backend)
    except ValueError as err:
        raise CLIError(str(err)) from None
    _check_what_if(args.scheme, args.score)
    _check_out(args.json, "--json path")
    _check_out(args.plot, "--plot path", ".png")
    if args.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise CLIError("--plot needs matplotlib: pip install 'policyprune[plot]'") from None
    if args.compare and not (args.scheme or args.nfe or args.sampler):
        raise CLIError("--compare needs a compressed variant: give --scheme and/or --nfe")
    err = Console(stderr=True)
    progress = (lambda msg: None) if args.quiet else (lambda msg: err.print(f"[dim]{msg}[/dim]"))
    spec = resolve_spec(args.model, args.factory, args.batch)
    meta = saved_meta(str(args.model)) if is_saved_dir(args.model) else None
    if meta is not None and (meta.schedule is not None or meta.sampler is not None):
        # what the directory describes is what is measured; --sampler / --nfe are what-ifs on it
        spec = _saved_sampler(spec, meta, None, None)
    kwargs = {
        "backends": backends,
        "warmup": args.warmup,
        "repeats": args.repeats,
        "budget_s": args.budget,
        "threads": args.threads,
        "max_graph_nfe": args.max_graph_nfe,
        "loop": {"auto": None, "on": True, "off": False}[args.loop],
        "progress": progress,
    }
    if args.compare:
        result: Any = compare(
            spec, _what_if(spec, args.scheme, args.score, args.sampler, args.nfe), **kwargs
        )
    else:
        result = analyze(_what_if(spec, args.scheme, args.score, args.sampler, args.nfe), **kwargs)
    Console().print(*tables(result))
    if args.json:
        print(f"wrote {write_json(result, args.json)}")
    if args.plot:
        print(f"wrote {write_plot(result, args.plot)}")
    return 0


# ---- export ---------------------------------------------------------------------------------
def add_export(sub: Any) -> None:
    """Register ``policyprune export``.

    >>> "export" in build_parser().format_help()
    True
    """
    p = sub.add_parser(
        "export",
        help="the whole sampler as one ONNX / Core ML graph",
        description="Export the whole K-step sampler, parity-checked vs torch.",
    )
    _model_args(p)
    p.add_argument("--format", choices=("onnx", "coreml"), default="onnx")
    p.add_argument("--out", required=True, metavar="PATH", help=".onnx file or .mlpackage")
    p.add_argument(
        "--precision",
        # policyprune.deploy.coreml.PRECISIONS, spelled out: building the parser imports no torch
        choices=("fp16", "fp32", "int8", "palettize-6", "palettize-4"),
        help="Core ML precision (default fp16; int8 / palettize-N: fp16 compute with compressed "
        "weights); ONNX is fp32",
    )
    p.add_argument("--draws", type=_positive_int, default=4, help="parity draws (default 4)")
    p.add_argument(
        "--loop",
        action="store_true",
        help="ONNX: the steps as an ONNX Loop over one step graph (export time and size do not "
        "grow with the NFE; a 100-step teacher exports in seconds) instead of unrolled",
    )
    p.set_defaults(func=run_export)


def run_export(args: argparse.Namespace) -> int:
    """``policyprune export``: write the graph, print its spec and parity. The output path
    is checked before any model is built:

    >>> run_export(build_parser().parse_args(["export", "--out", "dp.mlpackage"]))
    Traceback (most recent call last):
    ...
    policyprune.cli.CLIError: --out path dp.mlpackage: expected a .onnx file
    """
    from .deploy.api import SUFFIX, export

    _check_out(args.out, "--out path", SUFFIX[args.format])
    _check_what_if(args.scheme, args.score)
    spec = resolve_spec(args.model, args.factory, args.batch)
    meta = saved_meta(str(args.model)) if is_saved_dir(args.model) else None
    if meta is not None and (meta.schedule is not None or meta.sampler is not None):
        # the saved sampler settings and schedule, --sampler / --nfe taking precedence
        spec = _saved_sampler(
            _what_if(spec, args.scheme, args.score, None, None), meta, args.sampler, args.nfe
        )
    else:
        spec = _what_if(spec, args.scheme, args.score, args.sampler, args.nfe)
    result = export(
        spec.sampler,
        args.out,
        args.format,
        cond=spec.condition(),
        precision=args.precision,
        batch=args.batch,
        parity_draws=args.draws,
        loop=args.loop,
    )
    info = result.spec.to_json()
    ops = ", ".join(f"{k} {v}" for k, v in list(info["ops"].items())[:8])
    print(
        f"wrote {result.path} ({info['size_bytes'] / 1e6:.1f} MB, {info['precision']}, "
        f"NFE {result.nfe}, {result.seconds:.0f} s)"
    )
    print(f"  {baked_sampler_line(spec.sampler)}")
    print(f"  schedule: {baked_schedule_line(spec.sampler.schedule, meta)}")
    for t in info["inputs"] + info["outputs"]:
        print(f"  {t['name']}: {t['dtype']} {t['shape']}")
    print(f"  ops: {ops}")
    if result.parity is not None:
        print(
            f"  parity: max abs err {result.parity.max_abs_err:.3g} over "
            f"{result.parity.draws} draws (batches {list(result.parity.batches)})"
        )
    else:
        print(f"  {result.note}")
    return 0


def _saved_sampler(spec: Any, meta: Any, kind: str | None, nfe: int | None) -> Any:
    """``spec`` with the sampler a saved directory describes (its schedule, its sampler kind,
    NFE and options); ``kind`` / ``nfe`` given on the command line replace the saved ones
    (the saved options then apply only when the kind is the saved one)."""
    from dataclasses import replace

    from .sampling.registry import build_sampler

    saved = dict(meta.sampler or {})
    saved_kind = saved.pop("kind", None)
    saved_nfe = saved.pop("nfe", None)
    kind = kind or saved_kind or ("consistency" if nfe else None)
    same = kind == saved_kind
    options = saved if same else {}
    try:
        smp = build_sampler(
            spec.policy,
            spec.adapter,
            kind,
            nfe or (saved_nfe if same else None),
            meta.schedule,
            **options,
        )
    except ValidationError:
        raise
    except (ValueError, TypeError) as err:
        raise CLIError(f"the sampler saved with the model: {_one_line(err)}") from None
    return replace(spec, sampler=smp, notes=list(spec.notes))


def baked_sampler_line(sampler: Any) -> str:
    """What an export bakes in: the sampler class, its NFE, skip and grid positions.

    >>> from policyprune.adapters.dpt import TransformerForDiffusion, DPTAdapter
    >>> from policyprune.sampling.registry import build_sampler
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> baked_sampler_line(build_sampler(m, DPTAdapter(), "consistency", 2, skip=10))
    'sampler: ConsistencySampler, NFE 2, skip 10, positions [100, 50]'
    """
    skip = getattr(sampler, "skip", 1)  # the ODE / DDPM samplers walk the full grid
    positions = getattr(sampler, "positions", None)
    where = f", positions {list(positions)}" if positions is not None else ""
    return f"sampler: {type(sampler).__name__}, NFE {sampler.nfe}, skip {skip}{where}"


def baked_schedule_line(schedule: Any, meta: Any) -> str:
    """The schedule an export bakes in and where it came from: ``meta`` is the saved
    directory's :class:`~policyprune.prune.storage.PruneMeta` (``None``: not a saved directory).

    >>> from policyprune.sampling.schedules import DiscreteSchedule
    >>> from policyprune.prune.storage import PruneMeta
    >>> from policyprune import PruneResult
    >>> r = PruneResult("dpt", "1:2", {"decoder": [0]}, {"decoder": 2})
    >>> baked_schedule_line(DiscreteSchedule.make(100), PruneMeta(r, None, None, None))
    'default 100-step squaredcos schedule (not saved with the model)'
    """
    if meta is None:
        return repr(schedule)
    if meta.schedule is not None:
        return f"{schedule!r} (saved with the model)"
    default = {"discrete": "squaredcos", "sigma": "exponential EDM"}.get(schedule.kind)
    what = f"{schedule.num_steps}-step {default}" if default else repr(schedule)
    return f"default {what} schedule (not saved with the model)"


# ---- plan -----------------------------------------------------------------------------------
PLAN_SCHEMES = ("8:8", "6:8", "4:8", "2:8")
PLAN_NFES = (1, 2, 4, 10, 100)


def add_plan(sub: Any) -> None:
    """Register ``policyprune plan``.

    >>> build_parser().parse_args(["plan", "--budget-ms", "2", "--nfes", "1", "4"]).nfes
    [1, 4]
    """
    p = sub.add_parser(
        "plan",
        help="the N:M scheme x NFE that fits a latency budget (Pareto front, choice)",
        description="Measure (or read) latency per N:M scheme x NFE (x precision) on one "
        "backend; print the Pareto front and the configuration to deploy within --budget-ms.",
    )
    p.add_argument(
        "model",
        nargs="?",
        metavar="MODEL",
        help=f"a preset name (default {DEFAULT_MODEL}), a directory written by save_pruned, or "
        "a trained policy's checkpoint file; not with --measurement",
    )
    p.add_argument(
        "--model",
        dest="factory",
        metavar="PKG.MODULE:FACTORY",
        help=f"a factory returning {FACTORY_RETURNS}; the current directory is importable",
    )
    p.add_argument(
        "--budget-ms",
        type=_positive_float,
        metavar="MS",
        help="latency budget per action chunk (median ms); without it: table and front only",
    )
    p.add_argument(
        "--backend",
        help="one of torch, onnxruntime, coreml, executorch (default onnxruntime when measuring)",
    )
    p.add_argument(
        "--schemes",
        nargs="+",
        metavar="N:M",
        help=f"depth schemes (default when measuring: {' '.join(PLAN_SCHEMES)}); N == M is the "
        "unpruned model",
    )
    p.add_argument(
        "--nfes",
        nargs="+",
        type=_positive_int,
        metavar="K",
        help=f"network evaluations per chunk (default when measuring: "
        f"{' '.join(map(str, PLAN_NFES))})",
    )
    p.add_argument(
        "--precisions",
        nargs="+",
        metavar="P",
        help="precisions to time (default: the backend's, fp32 for torch / onnxruntime); "
        "onnxruntime: fp32 fp16 int8-dynamic int8-static; executorch: fp32 int8",
    )
    p.add_argument(
        "--sampler",
        choices=SAMPLER_KINDS,
        default="consistency",
        help="the sampler run at each NFE (default consistency)",
    )
    p.add_argument(
        "--score", default="svd", help="block selection: svd (default), magnitude, random, first"
    )
    p.add_argument("--batch", type=_positive_int, default=1, help="batch size (default 1)")
    p.add_argument(
        "--threads",
        type=_positive_int,
        default=1,
        help="intra-op threads for torch and onnxruntime (default 1)",
    )
    p.add_argument("--warmup", type=_nonneg_int, default=1, help="untimed calls (default 1)")
    p.add_argument(
        "--repeats", type=_positive_int, default=5, help="max timed calls per graph (default 5)"
    )
    p.add_argument(
        "--time-per-graph",
        type=_positive_float,
        default=1.0,
        metavar="SECONDS",
        help="seconds after which a graph's timing stops early (min 3 calls; default 1)",
    )
    p.add_argument(
        "--max-graph-nfe",
        type=_nonneg_int,
        default=0,
        help="largest NFE whose whole sampler is exported and timed as one graph "
        "(default 0: denoiser per call x NFE, one export per scheme)",
    )
    p.add_argument(
        "--measurement", metavar="FILE", help="read a saved latency table instead of measuring"
    )
    p.add_argument(
        "--quality",
        metavar="FILE",
        help="JSON of retention by cell (rows with scheme, nfe, retention), e.g. "
        "benchmarks/pusht/results/pusht_table2.json",
    )
    p.add_argument("--json", metavar="OUT", help="write the table and the plan (re-readable)")
    p.add_argument("--plot", metavar="OUT.png", help="latency vs quality / GFLOPs, front, budget")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run_plan)


def _plan_schemes(schemes: Sequence[str] | None) -> list[str] | None:
    from .bench.plan import normalize_scheme

    if schemes is None:
        return None
    try:
        return list(dict.fromkeys(normalize_scheme(s) for s in schemes))
    except ValidationError as err:
        raise CLIError(f"--schemes: {_one_line(err)}") from None


def _select(table: Any, args: argparse.Namespace, schemes: list[str] | None) -> list[Any]:
    """The rows of a read table for --backend / --schemes / --nfes / --precisions; whatever is
    asked for must be in the file."""
    where = f"--measurement {args.measurement}"
    backends = table.backends()
    if args.backend is None and len(backends) > 1:
        raise CLIError(f"{where} has rows for {', '.join(backends)}: pass --backend")
    backend = args.backend or backends[0]
    rows = [r for r in table.rows if r.backend == backend]
    if not rows:
        raise CLIError(f"{where}: no rows for backend {backend} (it has {', '.join(backends)})")
    for flag, wanted, attr in (
        ("--schemes", schemes, "scheme"),
        ("--nfes", args.nfes, "nfe"),
        ("--precisions", args.precisions, "precision"),
    ):
        if wanted is None:
            continue
        have = list(dict.fromkeys(getattr(r, attr) for r in rows))
        missing = [w for w in wanted if w not in have]
        if missing:
            raise CLIError(
                f"{flag} {' '.join(map(str, missing))}: not in {args.measurement} "
                f"(it has {' '.join(map(str, have))})"
            )
        rows = [r for r in rows if getattr(r, attr) in wanted]
    return rows


def run_plan(args: argparse.Namespace) -> int:
    """``policyprune plan``: measure or read the latency table, print it with the Pareto front
    and the choice for ``--budget-ms``; exit code 1 when no configuration meets the budget.
    Flags are checked before any model is built:

    >>> run_plan(build_parser().parse_args(["plan", "--schemes", "9:8"]))
    Traceback (most recent call last):
    ...
    policyprune.cli.CLIError: --schemes: scheme: expected an 'N:M' scheme, e.g. '4:8', got '9:8' (scheme '9:8': N must be <= M, got N=9, M=8)
    """
    from rich.console import Console

    from .bench.latency import BACKENDS, parse_backends
    from .bench.plan import (
        LatencyTable,
        MeasurementFailed,
        choose,
        default_keys,
        measure,
        pareto_front,
        plan_document,
        plan_tables,
        read_quality,
        with_quality,
        write_plot,
    )
    from .prune.scoring import METHODS

    if args.backend is not None:
        try:
            names = parse_backends(args.backend)
        except ValueError as err:
            raise CLIError(str(err)) from None
        if len(names) != 1:
            raise CLIError(f"--backend: expected one backend, got {args.backend!r}")
        if ":" in names[0]:
            raise CLIError(
                f"--backend {args.backend}: give the backend's name only and the precisions "
                "with --precisions (e.g. --backend onnxruntime --precisions fp32 int8-dynamic)"
            )
        args.backend = names[0]
    schemes = _plan_schemes(args.schemes)
    if args.score not in METHODS:
        raise CLIError(f"--score: expected one of {list(METHODS)}, got {args.score!r}")
    _check_out(args.json, "--json path")
    _check_out(args.plot, "--plot path", ".png")
    if args.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise CLIError("--plot needs matplotlib: pip install 'policyprune[plot]'") from None
    if args.measurement and (args.model or args.factory):
        raise CLIError(
            "--measurement reads a saved table: give no MODEL / --model (the table names its model)"
        )
    quality = read_quality(args.quality) if args.quality else None  # before any timing
    if args.measurement:
        table = LatencyTable.load(args.measurement)
        rows = _select(table, args, schemes)
    else:
        backend = args.backend or "onnxruntime"
        reason = BACKENDS[backend](threads=args.threads).unavailable_reason()
        if reason:
            raise CLIError(f"--backend {backend}: {reason}")
        allowed = list(BACKENDS[backend].precisions)
        bad = [p for p in args.precisions or [] if p not in allowed]
        if bad:
            raise CLIError(
                f"--precisions {' '.join(args.precisions)}: {backend} runs in {allowed} "
                f"(got {', '.join(bad)})"
            )
        err = Console(stderr=True)
        progress = (
            (lambda msg: None) if args.quiet else (lambda msg: err.print(f"[dim]{msg}[/dim]"))
        )
        spec = resolve_spec(args.model, args.factory, args.batch)
        try:
            table = measure(
                spec,
                schemes or list(PLAN_SCHEMES),
                args.nfes or list(PLAN_NFES),
                backend,
                threads=args.threads,
                precisions=args.precisions,
                sampler=args.sampler,
                score=args.score,
                warmup=args.warmup,
                repeats=args.repeats,
                budget_s=args.time_per_graph,
                max_graph_nfe=args.max_graph_nfe,
                progress=progress,
            )
        except MeasurementFailed as failed:
            print(f"policyprune: error: {_one_line(failed)}", file=sys.stderr)
            return EXIT_FAILURE
        rows = table.rows
    if quality is not None:
        rows = with_quality(rows, quality)
    keys = default_keys(rows)
    front = pareto_front(rows, keys)
    choice = choose(rows, args.budget_ms) if args.budget_ms is not None else None
    out = Console()
    if not out.is_terminal:  # piped / captured: room for every column instead of 80
        out = Console(width=150)
    out.print(*plan_tables(rows, table, front, choice))
    if choice is not None:
        print(choice.message())
    if args.json:
        doc = plan_document(table, rows, front, keys, choice, args.quality)
        print(f"wrote {table.save(args.json, doc)}")
    if args.plot:
        print(f"wrote {write_plot(rows, args.plot, front, choice)}")
    return EXIT_FAILURE if choice is not None and not choice.fits else 0


# ---- entry point ----------------------------------------------------------------------------
def add_compress(sub: Any) -> None:
    """Register ``policyprune compress`` (:mod:`policyprune.compress.command`)."""
    from .compress.command import add_compress as add

    add(sub)


SUBCOMMANDS: tuple[Callable[[Any], None], ...] = (
    add_analyze,
    add_export,
    add_compress,
    add_plan,
)


def build_parser() -> argparse.ArgumentParser:
    """The ``policyprune`` parser with every subcommand registered.

    >>> build_parser().parse_args(["analyze", "--nfe", "4"]).nfe
    4
    """
    parser = _Parser(
        prog="policyprune",
        description="Depth pruning, step distillation and latency analysis of "
        "diffusion policies (LightDP).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (see the module docstring: 0 ok, 2 bad input, 1 a
    failed operation or a bug, with its traceback).

    >>> main(["analyze", "--budget", "nan"])
    2
    """
    from .deploy.onnx import ExportError
    from .deploy.parity import ParityError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return EXIT_USAGE
        return int(args.func(args) or 0)
    except (ValidationError, FileNotFoundError) as err:
        print(f"policyprune: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except (ExportError, ParityError, WriteFailed) as err:
        print(f"policyprune: error: {_one_line(err)}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print("policyprune: interrupted", file=sys.stderr)
        return 130
    except Exception:  # noqa: BLE001 - anything else is a bug: show it as one
        traceback.print_exc()
        print(
            "policyprune: internal error (a bug, not bad input): please report the traceback",
            file=sys.stderr,
        )
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
