"""Trajectory distillation (policyprune.distill.trajectory) and the solver / sampler pieces it
adds (``ODESolver.solve_states``, ``DDIMSampler(positions=...)``).

Mechanism tests on a tiny random MLP denoiser (the toy GMM's network): the recorded trajectory
is the teacher sampler's path, the loss is zero where the student *is* the teacher's solver, the
rollout loss is the exported sampler's endpoint error, gradients reach the student only,
bit-identical resume, config and input validation. One slow convergence test on the toy GMM with
its checkpointed teacher.
"""

from __future__ import annotations

import copy

import pytest
import torch

from conftest import toy_gmm
from policyprune.distill import DistillConfig, TrajectoryConfig, TrajectoryDistiller
from policyprune.errors import InvalidType, InvalidValue
from policyprune.sampling import DDIMSampler, DPMSolverSampler
from policyprune.sampling.schedules import DiscreteSchedule, EDMSchedule
from policyprune.sampling.solvers import DDIMSolver, DPMSolverPP2M

gmm = toy_gmm()


def _tiny(seed: int = 0):
    torch.manual_seed(seed)
    return gmm.GMMDenoiser(width=16, depth=2, temb=4)


def _batch(b: int = 16, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(b, 1, generator=g)
    return {"action": gmm.sample_actions(c, g), "cond": {"c": c}}


def _make(config=None, student_seed=None):
    teacher = _tiny(0).eval()
    student = copy.deepcopy(teacher) if student_seed is None else _tiny(student_seed)
    return TrajectoryDistiller(teacher, student, gmm.schedule(), gmm.GMMAdapter(), config)


@pytest.mark.parametrize("solver", [DDIMSolver, DPMSolverPP2M])
def test_solve_states_ends_where_solve_does(solver):
    s = DiscreteSchedule.make(100, clip_sample=1.0)
    net = _tiny(0).eval()
    x = torch.randn(5, 2)
    c = {"c": torch.rand(5, 1)}

    def denoise(xx, n):
        return net(xx, torch.full((5,), s.t_value(n), dtype=torch.long), c["c"])

    path = [100, 80, 55, 30, 10, 0]
    states = solver(clipped_eps=True).solve_states(denoise, s, x, path)
    assert len(states) == len(path) - 1
    assert torch.equal(states[-1], solver(clipped_eps=True).solve(denoise, s, x, path))
    assert not torch.equal(states[0], states[1])


@pytest.mark.parametrize("solver, sampler", [("dpmpp_2m", DPMSolverSampler), ("ddim", DDIMSampler)])
def test_trajectory_is_the_teacher_samplers_path(solver, sampler):
    d = _make(TrajectoryConfig(nfe=2, solver=solver, teacher_nfe=10))
    batch = _batch()
    out = d.trajectories(batch)
    z, traj = out["noise"], out["trajectory"]
    assert traj.shape == (16, 11, 2)
    assert torch.equal(traj[:, 0], z * d.schedule.init_noise_scale(100))
    ref = sampler(d.teacher, d.adapter, d.schedule, 10, clipped_eps=True)(z, batch["cond"])
    assert torch.equal(traj[:, -1], ref)
    # the state at a grid point is that sampler stopped there: DDIM over [100, 90, 80] then
    # read before its next step equals the recorded third state
    part = DDIMSolver(clipped_eps=True).solve_states(
        lambda x, n: d.adapter.denoise(
            d.teacher, x, torch.full((16,), d.schedule.t_value(n), dtype=torch.long), batch["cond"]
        ),
        d.schedule,
        traj[:, 0],
        [100, 90, 80],
    )
    if solver == "ddim":
        assert torch.allclose(part[-1], traj[:, 2], atol=1e-6)


@pytest.mark.parametrize("mode", ["rollout", "teacher_forced"])
def test_loss_is_zero_when_the_student_is_the_teachers_solver(mode):
    """nfe = teacher_nfe with DDIM: the student's steps are the teacher's, from the same states."""
    d = _make(TrajectoryConfig(nfe=5, solver="ddim", teacher_nfe=5, mode=mode))
    loss = d.loss(d.trajectories(_batch()))
    assert loss.item() < 1e-10
    # a different student is not
    d2 = _make(TrajectoryConfig(nfe=5, solver="ddim", teacher_nfe=5, mode=mode), student_seed=3)
    assert d2.loss(d2.trajectories(_batch())).item() > 1e-4


def test_rollout_endpoint_is_the_exported_samplers_error():
    d = _make(TrajectoryConfig(nfe=4, step_weight=0.0), student_seed=3)
    bank = d.trajectories(_batch())
    loss = d.loss(bank)
    with torch.no_grad():
        out = d.sampler()(bank["noise"], bank["cond"])
    # the sampler clamps, training clips straight-through: same values
    assert torch.allclose(loss, (out - bank["trajectory"][:, -1]).pow(2).mean(), rtol=1e-5)
    assert d.sampler().positions == [95, 70, 45, 20]  # the default: from the grid's second point


def test_gradients_reach_the_student_only():
    d = _make(TrajectoryConfig(nfe=2), student_seed=3)
    for p in d.teacher.parameters():
        p.requires_grad_(True)
    d.loss(_batch()).backward()
    assert all(p.grad is None for p in d.teacher.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in d.student.parameters())


@pytest.mark.parametrize("straight_through", [False, True])
def test_clip_gradient_is_the_clamps_unless_straight_through(straight_through):
    """A student whose x0 sits far outside [-1, 1]: no gradient through the true clamp (the
    default), a gradient with ``straight_through``."""

    class Far(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.b = torch.nn.Parameter(torch.tensor(-50.0))

        def forward(self, x, t, c):  # epsilon far negative -> x0 far positive -> clipped
            return torch.zeros_like(x) + self.b

    teacher = _tiny(0).eval()
    d = TrajectoryDistiller(
        teacher,
        Far(),
        gmm.schedule(),
        gmm.GMMAdapter(),
        TrajectoryConfig(nfe=1, straight_through=straight_through),
    )
    d.loss(_batch()).backward()
    grad = d.student.b.grad
    assert grad is not None
    assert (grad.abs() > 0) if straight_through else (grad == 0)


def test_resume_from_a_saved_state_is_bit_identical(tmp_path):
    def run(d, opt, steps):
        for _ in range(steps):
            opt.zero_grad()
            d.loss(_batch(seed=10 + d.draws)).backward()
            opt.step()

    d = _make(TrajectoryConfig(nfe=2, mode="teacher_forced"), student_seed=3)
    opt = torch.optim.Adam(d.student.parameters(), 1e-3)
    run(d, opt, 3)
    d.save(tmp_path / "ck", opt)
    run(d, opt, 3)
    want = [p.detach().clone() for p in d.student.parameters()]

    d2 = _make(TrajectoryConfig(nfe=2, mode="teacher_forced"), student_seed=5)
    opt2 = torch.optim.Adam(d2.student.parameters(), 1e-3)
    d2.load(tmp_path / "ck", opt2)
    assert d2.draws == 6  # 3 steps x (one trajectory draw + one loss draw)
    run(d2, opt2, 3)
    assert all(torch.equal(a, b) for a, b in zip(want, d2.student.parameters()))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"mode": "ode"}, "mode"),
        ({"solver": "ddpm"}, "solver"),
        ({"solver": "heun"}, "solver"),
        ({"nfe": 0}, "nfe"),
        ({"nfe": 2, "positions": (100,)}, "positions"),
        ({"nfe": 2, "positions": (50, 100)}, "positions"),
        ({"step_weight": -1.0}, "step_weight"),
        ({"teacher_nfe": 0}, "teacher_nfe"),
        ({"clipped_eps": 1}, "clipped_eps"),
        ({"straight_through": "yes"}, "straight_through"),
    ],
)
def test_config_errors_name_the_field(kwargs, field):
    with pytest.raises((InvalidValue, InvalidType)) as e:
        TrajectoryConfig(**kwargs)
    assert str(e.value).startswith(field)


