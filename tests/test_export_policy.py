"""Policy-level export (issue #18 item 2): observations in, the executed action chunk out.

* the torch :class:`PolicyGraph` is the pieces called by hand (normalise -> encode -> sampler ->
  un-normalise -> executed steps);
* ONNX Runtime vs the torch policy, max abs err <= 1e-4 over 20 draws, for a Diffusion Policy
  low-dim checkpoint in the upstream layout (its normaliser and un-normaliser), DP-T image (a
  tiny encoder; the ``dp-t`` preset's ResNet-18 under ``slow``) and a small MDT-V with
  encoders in front of its hoisted condition encoder;
* the loop form (the sampler's steps as an ONNX ``Loop``) gives the unrolled form's actions;
* Core ML: the converted package has the policy's inputs and output (prediction on macOS only);
* bad input is refused naming the field, what was expected and what was received.
"""

from __future__ import annotations

import platform
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from test_dp_checkpoint import ACTION_DIM, HORIZON, OBS_DIM, TO, write_checkpoint
from torch import nn

import policyprune as pp
from policyprune.adapters.dpt import DPTAdapter, TransformerForDiffusion, load_checkpoint
from policyprune.adapters.dpt.checkpoint import Normalizer
from policyprune.adapters.dpt.presets import SpatialSoftmax
from policyprune.adapters.mdtv.adapter import MDTVAdapter
from policyprune.adapters.mdtv.presets import SMALL as MDTV_SMALL
from policyprune.adapters.mdtv.presets import CLIPTextLikeEncoder
from policyprune.adapters.mdtv.presets import build_denoiser as build_mdtv
from policyprune.bench.spec import Component, PolicySpec
from policyprune.deploy.onnx import ort_session, run_session
from policyprune.deploy.policy_graph import (
    AffineNormalizer,
    PolicyGraph,
    executed_steps,
    export_policy,
)
from policyprune.errors import InvalidType, InvalidValue
from policyprune.sampling import ConsistencySampler, DDIMSampler, DDPMSampler, DPMSolverSampler
from policyprune.sampling.schedules import DiscreteSchedule

TOL = 1e-4
DRAWS = 20  # the issue asks for parity on 20 draws
N_ACTION_STEPS = 4  # workspace_cfg()'s n_action_steps


def feeds(graph, batch: int, seed: int) -> dict[str, torch.Tensor]:
    return graph.example_inputs(batch, torch.Generator().manual_seed(seed))


def run_torch(graph, inputs) -> torch.Tensor:
    with torch.no_grad():
        return graph.eval()(*inputs.values())


# ---- Diffusion Policy low-dim, from an upstream-layout workspace checkpoint ------------------
@pytest.fixture(scope="module")
def dp_ckpt(tmp_path_factory):
    path = tmp_path_factory.mktemp("dp") / "latest.ckpt"
    write_checkpoint(path)
    return load_checkpoint(path)


def test_lowdim_policy_graph_is_the_pieces_by_hand(dp_ckpt):
    """normalize_obs -> sampler -> unnormalize_action -> [To - 1, To - 1 + Ta), as upstream's
    ``predict_action``, with the checkpoint's own Normalizer (not the graph's buffers)."""
    sampler = DDIMSampler(dp_ckpt.denoiser, DPTAdapter(), dp_ckpt.schedule, 4)
    graph = PolicyGraph.from_diffusion_policy(dp_ckpt, sampler)
    assert graph.input_names == ("obs", "noise") and graph.action_shape == (4, ACTION_DIM)
    gen = torch.Generator().manual_seed(0)
    obs, noise = torch.randn(3, TO, OBS_DIM, generator=gen), torch.randn(3, HORIZON, ACTION_DIM)
    with torch.no_grad():
        cond = {"cond": dp_ckpt.normalizer.normalize_obs(obs)}
        action = dp_ckpt.normalizer.unnormalize_action(sampler(noise, cond, None))
        want = action[:, TO - 1 : TO - 1 + N_ACTION_STEPS]
        got = graph(obs, noise)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    # the whole horizon when asked
    full = PolicyGraph.from_diffusion_policy(dp_ckpt, sampler, executed_only=False)
    with torch.no_grad():
        torch.testing.assert_close(full(obs, noise), action, rtol=0, atol=1e-6)


