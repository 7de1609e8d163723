"""ODE steps against their formulas and exact solutions."""

from __future__ import annotations

import math

import pytest
import torch

from policyprune.sampling.schedules import DiscreteSchedule, EDMSchedule
from policyprune.sampling.solvers import (
    DDIMSolver,
    DPMSolverPP2M,
    EulerSolver,
    HeunSolver,
    default_skip,
    default_solver,
    get_solver,
    guided,
)

F64 = torch.float64


def _randn(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=F64)


# ---- DDIM ----------------------------------------------------------------------------------------
def test_ddim_step_matches_formula():
    s = DiscreteSchedule.make(100, "squaredcos_cap_v2")
    x, out = _randn(4, 3, seed=1), _randn(4, 3, seed=2)
    ac = s.alphas_cumprod
    for n_from, n_to in [(50, 40), (100, 90), (10, 0), (30, 29)]:
        ab_t = ac[n_from - 1].item()
        ab_prev = ac[n_to - 1].item() if n_to > 0 else 1.0
        x0 = (x - math.sqrt(1 - ab_t) * out) / math.sqrt(ab_t)
        want = math.sqrt(ab_prev) * x0 + math.sqrt(1 - ab_prev) * out
        got = DDIMSolver().step(lambda xx, n: out, s, x, n_from, n_to)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        # per-sample tensor positions give the same numbers as python ints
        got_t = DDIMSolver().step(
            lambda xx, n: out, s, x, torch.full((4,), n_from), torch.full((4,), n_to)
        )
        torch.testing.assert_close(got_t, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("ptype", ["epsilon", "sample", "v_prediction"])
def test_ddim_is_exact_for_a_point_mass(ptype):
    # Data = one point x*: the exact teacher keeps eps fixed, so DDIM lands on the forward
    # process' own sample at every target position.
    s = DiscreteSchedule.make(100, prediction_type=ptype)
    xstar, eps = _randn(1, 2, seed=3), _randn(6, 2, seed=4)
    n_from = torch.tensor([100, 100, 60, 30, 10, 1])
    n_to = torch.tensor([90, 0, 50, 0, 0, 0])
    x = s.add_noise(xstar.expand(6, 2), eps, n_from)

    def oracle(xx, n):
        a, b = s._noise_coeffs(n, xx)
        e = (xx - a * xstar) / b
        return {"epsilon": e, "sample": xstar.expand_as(xx), "v_prediction": a * e - b * xstar}[
            ptype
        ]

    got = DDIMSolver().step(oracle, s, x, n_from, n_to)
    torch.testing.assert_close(got, s.add_noise(xstar.expand(6, 2), eps, n_to), rtol=0, atol=1e-9)


def test_ddim_clipped_eps_same_as_old_path_unless_clipping_binds():
    s = DiscreteSchedule.make(100, clip_sample=1.0)
    x, small = _randn(8, 3, seed=5), 0.01 * _randn(8, 3, seed=6)
    n_from, n_to = torch.full((8,), 5), torch.full((8,), 2)  # low noise: |x0| stays < 1 here
    old = DDIMSolver().step(lambda xx, n: small, s, 0.5 * x.clamp(-1, 1), n_from, n_to)
    new = DDIMSolver(clipped_eps=True).step(
        lambda xx, n: small, s, 0.5 * x.clamp(-1, 1), n_from, n_to
    )
    torch.testing.assert_close(new, old, rtol=0, atol=1e-12)
    # at the top of the cosine schedule clipping binds: the two steps differ, and the clipped
    # variant lands on a x0 + b eps of a pair consistent with x_t
    top = torch.full((8,), 100)
    old = DDIMSolver().step(lambda xx, n: small, s, 3 * x, top, n_to)
    new = DDIMSolver(clipped_eps=True).step(lambda xx, n: small, s, 3 * x, top, n_to)
    x0, eps = s.predict(small, 3 * x, top, clipped_eps=True)
    a, b = s._noise_coeffs(n_to, x)
    torch.testing.assert_close(new, a * x0 + b * eps, rtol=0, atol=1e-12)
    assert (new - old).abs().max() > 0.1


# ---- DPM-Solver++(2M) ----------------------------------------------------------------------------
@pytest.mark.parametrize("clipped_eps", [False, True])
def test_dpmpp_first_step_is_ddim(clipped_eps):
    s = DiscreteSchedule.make(100, clip_sample=1.0)
    x, out = 2 * _randn(6, 3, seed=1), _randn(6, 3, seed=2)
    n_from = torch.tensor([100, 100, 60, 30, 10, 1])
    n_to = torch.tensor([90, 0, 50, 0, 5, 0])
    want = DDIMSolver(clipped_eps).step(lambda xx, n: out, s, x, n_from, n_to)
    got = DPMSolverPP2M(clipped_eps).step(lambda xx, n: out, s, x, n_from, n_to)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-10)
    for i in range(6):  # python-int positions (samplers) give the same numbers
        row = out[i : i + 1]
        one = DPMSolverPP2M(clipped_eps).step(
            lambda xx, n, row=row: row, s, x[i : i + 1], int(n_from[i]), int(n_to[i])
        )
        torch.testing.assert_close(one, want[i : i + 1], rtol=0, atol=1e-10)


