"""ConsistencyDistiller: config, boundary, oracle loss, EMA, grads, pruning, resume, errors."""

from __future__ import annotations

import copy
import json
import math

import pytest
import torch
from torch import nn

from policyprune.adapter import Adapter, DenoiserInputs
from policyprune.distill import ConsistencyDistiller, DistillConfig, distill
from policyprune.sampling import ConsistencySampler
from policyprune.sampling.schedules import DiscreteSchedule, EDMSchedule

F64 = torch.float64


# ---- tiny models ---------------------------------------------------------------------------------
class TinyNet(nn.Module):
    """(x (B, 2), t (B,), c (B, 1)) -> (B, 2); residual blocks in a ModuleList."""

    def __init__(self, depth: int = 3, width: int = 16, out: int = 2):
        super().__init__()
        self.inp = nn.Linear(4, width)
        self.blocks = nn.ModuleList(nn.Linear(width, width) for _ in range(depth))
        self.head = nn.Linear(width, out)
        self.register_buffer("calls", torch.zeros(()))

    def forward(self, x, t, c):
        h = torch.tanh(self.inp(torch.cat([x, c, t.to(x.dtype)[:, None] / 100], dim=1)))
        for block in self.blocks:
            h = h + torch.tanh(block(h))  # (B, W)
        return self.head(h)  # (B, 2)


class TinyAdapter(Adapter):
    __test__ = False
    name = "test-distill"
    time_kind = "discrete"

    def __init__(self):
        self.teacher_calls = 0

    def match(self, policy):
        return None

    def denoise(self, policy, sample, t, cond):
        return policy(sample, t, cond["c"])

    def example_inputs(self, policy, batch=1, generator=None):
        return DenoiserInputs(
            torch.zeros(batch, 2), torch.zeros(batch), {"c": torch.zeros(batch, 1)}
        )


class SigmaTinyAdapter(TinyAdapter):
    __test__ = False
    time_kind = "sigma"


def _position(schedule, t):
    if isinstance(schedule, DiscreteSchedule):
        return t.long() + 1
    return (schedule.sigmas[None, :] - t.double()[:, None]).abs().argmin(dim=1)


class PointMassTeacher(nn.Module):
    """Exact teacher of data = the point c (per sample): epsilon (DDPM) or x0 (EDM)."""

    def __init__(self, schedule):
        super().__init__()
        self.schedule = schedule

    def forward(self, x, t, c):
        if isinstance(self.schedule, EDMSchedule):
            return c.expand_as(x)
        a, b = self.schedule._noise_coeffs(_position(self.schedule, t), x)
        return (x - a * c) / b


class OracleStudent(nn.Module):
    """Raw output making f = c (+ bias): the perfect consistency function when bias = 0."""

    def __init__(self, schedule, bias: float = 0.0):
        super().__init__()
        self.schedule, self.bias = schedule, bias
        self.dummy = nn.Parameter(torch.zeros((), dtype=F64))

    def forward(self, x, t, c):
        c_skip, c_out = self.schedule.boundary_scalings(_position(self.schedule, t), 0.5)
        return (c + self.bias - c_skip[:, None] * x) / c_out[:, None] + 0 * self.dummy


def _batch(b=8, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    c = torch.rand(b, 1, generator=g, dtype=dtype)
    return {"action": torch.randn(b, 2, generator=g, dtype=dtype), "cond": {"c": c}}


def _distiller(config=None, depth=3, **kw):
    torch.manual_seed(0)
    teacher = TinyNet(depth)
    student = copy.deepcopy(teacher)
    return ConsistencyDistiller(
        teacher, student, DiscreteSchedule.make(100), TinyAdapter(), config or DistillConfig(**kw)
    )


# ---- config ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"skip": 0}, r"`skip=0`: expected None or an int >= 1, got 0"),
        ({"solver": "ddpm"}, r"`solver='ddpm'`: a stochastic sampler, not an ODE solver"),
        ({"solver": "rk4"}, r"`solver='rk4'`: expected one of \['ddim', 'dpmpp_2m', 'euler'"),
        ({"loss": "l1"}, r"`loss='l1'`: expected one of \['l2', 'huber'\], got 'l1'"),
        ({"huber_c": -1.0}, r"`huber_c=-1.0`: expected None or a float > 0, got -1.0"),
        ({"ema_end": 1.0}, r"`ema_end=1.0`: expected a float in \[0, 1\), got 1.0"),
        ({"ema_start": 0.999, "ema_end": 0.95}, r"`ema_start=0.999`: expected <= ema_end=0.95"),
        ({"ema_schedule": "exp"}, r"`ema_schedule='exp'`: expected one of \['linear', 'cosine'\]"),
        ({"total_steps": 0}, r"`total_steps=0`: expected None or an int >= 1, got 0"),
        ({"seed": -1}, r"`seed=-1`: expected an int >= 0, got -1"),
        ({"warmup_steps": -1}, r"`warmup_steps=-1`: expected an int >= 0, got -1"),
        (
            {"warmup_steps": 5, "total_steps": 5},
            r"`warmup_steps=5`: expected < total_steps=5 \(some steps must distil\), got 5",
        ),
    ],
)
def test_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DistillConfig(**kwargs)


