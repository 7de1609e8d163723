"""Distribution-matching distillation (policyprune.distill.distribution_matching).

Mechanism tests on a tiny random MLP denoiser (the toy GMM's network, benchmarks/toy/gmm.py):
gradient routing of the one scalar loss, the generator at initialisation, the DMD gradient at
fake == teacher, bit-identical resume from a state dict stored as safetensors + JSON, config
validation, EDM teachers. One slow convergence test on the toy GMM with its checkpointed teacher.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch

from conftest import toy_gmm
from policyprune.distill import DistillConfig
from policyprune.distill.distribution_matching import (
    DistributionMatchingConfig,
    DistributionMatchingDistiller,
    GeneratorSampler,
)
from policyprune.errors import InvalidType, InvalidValue
from policyprune.sampling import DDPMSampler
from policyprune.sampling.schedules import EDMSchedule, Schedule

ROOT = Path(__file__).resolve().parents[1]


gmm = toy_gmm()


class SigmaGMMAdapter(gmm.GMMAdapter):
    """The toy network as an EDM x0 denoiser: its time input is the sigma (a float)."""

    name = "toy-gmm-sigma"
    time_kind = "sigma"


def _tiny(seed: int = 0):
    torch.manual_seed(seed)
    return gmm.GMMDenoiser(width=16, depth=2, temb=4)


def _batch(b: int = 8, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(b, 1, generator=g)
    return {"action": gmm.sample_actions(c, g), "cond": {"c": c}}


def _make(config=None, edm=False, perturb_fake=True, generator_seed=None):
    teacher = _tiny(0)
    student = copy.deepcopy(teacher) if generator_seed is None else _tiny(generator_seed)
    if edm:
        sched, adapter = EDMSchedule.exponential(10, 0.01, 2.0), SigmaGMMAdapter()
    else:
        sched, adapter = gmm.schedule(), gmm.GMMAdapter()
    d = DistributionMatchingDistiller(teacher, student, sched, adapter, config)
    if perturb_fake:  # so that the DMD gradient is not exactly zero
        with torch.no_grad():
            g = torch.Generator().manual_seed(5)
            for p in d.fake.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))
    return d


def _grads(loss, params):
    return torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)


def _is_zero(grads) -> bool:
    return all(g is None or not g.any() for g in grads)


# ---- gradient routing ------------------------------------------------------------------------
@pytest.mark.parametrize("anchor", ["teacher", "data"])
def test_each_part_reaches_only_its_network(anchor):
    d = _make(DistributionMatchingConfig(nfe=2, anchor_weight=0.5, anchor=anchor))
    gen, fake = list(d.generator.parameters()), list(d.fake.parameters())
    parts = d.losses(_batch())
    assert set(parts) == {"fake", "generator", "anchor"}
    g_gen, g_fake = _grads(parts["generator"], gen), _grads(parts["generator"], fake)
    assert not _is_zero(g_gen) and _is_zero(g_fake)
    a_gen, a_fake = _grads(parts["anchor"], gen), _grads(parts["anchor"], fake)
    assert not _is_zero(a_gen) and _is_zero(a_fake)
    f_gen, f_fake = _grads(parts["fake"], gen), _grads(parts["fake"], fake)
    assert _is_zero(f_gen) and not _is_zero(f_fake)


def test_one_scalar_backward_sums_the_parts_and_spares_the_teacher():
    d = _make(DistributionMatchingConfig(anchor_weight=0.25))
    gen, fake = list(d.generator.parameters()), list(d.fake.parameters())
    parts = d.losses(_batch())
    want_gen = _grads(parts["generator"] + 0.25 * parts["anchor"], gen)
    want_fake = _grads(parts["fake"], fake)
    d.draws -= 1  # replay the same draws
    d.loss(_batch()).backward()
    for p, w in zip(gen + fake, list(want_gen) + list(want_fake)):
        torch.testing.assert_close(p.grad, w, rtol=1e-5, atol=1e-7)
    assert all(p.grad is None for p in d.teacher.parameters())


def test_fake_steps_skip_the_generator_on_fake_only_calls():
    d = _make(DistributionMatchingConfig(fake_steps=3))
    seen = []
    for _ in range(6):
        for p in list(d.generator.parameters()) + list(d.fake.parameters()):
            p.grad = None
        step = d.is_generator_step
        d.loss(_batch()).backward()
        seen.append(step)
        gen_has_grad = any(p.grad is not None for p in d.generator.parameters())
        assert gen_has_grad == step
        assert ("generator" in d.last) == step
        assert all(p.grad is not None for p in d.fake.parameters())
    assert seen == [False, False, True, False, False, True]


def test_param_groups_split_generator_and_fake():
    d = _make()
    groups = d.param_groups(1e-5, 1e-4)
    assert [g["lr"] for g in groups] == [1e-5, 1e-4]
    ids = [{id(p) for p in g["params"]} for g in groups]
    assert ids[0] == {id(p) for p in d.generator.parameters()}
    assert ids[1] == {id(p) for p in d.fake.parameters()}
    assert not ids[0] & ids[1]
    with pytest.raises(InvalidValue, match="lr_fake"):
        d.param_groups(1e-5, 0.0)


# ---- the generator at initialisation ---------------------------------------------------------
def test_generator_at_init_is_the_students_clipped_x0_at_t_max():
    d = _make(perturb_fake=False, generator_seed=3)  # a student unlike the teacher
    sched, n = d.schedule, d.schedule.num_steps
    cond = {"c": torch.rand(64, 1)}
    z = 3.0 * torch.randn(64, 2)  # large, so that some x0 estimates are clipped
    with torch.no_grad():
        eps = d.generator(z, torch.full((64,), n - 1), cond["c"])
        abar = float(sched.alphas_cumprod[-1])
        want = ((z - (1 - abar) ** 0.5 * eps) / abar**0.5).clamp(-1, 1)
        got = d.generate(cond, z)
        sampled = d.sampler(1)(z, cond)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert (want.abs() == 1).any() and (want.abs() < 1).any()
    assert torch.equal(got, sampled)  # the exported sampler is the trained function


def test_two_step_generator_renoises_to_the_middle_position():
    d = _make(DistributionMatchingConfig(nfe=2), perturb_fake=False, generator_seed=3)
    sched = d.schedule
    assert d.config.positions == (100, 50)
    cond, z, z2 = {"c": torch.rand(16, 1)}, torch.randn(16, 2), torch.randn(1, 16, 2)

    def x0(x, n):
        a = float(sched._abar[n])
        eps = d.generator(x, torch.full((16,), n - 1), cond["c"])
        return ((x - (1 - a) ** 0.5 * eps) / a**0.5).clamp(-1, 1)

    with torch.no_grad():
        first = x0(z, 100)
        a = float(sched._abar[50])
        want = x0(a**0.5 * first + (1 - a) ** 0.5 * z2[0], 50)
        got = d.sampler()(z, cond, z2)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    with pytest.raises(InvalidValue, match="nfe"):
        d.sampler(1)


def test_straight_through_clip_passes_gradient_to_clipped_samples():
    d = _make(perturb_fake=False)
    z = torch.full((4, 2), 50.0)  # x0 estimates far outside [-1, 1]
    x = d.generate({"c": torch.rand(4, 1)}, z)
    assert (x.abs() == 1).all()
    grads = torch.autograd.grad(x.sum(), list(d.generator.parameters()), allow_unused=True)
    assert not _is_zero(grads)


# ---- the DMD gradient ------------------------------------------------------------------------
@pytest.mark.parametrize("weighting", ["eps", "dmd"])
@pytest.mark.parametrize("edm", [False, True])
def test_dmd_gradient_is_zero_when_fake_equals_teacher(weighting, edm):
    cfg = DistributionMatchingConfig(weighting=weighting)
    d = _make(cfg, edm=edm, perturb_fake=False, generator_seed=3)
    b = _batch(32)
    x, cond = b["action"], b["cond"]
    n, eps = torch.randint(1, d.schedule.num_steps + 1, (32,)), torch.randn(32, 2)
    assert torch.equal(d.dmd_gradient(x, cond, n, eps), torch.zeros_like(x))
    parts = d.losses(b)
    assert parts["generator"].item() == 0.0
    assert _is_zero(_grads(parts["generator"], list(d.generator.parameters())))
    with torch.no_grad():
        next(d.fake.parameters()).add_(0.1)
    assert d.dmd_gradient(x, cond, n, eps).abs().sum() > 0


def test_eps_weighting_is_the_epsilon_difference():
    d = _make()
    b = _batch(16)
    x, c = b["action"], b["cond"]["c"]
    n, eps = torch.randint(2, 99, (16,)), torch.randn(16, 2)
    x_t = d.schedule.add_noise(x, eps, n)
    with torch.no_grad():
        want = d.teacher(x_t, n - 1, c) - d.fake(x_t, n - 1, c)
    torch.testing.assert_close(d.dmd_gradient(x, b["cond"], n, eps), want, rtol=1e-4, atol=1e-5)


# ---- state and resume ------------------------------------------------------------------------
def _train(d, opt, steps, start):
    for i in range(start, start + steps):
        opt.zero_grad(set_to_none=True)
        d.loss(_batch(16, seed=100 + i)).backward()
        opt.step()


def _to_files(state, tmp_path):
    """A state dict through safetensors + JSON (what a checkpoint stores; no pickle)."""
    from safetensors.torch import load_file, save_file

    tensors = {
        f"{part}.{k}": v.detach().clone()
        for part in ("generator", "fake")
        for k, v in state[part].items()
    }
    save_file(tensors, str(tmp_path / "dmd.safetensors"))
    (tmp_path / "dmd.json").write_text(json.dumps(state["meta"]))
    loaded = load_file(str(tmp_path / "dmd.safetensors"))
    out = {"generator": {}, "fake": {}, "meta": json.loads((tmp_path / "dmd.json").read_text())}
    for key, value in loaded.items():
        part, _, name = key.partition(".")
        out[part][name] = value
    return out


def test_resume_from_a_saved_state_is_bit_identical(tmp_path):
    cfg = DistributionMatchingConfig(nfe=2, fake_steps=2, anchor_weight=0.1, seed=4)

    def fresh():
        d = _make(cfg, perturb_fake=False)
        return d, torch.optim.Adam(d.param_groups(1e-3, 1e-3), betas=(0.0, 0.999))

    d, opt = fresh()
    _train(d, opt, 3, 0)
    state = _to_files(d.state_dict(), tmp_path)
    opt_state = copy.deepcopy(opt.state_dict())
    _train(d, opt, 4, 3)

    e, opt_e = fresh()
    e.load_state_dict(state)
    opt_e.load_state_dict(opt_state)
    assert e.draws == 3
    _train(e, opt_e, 4, 3)
    for a, b in zip(d.state_dict()["generator"].values(), e.state_dict()["generator"].values()):
        assert torch.equal(a, b)
    for a, b in zip(d.state_dict()["fake"].values(), e.state_dict()["fake"].values()):
        assert torch.equal(a, b)
    # and the run did train: the generator moved away from the teacher
    moved = [
        not torch.equal(a, b) for a, b in zip(d.generator.parameters(), d.teacher.parameters())
    ]
    assert any(moved)


def test_load_state_checks_format_and_warns_on_another_config():
    d = _make()
    state = d.state_dict()
    bad = dict(state, meta=dict(state["meta"], format="something/1"))
    with pytest.raises(InvalidValue, match="format"):
        d.load_state_dict(bad)
    with pytest.raises(InvalidValue, match="state"):
        d.load_state_dict({"generator": {}})
    other = _make(DistributionMatchingConfig(seed=9))
    with pytest.warns(UserWarning, match="seed"):
        other.load_state_dict(state)


# ---- validation ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, field, kind",
    [
        ({"nfe": 3}, "nfe", InvalidValue),
        ({"nfe": 1.0}, "nfe", InvalidType),
        ({"nfe": 2, "positions": (100,)}, "positions", InvalidValue),
        ({"positions": (0,)}, "positions[0]", InvalidValue),
        ({"nfe": 2, "positions": (40, 80)}, "positions", InvalidValue),
        ({"positions": "100"}, "positions", InvalidType),
        ({"t_low": -0.1}, "t_low", InvalidValue),
        ({"t_high": 1.5}, "t_high", InvalidValue),
        ({"t_low": 0.6, "t_high": 0.5}, "t_low", InvalidValue),
        ({"guidance_scale": float("nan")}, "guidance_scale", InvalidValue),
        ({"anchor_weight": -1.0}, "anchor_weight", InvalidValue),
        ({"anchor": "ode"}, "anchor", InvalidValue),
        ({"anchor_nfe": 0}, "anchor_nfe", InvalidValue),
        ({"fake_steps": 0}, "fake_steps", InvalidValue),
        ({"weighting": "none"}, "weighting", InvalidValue),
        ({"seed": -1}, "seed", InvalidValue),
        ({"guidance_scale": 2.0, "anchor_weight": 0.1}, "anchor", InvalidValue),
    ],
)
def test_config_errors_name_the_field(kwargs, field, kind):
    with pytest.raises(kind) as info:
        DistributionMatchingConfig(**kwargs)
    assert info.value.field == field
    assert field in str(info.value)


def test_config_round_trips_and_checks_positions_against_the_schedule():
    cfg = DistributionMatchingConfig(nfe=2, positions=(90, 30), fake_steps=5)
    assert DistributionMatchingConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(InvalidValue, match="DistributionMatchingConfig"):
        DistributionMatchingConfig.from_dict({"nfe": 1, "skip": 10})
    with pytest.raises(InvalidValue) as info:
        DistributionMatchingConfig(positions=(200,)).resolve(gmm.schedule())
    assert info.value.field == "positions" and "100" in str(info.value)
    assert DistributionMatchingConfig(t_low=0.0, t_high=0.05).position_range(gmm.schedule()) == (
        1,
        5,
    )


def test_bad_arguments_get_clear_errors():
    teacher = _tiny()
    sched, ad = gmm.schedule(), gmm.GMMAdapter()
    with pytest.raises(InvalidType, match="adapter"):
        DistributionMatchingDistiller(teacher, _tiny(), sched, DistributionMatchingConfig())
    with pytest.raises(InvalidType, match="adapter"):
        DistributionMatchingDistiller(teacher, _tiny(), sched, DistillConfig())
    with pytest.raises(InvalidType, match="config"):
        DistributionMatchingDistiller(teacher, _tiny(), sched, ad, DistillConfig())
    with pytest.raises(InvalidValue, match="generator"):
        DistributionMatchingDistiller(teacher, teacher, sched, ad)
    with pytest.raises(InvalidValue, match="fake"):
        DistributionMatchingDistiller(teacher, _tiny(), sched, ad, fake=teacher)
    with pytest.raises(InvalidValue, match="uncond"):
        DistributionMatchingDistiller(
            teacher, _tiny(), sched, ad, DistributionMatchingConfig(guidance_scale=2.0)
        )

    class Custom(Schedule):
        kind = "discrete"

    with pytest.raises(TypeError, match="Custom"):
        DistributionMatchingDistiller(teacher, _tiny(), Custom(), ad)
    d = _make()
    with pytest.raises(InvalidValue, match="batch"):
        d.loss({"action": torch.zeros(4, 2)})


# ---- EDM teachers ----------------------------------------------------------------------------
def test_edm_generator_and_fake_loss():
    d = _make(edm=True, perturb_fake=False, generator_seed=3)
    s = d.schedule
    cond, z = {"c": torch.rand(8, 1)}, torch.randn(8, 2)
    with torch.no_grad():
        want = d.generator(z * s.sigma_max, torch.full((8,), s.sigma_max), cond["c"])
        got = d.generate(cond, z)
    torch.testing.assert_close(got, want)  # the EDM wrapper outputs x0: no clipping
    parts = d.losses(_batch(8))
    assert parts["generator"].item() == 0.0 and parts["fake"].item() > 0
    assert isinstance(d.sampler(), GeneratorSampler)


# ---- convergence on the toy GMM --------------------------------------------------------------
CONDITIONS = (0.1, 0.5, 0.9)
STEPS = 600


@pytest.mark.slow
def test_one_step_generator_moves_toward_the_teachers_ddpm_samples():
    """600 steps (batch 256, Adam betas (0, 0.999), lr 3e-5 generator / 1e-3 fake): the mean
    sliced-Wasserstein distance of the one-step generator's samples to the teacher's DDPM-100
    samples (c = 0.1, 0.5, 0.9; 2000 each) falls to <= 0.7x its value at initialisation
    (seen: 0.240 -> 0.136; benchmarks/toy/dmd_vs_consistency.py compares it with consistency)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        teacher, sched, adapter = gmm.load_teacher(), gmm.schedule(), gmm.GMMAdapter()
        torch.manual_seed(0)
        d = DistributionMatchingDistiller(teacher, copy.deepcopy(teacher).train(), sched, adapter)
        opt = torch.optim.Adam(d.param_groups(3e-5, 1e-3), betas=(0.0, 0.999))
        refs = {}
        with torch.no_grad():
            for cv in CONDITIONS:
                g = torch.Generator().manual_seed(7)
                cond = {"c": torch.full((2000, 1), cv)}
                refs[cv] = DDPMSampler(teacher, adapter, sched, 100).sample(cond, generator=g)

        def distance() -> float:
            out = []
            with torch.no_grad():
                for cv in CONDITIONS:
                    g = torch.Generator().manual_seed(8)
                    x = d.sampler().sample({"c": torch.full((2000, 1), cv)}, generator=g)
                    out.append(gmm.sliced_wasserstein(x, refs[cv]))
            return sum(out) / len(out)

        before = distance()
        gen = torch.Generator().manual_seed(123)
        for _ in range(STEPS):
            c = torch.rand(256, 1, generator=gen)
            opt.zero_grad(set_to_none=True)
            d.loss({"action": gmm.sample_actions(c, gen), "cond": {"c": c}}).backward()
            opt.step()
        after = distance()
    finally:
        torch.set_num_threads(threads)
    assert after <= 0.7 * before, (before, after)


