"""N:M depth-pruning schemes: parse, validate, tile over block groups, enumerate keep-masks.

A scheme says, for each run of M consecutive blocks, how many (N) are kept:

* ``"2:8"``            one run of 8 keeping 2 (8 layers -> depth 2);
* ``"2:4"``            the layers cut into runs of 4, each keeping 2 (8 layers -> depth 4);
* ``[(1, 4), (1, 4)]`` explicit runs, in order, that must add up to the group's size;
* the paper's names  ``"D2/2-8"`` (= "2:8"), ``"D4/2-4"``, ``"D4/1-2"``, ``"D6/6-8"``: the
  leading depth is checked against the result;
* a ``dict`` from block-group name to any of the above, so groups can differ
  (MDT-V's E3-D3 is ``{"encoder": "3:4", "decoder": "3:4"}``).

Example:
    >>> from policyprune.adapter import Block, BlockGroup
    >>> dec = BlockGroup("decoder", "decoder.layers", tuple(Block(f"decoder.layers.{i}", i) for i in range(8)))
    >>> [(g.start, g.n, g.m) for g in plan_scheme("2:4", [dec])]
    [(0, 2, 4), (4, 2, 4)]
    >>> plan_scheme("2:4", [dec])[0].masks().shape
    torch.Size([6, 4])
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..adapter import BlockGroup

NM = tuple[int, int]
SchemeLike = str | Sequence[NM] | Mapping[str, str | Sequence[NM]]

_NM_RE = re.compile(r"^\s*(\d+)\s*:\s*(\d+)\s*$")
_PAPER_RE = re.compile(r"^\s*[dD](\d+)\s*/\s*(\d+)\s*-\s*(\d+)\s*$")


@dataclass(frozen=True)
class NMRun:
    """One N:M run: ``m`` consecutive blocks of block group ``group``, starting at ``start``,
    of which ``n`` are kept (was ``NMGroup``, a name easily confused with :class:`BlockGroup`).

    >>> run = NMRun("decoder", 4, 1, 2)
    >>> list(run.indices), run.key, run.masks().tolist()
    ([4, 5], 'decoder[4:6]', [[1.0, 0.0], [0.0, 1.0]])
    """

    group: str
    start: int
    n: int
    m: int

    @property
    def indices(self) -> range:
        """Block indices (inside the block group) this run covers."""
        return range(self.start, self.start + self.m)

    @property
    def key(self) -> str:
        """Stable name, e.g. ``"decoder[0:4]"``."""
        return f"{self.group}[{self.start}:{self.start + self.m}]"

    def masks(self) -> Tensor:
        """All C(m, n) keep-masks, (C, m) float 0/1, in lexicographic order of kept indices."""
        return keep_masks(self.n, self.m)


def keep_masks(n: int, m: int) -> Tensor:
    """The C(m, n) binary masks keeping n of m blocks, lexicographic.

    >>> keep_masks(1, 3).tolist()
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    _check_nm(n, m, f"{n}:{m}")
    combos = list(itertools.combinations(range(m), n))
    masks = torch.zeros(len(combos), m)
    for row, kept in enumerate(combos):
        masks[row, list(kept)] = 1.0
    return masks


def _check_nm(n: int, m: int, given: object) -> None:
    if not isinstance(n, int) or not isinstance(m, int) or isinstance(n, bool):
        raise TypeError(f"scheme {given!r}: N and M must be integers, got N={n!r}, M={m!r}")
    if m < 1 or n < 1:
        raise ValueError(f"scheme {given!r}: N and M must be >= 1, got N={n}, M={m}")
    if n > m:
        raise ValueError(f"scheme {given!r}: N must be <= M, got N={n}, M={m}")