def test_dpmpp_second_order_formula_and_per_sample_paths():
    # three steps by hand from the published update, against int and tensor positions
    s = DiscreteSchedule.make(100)
    x = _randn(3, 2, seed=7)

    def teacher(xx, n):
        return torch.sin(xx) * 0.7  # any smooth epsilon field

    path = [100, 60, 30, 0]
    y, prev = x, None
    for n_from, n_to in zip(path[:-1], path[1:]):
        a_s, b_s = s.noise_values(n_from)
        a_t, b_t = s.noise_values(n_to)
        x0 = (y - b_s * teacher(y, n_from)) / a_s
        lam_s = math.log(a_s / b_s)
        d = x0
        if prev is not None and b_t > 0:
            r = (lam_s - prev[1]) / (math.log(a_t / b_t) - lam_s)
            d = (1 + 1 / (2 * r)) * x0 - 1 / (2 * r) * prev[0]
        exp_neg_h = math.exp(-(math.log(a_t / b_t) - lam_s)) if b_t else 0.0
        y = b_t / b_s * y - a_t * (exp_neg_h - 1) * d
        prev = (x0, lam_s)
    got = DPMSolverPP2M().solve(teacher, s, x, path)
    torch.testing.assert_close(got, y, rtol=0, atol=1e-10)
    tpath = [torch.full((3,), n) for n in path]
    torch.testing.assert_close(DPMSolverPP2M().solve(teacher, s, x, tpath), y, rtol=0, atol=1e-10)
    # a batch whose last position differs per sample (distillation: some intervals end at 0)
    mixed = [torch.tensor([100, 50, 40]), torch.tensor([80, 30, 30]), torch.tensor([60, 10, 0])]
    got = DPMSolverPP2M().solve(teacher, s, x, mixed)
    for i in range(3):
        one = DPMSolverPP2M().solve(teacher, s, x[i : i + 1], [int(p[i]) for p in mixed])
        torch.testing.assert_close(got[i : i + 1], one, rtol=0, atol=1e-10)


def _gaussian_teacher(s, mu, sd):
    """The exact epsilon of data N(mu, sd^2): E[x0 | x_t] is affine in x_t."""

    def teacher(x, n):
        a, b = s._noise_coeffs(n, x)
        x0 = mu + a * sd**2 / (a * a * sd**2 + b * b) * (x - a * mu)
        return (x - a * x0) / b

    return teacher


