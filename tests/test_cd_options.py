"""Consistency-distillation options (#15 item 2): each mechanism, then one convergence run each.

Mechanisms (fast): the epsilon parameterization reproduces the teacher's x0 at init; lognormal
interval draws follow their stated distribution (chi-square); inverse-dt weights are the
normalised closed form and reach the loss; the online target is the student; clipped-eps and
teacher substeps reach the teacher step; explicit sampling times pass through; bad values.

Convergence (slow, one per option, 1000 steps on the toy GMM of benchmarks/toy): the student's
best of 1/2/4-step samples lands near the teacher's DDPM-100 samples (sliced Wasserstein, the
same bound for every option) and well below the teacher's own 4-step DDIM. Which option helps
is measured by benchmarks/toy/cd_options.py, not asserted here.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
import torch

from conftest import toy_gmm
from policyprune.distill import ConsistencyDistiller, DistillConfig
from policyprune.distill.consistency import interval_distribution, noise_levels
from policyprune.sampling.schedules import EDMSchedule
from policyprune.sampling.solvers import DDIMSolver

ROOT = Path(__file__).resolve().parents[1]
F64 = torch.float64


@pytest.fixture(scope="module")
def toy():
    gmm = toy_gmm()
    return gmm, gmm.load_teacher(), gmm.schedule(), gmm.GMMAdapter()


def _distiller(toy, **kw):
    gmm, teacher, sched, adapter = toy
    student = copy.deepcopy(teacher)
    return ConsistencyDistiller(teacher, student, sched, adapter, DistillConfig(skip=10, **kw))


def _batch(gmm, b=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(b, 1, generator=g)
    return {"action": gmm.sample_actions(c, g), "cond": {"c": c}}


# ---- epsilon parameterization -----------------------------------------------------------------
def test_epsilon_student_at_init_is_the_teachers_x0(toy):
    gmm, teacher, sched, _ = toy
    d = _distiller(toy, parameterization="epsilon")
    g = torch.Generator().manual_seed(1)
    x = 2 * torch.randn(64, 2, generator=g)
    n = torch.randint(1, 101, (64,), generator=g)
    c = torch.rand(64, 1, generator=g)
    with torch.no_grad():
        f = d.consistency(d.student, x, n, {"c": c})
        x0_teacher = sched.predict(teacher(x, sched.t_model(n), c), x, n)[0]  # clipped
        c_skip, c_out = sched.boundary_scalings(n, 0.5, 10.0, dtype=x.dtype)
    want = c_skip[:, None] * x + c_out[:, None] * x0_teacher
    torch.testing.assert_close(f, want, rtol=0, atol=1e-6)
    assert (x0_teacher.abs() == 1).any()  # the teacher's clipping is part of it
    # the default ("sample") reads the same output as x0: far from the teacher's estimate
    d_x0 = _distiller(toy)
    with torch.no_grad():
        f_x0 = d_x0.consistency(d_x0.student, x, n, {"c": c})
    assert (f_x0 - want).abs().mean() > 0.1


def test_epsilon_denominator_clamp(toy):
    gmm, teacher, sched, _ = toy
    d = _distiller(toy, parameterization="epsilon", eps_alpha_min=0.5)
    x, eps = torch.full((2, 2), 0.3), torch.full((2, 2), 0.2)
    got = d.eps_to_x0(eps, x, torch.tensor([100, 3]))
    (a_top, b_top), (a_low, b_low) = sched.noise_values(100), sched.noise_values(3)
    assert a_top < 0.5 < a_low  # the clamp binds at the top only
    assert got[0, 0].item() == pytest.approx((0.3 - b_top * 0.2) / 0.5, rel=1e-6)
    assert got[1, 0].item() == pytest.approx((0.3 - b_low * 0.2) / a_low, rel=1e-6)
    free = _distiller(toy, parameterization="epsilon").eps_to_x0(eps, x, torch.tensor([100, 3]))
    assert (0.3 - b_top * 0.2) / a_top > 1 and free[0, 0].item() == 1.0  # clipped as the teacher


def test_epsilon_parameterization_needs_a_ddpm_teacher():
    with pytest.raises(TypeError, match="schedule: expected a DiscreteSchedule"):
        DistillConfig(parameterization="epsilon").resolve(EDMSchedule.exponential(10))
    with pytest.raises(ValueError, match=r"parameterization: expected one of \['sample', 'eps"):
        DistillConfig(parameterization="v")


# ---- interval sampling and loss weighting -----------------------------------------------------------
def _lognormal_probs(schedule, grid, mean, std):
    """The closed form, written from the formula: Phi((log s_{j+1} - m) / s) - Phi(...)."""

    def phi(v):
        return 0.5 * (1 + math.erf(v / math.sqrt(2)))

    sig = []
    for n in grid:
        abar = schedule.alpha_bar(n)
        sig.append(math.sqrt((1 - abar) / abar))
    cdf = [0.0] + [phi((math.log(s) - mean) / std) for s in sig[1:]]
    mass = [cdf[j + 1] - cdf[j] for j in range(len(grid) - 1)]
    return [m / sum(mass) for m in mass], sig


def test_lognormal_draws_follow_the_stated_distribution(toy):
    gmm, _, sched, _ = toy
    d = _distiller(toy, interval_sampling="lognormal")
    want, _ = _lognormal_probs(sched, d.grid, -1.1, 2.0)
    torch.testing.assert_close(d.interval_probs, torch.tensor(want, dtype=F64), rtol=1e-9, atol=0)
    counts = torch.zeros(len(want))
    for seed in range(8):
        _, _, n, n_up, _ = d._draw(_batch(gmm, 2500, seed))
        assert torch.equal(n_up - n, torch.full_like(n, 10))
        counts += torch.bincount(n // 10, minlength=len(want)).float()
    expected = counts.sum() * torch.tensor(want, dtype=torch.float32)
    chi2 = ((counts - expected) ** 2 / expected).sum().item()
    assert chi2 < 27.9, (chi2, counts, expected)  # df = 9, p = 0.001
    # not uniform: the draw really moved (the uniform chi-square against these counts is huge)
    uniform = counts.sum() / len(want)
    assert ((counts - uniform) ** 2 / uniform).sum().item() > 200


def test_default_draw_is_uniform_and_unchanged(toy):
    gmm, _, _, _ = toy
    d = _distiller(toy)
    torch.testing.assert_close(d.interval_probs, torch.full((10,), 0.1, dtype=F64))
    _, _, n, _, _ = d._draw(_batch(gmm, 64, 0))
    # the same generator stream as before the option existed: randint over the intervals
    g = torch.Generator()
    from policyprune.distill.common import mix_seed
    from policyprune.distill.consistency import SEED_MULTIPLIERS

    g.manual_seed(mix_seed(0, 0, 0, SEED_MULTIPLIERS))
    assert torch.equal(n, torch.randint(0, 10, (64,), generator=g) * 10)


def test_inverse_dt_weights_closed_form_and_reach_the_loss(toy, monkeypatch):
    gmm, _, sched, _ = toy
    d = _distiller(toy, loss_weighting="inverse_dt")
    _, sig = _lognormal_probs(sched, d.grid, 0.0, 1.0)
    raw = [1.0 / (sig[j + 1] - sig[j]) for j in range(10)]
    want = torch.tensor(raw, dtype=F64) / (sum(raw) / 10)
    torch.testing.assert_close(d.interval_weights, want, rtol=1e-9, atol=0)
    seen = {}
    real = d.distance

    def spy(pred, target, weight=None):
        seen["weight"] = weight
        return real(pred, target, weight)

    monkeypatch.setattr(d, "distance", spy)
    batch = _batch(gmm, 32, 3)
    draws = d.draws
    loss = d.loss(batch)
    d.draws = draws  # the same draw again, to read its intervals
    _, _, n, _, _ = d._draw(batch)
    torch.testing.assert_close(seen["weight"], want.float()[n // 10])
    # the weighted loss is the weighted mean of per-example squared errors
    pred, target = torch.randn(4, 2), torch.randn(4, 2)
    w = torch.tensor([0.5, 1.0, 2.0, 0.5])
    assert real(pred, target, w).item() == pytest.approx(
        ((pred - target).pow(2).mean(1) * w).mean().item(), rel=1e-6
    )
    assert torch.isfinite(loss)


def test_interval_distribution_edm_and_errors():
    e = EDMSchedule([0.5, 1.0, 3.0])
    assert noise_levels(e, [0, 1, 2, 3]) == [0.0, 0.5, 1.0, 3.0]
    probs, _ = interval_distribution(e, [0, 1, 2, 3], DistillConfig(interval_sampling="lognormal"))
    assert probs.sum().item() == pytest.approx(1.0) and (probs > 0).all()
    far = DistillConfig(interval_sampling="lognormal", lognormal_mean=80.0, lognormal_std=0.1)
    with pytest.raises(ValueError, match="puts no mass on the grid's noise levels"):
        interval_distribution(e, [0, 1, 2, 3], far)
    with pytest.raises(ValueError, match="lognormal_std: expected a finite float > 0, got 0"):
        DistillConfig(lognormal_std=0)
    with pytest.raises(ValueError, match=r"loss_weighting: expected one of \['uniform'"):
        DistillConfig(loss_weighting="snr")


# ---- target, teacher step, sampler ------------------------------------------------------------------
def test_online_target_is_the_student(toy):
    gmm, *_ = toy
    d = _distiller(toy, ema_start=0.0, ema_end=0.0)
    opt = torch.optim.SGD(d.student.parameters(), lr=0.1)
    d.loss(_batch(gmm)).backward()
    opt.step()
    assert d.update_target() == 0.0
    for (k, p), q in zip(d.student.named_parameters(), d.target.parameters()):
        assert torch.equal(p, q), k


def test_clipped_eps_and_substeps_reach_the_teacher_step(toy, monkeypatch):
    gmm, teacher, sched, _ = toy
    d = _distiller(toy, clipped_eps=True, teacher_substeps=5)
    assert isinstance(d.solver, DDIMSolver) and d.solver.clipped_eps
    n, n_up = torch.tensor([0, 40]), torch.tensor([10, 50])
    assert [p.tolist() for p in d._teacher_path(n, n_up)] == [
        [10, 50],
        [8, 48],
        [6, 46],
        [4, 44],
        [2, 42],
        [0, 40],
    ]
    calls = []
    real = teacher.forward

    def count(x, t, c):
        calls.append(t.clone())
        return real(x, t, c)

    monkeypatch.setattr(teacher, "forward", count)
    d.loss(_batch(gmm, 16))
    assert len(calls) == 5
    with pytest.raises(ValueError, match="teacher_substeps: expected a divisor of skip=10, got 3"):
        _distiller(toy, teacher_substeps=3)
    with pytest.raises(ValueError, match="clipped_eps: expected False for solver 'heun'"):
        DistillConfig(clipped_eps=True).resolve(EDMSchedule.exponential(10))
    with pytest.raises(TypeError, match="clipped_eps: expected a bool"):
        DistillConfig(clipped_eps=1)


def test_substeps_follow_the_finer_ode(toy):
    # ten DDIM substeps of one interval are the 100-point ODE: the same as stepping it by hand
    gmm, teacher, sched, adapter = toy
    d = _distiller(toy, teacher_substeps=10)
    g = torch.Generator().manual_seed(4)
    x, c = torch.randn(8, 2, generator=g), torch.rand(8, 1, generator=g)
    n_up = torch.full((8,), 60)
    den = d._teacher_denoiser({"c": c})
    with torch.no_grad():
        got = d.solver.solve(den, sched, x, d._teacher_path(n_up - 10, n_up))
        want = x
        for m in range(60, 50, -1):
            want = DDIMSolver().step(den, sched, want, m, m - 1)
        one = DDIMSolver().step(den, sched, x, 60, 50)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    assert (got - one).abs().max() > 1e-4


def test_sampler_takes_times_noise_scale_and_parameterization(toy):
    d = _distiller(toy, parameterization="epsilon")
    s = d.sampler(positions=[100, 37], noise_scale=0.9)
    assert s.positions == [100, 37] and s.nfe == 2 and s.noise_scale == 0.9
    assert s.parameterization == "epsilon"
    assert d.sampler(3).positions == [100, 70, 40]


# ---- convergence on the toy (one per option) ------------------------------------------------------------
STEPS = 1000
OPTIONS = {
    "epsilon": {"parameterization": "epsilon"},
    "online": {"ema_start": 0.0, "ema_end": 0.0},
    "lognormal": {"interval_sampling": "lognormal"},
    "inverse_dt": {"loss_weighting": "inverse_dt"},
    "huber": {"loss": "huber"},
    "clipped_eps": {"clipped_eps": True},
    "substeps": {"solver": "dpmpp_2m", "teacher_substeps": 5},
}


@pytest.fixture(scope="module")
def reference(toy):
    gmm, teacher, sched, adapter = toy
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        from policyprune.sampling import DDIMSampler

        ref = gmm.teacher_reference(teacher, n=1500)
        ddim4 = gmm.score_samplers({"ddim4": DDIMSampler(teacher, adapter, sched, 4)}, ref)
    finally:
        torch.set_num_threads(threads)
    return ref, ddim4["ddim4"]


@pytest.mark.slow
@pytest.mark.parametrize("option", list(OPTIONS))
def test_option_converges_on_the_toy(toy, reference, option):
    gmm, teacher, *_ = toy
    ref, ddim4 = reference
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = DistillConfig(skip=10, total_steps=STEPS, seed=0, **OPTIONS[option])
        d = gmm.distill_student(teacher, config, STEPS)
        sw = gmm.score_student(d, ref)  # NFE 1, 2, 4
    finally:
        torch.set_num_threads(threads)
    # A working few-step student: its best NFE lands near the DDPM-100 samples (the 10-step ODE
    # that skip 10 follows sits at ~0.03, a second DDPM-100 draw at ~0.01; the undistilled
    # copy is ~0.8 for x0 reading, the teacher's 4-step DDIM ~0.13).
    best = min(sw.values())
    assert best <= 0.09, (option, sw, ddim4)
    assert best <= 0.7 * ddim4, (option, sw, ddim4)


@pytest.mark.slow
def test_chosen_times_sampling_on_the_toy(toy, reference):
    # a student distilled with the defaults, sampled at 2 chosen positions: as good as the grid's
    gmm, teacher, *_ = toy
    ref, ddim4 = reference
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        d = gmm.distill_student(teacher, DistillConfig(skip=10, total_steps=STEPS), STEPS)
        sw = gmm.score_samplers(
            {"grid": d.sampler(2), "chosen": d.sampler(positions=[100, 30])}, ref
        )
    finally:
        torch.set_num_threads(threads)
    assert sw["chosen"] <= 0.08 and sw["chosen"] <= 0.5 * ddim4, sw
