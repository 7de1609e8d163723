"""Samplers: oracle exactness, step-noise handling, bad inputs, export."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from policyprune.adapter import Adapter, DenoiserInputs
from policyprune.sampling import (
    ConsistencySampler,
    DDIMSampler,
    DDPMSampler,
    DPMSolverSampler,
    EDMSampler,
)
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


# ---- teacher sampler options: DDIM eta / clipped eps, DPM-Solver++(2M) ----------------------------
class BigAffine(Affine):
    """Affine with outputs large enough that x0 clipping binds at most steps."""

    def forward(self, x, t, cond):
        return 3.0 * super().forward(x, t, cond)


@pytest.mark.parametrize("nfe", [5, 100])
def test_ddim_eta1_with_clipped_eps_is_ddpm(nfe):
    # DDIM's eta = 1 has DDPM's posterior variance, and with epsilon re-derived from the clipped
    # x0 its mean is DDPM's posterior mean: the same sampler, step for step.
    d = DiscreteSchedule.make(100, clip_sample=1.0)
    policy = BigAffine()
    ddim = DDIMSampler(policy, TestAdapter(), d, nfe, eta=1.0, clipped_eps=True)
    ddpm = DDPMSampler(policy, TestAdapter(), d, nfe)
    assert ddim.needs_step_noise and ddim.step_noise_shape(2) == ddpm.step_noise_shape(2)
    stds = [s[3] for s in ddim._steps]
    torch.testing.assert_close(
        torch.tensor(stds[:-1]), torch.tensor([s[4] for s in ddpm._steps][:-1])
    )
    assert stds[-1] == 0.0
    noise, z = _x0(2, seed=3), torch.randn(ddpm.step_noise_shape(2), dtype=F64)
    torch.testing.assert_close(ddim(noise, {}, z), ddpm(noise, {}, z), rtol=0, atol=1e-9)
    # with the network's own epsilon (the default) and binding clipping they differ
    plain = DDIMSampler(policy, TestAdapter(), d, nfe, eta=1.0)
    assert (plain(noise, {}, z) - ddpm(noise, {}, z)).abs().max() > 1e-3


def test_ddim_eta_half_noise_scale_and_determinism():
    d = DiscreteSchedule.make(100, clip_sample=1.0)
    half = DDIMSampler(Affine(), TestAdapter(), d, 10, eta=0.5)
    ddpm = DDPMSampler(half.policy, TestAdapter(), d, 10)
    for h, p in zip(half._steps[:-1], ddpm._steps[:-1]):
        assert h[3] == pytest.approx(0.5 * p[4], rel=1e-12)
    noise = _x0(2, seed=1)
    z1, z2 = (torch.randn(half.step_noise_shape(2), dtype=F64) for _ in range(2))
    assert torch.equal(half(noise, {}, z1), half(noise, {}, z1.clone()))
    assert not torch.allclose(half(noise, {}, z1), half(noise, {}, z2))
    # eta = 0 keeps the deterministic ODE path and its numbers
    policy = Affine()
    zero = DDIMSampler(policy, TestAdapter(), d, 10, eta=0.0)
    assert not zero.needs_step_noise
    ref = DDIMSampler(policy, TestAdapter(), d, 10)
    assert torch.equal(zero(noise, {}), ref(noise, {}))
    with pytest.raises(ValueError, match="eta: expected a finite float >= 0, got -0.5"):
        DDIMSampler(Affine(), TestAdapter(), d, 10, eta=-0.5)


@pytest.mark.parametrize("clipped_eps", [False, True])
def test_dpmpp_sampler_one_step_is_ddim_and_point_mass_exact(clipped_eps):
    d = DiscreteSchedule.make(100, clip_sample=1.0)
    noise = _x0(3, seed=4)
    policy = BigAffine()
    one = DPMSolverSampler(policy, TestAdapter(), d, 1, clipped_eps=clipped_eps)
    ddim = DDIMSampler(policy, TestAdapter(), d, 1, clipped_eps=clipped_eps)
    torch.testing.assert_close(one(noise, {}), ddim(noise, {}), rtol=0, atol=1e-10)
    x0 = _x0()
    for nfe in (2, 10, 100):
        s = DPMSolverSampler(PointMassTeacher(d), TestAdapter(), d, nfe, clipped_eps=clipped_eps)
        assert s.network_calls == nfe and not s.needs_step_noise
        torch.testing.assert_close(s(_x0(seed=2), {"x0": x0}), x0.clamp(-1, 1), rtol=0, atol=1e-8)
    e = EDMSchedule.exponential(10)
    s = DPMSolverSampler(PointMassTeacher(e), SigmaAdapter(), e, 10)
    torch.testing.assert_close(s(_x0(seed=2), {"x0": x0}), x0, rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="clipped_eps: expected False"):
        EDMSampler(Affine(), SigmaAdapter(), e, 4, solver="heun").solver.__class__(clipped_eps=True)


def test_dpmpp_sampler_beats_ddim_at_equal_nfe_on_a_gaussian():
    # exact teacher of 1-D Gaussian data: the ODE's endpoint is known in closed form
    mu, sd = 0.2, 0.4
    d = DiscreteSchedule.make(100, "linear")

    class Gauss(nn.Module):
        def forward(self, x, t, cond):
            a, b = d._noise_coeffs(t.long() + 1, x)
            x0 = mu + a * sd**2 / (a * a * sd**2 + b * b) * (x - a * mu)
            return (x - a * x0) / b

    noise = torch.linspace(-2, 2, 5, dtype=F64)[:, None, None].expand(5, *ACTION).contiguous()
    a_t, b_t = d.noise_values(100)
    exact = mu + sd * (noise - a_t * mu) / (a_t**2 * sd**2 + b_t**2) ** 0.5
    for nfe in (10, 20):
        e_ddim = (DDIMSampler(Gauss(), TestAdapter(), d, nfe)(noise, {}) - exact).abs().max()
        e_dpm = (DPMSolverSampler(Gauss(), TestAdapter(), d, nfe)(noise, {}) - exact).abs().max()
        assert e_dpm < e_ddim / 2, (nfe, e_ddim, e_dpm)


@pytest.mark.slow
@pytest.mark.parametrize("make", ["ddim_eta", "dpmpp_2m"])
def test_new_teacher_samplers_export_to_onnx_with_parity(tmp_path, make):
    import policyprune as pp
    from conftest import tiny_dpt
    from policyprune.deploy import export

    m = tiny_dpt(2, seed=6)
    schedule = DiscreteSchedule.make(100, "squaredcos_cap_v2", clip_sample=1.0)
    if make == "ddim_eta":
        sampler = DDIMSampler(m, pp.get_adapter(m), schedule, 3, eta=0.5, clipped_eps=True)
    else:
        sampler = DPMSolverSampler(m, pp.get_adapter(m), schedule, 3, clipped_eps=True)
    result = export(sampler, tmp_path / f"{make}.onnx", parity_draws=2)
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4
    names = [t.name for t in result.spec.inputs]
    assert names == (["cond", "noise", "step_noise"] if make == "ddim_eta" else ["cond", "noise"])


# ---- consistency sampling at chosen times -----------------------------------------------------------
class Recorder(nn.Module):
    """Records the (time, input) of every call; returns zeros."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def forward(self, x, t, cond):
        self.seen.append((t.clone(), x.clone()))
        return torch.zeros_like(x)


