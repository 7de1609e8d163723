"""Adapter layer: discovery on DP-T, physical removal, registry errors, generic fallback."""

from __future__ import annotations

import copy
import subprocess
import sys

import pytest
import torch
from torch import nn

import policyprune as pp
from conftest import tiny_dpt, upstream_case
from policyprune.adapter import (
    Adapter,
    NoAdapterMatches,
    register_adapter,
    split_packed_qkv,
    unregister_adapter,
)
from policyprune.adapters.dpt import DPTAdapter, TransformerForDiffusion
from policyprune.generic import GenericAdapter


def test_dpt_discovery_groups_paths_and_matrices():
    m = tiny_dpt(4)
    adapter = pp.get_adapter(m)
    assert isinstance(adapter, DPTAdapter)
    (dec,) = adapter.block_groups(m)
    assert dec.name == "decoder" and dec.container == "decoder.layers"
    assert [b.path for b in dec.blocks] == [f"decoder.layers.{i}" for i in range(4)]
    mats = adapter.score_matrices(m, dec.blocks[2])
    assert sorted(mats) == sorted(
        [f"{a}.{p}" for a in ("self_attn", "multihead_attn") for p in "qkv"]
        + ["linear1", "linear2"]
    )
    assert all(mats[f"self_attn.{p}"].shape == (32, 32) for p in "qkv")
    assert mats["linear1"].shape == (128, 32) and mats["linear2"].shape == (32, 128)
    # q/k/v are views of the packed rows, in the order q, k, v.
    packed = m.decoder.layers[2].multihead_attn.in_proj_weight
    assert torch.equal(mats["multihead_attn.k"], packed[32:64])


def test_dpt_discovery_with_transformer_condition_encoder():
    m = tiny_dpt(3, n_cond_layers=2)
    groups = pp.get_adapter(m).block_groups(m)
    assert [(g.name, g.container, len(g)) for g in groups] == [
        ("encoder", "encoder.layers", 2),
        ("decoder", "decoder.layers", 3),
    ]
    mats = DPTAdapter().score_matrices(m, groups[0].blocks[1])
    assert sorted(mats) == ["linear1", "linear2", "self_attn.k", "self_attn.q", "self_attn.v"]


@pytest.mark.parametrize("case", ["pusht_lowdim_paper", "pusht_image_paper"])
def test_dpt_discovery_at_paper_config(case):
    kwargs = upstream_case("dpt", case)["kwargs"]
    m = TransformerForDiffusion(**kwargs)
    adapter = pp.get_adapter(m)
    (dec,) = adapter.block_groups(m)
    assert len(dec) == 8
    mats = adapter.score_matrices(m, dec.blocks[0])
    assert {k: tuple(v.shape) for k, v in mats.items()} == {
        **{f"{a}.{p}": (256, 256) for a in ("self_attn", "multihead_attn") for p in "qkv"},
        "linear1": (1024, 256),
        "linear2": (256, 1024),
    }
    inp = adapter.example_inputs(m, batch=2)
    assert inp.sample.shape == (2, kwargs["horizon"], 2)
    assert inp.cond["cond"].shape == (2, kwargs["n_obs_steps"], kwargs["cond_dim"])


def test_upstream_like_instance_matches_structurally():
    ours = tiny_dpt(2)
    # A class that is not ours (other name, other module), with the same attributes.
    upstream_cls = type(
        "TransformerForDiffusion",
        (nn.Module,),
        {
            "forward": TransformerForDiffusion.forward,
            "__module__": "diffusion_policy.model.diffusion.transformer_for_diffusion",
        },
    )
    up = copy.deepcopy(ours)
    up.__class__ = upstream_cls
    assert not isinstance(up, TransformerForDiffusion)
    assert pp.get_adapter(up).name == "dpt"