def test_lowdim_checkpoint_onnx_parity(dp_ckpt, tmp_path):
    sampler = DDIMSampler(dp_ckpt.denoiser, DPTAdapter(), dp_ckpt.schedule, 2)
    graph = PolicyGraph.from_diffusion_policy(dp_ckpt, sampler)
    result = export_policy(graph, tmp_path / "dp.onnx", parity_draws=DRAWS)
    assert result.parity.draws == DRAWS and result.parity.batches == (1, 3)
    assert result.parity.passed and result.parity.max_abs_err <= TOL
    assert [(t.name, t.shape) for t in result.spec.inputs] == [
        ("obs", ("batch", TO, OBS_DIM)),
        ("noise", ("batch", HORIZON, ACTION_DIM)),
    ]
    assert [(t.name, t.shape) for t in result.spec.outputs] == [
        ("action", ("batch", N_ACTION_STEPS, ACTION_DIM))
    ]
    assert result.nfe == 2 and "whole policy" in result.note
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dp.onnx"]  # no temp file left


@pytest.mark.slow
def test_loop_form_gives_the_unrolled_actions(dp_ckpt, tmp_path):
    """DDPM (step noise) on the checkpoint's policy: the loop file and the unrolled file give
    the same actions in ONNX Runtime, both match torch, and only the loop file has a Loop."""
    sampler = DDPMSampler(dp_ckpt.denoiser, DPTAdapter(), dp_ckpt.schedule, 10)
    graph = PolicyGraph.from_diffusion_policy(dp_ckpt, sampler)
    assert graph.input_names == ("obs", "noise", "step_noise")
    unrolled = export_policy(graph, tmp_path / "unrolled.onnx", parity_draws=DRAWS)
    looped = export_policy(graph, tmp_path / "loop.onnx", loop=True, parity_draws=DRAWS)
    for r in (unrolled, looped):
        assert r.parity.passed and r.parity.max_abs_err <= TOL
    assert [t.name for t in looped.spec.inputs] == [t.name for t in unrolled.spec.inputs]
    assert [(t.name, t.shape) for t in looped.spec.outputs] == [
        (t.name, t.shape) for t in unrolled.spec.outputs
    ]
    assert looped.spec.ops.get("Loop") == 1 and "Loop" not in unrolled.spec.ops
    assert looped.spec.size_bytes < unrolled.spec.size_bytes
    sessions = [ort_session(tmp_path / n, threads=1) for n in ("unrolled.onnx", "loop.onnx")]
    for batch, seed in ((1, 1), (4, 2)):
        inputs = feeds(graph, batch, seed)
        a, b = (run_session(s, inputs)[0] for s in sessions)
        np.testing.assert_allclose(b, a, atol=TOL, rtol=0)
        np.testing.assert_allclose(b, run_torch(graph, inputs).numpy(), atol=TOL, rtol=0)


# ---- DP-T image ------------------------------------------------------------------------------
class TinyImageEncoder(nn.Module):
    """The shape of Push-T's obs encoder at toy size: per frame a strided conv + spatial softmax
    keypoints + linear, then the agent position: (B, To, 3, H, W), (B, To, 2) -> (B, To, D)."""

    def __init__(self, feature_dim: int = 8) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 4, 4)
        self.pool = SpatialSoftmax(8, num_kp=4)
        self.proj = nn.Linear(8, feature_dim)

    def forward(self, image: torch.Tensor, agent_pos: torch.Tensor) -> torch.Tensor:
        b, t = image.shape[:2]
        feat = self.proj(self.pool(torch.relu(self.conv(image.flatten(0, 1)))))  # (B*To, F)
        return torch.cat([feat.reshape(b, t, -1), agent_pos], dim=-1)  # (B, To, F + 2)


