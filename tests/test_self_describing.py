"""Self-describing saves (issue #19 item 2): ``prune.json`` carries the family, the unpruned
model's constructor arguments, the schedule and the sampler settings, so ``load_pruned(dir)``
needs nothing else for the bundled families and ``policyprune export DIR`` bakes in (and
prints) the saved schedule."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch
from torch import nn

import policyprune as pp
from conftest import tiny_dpt, tiny_mdtv, tiny_mode
from policyprune.cli import main
from policyprune.errors import CorruptArtifact, InvalidType, InvalidValue
from policyprune.sampling.schedules import DiscreteSchedule, EDMSchedule

FAMILIES = {
    # name: (factory, scheme, schedule, sampler settings)
    "dpt": (
        lambda: tiny_dpt(4, seed=5),
        "1:2",
        DiscreteSchedule.make(50, "linear", clip_sample=1.0),
        {"kind": "consistency", "nfe": 2, "skip": 5},
    ),
    "mdtv": (
        lambda: tiny_mdtv(2, 4, seed=5),
        {"encoder": "1:2", "decoder": "2:4"},
        EDMSchedule.karras(6),
        {"kind": "edm", "nfe": 3},
    ),
    "mode": (
        lambda: tiny_mode(4, seed=5),
        "2:4",
        EDMSchedule.exponential(8, sigma_data=0.25),
        {"kind": "consistency", "nfe": 2, "skip": 2},
    ),
}


def pruned(family: str) -> tuple[nn.Module, pp.PruneResult]:
    make, scheme, _, _ = FAMILIES[family]
    model = make().eval()
    result = pp.selection_result(model, scheme, method="svd")
    pp.apply_prune(model, result)
    with torch.no_grad():  # fine-tuned weights, not the fresh ones, must come back
        for p in model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return model, result


def outputs(model: nn.Module, reference: nn.Module) -> torch.Tensor:
    adapter = pp.get_adapter(reference)
    inp = adapter.example_inputs(reference, batch=3, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        return adapter.denoise(model.eval(), inp.sample, inp.t, inp.cond)


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_each_bundled_family_loads_from_its_directory_alone(family, tmp_path):
    model, result = pruned(family)
    _, _, schedule, sampler = FAMILIES[family]
    out = pp.save_pruned(model, result, tmp_path / family, schedule=schedule, sampler=sampler)
    loaded, again = pp.load_pruned(out)  # no model, no adapter
    assert type(loaded) is type(model) and again == result
    assert torch.equal(outputs(loaded, model), outputs(model, model))
    for (k, v), (k2, v2) in zip(loaded.state_dict().items(), model.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    meta = pp.read_prune_meta(out)
    assert meta.family == family and meta.sampler == sampler
    assert type(meta.schedule) is type(schedule) and repr(meta.schedule) == repr(schedule)
    table = "alphas_cumprod" if family == "dpt" else "sigmas"
    assert torch.equal(getattr(meta.schedule, table), getattr(schedule, table))
    # the description is the unpruned model's (original depth), and survives a deepcopy
    adapter = pp.get_adapter(family)
    fresh = adapter.build_model(meta.model)
    depth = {g.name: len(g) for g in adapter.block_groups(fresh)}
    assert depth == result.original_depth != result.depth()
    assert adapter.model_spec(copy.deepcopy(model), result.original_depth) == meta.model


def test_the_old_call_and_old_directories_still_work(tmp_path):
    from safetensors.torch import save

    model, result = pruned("dpt")
    # what the previous version (prune.json format 2) wrote, byte for byte
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    blob = save(state, metadata={"format": "pt", "policyprune.kept": json.dumps(result.kept)})
    old = tmp_path / "v2"
    old.mkdir()
    (old / "model.safetensors").write_bytes(blob)
    digest = "sha256:" + __import__("hashlib").sha256(blob).hexdigest()
    text = pp.PruneResult(**{**vars(result), "digest": digest}).to_json()
    assert json.loads(text)["version"] == 2
    (old / "prune.json").write_text(text)
    loaded, again = pp.load_pruned(tiny_dpt(4, seed=9), old)
    assert again == result and torch.equal(outputs(loaded, model), outputs(model, model))
    meta = pp.read_prune_meta(old)
    assert (meta.model, meta.schedule, meta.sampler) == (None, None, None)
    with pytest.raises(InvalidValue, match=r"version 2 .*pass the unpruned model: load_pruned"):
        pp.load_pruned(old)
    # the new directory with the old call: the given model is used as before
    new = pp.save_pruned(model, result, tmp_path / "v3")
    loaded, _ = pp.load_pruned(tiny_dpt(4, seed=9), new)
    assert torch.equal(outputs(loaded, model), outputs(model, model))


@pytest.mark.parametrize(
    "edit",
    [
        lambda doc: doc["model"]["kwargs"].update(n_emb=64),
        lambda doc: doc["schedule"]["alphas_cumprod"].__setitem__(0, 0.5),
        lambda doc: doc["sampler"].update(nfe=3),
        lambda doc: [doc.pop(k) for k in ("model", "schedule", "sampler")]
        and doc.update(version=2),
    ],
    ids=["kwargs", "schedule", "sampler", "block-removed"],
)
def test_an_edited_description_is_refused(edit, tmp_path):
    model, result = pruned("dpt")
    _, _, schedule, sampler = FAMILIES["dpt"]
    out = pp.save_pruned(model, result, tmp_path / "p", schedule=schedule, sampler=sampler)
    doc = json.loads((out / "prune.json").read_text())
    edit(doc)
    (out / "prune.json").write_text(json.dumps(doc))
    with pytest.raises(CorruptArtifact, match=r"prune\.json: .*(edited by hand|older prune)"):
        pp.load_pruned(out)
    with pytest.raises(CorruptArtifact, match=r"prune\.json"):
        pp.read_prune_meta(out)
    with pytest.raises(CorruptArtifact):  # the old call checks it too
        pp.load_pruned(tiny_dpt(4), out)


class GenericNet(nn.Module):
    """No bundled family: found by the generic fallback, not describable."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.inp = nn.Linear(2, 16)
        self.blocks = nn.ModuleList(
            [nn.TransformerEncoderLayer(16, 2, 32, dropout=0.0, batch_first=True) for _ in range(4)]
        )

    def forward(self, sample, t, obs):
        h = self.inp(sample) + obs[:, None]
        for block in self.blocks:
            h = block(h)
        return h[..., :2]


