"""Shared test fixtures: tiny models and the location of ../shared."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
FIXTURES = SHARED / "fixtures" / "upstream"


def tiny_dpt(n_layer: int = 4, n_cond_layers: int = 0, causal: bool = True, seed: int = 0):
    """A small DP-T (width 32) built deterministically."""
    from policyprune.adapters.dpt import TransformerForDiffusion

    torch.manual_seed(seed)
    return TransformerForDiffusion(
        input_dim=2,
        output_dim=2,
        horizon=8,
        n_obs_steps=2,
        cond_dim=10,
        n_layer=n_layer,
        n_head=2,
        n_emb=32,
        p_drop_emb=0.0,
        p_drop_attn=0.0,
        causal_attn=causal,
        time_as_cond=True,
        obs_as_cond=True,
        n_cond_layers=n_cond_layers,
    )


@pytest.fixture
def dpt4():
    """Four-layer tiny DP-T in eval mode."""
    return tiny_dpt(4).eval()
