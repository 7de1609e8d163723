"""LeRobot family: multi_task_dit (DDPM / flow) and pi0 / pi0.5 stand-ins written from LeRobot's
source (commit 7427f318; LeRobot itself needs Python >= 3.12 and torch < 2.12, so it is not
imported here).

Structural matching, block discovery (pi0's (VLM layer i, expert layer i) units), the once-per-
chunk condition (observation encoder / prefix key-value cache), parity with LeRobot's own
samplers and losses, gates -> one training step -> finalize, why the pruning unit is the pair,
bad input, export, and two toy runs: a pi0 expert depth-pruned and distilled from 10 Euler steps
to 1-2, and a multi_task_dit pruned and distilled to 4 steps.
"""

from __future__ import annotations

import copy
import time

import pytest
import torch

import policyprune as pp
from conftest import toy_gmm
from policyprune.adapters.lerobot import (
    LeRobotMultiTaskDiTAdapter,
    LeRobotMultiTaskDiTFlowAdapter,
    LeRobotPi0Adapter,
    build_multi_task_dit,
    build_pi0,
    build_pi05,
    schedule_for,
)
from policyprune.adapters.lerobot.model import (
    ACTION,
    OBS_LANGUAGE_ATTENTION_MASK,
    OBS_LANGUAGE_TOKENS,
    OBS_STATE,
    MultiTaskDiTConfig,
    PI0Config,
    multi_task_dit_batch,
    pi0_batch,
)
from policyprune.errors import InvalidType, InvalidValue
from policyprune.prune.surgery import CutMismatch
from policyprune.sampling import (
    DDIMSampler,
    DDPMSampler,
    DiscreteSchedule,
    FlowSampler,
    FlowSchedule,
)

VLM = "model.paligemma_with_expert.paligemma.model.language_model.layers"
EXPERT = "model.paligemma_with_expert.gemma_expert.model.layers"


def _trained_like(policy):
    """AdaLN-Zero starts every DiT block as the identity (a gate then has no gradient): give the
    modulation small random weights, as training would."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for block in policy.noise_predictor.transformer_blocks:
            lin = block.adaLN_modulation[-1]
            lin.weight.copy_(0.05 * torch.randn(lin.weight.shape, generator=g))
            lin.bias.copy_(0.05 * torch.randn(lin.bias.shape, generator=g))
    return policy


FAMILIES = {
    "pi0": (lambda: build_pi0("small"), "lerobot-pi0"),
    "pi05": (lambda: build_pi05("small"), "lerobot-pi0"),
    "dit": (lambda: _trained_like(build_multi_task_dit("small")), "lerobot-multi-task-dit"),
    "dit-flow": (lambda: _trained_like(build_multi_task_dit("small", objective="flow_matching")),
                 "lerobot-multi-task-dit-flow"),
}


def _batch(policy, n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    if isinstance(pp.get_adapter(policy), LeRobotPi0Adapter):
        return pi0_batch(policy, n, g)
    return multi_task_dit_batch(policy, n, g)


def _inputs(policy, n=2, seed=0):
    return pp.get_adapter(policy).example_inputs(policy, n, torch.Generator().manual_seed(seed))


def _denoise(policy, inp):
    with torch.no_grad():
        return pp.get_adapter(policy).denoise(policy.eval(), inp.sample, inp.t, inp.cond)


def _loss(policy, batch):
    """LeRobot's loss call for the family: ``policy(batch)``; for pi0 with gates attached the
    adapter's same-valued loss through the prefix cache (the joint forward bypasses the layers)."""
    adapter = pp.get_adapter(policy)
    if isinstance(adapter, LeRobotPi0Adapter) and hasattr(policy, "prune_gates"):
        return adapter.flow_matching_loss(policy, batch)[0]
    return policy(batch)[0]


