"""N:M schemes: parsing, the paper's names, tiling validation, mask enumeration."""

from __future__ import annotations

import math

import pytest

from policyprune.adapter import Block, BlockGroup
from policyprune.prune.scheme import keep_masks, parse_runs, plan_scheme


def group(name: str, n: int) -> BlockGroup:
    return BlockGroup(
        name, f"{name}.layers", tuple(Block(f"{name}.layers.{i}", i) for i in range(n))
    )


DEC8 = group("decoder", 8)


@pytest.mark.parametrize(
    "spec, runs, depth",
    [
        ("2:8", [(0, 2, 8)], 2),
        ("2:4", [(0, 2, 4), (4, 2, 4)], 4),
        ("1:2", [(0, 1, 2), (2, 1, 2), (4, 1, 2), (6, 1, 2)], 4),
        ("6:8", [(0, 6, 8)], 6),
        ("4:8", [(0, 4, 8)], 4),
        ("1:4", [(0, 1, 4), (4, 1, 4)], 2),
        ("8:8", [(0, 8, 8)], 8),
        # The paper's names map 1:1.
        ("D2/2-8", [(0, 2, 8)], 2),
        ("D4/2-4", [(0, 2, 4), (4, 2, 4)], 4),
        ("D4/1-2", [(0, 1, 2), (2, 1, 2), (4, 1, 2), (6, 1, 2)], 4),
        ("D6/6-8", [(0, 6, 8)], 6),
        ("d4/4-8", [(0, 4, 8)], 4),
        ([(1, 4), (1, 4)], [(0, 1, 4), (4, 1, 4)], 2),
        ([(3, 6), (1, 2)], [(0, 3, 6), (6, 1, 2)], 4),
    ],
)
def test_plan_table(spec, runs, depth):
    planned = plan_scheme(spec, [DEC8])
    assert [(r.start, r.n, r.m) for r in planned] == runs
    assert sum(r.n for r in planned) == depth


@pytest.mark.parametrize(
    "spec, error, match",
    [
        ("5:4", ValueError, r"N must be <= M, got N=5, M=4"),
        ("0:4", ValueError, r"N and M must be >= 1"),
        ("2-8", ValueError, r"expected 'N:M'"),
        ("two:eight", ValueError, r"expected 'N:M'"),
        ("", ValueError, r"expected 'N:M'"),
        ([], TypeError, r"non-empty list"),
        (3, TypeError, r"expected a string"),
        ([(1, 4, 2)], TypeError, r"list of \(N, M\) pairs"),
        ([(1.5, 4)], TypeError, r"must be integers"),
    ],
)
def test_parse_errors(spec, error, match):
    with pytest.raises(error, match=match):
        parse_runs(spec)


@pytest.mark.parametrize(
    "spec, match",
    [
        ("2:3", r"M=3 must divide the group's 8 blocks \(divisors: \[1, 2, 4, 8\]\)"),
        ("1:16", r"M=16 must divide"),
        ([(1, 4), (1, 2)], r"must add up to the group's 8 blocks, got 6"),
        ("D3/2-4", r"the name says depth 3 .* gives depth 4"),
    ],
)
def test_tiling_errors_say_what_was_given(spec, match):
    with pytest.raises(ValueError, match=match):
        plan_scheme(spec, [DEC8])


def test_per_group_schemes_and_group_selection():
    enc, dec = group("encoder", 4), group("decoder", 4)
    planned = plan_scheme({"encoder": "3:4", "decoder": "1:2"}, [enc, dec])
    assert [(r.group, r.start, r.n, r.m) for r in planned] == [
        ("encoder", 0, 3, 4),
        ("decoder", 0, 1, 2),
        ("decoder", 2, 1, 2),
    ]
    assert [r.group for r in plan_scheme("3:4", [enc, dec])] == ["encoder", "decoder"]
    assert [r.group for r in plan_scheme("3:4", [enc, dec], only=["decoder"])] == ["decoder"]
    with pytest.raises(ValueError, match=r"block groups \['middle'\] are not in this model"):
        plan_scheme({"middle": "1:2"}, [enc, dec])
    with pytest.raises(ValueError, match=r"groups: \['middle'\] are not block groups"):
        plan_scheme("1:2", [enc, dec], only=["middle"])


@pytest.mark.parametrize("n, m", [(1, 1), (1, 2), (2, 4), (3, 4), (2, 8), (4, 8), (6, 8), (1, 4)])
def test_mask_enumeration_counts_and_content(n, m):
    masks = keep_masks(n, m)
    assert masks.shape == (math.comb(m, n), m)
    assert (masks.sum(1) == n).all()
    assert len({tuple(r) for r in masks.tolist()}) == masks.shape[0]  # all distinct


def test_paper_example_three_of_four():
    # The paper lists C(4,3)=4 choices for 3:4; ours are the same set (lexicographic order).
    got = {tuple(int(v) for v in r) for r in keep_masks(3, 4).tolist()}
    assert got == {(1, 1, 1, 0), (1, 1, 0, 1), (1, 0, 1, 1), (0, 1, 1, 1)}
