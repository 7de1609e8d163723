"""Schedules against closed forms (float64), the common interface, and bad inputs."""

from __future__ import annotations

import math
from types import SimpleNamespace as NS

import pytest
import torch

from policyprune.sampling.schedules import (
    DiscreteSchedule,
    EDMSchedule,
    lcm_boundary_scalings,
    linear_betas,
    make_betas,
    scaled_linear_betas,
    squaredcos_cap_v2_betas,
)

F64 = torch.float64


def _abar_cos(t: float) -> float:
    return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2


# ---- betas ------------------------------------------------------------------------------------
def test_linear_betas_closed_form():
    t, lo, hi = 100, 1e-4, 0.02
    want = torch.tensor([lo + i * (hi - lo) / (t - 1) for i in range(t)], dtype=F64)
    torch.testing.assert_close(linear_betas(t, lo, hi), want, rtol=0, atol=1e-15)


def test_scaled_linear_betas_closed_form():
    t, lo, hi = 50, 0.00085, 0.012
    want = [(lo**0.5 + i * (hi**0.5 - lo**0.5) / (t - 1)) ** 2 for i in range(t)]
    torch.testing.assert_close(
        scaled_linear_betas(t, lo, hi), torch.tensor(want, dtype=F64), rtol=0, atol=1e-15
    )


def test_squaredcos_cap_v2_closed_form_and_cap():
    t = 100
    betas = squaredcos_cap_v2_betas(t)
    want = [min(1 - _abar_cos((i + 1) / t) / _abar_cos(i / t), 0.999) for i in range(t)]
    torch.testing.assert_close(betas, torch.tensor(want, dtype=F64), rtol=0, atol=1e-15)
    assert betas[-1].item() == 0.999  # the last step hits the cap
    # Uncapped steps telescope: alphas_cumprod[i] = abar((i+1)/T) / abar(0).
    ac = DiscreteSchedule.from_betas(betas).alphas_cumprod
    for i in (0, 10, 50, 98):
        assert ac[i].item() == pytest.approx(_abar_cos((i + 1) / t) / _abar_cos(0), rel=1e-12)


def test_alphas_cumprod_is_cumulative_product():
    betas = make_betas("linear", 20, 0.01, 0.2)
    ac = DiscreteSchedule.from_betas(betas).alphas_cumprod
    prod = 1.0
    for i, b in enumerate(betas.tolist()):
        prod *= 1 - b
        assert ac[i].item() == pytest.approx(prod, rel=1e-14)


def test_make_betas_rejects_unknown_name():
    with pytest.raises(ValueError, match=r"beta_schedule: expected one of .*'cosine'"):
        make_betas("cosine", 10)


# ---- discrete schedule -------------------------------------------------------------------
def _scheduler(prediction_type="epsilon", t=100, **extra):
    ac = DiscreteSchedule.make(t).alphas_cumprod.float()  # diffusers keeps float32
    return NS(
        alphas_cumprod=ac,
        config=NS(prediction_type=prediction_type, num_train_timesteps=t, **extra),
    )


def test_from_scheduler_duck_typing():
    s = DiscreteSchedule.from_scheduler(
        _scheduler("v_prediction", clip_sample=True, clip_sample_range=2.0)
    )
    assert (s.num_train_timesteps, s.prediction_type, s.clip_sample) == (100, "v_prediction", 2.0)
    torch.testing.assert_close(
        s.alphas_cumprod, DiscreteSchedule.make(100).alphas_cumprod, rtol=1e-6, atol=0
    )
    # a mapping config (diffusers' FrozenDict is one) works as well
    sch = _scheduler()
    sch.config = {"prediction_type": "sample", "num_train_timesteps": 100}
    assert DiscreteSchedule.from_scheduler(sch).clip_sample is None


def test_from_scheduler_errors():
    with pytest.raises(TypeError, match="alphas_cumprod"):
        DiscreteSchedule.from_scheduler(object())
    bad = _scheduler()
    bad.config.num_train_timesteps = 50
    with pytest.raises(ValueError, match=r"expected shape \(50,\).*got \(100,\)"):
        DiscreteSchedule.from_scheduler(bad)
    with pytest.raises(ValueError, match="prediction_type: expected one of .*got 'x0'"):
        DiscreteSchedule.from_scheduler(_scheduler("x0"))


def test_unknown_prediction_type_and_bad_alphas():
    with pytest.raises(
        ValueError,
        match=r"prediction_type: expected one of \['epsilon', "
        r"'sample', 'v_prediction'\], got 'eps'",
    ):
        DiscreteSchedule.make(10, prediction_type="eps")
    with pytest.raises(ValueError, match="non-increasing"):
        DiscreteSchedule([0.5, 0.9])
    with pytest.raises(ValueError, match="1-D"):
        DiscreteSchedule(torch.ones(2, 2))