# ---- matching and discovery -----------------------------------------------------------------
@pytest.mark.parametrize("family", list(FAMILIES))
def test_the_family_adapter_matches_and_the_others_refuse_with_a_reason(family):
    build, name = FAMILIES[family]
    policy = build()
    adapter = pp.get_adapter(policy)
    assert adapter.name == name and type(adapter).__module__ == "policyprune.adapters.lerobot.adapter"
    for other in pp.available_adapters():
        if other != name:
            why = pp.get_adapter(other).match(policy)
            assert isinstance(why, str) and why, (other, why)


def test_the_lerobot_adapters_refuse_the_other_families():
    from conftest import tiny_dpt

    for name in ("lerobot-pi0", "lerobot-multi-task-dit", "lerobot-multi-task-dit-flow"):
        assert pp.get_adapter(name).match(tiny_dpt()) is not None
    assert "flow matching" in LeRobotMultiTaskDiTAdapter().match(FAMILIES["dit-flow"][0]())
    up = build_multi_task_dit("small", objective="flow_matching", sigma_min=0.1)
    assert "sigma_min" in LeRobotMultiTaskDiTFlowAdapter().match(up)


def test_multi_task_dit_blocks_and_scored_matrices():
    policy = build_multi_task_dit("small")
    adapter = pp.get_adapter(policy)
    (group,) = adapter.block_groups(policy)
    assert group.name == "transformer_blocks" and group.container == "noise_predictor.transformer_blocks"
    assert [b.paths for b in group.blocks] == [
        (f"noise_predictor.transformer_blocks.{i}",) for i in range(4)
    ]
    mats = adapter.score_matrices(policy, group.blocks[1])
    assert sorted(mats) == ["attn.k", "attn.q", "attn.v", "mlp.0", "mlp.2"]  # no adaLN
    qkv = policy.noise_predictor.transformer_blocks[1].attn.qkv_proj.weight
    assert torch.equal(mats["attn.k"], qkv[32:64])
    (up, down), = adapter.mlp_pairs(policy, group.blocks[1])
    assert (up.out_features, down.in_features) == (128, 128)
    no_rope = build_multi_task_dit("small", use_rope=False)
    assert "multihead_attn.v" in adapter.score_matrices(no_rope, group.blocks[0])


@pytest.mark.parametrize("build", [build_pi0, build_pi05])
def test_pi0_units_pair_vlm_layer_i_with_expert_layer_i(build):
    policy = build("small")
    adapter = pp.get_adapter(policy)
    (group,) = adapter.block_groups(policy)
    assert group.name == "layers" and len(group) == 4
    assert [b.paths for b in group.blocks] == [(f"{VLM}.{i}", f"{EXPERT}.{i}") for i in range(4)]
    mats = adapter.score_matrices(policy, group.blocks[2])
    assert {"0.self_attn.q_proj", "1.self_attn.q_proj", "0.mlp.down_proj", "1.mlp.gate_proj"} <= set(mats)
    assert not any("dense" in k or "norm" in k for k in mats)  # AdaRMS maps the time
    expert = policy.get_submodule(f"{EXPERT}.2")
    assert torch.equal(mats["1.self_attn.k_proj"], expert.self_attn.k_proj.weight)
    assert adapter.mlp_pairs(policy, group.blocks[2]) == []
    # the bare PI0Pytorch matches too, with paths relative to it
    assert adapter.block_groups(policy.model)[0].blocks[0].paths[1] == EXPERT[6:] + ".0"


# ---- one denoiser call, the condition prepared once --------------------------------------------
@pytest.mark.parametrize("build", [build_pi0, build_pi05])
def test_flow_sampler_is_lerobots_sample_actions_with_the_prefix_cache_made_once(build):
    policy = build("small").eval()
    adapter = pp.get_adapter(policy)
    batch = _batch(policy)
    noise = torch.randn(3, 4, 4, generator=torch.Generator().manual_seed(1))
    ref = policy.model.sample_actions(*policy._model_inputs(batch), noise=noise)
    calls = {"vlm": 0, "expert": 0}
    hooks = [
        policy.get_submodule(f"{VLM}.0").register_forward_hook(
            lambda *_: calls.__setitem__("vlm", calls["vlm"] + 1)),
        policy.get_submodule(f"{EXPERT}.0").register_forward_hook(
            lambda *_: calls.__setitem__("expert", calls["expert"] + 1)),
    ]
    sampler = FlowSampler(policy, adapter, schedule_for(policy), 10)
    with torch.no_grad():
        out = sampler(noise, adapter.condition(policy, batch))
    for h in hooks:
        h.remove()
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-6)
    assert calls == {"vlm": 1, "expert": 10}
    prepared = adapter.prepare_condition(policy, adapter.condition(policy, batch))
    assert prepared["prefix_keys"].shape == (3, 4, 1, 6, 16)  # (B, layers, kv heads, P, Dh)