@pytest.mark.parametrize("keep", [[0, 2], [1], [3, 0]])
def test_physical_removal_equals_model_built_with_those_layers(keep):
    m = tiny_dpt(4).eval()
    adapter = pp.get_adapter(m)
    inp = adapter.example_inputs(m, batch=3, generator=torch.Generator().manual_seed(0))
    ref = tiny_dpt(len(keep)).eval()
    state = m.state_dict()
    for new, old in enumerate(sorted(keep)):
        for k, v in state.items():
            prefix = f"decoder.layers.{old}."
            if k.startswith(prefix):
                state[f"decoder.layers.{new}.{k[len(prefix) :]}"] = v
    ref.load_state_dict({k: v for k, v in state.items() if k in ref.state_dict()}, strict=True)
    adapter.remove_blocks(m, adapter.block_groups(m)[0], keep)
    assert len(m.decoder.layers) == len(keep) == m.decoder.num_layers
    with torch.no_grad():
        torch.testing.assert_close(
            adapter.denoise(m, inp.sample, inp.t, inp.cond),
            adapter.denoise(ref, inp.sample, inp.t, inp.cond),
            rtol=0,
            atol=0,
        )


@pytest.mark.parametrize("keep", [[], [0, 0], [7]])
def test_remove_blocks_rejects_bad_keep(keep):
    m = tiny_dpt(4)
    adapter = pp.get_adapter(m)
    with pytest.raises(ValueError, match="keep for group 'decoder'"):
        adapter.remove_blocks(m, adapter.block_groups(m)[0], keep)


