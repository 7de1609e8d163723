"""policyprune.train.fit: loop mechanics, data position, non-finite stops, in-process resume."""

from __future__ import annotations

import copy
import json
import warnings

import pytest
import torch
from torch import nn

from policyprune.errors import InvalidValue
from policyprune.train import BatchStream, NonFiniteError, fit


def _data(n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [(torch.randn(8, 3, generator=g), torch.randn(8, 1, generator=g)) for _ in range(n)]


class Net(nn.Module):
    def __init__(self, p=0.0):
        super().__init__()
        torch.manual_seed(0)
        self.lin = nn.Linear(3, 8)
        self.drop = nn.Dropout(p)
        self.out = nn.Linear(8, 1)

    def forward(self, x):
        return self.out(self.drop(torch.relu(self.lin(x))))


def _mse(model):
    return lambda b: nn.functional.mse_loss(model(b[0]), b[1])


def test_clipping_bounds_the_update():
    w = nn.Parameter(torch.zeros(3))
    opt = torch.optim.SGD([w], lr=1.0)
    # gradient (30, 40, 0): norm 50, clipped to 2, so SGD moves w by exactly 2
    batch = [torch.tensor([30.0, 40.0, 0.0])]
    fit([w], lambda b: (w * b).sum(), batch, opt, 1, clip_grad_norm=2.0, progress=False)
    assert torch.allclose(w.detach(), torch.tensor([-1.2, -1.6, 0.0]))
    w2 = nn.Parameter(torch.zeros(3))
    fit([w2], lambda b: (w2 * b).sum(), batch, torch.optim.SGD([w2], lr=1.0), 1, progress=False)
    assert torch.equal(w2.detach(), torch.tensor([-30.0, -40.0, 0.0]))  # unclipped
    with pytest.raises(
        InvalidValue, match="clip_grad_norm: expected None or a finite float > 0, got 0.0"
    ):
        fit([w], lambda b: (w * b).sum(), batch, opt, 1, clip_grad_norm=0, progress=False)


def test_hooks_scheduler_and_callbacks_run_in_order():
    model = Net()
    opt = torch.optim.SGD(model.parameters(), lr=1.0)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=1, gamma=0.5)
    events, lrs = [], []
    losses = fit(
        model,
        _mse(model),
        _data(2),  # re-iterated: 5 steps from 2 batches
        opt,
        5,
        lr_scheduler=sched,
        before_step=[lambda s: events.append(("before", s))],
        after_step=[lambda s: (events.append(("after", s)), lrs.append(opt.param_groups[0]["lr"]))],
        callbacks=[lambda done, loss: events.append(("cb", done, loss))],
        progress=True,
    )
    assert len(losses) == 5
    assert events[:3] == [("before", 0), ("after", 0), ("cb", 1, losses[0])]
    assert [e[0] for e in events] == ["before", "after", "cb"] * 5
    assert lrs == [0.5, 0.25, 0.125, 0.0625, 0.03125]  # the scheduler stepped after each step


def test_batches_run_out_with_a_clear_error():
    model = Net()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    with pytest.raises(ValueError, match="batches: ran out after 2 of 3 train steps"):
        fit(model, _mse(model), iter(_data(2)), opt, 3, progress=False)
    with pytest.raises(ValueError, match=r"ran out after 0 of 1 .*an empty pass"):
        fit(model, _mse(model), [], opt, 1, progress=False)


def test_non_finite_loss_names_the_step_and_can_be_allowed():
    model = Net()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    data = _data(4)
    data[2] = (data[2][0], torch.full((8, 1), float("nan")))  # the 3rd batch is broken
    with pytest.raises(NonFiniteError, match="step 3: the loss is nan") as err:
        fit(model, _mse(model), data, opt, 4, progress=False)
    assert err.value.step == 3 and isinstance(err.value, FloatingPointError)
    losses = fit(Net(), _mse(model), data, opt, 4, check_finite=False, progress=False)
    assert losses[2] != losses[2]  # nan passed through, as asked