def test_multi_task_dit_flow_sampler_is_lerobots_euler_loop():
    policy = build_multi_task_dit("small", objective="flow_matching", num_integration_steps=8)
    adapter = pp.get_adapter(policy)
    batch = _batch(policy)
    b = policy._prepare_batch(batch)
    torch.manual_seed(3)
    ref = policy.objective.conditional_sample(policy.noise_predictor, 3,
                                              policy.observation_encoder.encode(b))
    torch.manual_seed(3)
    noise = torch.randn(3, 4, 2)
    schedule = schedule_for(policy)
    assert schedule.time_convention == "data_at_1" and schedule.num_steps == 8
    with torch.no_grad():
        out = FlowSampler(policy, adapter, schedule, 8)(noise, {k: v for k, v in batch.items()
                                                                 if k != ACTION})
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)


def test_multi_task_dit_schedule_is_the_cosine_ddpm_and_the_encoder_runs_once():
    policy = build_multi_task_dit("small")
    s = schedule_for(policy)
    ref = DiscreteSchedule.make(100, "squaredcos_cap_v2", clip_sample=1.0)
    assert (s.prediction_type, s.clip_sample, s.num_steps) == ("epsilon", 1.0, 100)
    torch.testing.assert_close(s.alphas_cumprod, ref.alphas_cumprod, rtol=0, atol=1e-6)
    adapter = pp.get_adapter(policy)
    calls = {"enc": 0, "net": 0}
    hooks = [
        policy.observation_encoder.vision_encoder.register_forward_hook(
            lambda *_: calls.__setitem__("enc", calls["enc"] + 1)),
        policy.noise_predictor.register_forward_hook(
            lambda *_: calls.__setitem__("net", calls["net"] + 1)),
    ]
    cond = {k: v for k, v in _batch(policy).items() if k != ACTION}
    with torch.no_grad():
        x = DDIMSampler(policy, adapter, s, 4).sample(cond, generator=torch.Generator().manual_seed(0))
    for h in hooks:
        h.remove()
    assert x.shape == (3, 4, 2) and calls == {"enc": 1, "net": 4}
    inp = _inputs(policy)
    direct = policy.noise_predictor(inp.sample, inp.t, conditioning_vec=policy.observation_encoder.encode(
        policy._prepare_batch(inp.cond)))
    torch.testing.assert_close(_denoise(policy, inp), direct)


@pytest.mark.parametrize("build", [build_pi0, build_pi05])
def test_the_adapter_loss_is_lerobots_loss_through_the_prefix_cache(build):
    policy = build("small").train()
    adapter = pp.get_adapter(policy)
    batch = _batch(policy)
    for reduction in ("mean", "none"):
        torch.manual_seed(5)
        joint, info = policy(batch, reduction)
        torch.manual_seed(5)
        cached, info2 = adapter.flow_matching_loss(policy, batch, reduction)
        torch.testing.assert_close(cached, joint, rtol=1e-5, atol=1e-6)
        assert len(info2["loss_per_dim"]) == 2 == len(info["loss_per_dim"])  # the real action dims


