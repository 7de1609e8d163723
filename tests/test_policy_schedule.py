"""``Adapter.policy_schedule``: a sampler built without a schedule uses the policy's own.

The generic default for a flow adapter is 10 Euler steps with noise at ``t = 1``; LeRobot's
flow-matching ``multi_task_dit`` integrates 100 steps with *data* at ``t = 1``. Before the
hook, ``build_sampler(policy, adapter)`` and ``PolicySpec.from_policy`` silently sampled it on the
wrong grid and time convention.
"""

from __future__ import annotations

from policyprune import get_adapter
from policyprune.adapters.dpt import TransformerForDiffusion
from policyprune.adapters.lerobot.presets import build_multi_task_dit, build_pi0
from policyprune.bench.spec import PolicySpec
from policyprune.sampling.flow import FlowSchedule
from policyprune.sampling.registry import build_sampler
from policyprune.sampling.schedules import DiscreteSchedule


def test_flow_dit_samples_on_its_own_grid_and_time_convention():
    policy = build_multi_task_dit("small", objective="flow_matching")
    adapter = get_adapter(policy)
    teacher = build_sampler(policy, adapter)
    assert isinstance(teacher.schedule, FlowSchedule)
    assert teacher.schedule.time_convention == "data_at_1"
    assert teacher.schedule.num_steps == policy.config.num_integration_steps == teacher.nfe
    spec = PolicySpec.from_policy(policy)
    assert spec.sampler.schedule.time_convention == "data_at_1"
    # a student at fewer steps keeps the teacher's convention
    assert build_sampler(policy, adapter, "flow", 4).schedule.time_convention == "data_at_1"


def test_policies_without_a_readable_schedule_keep_the_default():
    m = TransformerForDiffusion(2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1, n_head=2,
                                n_emb=16, causal_attn=True)  # fmt: skip
    adapter = get_adapter(m)
    assert adapter.policy_schedule(m) is None
    s = build_sampler(m, adapter, "ddpm")
    assert isinstance(s.schedule, DiscreteSchedule) and s.nfe == 100
    pi0 = build_pi0("small")
    own = get_adapter(pi0).policy_schedule(pi0)
    assert repr(own) == repr(FlowSchedule(int(pi0.config.num_inference_steps)))
    assert build_sampler(pi0, get_adapter(pi0)).nfe == own.num_steps


def test_an_explicit_schedule_still_wins():
    policy = build_multi_task_dit("small", objective="flow_matching")
    mine = FlowSchedule(6, time_convention="noise_at_1")  # the policy's own is data_at_1
    s = build_sampler(policy, get_adapter(policy), "flow", 3, schedule=mine)
    assert s.schedule.time_convention == "noise_at_1" and s.nfe == 3