def image_checkpoint():
    """What ``load_checkpoint`` returns for an image policy, read by attribute: the normaliser
    (image range [0, 1] -> [-1, 1], agent_pos and action affine), meta; the encoder is given
    by the caller (the reader does not load image checkpoints)."""
    g = torch.Generator().manual_seed(4)
    params = {
        "image": (torch.tensor([2.0]), torch.tensor([-1.0])),
        "agent_pos": (torch.rand(2, generator=g) + 0.5, torch.randn(2, generator=g)),
        "action": (torch.rand(2, generator=g) + 0.5, torch.randn(2, generator=g)),
    }
    meta = SimpleNamespace(
        n_obs_steps=2, n_action_steps=8, obs_as_cond=True, pred_action_steps_only=False
    )
    return SimpleNamespace(normalizer=Normalizer(params, {}), meta=meta, obs_encoder=None)


@pytest.fixture(scope="module")
def image_policy():
    torch.manual_seed(0)
    m = TransformerForDiffusion(2, 2, horizon=10, n_obs_steps=2, cond_dim=10, n_layer=2,
                                n_head=2, n_emb=32, causal_attn=True).eval()  # fmt: skip
    sampler = ConsistencySampler(m, DPTAdapter(), DiscreteSchedule.make(100), nfe=2)
    ckpt = image_checkpoint()
    observations = {"image": torch.rand(1, 2, 3, 24, 24), "agent_pos": torch.rand(1, 2, 2)}
    graph = PolicyGraph.from_diffusion_policy(
        ckpt, sampler, observations, encoder=TinyImageEncoder().eval()
    )
    return ckpt, sampler, graph


def test_image_policy_graph_is_the_pieces_by_hand(image_policy):
    ckpt, sampler, graph = image_policy
    assert graph.input_names == ("image", "agent_pos", "noise", "step_noise")
    inputs = feeds(graph, 3, 0)
    n = ckpt.normalizer
    with torch.no_grad():
        image = n.normalize("image", inputs["image"])
        agent_pos = n.normalize("agent_pos", inputs["agent_pos"])
        cond = {"cond": graph.front.encoders[0](image, agent_pos)}
        action = n.unnormalize("action", sampler(inputs["noise"], cond, inputs["step_noise"]))
    torch.testing.assert_close(run_torch(graph, inputs), action[:, 1:9], rtol=0, atol=1e-6)


def test_image_policy_onnx_parity(image_policy, tmp_path):
    _, _, graph = image_policy
    result = export_policy(graph, tmp_path / "img.onnx", parity_draws=DRAWS)
    assert result.parity.passed and result.parity.max_abs_err <= TOL
    assert [t.name for t in result.spec.inputs] == ["image", "agent_pos", "noise", "step_noise"]
    assert result.spec.outputs[0].shape == ("batch", 8, 2)
    assert result.spec.ops.get("Conv", 0) == 2  # the encoder (conv + keypoint conv) is inside


@pytest.mark.slow
def test_dp_t_preset_policy_onnx_parity(tmp_path):
    """The ``dp-t`` preset (ResNet-18 encoder, 8-layer DP-T) as a 2-step consistency policy,
    through PolicyGraph.from_spec with an agent_pos normaliser and an action un-normaliser."""
    from policyprune.adapters.dpt.presets import dp_t

    spec = dp_t().with_sampler("consistency", 2)
    agent_pos = AffineNormalizer(torch.tensor([0.5, 2.0]), torch.tensor([0.1, -0.3]))
    graph = PolicyGraph.from_spec(
        spec,
        normalizer={"agent_pos": agent_pos},
        unnormalizer=(torch.tensor([1.5, 0.7]), torch.tensor([0.2, 0.0])),
        action_steps=executed_steps(2, 8),
    )
    assert graph.input_names == ("image", "agent_pos", "noise", "step_noise")
    result = export_policy(graph, tmp_path / "dp_t.onnx", parity_draws=DRAWS)
    assert result.parity.passed and result.parity.max_abs_err <= TOL
    assert result.spec.outputs[0].shape == ("batch", 8, 2)
    assert result.spec.ops.get("Conv", 0) >= 20  # ResNet-18's convolutions