# ---- gates, one training step, finalize --------------------------------------------------------
@pytest.mark.parametrize("family", list(FAMILIES))
def test_gates_one_training_step_then_finalize_equals_the_hard_gated_model(family):
    policy = FAMILIES[family][0]()
    adapter = pp.get_adapter(policy)
    if isinstance(adapter, LeRobotPi0Adapter):
        policy.select_action(_batch(policy, 1))  # a filled action queue survives the copy
    gates = pp.insert_gates(policy, pp.PruneConfig(scheme="2:4"))
    opt = torch.optim.AdamW(gates.param_groups(lr=1e-3))
    policy.train()
    gates.step(0.5)
    loss = _loss(policy, _batch(policy))
    loss.backward()
    assert gates.logits[0].grad is not None and gates.logits[0].grad.abs().sum() > 0
    opt.step()
    inp = _inputs(policy)
    gated = _denoise(policy, inp)
    pruned, result = pp.finalize(policy)
    (kept,) = result.kept.values()
    assert len(kept) == 2 and not hasattr(policy, "prune_gates")
    torch.testing.assert_close(_denoise(pruned, inp), gated, rtol=1e-5, atol=1e-5)
    if isinstance(adapter, LeRobotPi0Adapter):
        for path in (VLM, EXPERT):
            layers = pruned.get_submodule(path)
            assert [la.self_attn.layer_idx for la in layers] == [0, 1]
            assert layers[0].self_attn.config.num_hidden_layers == 2
        for j, k in enumerate(kept):  # the pair survives together, weights unchanged
            for path in (VLM, EXPERT):
                assert torch.equal(pruned.get_submodule(f"{path}.{j}").mlp.up_proj.weight,
                                   policy.get_submodule(f"{path}.{k}").mlp.up_proj.weight)
        prepared = adapter.prepare_condition(pruned, inp.cond)
        assert prepared["prefix_keys"].shape[1] == 2  # one cache slot per kept pair
    else:
        assert pruned.config.num_layers == 2 == pruned.noise_predictor.num_layers
        assert policy.config.num_layers == 4  # the original is untouched
    pruned.train()
    loss, _ = pruned(_batch(pruned))  # LeRobot's own loss trains the cut model
    loss.backward()


@pytest.mark.parametrize("build", [build_pi0, build_pi05])
def test_lerobots_joint_training_forward_is_refused_while_gated(build):
    policy = build("small")
    pp.insert_gates(policy, pp.PruneConfig(scheme="2:4"))
    policy.train()
    with pytest.raises(InvalidValue, match=r"would have no effect.*language_model\.layers\.0"):
        policy(_batch(policy))


class ExpertOnlyAdapter(LeRobotPi0Adapter):
    """The expert layers alone as units, cache slots kept (the unit the adapter rejects)."""

    name = "test-lerobot-pi0-expert-only"

    def block_groups(self, policy):
        from policyprune.adapter import Block, BlockGroup

        return [BlockGroup("expert", EXPERT, tuple(Block(f"{EXPERT}.{i}", i) for i in range(4)))]

    def on_depth_changed(self, policy, group, depth):
        policy.model.paligemma_with_expert.gemma_expert.model.config.num_hidden_layers = depth


def test_why_the_unit_is_the_pair():
    inp = _inputs(build_pi0("small"))
    # 1. Cutting pairs without renumbering layer_idx leaves cache slots empty: refused by the check.
    policy = build_pi0("small")
    gates = pp.insert_gates(policy, pp.PruneConfig(scheme="2:4"))
    with torch.no_grad():
        gates.logits[0].copy_(torch.arange(6.0))  # some mask dropping a pair before a kept one
    original = LeRobotPi0Adapter.on_depth_changed
    try:
        LeRobotPi0Adapter.on_depth_changed = lambda self, p, g, d: None
        with pytest.raises(CutMismatch):
            pp.finalize(policy)
    finally:
        LeRobotPi0Adapter.on_depth_changed = original
    assert hasattr(policy, "prune_gates")  # left as it was
    pp.finalize(policy)
    # 2. The expert alone cuts correctly for sampling (unused slots are skipped), but LeRobot's
    #    training forward walks the towers in lock step and no longer runs.
    policy = build_pi0("small")
    adapter = ExpertOnlyAdapter()
    pp.insert_gates(policy, pp.PruneConfig(scheme="2:4"), adapter, example_inputs=inp)
    pruned, _ = pp.finalize(policy)
    assert len(pruned.get_submodule(EXPERT)) == 2 and len(pruned.get_submodule(VLM)) == 4
    assert "the VLM has 4 layers and the expert 2" in LeRobotPi0Adapter().match(pruned)
    with pytest.raises(ValueError, match="zip"):
        pruned.train()(pi0_batch(pruned, 2))