def test_a_generic_model_needs_its_architecture_and_says_so(tmp_path):
    model = GenericNet()
    result = pp.selection_result(model, "2:4", method="first")
    pp.apply_prune(model, result)
    out = pp.save_pruned(model, result, tmp_path / "generic")
    assert json.loads((out / "prune.json").read_text())["model"] is None
    with pytest.raises(InvalidValue, match=r"pass the unpruned model: load_pruned\(model, dir\)"):
        pp.load_pruned(out)
    loaded, _ = pp.load_pruned(GenericNet(), out)
    assert len(loaded.blocks) == 2
    with pytest.raises(TypeError, match="missing the directory"):
        pp.load_pruned(GenericNet())


def test_a_pruned_model_pruned_again_is_described_at_its_new_original_depth(tmp_path):
    model = tiny_dpt(8, seed=2).eval()
    first = pp.selection_result(model, "2:4", method="first")
    pp.save_pruned(pp.apply_prune(model, first), first, tmp_path / "a")
    loaded, _ = pp.load_pruned(tmp_path / "a")  # 4 blocks, built as an 8-block model
    second = pp.selection_result(loaded, "1:2", method="first")
    out = pp.save_pruned(pp.apply_prune(loaded, second), second, tmp_path / "b")
    assert pp.read_prune_meta(out).model["kwargs"]["n_layer"] == 4
    again, _ = pp.load_pruned(out)
    assert len(again.decoder.layers) == 2
    assert torch.equal(outputs(again, loaded), outputs(loaded, loaded))


def test_a_description_that_does_not_fit_the_weights_is_left_out(tmp_path):
    model, result = pruned("dpt")
    model.head = nn.Linear(32, 3)  # changed after it was built: the kwargs say output_dim=2
    with pytest.warns(UserWarning, match=r"does not rebuild this model \(head\."):
        out = pp.save_pruned(model, result, tmp_path / "p")
    assert pp.read_prune_meta(out).model is None
    with pytest.raises(InvalidValue, match="records no constructor arguments"):
        pp.load_pruned(out)


def test_bad_schedule_and_sampler_settings_are_refused_at_save(tmp_path):
    model, result = pruned("dpt")
    cases = [
        ({"schedule": EDMSchedule.karras(4)}, InvalidValue, "a discrete schedule"),
        ({"schedule": "cosine"}, InvalidType, "schedule"),
        ({"sampler": {"kind": "rk4", "nfe": 2}}, InvalidValue, r"sampler\['kind'\]"),
        ({"sampler": {"kind": "ddim"}}, InvalidType, r"sampler\['nfe'\]"),
        ({"sampler": {"kind": "consistency", "nfe": 2, "skip": 7}}, InvalidValue, "skip=7"),
        ({"sampler": {"kind": "ddim", "nfe": 2, "eta": object()}}, InvalidType, "JSON"),
    ]
    for kwargs, error, match in cases:
        with pytest.raises(error, match=match):
            pp.save_pruned(model, result, tmp_path / "p", **kwargs)
        assert not (tmp_path / "p").exists()  # nothing written