# ---- MDT-V: two encoders in front of the hoisted condition encoder ----------------------------
class TinyCameras(nn.Module):
    """Two camera frames (B, 2, 3, 32, 32) -> MDT-V's state tokens (B, 3, 384)."""

    def __init__(self) -> None:
        super().__init__()
        self.patch = nn.Conv2d(3, 16, 8, 8)
        self.proj = nn.Linear(2 * 16 * 16, 3 * 384)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b = images.shape[0]
        h = torch.relu(self.patch(images.flatten(0, 1)))  # (B*2, 16, 4, 4)
        return self.proj(h.reshape(b, -1)).reshape(b, 3, 384)


def tokens(batch: int = 1) -> torch.Tensor:
    ids = torch.zeros(batch, 8, dtype=torch.long)
    ids[:, :5] = torch.tensor([98, 5, 6, 7, 99])  # start, words, end (the largest id)
    return ids


@pytest.fixture(scope="module")
def mdtv_spec():
    policy = build_mdtv(MDTV_SMALL, seed=0)
    torch.manual_seed(1)
    cams = TinyCameras().eval()
    text = CLIPTextLikeEncoder(vocab=100, context=8, width=32, depth=1, heads=2).eval()
    encoders = [
        Component.from_module(
            "cameras", cams, {"images": torch.rand(1, 2, 3, 32, 32)}, output_names=("state_images",)
        ),
        Component.from_module("goal", text, {"tokens": tokens()}, output_names=("goal",)),
    ]
    spec = PolicySpec.from_policy(
        policy, MDTVAdapter(), sampler="consistency", nfe=2, encoders=encoders
    )
    return spec, cams, text


def mdtv_graph(spec):
    scale, offset = torch.rand(7) + 0.5, torch.randn(7)
    return PolicyGraph.from_spec(spec, unnormalizer=(scale, offset), action_steps=(0, 5))


def test_mdtv_policy_graph_is_the_pieces_by_hand(mdtv_spec):
    spec, cams, text = mdtv_spec
    graph = mdtv_graph(spec)
    assert graph.input_names == ("images", "tokens", "noise", "step_noise")
    assert graph.static == {"modality": "lang"}
    inputs = feeds(graph, 2, 0)
    un = graph.back.unnormalizer
    with torch.no_grad():
        cond = {"state_images": cams(inputs["images"]), "goal": text(inputs["tokens"])}
        cond["modality"] = "lang"
        action = un(spec.sampler(inputs["noise"], cond, inputs["step_noise"]))[:, :5]
    torch.testing.assert_close(run_torch(graph, inputs), action, rtol=0, atol=1e-6)
    # one module producing both keys from named observations: the same policy
    both = PolicyGraph(
        spec.sampler,
        {"images": inputs["images"][:1], "tokens": inputs["tokens"][:1]},
        encoders={("goal", "state_images"): (Both(cams, text), ["tokens", "images"])},
        unnormalizer=un,
        action_steps=(0, 5),
    )
    torch.testing.assert_close(run_torch(both, inputs), action, rtol=0, atol=1e-6)


class Both(nn.Module):
    def __init__(self, cams: nn.Module, text: nn.Module) -> None:
        super().__init__()
        self.cams, self.text = cams, text

    def forward(self, tokens: torch.Tensor, images: torch.Tensor):
        return self.text(tokens), self.cams(images)


