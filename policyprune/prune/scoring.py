"""Block importance scores: SVD residual (LightDP) and the baselines used in ablations.

``svd``        I(block) = sum over the block's scored matrices W of ||W - U_k S_k V_k^T||_F, the
               Frobenius residual of the rank-k truncated SVD. It equals sqrt(sum_{i>k} s_i^2), so
               only singular values are needed. k is fixed (``rank=``) or the smallest k keeping
               ``energy`` of sum s^2, capped by ``max_rank``.
``bi``         block influence 1 - cos(input, output), averaged over calibration batches: a block
               that barely changes its input is unimportant.
``magnitude``  sum of ||W||_F over the scored matrices.
``random``     seeded uniform scores.
``first``      decreasing with depth, so every N:M run keeps its first N blocks: what the authors'
               released export effectively did.

Higher is always more important. Scores come back as plain data (block path -> float); nothing is
written onto the model and every module's train/eval mode is restored.

How the ``svd`` singular values are found (``svd_solver``; all in float64 on the CPU):

``exact``      (default) ``torch.linalg.svdvals`` of each matrix, the wide ones transposed first
               (the same singular values; LAPACK is several times faster on the tall layout).
``gram``       the eigenvalues of the smaller Gram matrix W^T W (s_i^2 = lambda_i), one batched
               matmul + ``eigvalsh`` per block and shape. The same numbers up to rounding (the
               squared values carry an absolute error of about eps * s_max^2 * n, 1e-13
               relative on the residual), about 1.5-2x faster than ``exact``.
``lowrank``    randomized ``torch.svd_lowrank`` in float32 (q = k + 10 columns, ``lowrank_niter``
               power iterations, seeded by ``seed``; the global RNG is left as it was): the top q
               singular values, so it needs a fixed ``rank`` or a ``max_rank`` cap, and the
               residual is sqrt(||W||_F^2 - sum_{i<=k} s_i^2) with the exact Frobenius norm. An
               approximation (the top values come out slightly low, so residuals slightly high),
               worth it only for small k; with q >= min(m, n) the exact path runs instead.

A matrix whose adapter weight is 0 (a MoE expert the router never picks) adds nothing, so no
SVD is run for it (its weights are still checked to be finite).

Example:
    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(input_dim=2, output_dim=2, horizon=8, n_obs_steps=2,
    ...     cond_dim=10, n_layer=2, n_head=2, n_emb=32, obs_as_cond=True, causal_attn=True)
    >>> sorted(score_blocks(m))
    ['decoder.layers.0', 'decoder.layers.1']
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..adapter import Adapter, Block, DenoiserInputs, get_adapter, get_submodule
from ..errors import InvalidValue, check_choice, check_int, check_type

ScoreMethod = Literal["svd", "bi", "magnitude", "random", "first"]
METHODS: tuple[str, ...] = ("svd", "bi", "magnitude", "random", "first")
SvdSolver = Literal["exact", "gram", "lowrank"]
SVD_SOLVERS: tuple[str, ...] = ("exact", "gram", "lowrank")
LOWRANK_OVERSAMPLE = 10  # extra random columns of svd_lowrank beyond the k values needed
_GRAM_BATCH_ELEMENTS = 2**25  # float64 elements stacked per batched Gram call (256 MB)


def svd_rank(s: Tensor, rank: int | None, energy: float, max_rank: int | None) -> int:
    """The truncation rank k for singular values ``s`` (descending).

    >>> svd_rank(torch.tensor([3.0, 1.0, 0.0]), None, 0.9, None)
    1
    """
    if rank is not None:
        return min(rank, s.numel())
    e = (s.double() ** 2).cumsum(0)
    total = e[-1]
    if total == 0:
        return 0
    k = int(torch.searchsorted(e / total, torch.tensor(energy, dtype=e.dtype)).item()) + 1
    k = min(k, s.numel())
    return k if max_rank is None else min(k, max_rank)


def svd_residual(
    w: Tensor, rank: int | None = None, energy: float = 0.9, max_rank: int | None = None
) -> float:
    """||W - U_k S_k V_k^T||_F, computed in float64 from the singular values.

    >>> round(svd_residual(torch.diag(torch.tensor([3.0, 2.0, 1.0])), rank=1), 6)
    2.236068
    """
    a = w.detach().to("cpu", torch.float64)
    if a.shape[0] < a.shape[1]:
        a = a.T  # same singular values; LAPACK's svd is several times faster when tall
    s = torch.linalg.svdvals(a)  # (min(m, n),)
    k = svd_rank(s, rank, energy, max_rank)
    return float(torch.sqrt((s[k:] ** 2).sum()))


def _residual_from_squares(s2: Tensor, rank: int | None, energy: float, max_rank: int | None):
    # s2: squared singular values (n,), descending, >= 0.
    k = svd_rank(s2.sqrt(), rank, energy, max_rank)
    return float(torch.sqrt(s2[k:].sum()))


def gram_residuals(
    mats: Sequence[Tensor],
    rank: int | None = None,
    energy: float = 0.9,
    max_rank: int | None = None,
) -> list[float]:
    """:func:`svd_residual` of each matrix from the eigenvalues of its Gram matrix (float64).

    Same-shape matrices (wide ones transposed) go through one batched matmul and one batched
    ``eigvalsh``; equal to :func:`svd_residual` up to rounding.

    >>> w = torch.diag(torch.tensor([3.0, 2.0, 1.0]))
    >>> [round(r, 6) for r in gram_residuals([w, w[:2]], rank=1)]
    [2.236068, 2.0]
    """
    out: list[float | None] = [None] * len(mats)
    by_shape: dict[tuple[int, int], list[int]] = {}
    tall = []
    for i, w in enumerate(mats):
        a = w.detach().to("cpu", torch.float64)
        a = a.T if a.shape[0] < a.shape[1] else a  # (m, n), m >= n: the Gram matrix is n x n
        tall.append(a)
        by_shape.setdefault(tuple(a.shape), []).append(i)
    for (m, n), idx in by_shape.items():
        per_call = max(1, _GRAM_BATCH_ELEMENTS // max(m * n, 1))
        for start in range(0, len(idx), per_call):
            chunk = idx[start : start + per_call]
            a = torch.stack([tall[i] for i in chunk])  # (G, m, n)
            lam = torch.linalg.eigvalsh(a.mT @ a)  # (G, n), ascending
            s2 = lam.flip(-1).clamp(min=0.0)  # (G, n): s_i^2, descending; rounding can dip < 0
            for j, i in enumerate(chunk):
                out[i] = _residual_from_squares(s2[j], rank, energy, max_rank)
    return [float(r) for r in out]  # type: ignore[arg-type]


def lowrank_residual(
    w: Tensor,
    rank: int | None = None,
    energy: float = 0.9,
    max_rank: int | None = None,
    *,
    niter: int = 4,
    seed: int = 0,
) -> float:
    """:func:`svd_residual` from the top singular values of a randomized SVD (approximate).

    Needs ``rank`` or ``max_rank`` (the randomized SVD finds only the top ``k + 10`` values).
    Seeded (``seed``) without touching the global RNG; runs the exact path when ``k + 10``
    reaches ``min(m, n)``.

    >>> w = torch.randn(200, 100, generator=torch.Generator().manual_seed(0))
    >>> abs(lowrank_residual(w, rank=5) / svd_residual(w, rank=5) - 1) < 0.01
    True
    """
    if rank is None and max_rank is None:
        raise InvalidValue(
            "max_rank",
            "an int >= 1 (or a fixed rank=) with svd_solver='lowrank': the randomized SVD "
            "finds only the top singular values",
            None,
        )
    a = w.detach().to("cpu", torch.float64)
    a = a.T if a.shape[0] < a.shape[1] else a
    k_cap = min(rank if rank is not None else max_rank, min(a.shape))  # type: ignore[type-var]
    q = k_cap + LOWRANK_OVERSAMPLE
    if q >= min(a.shape):
        return svd_residual(a, rank, energy, max_rank)
    total = float((a * a).sum())  # ||W||_F^2, exact
    if total == 0.0 or k_cap == 0:
        return total**0.5
    with torch.random.fork_rng(devices=[]):  # the caller's RNG stream stays as it was
        torch.manual_seed(seed)
        # float32: its rounding (1e-7) is far below the method's own error (about 1e-3 at
        # flat spectra), and the skinny matmuls run twice as fast as in float64.
        _, s, _ = torch.svd_lowrank(a.float(), q=q, niter=niter)  # s (q,), descending
    s2 = s.double() ** 2
    if rank is not None:
        k = k_cap
    else:
        reached = torch.searchsorted(s2.cumsum(0) / total, torch.tensor(energy, dtype=s2.dtype))
        k = min(int(reached) + 1, k_cap)  # not reached within q values: the cap applies
    return max(total - float(s2[:k].sum()), 0.0) ** 0.5


def _check_finite(name: str, w: Tensor) -> None:
    if w.ndim != 2:
        raise ValueError(
            f"scored matrix {name!r}: expected a 2-D weight, got shape {tuple(w.shape)}"
        )
    if not torch.isfinite(w).all():
        bad = int((~torch.isfinite(w)).sum())
        raise ValueError(
            f"scored matrix {name!r}: expected finite weights, got {bad} NaN/inf entries"
        )


@contextmanager
def preserved_modes(module: nn.Module) -> Iterator[None]:
    """Restore every submodule's ``training`` flag on exit."""
    modes = [(m, m.training) for m in module.modules()]
    try:
        yield
    finally:
        for m, training in modes:
            m.training = training


