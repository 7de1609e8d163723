"""SIGKILL during alternating saves of two pruned models into one directory (issue #17 item 1).

A server process imports torch once and builds both models; for every round it forks a worker
that saves A, B, A, B, ... into the same directory until it is SIGKILLed. Half the rounds kill at a
random moment (wall clock: the test kills the worker); the other half kill deterministically at the
k-th filesystem call of the saves (the worker kills itself just before ``os.open``/``os.fsync``/
``os.replace``/``os.mkdir`` number k, k drawn over two saves), so that kills inside a save do not
depend on how fast the machine is. After each kill: ``load_pruned`` returns exactly A or exactly B (weights and ``kept``
together, never mixed), and after the next save nothing but the directory is left beside it.

``POLICYPRUNE_KILLS`` sets the number of kills (default 30; the issue's 100 with
``POLICYPRUNE_KILLS=100``).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import policyprune as pp
from conftest import tiny_dpt

KILLS = int(os.environ.get("POLICYPRUNE_KILLS", "30"))
TESTS = Path(__file__).resolve().parent

SERVER = r"""
import os, sys
os.environ["OMP_NUM_THREADS"] = "1"
sys.path.insert(0, sys.argv[2])
import torch
torch.set_num_threads(1)
import policyprune as pp
from conftest import tiny_dpt

def model(seed, keep):
    m = tiny_dpt(4, seed=seed)
    r = pp.PruneResult(adapter="dpt", scheme="1:2", kept={"decoder": keep},
                       original_depth={"decoder": 4})
    return pp.apply_prune(m, r), r

pair = [model(1, [0, 2]), model(2, [1, 3])]
target = sys.argv[1]
print("ready", flush=True)
def die_at(k):
    # SIGKILL this process just before its k-th filesystem call (a deterministic point in a save)
    count = [0]
    for name in ("open", "fsync", "replace", "mkdir"):
        real = getattr(os, name)
        def call(*args, _real=real, **kwargs):
            count[0] += 1
            if count[0] == k:
                os.kill(os.getpid(), 9)
            return _real(*args, **kwargs)
        setattr(os, name, call)

for line in sys.stdin:
    first, k = map(int, line.split())
    pid = os.fork()
    if pid == 0:  # the worker: save A, B, A, ... (or B, A, ...) until killed
        i = first
        if k:
            die_at(k)
        while True:
            pp.save_pruned(*pair[i % 2], target)
            i += 1
    print(pid, flush=True)
    os.waitpid(pid, 0)  # reap it once the test has killed it
    print("reaped", flush=True)
"""


def expected(seed: int, keep: list[int]) -> tuple[dict[str, torch.Tensor], dict]:
    m = tiny_dpt(4, seed=seed)
    r = pp.PruneResult(
        adapter="dpt", scheme="1:2", kept={"decoder": keep}, original_depth={"decoder": 4}
    )
    return pp.apply_prune(m, r).state_dict(), r.kept


@pytest.mark.slow
def test_random_sigkills_leave_old_or_new_never_mixed(tmp_path):
    target = tmp_path / "pruned"
    saves = [expected(1, [0, 2]), expected(2, [1, 3])]
    server = subprocess.Popen(
        [sys.executable, "-c", SERVER, str(target), str(TESTS)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    rng = random.Random(0)
    seen, interrupted = [0, 0], 0
    try:
        assert server.stdout.readline().strip() == "ready"
        for kill in range(KILLS):
            # even rounds: the worker dies at its k-th filesystem call (a save has ~13, so k
            # lands anywhere in the second or third save); odd rounds: the test kills it at a
            # random moment. Round 0 lets the first save complete so there is an old one.
            timed = kill % 2 == 1
            k = 0 if timed else rng.randint(14, 40)
            server.stdin.write(f"{(kill // 2) % 2} {k}\n")  # which of the two it saves first
            server.stdin.flush()
            worker = int(server.stdout.readline())
            if timed:
                time.sleep(rng.uniform(0.0, 0.6))  # a save takes ~0.02-0.2 s
                os.kill(worker, signal.SIGKILL)
            assert server.stdout.readline().strip() == "reaped"
            # counted on the deterministic rounds only, so the check does not depend on speed
            interrupted += not timed and any(p.name != "pruned" for p in tmp_path.iterdir())

            loaded, result = pp.load_pruned(tiny_dpt(4, seed=99), target)
            state = loaded.state_dict()
            which = [
                i
                for i, (want, kept) in enumerate(saves)
                if result.kept == kept and all(torch.equal(state[k], v) for k, v in want.items())
            ]
            assert len(which) == 1, f"kill {kill}: the directory holds neither save completely"
            seen[which[0]] += 1
            # the next save leaves nothing behind (the load above already removed the leftovers)
            model, res = pp.load_pruned(tiny_dpt(4, seed=99), target)
            pp.save_pruned(model, res, target)
            assert sorted(p.name for p in tmp_path.iterdir()) == ["pruned"], f"kill {kill}"
            assert sorted(p.name for p in target.iterdir()) == ["model.safetensors", "prune.json"]
    finally:
        server.stdin.close()
        server.kill()
        server.wait()
    # shown with -s
    print(f"{KILLS} kills: A {seen[0]}, B {seen[1]}, {interrupted} filesystem-call kills in a save")
    assert sum(seen) == KILLS
    assert min(seen) > 0, f"all kills found the same save ({seen}): the kills were not random"
    # the deterministic kills before a save's final os.replace leave its temporary behind
    assert interrupted > KILLS // 6, f"only {interrupted} kills hit a save in progress"