@pytest.mark.parametrize("ptype", ["epsilon", "sample", "v_prediction"])
def test_prediction_conversions(ptype):
    s = DiscreteSchedule.make(100, prediction_type=ptype)
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(5, 3, generator=g, dtype=F64), torch.randn(5, 3, generator=g, dtype=F64)
    n = torch.tensor([1, 10, 50, 99, 100])
    ab = s._abar[n][:, None]
    xt = s.add_noise(x0, eps, n)
    torch.testing.assert_close(xt, ab.sqrt() * x0 + (1 - ab).sqrt() * eps, rtol=0, atol=1e-15)
    out = {"epsilon": eps, "sample": x0, "v_prediction": ab.sqrt() * eps - (1 - ab).sqrt() * x0}
    x0_hat, eps_hat = s.predict(out[ptype], xt, n)
    # tolerance: epsilon -> x0 divides by sqrt(abar_99) ~ 0.07 of this schedule
    torch.testing.assert_close(x0_hat, x0, rtol=0, atol=1e-9)
    torch.testing.assert_close(eps_hat, eps, rtol=0, atol=1e-9)
    # the python-float coefficients used by samplers agree with the tensor path
    for i, pos in enumerate(n.tolist()):
        a, b = s.x0_coeffs(pos)
        torch.testing.assert_close(a * xt[i] + b * out[ptype][i], x0_hat[i], rtol=0, atol=1e-9)
        a, b = s.eps_coeffs(pos)
        torch.testing.assert_close(a * xt[i] + b * out[ptype][i], eps_hat[i], rtol=0, atol=1e-9)


def test_clip_sample():
    s = DiscreteSchedule.make(100, prediction_type="sample", clip_sample=1.0)
    x0 = torch.tensor([[3.0, -0.5]])
    assert s.to_x0(x0, torch.zeros(1, 2), 50).tolist() == [[1.0, -0.5]]


def test_grid_positions_and_times():
    s = DiscreteSchedule.make(100)
    assert s.grid(10) == list(range(0, 101, 10))
    assert [s.t_value(n) for n in (0, 1, 10, 100)] == [0, 0, 9, 99]  # position n = timestep n-1
    assert s.t_model(torch.tensor([0, 1, 100])).tolist() == [0, 0, 99]
    assert s.t_model(torch.tensor([5])).dtype == torch.int64
    assert s.alpha_bar(0) == 1.0
    assert s.sampling_positions(1, 10) == [100]
    assert s.sampling_positions(2, 10) == [100, 50]
    assert s.sampling_positions(10, 10) == list(range(100, 0, -10))
    assert s.sampling_positions(100) == list(range(100, 0, -1))


def test_skip_and_nfe_errors():
    s = DiscreteSchedule.make(100)
    with pytest.raises(ValueError, match=r"^`skip=7`: must divide num_train_timesteps=100, got 7$"):
        s.grid(7)
    with pytest.raises(ValueError, match=r"nfe: expected an int in \[1, 10\].*got 11"):
        s.sampling_positions(11, 10)
    with pytest.raises(ValueError, match=r"nfe: expected an int in \[1, 10\].*got 0"):
        s.sampling_positions(0, 10)
    e = EDMSchedule.exponential(10)
    with pytest.raises(ValueError, match=r"`skip=3`: must divide num_steps=10, got 3"):
        e.grid(3)


# ---- boundary scalings -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "schedule", [DiscreteSchedule.make(100), EDMSchedule.exponential(10)], ids=["ddpm", "edm"]
)
@pytest.mark.parametrize("sigma_data", [0.5, 1.3])
def test_boundary_exact_at_zero(schedule, sigma_data):
    n = torch.tensor([0, 0, 1, schedule.num_steps])
    c_skip, c_out = schedule.boundary_scalings(n, sigma_data, time_scale=7.0)
    assert c_skip[:2].tolist() == [1.0, 1.0] and c_out[:2].tolist() == [0.0, 0.0]
    assert schedule.boundary_values(0, sigma_data) == (1.0, 0.0)
    tau = 7.0 * schedule.boundary_time(n[2:])
    torch.testing.assert_close(c_skip[2:], sigma_data**2 / (tau**2 + sigma_data**2))
    torch.testing.assert_close(c_out[2:], tau / (tau**2 + sigma_data**2).sqrt())