def test_half_precision_weights_are_rebuilt_in_half_precision(tmp_path):
    model, result = pruned("mode")
    out = pp.save_pruned(model.half(), result, tmp_path / "p")
    loaded, _ = pp.load_pruned(out)
    assert {p.dtype for p in loaded.parameters()} == {torch.float16}


# ---- the CLI ------------------------------------------------------------------------------
class FakeExport:
    """Stands in for deploy.api.export (seconds of ONNX tracing): records the sampler."""

    def __init__(self) -> None:
        self.sampler = None

    def __call__(self, sampler, path, fmt, **kwargs):
        from types import SimpleNamespace

        self.sampler = sampler
        spec = {"ops": {"MatMul": 1}, "inputs": [], "outputs": [], "size_bytes": 1000}
        spec["precision"] = "fp32"
        return SimpleNamespace(
            spec=SimpleNamespace(to_json=lambda: spec),
            path=Path(path),
            nfe=sampler.nfe,
            seconds=0.0,
            parity=None,
            note="parity not run (fake)",
        )


@pytest.fixture
def fake_export(monkeypatch):
    fake = FakeExport()
    monkeypatch.setattr("policyprune.deploy.api.export", fake)
    return fake


def test_export_bakes_in_and_prints_the_saved_schedule(tmp_path, capsys, fake_export):
    model, result = pruned("dpt")
    _, _, schedule, sampler = FAMILIES["dpt"]
    out = pp.save_pruned(model, result, tmp_path / "p", schedule=schedule, sampler=sampler)
    assert main(["export", str(out), "--out", str(tmp_path / "p.onnx")]) == 0
    printed = capsys.readouterr().out
    baked = fake_export.sampler
    assert torch.equal(baked.schedule.alphas_cumprod, schedule.alphas_cumprod)
    assert (baked.nfe, baked.skip, baked.positions) == (2, 5, [50, 25])
    assert f"schedule: {schedule!r} (saved with the model)" in printed
    assert "sampler: ConsistencySampler, NFE 2, skip 5, positions [50, 25]" in printed
    assert torch.equal(outputs(baked.policy, model), outputs(model, model))
    # --nfe replaces the saved NFE; the saved schedule and skip stay
    assert main(["export", str(out), "--out", str(tmp_path / "p.onnx"), "--nfe", "5"]) == 0
    assert "NFE 5, skip 5, positions [50, 40, 30, 20, 10]" in capsys.readouterr().out


def test_export_says_when_it_falls_back_to_the_default_schedule(tmp_path, capsys, fake_export):
    model, result = pruned("dpt")
    out = pp.save_pruned(model, result, tmp_path / "p")  # no schedule saved
    assert main(["export", str(out), "--out", str(tmp_path / "p.onnx"), "--nfe", "2"]) == 0
    printed = capsys.readouterr().out
    assert "schedule: default 100-step squaredcos schedule (not saved with the model)" in printed
    assert fake_export.sampler.schedule.num_steps == 100


def test_the_cli_builds_a_self_describing_directory_without_a_factory(tmp_path):
    from policyprune.cli import resolve_spec

    model, result = pruned("mdtv")
    out = pp.save_pruned(model, result, tmp_path / "p")
    spec = resolve_spec(str(out), None, batch=1)  # what analyze / export DIR measure
    assert spec.adapter.name == "mdtv" and any("kept" in n for n in spec.notes)
    for (k, v), (k2, v2) in zip(spec.policy.state_dict().items(), model.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)


@pytest.mark.slow
def test_a_real_export_of_a_saved_directory_bakes_in_its_schedule(tmp_path, capsys):
    model, result = pruned("dpt")
    _, _, schedule, sampler = FAMILIES["dpt"]
    out = pp.save_pruned(model, result, tmp_path / "p", schedule=schedule, sampler=sampler)
    onnx = tmp_path / "p.onnx"
    assert main(["export", str(out), "--out", str(onnx), "--draws", "1"]) == 0
    printed = capsys.readouterr().out
    assert onnx.is_file() and "parity: max abs err" in printed
    assert "sampler: ConsistencySampler, NFE 2, skip 5, positions [50, 25]" in printed
    assert f"schedule: {schedule!r} (saved with the model)" in printed


