"""policyprune.checkpoint: the one training-state format (round trips, RNG, errors, no pickle)."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
import torch

from policyprune.checkpoint import load_state, read_extra, rng_state, save_state, set_rng_state
from policyprune.errors import InvalidType, InvalidValue


class Counter:
    """A stateful object whose state has tuples, int keys and a tensor."""

    def __init__(self) -> None:
        self.state = {"n": 0, "pair": (1, 2.5), "by_id": {}, "t": torch.zeros(2)}

    def state_dict(self):
        return self.state

    def load_state_dict(self, state):
        self.state = state


def _trained():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 1))
    opt = torch.optim.Adam(model.parameters(), lr=0.01, betas=(0.8, 0.9))
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=2, gamma=0.5)
    for _ in range(3):
        opt.zero_grad()
        model(torch.randn(5, 3)).pow(2).mean().backward()
        opt.step()
        sched.step()
    return model, opt, sched


def test_round_trip_model_adam_scheduler_generator_and_custom(tmp_path):
    model, opt, sched = _trained()
    gen = torch.Generator().manual_seed(123)
    torch.rand(4, generator=gen)  # a state that is not the seed's
    counter = Counter()
    counter.state = {"n": 7, "pair": (3, 0.1), "by_id": {0: "a", 5: (1,)}, "t": torch.arange(3.0)}
    objects = {"model": model, "opt": opt, "sched": sched, "gen": gen, "counter": counter}
    save_state(tmp_path / "c", objects, extra={"step": 3, "curve": torch.tensor([0.5, 0.25])})

    model2, opt2, sched2 = _trained()
    torch.nn.init.zeros_(model2[0].weight)
    opt2.state.clear()
    gen2, counter2 = torch.Generator(), Counter()
    extra = load_state(
        tmp_path / "c",
        {"model": model2, "opt": opt2, "sched": sched2, "gen": gen2, "counter": counter2},
    )
    assert extra["step"] == 3 and torch.equal(extra["curve"], torch.tensor([0.5, 0.25]))
    for (k, a), b in zip(model.state_dict().items(), model2.state_dict().values()):
        assert torch.equal(a, b), k
    s1, s2 = opt.state_dict(), opt2.state_dict()
    assert s1["param_groups"] == s2["param_groups"]  # betas come back as a tuple
    assert isinstance(s2["param_groups"][0]["betas"], tuple)
    assert s1["state"].keys() == s2["state"].keys()
    for pid in s1["state"]:
        for name, value in s1["state"][pid].items():
            assert torch.equal(value, s2["state"][pid][name]), (pid, name)
    assert sched2.state_dict() == sched.state_dict()
    assert torch.equal(gen2.get_state(), gen.get_state())
    assert counter2.state["by_id"] == {0: "a", 5: (1,)} and counter2.state["pair"] == (3, 0.1)
    assert torch.equal(counter2.state["t"], torch.arange(3.0))
    assert read_extra(tmp_path / "c")["step"] == 3


def test_global_random_states_are_restored(tmp_path):
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    save_state(tmp_path / "c", {})
    first = (random.random(), float(np.random.rand()), torch.rand(3))
    random.seed(9)
    np.random.seed(9)
    torch.manual_seed(9)
    load_state(tmp_path / "c")
    again = (random.random(), float(np.random.rand()), torch.rand(3))
    assert first[:2] == again[:2] and torch.equal(first[2], again[2])
    # rng=False on load leaves the current streams alone
    state = rng_state()
    load_state(tmp_path / "c", rng=False)
    after = torch.rand(1)
    set_rng_state(state)
    assert torch.equal(after, torch.rand(1))


def test_overwrite_is_atomic_and_leaves_no_temp(tmp_path):
    model, opt, _ = _trained()
    save_state(tmp_path / "run" / "c", {"model": model}, extra={"v": 1})
    save_state(tmp_path / "run" / "c", {"model": model}, extra={"v": 2})
    assert [p.name for p in (tmp_path / "run").iterdir()] == ["c"]
    assert sorted(p.name for p in (tmp_path / "run" / "c").iterdir()) == [
        "state.json",
        "tensors.safetensors",
    ]
    assert read_extra(tmp_path / "run" / "c") == {"v": 2}


def test_errors_name_the_problem(tmp_path):
    model, opt, _ = _trained()
    path = save_state(tmp_path / "c", {"model": model})
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_state(tmp_path / "nope", {"model": model})
    with pytest.raises(InvalidValue, match=r"states for \['opt'\]"):
        load_state(path, {"model": model, "opt": opt})
    with pytest.raises(InvalidValue, match=r"strict=False to leave \['model'\] out"):
        load_state(path, {})
    load_state(path, {}, strict=False)
    with pytest.raises(InvalidType, match="state_dict"):
        save_state(tmp_path / "d", {"x": object()})
    with pytest.raises(InvalidType, match="extra/when"):
        save_state(tmp_path / "d", extra={"when": object()})
    (tmp_path / "f").write_text("x")
    with pytest.raises(InvalidValue, match="a file"):
        load_state(tmp_path / "f")
    doc = json.loads((path / "state.json").read_text())
    (path / "state.json").write_text(json.dumps({**doc, "format": "other/1"}))
    with pytest.raises(InvalidValue, match="format 'policyprune.checkpoint/1'"):
        load_state(path, {"model": model})


def test_a_tampered_or_pickled_tensor_file_is_refused_without_running_it(tmp_path):
    import pickle

    model, _, _ = _trained()
    path = save_state(tmp_path / "c", {"model": model})

    class Boom:
        def __reduce__(self):
            return (exec, ("raise SystemExit('unpickled!')",))

    (path / "tensors.safetensors").write_bytes(pickle.dumps(Boom()))
    with pytest.raises(InvalidValue, match="SHA-256"):
        load_state(path, {"model": model})
    # even with a matching digest, the file is parsed as safetensors, never unpickled
    doc = json.loads((path / "state.json").read_text())
    import hashlib

    doc["tensors_sha256"] = hashlib.sha256((path / "tensors.safetensors").read_bytes()).hexdigest()
    (path / "state.json").write_text(json.dumps(doc))
    with pytest.raises(InvalidValue, match="readable"):
        load_state(path, {"model": model})


def test_a_save_killed_between_its_renames_is_recovered_on_load_and_resume(tmp_path):
    """A SIGKILL between ``X -> .old`` and ``.tmp -> X`` leaves no directory at X: loading (and
    ``fit(resume=True)``'s lookup) must finish the swap and read the new save, not start fresh."""
    from policyprune import atomic
    from policyprune.train import resume_path

    old_model, new_model = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    final = tmp_path / "ckpt"
    save_state(final, {"model": old_model}, extra={"step": 1})
    save_state(tmp_path / "new", {"model": new_model}, extra={"step": 2})
    token = f"{atomic._HOST}-999999999-abcdef"  # a pid no process has: a dead writer
    final.rename(atomic._temp_name(final, token, "old"))
    (tmp_path / "new").rename(atomic._temp_name(final, token, "tmp"))
    assert not final.exists()
    assert resume_path(True, final) == final  # recovered, not "no checkpoint yet"
    restored = torch.nn.Linear(2, 2)
    assert load_state(final, {"model": restored})["step"] == 2
    assert torch.equal(restored.weight, new_model.weight)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]
