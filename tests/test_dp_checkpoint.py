"""Diffusion Policy workspace checkpoints, read safely (#19 item 1).

Checkpoints are built here in the exact upstream layout (written from reading
real-stanford/diffusion_policy's ``BaseWorkspace.save_checkpoint``, the Push-T low-dim
transformer config and ``LinearNormalizer``): ``torch.save(payload, f, pickle_module=dill)`` of
``{'cfg': resolved OmegaConf DictConfig, 'state_dicts': {'model', 'ema_model', 'optimizer'},
'pickles': {'global_step', 'epoch', '_output_dir': dill bytes}}``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from collections import OrderedDict
from pathlib import Path

import dill  # the dev extra installs it
import omegaconf
import pytest
import torch

import policyprune as pp
from policyprune.adapters.dpt import TransformerForDiffusion
from policyprune.adapters.dpt.checkpoint import UnsafeCheckpoint, load_checkpoint, read_workspace
from policyprune.sampling.schedules import DiscreteSchedule

OmegaConf = omegaconf.OmegaConf

OBS_DIM, ACTION_DIM, HORIZON, TO = 5, 2, 8, 2


class Payload:
    """Pickles as ``os.system(command)``: whoever unpickles it runs the command."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def model_section() -> dict:
    return {
        "_target_": "diffusion_policy.model.diffusion.transformer_for_diffusion."
        "TransformerForDiffusion",
        "input_dim": "${action_dim}",
        "output_dim": "${policy.model.input_dim}",
        "horizon": "${horizon}",
        "n_obs_steps": "${n_obs_steps}",
        "cond_dim": "${obs_dim}",
        "n_layer": 2,
        "n_head": 2,
        "n_emb": 16,
        "p_drop_emb": 0.0,
        "p_drop_attn": 0.01,
        "causal_attn": True,
        "time_as_cond": True,
        "obs_as_cond": "${obs_as_cond}",
        "n_cond_layers": 0,
    }


def workspace_cfg(**policy_overrides):
    """The Push-T low-dim transformer workspace config (small sizes), resolved as train.py
    does; a caching resolver fills the root's resolver cache (a defaultdict)."""
    if not OmegaConf.has_resolver("pp_twice"):
        with warnings.catch_warnings():  # omegaconf 2.4 renames it; upstream used 2.3's name
            warnings.simplefilter("ignore", UserWarning)
            OmegaConf.register_new_resolver("pp_twice", lambda x: 2 * int(x), use_cache=True)
    policy = {
        "_target_": "diffusion_policy.policy.diffusion_transformer_lowdim_policy."
        "DiffusionTransformerLowdimPolicy",
        "model": model_section(),
        "noise_scheduler": {
            "_target_": "diffusers.schedulers.scheduling_ddpm.DDPMScheduler",
            "num_train_timesteps": 100,
            "beta_start": 0.0001,
            "beta_end": 0.02,
            "beta_schedule": "squaredcos_cap_v2",
            "variance_type": "fixed_small",
            "clip_sample": True,
            "prediction_type": "epsilon",
        },
        "horizon": "${horizon}",
        "obs_dim": "${obs_dim}",
        "action_dim": "${action_dim}",
        "n_action_steps": "${n_action_steps}",
        "n_obs_steps": "${n_obs_steps}",
        "num_inference_steps": 100,
        "obs_as_cond": "${obs_as_cond}",
        "pred_action_steps_only": False,
    }
    policy.update(policy_overrides)
    cfg = OmegaConf.create(
        {
            "_target_": "diffusion_policy.workspace.train_diffusion_transformer_lowdim_workspace."
            "TrainDiffusionTransformerLowdimWorkspace",
            "name": "train_diffusion_transformer_lowdim",
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "horizon": HORIZON,
            "n_obs_steps": TO,
            "n_action_steps": 4,
            "obs_as_cond": True,
            "policy": policy,
            "ema": {"_target_": "diffusion_policy.model.diffusion.ema_model.EMAModel"},
            "optimizer": {"learning_rate": 1.0e-4, "betas": [0.9, 0.95]},
            "training": {"seed": 42, "use_ema": True, "checkpoint_every": "${pp_twice:25}"},
            "logging": {"tags": ["a", "b"], "id": None},
        }
    )
    _ = cfg.training.checkpoint_every  # goes through the caching resolver
    OmegaConf.resolve(cfg)
    return cfg