def test_skip_must_divide():
    with pytest.raises(ValueError, match=r"^`skip=7`: must divide num_train_timesteps=100, got 7$"):
        _distiller(skip=7)
    with pytest.raises(ValueError, match=r"`skip=4`: must divide num_steps=10, got 4"):
        DistillConfig(skip=4).resolve(EDMSchedule.exponential(10))
    with pytest.raises(ValueError, match="stochastic"):
        DistillConfig(solver="euler_ancestral")


def test_resolved_defaults():
    assert _distiller().config.skip == 10 and _distiller().config.solver == "ddim"
    r = DistillConfig().resolve(EDMSchedule.exponential(10))
    assert (r.skip, r.solver, r.sigma_data, r.time_scale) == (1, "heun", 0.5, 10.0)
    assert DistillConfig.from_dict(DistillConfig(skip=5).to_dict()) == DistillConfig(skip=5)
    with pytest.raises(ValueError, match="unknown fields"):
        DistillConfig.from_dict({"skp": 5})


# ---- EMA schedule --------------------------------------------------------------------------------
def test_ema_schedule_values():
    lin = DistillConfig()
    assert [lin.ema_decay(p) for p in (0.0, 1.0, 2.0, -1.0)] == [0.95, 0.999, 0.999, 0.95]
    assert lin.ema_decay(0.5) == pytest.approx(0.9745, abs=1e-12)
    cos = DistillConfig(ema_schedule="cosine", ema_start=0.9, ema_end=0.99)
    for p in (0.0, 0.25, 0.5, 1.0):
        want = 0.99 - 0.09 * (1 + math.cos(math.pi * p)) / 2
        assert cos.ema_decay(p) == pytest.approx(want, abs=1e-12)


def test_progress_counted_or_set():
    d = _distiller(total_steps=4)
    mus = []
    for _ in range(6):
        d.loss(_batch()).backward()
        mus.append(d.update_target())
    want = [0.95 + 0.049 * min(k / 4, 1) for k in range(6)]
    assert mus == pytest.approx(want, abs=1e-12) and d.step == 6
    d.progress = 0.5
    assert d.ema_decay == pytest.approx(0.9745)
    with pytest.raises(ValueError, match=r"progress: expected None or a float in \[0, 1\]"):
        d.progress = 1.5
    assert _distiller().progress == 0.0  # no total_steps, nothing set


def test_update_target_is_the_ema_formula():
    d = _distiller()
    with torch.no_grad():
        for p in d.student.parameters():
            p.add_(torch.randn_like(p))
        d.student.calls.fill_(7.0)
    before = {k: v.clone() for k, v in d.target.state_dict().items()}
    assert d.update_target() == 0.95
    for name, p in d.student.named_parameters():
        want = 0.95 * before[name] + 0.05 * p.detach()
        torch.testing.assert_close(d.target.get_parameter(name), want, rtol=1e-6, atol=1e-7)
    assert d.target.calls.item() == 7.0  # buffers are copied


# ---- boundary, oracle, grads --------------------------------------------------------------------
def test_boundary_at_zero_returns_the_input():
    d = _distiller()
    x = torch.randn(5, 2)
    out = d.consistency(d.student, x, torch.zeros(5, dtype=torch.long), {"c": torch.rand(5, 1)})
    assert torch.equal(out, x)