def test_consistency_explicit_positions_and_noise_scale():
    d = DiscreteSchedule.make(100)
    rec = Recorder()
    s = ConsistencySampler(rec, TestAdapter(), d, None, positions=[97, 41, 7], noise_scale=0.5)
    assert s.nfe == 3 and s.positions == [97, 41, 7]
    noise = _x0(2, seed=1)
    s(noise, {}, torch.zeros(s.step_noise_shape(2), dtype=F64))
    assert [int(t[0]) for t, _ in rec.seen] == [96, 40, 6]  # DDPM timesteps = positions - 1
    torch.testing.assert_close(rec.seen[0][1], 0.5 * noise, rtol=0, atol=0)
    # re-noising goes to the chosen position: x = a_41 x0 + b_41 z with x0 = c_skip(97) x
    c_skip, _ = d.boundary_values(97)
    a, b = d.noise_values(41)
    z = torch.randn(2, 2, *ACTION, dtype=F64)
    rec.seen.clear()
    s(noise, {}, z)
    torch.testing.assert_close(rec.seen[1][1], a * c_skip * 0.5 * noise + b * z[0])
    assert ConsistencySampler(rec, TestAdapter(), d, 3, positions=[9, 5, 1]).nfe == 3
    for bad in ([50, 50], [10, 20], [0], [101], [], [5.0]):
        with pytest.raises(
            ValueError, match="positions: expected a non-empty, strictly decreasing"
        ):
            ConsistencySampler(rec, TestAdapter(), d, None, positions=bad)
    with pytest.raises(ValueError, match=r"nfe: expected None or len\(positions\) = 2, got 3"):
        ConsistencySampler(rec, TestAdapter(), d, 3, positions=[9, 5])
    with pytest.raises(ValueError, match="noise_scale: expected a finite float > 0, got 0"):
        ConsistencySampler(rec, TestAdapter(), d, 2, noise_scale=0)