def policy_state(model: TransformerForDiffusion, seed: int) -> OrderedDict:
    """A low-dim policy's state_dict in upstream's order: the policy's empty
    ``_dummy_variable`` (ModuleAttrMixin), ``model.*``, ``mask_generator._dummy_variable``,
    ``normalizer.params_dict.*``."""
    g = torch.Generator().manual_seed(seed)
    state = OrderedDict([("_dummy_variable", torch.empty(0))])
    state.update((f"model.{k}", v.clone()) for k, v in model.state_dict().items())
    state["mask_generator._dummy_variable"] = torch.empty(0)
    for field, dim in (("obs", OBS_DIM), ("action", ACTION_DIM)):
        p = f"normalizer.params_dict.{field}."
        state[p + "scale"] = torch.rand(dim, generator=g) + 0.5
        state[p + "offset"] = torch.randn(dim, generator=g)
        for stat in ("min", "max", "mean", "std"):
            state[p + f"input_stats.{stat}"] = torch.randn(dim, generator=g)
    return state


def build_models(cfg) -> tuple[TransformerForDiffusion, TransformerForDiffusion]:
    section = OmegaConf.to_container(cfg.policy.model)
    kwargs = {k: v for k, v in section.items() if k in model_section() and k != "_target_"}
    torch.manual_seed(0)
    model = TransformerForDiffusion(**kwargs)
    ema = TransformerForDiffusion(**kwargs)
    with torch.no_grad():
        for p in ema.parameters():
            p.add_(0.01 * torch.randn_like(p))  # EMA weights differ from the live ones
    return model, ema


def write_checkpoint(path: Path, cfg=None, pickles=None, extra_state=None) -> tuple:
    cfg = workspace_cfg() if cfg is None else cfg
    model, ema = build_models(cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95))
    model(torch.randn(2, HORIZON, ACTION_DIM), 3, torch.randn(2, TO, OBS_DIM)).sum().backward()
    optimizer.step()
    state_dicts = {
        "model": policy_state(model, 1),
        "ema_model": policy_state(ema, 2),
        "optimizer": optimizer.state_dict(),
    }
    state_dicts.update(extra_state or {})
    payload = {
        "cfg": cfg,
        "state_dicts": state_dicts,
        "pickles": pickles
        if pickles is not None
        else {
            "global_step": dill.dumps(10),
            "epoch": dill.dumps(1),
            "_output_dir": dill.dumps("data/outputs/x"),
        },
    }
    with path.open("wb") as f:
        torch.save(payload, f, pickle_module=dill)
    return model, ema, state_dicts


@pytest.fixture
def ckpt(tmp_path):
    path = tmp_path / "latest.ckpt"
    return (path, *write_checkpoint(path))


# ---- the happy path ----------------------------------------------------------------------------
def test_the_checkpoint_uses_the_upstream_globals(ckpt):
    """The layout really is the one the restricted unpickler is for (dill + OmegaConf)."""
    import pickletools
    import zipfile

    path = ckpt[0]
    with zipfile.ZipFile(path) as z:
        data = z.read(next(n for n in z.namelist() if n.endswith("data.pkl")))
    globals_ = {a for op, a, _ in pickletools.genops(data) if op.name == "GLOBAL"}
    for name in (
        "omegaconf.dictconfig DictConfig",
        "omegaconf.base ContainerMetadata",
        "collections defaultdict",
        "dill._dill _load_type",
        "torch._utils _rebuild_tensor_v2",
        "_codecs encode",
    ):
        assert name in globals_


