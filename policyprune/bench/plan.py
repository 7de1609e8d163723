"""``policyprune plan``: which N:M scheme x NFE (x precision) fits a latency budget.

A :class:`LatencyTable` holds one :class:`PlanRow` per configuration measured on one backend:
scheme, depth, NFE, precision, the median latency per action chunk (p90 / min when known),
params and GFLOPs. The functions on it are pure:

* :func:`pareto_front` -- the configurations no other one beats on every key (default: latency
  vs expected quality when a quality table is attached, else latency vs depth, NFE and
  precision: the "size" of the configuration);
* :func:`choose` -- the configuration to deploy under ``budget_ms`` (the rule is in its
  docstring); a budget no configuration meets names the fastest one and its latency;
* :func:`read_quality` / :func:`with_quality` -- a JSON file of measured quality (e.g. Push-T
  retention by cell) mapped to ``(scheme, NFE) -> best retention`` and attached to rows.

:func:`measure` builds the table with :func:`policyprune.bench.analyze` (the code path of
``policyprune analyze --scheme --nfe``); :meth:`LatencyTable.save` / :meth:`LatencyTable.load`
keep it as JSON (format ``policyprune.latency-table/1``), so a plan can be redone without
timing anything.

Example:
    >>> rows = [PlanRow("8:8", 8, 1, "fp32", "onnxruntime", 1.2),
    ...         PlanRow("8:8", 8, 4, "fp32", "onnxruntime", 4.1),
    ...         PlanRow("4:8", 4, 4, "fp32", "onnxruntime", 2.2),
    ...         PlanRow("4:8", 4, 1, "fp32", "onnxruntime", 1.3)]  # slower than 8:8 x 1
    >>> [r.label for r in pareto_front(rows)]
    ['8:8 x NFE 1', '4:8 x NFE 4', '8:8 x NFE 4']
    >>> choose(rows, budget_ms=3).row.label  # no quality table: the least compressed that fits
    '8:8 x NFE 1'
    >>> q = {("4:8", 4): Quality(0.87, "traj4"), ("full", 1): Quality(0.3, "cm1")}
    >>> choose(with_quality(rows, q), budget_ms=3).row.label  # the best retention that fits
    '4:8 x NFE 4'
    >>> print(choose(rows, budget_ms=1).message())
    no configuration meets the 1 ms budget on onnxruntime: the fastest is 8:8 x NFE 1 (fp32) at 1.2 ms
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from ..errors import InvalidValue, ValidationError, is_int, is_real

FORMAT = "policyprune.latency-table/1"
#: bits per weight, used to rank precisions (more bits: less compressed)
PRECISION_BITS = {
    "fp32": 32,
    "fp16": 16,
    "bf16": 16,
    "int8": 8,
    "int8-dynamic": 8,
    "int8-static": 8,
    "palettize-6": 6,
    "palettize-4": 4,
}
#: pareto keys and whether larger is better
KEY_LARGER_IS_BETTER = {
    "latency_ms": False,
    "p90_ms": False,
    "min_ms": False,
    "quality": True,
    "depth": True,
    "nfe": True,
    "precision": True,
    "params": True,
    "gflops": True,
}
UNPRUNED = "full"  # scheme_key of every N:M with N == M (and of a quality row with no scheme)
Progress = Callable[[str], None]


def _ms(x: float) -> str:
    return f"{x:.3g}" if x < 1000 else f"{x:,.0f}"


# ---- rows and tables ------------------------------------------------------------------------
@dataclass(frozen=True)
class PlanRow:
    """One configuration on one backend: latency per action chunk (median ms; ``p90_ms`` and
    ``min_ms`` are sums of the parts' p90 / min when known), params, GFLOPs per chunk (2 x
    MACs), what the total sums (``basis``), the number of timed calls behind it, and the
    expected quality attached by :func:`with_quality`.

    >>> PlanRow("2:8", 2, 4, "fp32", "onnxruntime", 1.1).label
    '2:8 x NFE 4'
    """

    scheme: str
    depth: int
    nfe: int
    precision: str
    backend: str
    latency_ms: float
    p90_ms: float | None = None
    min_ms: float | None = None
    params: int | None = None
    gflops: float | None = None
    basis: str | None = None
    timed_calls: int | None = None
    quality: float | None = None
    quality_source: str | None = None

    @property
    def label(self) -> str:
        """``"4:8 x NFE 4"`` (the precision is a column of its own)."""
        return f"{self.scheme} x NFE {self.nfe}"

    @property
    def key(self) -> tuple[str, int, str, str]:
        """What identifies the row in a table: scheme, NFE, precision, backend."""
        return (self.scheme, self.nfe, self.precision, self.backend)

    def value(self, key: str) -> float | None:
        """The number :func:`pareto_front` compares for ``key`` (precision: its bits)."""
        if key == "precision":
            return PRECISION_BITS.get(self.precision)
        return getattr(self, key)

    def to_json(self) -> dict[str, Any]:
        """Plain data; optional fields that are unset are left out."""
        required = {"scheme", "depth", "nfe", "precision", "backend", "latency_ms"}
        return {
            k: (round(v, 6) if isinstance(v, float) else v)
            for k, v in asdict(self).items()
            if k in required or v is not None
        }


ROW_FIELDS = tuple(f.name for f in fields(PlanRow))
REQUIRED_FIELDS = ROW_FIELDS[:6]
TABLE_FIELDS = ("format", "model", "rows", "settings", "machine", "notes", "plan")


@dataclass
class LatencyTable:
    """Rows of one model, plus how they were measured (``settings``, ``machine``, ``notes``).

    >>> t = LatencyTable([PlanRow("8:8", 8, 1, "fp32", "torch", 2.0)], model="m")
    >>> LatencyTable.from_json(t.to_json()).rows == t.rows
    True
    """

    rows: list[PlanRow]
    model: str = ""
    settings: dict[str, Any] = field(default_factory=dict)
    machine: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def backends(self) -> list[str]:
        """The backends the rows were measured on, in order of appearance."""
        return list(dict.fromkeys(r.backend for r in self.rows))

    def to_json(self) -> dict[str, Any]:
        """The document :meth:`from_json` reads (format :data:`FORMAT`)."""
        return {
            "format": FORMAT,
            "model": self.model,
            "rows": [r.to_json() for r in self.rows],
            "settings": dict(self.settings),
            "machine": dict(self.machine),
            "notes": list(self.notes),
        }

    @classmethod
    def from_json(cls, doc: Any, where: str = "") -> LatencyTable:
        """Check and read a document; bad input raises :class:`~policyprune.errors.InvalidValue`
        naming the field (prefixed by ``where``, e.g. the file name), what was expected and
        what was received.

        >>> LatencyTable.from_json({"format": FORMAT, "rows": [{"scheme": "4:8", "depth": 4,
        ...     "nfe": 1, "precision": "fp32", "backend": "torch", "latency_ms": -1}]})
        Traceback (most recent call last):
        ...
        policyprune.errors.InvalidValue: rows[0].latency_ms: expected a finite number > 0, got -1
        """
        if not isinstance(doc, Mapping):
            raise InvalidValue(f"{where}document", "a JSON object", type(doc).__name__)
        if doc.get("format") != FORMAT:
            raise InvalidValue(f"{where}format", repr(FORMAT), repr(doc.get("format")))
        unknown = sorted(set(doc) - set(TABLE_FIELDS))
        if unknown:
            raise InvalidValue(f"{where}document", f"only the fields {list(TABLE_FIELDS)}", unknown)
        raw = doc.get("rows")
        if not isinstance(raw, list) or not raw:
            raise InvalidValue(f"{where}rows", "a non-empty list of rows", _shown(raw))
        rows = [_row_from_json(r, f"{where}rows[{i}]") for i, r in enumerate(raw)]
        seen: dict[tuple, int] = {}
        for i, r in enumerate(rows):
            if r.key in seen:
                raise InvalidValue(
                    f"{where}rows[{i}]",
                    "one row per scheme, NFE, precision and backend",
                    f"a second {r.label} ({r.precision}, {r.backend}) after rows[{seen[r.key]}]",
                )
            seen[r.key] = i
        model = doc.get("model", "")
        if not isinstance(model, str):
            raise InvalidValue(f"{where}model", "a string", _shown(model))
        parts = {}
        for name, kind in (("settings", dict), ("machine", dict), ("notes", list)):
            value = doc.get(name, kind())
            if not isinstance(value, kind):
                raise InvalidValue(f"{where}{name}", f"a JSON {kind.__name__}", _shown(value))
            parts[name] = value
        return cls(rows, model, **parts)

    def save(self, path: str | os.PathLike, plan: Mapping[str, Any] | None = None) -> Path:
        """Write the table (and a ``plan`` section, ignored when read back) atomically.

        >>> import tempfile
        >>> t = LatencyTable([PlanRow("8:8", 8, 1, "fp32", "torch", 2.0)])
        >>> LatencyTable.load(t.save(tempfile.mkdtemp() + "/t.json")).rows == t.rows
        True
        """
        from ..atomic import atomic_path

        doc = self.to_json()
        if plan is not None:
            doc["plan"] = dict(plan)
        with atomic_path(path, "--json path") as tmp:
            tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> LatencyTable:
        """Read a table written by :meth:`save` (or by hand in the same format).

        >>> LatencyTable.load("no-such-table.json")
        Traceback (most recent call last):
        ...
        FileNotFoundError: no-such-table.json: no such latency table
        """
        return cls.from_json(_read_json(path, "latency table"), f"{path}: ")


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _read_json(path: str | os.PathLike, what: str) -> Any:
    src = Path(path)
    if not src.is_file():
        raise FileNotFoundError(f"{path}: no such {what}")
    try:
        return json.loads(src.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InvalidValue(str(path), f"a JSON {what}", f"invalid JSON ({err})") from None


def _number(where: str, value: Any, *, low: float, strict: bool, integer: bool = False) -> Any:
    # One message shape for every numeric field of a file: bad types and bad values alike are
    # InvalidValue (a file is data, not a call with a wrong argument type).
    ok = is_int(value) if integer else is_real(value)
    if ok and (value > low if strict else value >= low):
        return int(value) if integer else float(value)
    kind = "an integer" if integer else "a finite number"
    raise InvalidValue(where, f"{kind} {'>' if strict else '>='} {low:g}", _shown(value))


def _row_from_json(raw: Any, where: str) -> PlanRow:
    from .latency import BACKENDS

    if not isinstance(raw, Mapping):
        raise InvalidValue(where, "a JSON object", _shown(raw))
    unknown = sorted(set(raw) - set(ROW_FIELDS))
    if unknown:
        raise InvalidValue(where, f"only the fields {list(ROW_FIELDS)}", f"unknown {unknown}")
    missing = [k for k in REQUIRED_FIELDS if k not in raw]
    if missing:
        raise InvalidValue(where, f"the fields {list(REQUIRED_FIELDS)}", f"no {missing}")
    scheme = normalize_scheme(raw["scheme"], f"{where}.scheme")
    if raw["precision"] not in PRECISION_BITS:
        raise InvalidValue(
            f"{where}.precision", f"one of {list(PRECISION_BITS)}", _shown(raw["precision"])
        )
    if raw["backend"] not in BACKENDS:
        raise InvalidValue(f"{where}.backend", f"one of {sorted(BACKENDS)}", _shown(raw["backend"]))
    values: dict[str, Any] = {"scheme": scheme, "precision": raw["precision"]}
    values["backend"] = raw["backend"]
    values["depth"] = _number(f"{where}.depth", raw["depth"], low=1, strict=False, integer=True)
    values["nfe"] = _number(f"{where}.nfe", raw["nfe"], low=1, strict=False, integer=True)
    values["latency_ms"] = _number(f"{where}.latency_ms", raw["latency_ms"], low=0, strict=True)
    for name, low, strict, integer in (
        ("p90_ms", 0, True, False),
        ("min_ms", 0, True, False),
        ("params", 0, False, True),
        ("gflops", 0, False, False),
        ("timed_calls", 0, False, True),
        ("quality", 0, False, False),
    ):
        if raw.get(name) is not None:
            values[name] = _number(
                f"{where}.{name}", raw[name], low=low, strict=strict, integer=integer
            )
    for name in ("basis", "quality_source"):
        if raw.get(name) is not None:
            if not isinstance(raw[name], str):
                raise InvalidValue(f"{where}.{name}", "a string", _shown(raw[name]))
            values[name] = raw[name]
    return PlanRow(**values)


# ---- schemes and quality --------------------------------------------------------------------
def normalize_scheme(scheme: Any, where: str = "scheme") -> str:
    """``"N:M"`` in canonical spelling (paper names ``"D4/4-8"`` -> ``"4:8"``); bad ones raise
    :class:`~policyprune.errors.InvalidValue`.

    >>> normalize_scheme(" 4 : 8"), normalize_scheme("D2/2-8")
    ('4:8', '2:8')
    """
    from ..prune.scheme import parse_runs

    if not isinstance(scheme, str):
        raise InvalidValue(where, "an 'N:M' scheme string, e.g. '4:8'", _shown(scheme))
    try:
        runs, _, _ = parse_runs(scheme)
    except (ValueError, TypeError) as err:
        raise InvalidValue(where, "an 'N:M' scheme, e.g. '4:8'", f"{scheme!r} ({err})") from None
    return ",".join(f"{n}:{m}" for n, m in runs)


def is_unpruned(scheme: str) -> bool:
    """True when every run keeps all its blocks (``"8:8"``).

    >>> is_unpruned("8:8"), is_unpruned("4:8")
    (True, False)
    """
    return scheme_key(scheme) == UNPRUNED


def scheme_key(scheme: str | None) -> str:
    """The key quality is looked up by: the canonical scheme, or ``"full"`` for the unpruned
    model (``None``, or every N == M).

    >>> scheme_key("8:8"), scheme_key(None), scheme_key("D4/4-8")
    ('full', 'full', '4:8')
    """
    if scheme is None:
        return UNPRUNED
    canon = normalize_scheme(scheme)
    runs = [tuple(part.split(":")) for part in canon.split(",")]
    return UNPRUNED if all(n == m for n, m in runs) else canon


@dataclass(frozen=True)
class Quality:
    """Expected quality of a (scheme, NFE) cell: ``retention`` (score / the teacher's) and where
    it comes from (``source``: the cell name, ``kind``: e.g. the distillation recipe).

    >>> Quality(0.865, "lightdp-4-8-traj4", "traj").retention
    0.865
    """

    retention: float
    source: str = ""
    kind: str | None = None


QualityTable = dict[tuple[str, int], Quality]


def quality_from_json(doc: Any, where: str = "") -> QualityTable:
    """``(scheme_key, nfe) -> best Quality`` from ``{"rows": [...]}`` (the Push-T Table 2
    layout, ``benchmarks/pusht/results/pusht_table2.json``) or a bare list of rows. Each row
    has ``nfe`` and ``retention``; ``scheme`` (``null``: the unpruned teacher), ``cell`` and
    ``kind`` are optional; other fields are ignored. Rows whose retention is ``null`` (not
    measured) are skipped, and so are rows marked ``"primary_training_seed": false`` (Table 2's
    second training seeds and further-trained variants, reported beside the row its targets
    read); of several rows for one cell the best retention wins.

    >>> q = quality_from_json({"rows": [
    ...     {"cell": "teacher", "scheme": None, "nfe": 100, "retention": 1.0},
    ...     {"cell": "cm4", "scheme": "4:8", "nfe": 4, "retention": 0.57, "kind": "cd"},
    ...     {"cell": "traj4", "scheme": "4:8", "nfe": 4, "retention": 0.87, "kind": "traj"}]})
    >>> q[("4:8", 4)], q[("full", 100)].source
    (Quality(retention=0.87, source='traj4', kind='traj'), 'teacher')
    """
    rows = doc.get("rows") if isinstance(doc, Mapping) else doc
    if not isinstance(rows, list):
        raise InvalidValue(
            f"{where}rows", "a list of rows with scheme, nfe and retention", _shown(rows)
        )
    out: QualityTable = {}
    for i, row in enumerate(rows):
        at = f"{where}rows[{i}]"
        if not isinstance(row, Mapping):
            raise InvalidValue(at, "a JSON object", _shown(row))
        for name in ("nfe", "retention"):
            if name not in row:
                raise InvalidValue(at, f"a field {name!r}", f"the fields {sorted(row)}")
        if row["retention"] is None or row.get("primary_training_seed") is False:
            continue
        nfe = _number(f"{at}.nfe", row["nfe"], low=1, strict=False, integer=True)
        retention = _number(f"{at}.retention", row["retention"], low=0, strict=False)
        scheme = row.get("scheme")
        key = (
            UNPRUNED if scheme is None else scheme_key(normalize_scheme(scheme, f"{at}.scheme")),
            nfe,
        )
        source = row.get("cell") or row.get("method") or f"row {i}"
        kind = row.get("kind")
        found = Quality(retention, str(source), kind if isinstance(kind, str) else None)
        if key not in out or found.retention > out[key].retention:
            out[key] = found
    if not out:
        raise InvalidValue(f"{where}rows", "at least one row with a retention", "none")
    return out


def read_quality(path: str | os.PathLike) -> QualityTable:
    """:func:`quality_from_json` of a file.

    >>> import json, tempfile
    >>> path = tempfile.mkdtemp() + "/q.json"
    >>> _ = open(path, "w").write(json.dumps([{"scheme": "2:8", "nfe": 1, "retention": 0.27}]))
    >>> read_quality(path)
    {('2:8', 1): Quality(retention=0.27, source='row 0', kind=None)}
    """
    return quality_from_json(_read_json(path, "quality table"), f"{path}: ")


def with_quality(
    rows: Iterable[PlanRow], quality: Mapping[tuple[str, int], Quality]
) -> list[PlanRow]:
    """``rows`` with ``quality`` / ``quality_source`` set from ``quality`` (``None`` where the
    table has no cell for the row's scheme and NFE).

    >>> r = with_quality([PlanRow("8:8", 8, 100, "fp32", "torch", 90.0)], {("full", 100): Quality(1.0, "teacher")})
    >>> r[0].quality, r[0].quality_source
    (1.0, 'teacher')
    """
    out = []
    for r in rows:
        q = quality.get((scheme_key(r.scheme), r.nfe))
        out.append(
            replace(r, quality=q.retention if q else None, quality_source=q.source if q else None)
        )
    return out


# ---- the planner ----------------------------------------------------------------------------
def default_keys(rows: Sequence[PlanRow]) -> tuple[str, ...]:
    """Latency vs quality when any row has one, else latency vs depth, NFE and precision.

    >>> default_keys([PlanRow("8:8", 8, 1, "fp32", "torch", 2.0)])
    ('latency_ms', 'depth', 'nfe', 'precision')
    """
    if any(r.quality is not None for r in rows):
        return ("latency_ms", "quality")
    return ("latency_ms", "depth", "nfe", "precision")


def pareto_front(rows: Sequence[PlanRow], keys: Sequence[str] | None = None) -> list[PlanRow]:
    """The rows no other row dominates on ``keys`` (at least as good on every key and better
    on one; lower is better for latencies, higher for the rest), fastest first. Rows missing a
    key's value (no quality measured) are left out; equal rows are all kept.

    >>> rows = [PlanRow("4:8", 4, 1, "fp32", "torch", 2.0, quality=0.4),
    ...         PlanRow("2:8", 2, 4, "fp32", "torch", 3.0, quality=0.3)]  # slower and worse
    >>> [r.label for r in pareto_front(rows)]
    ['4:8 x NFE 1']
    """
    keys = tuple(keys) if keys is not None else default_keys(rows)
    unknown = [k for k in keys if k not in KEY_LARGER_IS_BETTER]
    if unknown or not keys:
        raise InvalidValue("keys", f"names from {list(KEY_LARGER_IS_BETTER)}", list(keys))

    def scores(r: PlanRow) -> tuple[float, ...] | None:
        vals = [r.value(k) for k in keys]
        if any(v is None for v in vals):
            return None
        # every key as "larger is better"
        return tuple(v if KEY_LARGER_IS_BETTER[k] else -v for k, v in zip(keys, vals))

    scored = [(r, s) for r in rows if (s := scores(r)) is not None]
    front = [
        r
        for r, s in scored
        if not any(all(a >= b for a, b in zip(o, s)) and o != s for _, o in scored)
    ]
    return sorted(front, key=lambda r: (r.latency_ms, -r.depth, -r.nfe))


@dataclass(frozen=True)
class Choice:
    """What :func:`choose` picked: ``row`` (``None`` when nothing fits), the ``rule`` that
    picked it, the ``fastest`` row, and how many rows fit the budget.

    >>> c = choose([PlanRow("2:8", 2, 1, "fp32", "torch", 5.0)], budget_ms=4)
    >>> c.fits, c.fastest.label
    (False, '2:8 x NFE 1')
    """

    budget_ms: float
    row: PlanRow | None
    rule: str
    fastest: PlanRow
    candidates: int

    @property
    def fits(self) -> bool:
        """Whether some configuration meets the budget."""
        return self.row is not None

    def message(self) -> str:
        """One line: the choice and why, or the fastest configuration when none fits."""
        f = self.fastest
        if self.row is None:
            return (
                f"no configuration meets the {self.budget_ms:g} ms budget on {f.backend}: the "
                f"fastest is {f.label} ({f.precision}) at {_ms(f.latency_ms)} ms"
            )
        r = self.row
        quality = (
            f", expected retention {r.quality:.1%} ({r.quality_source})"
            if r.quality is not None
            else ""
        )
        return (
            f"choice: {r.label} ({r.precision}, depth {r.depth}) at {_ms(r.latency_ms)} ms "
            f"<= {self.budget_ms:g} ms on {r.backend}{quality}; {self.candidates} "
            f"configuration{'s fit' if self.candidates != 1 else ' fits'}; rule: {self.rule}"
        )

    def to_json(self) -> dict[str, Any]:
        """Plain data for the plan document."""
        return {
            "budget_ms": self.budget_ms,
            "fits": self.fits,
            "rule": self.rule,
            "choice": self.row.to_json() if self.row else None,
            "fastest": self.fastest.to_json(),
            "candidates": self.candidates,
            "message": self.message(),
        }


QUALITY_RULE = "the best expected quality within budget (ties: lower latency)"
COMPUTE_RULE = (
    "no quality table: the least compressed that fits (deepest, then most NFE, then more "
    "precision bits; ties: lower latency)"
)
NO_QUALITY_FITS = (
    "no configuration within budget has a quality measurement: the least compressed that fits "
    "(deepest, then most NFE, then more precision bits; ties: lower latency)"
)


def choose(rows: Sequence[PlanRow], budget_ms: float) -> Choice:
    """The configuration to deploy under ``budget_ms`` (median latency per action chunk):

    1. only rows with ``latency_ms <= budget_ms`` are candidates;
    2. when rows carry an expected quality (:func:`with_quality`), the candidate with the best
       quality wins, ties going to the lower latency; candidates without a quality
       measurement are not preferred over measured ones;
    3. otherwise (no quality table, or no candidate has a measurement) the least compressed
       candidate wins: the deepest, then the most NFE, then the most precision bits, ties going
       to the lower latency -- with no quality data, more compute is the best guess of quality;
    4. when no row meets the budget, ``Choice.row`` is ``None`` and ``Choice.message()`` names
       the fastest configuration and its latency.

    >>> rows = [PlanRow("8:8", 8, 1, "fp32", "torch", 3.0), PlanRow("2:8", 2, 4, "fp32", "torch", 2.0)]
    >>> choose(rows, 2.5).row.label, choose(rows, 10).row.label
    ('2:8 x NFE 4', '8:8 x NFE 1')
    """
    budget = _number("budget_ms", budget_ms, low=0, strict=True)
    if not rows:
        raise InvalidValue("rows", "at least one configuration", "none")
    fastest = min(rows, key=lambda r: (r.latency_ms, -r.depth, -r.nfe))
    fit = [r for r in rows if r.latency_ms <= budget]
    if not fit:
        return Choice(budget, None, "nothing fits", fastest, 0)
    measured = [r for r in fit if r.quality is not None]
    if measured:
        best = min(measured, key=lambda r: (-r.quality, r.latency_ms))  # type: ignore[operator]
        return Choice(budget, best, QUALITY_RULE, fastest, len(fit))
    rule = NO_QUALITY_FITS if any(r.quality is not None for r in rows) else COMPUTE_RULE
    best = min(
        fit,
        key=lambda r: (-r.depth, -r.nfe, -PRECISION_BITS.get(r.precision, 0), r.latency_ms),
    )
    return Choice(budget, best, rule, fastest, len(fit))


# ---- measuring ------------------------------------------------------------------------------
class MeasurementFailed(RuntimeError):
    """A configuration could not be timed on the backend (an export that does not convert, a
    runtime error): the message names the configuration and the reason.

    >>> str(MeasurementFailed("4:8 x NFE 4 on onnxruntime: export failed"))
    '4:8 x NFE 4 on onnxruntime: export failed'
    """


def _timed_calls(analysis: Any) -> tuple[int, int]:
    # (graphs timed, timed calls) of one analyze() run
    graphs = calls = 0
    for timed in [*analysis.components, analysis.sampler]:
        for stats in timed.latency.values():
            if stats is not None:
                graphs, calls = graphs + 1, calls + stats.repeats
    return graphs, calls


def _variant(spec: Any, scheme: str, score: str) -> Any:
    from ..prune.scheme import plan_scheme

    try:
        if is_unpruned(scheme):  # keeps every block: no copy, no scoring
            plan_scheme(scheme, spec.adapter.block_groups(spec.policy))
            return replace(spec, name=f"{spec.name} [{scheme}]", notes=list(spec.notes))
        return spec.pruned(scheme, method=score)
    except ValidationError:
        raise
    except (ValueError, TypeError) as err:
        raise InvalidValue(
            "scheme", f"an N:M scheme that tiles the blocks of {spec.name}", f"{scheme} ({err})"
        ) from None


def _with_nfe(spec: Any, sampler: str, nfe: int) -> Any:
    try:
        return spec.with_sampler(sampler, nfe)
    except ValidationError:
        raise
    except (ValueError, TypeError) as err:
        raise InvalidValue(
            "sampler", f"a sampler and NFE that run on {spec.name}", f"{sampler} x {nfe} ({err})"
        ) from None


def _row(analysis: Any, encoders: list[Any], calls: int, backend: str) -> PlanRow:
    """The timing part of a row from an analysis: its prepare / denoiser / sampler results
    plus the shared encoders, with the denoiser run ``calls`` times (an analysis timed per
    call is reused for every NFE); the total is ``Analysis.total_latency_ms``."""
    rest = [c for c in analysis.components if c.role != "encoder"]
    sampler = analysis.sampler
    if sampler.nfe != calls:  # reused for another NFE: per call x NFE, no whole-sampler time
        rest = [replace(c, calls=calls) if c.role == "denoiser" else c for c in rest]
        sampler = replace(sampler, nfe=calls, latency={backend: None})
    combined = replace(analysis, components=[*encoders, *rest], sampler=sampler)
    total = combined.total_latency_ms(backend)
    if total is None or total <= 0:
        reasons = {why for t in [*combined.components, sampler] for why in t.unavailable.values()}
        raise MeasurementFailed(
            f"{analysis.model} on {backend}: not measured ({'; '.join(sorted(reasons)) or '?'})"
        )
    parts = [(c.latency[backend], c.calls) for c in encoders]
    if sampler.ms(backend) is not None:
        parts.append((sampler.latency[backend], 1))
    else:
        parts += [(c.latency[backend], c.calls) for c in rest]
    return PlanRow(
        scheme="",
        depth=1,
        nfe=calls,
        precision="",
        backend=backend,
        latency_ms=round(total, 6),
        p90_ms=round(sum(s.p90_ms * k for s, k in parts), 6),
        min_ms=round(sum(s.min_ms * k for s, k in parts), 6),
        gflops=round(sum(c.gflops_per_call * c.calls for c in combined.components), 6),
        basis=combined.total_basis(backend),
        timed_calls=sum(s.repeats for s, _ in parts),
    )


def measure(
    spec: Any,
    schemes: Sequence[str],
    nfes: Sequence[int],
    backend: str = "onnxruntime",
    *,
    threads: int | None = 1,
    precisions: Sequence[str] | None = None,
    sampler: str = "consistency",
    score: str = "svd",
    warmup: int = 1,
    repeats: int = 5,
    budget_s: float | None = 1.0,
    max_graph_nfe: int = 0,
    progress: Progress | None = None,
) -> LatencyTable:
    """Time every ``scheme`` x ``nfe`` of ``spec`` (a :class:`~policyprune.bench.PolicySpec`)
    on ``backend`` with :func:`~policyprune.bench.analyze` (what ``policyprune analyze
    --scheme S --nfe K`` measures) and return the table.

    Cheap by default: ``warmup`` 1 and at most ``repeats`` 5 timed calls per graph (stopping
    after ``budget_s`` seconds, never below 3). To spend time on what differs:

    * the encoders are identical in every configuration, so they are timed once (in the first
      analysis) and added to every row; timing them again per scheme would only add noise;
    * where the total is the denoiser per call x NFE (ONNX Runtime / Core ML above
      ``max_graph_nfe``; default 0, so always), one analysis per scheme serves every NFE;
      where the whole sampler is timed as one call (torch's eager loop; exporting backends up
      to ``max_graph_nfe``), each NFE is its own analysis.

    ``precisions``: the backend's precisions to time (default its own, the first of its
    ``precisions``: fp32, Core ML fp16),
    each as the ``analyze`` column ``backend:precision`` (ONNX Runtime: ``fp16``,
    ``int8-dynamic``, ``int8-static``; ExecuTorch: ``int8``), so every row carries its precision.
    ``settings`` records the graphs and calls timed.

    Usage (it exports and times graphs, seconds to minutes, so it is not run here)::

        table = measure(PRESETS["dp-t"](), ["8:8", "4:8"], [1, 4], "onnxruntime")

    Arguments are checked before anything is built:

    >>> measure(None, ["4:8"], [1], "torch", precisions=["fp16"])
    Traceback (most recent call last):
    ...
    policyprune.errors.InvalidValue: precisions: expected a list of ['fp32'] (the precisions torch runs in), got ['fp16']
    """
    from .analysis import EXPORTING, _all_params, analyze
    from .latency import BACKENDS, backend_key, parse_backends

    names = parse_backends(backend)
    if len(names) != 1 or ":" in names[0]:
        raise InvalidValue(
            "backend", "one backend name (precisions go in precisions=)", ",".join(names)
        )
    backend = names[0]
    allowed = list(BACKENDS[backend].precisions)
    precisions = allowed[:1] if precisions is None else list(precisions)
    if not precisions or any(p not in allowed for p in precisions):
        raise InvalidValue(
            "precisions",
            f"a list of {allowed} (the precisions {backend} runs in)",
            list(precisions),
        )
    precisions = list(dict.fromkeys(precisions))
    schemes = list(dict.fromkeys(normalize_scheme(s) for s in schemes))
    nfes = list(dict.fromkeys(_number("nfe", k, low=1, strict=False, integer=True) for k in nfes))
    if not schemes or not nfes:
        raise InvalidValue("schemes / nfes", "at least one of each", f"{schemes} / {nfes}")
    say = progress or (lambda _msg: None)
    settings: dict[str, Any] = {
        "backend": backend,
        "precisions": precisions,
        "threads": threads,
        "warmup": warmup,
        "repeats": repeats,
        "budget_s": budget_s,
        "max_graph_nfe": max_graph_nfe,
        "sampler": sampler,
        "score": score,
        "batch": spec.batch,
    }
    kwargs = {k: settings[k] for k in ("threads", "warmup", "repeats", "budget_s", "max_graph_nfe")}
    kwargs["loop"] = False  # above max_graph_nfe: per call x NFE (one analysis serves every NFE)
    machine: dict[str, Any] = {}
    rows: list[PlanRow] = []
    graphs = timed = 0
    for precision in precisions:
        key = backend_key(backend, precision)
        encoders: list[Any] | None = None  # they run in this precision too: timed once per one
        for scheme in schemes:
            variant = _variant(spec, scheme, score)
            depth = sum(len(g) for g in variant.adapter.block_groups(variant.policy))
            params = sum(p.numel() for p in _all_params(variant))
            bare = replace(variant, encoders=[], notes=list(variant.notes))
            per_call = None  # one analysis serving every NFE timed per call x NFE
            for nfe in nfes:
                target = _with_nfe(variant if encoders is None else bare, sampler, nfe)
                net_calls = target.network_calls  # a Heun step is two calls
                whole = backend not in EXPORTING or net_calls <= max_graph_nfe
                label = f"{scheme} x NFE {nfe}" + (f" ({precision})" if len(precisions) > 1 else "")
                if whole or per_call is None:
                    say(label + ("" if whole else " (per call x NFE)"))
                    analysis = analyze(
                        target,
                        [key],
                        progress=lambda msg, lab=label: say(f"  {lab}: {msg}"),
                        **kwargs,
                    )
                    g, t = _timed_calls(analysis)
                    graphs, timed = graphs + g, timed + t
                    machine = machine or analysis.machine
                    if encoders is None:
                        encoders = [c for c in analysis.components if c.role == "encoder"]
                    if not whole:
                        per_call = analysis
                else:
                    analysis = per_call
                row = _row(analysis, encoders, net_calls, key)
                rows.append(
                    replace(
                        row,
                        scheme=scheme,
                        depth=depth,
                        nfe=nfe,
                        precision=precision,
                        params=params,
                        backend=backend,
                    )
                )
    settings.update(graphs_timed=graphs, timed_calls=timed)
    notes = [
        *spec.notes,
        "latency per action chunk: median; p90 / min are sums of the parts' p90 / min",
    ]
    if encoders:
        notes.append(
            f"encoders ({', '.join(c.name for c in encoders)}) are the same in every "
            "configuration: timed once and added to every row"
        )
    return LatencyTable(rows, spec.name, settings, machine, notes)


# ---- output ---------------------------------------------------------------------------------
def _fmt(x: float | None, digits: str = ".3g") -> str:
    return "n/a" if x is None else format(x, digits)


def plan_tables(
    rows: Sequence[PlanRow],
    table: LatencyTable,
    front: Sequence[PlanRow],
    choice: Choice | None = None,
) -> list[Any]:
    """Rich renderables: every configuration (front and budget marked), then the front.

    >>> rows = [PlanRow("8:8", 8, 1, "fp32", "torch", 2.0)]
    >>> len(plan_tables(rows, LatencyTable(rows), rows, choose(rows, 3)))
    2
    """
    from rich.table import Table

    on_front = {r.key for r in front}
    quality = any(r.quality is not None for r in rows)
    backend = ", ".join(dict.fromkeys(r.backend for r in rows))
    threads = table.settings.get("threads")
    title = f"{table.model or 'model'} on {backend}" + (
        f" (threads {threads})" if threads is not None else ""
    )

    def build(name: str, items: Sequence[PlanRow], marks: bool) -> Any:
        # min is in the JSON; the median decides, the p90 says how steady it was
        t = Table(title=name, title_justify="left")
        cols = ["scheme", "depth", "NFE", "precision", "ms", "p90 ms", "params (M)", "GFLOPs"]
        cols += ["retention", "quality source"] if quality else []
        if marks:
            cols += ["front"] + ([f"<= {choice.budget_ms:g} ms"] if choice is not None else [])
        for col in cols:
            left = col in ("scheme", "precision", "quality source", "front") or col.startswith("<=")
            t.add_column(col, justify="left" if left else "right", no_wrap=True)
        for r in items:
            cells = [r.scheme, str(r.depth), str(r.nfe), r.precision, _ms(r.latency_ms)]
            cells += [_fmt(r.p90_ms), _fmt(None if r.params is None else r.params / 1e6, ".2f")]
            cells += [_fmt(r.gflops, ".4g")]
            if quality:
                cells += [_fmt(r.quality, ".1%"), r.quality_source or ""]
            chosen = marks and choice is not None and choice.row is not None
            chosen = chosen and r.key == choice.row.key  # type: ignore[union-attr]
            if marks:
                cells.append("*" if r.key in on_front else "")
                if choice is not None:
                    fits = "yes" if r.latency_ms <= choice.budget_ms else "no"
                    cells.append(fits + (" <- choice" if chosen else ""))
            t.add_row(*cells, style="bold" if chosen else None)
        return t

    ordered = sorted(
        rows, key=lambda r: (-r.depth, r.scheme, r.nfe, -PRECISION_BITS.get(r.precision, 0))
    )
    main = build(f"{title}: latency per action chunk", ordered, True)
    main.caption = measured_line(table)
    keys = "quality" if quality else "depth, NFE, precision"
    return [main, build(f"Pareto front (latency vs {keys})", list(front), False)]


def measured_line(table: LatencyTable) -> str:
    """How the table was measured, in one line (graphs and calls timed, load, date).

    >>> measured_line(LatencyTable([], settings={"graphs_timed": 4, "timed_calls": 20,
    ...     "warmup": 1, "repeats": 5}))
    'timed 20 calls over 4 graphs (warm-up 1, at most 5 per graph)'
    """
    s, m = table.settings, table.machine
    parts = []
    if "timed_calls" in s:
        parts.append(
            f"timed {s['timed_calls']} calls over {s.get('graphs_timed', '?')} graphs "
            f"(warm-up {s.get('warmup', '?')}, at most {s.get('repeats', '?')} per graph)"
        )
    if m.get("processor"):
        parts.append(f"{m['processor']}, {m.get('cpu_count')} cores")
    if m.get("loadavg_1m") is not None:
        parts.append(f"load average {m['loadavg_1m']}")
    if m.get("date"):
        parts.append(str(m["date"]))
    return "; ".join(parts)


def plan_document(
    table: LatencyTable,
    rows: Sequence[PlanRow],
    front: Sequence[PlanRow],
    keys: Sequence[str],
    choice: Choice | None,
    quality_file: str | None = None,
) -> dict[str, Any]:
    """The ``plan`` section written with the table by ``--json``.

    >>> rows = [PlanRow("8:8", 8, 1, "fp32", "torch", 2.0)]
    >>> plan_document(LatencyTable(rows), rows, rows, ("latency_ms",), None)["front"]
    ['8:8 x NFE 1 (fp32)']
    """
    return {
        "front_keys": list(keys),
        "front": [f"{r.label} ({r.precision})" for r in front],
        "quality_file": quality_file,
        "quality": {
            f"{r.label} ({r.precision})": {"retention": r.quality, "source": r.quality_source}
            for r in rows
            if r.quality is not None
        },
        **({"choice": choice.to_json()} if choice is not None else {}),
    }


def write_plot(
    rows: Sequence[PlanRow],
    path: str | os.PathLike,
    front: Sequence[PlanRow],
    choice: Choice | None = None,
) -> Path:
    """Latency (x, log) vs expected quality (y; GFLOPs per chunk without a quality table), the
    front joined by a line, the budget dashed and the choice circled.

    Sketch, not run as a doctest (needs matplotlib)::

        write_plot(rows, "plan.png", pareto_front(rows), choose(rows, 2.0))
    """
    from ..atomic import check_output_path
    from .report import pyplot, save_png

    out = check_output_path(path, "--plot path")
    plt = pyplot()
    quality = any(r.quality is not None for r in rows)
    y_of: Callable[[PlanRow], float | None] = (
        (lambda r: r.quality) if quality else (lambda r: r.gflops)
    )
    shown = [r for r in rows if y_of(r) is not None]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.scatter([r.latency_ms for r in shown], [y_of(r) for r in shown], color="C0", s=18)
    for r in shown:
        ax.annotate(
            f"{r.scheme}x{r.nfe}",
            (r.latency_ms, y_of(r)),
            fontsize=7,
            xytext=(3, 3),
            textcoords="offset points",
        )
    pts = [r for r in front if y_of(r) is not None]
    ax.plot([r.latency_ms for r in pts], [y_of(r) for r in pts], color="C1", label="Pareto front")
    if choice is not None:
        ax.axvline(
            choice.budget_ms, color="C3", ls="--", lw=1, label=f"budget {choice.budget_ms:g} ms"
        )
        if choice.row is not None and y_of(choice.row) is not None:
            ax.scatter(
                [choice.row.latency_ms],
                [y_of(choice.row)],
                s=140,
                facecolors="none",
                edgecolors="C3",
                label=f"choice {choice.row.label}",
            )
    ax.set_xscale("log")
    if not quality:
        ax.set_yscale("log")
    ax.set_xlabel("latency per action chunk (ms, median)")
    ax.set_ylabel("expected retention" if quality else "GFLOPs per chunk (no quality table)")
    ax.legend(fontsize=8)
    return save_png(fig, out)


__all__ = [
    "FORMAT",
    "Choice",
    "LatencyTable",
    "MeasurementFailed",
    "PlanRow",
    "Quality",
    "choose",
    "default_keys",
    "measure",
    "normalize_scheme",
    "pareto_front",
    "plan_tables",
    "quality_from_json",
    "read_quality",
    "scheme_key",
    "with_quality",
    "write_plot",
]
