"""Block importance: SVD residual against a float64 reference, baselines, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import policyprune as pp
from conftest import tiny_dpt
from policyprune.prune.scoring import normalize_scores, svd_rank, svd_residual


def reference_residual(w: np.ndarray, k: int) -> float:
    u, s, vt = np.linalg.svd(w.astype(np.float64), full_matrices=False)
    approx = (u[:, :k] * s[:k]) @ vt[:k]
    return float(np.linalg.norm(w.astype(np.float64) - approx))


@pytest.mark.parametrize("shape", [(16, 16), (24, 8), (8, 40)])
@pytest.mark.parametrize("k", [0, 1, 3, 7])
def test_svd_residual_equals_float64_reference(shape, k):
    w = torch.randn(*shape, generator=torch.Generator().manual_seed(k + shape[0]))
    assert svd_residual(w, rank=k) == pytest.approx(reference_residual(w.numpy(), k), rel=1e-6)


def test_energy_rank_rule_and_cap():
    s = torch.tensor([4.0, 2.0, 1.0, 1.0])  # energies 16, 4, 1, 1 of 22
    assert svd_rank(s, None, 0.7, None) == 1  # 16/22 = 0.727
    assert svd_rank(s, None, 0.9, None) == 2  # 20/22 = 0.909
    assert svd_rank(s, None, 0.95, None) == 3
    assert svd_rank(s, None, 0.95, 2) == 2
    w = torch.diag(s)
    assert svd_residual(w, energy=0.9) == pytest.approx(np.sqrt(2.0))


def test_svd_block_score_sums_the_listed_matrices():
    m = tiny_dpt(2)
    adapter = pp.get_adapter(m)
    block = adapter.block_groups(m)[0].blocks[1]
    expected = sum(
        reference_residual(w.detach().numpy(), 4) for w in adapter.score_matrices(m, block).values()
    )
    scores = pp.score_blocks(m, method="svd", rank=4)
    assert scores["decoder.layers.1"] == pytest.approx(expected, rel=1e-6)


def test_scores_are_plain_data_and_modes_restored():
    m = tiny_dpt(4).train()
    m.decoder.layers[1].eval()
    before = {k: v.clone() for k, v in m.state_dict().items()}
    adapter = pp.get_adapter(m)
    calib = [adapter.example_inputs(m, 2, torch.Generator().manual_seed(i)) for i in range(2)]
    for method in ("svd", "bi", "magnitude", "random", "first"):
        scores = pp.score_blocks(m, method=method, calibration=calib)
        assert list(scores) == [f"decoder.layers.{i}" for i in range(4)]
        assert all(isinstance(v, float) for v in scores.values())
    assert m.training and not m.decoder.layers[1].training and m.decoder.layers[0].training
    assert all(torch.equal(before[k], v) for k, v in m.state_dict().items())
    assert not m._forward_hooks and not m.decoder.layers[0]._forward_hooks


def test_baselines_behave():
    m = tiny_dpt(4)
    first = pp.score_blocks(m, method="first")
    assert list(first.values()) == sorted(first.values(), reverse=True)
    assert pp.score_blocks(m, method="random", seed=3) == pp.score_blocks(
        m, method="random", seed=3
    )
    assert pp.score_blocks(m, method="random", seed=3) != pp.score_blocks(
        m, method="random", seed=4
    )
    # Magnitude grows with the weights of a block.
    with torch.no_grad():
        m.decoder.layers[2].linear1.weight.mul_(10)
    mag = pp.score_blocks(m, method="magnitude")
    assert max(mag, key=mag.get) == "decoder.layers.2"


def test_block_influence_detects_a_near_identity_block():
    m = tiny_dpt(3).eval()
    with torch.no_grad():  # block 1 becomes (almost) the identity: zero its residual branches
        for lin in (
            m.decoder.layers[1].self_attn.out_proj,
            m.decoder.layers[1].multihead_attn.out_proj,
            m.decoder.layers[1].linear2,
        ):
            lin.weight.zero_()
            lin.bias.zero_()
    adapter = pp.get_adapter(m)
    calib = [adapter.example_inputs(m, 4, torch.Generator().manual_seed(0))]
    bi = pp.score_blocks(m, method="bi", calibration=calib)
    assert bi["decoder.layers.1"] < 1e-9 < min(bi["decoder.layers.0"], bi["decoder.layers.2"])


def test_bad_input():
    m = tiny_dpt(2)
    with pytest.raises(ValueError, match="method: expected one of"):
        pp.score_blocks(m, method="taylor")
    with pytest.raises(ValueError, match="pass calibration batches"):
        pp.score_blocks(m, method="bi")
    with pytest.raises(ValueError, match="energy: expected a fraction"):
        pp.score_blocks(m, energy=1.5)
    with pytest.raises(ValueError, match=r"groups: \['encoder'\] are not block groups"):
        pp.score_blocks(m, groups=["encoder"])
    with torch.no_grad():
        m.decoder.layers[1].linear1.weight[0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"decoder.layers.1.linear1.*1 NaN/inf"):
        pp.score_blocks(m)


def test_normalize_scores():
    assert normalize_scores({"a": 1.0, "b": 3.0}, ["a", "b"]) == [0.25, 0.75]
    with pytest.raises(ValueError, match=r"no score for blocks \['c'\]"):
        normalize_scores({"a": 1.0}, ["a", "c"])
    with pytest.raises(ValueError, match="expected finite values >= 0"):
        normalize_scores({"a": -1.0, "b": 1.0}, ["a", "b"])