def parse_runs(spec: str | Sequence[NM]) -> tuple[list[NM], bool, int | None]:
    """Parse one group's scheme into ``(runs, repeat, depth)``.

    ``repeat`` is True for a single ``"N:M"`` pattern that tiles the group; ``depth`` is the
    paper name's declared depth, if any.

    >>> parse_runs("D4/2-4")
    ([(2, 4)], True, 4)
    >>> parse_runs([(1, 4), (1, 4)])
    ([(1, 4), (1, 4)], False, None)
    """
    if isinstance(spec, str):
        if m := _NM_RE.match(spec):
            n, mm = int(m.group(1)), int(m.group(2))
            _check_nm(n, mm, spec)
            return [(n, mm)], True, None
        if m := _PAPER_RE.match(spec):
            depth, n, mm = (int(x) for x in m.groups())
            _check_nm(n, mm, spec)
            return [(n, mm)], True, depth
        raise ValueError(
            f"scheme: expected 'N:M' (e.g. '2:8'), a paper name 'Dk/N-M' (e.g. 'D4/2-4') or a "
            f"list of (N, M) pairs, got {spec!r}"
        )
    if (
        isinstance(spec, Sequence)
        and spec
        and all(isinstance(p, Sequence) and not isinstance(p, str) and len(p) == 2 for p in spec)
    ):
        runs = [(p[0], p[1]) for p in spec]
        for n, mm in runs:
            _check_nm(n, mm, spec)
        return runs, False, None
    raise TypeError(
        f"scheme: expected a string 'N:M', a non-empty list of (N, M) pairs or a dict of those "
        f"per block group, got {spec!r}"
    )


def plan_group(spec: str | Sequence[NM], group: BlockGroup) -> list[NMRun]:
    """Tile one block group with a scheme; errors say what was given and what would tile."""
    runs, repeat, depth = parse_runs(spec)
    size = len(group)
    if repeat:
        n, m = runs[0]
        if size % m:
            raise ValueError(
                f"scheme {spec!r} for block group {group.name!r}: M={m} must divide the group's "
                f"{size} blocks (divisors: {[d for d in range(1, size + 1) if size % d == 0]})"
            )
        runs = [(n, m)] * (size // m)
    elif sum(m for _, m in runs) != size:
        raise ValueError(
            f"scheme {spec!r} for block group {group.name!r}: the M's must add up to the group's "
            f"{size} blocks, got {sum(m for _, m in runs)}"
        )
    kept = sum(n for n, _ in runs)
    if depth is not None and depth != kept:
        raise ValueError(
            f"scheme {spec!r} for block group {group.name!r}: the name says depth {depth} but "
            f"keeping {runs[0][0]} of every {runs[0][1]} of {size} blocks gives depth {kept}"
        )
    out, start = [], 0
    for n, m in runs:
        out.append(NMRun(group.name, start, n, m))
        start += m
    return out


def plan_scheme(
    spec: SchemeLike, groups: Sequence[BlockGroup], only: Sequence[str] | None = None
) -> list[NMRun]:
    """Tile every block group (or those in ``only``, or the keys of a dict ``spec``).

    >>> from policyprune.adapter import Block
    >>> g = BlockGroup("decoder", "d", tuple(Block(f"d.{i}", i) for i in range(8)))
    >>> [(r.key, r.n) for r in plan_scheme("D4/2-4", [g])]
    [('decoder[0:4]', 2), ('decoder[4:8]', 2)]
    """
    by_name = {g.name: g for g in groups}
    if isinstance(spec, Mapping):
        unknown = sorted(set(spec) - set(by_name))
        if unknown:
            raise ValueError(
                f"scheme: block groups {unknown} are not in this model; it has {sorted(by_name)}"
            )
        selected = [(by_name[name], spec[name]) for name in by_name if name in spec]
    else:
        names = list(by_name) if only is None else list(only)
        unknown = sorted(set(names) - set(by_name))
        if unknown:
            raise ValueError(
                f"groups: {unknown} are not block groups of this model; it has {sorted(by_name)}"
            )
        selected = [(by_name[n], spec) for n in names]
    if not selected:
        raise ValueError("scheme: selects no block group to prune")
    return [run for group, s in selected for run in plan_group(s, group)]


def _n_masks(run: NMRun) -> int:
    return math.comb(run.m, run.n)


#: deprecated names -> what replaces them (removed in 0.3)
_DEPRECATED = {
    "NMGroup": ("NMRun", lambda: NMRun),
    "n_masks": ("len(run.masks())", lambda: _n_masks),
}


def __getattr__(name: str):
    if name in _DEPRECATED:
        import warnings

        new, get = _DEPRECATED[name]
        warnings.warn(
            f"policyprune.prune.scheme.{name} is deprecated; use {new}",
            DeprecationWarning,
            stacklevel=2,
        )
        return get()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
