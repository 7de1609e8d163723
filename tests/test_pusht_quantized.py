"""The ONNX Runtime sampler that drives the quantised Push-T rollouts draws the torch policy's
noise: with an fp32 graph it gives the torch sampler's actions for the same generator."""

from __future__ import annotations

import pytest
import torch

import policyprune as pp
from benchmarks.pusht.quantized import OrtSampler
from policyprune.adapters.dpt import TransformerForDiffusion
from policyprune.sampling import DDIMSampler
from policyprune.sampling.schedules import DiscreteSchedule


def test_ort_sampler_draws_the_torch_samplers_noise(tmp_path):
    torch.manual_seed(0)
    m = TransformerForDiffusion(
        2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1, n_head=2, n_emb=16, causal_attn=True
    ).eval()
    s = DDIMSampler(
        m, pp.get_adapter(m), DiscreteSchedule.make(100, clip_sample=1.0), 2, clipped_eps=True
    )
    pp.export(s, tmp_path / "s.onnx", parity_draws=1)
    ort = OrtSampler(tmp_path / "s.onnx", tuple(s.action_shape))
    cond = {"cond": torch.randn(3, 2, 4)}
    got = ort.sample(cond, torch.Generator().manual_seed(7))
    want = s.sample(cond, generator=torch.Generator().manual_seed(7))
    assert torch.allclose(got, want, atol=1e-4)
    assert ort.eval() is ort


def test_ort_sampler_refuses_a_graph_with_other_inputs(tmp_path):
    torch.manual_seed(0)
    m = TransformerForDiffusion(
        2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1, n_head=2, n_emb=16, causal_attn=True
    ).eval()
    from policyprune.sampling import DDPMSampler

    s = DDPMSampler(m, pp.get_adapter(m), DiscreteSchedule.make(100, clip_sample=1.0), 2)
    pp.export(s, tmp_path / "ddpm.onnx", parity_draws=1)  # takes step_noise too
    with pytest.raises(ValueError, match="cond and noise"):
        OrtSampler(tmp_path / "ddpm.onnx", (8, 2))