def test_the_base_adapter_describes_nothing():
    base = pp.Adapter()
    assert base.model_spec(tiny_dpt(2)) is None
    with pytest.raises(NotImplementedError, match=r"pass the unpruned model: load_pruned"):
        base.build_model({"class": "TransformerForDiffusion", "kwargs": {}})
    # a bundled adapter refuses another family's description, naming what it expected
    spec = pp.get_adapter("dpt").model_spec(tiny_dpt(2))
    with pytest.raises(InvalidValue, match="GCDenoiser"):
        pp.get_adapter("mode").build_model(spec)
    with pytest.raises(InvalidValue, match="depth of dpt block group"):
        pp.get_adapter("dpt").model_spec(tiny_dpt(2), {"blocks": 2})


def test_the_save_time_check_leaves_the_random_stream_alone(tmp_path):
    model, result = pruned("dpt")
    torch.manual_seed(123)
    pp.save_pruned(model, result, tmp_path / "p")
    after = torch.rand(3)
    torch.manual_seed(123)
    assert torch.equal(after, torch.rand(3))


@pytest.mark.slow  # the meta device's first use in a process imports torch._dynamo (~2 s)
def test_large_models_are_checked_on_the_meta_device(tmp_path, monkeypatch):
    from policyprune.prune import storage

    monkeypatch.setattr(storage, "_PROBE_ON_CPU", 0)  # every model counts as large
    model, result = pruned("mode")
    out = pp.save_pruned(model, result, tmp_path / "p")
    assert pp.read_prune_meta(out).model is not None
    model.inner_model.action_emb = nn.Linear(3, 16)  # the kwargs say embed_dim=32
    with pytest.warns(UserWarning, match=r"does not rebuild this model \(inner_model\."):
        out = pp.save_pruned(model, result, tmp_path / "q")
    assert pp.read_prune_meta(out).model is None


def test_a_diffusion_policy_checkpoint_becomes_a_self_describing_directory(tmp_path):
    pytest.importorskip("dill")
    from test_dp_checkpoint import write_checkpoint

    from policyprune.adapters.dpt import load_checkpoint

    write_checkpoint(tmp_path / "latest.ckpt")
    ckpt = load_checkpoint(tmp_path / "latest.ckpt")
    model = ckpt.denoiser.eval()
    result = pp.selection_result(model, "1:2", method="svd")
    pp.apply_prune(model, result)
    out = pp.save_pruned(model, result, tmp_path / "student", schedule=ckpt.schedule)
    loaded, _ = pp.load_pruned(out)
    assert torch.equal(outputs(loaded, model), outputs(model, model))
    meta = pp.read_prune_meta(out)
    saved = meta.model["kwargs"]
    assert {k: saved[k] for k in ckpt.model_kwargs} == ckpt.model_kwargs  # the config's kwargs
    assert repr(meta.schedule) == repr(ckpt.schedule)
    assert torch.equal(meta.schedule.alphas_cumprod, ckpt.schedule.alphas_cumprod)


def test_a_schedule_must_save_as_its_own_class():
    from policyprune.prune.storage import schedule_from_dict, schedule_to_dict
    from policyprune.sampling.schedules import Schedule

    class Mine(DiscreteSchedule):  # inherits to_dict, which names DiscreteSchedule
        pass

    with pytest.raises(InvalidValue, match="rebuilds its own class"):
        schedule_to_dict(Mine(DiscreteSchedule.make(10).alphas_cumprod))

    class Bare(Schedule):
        kind = "discrete"

    with pytest.raises(InvalidValue, match=r"to_dict\(\) / from_dict\(\) \(one of .*EDMSchedule"):
        schedule_to_dict(Bare())
    with pytest.raises(InvalidValue, match="'Cosine'"):
        schedule_from_dict({"type": "Cosine"})


def test_analyze_measures_the_sampler_a_directory_describes(tmp_path, monkeypatch):
    seen = []

    def fake_analyze(spec, **kwargs):
        seen.append(spec)
        raise SystemExit(0)  # the spec is all this test needs

    monkeypatch.setattr("policyprune.bench.analysis.analyze", fake_analyze)
    model, result = pruned("dpt")
    _, _, schedule, sampler = FAMILIES["dpt"]
    out = pp.save_pruned(model, result, tmp_path / "p", schedule=schedule, sampler=sampler)
    with pytest.raises(SystemExit):
        main(["analyze", str(out), "--backend", "torch"])
    (spec,) = seen
    assert (type(spec.sampler).__name__, spec.sampler.nfe, spec.sampler.skip) == (
        "ConsistencySampler",
        2,
        5,
    )
    assert torch.equal(spec.sampler.schedule.alphas_cumprod, schedule.alphas_cumprod)