def test_dpmpp_converges_to_the_exact_ode_faster_than_ddim():
    # Gaussian data: the probability-flow ODE maps x_T to mu + sd (x_T - a_T mu) / std(x_T)
    mu, sd = 0.3, 0.5
    s = DiscreteSchedule.make(1000, "linear")
    teacher = _gaussian_teacher(s, mu, sd)
    x = torch.linspace(-3, 3, 7, dtype=F64)[:, None]
    a_t, b_t = s.noise_values(1000)
    exact = mu + sd * (x - a_t * mu) / math.sqrt(a_t**2 * sd**2 + b_t**2)
    err = {"ddim": [], "dpm": []}
    for nfe in (10, 20, 40):
        path = [*s.sampling_positions(nfe), 0]
        for name, solver in (("ddim", DDIMSolver()), ("dpm", DPMSolverPP2M())):
            err[name].append((solver.solve(teacher, s, x, path) - exact).abs().max().item())
    assert err["dpm"][0] < err["ddim"][0], err
    for e_ddim, e_dpm in zip(err["ddim"][1:], err["dpm"][1:]):
        assert e_dpm < e_ddim / 3, err
    # DDIM is first order (error halves with twice the steps); DPM-Solver++ shrinks faster
    assert all(1.6 < err["ddim"][i] / err["ddim"][i + 1] < 2.5 for i in range(2)), err
    assert all(err["dpm"][i] / err["dpm"][i + 1] > 3.5 for i in range(2)), err
    # and its 40 steps beat DDIM's 1000
    ddim1000 = DDIMSolver().solve(teacher, s, x, [*s.sampling_positions(1000), 0])
    assert err["dpm"][2] < (ddim1000 - exact).abs().max().item(), err


def test_dpmpp_on_edm_point_mass_is_exact():
    e = EDMSchedule.exponential(10, 0.001, 80.0)
    xstar = _randn(1, 2, seed=3)
    x = 80.0 * _randn(4, 2, seed=4)
    got = DPMSolverPP2M().solve(lambda xx, n: xstar.expand_as(xx), e, x, list(range(10, -1, -1)))
    torch.testing.assert_close(got, xstar.expand_as(x), rtol=0, atol=1e-12)


# ---- Euler / Heun on linear ODEs -------------------------------------------------------------
def _edm_with(d_fn):
    """A denoiser making dx/dsigma = d_fn(x, sigma) on an EDM schedule."""

    def make(schedule):
        def denoise(x, n):
            sigma = schedule.sigma(n, x)
            return x - sigma * d_fn(x, sigma)  # D = x - sigma * dx/dsigma

        return denoise

    return make


def test_euler_and_heun_exact_for_constant_slope():
    s = EDMSchedule([0.3, 1.0, 2.5])
    x = _randn(3, 2)
    make = _edm_with(lambda x, sigma: torch.full_like(x, 0.7))
    for solver in (EulerSolver(), HeunSolver()):
        got = solver.step(make(s), s, x, 3, 1)
        torch.testing.assert_close(got, x + 0.7 * (0.3 - 2.5), rtol=0, atol=1e-14)


def test_heun_exact_for_slope_linear_in_sigma_euler_is_not():
    # dx/dsigma = a + b sigma  =>  x(s1) = x(s0) + a h + b (s1^2 - s0^2) / 2 (trapezoid-exact)
    a, b, s0, s1 = 0.4, -1.5, 2.0, 0.5
    s = EDMSchedule([s1, s0])
    x = _randn(2, 3)
    make = _edm_with(lambda x, sigma: a + b * sigma * torch.ones_like(x))
    exact = x + a * (s1 - s0) + b * (s1**2 - s0**2) / 2
    torch.testing.assert_close(HeunSolver().step(make(s), s, x, 2, 1), exact, rtol=0, atol=1e-14)
    euler = EulerSolver().step(make(s), s, x, 2, 1)
    # Euler misses by exactly b h^2 / 2
    torch.testing.assert_close(
        euler - exact, torch.full_like(x, -b * (s1 - s0) ** 2 / 2), rtol=0, atol=1e-14
    )


