"""A compressed student written back as a Diffusion Policy workspace checkpoint (#19 item 4).

The source checkpoints are upstream-layout ``.ckpt`` files (tests/test_dp_checkpoint.py's
builder for low-dim; an image-policy one here). What is checked: our restricted reader reads the
written file back to the student exactly; loaded the way upstream's ``eval.py`` does
(``torch.load(f, pickle_module=dill)``, the scheduler built from ``cfg.policy.noise_scheduler``,
the extra policy kwargs passed to ``scheduler.step``), diffusers' own ``DDIMScheduler`` loop
samples what our ``DDIMSampler`` samples; positions diffusers cannot step through are refused.
"""

from __future__ import annotations

import copy
import hashlib
import importlib
import re
import sys
from collections import OrderedDict

import diffusers
import dill
import pytest
import torch
from omegaconf import DictConfig, OmegaConf
from test_dp_checkpoint import (
    ACTION_DIM,
    HORIZON,
    OBS_DIM,
    TO,
    Payload,
    model_section,
    workspace_cfg,
)
from test_dp_checkpoint import write_checkpoint as build_source
from torch import nn

import policyprune as pp
from policyprune.adapters.dpt import TransformerForDiffusion
from policyprune.adapters.dpt.checkpoint import (
    ddim_steps_offset,
    load_checkpoint,
    read_workspace,
    write_checkpoint,
)
from policyprune.errors import InvalidValue
from policyprune.sampling import DDIMSampler
from policyprune.sampling.schedules import DiscreteSchedule

POSITIONS = [95, 70, 45, 20]  # 4 steps of the 100-step schedule (compress's default)
SCHEDULE = DiscreteSchedule.make(100, "squaredcos_cap_v2", 0.0001, 0.02, "epsilon", 1.0)
# DiffusionTransformerLowdimPolicy's named arguments; the rest of cfg.policy goes to step()
LOWDIM_ARGS = {
    "_target_",
    "model",
    "noise_scheduler",
    "horizon",
    "obs_dim",
    "action_dim",
    "n_action_steps",
    "n_obs_steps",
    "num_inference_steps",
    "obs_as_cond",
    "pred_action_steps_only",
}


def cut(model: TransformerForDiffusion, keep: tuple[int, ...], seed: int = 5):
    """A stand-in student: the kept blocks (renumbered), weights moved as distillation would."""
    student = copy.deepcopy(model)
    student.decoder.layers = nn.ModuleList(student.decoder.layers[i] for i in keep)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in student.parameters():
            p.add_(0.01 * torch.randn(p.shape, generator=g))
    return student.eval()


@pytest.fixture
def source(tmp_path):
    """A 4-layer low-dim teacher checkpoint and its EMA denoiser."""
    path = tmp_path / "teacher.ckpt"
    _, ema, state_dicts = build_source(
        path, cfg=workspace_cfg(model=dict(model_section(), n_layer=4))
    )
    return path, ema.eval(), state_dicts


def upstream_load(path):
    """What upstream's eval.py does first (the full unpickler: dill, code may run)."""
    with open(path, "rb") as f:
        return torch.load(f, pickle_module=dill, weights_only=False)