def _blocks(policy: nn.Module, adapter: Adapter, groups: Sequence[str] | None) -> list[Block]:
    all_groups = adapter.block_groups(policy)
    names = [g.name for g in all_groups]
    if groups is not None:
        unknown = sorted(set(groups) - set(names))
        if unknown:
            raise ValueError(f"groups: {unknown} are not block groups; the model has {names}")
    return [b for g in all_groups if groups is None or g.name in groups for b in g.blocks]


def _matrix_score(policy: nn.Module, adapter: Adapter, block: Block, fn, **kw) -> float:
    mats = adapter.score_matrices(policy, block)
    if not mats:
        raise ValueError(f"block {block.path!r}: the adapter lists no matrices to score")
    weights = adapter.matrix_weights(policy, block, list(mats)) or {}
    total = 0.0
    for name, w in mats.items():
        _check_finite(f"{block.path}.{name}", w)
        total += weights.get(name, 1.0) * fn(w, **kw)
    return total


def _svd_score(
    policy: nn.Module,
    adapter: Adapter,
    block: Block,
    solver: str,
    rank: int | None,
    energy: float,
    max_rank: int | None,
    niter: int,
    seed: int,
) -> float:
    mats = adapter.score_matrices(policy, block)
    if not mats:
        raise ValueError(f"block {block.path!r}: the adapter lists no matrices to score")
    weights = adapter.matrix_weights(policy, block, list(mats)) or {}
    for name, w in mats.items():
        _check_finite(f"{block.path}.{name}", w)
    # A zero weight adds exactly 0 to the sum: no SVD for it (unpicked MoE experts).
    todo = [(name, w) for name, w in mats.items() if weights.get(name, 1.0) != 0.0]
    if solver == "gram":
        residuals = gram_residuals([w for _, w in todo], rank, energy, max_rank)
    elif solver == "lowrank":
        residuals = [
            lowrank_residual(w, rank, energy, max_rank, niter=niter, seed=seed + i)
            for i, (_, w) in enumerate(todo)
        ]
    else:
        residuals = [svd_residual(w, rank, energy, max_rank) for _, w in todo]
    total = 0.0
    for (name, _), r in zip(todo, residuals):  # the listed order, as the other methods
        total += weights.get(name, 1.0) * r
    return total


