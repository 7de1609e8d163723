"""ODE steps against their formulas and exact solutions."""

from __future__ import annotations

import math

import pytest
import torch

from policyprune.sampling.schedules import DiscreteSchedule, EDMSchedule
from policyprune.sampling.solvers import (
    DDIMSolver,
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
            r"ODE solver.*Expected one of \['ddim'\]",
        ):
            get_solver(name, d)
    with pytest.raises(
        ValueError,
        match=r"solver: expected one of \['euler', 'heun'\] for a "
        r"sigma schedule, got 'ddim'",
    ):
        get_solver("ddim", e)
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