def test_non_finite_gradient_names_the_parameter():
    model = Net()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    calls = {"n": 0}

    def blow_up(grad):
        calls["n"] += 1
        return grad * float("inf") if calls["n"] == 2 else grad

    model.out.bias.register_hook(blow_up)
    with pytest.raises(NonFiniteError, match="step 2: the gradient of 'out.bias' is -?inf"):
        fit(model, _mse(model), _data(), opt, 3, progress=False)


def test_batch_stream_replays_a_shuffling_dataloader_position():
    ds = torch.utils.data.TensorDataset(torch.arange(12.0))
    loader = torch.utils.data.DataLoader(ds, batch_size=3, shuffle=True)  # 4 batches a pass
    torch.manual_seed(5)
    stream = BatchStream(loader)
    for _ in range(6):  # into the second pass
        next(stream)
    state = copy.deepcopy(stream.state_dict())
    after = [next(stream)[0] for _ in range(5)]  # rest of pass 2, then pass 3 begins
    torch.manual_seed(0)  # another process: other global states
    resumed = BatchStream(loader)
    resumed.load_state_dict(state)
    # the resumed run restores the RNG of the checkpoint itself; here: continue from "now"
    again = [next(resumed)[0] for _ in range(2)]
    assert all(torch.equal(a, b) for a, b in zip(after[:2], again))
    assert (resumed.passes, resumed.consumed, resumed.total) == (2, 4, 8)


class Counting:
    """An iterator with its own state: restored exactly, nothing skipped."""

    def __init__(self):
        self.i = 0

    def __iter__(self):
        return self

    def __next__(self):
        self.i += 1
        return self.i

    def state_dict(self):
        return {"i": self.i}

    def load_state_dict(self, state):
        self.i = state["i"]


def test_batch_stream_exact_mode():
    s = BatchStream(Counting())
    assert [next(s) for _ in range(3)] == [1, 2, 3]
    t = BatchStream(Counting())
    t.load_state_dict(s.state_dict())
    assert next(t) == 4
    with pytest.raises(InvalidValue, match="kind checkpointed"):
        BatchStream([1]).load_state_dict(s.state_dict())


def _run(tmp, steps, fail_at=None, resume=None, p=0.1):
    model = Net(p)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.7)
    data = torch.utils.data.DataLoader(
        torch.utils.data.TensorDataset(torch.randn(24, 3), torch.randn(24, 1)),
        batch_size=4,
        shuffle=True,
    )  # 6 shuffled batches a pass, re-iterated

    def crash(done, _):
        if done == fail_at:
            raise KeyboardInterrupt  # a kill right after this step (the checkpoint is older)

    torch.manual_seed(1)
    losses = fit(
        model,
        _mse(model),
        data,
        opt,
        steps,
        lr_scheduler=sched,
        callbacks=[crash],
        checkpoint=tmp / "ckpt",
        checkpoint_every=4,
        resume=resume,
        progress=False,
    )
    return model, opt, losses