def test_failed_lookup_names_class_adapters_and_how_to_register():
    class NotAPolicy(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(3, 3)

    with pytest.raises(ValueError) as err:
        pp.get_adapter(NotAPolicy())
    msg = str(err.value)
    assert "NotAPolicy" in msg
    assert "dpt: no `input_emb`" in msg
    assert "generic fallback" in msg
    assert "register_adapter" in msg


def test_lookup_by_name_and_bad_types():
    assert pp.get_adapter("dpt").name == "dpt"
    with pytest.raises(ValueError, match="adapter name: expected one of"):
        pp.get_adapter("no-such-family")
    with pytest.raises(TypeError, match="policy: expected an nn.Module"):
        pp.get_adapter(3.0)
    with pytest.raises(TypeError, match="expected an Adapter"):
        pp.register_adapter(object)


def test_register_custom_adapter_is_tried_first_when_it_matches():
    class Marked(nn.Module):
        pass

    class MarkedAdapter(Adapter):
        name = "test-marked"

        def match(self, policy):
            return None if isinstance(policy, Marked) else "not Marked"

    pp.register_adapter(MarkedAdapter, override=True)
    try:
        assert pp.get_adapter(Marked()).name == "test-marked"
        with pytest.raises(ValueError, match="already registered"):

            class Other(MarkedAdapter):
                pass

            pp.register_adapter(Other)
    finally:
        unregister_adapter("test-marked")


class MadeUpDiT(nn.Module):
    """A made-up transformer policy no bundled adapter knows."""

    def __init__(self, depth: int = 4, dim: int = 16):
        super().__init__()
        self.embed = nn.Linear(3, dim)
        self.stack = nn.Sequential(
            *[
                nn.TransformerEncoderLayer(dim, 2, 32, batch_first=True, dropout=0.0)
                for _ in range(depth)
            ]
        )
        self.head = nn.Linear(dim, 3)
        self.norms = nn.ModuleList([nn.LayerNorm(dim), nn.LayerNorm(dim)])  # no attention

    def forward(self, x, t, c):
        return self.head(self.stack(self.embed(x) + t[:, None, None] + c))


def test_generic_fallback_finds_attention_blocks():
    m = MadeUpDiT().eval()
    adapter = pp.get_adapter(m)
    assert isinstance(adapter, GenericAdapter)
    (g,) = adapter.block_groups(m)
    assert g.container == "stack" and len(g) == 4
    mats = adapter.score_matrices(m, g.blocks[0])
    assert sorted(mats) == ["linear1", "linear2", "self_attn.k", "self_attn.q", "self_attn.v"]
    x, t, c = torch.randn(2, 5, 3), torch.rand(2), torch.randn(2, 5, 16)
    out = adapter.denoise(m, x, t, {"c": c})
    assert out.shape == x.shape
    adapter.remove_blocks(m, g, [1, 3])
    assert len(m.stack) == 2 and adapter.denoise(m, x, t, {"c": c}).shape == x.shape
    # Gates work through the generic adapter too.
    scores = pp.score_blocks(m, adapter)
    assert sorted(scores) == ["stack.0", "stack.1"]


def test_split_packed_qkv_rejects_bad_shape():
    with pytest.raises(ValueError, match=r"expected shape \(3\*D, D\)"):
        split_packed_qkv(torch.zeros(4, 2), "attn")


@pytest.mark.slow
def test_import_policyprune_is_lean():
    code = (
        "import sys, policyprune, policyprune.adapters.dpt;"
        "heavy = [m for m in ('onnx', 'onnxruntime', 'coremltools', 'gym', 'gymnasium', 'gym_pusht',"
        " 'onnxscript', 'matplotlib') if m in sys.modules];"
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_adapter_contract_has_a_documented_default_for_everything_generic_code_calls():
    base = Adapter()
    m = tiny_dpt(2)
    assert base.presets() == {} and base.active_parameters(m) is None
    assert base.pruning_unit(m, DPTAdapter().block_groups(m)[0]) == 1
    with pytest.raises(NotImplementedError, match="example_inputs="):
        base.example_inputs(m)
    documented = Adapter.__doc__
    for method in (
        "pruning_unit", "presets", "active_parameters", "denoiser_module", "model_spec",
        "build_model",
    ):
        assert callable(getattr(Adapter, method)) and f"``{method}``" in documented


def test_generic_code_calls_adapters_only_through_the_contract():
    import re
    from pathlib import Path

    root = Path(pp.__file__).parent
    pattern = re.compile(r"(getattr|hasattr)\((self\.)?(adapter|ad|get_adapter\([^)]*\))\s*,")
    found = [
        f"{path.relative_to(root)}:{n}"
        for path in sorted(root.rglob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert not found, f"adapter attributes found by getattr/hasattr: {found}"


def test_bundled_adapters_win_over_a_catch_all_unless_priority_says_otherwise():
    class CatchAll(GenericAdapter):
        name = "test-catch-all"

        def match(self, policy):
            return None

    m = tiny_dpt(2)
    register_adapter(CatchAll)
    try:
        assert pp.get_adapter(m).name == "dpt"
        assert pp.available_adapters()[-1] == "test-catch-all"
        register_adapter(CatchAll, override=True, priority=1)
        assert pp.get_adapter(m).name == "test-catch-all"
        assert pp.available_adapters()[0] == "test-catch-all"
    finally:
        unregister_adapter("test-catch-all")
    assert pp.get_adapter(m).name == "dpt"


@pytest.mark.slow  # a fresh interpreter: the user's adapter is registered before the bundled load
def test_catch_all_registered_before_the_first_lookup_does_not_shadow_dpt():
    code = (
        "import policyprune as pp\n"
        "from policyprune.generic import GenericAdapter\n"
        "from policyprune.adapters.dpt import TransformerForDiffusion\n"
        "class CatchAll(GenericAdapter):\n"
        "    name = 'catch-all'\n"
        "pp.register_adapter(CatchAll)\n"
        "m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=2,"
        " n_head=2, n_emb=16, causal_attn=True)\n"
        "print(pp.get_adapter(m).name)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert out.stdout.split() == ["dpt"]


def test_no_adapter_error_keeps_every_reason_on_its_first_line():
    class NotAPolicy(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(3, 3)

    with pytest.raises(NoAdapterMatches) as err:
        pp.get_adapter(NotAPolicy())
    first = str(err.value).splitlines()[0]
    assert "dpt: no `input_emb`" in first and "generic fallback: found no" in first
    assert set(err.value.reasons) >= {"dpt", "mdtv", "mode", "generic fallback"}