def test_fit_checkpoint_resume_matches_an_uninterrupted_run(tmp_path):
    """Through the shared layer: policyprune.train.fit + policyprune.checkpoint directories."""
    from policyprune.train import fit

    cfg = DistributionMatchingConfig(fake_steps=2, seed=2)
    batches = [_batch(16, seed=200 + i) for i in range(3)]

    def run(steps, **kw):
        d = _make(cfg, perturb_fake=False)
        opt = torch.optim.Adam(d.param_groups(1e-3, 1e-3), betas=(0.0, 0.999))
        params = [p for g in opt.param_groups for p in g["params"]]
        fit(params, d.loss, batches, opt, steps, state={"distiller": d}, progress=False, **kw)
        return d

    whole = run(6)
    run(6, checkpoint=tmp_path / "ckpt", stop=lambda done: done == 3)
    resumed = run(6, resume=tmp_path / "ckpt")
    assert resumed.draws == whole.draws == 6
    for a, b in zip(
        whole.state_dict()["generator"].values(), resumed.state_dict()["generator"].values()
    ):
        assert torch.equal(a, b)
    for a, b in zip(whole.state_dict()["fake"].values(), resumed.state_dict()["fake"].values()):
        assert torch.equal(a, b)
    # save/load on their own: a fresh distiller picks up the counters and both networks
    whole.save(tmp_path / "own")
    other = _make(cfg, perturb_fake=False)
    other.load(tmp_path / "own")
    assert other.draws == 6
    assert all(torch.equal(a, b) for a, b in zip(other.fake.parameters(), whole.fake.parameters()))


@pytest.mark.slow
@pytest.mark.parametrize("nfe", [1, 2])
def test_generator_sampler_exports_to_onnx_with_parity(nfe, tmp_path):
    import onnxruntime  # noqa: F401  (a core dependency)

    from policyprune.deploy import export

    d = _make(DistributionMatchingConfig(nfe=nfe), perturb_fake=False, generator_seed=3)
    result = export(
        d.sampler().eval(),
        tmp_path / "g.onnx",
        example_inputs=gmm.GMMAdapter().example_inputs(d.generator, 2),
    )
    names = [i.name for i in result.spec.inputs]
    assert names == (["c", "noise", "step_noise"] if nfe == 2 else ["c", "noise"])
    assert result.parity.max_abs_err <= 1e-5