@pytest.mark.parametrize("kind", ["ddpm", "edm"])
@pytest.mark.parametrize("loss", ["l2", "huber"])
def test_perfect_oracle_student_has_zero_loss(kind, loss):
    if kind == "ddpm":
        schedule, adapter, cfg = DiscreteSchedule.make(100), TinyAdapter(), {"skip": 10}
    else:
        schedule, adapter, cfg = EDMSchedule.exponential(10), SigmaTinyAdapter(), {}
    batch = _batch(64, dtype=F64)
    batch["action"] = batch["cond"]["c"].expand(64, 2).clone()  # data = the point mass
    teacher = PointMassTeacher(schedule)
    config = DistillConfig(loss=loss, huber_c=1e-3, **cfg)
    good = ConsistencyDistiller(teacher, OracleStudent(schedule), schedule, adapter, config)
    assert good.loss(batch).item() < 1e-20
    bad = ConsistencyDistiller(teacher, OracleStudent(schedule, 0.1), schedule, adapter, config)
    bad.target = OracleStudent(schedule)  # an exact target, a wrong student
    assert bad.loss(batch).item() > 1e-3


class CountingTeacher(PointMassTeacher):
    def __init__(self, schedule):
        super().__init__(schedule)
        self.calls = 0

    def forward(self, x, t, c):
        self.calls += 1
        return super().forward(x, t, c)


@pytest.mark.parametrize("bias", [0.0, 0.1])
def test_warmup_is_x0_regression_then_distillation(bias):
    schedule = DiscreteSchedule.make(100)
    batch = _batch(64, dtype=F64)
    batch["action"] = batch["cond"]["c"].expand(64, 2).clone()  # data = the point mass
    teacher = CountingTeacher(schedule)
    config = DistillConfig(warmup_steps=2, total_steps=6)
    d = ConsistencyDistiller(
        teacher, OracleStudent(schedule, bias), schedule, TinyAdapter(), config
    )
    mus = []
    for step in range(6):
        assert d.in_warmup == (step < 2)
        loss = d.loss(batch)
        if step < 2:  # f = c + bias against x0 = c: exactly bias^2, the teacher never asked
            assert loss.item() == pytest.approx(bias**2, abs=1e-12) and teacher.calls == 0
        mus.append(d.update_target())
    assert teacher.calls > 0  # distillation proper asked the teacher
    # the warm-up copies the student (decay 0); EMA progress counts distillation steps only
    assert mus == pytest.approx([0.0, 0.0] + [0.95 + 0.049 * k / 4 for k in range(4)], abs=1e-12)


def test_warmup_teaches_f_to_denoise():
    torch.manual_seed(0)
    teacher = TinyNet()
    schedule = DiscreteSchedule.make(100)
    config = DistillConfig(warmup_steps=300, total_steps=301)
    d = ConsistencyDistiller(teacher, copy.deepcopy(teacher), schedule, TinyAdapter(), config)
    opt = torch.optim.Adam(d.student.parameters(), lr=3e-3)

    def batch(seed):  # x0 = (c, -c): deterministic given the condition, so E[x0 | x_n] = x0
        b = _batch(128, seed=seed)
        b["action"] = torch.cat([b["cond"]["c"], -b["cond"]["c"]], dim=1)
        return b

    def error():  # f's mean squared error to x0 at every noisy grid position
        b, errs = batch(10_000), []
        with torch.no_grad():
            for n in range(10, 101, 10):
                pos = torch.full((128,), n)
                x = schedule.add_noise(b["action"], torch.randn(128, 2), pos)
                f = d.consistency(d.student, x, pos, b["cond"])
                errs.append((f - b["action"]).pow(2).mean().item())
        return sum(errs) / len(errs)

    before = error()
    for i in range(300):
        opt.zero_grad(set_to_none=True)
        d.loss(batch(i)).backward()
        opt.step()
        d.update_target()
    assert error() < 0.05 * before
    for p, q in zip(d.student.parameters(), d.target.parameters()):
        assert torch.equal(p, q)  # the target starts distillation as the warmed-up student


def test_target_never_gets_grads():
    d = _distiller()
    d.target.train()  # even if someone flips it
    loss = d.loss(_batch())
    loss.backward()
    assert all(p.grad is None and not p.requires_grad for p in d.target.parameters())
    assert all(p.grad is None for p in d.teacher.parameters())
    assert all(p.grad is not None for p in d.student.parameters())
    assert not d.target.training


