"""#16's "Done when" on models we did not write, with no adapter code beyond example inputs:
get_adapter -> score -> gates learn -> finalize (self-checked) -> save/load -> distill ->
NFE-4 sampler -> ONNX parity (self-written inline-attention DiT, ``nn.TransformerEncoder``),
and diffusers' PixArt as far as the NFE-4 sampler (its ONNX export fails inside torch.export)."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from policy_stand_ins import InlineDiT, TransformerEncoderPolicy, example
from torch import nn

import policyprune as pp
from policyprune.distill import ConsistencyDistiller
from policyprune.generic import GenericAdapter
from policyprune.inputs import with_example_inputs
from policyprune.sampling import DDIMSampler
from policyprune.sampling.schedules import DiscreteSchedule

HORIZON, ACTION, OBS = 8, 3, 5


def _train_gates(model: nn.Module, adapter, inp, steps: int = 3):
    """A few gate-training steps on a toy loss; returns the gate set (its logits moved)."""
    scores = pp.score_blocks(model, adapter)
    assert len(scores) == 4 and all(np.isfinite(v) for v in scores.values())
    gates = pp.insert_gates(
        model, pp.PruneConfig(scheme="1:2"), adapter, scores, example_inputs=inp
    )
    opt = torch.optim.AdamW(gates.param_groups(lr=1e-2))
    before = [lg.detach().clone() for lg in gates.logits]
    model.train()
    for step in range(steps):
        gates.step(step / max(steps - 1, 1))
        loss = adapter.denoise(model, inp.sample, inp.t, inp.cond).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert any(not torch.equal(a, b) for a, b in zip(before, gates.logits)), "gates did not learn"
    return gates


@pytest.mark.slow  # the ONNX export and parity runs take several seconds on a loaded machine
@pytest.mark.parametrize(
    "cls, group", [(InlineDiT, "trunk"), (TransformerEncoderPolicy, "encoder.layers")]
)
def test_generic_policy_goes_all_the_way_to_onnx(cls, group, tmp_path):
    from policyprune.deploy import SamplerGraph
    from policyprune.deploy.onnx import ort_session, run_session

    torch.manual_seed(0)
    model = cls(depth=4, dim=16, action=ACTION, obs=OBS)
    architecture = copy.deepcopy(model)  # a fresh model of the same class, for load_pruned
    inp = example(batch=2, horizon=HORIZON, action=ACTION, obs=OBS)
    adapter = pp.get_adapter(model)
    assert type(adapter) is GenericAdapter
    assert [(g.name, len(g)) for g in adapter.block_groups(model)] == [(group, 4)]

    _train_gates(model, adapter, inp)
    with torch.no_grad():
        gated = adapter.denoise(model.eval(), inp.sample, inp.t, inp.cond)
    pruned, result = pp.finalize(model)  # self-check on by default
    assert result.depth() == {group: 2}
    with torch.no_grad():
        torch.testing.assert_close(
            adapter.denoise(pruned.eval(), inp.sample, inp.t, inp.cond), gated, rtol=0, atol=1e-6
        )

    out = pp.save_pruned(pruned, result, tmp_path / "pruned")
    fresh = cls(depth=4, dim=16, action=ACTION, obs=OBS)
    fresh.load_state_dict(architecture.state_dict())
    student, again = pp.load_pruned(fresh, out)
    assert again == result
    with torch.no_grad():
        torch.testing.assert_close(
            adapter.denoise(student.eval(), inp.sample, inp.t, inp.cond), gated, rtol=0, atol=1e-6
        )

    # Distill the pruned student from the unpruned teacher: only example inputs are given.
    ex_adapter = with_example_inputs(adapter, inp)
    teacher = architecture.eval()
    distiller = ConsistencyDistiller(
        teacher, student, DiscreteSchedule.make(100), adapter=ex_adapter
    )
    opt = torch.optim.Adam(distiller.student.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(2)
    before = [p.detach().clone() for p in distiller.student.parameters()]
    for _ in range(3):
        batch = {
            "action": torch.randn(4, HORIZON, ACTION, generator=g),
            "cond": {"obs": torch.randn(4, OBS, generator=g)},
        }
        loss = distiller.loss(batch)
        assert torch.isfinite(loss), loss
        opt.zero_grad()
        loss.backward()
        opt.step()
        distiller.update_target()
    assert any(not torch.equal(a, b) for a, b in zip(before, distiller.student.parameters()))

    sampler = distiller.sampler(nfe=4)
    cond = {"obs": torch.randn(3, OBS, generator=g)}
    with torch.no_grad():
        actions = sampler.eval().sample(cond)
    assert actions.shape == (3, HORIZON, ACTION) and torch.isfinite(actions).all()

    res = pp.export(sampler, tmp_path / "s.onnx", example_inputs=inp, parity_draws=2)
    assert res.parity.passed and res.parity.max_abs_err <= 1e-4 and res.nfe == 4
    # Our own parity check: the same noise through ONNX Runtime and the torch sampler.
    graph = SamplerGraph(sampler, inp.cond, (HORIZON, ACTION))
    session = ort_session(res.path, threads=1)
    for b in (1, 3):
        feeds = graph.example_inputs(b, torch.Generator().manual_seed(10 + b))
        with torch.no_grad():
            ref = sampler.eval()(feeds["noise"], {"obs": feeds["obs"]}, feeds.get("step_noise"))
        got = run_session(session, feeds)[0]
        assert got.shape == (b, HORIZON, ACTION)
        np.testing.assert_allclose(got, ref.numpy(), atol=1e-4, rtol=0)


class PixArtPolicy(nn.Module):
    """A user's minimal wrapper: ``forward(sample, t, text)`` calls diffusers' PixArt transformer
    (tiny config, random weights); its ``transformer_blocks`` stay visible to the fallback."""

    def __init__(self) -> None:
        super().__init__()
        import diffusers  # the dev extra installs it

        self.transformer = diffusers.PixArtTransformer2DModel(
            num_attention_heads=2, attention_head_dim=8, in_channels=4, out_channels=4,
            num_layers=4, sample_size=8, patch_size=2, cross_attention_dim=16,
            caption_channels=12, norm_num_groups=1, use_additional_conditions=False,
        )

    def forward(self, sample, t, text):
        return self.transformer(
            sample, encoder_hidden_states=text, timestep=t,
            added_cond_kwargs={"resolution": None, "aspect_ratio": None}, return_dict=False,
        )[0]


@pytest.mark.slow  # importing diffusers and tracing PixArt take tens of seconds here
def test_diffusers_pixart_reaches_the_nfe4_sampler_and_its_onnx_export_fails(tmp_path):
    from policyprune.deploy import ExportError

    torch.manual_seed(0)
    model = PixArtPolicy()
    g = torch.Generator().manual_seed(0)
    inp = pp.DenoiserInputs(
        torch.randn(2, 4, 8, 8, generator=g), torch.tensor([3, 50]),
        {"text": torch.randn(2, 5, 12, generator=g)},
    )
    adapter = pp.get_adapter(model)
    assert type(adapter) is GenericAdapter
    assert [(gr.name, len(gr)) for gr in adapter.block_groups(model)] == [
        ("transformer.transformer_blocks", 4)
    ]
    _train_gates(model, adapter, inp)
    with torch.no_grad():
        gated = adapter.denoise(model.eval(), inp.sample, inp.t, inp.cond)
    pruned, result = pp.finalize(model)  # self-checked
    assert result.depth() == {"transformer.transformer_blocks": 2}
    assert len(pruned.transformer.transformer_blocks) == 2
    with torch.no_grad():
        torch.testing.assert_close(
            adapter.denoise(pruned.eval(), inp.sample, inp.t, inp.cond), gated, rtol=0, atol=1e-6
        )

    sampler = DDIMSampler(
        pruned.eval(), with_example_inputs(adapter, inp), DiscreteSchedule.make(100), nfe=4
    )
    noise = torch.randn(2, 4, 8, 8, generator=g)
    with torch.no_grad():
        actions = sampler(noise, inp.cond)
    assert actions.shape == (2, 4, 8, 8) and torch.isfinite(actions).all()

    # Observed with torch 2.13 / diffusers 0.43.0 / onnxruntime here: torch.export and the ONNX
    # conversion go through, the exported graph does not load in ONNX Runtime; export() says so
    # in an ExportError that carries ORT's own message:
    # "[ONNXRuntimeError] : 1 : FAIL : Load model from .../.s.<tmp>.onnx failed:Node
    #  (node_squeeze) Op (Squeeze) [ShapeInferenceError] Dimension of input 1 must be 1
    #  instead of 16"
    with pytest.raises(ExportError, match="does not load in ONNX Runtime.*ShapeInferenceError"):
        pp.export(sampler, tmp_path / "s.onnx", example_inputs=inp, parity_draws=1)
    assert not (tmp_path / "s.onnx").exists()  # atomic: no half-written file
