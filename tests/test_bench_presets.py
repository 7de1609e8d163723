"""The built-in DP-T presets match the paper configs (fixtures) and Table 1's parameter counts."""

from __future__ import annotations

import pytest
import torch

from conftest import upstream_case
from policyprune.adapters.dpt.presets import PRESETS, PUSHT_IMAGE, PUSHT_LOWDIM, PushTObsEncoder
from policyprune.cli import discover_presets


@pytest.mark.parametrize(
    ("kwargs", "case"), [(PUSHT_IMAGE, "pusht_image_paper"), (PUSHT_LOWDIM, "pusht_lowdim_paper")]
)
def test_denoiser_kwargs_are_the_fixture_configs(kwargs, case):
    assert kwargs == upstream_case("dpt", case)["kwargs"]


def test_dp_t_components_and_param_counts():
    spec = PRESETS["dp-t"]()
    assert spec.name == "dp-t" and spec.network_calls == 100 and spec.sampler_kind == "DDPMSampler"
    assert any("random weights" in n for n in spec.notes)
    enc, den = spec.components()
    assert (enc.name, den.name) == ("observation encoder", "denoiser")
    assert sum(p.numel() for p in spec.policy.parameters()) == 8_975_362  # fixture param_count
    n_enc = sum(p.numel() for p in enc.graph.parameters())
    assert 11.1e6 < n_enc < 11.3e6  # Table 1: IE 11.2 M
    assert tuple(enc.graph.example_inputs(3)["image"].shape) == (3, 2, 3, 96, 96)


@pytest.mark.slow
def test_obs_encoder_output_is_the_denoisers_condition():
    enc = PushTObsEncoder().eval()
    pos = torch.rand(2, 2, 2)
    with torch.no_grad():
        cond = enc(torch.rand(2, 2, 3, 96, 96), pos)
    assert cond.shape == (2, 2, 66)
    torch.testing.assert_close(cond[..., 64:], pos)  # agent position passes through


def test_lowdim_and_discovery():
    spec = PRESETS["dp-t-lowdim"](batch=2)
    assert spec.encoders == [] and spec.batch == 2
    assert sum(p.numel() for p in spec.policy.parameters()) == 8_965_122
    found = discover_presets()
    assert found["dp-t"][0] == "dpt" and found["dp-t-lowdim"][0] == "dpt"
