"""Flow-matching teachers: FlowSchedule, Euler / Heun on velocities, FlowSampler, consistency
distillation with the velocity boundary, ONNX export, and a toy convergence test."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch
from torch import nn

from conftest import toy_gmm
from policyprune.adapter import Adapter, DenoiserInputs
from policyprune.distill import ConsistencyDistiller, DistillConfig
from policyprune.distill.consistency import interval_distribution
from policyprune.errors import InvalidType, InvalidValue
from policyprune.sampling import (
    ConsistencySampler,
    DiscreteSchedule,
    FlowSampler,
    FlowSchedule,
    build_sampler,
    sampler_kind,
)
from policyprune.sampling.flow import shift_sigmas
from policyprune.sampling.solvers import EulerSolver, HeunSolver, default_solver, get_solver

ROOT = Path(__file__).resolve().parents[1]
F64 = torch.float64


class FlowAdapter(Adapter):
    """``policy(x (B, 2), t (B,), c (B, 1))`` with a float flow time."""

    name = "test-flow"
    time_kind = "flow"

    def match(self, policy):
        return None

    def denoise(self, policy, sample, t, cond):
        return policy(sample, t, cond["c"])

    def example_inputs(self, policy, batch=1, generator=None):
        return DenoiserInputs(
            torch.randn(batch, 2, generator=generator),
            torch.full((batch,), 0.5),
            {"c": torch.rand(batch, 1, generator=generator)},
        )


class PointMass(nn.Module):
    """The exact flow velocity of a point-mass data distribution at ``target`` (the condition
    ``c`` is ignored): every path is straight, so Euler is exact."""

    def __init__(self, schedule: FlowSchedule, target: torch.Tensor) -> None:
        super().__init__()
        self.schedule = schedule
        self.register_buffer("target", target)
        self.dummy = nn.Parameter(torch.zeros(()))  # a parameter, so samplers find a dtype

    def forward(self, x, t, c):
        tau = (t / self.schedule.time_scale)[:, None].to(x.dtype)  # (B, 1) convention time
        # (finite at the clean end, where the exact velocity is singular; never used there)
        if self.schedule.time_convention == "noise_at_1":
            return (x - self.target) / tau.clamp(min=1e-6)  # x_t = t e + (1 - t) x0: v = e - x0
        return (self.target - x) / (1 - tau).clamp(min=1e-6)  # x_t = t x0 + (1 - t) e


def _data(seed=0, batch=5, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 2, generator=g, dtype=dtype), torch.randn(
        batch, 2, generator=g, dtype=dtype
    )


# ---- the schedule -------------------------------------------------------------------------------
@pytest.mark.parametrize("convention", ["noise_at_1", "data_at_1"])
def test_interpolation_endpoints_and_midpoints(convention):
    s = FlowSchedule(10, time_convention=convention)
    x0, e = _data()
    assert torch.equal(s.add_noise(x0, e, 0), x0) and torch.equal(s.add_noise(x0, e, 10), e)
    for n in (3, 7):
        t = s.time(n)
        want = t * e + (1 - t) * x0 if convention == "noise_at_1" else t * x0 + (1 - t) * e
        torch.testing.assert_close(s.add_noise(x0, e, n), want, rtol=0, atol=1e-15)
    # per-sample positions agree with int positions
    n = torch.tensor([0, 3, 5, 9, 10])
    rows = torch.stack(
        [s.add_noise(x0[i : i + 1], e[i : i + 1], int(k))[0] for i, k in enumerate(n)]
    )
    torch.testing.assert_close(s.add_noise(x0, e, n), rows, rtol=0, atol=0)


@pytest.mark.parametrize("convention", ["noise_at_1", "data_at_1"])
@pytest.mark.parametrize("shift", [1.0, 3.0])
def test_x0_and_noise_round_trip_from_x_and_velocity(convention, shift):
    s = FlowSchedule(8, time_convention=convention, shift=shift)
    x0, e = _data(1)
    v = s.velocity(x0, e)
    assert torch.equal(v, e - x0 if convention == "noise_at_1" else x0 - e)
    for n in [1, 4, 8, torch.tensor([1, 2, 5, 7, 8])]:
        x = s.add_noise(x0, e, n)
        got_x0, got_e = s.predict(v, x, n)
        torch.testing.assert_close(got_x0, x0, rtol=0, atol=1e-14)
        torch.testing.assert_close(got_e, e, rtol=0, atol=1e-14)
        torch.testing.assert_close(s.to_x0(v, x, n), x0, rtol=0, atol=1e-14)
    for n in (2, 6):  # the python-float coefficients are the same maps
        x = s.add_noise(x0, e, n)
        (a, b), (c, d) = s.x0_coeffs(n), s.eps_coeffs(n)
        torch.testing.assert_close(a * x + b * v, x0, rtol=0, atol=1e-14)
        torch.testing.assert_close(c * x + d * v, e, rtol=0, atol=1e-14)


@pytest.mark.parametrize("shift", [1.0, 0.5, 3.0])
@pytest.mark.parametrize("num_steps", [1, 4, 10, 37])
def test_grid_is_monotone_and_hits_0_and_1(num_steps, shift):
    s = FlowSchedule(num_steps, shift=shift)
    sig = s.sigmas
    assert sig.shape == (num_steps + 1,) and sig[0].item() == 0.0 and sig[-1].item() == 1.0
    assert bool((sig[1:] > sig[:-1]).all())
    assert s.grid() == list(range(num_steps + 1))
    if num_steps > 1:
        mid = s.sigma_value(num_steps // 2) if num_steps % 2 == 0 else None
        if mid is not None:
            assert (mid > 0.5) == (shift > 1) and (mid < 0.5) == (shift < 1)
    d = FlowSchedule(num_steps, time_convention="data_at_1", shift=shift)
    times = [d.time(n) for n in range(num_steps + 1)]
    assert times[0] == 1.0 and times[-1] == 0.0 and times == sorted(times, reverse=True)


def test_shift_matches_sd3_formula_and_time_scale_feeds_the_network():
    raw = torch.linspace(0, 1, 11, dtype=F64)
    want = 3.0 * raw / (1 + 2.0 * raw)
    torch.testing.assert_close(FlowSchedule(10, shift=3.0).sigmas, want, rtol=0, atol=1e-15)
    torch.testing.assert_close(shift_sigmas(raw, 1.0), raw, rtol=0, atol=0)
    s = FlowSchedule(10, time_scale=1000.0)
    assert s.t_value(3) == pytest.approx(300.0) and s.t_value(10) == 1000.0
    got = s.t_model(torch.tensor([0, 3, 10]), dtype=torch.float32)
    assert got.dtype == torch.float32 and got.tolist() == pytest.approx([0.0, 300.0, 1000.0])
    d = FlowSchedule(10, time_convention="data_at_1", time_scale=1000.0)
    assert d.t_model(torch.tensor([0, 3, 10])).tolist() == pytest.approx([1000.0, 700.0, 0.0])
    assert [d.t_value(n) for n in (0, 3, 10)] == pytest.approx([1000.0, 700.0, 0.0])


def test_settings_round_trip_for_self_describing_saves():
    from policyprune.prune.storage import schedule_from_dict, schedule_to_dict

    s = FlowSchedule(12, "data_at_1", 1000.0, shift=2.5)
    back = schedule_from_dict(schedule_to_dict(s))
    assert type(back) is FlowSchedule and back.to_dict() == s.to_dict()
    assert torch.equal(back.sigmas, s.sigmas)
    with pytest.raises(InvalidValue, match="schedule: expected FlowSchedule settings with keys"):
        FlowSchedule.from_dict({"type": "FlowSchedule", "num_steps": 10})
    with pytest.raises(InvalidValue, match="^shift: expected"):
        FlowSchedule.from_dict({**s.to_dict(), "shift": 0.0})


def test_both_conventions_agree_after_the_variable_change():
    a, b = FlowSchedule(10), FlowSchedule(10, time_convention="data_at_1")
    x0, e = _data(2)
    for n in range(11):
        assert a.time(n) == pytest.approx(1 - b.time(n), abs=1e-15)
        assert torch.equal(a.add_noise(x0, e, n), b.add_noise(x0, e, n))  # same path
    assert torch.equal(a.velocity(x0, e), -b.velocity(x0, e))  # opposite velocity sign
    # the same network function, written in each convention, samples the same ODE
    target = torch.tensor([[0.3, -0.2]], dtype=F64)
    noise = torch.randn(4, 2, dtype=F64, generator=torch.Generator().manual_seed(3))
    outs = []
    for s in (a, b):
        teacher = PointMass(s, target).to(F64)
        outs.append(FlowSampler(teacher, FlowAdapter(), s, 4, solver="heun")(noise, {"c": None}))
    torch.testing.assert_close(outs[0], outs[1], rtol=0, atol=1e-12)


# ---- solvers and samplers ---------------------------------------------------------------------
@pytest.mark.parametrize("convention", ["noise_at_1", "data_at_1"])
@pytest.mark.parametrize("solver", ["euler", "heun"])
@pytest.mark.parametrize("nfe", [1, 3, 10])
def test_solvers_are_exact_on_straight_paths(convention, solver, nfe):
    s = FlowSchedule(10, time_convention=convention, time_scale=1000.0, shift=2.0)
    target = torch.tensor([[0.7, -1.3]])
    teacher = PointMass(s, target)
    noise = torch.randn(6, 2, generator=torch.Generator().manual_seed(nfe))
    sampler = FlowSampler(teacher, FlowAdapter(), s, nfe, solver=solver)
    assert sampler.schedule.num_steps == nfe and sampler.positions[0] == nfe
    assert sampler.network_calls == (nfe if solver == "euler" else 2 * nfe - 1)
    out = sampler(noise, {"c": None})
    torch.testing.assert_close(out, target.expand(6, 2), rtol=0, atol=1e-5)


def test_euler_with_per_sample_positions_matches_int_positions():
    s = FlowSchedule(10, shift=1.5)
    w = torch.tensor([[0.5, -2.0]], dtype=F64)

    def denoise(x, n):  # a velocity that is not straight: x-dependent and position-dependent
        sig = s.sigma(n, x) if isinstance(n, int) else s.sigma(n, x)
        return torch.tanh(x) * w + sig

    x = torch.randn(4, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    n_from, n_to = torch.tensor([10, 7, 3, 1]), torch.tensor([9, 5, 0, 0])
    for solver in (EulerSolver(), HeunSolver()):
        batched = solver.step(denoise, s, x, n_from, n_to)
        rows = torch.cat(
            [
                solver.step(denoise, s, x[i : i + 1], int(a), int(b))
                for i, (a, b) in enumerate(zip(n_from, n_to))
            ]
        )
        torch.testing.assert_close(batched, rows, rtol=0, atol=1e-14)
    # Heun into the clean point is Euler: the denoiser is never called at position 0
    seen = []
    HeunSolver().step(lambda x, n: (seen.append(n), torch.zeros_like(x))[1], s, x, 4, 0)
    assert seen == [4]


def test_solvers_that_cannot_step_a_flow_schedule_are_type_errors():
    s = FlowSchedule(10)
    assert default_solver(s) == "euler" and get_solver(None, s).name == "euler"
    assert get_solver("heun", s).name == "heun"
    for name in ("ddim", "dpmpp_2m"):
        with pytest.raises(TypeError, match=rf"solver '{name}' .*got FlowSchedule \(kind 'flow'\)"):
            get_solver(name, s)
    with pytest.raises(TypeError, match="solver 'euler'.*expected a EDMSchedule or FlowSchedule"):
        get_solver("euler", DiscreteSchedule.make(100))
    teacher = PointMass(s, torch.zeros(1, 2))
    with pytest.raises(TypeError, match="solver 'ddim'"):
        ConsistencyDistiller(
            teacher, copy.deepcopy(teacher), s, FlowAdapter(), DistillConfig(solver="ddim")
        )


def test_bad_fields_name_the_field():
    cases = [
        (dict(num_steps=0), InvalidValue, "num_steps"),
        (dict(num_steps=2.5), InvalidType, "num_steps"),
        (dict(time_convention="t_at_1"), InvalidValue, "time_convention"),
        (dict(time_convention=1), InvalidValue, "time_convention"),
        (dict(time_scale=0.0), InvalidValue, "time_scale"),
        (dict(time_scale=float("nan")), InvalidValue, "time_scale"),
        (dict(time_scale="1000"), InvalidType, "time_scale"),
        (dict(shift=-1.0), InvalidValue, "shift"),
    ]
    for kwargs, err, field in cases:
        with pytest.raises(err, match=rf"^{field}: expected"):
            FlowSchedule(**kwargs)
    s = FlowSchedule(10)
    with pytest.raises(ValueError, match=r"n: expected a position in \[0, 10\], got 11"):
        s.sigma_value(11)
    teacher = PointMass(s, torch.zeros(1, 2))
    with pytest.raises(
        InvalidType, match="schedule: expected a FlowSchedule, got DiscreteSchedule"
    ):
        FlowSampler(teacher, FlowAdapter(), DiscreteSchedule.make(10), 2)
    with pytest.raises(InvalidValue, match=r"solver: expected one of \['euler', 'heun'\]"):
        FlowSampler(teacher, FlowAdapter(), s, 2, solver="ddim")
    with pytest.raises(InvalidValue, match="nfe: expected an int >= 1, got 0"):
        FlowSampler(teacher, FlowAdapter(), s, 0)
    with pytest.raises(TypeError, match="schedule: expected a FlowSchedule"):
        ConsistencySampler(
            teacher,
            _DiscreteFlowAdapter(),
            DiscreteSchedule.make(10),
            2,
            parameterization="velocity",
        )
    with pytest.raises(TypeError, match="schedule: expected a DiscreteSchedule"):
        ConsistencySampler(teacher, FlowAdapter(), s, 2, parameterization="epsilon")
    with pytest.raises(ValueError, match="adapter 'test-flow' takes time_kind='flow'"):
        ConsistencySampler(teacher, FlowAdapter(), DiscreteSchedule.make(10), 2)


class _DiscreteFlowAdapter(FlowAdapter):
    time_kind = "discrete"


def test_distill_config_checks_the_parameterization_against_the_schedule():
    flow, ddpm = FlowSchedule(10), DiscreteSchedule.make(100)
    assert DistillConfig(parameterization="velocity").resolve(flow).solver == "euler"
    with pytest.raises(TypeError, match="schedule: expected a FlowSchedule for param"):
        DistillConfig(parameterization="velocity").resolve(ddpm)
    with pytest.raises(TypeError, match="a flow teacher outputs a velocity: use 'velocity'"):
        DistillConfig(parameterization="epsilon").resolve(flow)
    with pytest.raises(ValueError, match="loss_weighting: expected 'uniform' for a FlowSchedule"):
        DistillConfig(loss_weighting="inverse_dt").resolve(flow)
    cfg = DistillConfig(interval_sampling="lognormal").resolve(flow)
    probs, weights = interval_distribution(flow, flow.grid(1), cfg)
    assert probs.shape == (10,) and bool(torch.isfinite(probs).all())
    assert abs(probs.sum().item() - 1) < 1e-12 and probs[-1] > 0  # the top interval: sigma > 9
    assert torch.equal(weights, torch.ones(10, dtype=F64))


@pytest.mark.parametrize("nfe", [1, 2, 4])
def test_consistency_sampler_velocity_boundary_is_exact(nfe):
    # the velocity boundary f = x - sigma dx/dsigma of the exact point-mass velocity is x0
    s = FlowSchedule(10, time_scale=1000.0)
    target = torch.tensor([[0.25, -0.5]])
    teacher = PointMass(s, target)
    cs = ConsistencySampler(teacher, FlowAdapter(), s, nfe, parameterization="velocity")
    assert cs.positions[0] == 10 and len(cs.positions) == nfe
    noise = torch.randn(3, 2, generator=torch.Generator().manual_seed(0))
    step_noise = torch.randn(cs.step_noise_shape(3), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(
        cs(noise, {"c": None}, step_noise), target.expand(3, 2), rtol=0, atol=1e-5
    )
    # "sample" reads F as x0 through LCM's scalings: not the velocity's x0
    cs_x0 = ConsistencySampler(teacher, FlowAdapter(), s, nfe)
    assert (cs_x0(noise, {"c": None}, step_noise) - target).abs().max() > 0.1


def test_distiller_velocity_student_starts_as_the_teachers_x0_and_has_zero_loss_on_a_point_mass():
    s = FlowSchedule(10, time_scale=1000.0)
    target = torch.tensor([[0.25, -0.5]])
    teacher = PointMass(s, target)
    d = ConsistencyDistiller(
        teacher,
        copy.deepcopy(teacher),
        s,
        FlowAdapter(),
        DistillConfig(parameterization="velocity"),
    )
    assert d.solver.name == "euler" and d.skip == 1
    batch = {"action": target.expand(64, 2).clone(), "cond": {"c": torch.zeros(64, 1)}}
    assert d.loss(batch).item() < 1e-10  # Euler on straight paths is exact, f(x) = x0 exactly
    x = torch.randn(5, 2)
    n = torch.tensor([0, 1, 4, 9, 10])
    f = d.consistency(d.student, x, n, {"c": torch.zeros(5, 1)})
    assert torch.equal(f[0], x[0])  # the boundary: f(x, 0) = x
    torch.testing.assert_close(f[1:], target.expand(4, 2), rtol=0, atol=1e-5)
    # the "sample" parameterization of the same copy is not at zero loss
    d2 = ConsistencyDistiller(teacher, copy.deepcopy(teacher), s, FlowAdapter())
    assert d2.loss(batch).item() > 1e-3
    assert d2.sampler(2).parameterization == "sample"
    assert d.sampler(2).parameterization == "velocity"


def test_registry_builds_flow_samplers():
    s = FlowSchedule(10)
    teacher = PointMass(s, torch.zeros(1, 2))
    default = build_sampler(teacher, FlowAdapter())
    assert type(default) is FlowSampler and default.nfe == 10 and sampler_kind(default) == "flow"
    assert build_sampler(teacher, FlowAdapter(), "flow", 4, solver="heun").network_calls == 7
    assert build_sampler(teacher, FlowAdapter(), "flow", 32).schedule.num_steps == 32
    cs = build_sampler(teacher, FlowAdapter(), "consistency", 2, parameterization="velocity")
    assert type(cs) is ConsistencySampler and cs.positions == [10, 5]


def test_flow_sampler_export_parity(tmp_path):
    from policyprune.deploy import export

    gmm = toy_gmm()
    torch.manual_seed(0)
    net = gmm.GMMDenoiser(16, 2).eval()
    s = FlowSchedule(10, time_scale=1000.0, shift=2.0)
    cs = ConsistencySampler(net, FlowAdapter(), s, 2, parameterization="velocity")
    result = export(cs, tmp_path / "flow_cm2.onnx", parity_draws=1)
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4
    assert [t.name for t in result.spec.inputs] == ["c", "noise", "step_noise"]


@pytest.mark.slow
def test_flow_teacher_sampler_export_parity(tmp_path):
    from policyprune.deploy import export

    torch.manual_seed(1)
    net = toy_gmm().GMMDenoiser(16, 2).eval()
    s = FlowSchedule(10, time_convention="data_at_1", time_scale=1000.0)
    result = export(
        FlowSampler(net, FlowAdapter(), s, 3, solver="heun"),
        tmp_path / "flow_heun3.onnx",
        parity_draws=2,
    )
    assert result.parity.passed and result.parity.max_abs_err <= 1e-4
    assert [t.name for t in result.spec.inputs] == ["c", "noise"] and result.nfe == 5  # calls


# ---- a flow-matching teacher distilled to 1-2 steps --------------------------------------------
TOY_CONDITIONS = (0.1, 0.5, 0.9)


def _train_flow_teacher(gmm, schedule, steps=1000, batch=256, seed=0):
    """Flow-matching training of the toy's MLP: sigma ~ U(0, 1), velocity regression."""
    torch.manual_seed(seed)
    net = gmm.GMMDenoiser(64, 3)
    opt = torch.optim.Adam(net.parameters(), 2e-3)
    lrs = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        c = torch.rand(batch, 1, generator=g)
        x0, e = gmm.sample_actions(c, g), torch.randn(batch, 2, generator=g)
        sig = torch.rand(batch, 1, generator=g)  # (B, 1) noise level
        x = (1 - sig) * x0 + sig * e
        t = sig[:, 0] if schedule.time_convention == "noise_at_1" else 1 - sig[:, 0]
        loss = (net(x, t * schedule.time_scale, c) - schedule.velocity(x0, e)).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        lrs.step()
    return net.eval()