def test_resume_continues_bit_identically(tmp_path):
    full, opt_full, losses_full = _run(tmp_path / "a", 15)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "b", 15, fail_at=10)
    assert json.loads((tmp_path / "b/ckpt/state.json").read_text())["extra"]["fit"]["step"] == 8
    torch.manual_seed(123)  # the new process's global RNG is elsewhere
    resumed, opt_res, losses_res = _run(tmp_path / "b", 15, resume=True)
    assert losses_res == losses_full
    for (name, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    for pid, entries in opt_full.state_dict()["state"].items():
        for k, v in entries.items():
            assert torch.equal(v, opt_res.state_dict()["state"][pid][k]), (pid, k)
    with pytest.raises(InvalidValue, match="steps: expected >= the checkpoint's step 15"):
        _run(tmp_path / "b", 10, resume=True)
    with pytest.raises(FileNotFoundError, match="resume: checkpoint"):
        _run(tmp_path / "c", 3, resume=tmp_path / "nope")


def test_distill_progress_keeps_counting_after_a_resume(tmp_path):
    from test_distill import TinyAdapter, TinyNet, _batch

    from policyprune.distill import ConsistencyDistiller, DistillConfig, distill
    from policyprune.sampling.schedules import DiscreteSchedule

    def run(resume=None, fail_at=None):
        torch.manual_seed(0)
        teacher = TinyNet()
        d = ConsistencyDistiller(
            teacher,
            copy.deepcopy(teacher),
            DiscreteSchedule.make(100),
            TinyAdapter(),
            DistillConfig(warmup_steps=1),  # total_steps=None: the driver counts progress
        )
        opt = torch.optim.Adam(d.student.parameters(), lr=1e-2)
        seen = []

        def cb(step, _):
            seen.append(d.progress)
            if step == fail_at:
                raise KeyboardInterrupt

        distill(
            d,
            [_batch(seed=i) for i in range(3)],
            7,
            opt,
            checkpoint=tmp_path / "d",
            checkpoint_every=2,
            resume=resume,
            progress=False,
            callback=cb,
        )
        return d, seen

    full, seen_full = run()
    assert (
        seen_full[-1] == pytest.approx(5 / 6) and seen_full[1] < seen_full[-1]
    )  # (6 - 1) / (7 - 1)
    with pytest.raises(KeyboardInterrupt):
        run(fail_at=5)
    resumed, seen = run(resume=True)
    assert seen == seen_full[4:]  # steps 5..7 again, progress still rising (it froze before)
    for a, b in ((full.student, resumed.student), (full.target, resumed.target)):
        for (name, p), q in zip(a.state_dict().items(), b.state_dict().values()):
            assert torch.equal(p, q), name


def test_deprecated_clip_names_warn_and_lr_is_validated():
    import policyprune as pp
    from conftest import tiny_dpt

    m = tiny_dpt(2)
    a = pp.get_adapter(m)
    batches = [a.example_inputs(m, 2)]

    def loss(model, b):
        return a.denoise(model, b.sample, b.t, b.cond).pow(2).mean()

    cfg = pp.PruneConfig(scheme="1:2")
    with pytest.warns(DeprecationWarning, match="clip_grad_norm"):
        pp.prune_and_finetune(m, loss, batches, cfg, prune_steps=1, clip_grad=0.5, progress=False)
    for bad, match in ((-1, "lr: expected a finite float > 0, got -1"), (float("nan"), "nan")):
        with pytest.raises(InvalidValue, match=match):
            pp.prune_and_finetune(tiny_dpt(2), loss, batches, cfg, prune_steps=1, lr=bad)
    with pytest.raises(ValueError, match="weight_decay"):
        pp.prune_and_finetune(tiny_dpt(2), loss, batches, cfg, prune_steps=1, weight_decay=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pp.prune_and_finetune(tiny_dpt(2), loss, batches, cfg, prune_steps=1, progress=False)


@pytest.mark.slow  # ~3 s of CPU
def test_prune_and_finetune_crash_while_finetuning_resumes_bit_identically(tmp_path):
    import test_resume_kill as kill

    import policyprune as pp

    def run(ckpt, crash_at=None):
        policy = kill._policy()  # dropout 0.1
        torch.manual_seed(1)
        base, calls = kill._eps_loss(0.0), {"n": 0}

        def loss(model, batch):
            calls["n"] += 1
            if calls["n"] == crash_at:
                raise KeyboardInterrupt
            return base(model, batch)

        result = pp.prune_and_finetune(
            policy,
            loss,
            kill._loader(),  # 8 shuffled batches, re-iterated
            pp.PruneConfig(scheme="2:4"),
            prune_steps=4,
            finetune_steps=5,
            checkpoint=ckpt,
            checkpoint_every=2,
            resume=True,
            progress=False,
        )
        return result, policy

    full, policy_full = run(tmp_path / "a")
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "b", crash_at=4 + 4)  # fine-tune step 4; its checkpoint is at step 2
    extra = json.loads((tmp_path / "b/state.json").read_text())["extra"]
    assert extra["prune_and_finetune"]["phase"] == "finetune" and extra["fit"]["step"] == 2
    resumed, policy_res = run(tmp_path / "b")
    assert resumed.result.kept == full.result.kept
    assert (resumed.prune_losses, resumed.finetune_losses) == (
        full.prune_losses,
        full.finetune_losses,
    )
    for a, b in ((full.model, resumed.model), (policy_full, policy_res)):
        for (name, p), q in zip(a.state_dict().items(), b.state_dict().values()):
            assert torch.equal(p, q), name
