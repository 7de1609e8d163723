"""Samplers: oracle exactness, step-noise handling, bad inputs, export."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from policyprune.adapter import Adapter, DenoiserInputs
from policyprune.sampling import ConsistencySampler, DDIMSampler, DDPMSampler, EDMSampler
from policyprune.sampling.schedules import DiscreteSchedule, EDMSchedule

F64 = torch.float64
ACTION = (3, 2)


class TestAdapter(Adapter):
    """Calls ``policy(sample, t, cond)``; counts prepare / denoise calls."""

    __test__ = False
    name = "test-sampling"
    time_kind = "discrete"

    def __init__(self):
        self.prepared = 0
        self.calls = 0

    def match(self, policy):
        return None

    def prepare_condition(self, policy, cond):
        self.prepared += 1
        return cond

    def denoise(self, policy, sample, t, cond):
        self.calls += 1
        return policy(sample, t, cond)

    def example_inputs(self, policy, batch=1, generator=None):
        return DenoiserInputs(
            torch.randn(batch, *ACTION, generator=generator), torch.zeros(batch), {}
        )


class SigmaAdapter(TestAdapter):
    __test__ = False
    time_kind = "sigma"


def _position(schedule, t):
    """Grid position of a network time value (DDPM timestep / EDM sigma)."""
    if isinstance(schedule, DiscreteSchedule):
        return t.long() + 1
    return (schedule.sigmas[None, :] - t.double()[:, None]).abs().argmin(dim=1)


class ConsistencyOracle(nn.Module):
    """Raw output F with c_skip x + c_out F = cond["x0"]: a perfect consistency function."""

    def __init__(self, schedule, sigma_data=0.5, time_scale=None):
        super().__init__()
        self.schedule, self.sd, self.ts = schedule, sigma_data, time_scale

    def forward(self, x, t, cond):
        c_skip, c_out = self.schedule.boundary_scalings(
            _position(self.schedule, t), self.sd, self.ts
        )
        shape = (-1,) + (1,) * (x.ndim - 1)
        return (cond["x0"] - c_skip.reshape(shape) * x) / c_out.reshape(shape)


class PointMassTeacher(nn.Module):
    """The exact teacher of a point-mass data distribution at cond["x0"]."""

    def __init__(self, schedule):
        super().__init__()
        self.schedule = schedule

    def forward(self, x, t, cond):
        n = _position(self.schedule, t)
        if isinstance(self.schedule, EDMSchedule):
            return cond["x0"].expand_as(x)  # denoised output
        a, b = self.schedule._noise_coeffs(n, x)
        return (x - a * cond["x0"]) / b  # epsilon


class Affine(nn.Module):
    """A fixed random affine map of (x, t): a non-trivial deterministic policy."""

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(ACTION[1] + 1, ACTION[1]).double()

    def forward(self, x, t, cond):
        tt = t.to(x.dtype)[:, None, None].expand(*x.shape[:2], 1) / 100.0
        return self.lin(torch.cat([x, tt], dim=-1))  # (B, 3, 2)


SCHEDULES = {
    "ddpm": (DiscreteSchedule.make(100), TestAdapter),
    "edm": (EDMSchedule.exponential(10, 0.001, 80.0), SigmaAdapter),
}


def _x0(batch=4, seed=0):
    return torch.randn(batch, *ACTION, generator=torch.Generator().manual_seed(seed), dtype=F64)


@pytest.mark.parametrize("kind", ["ddpm", "edm"])
@pytest.mark.parametrize("nfe", [1, 2, 4])
def test_consistency_oracle_returns_its_x0_exactly(kind, nfe):
    schedule, adapter_cls = SCHEDULES[kind]
    skip = 10 if kind == "ddpm" else 1
    sampler = ConsistencySampler(
        ConsistencyOracle(schedule), adapter_cls(), schedule, nfe, skip=skip
    )
    assert sampler.positions[0] == schedule.num_steps and len(sampler.positions) == nfe
    x0 = _x0()
    noise, step_noise = _x0(seed=1), torch.randn(sampler.step_noise_shape(4), dtype=F64)
    out = sampler(noise, {"x0": x0}, step_noise)
    # the last step returns x0 itself, not a sample re-noised to the next time
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-12)


def test_consistency_sampler_calls_prepare_once_and_uses_the_grid():
    schedule = DiscreteSchedule.make(100)
    adapter = TestAdapter()
    sampler = ConsistencySampler(ConsistencyOracle(schedule), adapter, schedule, 4)
    assert sampler.positions == [100, 80, 50, 30] and sampler.skip == 10
    sampler(_x0(2), {"x0": _x0(2)}, torch.zeros(sampler.step_noise_shape(2), dtype=F64))
    assert (adapter.prepared, adapter.calls) == (1, 4)


def test_step_noise_is_used_and_deterministic():
    schedule = DiscreteSchedule.make(100)
    sampler = ConsistencySampler(Affine(), TestAdapter(), schedule, 3)
    noise = _x0(2)
    z1, z2 = torch.randn(2, 2, *ACTION, dtype=F64), torch.randn(2, 2, *ACTION, dtype=F64)
    a, b = sampler(noise, {}, z1), sampler(noise, {}, z1.clone())
    assert torch.equal(a, b)
    assert not torch.allclose(a, sampler(noise, {}, z2))
    torch.manual_seed(5)
    c = sampler(noise, {})
    torch.manual_seed(5)
    assert torch.equal(c, sampler(noise, {}))  # None: drawn with torch.randn


def test_step_noise_shapes_and_flags():
    d, e = DiscreteSchedule.make(100), EDMSchedule.exponential(10)
    cs = ConsistencySampler(Affine(), TestAdapter(), d, 4)
    assert cs.needs_step_noise and cs.step_noise_shape(5) == (3, 5, *ACTION) and cs.nfe == 4
    ddpm = DDPMSampler(Affine(), TestAdapter(), d, 10)
    assert ddpm.needs_step_noise and ddpm.step_noise_shape(2) == (9, 2, *ACTION)
    ddim = DDIMSampler(Affine(), TestAdapter(), d, 4)
    assert not ddim.needs_step_noise and ddim.step_noise_shape(2) == (0, 2, *ACTION)
    assert ddim.positions == [100, 75, 50, 25]
    heun = EDMSampler(Affine(), SigmaAdapter(), e, 3, solver="heun")
    assert not heun.needs_step_noise and heun.network_calls == 5
    with pytest.raises(ValueError, match=r"step_noise: expected shape \(3, B, 3, 2\), got"):
        cs(_x0(2).float(), {}, torch.zeros(2, 2, *ACTION))
    with pytest.raises(ValueError, match=r"noise: expected shape \(B, 3, 2\), got \(2, 4\)"):
        cs(torch.zeros(2, 4), {})


@pytest.mark.parametrize(
    "make,limit",
    [
        (lambda p, nfe: ConsistencySampler(p, TestAdapter(), DiscreteSchedule.make(100), nfe), 10),
        (lambda p, nfe: DDIMSampler(p, TestAdapter(), DiscreteSchedule.make(100), nfe), 100),
        (lambda p, nfe: DDPMSampler(p, TestAdapter(), DiscreteSchedule.make(100), nfe), 100),
        (lambda p, nfe: EDMSampler(p, SigmaAdapter(), EDMSchedule.exponential(10), nfe), 10),
    ],
    ids=["consistency", "ddim", "ddpm", "edm"],
)
def test_nfe_out_of_range(make, limit):
    make(Affine(), limit)
    for bad in (0, limit + 1):
        with pytest.raises(ValueError, match=rf"nfe: expected an int in \[1, {limit}\].*got {bad}"):
            make(Affine(), bad)


def test_kind_mismatch_and_bad_solver():
    with pytest.raises(ValueError, match="adapter 'test-sampling' takes time_kind='discrete'"):
        EDMSampler(Affine(), TestAdapter(), EDMSchedule.exponential(10), 4)
    with pytest.raises(ValueError, match=r"solver: expected one of \['euler', 'heun'\]"):
        EDMSampler(Affine(), SigmaAdapter(), EDMSchedule.exponential(10), 4, solver="ddpm")
    with pytest.raises(TypeError, match="expected a DiscreteSchedule"):
        DDIMSampler(Affine(), SigmaAdapter(), EDMSchedule.exponential(10), 4)


@pytest.mark.parametrize("nfe", [1, 3, 100])
def test_teacher_samplers_exact_on_a_point_mass(nfe):
    d = DiscreteSchedule.make(100)
    x0 = _x0()
    for cls in (DDIMSampler, DDPMSampler):
        s = cls(PointMassTeacher(d), TestAdapter(), d, nfe)
        out = s(_x0(seed=2), {"x0": x0}, torch.randn(s.step_noise_shape(4), dtype=F64))
        torch.testing.assert_close(out, x0, rtol=0, atol=1e-9)
    e = EDMSchedule.exponential(10)
    for solver in ("euler", "heun"):
        s = EDMSampler(PointMassTeacher(e), SigmaAdapter(), e, min(nfe, 10), solver=solver)
        torch.testing.assert_close(s(_x0(seed=2), {"x0": x0}), x0, rtol=0, atol=1e-12)


def test_ddpm_matches_reference_formulas():
    d = DiscreteSchedule.make(100, clip_sample=1.0)
    policy = Affine()
    s = DDPMSampler(policy, TestAdapter(), d, 5)
    noise, z = _x0(2, seed=3), torch.randn(4, 2, *ACTION, dtype=F64)
    got = s(noise, {}, z)
    # diffusers' DDPMScheduler.step with custom (evenly spread) timesteps, fixed_small variance
    ac = d.alphas_cumprod
    ts = [99, 79, 59, 39, 19]
    x = noise
    for i, t in enumerate(ts):
        prev = ts[i + 1] if i + 1 < len(ts) else -1
        ab_t, ab_prev = ac[t].item(), ac[prev].item() if prev >= 0 else 1.0
        beta_t = 1 - ab_t / ab_prev
        eps = policy(x, torch.full((2,), t), {})
        x0 = ((x - (1 - ab_t) ** 0.5 * eps) / ab_t**0.5).clamp(-1, 1)
        mean = (ab_prev**0.5 * beta_t / (1 - ab_t)) * x0 + (
            (1 - beta_t) ** 0.5 * (1 - ab_prev) / (1 - ab_t)
        ) * x
        var = max((1 - ab_prev) / (1 - ab_t) * beta_t, 1e-20)
        x = mean + (var**0.5 * z[i] if prev >= 0 else 0)
    torch.testing.assert_close(got, x, rtol=1e-12, atol=1e-12)


def test_sample_convenience():
    d = DiscreteSchedule.make(100)
    s = ConsistencySampler(Affine(), TestAdapter(), d, 2)
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    a, b = s.sample({}, generator=g1, batch=3), s.sample({}, generator=g2, batch=3)
    assert a.shape == (3, *ACTION) and a.dtype == F64 and torch.equal(a, b)
    with pytest.raises(ValueError, match="pass batch="):
        s.sample({})


@pytest.mark.slow
def test_consistency_sampler_torch_export_dpt(dpt4):
    from policyprune import get_adapter

    schedule = DiscreteSchedule.make(100)
    sampler = ConsistencySampler(dpt4, get_adapter(dpt4), schedule, 2).eval()
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(2, 8, 2, generator=g)
    cond = {"cond": torch.randn(2, 2, 10, generator=g)}
    step_noise = torch.randn(sampler.step_noise_shape(2), generator=g)
    with torch.no_grad():
        eager = sampler(noise, cond, step_noise)
        prog = torch.export.export(sampler, (noise, cond, step_noise))
        out = prog.module()(noise, cond, step_noise)
    torch.testing.assert_close(out, eager, rtol=1e-5, atol=1e-5)