# ---- our reader --------------------------------------------------------------------------------
def test_the_written_checkpoint_reads_back_as_the_student(source, tmp_path):
    path, ema, state_dicts = source
    student = cut(ema, (0, 3))
    out = write_checkpoint(path, student, tmp_path / "student.ckpt", positions=POSITIONS,
                           schedule=SCHEDULE)  # fmt: skip
    assert out == tmp_path / "student.ckpt"
    loaded = load_checkpoint(out)  # the restricted reader: no code runs
    den = loaded.denoiser
    assert den.n_layer == 2
    for k, v in student.state_dict().items():
        assert torch.equal(den.state_dict()[k], v), k
    x, cond = torch.randn(3, HORIZON, ACTION_DIM), torch.randn(3, TO, OBS_DIM)
    with torch.no_grad():
        torch.testing.assert_close(den(x, 44, cond), student(x, 44, cond), rtol=0, atol=0)
    assert load_checkpoint(out, ema=False).denoiser.state_dict().keys() == den.state_dict().keys()
    # config: depth changed, every other model kwarg as the teacher's
    teacher = load_checkpoint(path)
    assert loaded.model_kwargs == dict(teacher.model_kwargs, n_layer=2)
    assert loaded.meta.scheduler_class == "DDIMScheduler"
    assert loaded.meta.num_inference_steps == 4
    assert loaded.meta.skipped_pickles == ()
    assert (loaded.meta.horizon, loaded.meta.n_action_steps) == (HORIZON, 4)
    assert torch.equal(loaded.schedule.alphas_cumprod, teacher.schedule.alphas_cumprod)
    assert loaded.schedule.clip_sample == 1.0 and loaded.schedule.prediction_type == "epsilon"
    # the normaliser round-trips (params and statistics)
    for field, (scale, offset) in teacher.normalizer.params.items():
        assert torch.equal(loaded.normalizer.params[field][0], scale)
        assert torch.equal(loaded.normalizer.params[field][1], offset)
        for stat, value in teacher.normalizer.stats[field].items():
            assert torch.equal(loaded.normalizer.stats[field][stat], value)
    act = torch.randn(2, HORIZON, ACTION_DIM)
    torch.testing.assert_close(
        loaded.normalizer.unnormalize_action(act), teacher.normalizer.unnormalize_action(act)
    )
    # state: model + ema_model, the source's non-model entries kept, no optimizer
    written = read_workspace(out)["state_dicts"]
    assert sorted(written) == ["ema_model", "model"]
    source_state = state_dicts["ema_model"]
    for which in ("model", "ema_model"):
        state = written[which]
        assert list(state)[0] == "_dummy_variable"  # upstream's order kept
        rest = [k for k in source_state if not k.startswith("model.")]
        assert [k for k in state if not k.startswith("model.")] == rest
        assert all(torch.equal(state[k], source_state[k]) for k in rest)
        assert [k for k in state if k.startswith("model.")] == [
            f"model.{k}" for k in student.state_dict()
        ]
    # what was done, in the config
    record = loaded.config["policyprune"]
    assert record["source"] == {
        "file": "teacher.ckpt",
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "weights": "ema_model",
    }
    assert record["sampler"] == {
        "kind": "ddim",
        "nfe": 4,
        "positions": POSITIONS,
        "timesteps": [94, 69, 44, 19],
        "clipped_eps": True,
    }
    assert record["depth"] == {"decoder": {"source": 4, "student": 2}}
    assert record["prune"] is None
    assert record["dropped"] == {
        "state_dicts": ["optimizer"],
        "pickles": ["_output_dir", "epoch", "global_step"],
    }


def test_a_pruned_directory_is_a_student_with_its_own_positions(source, tmp_path):
    path, ema, _ = source
    gated = copy.deepcopy(ema)
    pp.insert_gates(gated, pp.PruneConfig(scheme="1:2"))
    pruned, result = pp.finalize(gated)
    sampler = {"kind": "ddim", "nfe": 2, "positions": [90, 40], "clipped_eps": True}
    folder = pp.save_pruned(pruned.eval(), result, tmp_path / "student", schedule=SCHEDULE,
                            sampler=sampler)  # fmt: skip
    out = write_checkpoint(path, folder, tmp_path / "student.ckpt")
    cfg = upstream_load(out)["cfg"]
    assert cfg.policy.model.n_layer == 2 and cfg.policy.num_inference_steps == 2
    assert cfg.policy.noise_scheduler.steps_offset == 39
    record = OmegaConf.to_container(cfg.policyprune)
    assert record["prune"] == {
        "adapter": "dpt",
        "scheme": "1:2",
        "kept": result.kept,
        "original_depth": {"decoder": 4},
        "selection": result.selection,
    }
    assert record["sampler"]["positions"] == [90, 40]
    den = load_checkpoint(out).denoiser
    assert all(torch.equal(v, pruned.state_dict()[k]) for k, v in den.state_dict().items())