@pytest.mark.slow
@pytest.mark.parametrize("loop", [False, True], ids=["unrolled", "loop"])
def test_mdtv_policy_onnx_parity(mdtv_spec, loop, tmp_path):
    """Unrolled and loop form; the loop form keeps MDT-V's prepare graph before the Loop and
    puts the policy's encoders before that."""
    graph = mdtv_graph(mdtv_spec[0])
    result = export_policy(graph, tmp_path / "mdtv.onnx", loop=loop, parity_draws=DRAWS)
    assert result.parity.passed and result.parity.max_abs_err <= TOL
    assert [(t.name, t.dtype) for t in result.spec.inputs] == [
        ("images", "float32"),
        ("tokens", "int64"),
        ("noise", "float32"),
        ("step_noise", "float32"),
    ]
    assert result.spec.outputs[0].shape == ("batch", 5, 7)
    assert result.spec.ops.get("Loop", 0) == (1 if loop else 0)


# ---- Core ML ---------------------------------------------------------------------------------
def tiny_lowdim(nfe: int = 2):
    torch.manual_seed(0)
    m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=5, n_layer=1,
                                n_head=2, n_emb=16, causal_attn=True).eval()  # fmt: skip
    sampler = ConsistencySampler(m, DPTAdapter(), DiscreteSchedule.make(100), nfe=nfe)
    return PolicyGraph(
        sampler,
        {"obs": torch.zeros(1, 2, 5)},
        encoders="obs",
        normalizer={"obs": (torch.rand(5) + 0.5, torch.randn(5))},
        unnormalizer=(torch.rand(2) + 0.5, torch.randn(2)),
        action_steps=executed_steps(2, 4),
    )