def test_pruned_student_gives_a_pruned_target():
    torch.manual_seed(0)
    teacher = TinyNet(3)
    student = copy.deepcopy(teacher)
    student.blocks = nn.ModuleList(student.blocks[:1])  # depth pruning
    d = ConsistencyDistiller(teacher, student, DiscreteSchedule.make(100), TinyAdapter())
    assert len(d.target.blocks) == 1 and len(d.teacher.blocks) == 3
    d.loss(_batch()).backward()
    d.update_target()
    assert d.sampler(4).policy is d.target
    student.blocks = nn.ModuleList(student.blocks[:0])  # pruned after construction
    with pytest.raises(RuntimeError, match="build the distiller after pruning"):
        d.update_target()


# ---- bad input ---------------------------------------------------------------------------------
def test_output_shape_mismatch():
    torch.manual_seed(0)
    s, a = DiscreteSchedule.make(100), TinyAdapter()
    d = ConsistencyDistiller(TinyNet(out=3), TinyNet(), s, a)
    with pytest.raises(ValueError, match=r"teacher output: expected shape \(8, 2\).*got \(8, 3\)"):
        d.loss(_batch())
    # a student of another output shape is refused at construction (issue #17 item 10)
    with pytest.raises(ValueError, match=r"student: expected the teacher's output shape"):
        ConsistencyDistiller(TinyNet(), TinyNet(out=3), s, a)


def test_bad_construction_and_batches():
    teacher = TinyNet()
    with pytest.raises(ValueError, match="student: expected a separate copy of the teacher"):
        ConsistencyDistiller(teacher, teacher, DiscreteSchedule.make(100), TinyAdapter())
    with pytest.raises(ValueError, match="adapter 'test-distill' takes time_kind='discrete'"):
        ConsistencyDistiller(teacher, TinyNet(), EDMSchedule.exponential(10), TinyAdapter())
    with pytest.raises(ValueError, match="uncond: expected a callable"):
        _distiller(guidance_scale=2.0)
    d = _distiller()
    with pytest.raises(
        ValueError,
        match=r"batch: expected a dict with keys 'action' and 'cond', "
        r"got \['x'\]",
    ):
        d.loss({"x": 1})
    with pytest.raises(ValueError, match=r"batch\['action'\]: expected a float tensor"):
        d.loss({"action": torch.zeros(4, 2, dtype=torch.long), "cond": {}})


def test_guidance():
    torch.manual_seed(0)
    teacher = TinyNet()
    calls = []
    teacher.register_forward_hook(lambda m, i, o: calls.append(m is teacher))  # copied too

    def run(w, uncond=None):
        calls.clear()
        d = ConsistencyDistiller(
            teacher,
            copy.deepcopy(teacher),
            DiscreteSchedule.make(100),
            TinyAdapter(),
            DistillConfig(guidance_scale=w),
            uncond=uncond,
        )
        return d.loss(_batch()).item(), sum(calls)

    def zero_c(cond):
        return {"c": torch.zeros_like(cond["c"])}

    plain, n_plain = run(None)
    same, n_guided = run(1.0, zero_c)
    assert (n_plain, n_guided) == (1, 2) and same == pytest.approx(plain, rel=1e-5)
    assert run(3.0, zero_c)[0] != pytest.approx(plain, rel=1e-3)


# ---- state, resume -------------------------------------------------------------------------------
def _train(d, opt, steps, start):
    for i in range(start, start + steps):
        opt.zero_grad(set_to_none=True)
        d.loss(_batch(16, seed=100 + i)).backward()
        opt.step()
        d.update_target()