def test_lcm_scalings_values():
    c_skip, c_out = lcm_boundary_scalings(torch.tensor([0.0, 0.5, 1e4], dtype=F64), 0.5)
    torch.testing.assert_close(c_skip, torch.tensor([1.0, 0.5, 0.25 / (1e8 + 0.25)], dtype=F64))
    torch.testing.assert_close(
        c_out, torch.tensor([0.0, 0.5**0.5, 1e4 / (1e8 + 0.25) ** 0.5], dtype=F64)
    )
    # discrete boundary time is the number of DDPM steps from clean data
    assert DiscreteSchedule.make(100).boundary_time(torch.tensor([0, 7])).tolist() == [0.0, 7.0]


# ---- EDM -------------------------------------------------------------------------------------------
def test_karras_closed_form():
    n, lo, hi, rho = 10, 0.002, 80.0, 7.0
    s = EDMSchedule.karras(n, lo, hi, rho)
    desc = [
        (hi ** (1 / rho) + i / (n - 1) * (lo ** (1 / rho) - hi ** (1 / rho))) ** rho
        for i in range(n)
    ]
    torch.testing.assert_close(
        s.sigmas, torch.tensor([0.0, *desc[::-1]], dtype=F64), rtol=1e-14, atol=0
    )


def test_exponential_closed_form_mdtv_defaults():
    s = EDMSchedule.exponential(10, 0.001, 80.0, sigma_data=0.5)
    want = [
        math.exp(math.log(80.0) + i / 9 * (math.log(0.001) - math.log(80.0))) for i in range(10)
    ]
    torch.testing.assert_close(
        s.sigmas[1:], torch.tensor(want[::-1], dtype=F64), rtol=1e-13, atol=0
    )
    assert s.sigma_value(0) == 0.0 and s.sigma_min == pytest.approx(0.001)
    assert s.sigma_max == pytest.approx(80.0) and s.default_sigma_data == 0.5


def test_edm_interface():
    s = EDMSchedule([0.5, 1.0, 2.0])
    x0, noise = torch.ones(3, 2, dtype=F64), torch.full((3, 2), 2.0, dtype=F64)
    n = torch.tensor([0, 1, 3])
    assert s.add_noise(x0, noise, n)[:, 0].tolist() == [1.0, 2.0, 5.0]
    assert s.to_x0(noise, x0, n) is noise  # the EDM wrapper outputs x0
    assert s.t_model(n).tolist() == [0.5, 0.5, 2.0]  # position 0 maps to a safe sigma
    assert s.init_noise_scale(3) == 2.0 and s.noise_values(2) == (1.0, 1.0)


def test_edm_bad_inputs():
    with pytest.raises(ValueError, match="increasing values > 0"):
        EDMSchedule([1.0, 0.5])
    with pytest.raises(ValueError, match="increasing values > 0"):
        EDMSchedule([0.0, 0.5])
    with pytest.raises(ValueError, match="0 < sigma_min < sigma_max"):
        EDMSchedule.karras(10, 80.0, 0.002)
    with pytest.raises(ValueError, match="num_steps: expected an int >= 1"):
        EDMSchedule.exponential(0)


# ---- clipped epsilon (diffusers' use_clipped_model_output) -----------------------------------
@pytest.mark.parametrize("ptype", ["epsilon", "sample", "v_prediction"])
def test_clipped_eps_rederives_eps_and_matches_the_old_path_without_clipping(ptype):
    s = DiscreteSchedule.make(100, prediction_type=ptype, clip_sample=1.0)
    g = torch.Generator().manual_seed(0)
    x, out = torch.randn(64, 3, generator=g, dtype=F64), torch.randn(64, 3, generator=g, dtype=F64)
    n = torch.randint(1, 101, (64,), generator=g)
    x0_old, eps_old = s.predict(out, x, n)
    x0_new, eps_new = s.predict(out, x, n, clipped_eps=True)
    assert torch.equal(x0_old, x0_new)  # x0 is clipped either way
    a, b = s._noise_coeffs(n, x)
    # the re-derived pair is consistent with x_t again
    torch.testing.assert_close(a * x0_new + b * eps_new, x, rtol=0, atol=1e-9)
    raw_x0 = {"epsilon": (x - b * out) / a, "sample": out, "v_prediction": a * x - b * out}[ptype]
    bound = (raw_x0.abs() > 1).any(dim=1)  # rows where clipping changed x0
    assert bound.any() and (~bound).any()
    torch.testing.assert_close(eps_new[~bound], eps_old[~bound], rtol=0, atol=1e-9)
    assert not torch.allclose(eps_new[bound], eps_old[bound])
    # no clipping configured: the option changes nothing at all
    plain = DiscreteSchedule.make(100, prediction_type=ptype)
    for got, want in zip(plain.predict(out, x, n, clipped_eps=True), plain.predict(out, x, n)):
        assert torch.equal(got, want)