def toy_run(seed: int = 0, steps: int = 500) -> dict[str, float]:
    """Train a flow teacher, distil it, and return each sampler's mean sliced Wasserstein to the
    teacher's 10-step Euler samples (one thread)."""
    gmm = toy_gmm()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic reductions, and fair to a shared machine
    try:
        s = FlowSchedule(10, time_scale=1000.0)
        adapter = FlowAdapter()
        teacher = _train_flow_teacher(gmm, s, seed=seed)
        torch.manual_seed(seed)
        student = copy.deepcopy(teacher).train()
        d = ConsistencyDistiller(
            teacher,
            student,
            s,
            adapter,
            DistillConfig(parameterization="velocity", total_steps=steps, seed=seed),
        )
        opt = torch.optim.Adam(student.parameters(), lr=1e-3)
        lrs = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
        g = torch.Generator().manual_seed(123 + seed)
        for _ in range(steps):
            c = torch.rand(256, 1, generator=g)
            loss = d.loss({"action": gmm.sample_actions(c, g), "cond": {"c": c}})
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            lrs.step()
            d.update_target()
        samplers = {
            "euler10_again": FlowSampler(teacher, adapter, s, 10),
            "euler1": FlowSampler(teacher, adapter, s, 1),
            "cm1": d.sampler(1),
            "cm2": d.sampler(2),
        }
        sw = {k: 0.0 for k in samplers}
        with torch.no_grad():
            for cv in TOY_CONDITIONS:
                cond = {"c": torch.full((2000, 1), cv)}
                ref = FlowSampler(teacher, adapter, s, 10).sample(
                    cond, generator=torch.Generator().manual_seed(7)
                )
                for k, smp in samplers.items():
                    x = smp.sample(cond, generator=torch.Generator().manual_seed(9))
                    sw[k] += gmm.sliced_wasserstein(x, ref) / len(TOY_CONDITIONS)
    finally:
        torch.set_num_threads(threads)
    return sw


@pytest.fixture(scope="module")
def toy():
    return toy_run()


@pytest.mark.slow
def test_distilled_flow_student_matches_its_teachers_10_step_euler_samples(toy):
    # Measured (1 thread, seeds 0 / 1 / 2 of toy_run): a second 10-step Euler draw 0.020 (the
    # floor), the undistilled 1-step sampler 0.207 / 0.194 / 0.227 (its one Euler step lands on
    # the conditional mean, between the modes; the velocity student starts there exactly),
    # distilled 1 step 0.022 / 0.026 / 0.023, 2 steps 0.016 / 0.020 / 0.015.
    assert toy["euler10_again"] < 0.04, toy
    for k in ("cm1", "cm2"):
        assert toy[k] <= 0.05, toy
        assert toy[k] <= 0.25 * toy["euler1"], toy