def test_lowdim_checkpoint_loads_ema_weights_schedule_normalizer_meta(ckpt):
    path, model, ema, state_dicts = ckpt
    loaded = pp.load_diffusion_policy(path)
    assert pp.load_diffusion_policy is load_checkpoint
    den = loaded.denoiser
    assert isinstance(den, TransformerForDiffusion) and not den.training
    for k, v in den.state_dict().items():
        assert torch.equal(v, ema.state_dict()[k]), k
    x, cond = torch.randn(3, HORIZON, ACTION_DIM), torch.randn(3, TO, OBS_DIM)
    with torch.no_grad():
        torch.testing.assert_close(den(x, 7, cond), ema.eval()(x, 7, cond), rtol=0, atol=0)
    # the schedule of the scheduler kwargs (clip_sample=True -> range 1.0)
    want = DiscreteSchedule.make(100, "squaredcos_cap_v2", 0.0001, 0.02, "epsilon", 1.0)
    assert torch.equal(loaded.schedule.alphas_cumprod, want.alphas_cumprod)
    assert loaded.schedule.clip_sample == 1.0 and loaded.schedule.prediction_type == "epsilon"
    # the normaliser: obs in, actions out
    ema_state = state_dicts["ema_model"]
    obs = torch.randn(3, TO, OBS_DIM)
    scale, offset = (ema_state[f"normalizer.params_dict.obs.{n}"] for n in ("scale", "offset"))
    torch.testing.assert_close(loaded.normalizer.normalize_obs(obs), obs * scale + offset)
    act = torch.randn(3, HORIZON, ACTION_DIM)
    roundtrip = loaded.normalizer.normalize("action", loaded.normalizer.unnormalize_action(act))
    torch.testing.assert_close(roundtrip, act)
    assert set(loaded.normalizer.stats["obs"]) == {"min", "max", "mean", "std"}
    meta = loaded.meta
    assert (meta.horizon, meta.n_obs_steps, meta.n_action_steps) == (HORIZON, TO, 4)
    assert meta.obs_as_cond and not meta.pred_action_steps_only
    assert meta.policy_class == "DiffusionTransformerLowdimPolicy"
    assert meta.model_class == "TransformerForDiffusion"
    assert meta.scheduler_class == "DDPMScheduler"
    assert meta.workspace_class == "TrainDiffusionTransformerLowdimWorkspace"
    assert meta.weights == "ema_model"
    assert meta.skipped_pickles == ("_output_dir", "epoch", "global_step")
    assert loaded.obs_encoder is None
    assert loaded.config["training"]["checkpoint_every"] == 50  # plain, resolved values
    assert loaded.config["optimizer"]["betas"] == [0.9, 0.95]
    rebuilt = TransformerForDiffusion(**loaded.model_kwargs)  # the kwargs rebuild the denoiser
    assert list(rebuilt.state_dict()) == list(den.state_dict())
    assert loaded.model_kwargs["cond_dim"] == OBS_DIM and loaded.model_kwargs["n_layer"] == 2


def test_ema_false_loads_the_live_weights(ckpt):
    path, model, _, _ = ckpt
    den = load_checkpoint(path, ema=False).denoiser
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in den.state_dict().items())
    with pytest.raises(TypeError, match="ema"):
        load_checkpoint(path, ema="yes")


def test_optimizer_state_is_read_as_plain_data(ckpt):
    sd = read_workspace(ckpt[0])["state_dicts"]["optimizer"]
    assert sd["param_groups"][0]["betas"] == (0.9, 0.95)
    assert all(isinstance(s["exp_avg"], torch.Tensor) for s in sd["state"].values())


# ---- never run code ------------------------------------------------------------------------------
def test_a_malicious_pickles_entry_is_never_run(tmp_path):
    marker = tmp_path / "pwned"
    evil = dill.dumps(Payload(marker))
    dill.loads(evil)  # the payload is live: unpickling it runs the command
    assert marker.exists()
    marker.unlink()
    path = tmp_path / "evil.ckpt"
    write_checkpoint(path, pickles={"global_step": evil, "epoch": dill.dumps(1)})
    loaded = load_checkpoint(path)
    assert not marker.exists()
    assert loaded.meta.skipped_pickles == ("epoch", "global_step")