def test_consistency_epsilon_parameterization_reads_eps():
    d = DiscreteSchedule.make(100, clip_sample=1.0)
    teacher = PointMassTeacher(d)  # its epsilon output is exact for the point mass
    s = ConsistencySampler(teacher, TestAdapter(), d, 4, parameterization="epsilon", time_scale=1e6)
    x0 = 0.5 * _x0().clamp(-1, 1)
    out = s(_x0(seed=2), {"x0": x0}, torch.randn(s.step_noise_shape(4), dtype=F64))
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-6)  # c_skip ~ 0 at time_scale 1e6
    with pytest.raises(TypeError, match="schedule: expected a DiscreteSchedule"):
        ConsistencySampler(
            Affine(), SigmaAdapter(), EDMSchedule.exponential(10), 2, parameterization="epsilon"
        )


# ---- the registry ------------------------------------------------------------------------------------
def test_registry_kinds_classes_and_reexport():
    from policyprune.adapters.dpt import DPTAdapter, TransformerForDiffusion
    from policyprune.bench import spec
    from policyprune.sampling import registry

    assert spec.build_sampler is registry.build_sampler and spec.SAMPLERS == registry.SAMPLERS
    m = TransformerForDiffusion(
        2, 2, horizon=8, n_obs_steps=2, cond_dim=4, n_layer=1, n_head=2, n_emb=16, causal_attn=True
    )
    for kind, cls in registry.SAMPLER_CLASSES.items():
        if kind in ("edm", "flow"):
            continue  # a sigma / flow kind: needs an EDM / flow adapter (tests/test_flow.py)
        s = registry.build_sampler(m, DPTAdapter(), kind, 4)
        assert type(s) is cls and registry.sampler_kind(s) == kind and s.nfe == 4
    s = registry.build_sampler(m, DPTAdapter(), "ddim", 10, eta=0.5, clipped_eps=True)
    assert s.eta == 0.5 and s.solver.clipped_eps and s.needs_step_noise
    assert registry.build_sampler(m, DPTAdapter(), "dpmpp_2m", 200).schedule.num_steps == 200
    with pytest.raises(ValueError, match=r"sampler: expected one of \['ddpm', 'ddim', 'dpmpp_2m'"):
        registry.build_sampler(m, DPTAdapter(), "unipc")
    with pytest.raises(ValueError, match="nfe: expected None or an int >= 1, got 0"):
        registry.build_sampler(m, DPTAdapter(), "ddim", 0)