def _block_influence(
    policy: nn.Module,
    adapter: Adapter,
    blocks: list[Block],
    calibration: Iterable[DenoiserInputs] | None,
) -> dict[str, float]:
    if calibration is None:
        raise ValueError("method='bi': pass calibration batches (an iterable of DenoiserInputs)")
    sums = {b.path: 0.0 for b in blocks}
    count = 0
    handles = []

    def hook_for(path: str):
        def hook(module, args, kwargs, out):
            x = adapter.block_identity(args, kwargs)
            y = out[0] if isinstance(out, tuple) else out
            cos = F.cosine_similarity(x.flatten(1).double(), y.flatten(1).double(), dim=-1)
            sums[path] += float((1.0 - cos).mean())

        return hook

    for b in blocks:
        handles.append(
            get_submodule(policy, b.path).register_forward_hook(hook_for(b.path), with_kwargs=True)
        )
    try:
        with preserved_modes(policy), torch.no_grad():
            policy.eval()
            for batch in calibration:
                if not isinstance(batch, DenoiserInputs):
                    raise TypeError(
                        f"calibration: expected DenoiserInputs items, got {type(batch).__name__}"
                    )
                adapter.denoise(policy, batch.sample, batch.t, batch.cond)
                count += 1
    finally:
        for h in handles:
            h.remove()
    if count == 0:
        raise ValueError("calibration: expected at least one batch, got none")
    return {p: s / count for p, s in sums.items()}


