"""Shared test fixtures: tiny models, and the one place tests find the repository's data.

Every data file a test reads is committed in the repository (nothing outside it is read), so a
clone anywhere runs every test; a missing file fails the test that reads it, it never skips.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
# Upstream golden data (DP-T, MDT-V, MoDE): <family>/<case>/ as described in its README.
UPSTREAM = ROOT / "tests" / "fixtures" / "upstream"
# Push-T demonstrations and evaluation states, shared with the benchmark (see its README).
PUSHT_DATA = ROOT / "benchmarks" / "pusht" / "data"


def toy_gmm():
    """``benchmarks/toy/gmm.py`` (not a package) loaded once under one module name, so the toy
    tests share its classes and cached teacher."""
    import importlib.util
    import sys

    name = "policyprune_toy_gmm"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks/toy/gmm.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


PUSHT_LOWDIM = PUSHT_DATA / "pusht_expert_train.zarr"
PUSHT_IMAGE = PUSHT_DATA / "pusht_expert_train_img.zarr"
PUSHT_EVAL_STATES = PUSHT_DATA / "pusht_eval_states.json"


def upstream_case(family: str, case: str) -> dict[str, Any]:
    """``case.json`` of an upstream fixture case, e.g. ``upstream_case("mdtv", "small")``."""
    return json.loads((UPSTREAM / family / case / "case.json").read_text())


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


def tiny_mdtv(n_enc: int = 2, n_dec: int = 2, seed: int = 0, dropout: float = 0.0):
    """A width-32 MDT-V (CALVIN options: modality encoder, MLP goal, AdaLN) in its wrapper."""
    from policyprune.adapters.mdtv.model import GCDenoiser, MDTVTransformer

    torch.manual_seed(seed)
    inner = MDTVTransformer(
        obs_dim=16,
        goal_dim=12,
        device="cpu",
        n_obs_token=3,
        goal_conditioned=True,
        action_dim=7,
        proprio_dim=8,
        embed_dim=32,
        embed_pdrob=dropout,
        attn_pdrop=dropout,
        resid_pdrop=dropout,
        mlp_pdrop=dropout,
        n_dec_layers=n_dec,
        n_enc_layers=n_enc,
        n_heads=4,
        goal_seq_len=1,
        obs_seq_len=1,
        action_seq_len=10,
        goal_drop=dropout,
        use_ada_conditioning=True,
        use_modality_encoder=True,
        use_mlp_goal=True,
    )
    return GCDenoiser(inner, sigma_data=0.5)


def tiny_mode(n_layers: int = 4, seed: int = 0, dropout: float = 0.0):
    """A width-32 MoDE, 4 experts, top-2 routing, in its EDM wrapper."""
    from policyprune.adapters.mode.model import GCDenoiser, MoDeDiT

    torch.manual_seed(seed)
    inner = MoDeDiT(
        obs_dim=16,
        goal_dim=8,
        device="cpu",
        goal_conditioned=True,
        action_dim=3,
        embed_dim=32,
        embed_pdrob=dropout,
        attn_pdrop=dropout,
        n_layers=n_layers,
        n_heads=4,
        goal_seq_len=1,
        obs_seq_len=1,
        action_seq_len=5,
        state_dim=3,
        mlp_pdrop=dropout,
        goal_drop=dropout,
        num_experts=4,
        top_k=2,
    )
    return GCDenoiser(inner, sigma_data=0.5)


def randomize_gate_logits(gates, seed: int = 1) -> None:
    """Redraw every gate logit from N(0, 1), so a test's keep-mask is not the initial one."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for logit in gates.logits:
            logit.copy_(torch.randn(logit.shape, generator=g))


@pytest.fixture
def dpt4():
    """Four-layer tiny DP-T in eval mode."""
    return tiny_dpt(4).eval()