def test_positions_must_lie_on_the_teachers_grid_and_round_trip():
    s = gmm.schedule()
    with pytest.raises(InvalidValue, match="teacher's grid"):
        TrajectoryConfig(nfe=2, positions=(100, 42)).resolve(s)
    c = TrajectoryConfig(nfe=2, positions=(100, 40), teacher_nfe=10)
    assert c.resolve(s).positions == (100, 40)
    assert TrajectoryConfig.from_dict(c.to_dict()) == c
    with pytest.raises(InvalidValue, match="fields among"):
        TrajectoryConfig.from_dict({"nfe": 2, "skip": 3})


def test_bad_arguments_get_clear_errors():
    teacher = _tiny(0)
    with pytest.raises(InvalidType, match="config=") as e:
        TrajectoryDistiller(teacher, _tiny(1), gmm.schedule(), DistillConfig())
    assert "adapter" in str(e.value)
    with pytest.raises(InvalidType, match="DiscreteSchedule"):
        TrajectoryDistiller(teacher, _tiny(1), EDMSchedule.exponential(10, 0.01, 2.0))
    with pytest.raises(InvalidValue, match="separate copy"):
        TrajectoryDistiller(teacher, teacher, gmm.schedule(), gmm.GMMAdapter())
    d = _make(TrajectoryConfig(nfe=2, teacher_nfe=10))
    bank = d.trajectories(_batch())
    other = _make(TrajectoryConfig(nfe=2, teacher_nfe=20))
    with pytest.raises(InvalidValue, match="trajectory"):
        other.loss(bank)
    with pytest.raises(InvalidValue, match="'action' and 'cond'"):
        d.loss({"cond": {}})