# ---- upstream's loader and sampling loop ---------------------------------------------------------
def test_upstream_eval_loads_it_and_diffusers_ddim_samples_as_the_student(source, tmp_path):
    path, ema, _ = source
    student = cut(ema, (1, 2))
    out = write_checkpoint(path, student, tmp_path / "student.ckpt", positions=POSITIONS)
    with open(out, "rb") as f:  # eval.py's own call
        assert isinstance(torch.load(f, pickle_module=dill)["cfg"], DictConfig)
    payload = upstream_load(out)
    assert sorted(payload) == ["cfg", "pickles", "state_dicts"] and payload["pickles"] == {}
    assert sorted(payload["state_dicts"]) == ["ema_model", "model"]
    cfg = payload["cfg"]
    assert isinstance(cfg, DictConfig)
    teacher_cfg = upstream_load(path)["cfg"]
    want = dict(OmegaConf.to_container(teacher_cfg.policy.model), n_layer=2)
    assert OmegaConf.to_container(cfg.policy.model) == want
    for key in ("task", "training", "optimizer", "ema", "horizon", "n_obs_steps", "_target_"):
        assert cfg.get(key) == teacher_cfg.get(key), key
    # hydra.utils.instantiate(cfg.policy.noise_scheduler), without hydra
    section = OmegaConf.to_container(cfg.policy.noise_scheduler)
    module, _, name = section.pop("_target_").rpartition(".")
    assert getattr(importlib.import_module(module), name) is diffusers.DDIMScheduler
    assert section == {
        "num_train_timesteps": 100,
        "beta_start": 0.0001,
        "beta_end": 0.02,
        "beta_schedule": "squaredcos_cap_v2",
        "clip_sample": True,
        "set_alpha_to_one": True,
        "steps_offset": 19,
        "prediction_type": "epsilon",
    }
    scheduler = diffusers.DDIMScheduler(**section)
    # the policy's model, as instantiate + workspace.load_payload build it
    kwargs = {k: v for k, v in OmegaConf.to_container(cfg.policy.model).items() if k != "_target_"}
    model = TransformerForDiffusion(**kwargs)
    state = payload["state_dicts"]["ema_model"]
    model.load_state_dict({k[6:]: v for k, v in state.items() if k.startswith("model.")})
    model.eval()
    # DiffusionTransformerLowdimPolicy: extra kwargs go to scheduler.step
    step_kwargs = {k: v for k, v in cfg.policy.items() if k not in LOWDIM_ARGS}
    assert step_kwargs == {"use_clipped_model_output": True}

    def upstream_sample(noise, cond, **kw):
        # conditional_sample with obs_as_cond (the condition mask is empty)
        trajectory = noise.clone()
        scheduler.set_timesteps(cfg.policy.num_inference_steps)
        assert scheduler.timesteps.tolist() == [94, 69, 44, 19]
        for t in scheduler.timesteps:
            model_output = model(trajectory, t, cond)
            trajectory = scheduler.step(model_output, t, trajectory, generator=None, **kw)
            trajectory = trajectory.prev_sample
        return trajectory

    g = torch.Generator().manual_seed(3)
    noise = torch.randn(16, HORIZON, ACTION_DIM, generator=g)
    cond = torch.randn(16, TO, OBS_DIM, generator=g)
    ours = DDIMSampler(student, pp.get_adapter(student), SCHEDULE, 4, clipped_eps=True,
                       positions=POSITIONS)  # fmt: skip
    with torch.no_grad():
        theirs = upstream_sample(noise, cond, **step_kwargs)
        mine = ours(noise, {"cond": cond})
        torch.testing.assert_close(theirs, mine, rtol=0, atol=1e-5)
        # the kwarg matters here: clipping binds at these noise levels
        unclipped = upstream_sample(noise, cond, use_clipped_model_output=False)
    assert (unclipped - mine).abs().max() > 1e-3