def test_save_and_load_pruned_pi0_rebuild_the_cut_model(tmp_path):
    policy = build_pi0("small")
    pp.insert_gates(policy, pp.PruneConfig(scheme="1:2"))
    pruned, result = pp.finalize(policy)
    pp.save_pruned(pruned, result, tmp_path / "pi0")
    loaded, again = pp.load_pruned(build_pi0("small", seed=1), tmp_path / "pi0")
    assert again.kept == result.kept
    assert [la.self_attn.layer_idx for la in loaded.get_submodule(EXPERT)] == [0, 1]
    inp = _inputs(pruned)
    torch.testing.assert_close(_denoise(loaded, inp), _denoise(pruned, inp), rtol=0, atol=0)


# ---- bad input -----------------------------------------------------------------------------------
def test_bad_input_names_the_field():
    pi0, dit = build_pi0("small"), build_multi_task_dit("small")
    a, d = LeRobotPi0Adapter(), LeRobotMultiTaskDiTAdapter()
    inp = a.example_inputs(pi0, 2)
    with pytest.raises(ValueError, match=r"cond\['lang_tokens'\]: missing"):
        a.denoise(pi0, inp.sample, inp.t, {k: v for k, v in inp.cond.items() if k != "lang_tokens"})
    with pytest.raises(InvalidValue, match=r"cond\['images'\]"):
        a.denoise(pi0, inp.sample, inp.t, {**inp.cond, "images": inp.cond["images"][:, 0]})
    with pytest.raises(InvalidValue, match="reduction"):
        a.flow_matching_loss(pi0, _batch(pi0), "sum")
    with pytest.raises(InvalidType, match="policy"):
        a.condition(dit, _batch(pi0))
    with pytest.raises(InvalidType, match="PI0Policy"):
        a.flow_matching_loss(torch.nn.Linear(2, 2), {})
    short = a.prepare_condition(pi0, inp.cond)
    short["prefix_keys"], short["prefix_values"] = short["prefix_keys"][:, :2], short["prefix_values"][:, :2]
    with pytest.raises(InvalidValue, match="cache slots"):
        a.denoise_prepared(pi0, inp.sample, inp.t, short)
    dinp = d.example_inputs(dit, 2)
    with pytest.raises(InvalidValue, match=r"observation\.state"):
        d.denoise(dit, dinp.sample, dinp.t, {**dinp.cond, OBS_STATE: dinp.cond[OBS_STATE][:, 0]})
    with pytest.raises(InvalidValue, match="n_action_steps"):
        PI0Config(chunk_size=4, n_action_steps=8)
    with pytest.raises(InvalidValue, match="hidden_dim"):
        MultiTaskDiTConfig(hidden_dim=30, num_heads=4)
    with pytest.raises(InvalidValue, match="action_expert_variant"):
        build_pi0("small", action_expert_variant="gemma_300m")  # 8 heads of 256 vs 2 of 16
    with pytest.raises(InvalidType, match="schedule|policy"):
        schedule_for(torch.nn.Linear(2, 2))


def test_presets_are_discovered_without_building_them():
    from policyprune.cli import discover_presets

    found = discover_presets()
    assert found["lerobot-pi0"][0] == "lerobot-pi0" and found["lerobot-pi05"][0] == "lerobot-pi0"
    assert found["lerobot-multi-task-dit"][0] == "lerobot-multi-task-dit"
    assert found["lerobot-multi-task-dit-flow"][0] == "lerobot-multi-task-dit-flow"