@pytest.mark.parametrize("warmup_steps", [0, 4])  # 4: the checkpoint falls inside the warm-up
def test_resume_is_bit_identical(tmp_path, warmup_steps):
    torch.manual_seed(0)
    teacher = TinyNet()
    init = copy.deepcopy(teacher)
    cfg = DistillConfig(total_steps=6, seed=3, warmup_steps=warmup_steps)

    def fresh():
        student = copy.deepcopy(init)
        d = ConsistencyDistiller(teacher, student, DiscreteSchedule.make(100), TinyAdapter(), cfg)
        return d, torch.optim.Adam(student.parameters(), lr=1e-2)

    full, opt_full = fresh()
    _train(full, opt_full, 6, 0)

    first, opt_first = fresh()
    _train(first, opt_first, 3, 0)
    path = tmp_path / "ckpt" / "distill"
    first.save(path, opt_first)
    assert [p.name for p in path.parent.iterdir()] == ["distill"]  # no temp left

    resumed, opt_resumed = fresh()
    resumed.load(path, opt_resumed)
    assert (resumed.step, resumed.draws) == (3, 3)
    _train(resumed, opt_resumed, 3, 3)
    for a, b in ((full.student, resumed.student), (full.target, resumed.target)):
        for (name, p), q in zip(a.state_dict().items(), b.state_dict().values()):
            assert torch.equal(p, q), name


def test_save_format_and_errors(tmp_path):
    from safetensors import safe_open

    d = _distiller(skip=5)
    path = tmp_path / "d"
    d.save(path)
    state = json.loads((path / "state.json").read_text())
    assert state["format"] == "policyprune.checkpoint/1" and state["rng"] is None
    assert state["objects"]["distiller"]["meta"]["config"]["skip"] == 5
    with safe_open(str(path / "tensors.safetensors"), framework="pt") as f:
        keys = set(f.keys())
    assert "distiller/student/head.weight" in keys and "distiller/target/head.weight" in keys
    with pytest.raises(ValueError, match=r"states for \['optimizer'\].*saved without them"):
        d.load(path, torch.optim.SGD(d.student.parameters(), lr=0.1))
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "state.json").write_text('{"format": "x"}')
    (tmp_path / "other" / "tensors.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match="format 'policyprune.checkpoint/1'"):
        d.load(tmp_path / "other")
    other = _distiller(skip=10)
    with pytest.warns(UserWarning, match=r"different config \(fields \['skip'\]\)"):
        other.load(path)


def test_driver_and_sampler(tmp_path):
    d = _distiller(total_steps=3)
    opt = torch.optim.Adam(d.student.parameters(), lr=1e-3)
    seen = []
    losses = distill(
        d,
        [_batch(seed=i) for i in range(2)],
        3,
        opt,
        progress=True,
        checkpoint=tmp_path / "c",
        checkpoint_every=2,
        callback=lambda step, loss: seen.append(step),
    )
    assert len(losses) == 3 and seen == [1, 2, 3] and d.step == 3
    assert (tmp_path / "c" / "state.json").exists()
    with pytest.raises(ValueError, match="batches: ran out"):
        distill(d, (b for b in [_batch()]), 2, opt, progress=False)
    s = d.sampler(4)
    assert isinstance(s, ConsistencySampler) and s.policy is d.target and s.skip == 10
    assert d.sampler(2, use_target=False).policy is d.student
    assert s.sample({"c": torch.rand(5, 1)}).shape == (5, 2)
    with pytest.raises(ValueError, match=r"nfe: expected an int in \[1, 10\]"):
        d.sampler(11)


def test_driver_counts_progress_after_the_warmup():
    d = _distiller(warmup_steps=2)  # no total_steps: the driver counts progress over its call
    opt = torch.optim.Adam(d.student.parameters(), lr=1e-3)
    distill(d, [_batch(seed=i) for i in range(3)], 6, opt, progress=False)
    # the last of the 6 steps (i = 5) ran at progress (5 - 2) / (6 - 2): warm-up not counted
    assert d.step == 6 and d.progress == pytest.approx(3 / 4)


def test_dpt_pruned_student(dpt4):
    from policyprune import get_adapter

    adapter = get_adapter(dpt4)
    student = copy.deepcopy(dpt4)
    adapter.remove_blocks(student, adapter.block_groups(student)[0], [0, 3])
    d = ConsistencyDistiller(dpt4, student.train(), DiscreteSchedule.make(100), adapter)
    assert len(d.target.decoder.layers) == 2
    g = torch.Generator().manual_seed(0)
    batch = {
        "action": torch.randn(4, 8, 2, generator=g),
        "cond": {"cond": torch.randn(4, 2, 10, generator=g)},
    }
    d.loss(batch).backward()
    d.update_target()
    assert d.sampler(2).sample(batch["cond"]).shape == (4, 8, 2)