def test_a_reduce_payload_in_the_state_is_refused_unrun(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    write_checkpoint(path, extra_state={"lr_scheduler": {"x": Payload(marker)}})
    with pytest.raises(UnsafeCheckpoint, match=r"global 'posix\.system'.*nothing was run"):
        load_checkpoint(path)
    assert not marker.exists()


def test_other_globals_are_refused_by_name(tmp_path):
    path = tmp_path / "x.ckpt"
    torch.save({"cfg": {}, "state_dicts": {}, "pickles": {}, "f": Path("a")}, path)
    with pytest.raises(UnsafeCheckpoint, match="pathlib"):
        read_workspace(path)


# ---- bad input -----------------------------------------------------------------------------------
def test_a_unet_checkpoint_is_refused_clearly(tmp_path):
    cfg = workspace_cfg(
        _target_="diffusion_policy.policy.diffusion_unet_lowdim_policy.DiffusionUnetLowdimPolicy",
        model={
            "_target_": "diffusion_policy.model.diffusion.conditional_unet1d.ConditionalUnet1D",
            "input_dim": 2,
        },
    )
    path = tmp_path / "unet.ckpt"
    torch.save({"cfg": cfg, "state_dicts": {}, "pickles": {}}, path, pickle_module=dill)
    with pytest.raises(
        ValueError, match="depth pruning needs a transformer denoiser; found ConditionalUnet1D"
    ):
        load_checkpoint(path)


def test_not_a_workspace_says_what_was_found(tmp_path):
    path = tmp_path / "plain.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, path)
    with pytest.raises(ValueError, match=r"got a dict with keys \['state_dict'\]"):
        load_checkpoint(path)
    text = tmp_path / "notes.ckpt"
    text.write_text("hello")
    with pytest.raises(ValueError, match="not a zip archive"):
        load_checkpoint(text)
    with pytest.raises(ValueError, match="an existing .ckpt file"):
        load_checkpoint(tmp_path / "missing.ckpt")


def test_unknown_config_field_warns_naming_it(tmp_path):
    section = dict(model_section(), n_experts_typo=3)
    path = tmp_path / "w.ckpt"
    write_checkpoint(path, cfg=workspace_cfg(model=section))
    with pytest.warns(UserWarning, match=r"cfg\.policy\.model\.n_experts_typo: unknown field"):
        load_checkpoint(path)


def test_image_policies_are_refused_with_the_reason(tmp_path):
    cfg = workspace_cfg(
        _target_="diffusion_policy.policy.diffusion_transformer_hybrid_image_policy."
        "DiffusionTransformerHybridImagePolicy"
    )
    path = tmp_path / "img.ckpt"
    torch.save({"cfg": cfg, "state_dicts": {}, "pickles": {}}, path, pickle_module=dill)
    with pytest.raises(ValueError, match="observation encoders are not supported"):
        load_checkpoint(path)


def test_unread_state_keys_are_refused(tmp_path):
    path = tmp_path / "enc.ckpt"
    cfg = workspace_cfg()
    model, ema = build_models(cfg)
    state = policy_state(ema, 2)
    state["obs_encoder.backbone.weight"] = torch.zeros(3)  # a key nothing consumes
    state["mask_generator._dummy_variable"] = torch.zeros(2)  # not the empty placeholder
    torch.save({"cfg": cfg, "state_dicts": {"ema_model": state}, "pickles": {}}, path)  # no dill
    with pytest.raises(ValueError, match="mask_generator._dummy_variable.*obs_encoder.backbone"):
        load_checkpoint(path)


def test_weights_that_do_not_fit_the_config_are_refused(tmp_path):
    path = tmp_path / "odd.ckpt"
    section = dict(model_section(), n_layer=3)  # the weights have 2 layers
    cfg = workspace_cfg(model=section)
    write_checkpoint(path, cfg=workspace_cfg())
    payload = read_workspace(path)
    torch.save(
        {"cfg": cfg, "state_dicts": payload["state_dicts"], "pickles": {}}, path, pickle_module=dill
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=r"missing \['decoder\.layers\.2"):
            load_checkpoint(path)


@pytest.mark.slow
def test_importing_policyprune_imports_no_family():
    code = (
        "import sys, policyprune as pp; "
        "print(any(m.startswith('policyprune.adapters') for m in sys.modules)); "
        "pp.load_diffusion_policy; print('policyprune.adapters.dpt.checkpoint' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "True"]