def test_the_default_size_multi_task_dit_preset_is_lerobots_teacher():
    from policyprune.adapters.lerobot.presets import PRESETS

    spec = PRESETS["lerobot-multi-task-dit"]()
    assert spec.network_calls == 100 and spec.sampler_kind == "DDPMSampler"
    assert len(spec.policy.noise_predictor.transformer_blocks) == 6
    assert spec.policy.noise_predictor.hidden_size == 512
    assert [c.name for c in spec.components()] == ["condition encoder (prepare_condition)", "denoiser"]
    assert any("random weights" in n for n in spec.notes)
    flow = PRESETS["lerobot-multi-task-dit-flow"]()
    assert flow.sampler.schedule.time_convention == "data_at_1" and flow.network_calls == 100


# ---- export ------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("family", ["pi0", "dit"])
def test_pruned_sampler_exports_to_onnx_with_parity(tmp_path, family):
    from policyprune.deploy import export
    from policyprune.sampling import ConsistencySampler

    policy = FAMILIES[family][0]()
    adapter = pp.get_adapter(policy)
    pp.insert_gates(policy, pp.PruneConfig(scheme="2:4"))
    pruned, _ = pp.finalize(policy)
    if family == "pi0":
        sampler = ConsistencySampler(pruned, adapter, FlowSchedule(10), 2, parameterization="velocity")
        names = ["images", "img_masks", "lang_masks", "lang_tokens", "state", "noise", "step_noise"]
    else:
        sampler = ConsistencySampler(pruned, adapter, schedule_for(pruned), 4)
        names = ["observation_images_cam0", "observation_language_attention_mask",
                 "observation_language_tokens", "observation_state", "noise", "step_noise"]
    result = export(sampler, tmp_path / f"{family}.onnx", parity_draws=2)
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4, result.parity
    assert [t.name for t in result.spec.inputs] == names


# ---- toy tasks: prune + distil -----------------------------------------------------------------
# Actions: 4-step chunks of 2-D points, one of two straight trajectories (mode A from
# (-0.5, 0.5) up-right, mode B from (0.5, -0.5) down-left, noise 0.05); the language token
# k = 1, 2, 3 sets P(mode A) = 0.15, 0.5, 0.85. Images and state are noise: the model must read
# the task through the language prefix (pi0: the prefix key/value cache).
P_A = (0.15, 0.5, 0.85)
RAMP = torch.arange(4.0)[:, None] * 0.1
MODE_A, MODE_B = torch.tensor([-0.5, 0.5]) + RAMP, torch.tensor([0.5, -0.5]) - RAMP


def toy_actions(task, g):
    pick = torch.rand(task.shape[0], generator=g) < torch.tensor(P_A)[task]  # (B,)
    return torch.where(pick[:, None, None], MODE_A, MODE_B) + 0.05 * torch.randn(
        task.shape[0], 4, 2, generator=g)  # (B, 4, 2)


def toy_batch(n, g, task=None, steps=None):
    """A LeRobot batch: pi0's (steps None) or multi_task_dit's with ``steps`` obs steps."""
    task = torch.randint(0, 3, (n,), generator=g) if task is None else torch.full((n,), task)
    lead = (n,) if steps is None else (n, steps)
    side = 8 if steps is None else 16
    return {
        "observation.images.cam0": torch.rand(*lead, 3, side, side, generator=g),
        OBS_STATE: torch.randn(*lead, 2, generator=g),
        OBS_LANGUAGE_TOKENS: torch.stack([task + 1, torch.zeros_like(task)], 1),
        OBS_LANGUAGE_ATTENTION_MASK: torch.ones(n, 2, dtype=torch.bool),
        ACTION: toy_actions(task, g),
    }


def _train(params, steps, lr, loss_fn, hook=None):
    opt = torch.optim.Adam(params, lr)
    lrs = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for i in range(steps):
        if hook is not None:
            hook(i)
        loss = loss_fn()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        lrs.step()
    return float(loss.detach())


def _score(samplers, reference, conds, gmm):
    """Mean sliced Wasserstein (flattened chunks) of each sampler to the reference samples."""
    out = dict.fromkeys(samplers, 0.0)
    with torch.no_grad():
        for cond, ref in zip(conds, reference):
            for name, s in samplers.items():
                x = s.sample(cond, generator=torch.Generator().manual_seed(9))
                out[name] += gmm.sliced_wasserstein(x.flatten(1), ref.flatten(1)) / len(conds)
    return out


