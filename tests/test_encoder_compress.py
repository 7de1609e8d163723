"""Observation-encoder compression (policyprune.prune.encoder): channel width pruning of a
ResNet-with-GroupNorm encoder, feature distillation onto the unpruned encoder, and int8 ONNX.

Pruning: the output shape is kept (the head is ignored), the original is untouched, params fall
as ``(1 - ratio) ** 2``, every GroupNorm keeps its groups and loses the same number of channels
in each (its least important ones), a spatial-softmax keypoint layer is left alone and said to
be, and the result is deterministic. Distillation: the feature error falls in a few steps, the
teacher is never changed, and ``fit`` resumes it bit for bit. Bad arguments name their field.
"""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch import nn

from policyprune.adapters.dpt.presets import BasicBlock, PushTObsEncoder, SpatialSoftmax
from policyprune.errors import InvalidType, InvalidValue
from policyprune.prune import EncoderDistiller, EncoderPruneReport, prune_encoder_channels
from policyprune.train import fit


class SmallResNet(nn.Module):
    """A ResNet-18-style encoder at toy size: stem, two basic blocks (the family's, with
    ``GroupNorm(C // 16, C)``), global pool and a linear head to ``dim`` features."""

    def __init__(self, dim: int = 16, keypoints: bool = False) -> None:
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, 32, 3, 1, 1, bias=False), nn.GroupNorm(2, 32))
        self.blocks = nn.Sequential(BasicBlock(32, 32), BasicBlock(32, 64, stride=2))
        self.pool = SpatialSoftmax(64, 8) if keypoints else nn.AdaptiveAvgPool2d(1)
        self.head = nn.Linear(16 if keypoints else 64, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.blocks(torch.relu(self.stem(x)))  # (B, 64, H/2, W/2)
        return self.head(self.pool(h).flatten(1))  # (B, dim)


def _encoder(seed: int = 0, **kwargs) -> SmallResNet:
    torch.manual_seed(seed)
    return SmallResNet(**kwargs).eval()


def _images(n: int = 4, seed: int = 1) -> torch.Tensor:
    return torch.rand(n, 3, 16, 16, generator=torch.Generator().manual_seed(seed))


def _n(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


@pytest.mark.parametrize("ratio", [0.25, 0.5, 0.75])
def test_pruning_keeps_the_output_and_groupnorm_and_cuts_params_quadratically(ratio):
    enc = _encoder()
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    x = _images()
    small, report = prune_encoder_channels(enc, x[:1], ratio)
    assert isinstance(report, EncoderPruneReport)
    assert small(x).shape == enc(x).shape == (4, 16)
    assert report.output_shapes == ((1, 16),)
    # the original is the teacher: not a value or a shape changed
    assert all(torch.equal(v, enc.state_dict()[k]) for k, v in before.items())
    assert enc.stem[0].out_channels == 32
    # every channel dimension lost its share (rounded to multiples of lcm(8, groups))
    assert report.channels["stem.0"] == (32, 32 - round(32 * ratio / 8) * 8)
    assert report.channels["blocks.1.conv1"][0] == 64
    assert report.in_channels == {"head": (64, report.channels["blocks.1.conv2"][1])}
    for name, m in small.named_modules():
        if isinstance(m, nn.GroupNorm):
            assert m.num_groups == dict(enc.named_modules())[name].num_groups
            assert m.num_channels % m.num_groups == 0 and m.weight.numel() == m.num_channels
    assert report.params_before == _n(enc) and report.params_after == _n(small)
    # a conv stack's params scale with in x out channels; the head's bias and the stem's
    # 3 input channels keep the fraction a little above (1 - ratio) ** 2
    assert (1 - ratio) ** 2 <= report.param_fraction < (1 - ratio) ** 2 + 0.06
    assert torch.isfinite(small(x)).all()


def test_pruning_is_deterministic_and_a_zero_ratio_changes_nothing():
    enc = _encoder()
    a, ra = prune_encoder_channels(enc, _images(1), 0.5)
    b, rb = prune_encoder_channels(enc, _images(1, seed=7), 0.5)  # inputs only trace
    assert ra == rb
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())
    same, r0 = prune_encoder_channels(enc, _images(1), 0.0)
    assert r0.channels == {} and r0.param_fraction == 1.0
    assert torch.equal(same(_images()), enc(_images()))


def test_each_groupnorm_group_keeps_its_own_most_important_channels():
    torch.manual_seed(0)
    enc = nn.Sequential(
        nn.Conv2d(3, 16, 3, padding=1, bias=False), nn.GroupNorm(4, 16), nn.ReLU(),
        nn.Conv2d(16, 8, 1, bias=False), nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(8, 4),
    )  # fmt: skip
    # channel i's weights (its conv row and its column in the next conv) have size scale[i]:
    # group g holds channels 4g..4g+3; group 0 has three large channels and group 3 one, so
    # a ranking over all 16 would keep channel 2 and drop 15, a per-group one the reverse
    scale = torch.tensor([0.01 * (1 + i / 100) for i in range(16)])
    scale[[0, 1, 2, 5, 7, 10, 11, 12]] = torch.tensor([30.0, 20, 10, 10.2, 10.5, 10.1, 11, 10.3])
    with torch.no_grad():
        enc[0].weight.copy_(scale[:, None, None, None].expand_as(enc[0].weight))
        enc[3].weight.copy_(scale[None, :, None, None].expand_as(enc[3].weight))
    small, report = prune_encoder_channels(enc, torch.rand(1, 3, 8, 8), 0.5, round_to=4)
    assert report.channels["0"] == (16, 8) and report.norm_groups == {"1": 4}
    kept = [i for i in range(16) if (small[0].weight[:, 0, 0, 0] == scale[i]).any()]
    assert kept == [0, 1, 5, 7, 10, 11, 12, 15]
    assert torch.equal(small[1].weight, enc[1].weight[kept])
    # the next conv lost the same input channels (and half of its own outputs: 8 -> 4)
    assert small[3].weight.shape == (4, 8, 1, 1)
    assert torch.equal(small[3].weight[0, :, 0, 0], scale[kept])


def test_rounding_never_breaks_groups_and_keeps_at_least_one_unit():
    enc = _encoder()
    small, report = prune_encoder_channels(enc, _images(1), 0.9, round_to=8)
    # 32 channels in 2 groups, 64 in 4: lcm(8, groups) = 8 channels kept at least
    assert report.channels["stem.0"] == (32, 8)
    assert report.channels["blocks.1.conv1"] == (64, 8)
    small, report = prune_encoder_channels(enc, _images(1), 0.5, round_to=12)
    # lcm(12, 2) = 12: 16 kept of 32 rounds to 12; lcm(12, 4) = 12: 32 of 64 rounds to 36
    assert report.channels["stem.0"] == (32, 12)
    assert report.channels["blocks.1.conv1"] == (64, 36)
    assert small(_images()).shape == (4, 16)


def test_a_spatial_softmax_keypoint_layer_is_left_alone_and_reported():
    enc = _encoder(keypoints=True)
    small, report = prune_encoder_channels(enc, _images(1), 0.5)
    assert "pool.keypoints" in report.skipped and "reshape" in report.skipped["pool.keypoints"]
    assert small.pool.keypoints.out_channels == 8
    assert report.in_channels["pool.keypoints"] == (64, 32)
    assert small(_images()).shape == (4, 16)


def test_multi_input_encoders_and_the_family_resnet18():
    enc = PushTObsEncoder().eval()
    ex = (torch.rand(1, 2, 3, 96, 96), torch.rand(1, 2, 2))
    small, report = prune_encoder_channels(enc, ex, 0.75)
    assert report.channels["backbone.stem.0"] == (64, 16)
    assert report.channels["backbone.layers.3.1.conv2"] == (512, 128)
    assert report.norm_groups["backbone.layers.3.1.norm2"] == 32
    assert 0.05 < report.param_fraction < 0.08
    assert small(*ex).shape == (1, 2, 66)
    # the agent position passes through untouched
    assert torch.equal(small(*ex)[..., 64:], ex[1])
    kw, _ = prune_encoder_channels(enc, {"image": ex[0], "agent_pos": ex[1]}, 0.75)
    assert all(torch.equal(v, kw.state_dict()[k]) for k, v in small.state_dict().items())


@pytest.mark.parametrize(
    "kwargs, error, field",
    [
        ({"ratio": 1.0}, InvalidValue, "ratio"),
        ({"ratio": -0.1}, InvalidValue, "ratio"),
        ({"ratio": float("nan")}, InvalidValue, "ratio"),
        ({"ratio": "0.5"}, InvalidType, "ratio"),
        ({"ratio": True}, InvalidType, "ratio"),
        ({"round_to": 0}, InvalidValue, "round_to"),
        ({"round_to": 8.0}, InvalidType, "round_to"),
        ({"example_inputs": [1, 2]}, InvalidType, "example_inputs"),
        ({"example_inputs": "images"}, InvalidType, "example_inputs"),
        ({"example_inputs": torch.rand(1, 5, 16, 16)}, InvalidValue, "example_inputs"),
        ({"ignored_layers": [nn.Linear(2, 2)]}, InvalidValue, "ignored_layers[0]"),
        ({"ignored_layers": ["no.such"]}, InvalidValue, "ignored_layers[0]"),
        ({"ignored_layers": [3]}, InvalidType, "ignored_layers[0]"),
        ({"ignored_layers": []}, InvalidValue, "ignored_layers"),  # the head gets pruned
    ],
)
def test_bad_arguments_name_their_field(kwargs, error, field):
    enc = _encoder()
    args = {"example_inputs": _images(1), "ratio": 0.5, **kwargs}
    with pytest.raises(error) as e:
        prune_encoder_channels(enc, **args)
    assert e.value.field == field
    assert str(e.value).startswith(f"{field}: expected")
    assert e.value.expected and e.value.got is not None


def test_the_encoder_argument_must_be_a_module():
    with pytest.raises(InvalidType, match="encoder: expected an nn.Module"):
        prune_encoder_channels(lambda x: x, _images(1), 0.5)  # type: ignore[arg-type]


# ---- distillation ------------------------------------------------------------------------------
def _distiller(seed: int = 0, ratio: float = 0.5, **kwargs) -> EncoderDistiller:
    teacher = _encoder(seed)
    student, _ = prune_encoder_channels(teacher, _images(1), ratio)
    return EncoderDistiller(teacher, student, **kwargs)


def test_feature_distillation_lowers_the_feature_error_and_leaves_the_teacher():
    d = _distiller()
    teacher_state = {k: v.clone() for k, v in d.teacher.state_dict().items()}
    train = [_images(16, seed=s) for s in range(4)]
    held = [_images(32, seed=99)]
    pruned_only = d.evaluate(held)
    opt = torch.optim.Adam(d.student.parameters(), 3e-3)
    for step in range(40):
        opt.zero_grad()
        d.loss(train[step % 4]).backward()
        opt.step()
    after = d.evaluate(held)
    assert after["mse"] < 0.2 * pruned_only["mse"]
    assert after["cosine"] > pruned_only["cosine"] and after["samples"] == 32
    assert d.steps == 40 and set(d.last) == {"mse", "cosine"}
    assert all(torch.equal(v, d.teacher.state_dict()[k]) for k, v in teacher_state.items())
    assert all(p.grad is None for p in d.teacher.parameters())


def test_banked_targets_standardisation_and_the_cosine_term():
    d = _distiller(cosine_weight=0.5)
    x = _images(8)
    bank = d.targets(x)
    assert torch.equal(bank["target"], d.teacher(x).detach())
    raw = d.loss(bank)
    assert torch.allclose(raw, d.loss(x))
    mean, std = d.standardize_from([bank])
    assert mean.shape == std.shape == (16,) and (std > 0).all()
    want = ((d.student(x) - mean) / std - (d.teacher(x) - mean) / std).pow(2).mean()
    assert torch.allclose(d.loss(bank) - 0.5 * (1 - d.last["cosine"]), want, atol=1e-6)
    same = EncoderDistiller(d.teacher, copy.deepcopy(d.teacher))
    same.standardize_from([x])
    assert same.loss(x).item() == 0.0


def test_distiller_inputs_and_errors():
    d = _distiller()
    with pytest.raises(InvalidValue, match="student: expected a separate"):
        EncoderDistiller(d.teacher, d.teacher)
    with pytest.raises(InvalidValue, match="cosine_weight"):
        EncoderDistiller(d.teacher, d.student, cosine_weight=-1.0)
    with pytest.raises(InvalidType, match="features"):
        EncoderDistiller(d.teacher, d.student, features="first")  # type: ignore[arg-type]
    with pytest.raises(InvalidValue, match="batch: expected the encoder's inputs"):
        d.loss({"images": _images()})
    with pytest.raises(InvalidType, match="batch"):
        d.loss(3)
    wrong = EncoderDistiller(d.teacher, nn.Sequential(nn.Flatten(), nn.LazyLinear(8)))
    with pytest.raises(InvalidValue, match="student output: expected the teacher's feature"):
        wrong.loss(_images())
    with pytest.raises(InvalidValue, match="batches: expected at least one batch"):
        d.evaluate([])
    picked = EncoderDistiller(d.teacher, d.student, features=lambda out: out[:, :4])
    assert picked.teacher_features(_images()).shape == (4, 4)


def test_save_and_load_continue_bit_identically(tmp_path):
    data = [_images(8, seed=s) for s in range(3)]

    def run(d, opt, steps):
        for _ in range(steps):
            opt.zero_grad()
            d.loss(data[d.steps % 3]).backward()
            opt.step()

    d = _distiller()
    d.standardize_from(data)
    opt = torch.optim.Adam(d.student.parameters(), 1e-3)
    run(d, opt, 3)
    d.save(tmp_path / "ck", opt)
    run(d, opt, 3)
    want = [p.detach().clone() for p in d.student.parameters()]

    d2 = _distiller()  # pruning is deterministic: the same student architecture
    opt2 = torch.optim.Adam(d2.student.parameters(), 1e-3)
    d2.load(tmp_path / "ck", opt2)
    assert d2.steps == 3 and d2.stats is not None
    assert torch.equal(d2.stats[0], d.stats[0])  # type: ignore[index]
    run(d2, opt2, 3)
    assert all(torch.equal(a, b) for a, b in zip(want, d2.student.parameters()))
    with pytest.raises(InvalidValue, match="format"):
        d2.load_state_dict({"student": {}, "meta": {"format": "other"}})


def test_fit_resumes_a_killed_distillation_bit_identically(tmp_path):
    data = [_images(8, seed=s) for s in range(3)]

    def run(ckpt, stop=None, resume=None):
        d = _distiller()
        opt = torch.optim.Adam(d.student.parameters(), 1e-3)
        losses = fit(
            d.student, d.loss, data, opt, 7, state={"distiller": d}, checkpoint=ckpt,
            checkpoint_every=2, stop=stop, resume=resume, progress=False,
        )  # fmt: skip
        return d, losses

    full, losses_full = run(tmp_path / "a")
    run(tmp_path / "b", stop=lambda done: done == 4)
    torch.manual_seed(123)  # a new process: the global RNG is elsewhere
    resumed, losses_res = run(tmp_path / "b", resume=True)
    assert losses_res == losses_full and len(losses_full) == 7
    assert resumed.steps == full.steps == 7
    for (name, a), b in zip(
        full.student.state_dict().items(), resumed.student.state_dict().values()
    ):
        assert torch.equal(a, b), name


# ---- int8 --------------------------------------------------------------------------------------
@pytest.mark.slow
def test_the_pruned_encoder_exports_to_onnx_and_quantises(tmp_path):
    import numpy as np

    from policyprune.deploy import export_onnx, ort_session
    from policyprune.deploy.quantize import calibration_feeds, quantize_onnx
    from policyprune.deploy.wrap import TensorCall

    enc = _encoder(keypoints=True)
    small, _ = prune_encoder_channels(enc, _images(1), 0.5)
    graph = TensorCall(small.eval(), {"image": _images(1)}, ("features",))
    spec = export_onnx(graph, tmp_path / "enc.onnx")
    assert "Conv" in spec.ops
    x = _images(6, seed=5).numpy()
    fp32 = ort_session(tmp_path / "enc.onnx", threads=1).run(None, {"image": x})[0]
    assert np.allclose(fp32, small(torch.from_numpy(x)).detach().numpy(), atol=1e-4)
    calib = calibration_feeds(tmp_path / "enc.onnx", {"image": _images(32, seed=6).numpy()})
    for precision in ("int8-static", "int8-dynamic"):
        kw = {"calibration": calib} if precision == "int8-static" else {}
        r = quantize_onnx(tmp_path / "enc.onnx", tmp_path / f"{precision}.onnx", precision, **kw)
        got = ort_session(r.path, threads=1).run(None, {"image": x})[0]
        assert got.shape == fp32.shape and np.isfinite(got).all()
        # reported, not bounded tight: int8 error depends on the weights
        print(f"{precision}: rel err {r.rel_err:.3g} (random feeds), size {r.compression:.1f}x")
        assert math.isfinite(r.rel_err) and r.size_bytes < r.source_size_bytes