@pytest.mark.parametrize("k", [1, 2, 3, 4, 7, 10, 100])
def test_steps_offset_makes_diffusers_visit_the_positions(k):
    r = 100 // k
    for last in sorted({1, r // 2 + 1, r}):
        positions = [last + r * (k - 1 - i) for i in range(k)]
        scheduler = diffusers.DDIMScheduler(
            num_train_timesteps=100, steps_offset=ddim_steps_offset(positions, 100)
        )
        scheduler.set_timesteps(k)
        assert scheduler.timesteps.tolist() == [n - 1 for n in positions]
        assert scheduler.timesteps[-1] - r < 0  # the last step lands on the clean sample


# ---- refused ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "positions",
    [[100, 80, 50, 30], [95, 70, 45], [100, 75], [100, 49], [10, 5, 0], [101], []],
)
def test_positions_diffusers_cannot_step_through_are_refused(source, tmp_path, positions):
    path, ema, _ = source
    out = tmp_path / "student.ckpt"
    with pytest.raises(
        InvalidValue, match=r"^positions: expected .*got " + re.escape(repr(positions)) + "$"
    ):
        write_checkpoint(path, cut(ema, (0, 1)), out, positions=positions)
    assert not out.exists()


def test_a_student_that_is_not_the_source_model_is_refused(source, tmp_path):
    path, ema, _ = source
    out = tmp_path / "student.ckpt"
    wide = TransformerForDiffusion(
        ACTION_DIM, ACTION_DIM, HORIZON, TO, cond_dim=OBS_DIM, n_layer=2, n_head=2, n_emb=32,
        causal_attn=True, obs_as_cond=True,
    )  # fmt: skip
    with pytest.raises(InvalidValue, match=r"student: .*input_emb\.weight of shape \(32, 2\)"):
        write_checkpoint(path, wide, out, positions=POSITIONS)
    gap = cut(ema, (0, 2))
    gap.decoder.layers = nn.ModuleList([gap.decoder.layers[0]])
    state = OrderedDict(gap.state_dict())  # blocks 0 and 2: not renumbered
    state.update(
        {k.replace("layers.0.", "layers.2."): v for k, v in state.items() if "layers.0." in k}
    )

    class Raw(nn.Module):
        def state_dict(self, *args, **kwargs):
            return state

    with pytest.raises(InvalidValue, match=r"numbered \[0, 2\]"):
        write_checkpoint(path, Raw(), out, positions=POSITIONS)
    with pytest.raises(InvalidValue, match=r"schedule: expected the source checkpoint's"):
        write_checkpoint(path, cut(ema, (0, 1)), out, positions=POSITIONS,
                         schedule=DiscreteSchedule.make(100, clip_sample=None))  # fmt: skip
    with pytest.raises(InvalidValue, match="out: expected a new file"):
        write_checkpoint(path, cut(ema, (0, 1)), path, positions=POSITIONS)
    with pytest.raises(InvalidValue, match="positions: expected the student's DDIM positions"):
        write_checkpoint(path, cut(ema, (0, 1)), out)
    assert not out.exists()


def test_without_omegaconf_the_error_names_the_extra(source, tmp_path, monkeypatch):
    path, ema, _ = source
    monkeypatch.setitem(sys.modules, "omegaconf", None)  # import omegaconf -> ImportError
    with pytest.raises(ImportError, match=r"pip install 'policyprune\[test\]'"):
        write_checkpoint(path, cut(ema, (0, 1)), tmp_path / "s.ckpt", positions=POSITIONS)


# ---- safety and atomicity --------------------------------------------------------------------------
def test_the_source_pickles_are_never_run_nor_carried(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "teacher.ckpt"
    cfg = workspace_cfg(model=dict(model_section(), n_layer=4))
    _, ema, _ = build_source(path, cfg=cfg, pickles={"global_step": dill.dumps(Payload(marker))})
    out = write_checkpoint(path, cut(ema, (0, 1)), tmp_path / "s.ckpt", positions=POSITIONS)
    assert not marker.exists()
    payload = upstream_load(out)
    assert payload["pickles"] == {} and not marker.exists()
    assert list(payload["cfg"].policyprune.dropped.pickles) == ["global_step"]


def test_a_failed_write_leaves_the_old_file(source, tmp_path, monkeypatch):
    path, ema, _ = source
    out = tmp_path / "s.ckpt"
    write_checkpoint(path, cut(ema, (0, 1)), out, positions=POSITIONS)
    before = out.read_bytes()

    def full_disk(obj, f, *args, **kwargs):
        f.write(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", full_disk)
    with pytest.raises(OSError):
        write_checkpoint(path, cut(ema, (2, 3)), out, positions=[100, 75, 50, 25])
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.ckpt", "teacher.ckpt"]


def test_no_ema_slot_when_the_workspace_trains_without_ema(tmp_path):
    path = tmp_path / "teacher.ckpt"
    cfg = workspace_cfg(model=dict(model_section(), n_layer=4))
    cfg.training.use_ema = False
    _, ema, _ = build_source(path, cfg=cfg)
    out = write_checkpoint(path, cut(ema, (0, 1)), tmp_path / "s.ckpt", positions=POSITIONS)
    # workspace.ema_model is None there: load_payload would fail on an ema_model entry
    assert sorted(upstream_load(out)["state_dicts"]) == ["model"]


# ---- an image (hybrid) policy ---------------------------------------------------------------------
FEATURE_DIM = 6


def image_source(path):
    """A DiffusionTransformerHybridImagePolicy workspace: the architecture arguments sit on the
    policy, the observation encoder's weights beside the model's."""
    shape_meta = {
        "obs": {"image": {"shape": [3, 8, 8], "type": "rgb"}, "agent_pos": {"shape": [2]}},
        "action": {"shape": [ACTION_DIM]},
    }
    cfg = OmegaConf.create(
        {
            "_target_": "diffusion_policy.workspace.train_diffusion_transformer_hybrid_workspace."
            "TrainDiffusionTransformerHybridWorkspace",
            "shape_meta": shape_meta,
            "horizon": HORIZON,
            "n_obs_steps": TO,
            "n_action_steps": 4,
            "obs_as_cond": True,
            "policy": {
                "_target_": "diffusion_policy.policy.diffusion_transformer_hybrid_image_policy."
                "DiffusionTransformerHybridImagePolicy",
                "shape_meta": "${shape_meta}",
                "noise_scheduler": workspace_cfg().policy.noise_scheduler,
                "horizon": "${horizon}",
                "n_action_steps": "${n_action_steps}",
                "n_obs_steps": "${n_obs_steps}",
                "num_inference_steps": 100,
                "crop_shape": [6, 6],
                "obs_encoder_group_norm": True,
                "eval_fixed_crop": True,
                "n_layer": 4,
                "n_cond_layers": 0,
                "n_head": 2,
                "n_emb": 16,
                "p_drop_emb": 0.0,
                "p_drop_attn": 0.3,
                "causal_attn": True,
                "time_as_cond": True,
                "obs_as_cond": "${obs_as_cond}",
            },
            "training": {"use_ema": True, "seed": 0},
        }
    )
    OmegaConf.resolve(cfg)
    torch.manual_seed(1)
    model = TransformerForDiffusion(
        ACTION_DIM, ACTION_DIM, HORIZON, TO, cond_dim=FEATURE_DIM, n_layer=4, n_head=2, n_emb=16,
        causal_attn=True, obs_as_cond=True,
    ).eval()  # fmt: skip
    state = OrderedDict([("_dummy_variable", torch.empty(0))])
    state["obs_encoder.obs_nets.image.backbone.conv.weight"] = torch.randn(4, 3, 3, 3)
    state["obs_encoder.obs_nets.image.backbone.gn.weight"] = torch.randn(4)
    state["obs_encoder.obs_nets.image.pool.fc.weight"] = torch.randn(4, 4)
    state.update((f"model.{k}", v.clone()) for k, v in model.state_dict().items())
    state["mask_generator._dummy_variable"] = torch.empty(0)
    for field, dim in (("image", 3), ("agent_pos", 2), ("action", ACTION_DIM)):
        state[f"normalizer.params_dict.{field}.scale"] = torch.rand(dim) + 0.5
        state[f"normalizer.params_dict.{field}.offset"] = torch.randn(dim)
    payload = {
        "cfg": cfg,
        "state_dicts": {"model": state, "ema_model": copy.deepcopy(state), "optimizer": {}},
        "pickles": {"global_step": dill.dumps(3)},
    }
    with path.open("wb") as f:
        torch.save(payload, f, pickle_module=dill)
    return model, state


def test_an_image_checkpoint_keeps_its_observation_encoder(tmp_path):
    path = tmp_path / "image.ckpt"
    model, state = image_source(path)
    student = cut(model, (1, 3))
    out = write_checkpoint(path, student, tmp_path / "s.ckpt", positions=[100, 75, 50, 25])
    payload = upstream_load(out)
    cfg = payload["cfg"]
    assert cfg.policy.n_layer == 2 and "model" not in cfg.policy  # the policy's own argument
    assert cfg.policy.n_head == 2 and cfg.policy.crop_shape == [6, 6]
    assert cfg.policy.noise_scheduler.steps_offset == 24 and cfg.policy.num_inference_steps == 4
    assert OmegaConf.to_container(cfg.shape_meta) == OmegaConf.to_container(cfg.policy.shape_meta)
    for which in ("model", "ema_model"):
        written = payload["state_dicts"][which]
        encoder = [k for k in state if k.startswith("obs_encoder.")]
        assert [k for k in written if k.startswith("obs_encoder.")] == encoder
        assert all(torch.equal(written[k], state[k]) for k in encoder)
        normalizer = [k for k in state if k.startswith("normalizer.")]
        assert all(torch.equal(written[k], state[k]) for k in normalizer)
        for k, v in student.state_dict().items():
            assert torch.equal(written[f"model.{k}"], v), k
    rebuilt = TransformerForDiffusion(
        ACTION_DIM, ACTION_DIM, HORIZON, TO, cond_dim=FEATURE_DIM, n_layer=cfg.policy.n_layer,
        n_head=2, n_emb=16, causal_attn=True, obs_as_cond=True,
    )  # fmt: skip
    weights = payload["state_dicts"]["ema_model"]
    rebuilt.load_state_dict({k[6:]: v for k, v in weights.items() if k.startswith("model.")})