@pytest.fixture(scope="module")
def pi0_toy():
    """Train a pi0 teacher with LeRobot's loss (800 steps), prune (VLM, expert) pairs 2:4 with
    gates (200 steps), consistency-distil the 2-pair student onto the 10-step Euler teacher
    (500 steps); one thread."""
    from policyprune.distill import ConsistencyDistiller, DistillConfig

    gmm = toy_gmm()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.time()
    try:
        g = torch.Generator().manual_seed(0)
        teacher = build_pi0("small", 0, max_state_dim=2, max_action_dim=2).train()
        adapter = pp.get_adapter(teacher)
        _train(teacher.parameters(), 800, 3e-3, lambda: teacher(toy_batch(128, g))[0])
        teacher.eval()
        student = copy.deepcopy(teacher).train()
        gates = pp.insert_gates(student, pp.PruneConfig(scheme="2:4"))
        opt_groups = gates.param_groups(lr=1e-3)
        _train(opt_groups, 200, 1e-3,
               lambda: adapter.flow_matching_loss(student, toy_batch(128, g))[0],
               hook=lambda i: gates.step(i / 199))
        pruned, result = pp.finalize(student)
        schedule = FlowSchedule(10)
        torch.manual_seed(0)
        d = ConsistencyDistiller(teacher, pruned.train(), schedule, adapter,
                                 DistillConfig(parameterization="velocity", total_steps=500))

        def distil_loss():
            b = toy_batch(128, g)
            return d.loss({"action": b[ACTION], "cond": adapter.condition(teacher, b)})

        opt = torch.optim.Adam(pruned.parameters(), 1e-3)
        lrs = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 500)
        for _ in range(500):
            loss = distil_loss()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            lrs.step()
            d.update_target()
        conds = [adapter.condition(teacher, toy_batch(1000, torch.Generator().manual_seed(5), k))
                 for k in range(3)]
        with torch.no_grad():
            refs = [FlowSampler(teacher, adapter, schedule, 10).sample(
                c, generator=torch.Generator().manual_seed(7)) for c in conds]
        mass = [float((r[:, 0, 0] < 0).float().mean()) for r in refs]
        sw = _score({"euler10_again": FlowSampler(teacher, adapter, schedule, 10),
                     "euler1": FlowSampler(teacher, adapter, schedule, 1),
                     "cm1": d.sampler(1), "cm2": d.sampler(2)}, refs, conds, gmm)
    finally:
        torch.set_num_threads(threads)
    return {"sw": sw, "mass": mass, "kept": result.kept, "target": d.target,
            "seconds": time.time() - t0}


@pytest.mark.slow
def test_pi0_expert_pruned_and_distilled_to_1_2_steps_matches_the_10_step_teacher(pi0_toy):
    # Measured (1 thread, beside two benchmark trainings): teacher mass on mode A 0.14 / 0.52 /
    # 0.88 (data 0.15 / 0.5 / 0.85); sliced Wasserstein to the teacher's 10-step Euler samples:
    # a second 10-step draw 0.018 (the floor), the teacher's own 1-step Euler 0.219 (it lands
    # between the modes), the 2-pair student distilled to 1 step 0.080, to 2 steps 0.074;
    # 60-130 s.
    sw, mass = pi0_toy["sw"], pi0_toy["mass"]
    print(f"pi0 toy ({pi0_toy['seconds']:.0f} s): kept {pi0_toy['kept']}, mass {mass}, sw {sw}")
    assert all(abs(m - p) < 0.1 for m, p in zip(mass, P_A)), mass
    assert sw["euler10_again"] < 0.04, sw
    for k in ("cm1", "cm2"):
        assert sw[k] <= 0.12, sw
        assert sw[k] <= 0.5 * sw["euler1"], sw
    assert sw["cm2"] <= sw["cm1"] + 0.02, sw
    target = pi0_toy["target"]
    assert len(target.get_submodule(EXPERT)) == len(target.get_submodule(VLM)) == 2