@pytest.mark.slow
def test_coreml_conversion_has_the_policy_io(tmp_path):
    result = export_policy(tiny_lowdim(), tmp_path / "p.mlpackage", "coreml", precision="fp32")
    spec = result.spec
    assert [(t.name, t.dtype, t.shape) for t in spec.inputs] == [
        ("obs", "float32", (1, 2, 5)),
        ("noise", "float32", (1, 8, 2)),
        ("step_noise", "float32", (1, 1, 8, 2)),
    ]
    assert [(t.name, t.dtype, t.shape) for t in spec.outputs] == [("action", "float32", (1, 4, 2))]
    assert spec.ops.get("linear", 0) > 0 and set(spec.weight_dtypes) == {"float32"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.mlpackage"]
    if platform.system() != "Darwin":
        assert result.parity is None and "needs macOS" in result.note
    else:
        assert result.parity is not None and result.parity.passed


# ---- bad input -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny():
    return tiny_lowdim()


def test_encoder_output_that_does_not_fit_the_sampler(tiny):
    with pytest.raises(InvalidValue) as err:
        PolicyGraph(tiny.sampler, {"state": torch.zeros(1, 2, 3)}, encoders=nn.Linear(3, 6))
    assert err.value.field == "encoders['cond']"
    assert str(err.value) == (
        "encoders['cond']: expected an output of shape (B, 2, 5) float32 (the sampler's "
        "conditioning 'cond'), got shape (1, 2, 6) float32"
    )
    with pytest.raises(InvalidType, match=r"encoders\['cond'\]: expected a tensor"):
        PolicyGraph(tiny.sampler, {"state": torch.zeros(1, 2, 5)}, encoders=lambda x: x.numpy())
    with pytest.raises(InvalidValue, match=r"expected 1 output tensor\(s\) \(for \['cond'\]\)"):
        PolicyGraph(tiny.sampler, {"state": torch.zeros(1, 2, 5)}, encoders=lambda x: (x, x))


@pytest.mark.parametrize(
    ("kwargs", "field", "message"),
    [
        ({"encoders": "state"}, "encoders['cond']", "the name of one observation"),
        ({"encoders": {"ctx": "obs"}}, "encoders['ctx']", "a conditioning key of the sampler"),
        ({"encoders": None}, "encoders", "none for 'cond'"),
        ({"normalizer": {"state": nn.Identity()}}, "normalizer['state']", "one of the obs"),
        ({"normalizer": lambda x: x[:, :1]}, "normalizer['obs']", "observation's shape"),
        ({"normalizer": lambda x: x @ torch.zeros(3, 3)}, "normalizer['obs']", "an error"),
        ({"normalizer": 3}, "normalizer", "a dict"),
        ({"unnormalizer": lambda a: a.sum(-1)}, "unnormalizer", "action's shape"),
        ({"unnormalizer": {"act": (1, 0)}}, "unnormalizer", "a field 'action'"),
        ({"action_steps": (1, 9)}, "action_steps", "stop <= 8"),
        ({"action_steps": (1.0, 4)}, "action_steps", "(start, stop) ints"),
        ({"batch_axes": {"image": 1}}, "batch_axes", "keys among the observations"),
    ],
)
def test_bad_pieces_are_named(tiny, kwargs, field, message):
    args = {"encoders": "obs", **kwargs}
    with pytest.raises((InvalidValue, InvalidType)) as err:
        PolicyGraph(tiny.sampler, {"obs": torch.zeros(1, 2, 5)}, **args)
    assert err.value.field == field and message in str(err.value), str(err.value)


def test_bad_observations_are_refused(tiny):
    with pytest.raises(InvalidType, match="observations: expected a non-empty dict"):
        PolicyGraph(tiny.sampler, [torch.zeros(1, 2, 5)], encoders="obs")
    with pytest.raises(InvalidValue, match=r"observations: .*unused \['extra'\]"):
        PolicyGraph(tiny.sampler, {"obs": torch.zeros(1, 2, 5), "extra": torch.zeros(1)},
                    encoders="obs")  # fmt: skip
    with pytest.raises(InvalidValue, match="the same batch size"):
        PolicyGraph(tiny.sampler, {"obs": torch.zeros(1, 2, 5), "b": torch.zeros(2, 1)},
                    encoders={"cond": (lambda o, b: o, ["obs", "b"])})  # fmt: skip
    with pytest.raises(ValueError, match="reserved names"):
        PolicyGraph(tiny.sampler, {"noise": torch.zeros(1, 2, 5)}, encoders="noise")
    with pytest.raises(TypeError, match="sampler interface"):
        PolicyGraph(nn.Linear(2, 2), {"obs": torch.zeros(1, 2, 5)})


def test_image_checkpoint_needs_example_observations(image_policy):
    ckpt, sampler, _ = image_policy
    with pytest.raises(InvalidValue, match="observations: expected example raw observations"):
        PolicyGraph.from_diffusion_policy(ckpt, sampler, encoder=TinyImageEncoder())
    with pytest.raises(InvalidType, match="ckpt: expected a Diffusion Policy checkpoint"):
        PolicyGraph.from_diffusion_policy(SimpleNamespace(normalizer=None), sampler)


def branching(x: torch.Tensor) -> torch.Tensor:
    return x * 2 if float(x.sum()) > 0 else x  # a Python branch on a value: cannot trace


def leaves_torch(x: torch.Tensor) -> torch.Tensor:
    return torch.tensor(x.tolist())  # traces element by element: the batch is baked in


class CountsCalls(nn.Module):
    """State outside torch: the trace holds the count it saw, eager runs move on."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        return x * self.calls


@pytest.mark.parametrize(
    ("piece", "fn", "why"),
    [
        ("normalizer", branching, "does not trace"),
        ("normalizer", leaves_torch, "does not trace (UserError: Constraints violated (batch)"),
        # on the action: the tiny random-weight denoiser barely reads its conditioning
        ("unnormalizer", CountsCalls(), "trace ignores its input"),
    ],
    ids=["branch", "tolist", "python-state"],
)
def test_untraceable_piece_is_named_and_nothing_is_written(tiny, piece, fn, why, tmp_path):
    graph = PolicyGraph(tiny.sampler, {"obs": torch.zeros(1, 2, 5)}, encoders="obs", **{piece: fn})
    with pytest.raises(InvalidValue) as err:
        export_policy(graph, tmp_path / "p.onnx", parity_draws=2)
    field = "normalizer['obs']" if piece == "normalizer" else piece
    assert err.value.field == field and why in str(err.value), str(err.value)
    assert "traceable module or function" in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_export_arguments_are_checked_before_tracing(tiny, tmp_path):
    with pytest.raises(InvalidValue, match="loop: .*ONNX only"):
        export_policy(tiny, tmp_path / "p.mlpackage", "coreml", loop=True)
    with pytest.raises(InvalidValue, match="precision"):
        export_policy(tiny, tmp_path / "p.onnx", precision="fp16")
    with pytest.raises(InvalidType, match="policy: expected a PolicyGraph"):
        export_policy(tiny.sampler, tmp_path / "p.onnx")
    with pytest.raises(InvalidValue, match="parity_draws"):
        export_policy(tiny, tmp_path / "p.onnx", parity_draws=0)
    graph = PolicyGraph(
        DPMSolverSampler(tiny.sampler.policy, DPTAdapter(), DiscreteSchedule.make(100), 3),
        {"obs": torch.zeros(1, 2, 5)},
        encoders="obs",
    )
    with pytest.raises(InvalidValue, match="loop: expected a sampler with a loop form"):
        export_policy(graph, tmp_path / "p.onnx", loop=True)
    assert list(tmp_path.iterdir()) == []


def test_gated_policy_is_refused(tmp_path):
    m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=5, n_layer=2,
                                n_head=2, n_emb=16, causal_attn=True)  # fmt: skip
    pp.insert_gates(m, pp.PruneConfig(scheme="1:2"))
    graph = PolicyGraph(
        ConsistencySampler(m, DPTAdapter(), DiscreteSchedule.make(100), nfe=1),
        {"obs": torch.zeros(1, 2, 5)},
        encoders="obs",
    )
    with pytest.raises(InvalidValue, match="prune gates"):
        export_policy(graph, tmp_path / "p.onnx")


def test_parity_of_actions_in_pixels_is_read_in_normalised_units(tmp_path):
    """Push-T actions are pixels (0-512): float32 rounding alone is ~5e-5 there, so the policy's
    parity multiplies its error by the un-normaliser's scale (the sampler's units), and says so;
    a graph whose error is real still fails."""
    torch.manual_seed(0)
    m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=5, n_layer=1,
                                n_head=2, n_emb=16, causal_attn=True).eval()  # fmt: skip
    sampler = ConsistencySampler(m, DPTAdapter(), DiscreteSchedule.make(100), nfe=2)
    scale = torch.tensor([1 / 256, 1 / 128])  # normalised = pixels * scale + offset
    graph = PolicyGraph(sampler, {"obs": torch.zeros(1, 2, 5)}, encoders="obs",
                        unnormalizer=(scale, torch.tensor([-1.0, -1.0])))  # fmt: skip
    np.testing.assert_allclose(graph.parity_scale(), scale.numpy())
    result = export_policy(graph, tmp_path / "px.onnx", parity_draws=4)
    assert result.parity.units == "normalised action" and result.parity.passed
    from policyprune.deploy.parity import check_parity

    off = check_parity(graph, lambda f: graph(*f.values()).detach().numpy() + 0.1, draws=2)
    # 0.1 pixel off is 0.1 / 256 = 3.9e-4 (dimension 0) and 7.8e-4 (dimension 1) normalised
    assert not off.passed and off.max_abs_err == pytest.approx(0.1 / 128, rel=1e-3)
    raw = PolicyGraph(sampler, {"obs": torch.zeros(1, 2, 5)}, encoders="obs")
    assert raw.parity_scale() is None and check_parity(raw, lambda f: raw(*f.values()).detach()
                                                       .numpy(), draws=1).units == "output"  # fmt: skip