@pytest.mark.parametrize("solver,order", [(EulerSolver(), 1), (HeunSolver(), 2)])
def test_convergence_order_on_exponential_ode(solver, order):
    # dx/dsigma = lam x from sigma 2 to 1: x(1) = x(2) exp(-lam)
    lam = 0.8
    x = torch.tensor([1.0], dtype=F64)
    errors = []
    for steps in (8, 16, 32):
        s = EDMSchedule(torch.linspace(1.0, 2.0, steps + 1, dtype=F64))
        den = _edm_with(lambda xx, sigma: lam * xx)(s)
        y = x
        for n in range(steps + 1, 1, -1):
            y = solver.step(den, s, y, n, n - 1)
        errors.append(abs(y.item() - math.exp(-lam)))
    ratios = [errors[i] / errors[i + 1] for i in range(2)]
    for r in ratios:
        assert r == pytest.approx(2**order, rel=0.1), ratios


def test_heun_into_sigma_zero_is_euler_per_sample():
    s = EDMSchedule([0.5, 1.0])
    x = _randn(3, 2)
    make = _edm_with(lambda x, sigma: x * sigma)(s)
    n_from, n_to = torch.tensor([2, 1, 2]), torch.tensor([1, 0, 0])
    got = HeunSolver().step(make, s, x, n_from, n_to)
    for i in range(3):
        want_solver = EulerSolver() if n_to[i] == 0 else HeunSolver()
        want = want_solver.step(make, s, x[i : i + 1], int(n_from[i]), int(n_to[i]))
        torch.testing.assert_close(got[i : i + 1], want, rtol=0, atol=1e-14)
    # into sigma 0 with the exact denoiser of a point mass: lands on it
    xstar = _randn(1, 2, seed=9)
    y = HeunSolver().step(lambda xx, n: xstar.expand_as(xx), s, x, 1, 0)
    torch.testing.assert_close(y, xstar.expand_as(x), rtol=0, atol=1e-14)


# ---- selection, guidance ---------------------------------------------------------------------
def test_get_solver_defaults_and_errors():
    d, e = DiscreteSchedule.make(100), EDMSchedule.exponential(10)
    assert get_solver(None, d).name == "ddim" and default_solver(d) == "ddim"
    assert get_solver(None, e).name == "heun" and get_solver("euler", e).name == "euler"
    assert default_skip(d) == 10 and default_skip(e) == 1
    assert default_skip(DiscreteSchedule.make(16)) == 1
    for name in ("ddpm", "euler_ancestral"):
        with pytest.raises(
            ValueError,
            match=rf"solver='{name}': a stochastic sampler, not an "
            r"ODE solver.*Expected one of \['ddim', 'dpmpp_2m'\]",
        ):
            get_solver(name, d)
    with pytest.raises(
        ValueError,
        match=r"solver: expected one of \['dpmpp_2m', 'euler', 'heun'\] for a "
        r"sigma schedule, got 'rk4'",
    ):
        get_solver("rk4", e)
    # a known solver that cannot step this kind of schedule: a TypeError naming both
    with pytest.raises(
        TypeError,
        match=r"schedule: solver 'ddim' steps a discrete schedule, expected a "
        r"DiscreteSchedule, got EDMSchedule \(kind 'sigma'\)",
    ):
        get_solver("ddim", e)
    with pytest.raises(TypeError, match="solver 'heun' steps a sigma schedule"):
        get_solver("heun", d)
    with pytest.raises(ValueError, match="clipped_eps: expected False for solver 'heun'"):
        get_solver("heun", e, clipped_eps=True)
    assert get_solver("ddim", d, clipped_eps=True).clipped_eps
    with pytest.raises(TypeError, match="expected a EDMSchedule"):
        HeunSolver().step(lambda x, n: x, d, torch.zeros(1), 2, 1)


def test_guided_combination():
    def cond(x, n):
        return x + 2.0

    def uncond(x, n):
        return x - 1.0

    x = torch.zeros(2)
    assert guided(cond, uncond, 1.0)(x, 1).tolist() == [2.0, 2.0]
    assert guided(cond, uncond, 0.0)(x, 1).tolist() == [-1.0, -1.0]
    assert guided(cond, uncond, 3.0)(x, 1).tolist() == [8.0, 8.0]  # -1 + 3 * 3