@pytest.fixture(scope="module")
def dit_toy():
    """Train a multi_task_dit DDPM teacher with LeRobot's loss (1000 steps), prune 2:4 with gates
    (200 steps), trajectory-distil the 2-block student to 4 DDIM steps from a bank of the
    teacher's ODE (DPM-Solver++ 20 steps, 4096 chunks; 600 steps); one thread."""
    from policyprune.distill import TrajectoryConfig, TrajectoryDistiller

    gmm = toy_gmm()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    t0 = time.time()
    try:
        g = torch.Generator().manual_seed(0)
        teacher = build_multi_task_dit("small", 0).train()
        adapter = pp.get_adapter(teacher)
        train = [p for p in teacher.parameters() if p.requires_grad]  # CLIP text is frozen
        _train(train, 1000, 2e-3, lambda: teacher(toy_batch(128, g, steps=2))[0])
        teacher.eval()
        student = copy.deepcopy(teacher).train()
        gates = pp.insert_gates(student, pp.PruneConfig(scheme="2:4"))
        _train(gates.param_groups(lr=1e-3), 200, 1e-3,
               lambda: student(toy_batch(128, g, steps=2))[0],
               hook=lambda i: gates.step(i / 199))
        pruned, result = pp.finalize(student)
        schedule = schedule_for(teacher)
        d = TrajectoryDistiller(teacher, pruned.train(), schedule, adapter,
                                TrajectoryConfig(nfe=4, seed=0))
        big = toy_batch(4096, g, steps=2)
        bank = d.trajectories({"action": big.pop(ACTION), "cond": big})

        def distil_loss():
            i = torch.randint(0, 4096, (128,), generator=g)
            return d.loss({"action": bank["action"][i], "noise": bank["noise"][i],
                           "trajectory": bank["trajectory"][i],
                           "cond": {k: v[i] for k, v in bank["cond"].items()}})

        _train([p for p in pruned.parameters() if p.requires_grad], 600, 1e-3, distil_loss)
        pruned.eval()
        conds = []
        for k in range(3):
            b = toy_batch(600, torch.Generator().manual_seed(5), k, steps=2)
            b.pop(ACTION)
            conds.append(b)
        with torch.no_grad():
            refs = [DDPMSampler(teacher, adapter, schedule, 100).sample(
                c, generator=torch.Generator().manual_seed(7)) for c in conds]
        mass = [float((r[:, 0, 0] < 0).float().mean()) for r in refs]
        sw = _score({"ddpm100_again": DDPMSampler(teacher, adapter, schedule, 100),
                     "ddim4": DDIMSampler(teacher, adapter, schedule, 4),
                     "student4": d.sampler()}, refs, conds, gmm)
    finally:
        torch.set_num_threads(threads)
    return {"sw": sw, "mass": mass, "kept": result.kept, "student": pruned,
            "sampler": d.sampler(), "seconds": time.time() - t0}


@pytest.mark.slow
def test_multi_task_dit_pruned_and_distilled_to_4_steps_matches_the_ddpm_teacher(dit_toy):
    # Measured (1 thread, beside two benchmark trainings): teacher mass on mode A 0.18 / 0.51 /
    # 0.85; sliced Wasserstein to the teacher's DDPM-100 samples: a second DDPM-100 draw 0.009
    # (the floor), the teacher with 4 DDIM steps 0.083, the 2-block student with 4 steps 0.051;
    # 100-150 s.
    sw, mass = dit_toy["sw"], dit_toy["mass"]
    print(f"dit toy ({dit_toy['seconds']:.0f} s): kept {dit_toy['kept']}, mass {mass}, sw {sw}")
    assert all(abs(m - p) < 0.1 for m, p in zip(mass, P_A)), mass
    assert sw["ddpm100_again"] < 0.04, sw
    assert sw["student4"] <= 0.08, sw
    assert sw["student4"] <= 0.75 * sw["ddim4"], sw
    assert len(dit_toy["student"].noise_predictor.transformer_blocks) == 2
    assert dit_toy["sampler"].nfe == 4