def score_blocks(
    policy: nn.Module,
    adapter: Adapter | str | None = None,
    method: ScoreMethod = "svd",
    *,
    rank: int | None = None,
    energy: float = 0.9,
    max_rank: int | None = None,
    calibration: Iterable[DenoiserInputs] | None = None,
    seed: int = 0,
    groups: Sequence[str] | None = None,
    svd_solver: SvdSolver = "exact",
    lowrank_niter: int = 4,
) -> dict[str, float]:
    """Importance of every block (block path -> score, higher = more important).

    Args:
        policy: the model (not modified).
        adapter: an adapter, its name, or None to look it up.
        method: one of ``svd`` (default), ``bi``, ``magnitude``, ``random``, ``first``.
        rank / energy / max_rank: the SVD truncation rule (fixed k, or energy fraction + cap).
        calibration: DenoiserInputs batches, for ``bi``.
        seed: for ``random`` (and the randomized SVD of ``svd_solver="lowrank"``).
        groups: restrict to these block groups.
        svd_solver: how ``svd`` finds singular values: ``exact`` (default), ``gram`` (same
            numbers up to rounding, faster) or ``lowrank`` (randomized, needs ``rank`` or
            ``max_rank``); see the module doc.
        lowrank_niter: power iterations of ``lowrank`` (more: closer to exact, slower).

    >>> from policyprune.adapters.dpt import TransformerForDiffusion
    >>> m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=4,
    ...     n_head=2, n_emb=16, causal_attn=True)
    >>> s = score_blocks(m, method="first")
    >>> s["decoder.layers.0"] > s["decoder.layers.3"]
    True
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {list(METHODS)}, got {method!r}")
    if not 0.0 < energy <= 1.0:
        raise ValueError(f"energy: expected a fraction in (0, 1], got {energy}")
    if rank is not None and rank < 0:
        raise ValueError(f"rank: expected an integer >= 0, got {rank}")
    check_type("svd_solver", svd_solver, str, f"one of {list(SVD_SOLVERS)}")
    check_choice("svd_solver", svd_solver, SVD_SOLVERS)
    check_int("lowrank_niter", lowrank_niter, low=0)
    if method == "svd" and svd_solver == "lowrank" and rank is None and max_rank is None:
        raise InvalidValue(
            "svd_solver",
            "'exact' or 'gram' when neither rank nor max_rank is set ('lowrank' finds only "
            "the top singular values, so it needs a fixed rank= or a max_rank= cap)",
            repr(svd_solver),
        )
    adapter = adapter if isinstance(adapter, Adapter) else get_adapter(adapter or policy)
    blocks = _blocks(policy, adapter, groups)
    if method == "svd":
        return {
            b.path: _svd_score(
                policy, adapter, b, svd_solver, rank, energy, max_rank, lowrank_niter, seed
            )
            for b in blocks
        }
    if method == "magnitude":
        return {
            b.path: _matrix_score(policy, adapter, b, lambda w: float(w.detach().double().norm()))
            for b in blocks
        }
    if method == "bi":
        return _block_influence(policy, adapter, blocks, calibration)
    if method == "random":
        g = torch.Generator().manual_seed(seed)
        values = torch.rand(len(blocks), generator=g, dtype=torch.float64)
        return {b.path: float(v) for b, v in zip(blocks, values)}
    # "first": strictly decreasing with depth inside each group.
    return {b.path: float(1.0 / (1 + b.index)) for b in blocks}


def normalize_scores(scores: Mapping[str, float], paths: Sequence[str]) -> list[float]:
    """p_i = I_i / sum_j I_j over ``paths`` (the blocks pruned together); errors on unknown paths.

    >>> normalize_scores({"a": 1.0, "b": 3.0}, ["a", "b"])
    [0.25, 0.75]
    """
    missing = [p for p in paths if p not in scores]
    if missing:
        raise ValueError(f"scores: no score for blocks {missing}; scored blocks: {sorted(scores)}")
    values = [float(scores[p]) for p in paths]
    if any(not torch.isfinite(torch.tensor(v)) or v < 0 for v in values):
        raise ValueError(f"scores for {list(paths)}: expected finite values >= 0, got {values}")
    total = sum(values)
    if total == 0:
        return [1.0 / len(values)] * len(values)
    return [v / total for v in values]