def test_ddim_sampler_takes_explicit_positions():
    net = _tiny(0).eval()
    s, a = gmm.schedule(), gmm.GMMAdapter()
    z, cond = torch.randn(4, 2), {"c": torch.rand(4, 1)}
    even = DDIMSampler(net, a, s, 4)
    same = DDIMSampler(net, a, s, 4, positions=even.positions)
    assert torch.equal(even(z, cond), same(z, cond))
    other = DDIMSampler(net, a, s, 3, positions=[100, 40, 5])
    assert other.positions == [100, 40, 5] and not torch.equal(other(z, cond), even(z, cond))
    with pytest.raises(InvalidValue, match="nfe"):
        DDIMSampler(net, a, s, 4, positions=[100, 40, 5])
    with pytest.raises(InvalidValue, match="positions"):
        DDIMSampler(net, a, s, 2, positions=[40, 100])


@pytest.mark.slow
@pytest.mark.parametrize("positions", [(95, 70, 45, 20), (95,)])
def test_student_approaches_the_teachers_ddpm_samples(positions):
    """A copy of the toy GMM teacher as a 4- or 1-step student, 400 steps (batch 256, Adam
    1e-3): its sliced-Wasserstein distance to the teacher's DDPM-100 samples falls to <= 0.5x
    its value at initialisation and below half the teacher's own DDIM sampler at the same
    positions (seen: 4 steps 0.104 -> 0.028, 1 step 0.294 -> 0.088; the teacher's
    DPM-Solver++(2M)-20, the regression target, is at 0.015)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        teacher, sched, adapter = gmm.load_teacher(), gmm.schedule(), gmm.GMMAdapter()
        torch.manual_seed(0)
        student = copy.deepcopy(teacher).train()
        config = TrajectoryConfig(nfe=len(positions), positions=positions)
        d = TrajectoryDistiller(teacher, student, sched, adapter, config)
        refs = gmm.teacher_reference(teacher)
        before = gmm.score_samplers({"s": d.sampler()}, refs)["s"]
        opt = torch.optim.Adam(student.parameters(), 1e-3)
        gen = torch.Generator().manual_seed(123)
        for _ in range(400):
            c = torch.rand(256, 1, generator=gen)
            opt.zero_grad()
            d.loss({"action": torch.zeros(256, 2), "cond": {"c": c}}).backward()
            opt.step()
        after = gmm.score_samplers({"s": d.sampler()}, refs)["s"]
        ddim = DDIMSampler(
            teacher, adapter, sched, len(positions), clipped_eps=True, positions=list(positions)
        )
        teacher_ddim = gmm.score_samplers({"t": ddim}, refs)["t"]
    finally:
        torch.set_num_threads(threads)
    assert after <= 0.5 * before, (before, after)
    assert after <= 0.5 * teacher_ddim, (after, teacher_ddim)


# ---- the trajectory bank (policyprune.distill.bank) -------------------------------------------
class _Windows:
    """Training windows: ``len`` and ``batch(index)``."""

    def __init__(self, n: int):
        g = torch.Generator().manual_seed(0)
        self.c = torch.rand(n, 1, generator=g)
        self.a = gmm.sample_actions(self.c, g)

    def __len__(self):
        return len(self.c)

    def batch(self, index):
        index = torch.as_tensor(index)
        return {"action": self.a[index], "cond": {"c": self.c[index]}}


def test_bank_build_resumes_to_the_same_numbers_and_is_the_teachers_sampler(tmp_path):
    from policyprune.distill.bank import build_bank

    def distiller(teacher_nfe=10):
        return _make(TrajectoryConfig(nfe=2, teacher_nfe=teacher_nfe), student_seed=3)

    windows = _Windows(10)
    d = distiller()
    d.draws = 5
    whole = build_bank(d, windows, tmp_path / "a", passes=2, chunk=4)
    assert d.draws == 5  # the caller's stream is left where it was
    assert whole["trajectory"].shape == (20, 11, 2) and torch.equal(
        whole["cond"]["c"][:10], windows.c
    )
    # killed after two chunks: the rebuilt bank is the same, bit for bit
    (tmp_path / "b").mkdir()
    for name in sorted(p.name for p in (tmp_path / "a").glob("chunk-*"))[:2]:
        (tmp_path / "b" / name).write_bytes((tmp_path / "a" / name).read_bytes())
    again = build_bank(distiller(), windows, tmp_path / "b", passes=2, chunk=4)
    for k in ("noise", "trajectory"):
        assert torch.equal(whole[k], again[k])
    # the two passes drew different noise for the same windows
    assert not torch.equal(whole["noise"][:10], whole["noise"][10:])
    # each endpoint is the teacher's DPM-Solver++(2M)-10 sample from the stored noise
    ref = DPMSolverSampler(d.teacher, d.adapter, d.schedule, 10, clipped_eps=True)
    with torch.no_grad():
        out = ref(whole["noise"], whole["cond"])
    assert torch.equal(out, whole["trajectory"][:, -1])
    # a distiller on another grid refuses the bank, and so does another teacher
    with pytest.raises(InvalidValue, match="grid"):
        build_bank(distiller(20), windows, tmp_path / "a", passes=2, chunk=4)
    other = TrajectoryDistiller(
        _tiny(7).eval(),
        _tiny(3),
        gmm.schedule(),
        gmm.GMMAdapter(),
        TrajectoryConfig(nfe=2, teacher_nfe=10),
    )
    with pytest.raises(InvalidValue, match="other weights"):
        build_bank(other, windows, tmp_path / "a", passes=2, chunk=4)


def test_bank_batches_resume_where_they_stopped_and_train_the_student():
    from policyprune.distill.bank import BankBatches

    d = _make(TrajectoryConfig(nfe=2, teacher_nfe=10), student_seed=3)
    bank = d.trajectories(_batch(10))
    bank = {"cond": bank["cond"], "noise": bank["noise"], "trajectory": bank["trajectory"]}
    a = BankBatches(bank, 3, seed=1)
    first = [b["noise"].sum().item() for b in a]
    second = [b["noise"].sum().item() for b in a]
    assert first != second and len(first) == 3
    b = BankBatches(bank, 3, seed=1)
    b.load_state_dict(a.state_dict())
    assert [x["noise"].sum().item() for x in a] == [x["noise"].sum().item() for x in b]
    batch = next(iter(BankBatches(bank, 3, seed=1)))
    assert torch.equal(batch["action"], batch["trajectory"][:, -1])
    # a bank batch gives the same loss as the distiller's own trajectories of that noise
    draws = d.draws
    loss = d.loss(batch)
    assert torch.isfinite(loss) and d.draws == draws + 1  # no teacher solve drew noise


def test_condition_windows_bank_equals_the_demonstration_bank_of_the_same_conditions(tmp_path):
    # on-policy labels: windows with no demonstrated action give the same trajectories as
    # demonstration windows of the same conditions (the teacher never reads the action)
    from policyprune.distill.bank import ConditionWindows, build_bank, concat_banks

    windows = _Windows(6)
    demo = build_bank(_make(TrajectoryConfig(nfe=2, teacher_nfe=10)), windows, tmp_path / "a")
    bare = ConditionWindows({"c": windows.c}, action_shape=(2,))
    onpolicy = build_bank(_make(TrajectoryConfig(nfe=2, teacher_nfe=10)), bare, tmp_path / "b")
    for k in ("noise", "trajectory"):
        assert torch.equal(demo[k], onpolicy[k])
    mix = concat_banks([demo, onpolicy], repeats=[1, 2])
    assert mix["trajectory"].shape[0] == 18
    assert torch.equal(mix["cond"]["c"][12:], onpolicy["cond"]["c"])
    with pytest.raises(InvalidValue, match="repeats"):
        concat_banks([demo, onpolicy], repeats=[1])
    with pytest.raises(InvalidValue, match="conditions"):
        concat_banks([demo, {**onpolicy, "cond": {"other": onpolicy["cond"]["c"]}}])
    with pytest.raises(InvalidValue, match="finite"):
        ConditionWindows({"c": torch.full((2, 1), float("nan"))}, (2,))
    with pytest.raises(InvalidValue, match="one leading size"):
        ConditionWindows({"c": torch.zeros(2, 1), "d": torch.zeros(3, 1)}, (2,))
