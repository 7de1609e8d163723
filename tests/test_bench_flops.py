"""FLOP counts equal hand-computed values (GFLOPs = 2 x MACs), attention included."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from policyprune.bench.flops import count_flops


def test_linear():
    b, i, o = 3, 17, 5
    assert count_flops(nn.Linear(i, o), torch.zeros(b, i)).flops == 2 * b * i * o
    # A sequence input (B, T, D) counts every token.
    assert count_flops(nn.Linear(i, o), torch.zeros(b, 4, i)).flops == 2 * b * 4 * i * o


@pytest.mark.parametrize("grad", [False, True])
def test_multihead_attention_counts_projections_and_attention(grad):
    b, lq, lk, d, h = 2, 5, 7, 32, 4
    mha = nn.MultiheadAttention(d, h, batch_first=True).eval()
    q, kv = torch.randn(b, lq, d), torch.randn(b, lk, d)
    expected = (
        2 * b * lq * d * d  # q projection
        + 2 * 2 * b * lk * d * d  # k and v projections
        + 2 * b * lq * lk * d  # q k^T over all heads (H * d/H = d)
        + 2 * b * lq * lk * d  # attn @ v
        + 2 * b * lq * d * d  # output projection
    )
    with torch.set_grad_enabled(grad):  # inference (fast path) and training paths alike
        assert count_flops(mha, q, kv, kv, need_weights=False).flops == expected
        assert count_flops(mha, q, kv, kv).flops == expected


def test_scaled_dot_product_attention():
    b, h, lq, lk, e, ev = 2, 3, 5, 6, 8, 4
    q, k, v = torch.randn(b, h, lq, e), torch.randn(b, h, lk, e), torch.randn(b, h, lk, ev)
    expected = 2 * b * h * lq * lk * e + 2 * b * h * lq * lk * ev
    assert count_flops(F.scaled_dot_product_attention, q, k, v).flops == expected
    assert count_flops(F.scaled_dot_product_attention, q, k, v, is_causal=True).flops == expected


def test_conv_and_settings_restored():
    fast = torch.backends.mha.get_fastpath_enabled()
    conv = nn.Conv2d(3, 8, 3, padding=1, bias=False)
    n = count_flops(conv, torch.zeros(1, 3, 10, 10))
    assert n.flops == 2 * 8 * 10 * 10 * 3 * 3 * 3 and n.macs == n.flops // 2
    assert torch.backends.mha.get_fastpath_enabled() == fast
