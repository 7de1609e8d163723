"""Compress the observation encoder too (issue #18 item 7): width-pruned, feature-distilled,
int8 ResNet-18 of the DP-T image policy, and the whole policy against the teacher's.

After depth pruning + step distillation the ``dp-t`` preset's ResNet-18 observation encoder
(1.18 GFLOPs per 2-frame observation) is most of the compressed policy's time. On Push-T's own
frames (the vendored ``pusht_expert_train_img.zarr``; episodes split 90/10, windows of the
held-out 10 % only for evaluation) this script

1. builds the teacher encoder: the preset's random ResNet-18 trunk, with its spatial-softmax
   keypoint head and projection fitted by a linear probe of the low-dimensional state (agent
   and block pose) on cached trunk features, so its features depend on the image (with the
   head's random weights they barely do: the features' spread across frames is reported);
2. prunes it with :func:`policyprune.prune.prune_encoder_channels` at each ``--ratios`` and
   distils each pruned copy onto it with :class:`policyprune.prune.EncoderDistiller` through
   :func:`policyprune.train.fit` (standardised features, banked teacher targets);
3. exports the encoders to ONNX and quantises them with
   :func:`policyprune.deploy.quantize.quantize_onnx` (int8 static QDQ calibrated on training
   windows, int8 dynamic);
4. times, round-robin in one process at one thread (``time_interleaved``), the encoders, the
   teacher's denoiser call (x 100: the 8-layer DDPM-100 sampler, as ``quantized.py``), the
   D2 (2:8) x 4 consistency sampler (fp32, int8 dynamic) and the whole compressed policy as one
   graph (``export_policy``), and states the ratio against the target "whole policy >= 50x
   faster than the teacher's whole policy on ONNX Runtime";
5. reports the feature error of each encoder (pruned only, distilled, its ONNX int8 copies) on
   held-out frames, and an open-loop action error on held-out windows with the preset's
   **random-weight** denoisers (no trained image teacher exists in this repository): the
   encoder's share (the teacher's DDPM sampler fed the compressed encoder's features vs the
   teacher's) is read against the same sampler fed another window's observation (a random
   denoiser barely reads its conditioning); the whole compressed policy's (D2 x 4 what-if, not
   step-distilled) is given for completeness, not as quality.

Usage:
    python benchmarks/latency/encoder.py            # full: ~6 min on the 2-core VM under load
    python benchmarks/latency/encoder.py --quick    # a smoke run -> results/encoder-quick.*
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from policyprune.adapters.dpt.presets import PRESETS
from policyprune.atomic import atomic_path
from policyprune.bench import machine_info
from policyprune.bench.flops import count_flops
from policyprune.bench.latency import time_interleaved
from policyprune.bench.spec import Component
from policyprune.data import MinMaxNormalizer, ReplayBuffer, SequenceSampler, episode_split
from policyprune.deploy import export, export_onnx, ort_session
from policyprune.deploy.onnx import to_numpy_feeds
from policyprune.deploy.policy_graph import PolicyGraph, export_policy
from policyprune.deploy.quantize import calibration_feeds, quantize_onnx
from policyprune.deploy.wrap import TensorCall
from policyprune.prune import EncoderDistiller, prune_encoder_channels
from policyprune.train import fit

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
DATA = ROOT / "benchmarks/pusht/data/pusht_expert_train_img.zarr"
TARGET = 50.0  # whole policy vs the teacher's whole policy, ONNX Runtime, one thread
FEAT = 64  # image features per frame; the agent position (2) is passed through after them
PROBE_TARGETS = ("agent_x", "agent_y", "block_x", "block_y", "sin(angle)", "cos(angle)")


@dataclasses.dataclass(frozen=True)
class Budget:
    """How much of everything one run does (``--quick`` shrinks it)."""

    ratios: tuple[float, ...]
    train_windows: int
    eval_windows: int
    steps: int
    batch: int
    probe_steps: int
    rounds: int
    action_windows: int


FULL = Budget((0.75, 0.875), 512, 128, 600, 16, 1000, 20, 32)
QUICK = Budget((0.75,), 128, 32, 60, 16, 300, 3, 32)


class Clock:
    """Seconds spent per phase (the run's cost, reported)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = round(self.seconds.get(name, 0.0) + now - self._t, 2)
        self._t = now


# ---- data ------------------------------------------------------------------------------------
def load_windows(budget: Budget, seed: int) -> dict[str, Any]:
    """Training and held-out windows of 2 observation frames (+ the action horizon for the
    open-loop check): images in [-1, 1] (Diffusion Policy's image range normaliser), agent
    position min-max normalised on the training episodes; probe targets per frame."""
    buf = ReplayBuffer.load(DATA, keys=["img", "state", "action"])
    train_eps, held_eps = episode_split(buf.n_episodes, val_ratio=0.1, seed=seed)
    rows = np.concatenate(
        [np.arange(*buf.episode_slice(int(e)).indices(buf.n_frames)) for e in train_eps]
    )
    norm = MinMaxNormalizer.fit(
        {"agent_pos": buf.data["state"][rows, :2], "action": buf.data["action"][rows]}
    )
    horizon, to = 10, 2  # the dp-t preset: horizon 10, 2 observation steps

    def draw(episodes: np.ndarray, n: int, rng_seed: int) -> dict[str, Tensor]:
        s = SequenceSampler.for_policy(buf, horizon, to, 8, episodes=episodes)
        idx = np.random.default_rng(rng_seed).choice(len(s), size=min(n, len(s)), replace=False)
        w = s.batch(np.sort(idx))
        img = torch.from_numpy(w["img"][:, :to]).permute(0, 1, 4, 2, 3).float() / 127.5 - 1
        state = torch.from_numpy(w["state"][:, :to]).double()  # (B, To, 5)
        pos = torch.as_tensor(
            norm.normalize("agent_pos", w["state"][:, :to, :2]), dtype=torch.float32
        )
        probe = torch.stack(
            [state[..., 0] / 256 - 1, state[..., 1] / 256 - 1, state[..., 2] / 256 - 1,
             state[..., 3] / 256 - 1, torch.sin(state[..., 4]), torch.cos(state[..., 4])], -1,
        ).float()  # fmt: skip
        action = torch.as_tensor(norm.normalize("action", w["action"]), dtype=torch.float32)
        return {"image": img, "agent_pos": pos, "probe": probe, "action": action}

    return {
        "train": draw(train_eps, budget.train_windows, seed + 1),
        "held": draw(held_eps, max(budget.eval_windows, budget.action_windows), seed + 2),
        "episodes": {"train": len(train_eps), "held_out": len(held_eps)},
        "frames": int(buf.n_frames),
    }


def chunks(n: int, size: int) -> list[slice]:
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


# ---- the teacher encoder ---------------------------------------------------------------------
@torch.no_grad()
def trunk_features(encoder: nn.Module, image: Tensor, agent_pos: Tensor) -> tuple[Tensor, Tensor]:
    """The encoder's trunk output per frame (B * To, 512, 3, 3), captured by a hook during
    its own forward (so the crop is the encoder's), and its outputs (B, To, 66)."""
    seen: list[Tensor] = []
    hook = encoder.backbone.register_forward_hook(lambda m, i, o: seen.append(o.detach()))
    try:
        outs = [encoder(image[s], agent_pos[s]) for s in chunks(len(image), 32)]
    finally:
        hook.remove()
    return torch.cat(seen), torch.cat(outs)


def head_features(encoder: nn.Module, trunk: Tensor, batch: int) -> Tensor:
    """(B, To, 64) image features from cached trunk maps: what the encoder's forward gives."""
    return encoder.proj(encoder.pool(trunk)).reshape(batch, -1, FEAT)


def fit_probe_head(encoder: nn.Module, trunk: Tensor, probe: Tensor, held_trunk: Tensor,
                   held_probe: Tensor, steps: int, seed: int) -> dict[str, Any]:  # fmt: skip
    """Fit the encoder's keypoint head and projection (and a linear read-out, then dropped) to
    the low-dim state of each frame, on cached trunk maps: the trunk stays as it is."""
    gen = torch.Generator().manual_seed(seed)
    readout = nn.Linear(FEAT, probe.shape[-1])
    torch.nn.init.zeros_(readout.bias)
    params = [*encoder.pool.parameters(), *encoder.proj.parameters(), *readout.parameters()]
    opt = torch.optim.Adam(params, 3e-3)
    y, y_held = probe.flatten(0, 1), held_probe.flatten(0, 1)  # (B * To, 6)
    for _ in range(steps):
        i = torch.randint(0, len(trunk), (64,), generator=gen)
        loss = (readout(encoder.proj(encoder.pool(trunk[i]))) - y[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = readout(encoder.proj(encoder.pool(held_trunk)))
        r2 = 1 - (pred - y_held).pow(2).mean(0) / y_held.var(0, correction=0)
    return {
        "steps": steps,
        "held_out_r2": dict(zip(PROBE_TARGETS, [round(float(v), 3) for v in r2])),
    }


def spread(features: Tensor) -> dict[str, float]:
    """How much features vary across frames, against their size."""
    f = features.reshape(-1, features.shape[-1]).double()
    return {
        "std_across_frames": round(float(f.std(0).mean()), 5),
        "mean_abs": round(float(f.abs().mean()), 5),
    }


def feature_error(pred: Tensor, target: Tensor) -> dict[str, float]:
    """As ``EncoderDistiller.evaluate``: ``rel_mse`` (summed squared error over the target's
    summed squared deviation from its mean), ``mse``, mean per-sample ``cosine``."""
    p, t = pred.double().flatten(1), target.double().flatten(1)
    err = float((p - t).pow(2).sum())
    dev = float((t - t.mean(0)).pow(2).sum())
    cos = float(nn.functional.cosine_similarity(p, t, dim=1).mean())
    return {"rel_mse": err / dev, "mse": err / t.numel(), "cosine": cos}


# ---- ONNX --------------------------------------------------------------------------------------
def ort_features(path: Path, image: Tensor, agent_pos: Tensor) -> Tensor:
    s = ort_session(path, threads=1)
    out = [s.run(None, {"image": image[c].numpy(), "agent_pos": agent_pos[c].numpy()})[0]
           for c in chunks(len(image), 32)]  # fmt: skip
    return torch.from_numpy(np.concatenate(out))[..., :FEAT]


# ---- the open-loop action check ------------------------------------------------------------------
@torch.no_grad()
def sample(sampler: nn.Module, cond: Tensor, seed: int) -> Tensor:
    """The sampler's actions for ``cond`` from seeded initial and step noise (so two calls with
    the same seed differ only by their conditioning)."""
    g = torch.Generator().manual_seed(seed)
    b = cond.shape[0]
    noise = torch.randn(b, *sampler.action_shape, generator=g)
    shape = tuple(sampler.step_noise_shape(b))
    step = torch.randn(shape, generator=g) if sampler.needs_step_noise and all(shape) else None
    return sampler(noise, {"cond": cond}, step)  # (B, T, Da)


def action_error(a: Tensor, ref: Tensor) -> dict[str, float]:
    """RMSE (normalised action units) and error over the reference's variance across windows."""
    err = float((a - ref).double().pow(2).mean())
    var = float(ref.double().var(0, correction=0).mean())
    return {"rmse": err**0.5, "rel_mse": err / var if var > 0 else float("inf")}


# ---- main ----------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="smoke run: one ratio, few steps")
    p.add_argument("--ratios", type=float, nargs="+", help="channel ratios to prune")
    p.add_argument("--steps", type=int, help="distillation steps per ratio")
    p.add_argument("--rounds", type=int, help="timing rounds")
    p.add_argument("--threads", type=int, default=1, help="torch threads for the training")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=HERE / "results")
    a = p.parse_args(argv)
    budget = QUICK if a.quick else FULL
    budget = dataclasses.replace(
        budget,
        ratios=tuple(a.ratios) if a.ratios else budget.ratios,
        steps=a.steps if a.steps is not None else budget.steps,
        rounds=a.rounds if a.rounds is not None else budget.rounds,
    )
    torch.set_num_threads(a.threads)
    command = "python benchmarks/latency/encoder.py " + " ".join(
        map(shlex.quote, sys.argv[1:] if argv is None else argv)
    )
    started, load0 = dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), os.getloadavg()
    clock = Clock()
    torch.manual_seed(a.seed)

    # -- data and the teacher ---------------------------------------------------------------
    data = load_windows(budget, a.seed)
    tr, held = data["train"], data["held"]
    ev = slice(0, budget.eval_windows)
    clock.lap("data")
    spec = PRESETS["dp-t"](seed=a.seed)  # 8L x 100 DDPM denoiser + ResNet-18 encoder, random
    teacher = spec.encoders[0].graph.module  # the preset's own PushTObsEncoder (trained below)
    teacher.eval()
    trunk, _ = trunk_features(teacher, tr["image"], tr["agent_pos"])
    held_trunk, held_out = trunk_features(teacher, held["image"][ev], held["agent_pos"][ev])
    random_head = spread(held_out[..., :FEAT])
    clock.lap("teacher trunk features")
    probe = fit_probe_head(teacher, trunk, tr["probe"], held_trunk, held["probe"][ev],
                           budget.probe_steps, a.seed)  # fmt: skip
    teacher.eval()
    with torch.no_grad():
        targets = head_features(teacher, trunk, len(tr["image"]))  # (N, To, 64)
        held_targets = head_features(teacher, held_trunk, budget.eval_windows)
        check = teacher(tr["image"][:4], tr["agent_pos"][:4])[..., :FEAT]
    assert torch.allclose(check, targets[:4], atol=1e-5), "cached trunk != the encoder's forward"
    probe["features"] = spread(held_targets)
    clock.lap("probe head")

    example = (tr["image"][:1], tr["agent_pos"][:1])
    flops0 = count_flops(teacher, *example).flops
    bank = [{"inputs": (tr["image"][c], tr["agent_pos"][c]), "target": targets[c]}
            for c in chunks(len(tr["image"]), budget.batch)]  # fmt: skip
    held_batches = [{"inputs": (held["image"][ev][c], held["agent_pos"][ev][c]), "target": held_targets[c]}
                    for c in chunks(budget.eval_windows, 32)]  # fmt: skip

    # -- prune + distil each ratio ------------------------------------------------------------
    encoders: dict[str, dict[str, Any]] = {}
    students: dict[str, nn.Module] = {}
    for ratio in budget.ratios:
        key = f"r{ratio:g}"
        t0 = time.perf_counter()
        student, report = prune_encoder_channels(teacher, example, ratio)
        prune_s = time.perf_counter() - t0
        d = EncoderDistiller(teacher, student, features=lambda out: out[..., :FEAT])
        d.standardize_from(bank)
        pruned_only = d.evaluate(held_batches)
        opt = torch.optim.AdamW(student.parameters(), 3e-3, weight_decay=0.0)
        t0 = time.perf_counter()
        losses = fit(student, d.loss, bank, opt, budget.steps, state={"distiller": d},
                     progress=False, label=f"distil {key}")  # fmt: skip
        train_s = time.perf_counter() - t0
        student.eval()
        distilled = d.evaluate(held_batches)
        students[key] = student
        encoders[key] = {
            "ratio": ratio,
            "params": report.params_after,
            "gflops": count_flops(student, *example).flops / 1e9,
            "prune": {**report.to_json(), "seconds": round(prune_s, 2)},
            "distill": {
                "steps": budget.steps,
                "batch_windows": budget.batch,
                "bank_windows": len(tr["image"]),
                "lr": 3e-3,
                "standardized": True,
                "seconds": round(train_s, 1),
                "loss_first": losses[0],
                "loss_last": losses[-1],
            },  # fmt: skip
            "feature_error": {"pruned_only": pruned_only, "distilled": distilled},
        }
        clock.lap(f"prune + distil {key}")

    # -- ONNX: encoders, samplers, the whole compressed policy -----------------------------------
    rows: dict[str, dict[str, Any]] = {}
    calls: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="pp-encoder-") as tmp:
        w = Path(tmp)
        enc_inputs = {"image": example[0], "agent_pos": example[1]}
        feeds = to_numpy_feeds(enc_inputs)
        g = torch.Generator().manual_seed(a.seed)
        calib_idx = torch.randperm(len(tr["image"]), generator=g)[:64]
        calib = {
            "image": tr["image"][calib_idx].numpy(),
            "agent_pos": tr["agent_pos"][calib_idx].numpy(),
        }
        graphs = {"teacher": TensorCall(teacher, enc_inputs, ("cond",))}
        graphs.update({k: TensorCall(s, enc_inputs, ("cond",)) for k, s in students.items()})
        for key, graph in graphs.items():
            src = w / f"enc-{key}.onnx"
            export_onnx(graph, src)
            paths = {"fp32": src}
            for prec in ("int8-static",) if key == "teacher" else ("int8-static", "int8-dynamic"):
                cal = calibration_feeds(src, calib) if prec == "int8-static" else None
                r = quantize_onnx(src, w / f"enc-{key}-{prec}.onnx", prec, calibration=cal)
                paths[prec] = r.path
                rows[f"enc-{key}-{prec}"] = {
                    "bytes": r.size_bytes,
                    "rel_err_random_feeds": r.rel_err,
                }
            for prec, path in paths.items():
                name = f"enc-{key}-{prec}"
                rows.setdefault(name, {"bytes": path.stat().st_size})
                got = ort_features(path, held["image"][ev], held["agent_pos"][ev])
                rows[name]["feature_error"] = feature_error(got, held_targets)
                s = ort_session(path, threads=1)
                calls[name] = lambda s=s: s.run(None, feeds)
        clock.lap("export + quantise encoders")

        den = spec.denoiser().graph
        export_onnx(den, w / "teacher-call.onnx")
        s_call = ort_session(w / "teacher-call.onnx", threads=1)
        f_call = to_numpy_feeds(den.example_inputs(batch=1))
        calls["teacher-call-fp32"] = lambda: s_call.run(None, f_call)
        d2 = spec.pruned("2:8").with_sampler("consistency", 4)
        export(d2.sampler, w / "d2.onnx", cond=d2.condition(), parity_draws=2)
        d2_feeds = to_numpy_feeds(d2.sampler_graph().example_inputs(batch=1))
        q = quantize_onnx(w / "d2.onnx", w / "d2-int8.onnx", "int8-dynamic")
        rows["d2x4-int8-dynamic"] = {"bytes": q.size_bytes, "rel_err_random_feeds": q.rel_err}
        rows["d2x4-fp32"] = {"bytes": (w / "d2.onnx").stat().st_size}
        for prec, path in (("fp32", w / "d2.onnx"), ("int8-dynamic", q.path)):
            s = ort_session(path, threads=1)
            calls[f"d2x4-{prec}"] = lambda s=s: s.run(None, d2_feeds)
        # the whole compressed policy (observations -> action) as one graph, for the smallest
        # encoder: the sum of parts above is checked against it
        small_key = list(students)[-1]
        whole_spec = dataclasses.replace(
            d2, encoders=[Component.from_module("observation encoder", students[small_key],
                                                enc_inputs, output_names=("cond",))],
        )  # fmt: skip
        whole = export_policy(PolicyGraph.from_spec(whole_spec), w / "whole.onnx", parity_draws=2)
        pg_feeds = to_numpy_feeds(PolicyGraph.from_spec(whole_spec).example_inputs(batch=1))
        # int8 on the matrix products only: ORT's ConvInteger is slower than its fp32 conv here
        qw = quantize_onnx(w / "whole.onnx", w / "whole-int8.onnx", "int8-dynamic",
                           op_types=["MatMul", "Gemm"])  # fmt: skip
        for prec, path in (("fp32", w / "whole.onnx"), ("int8-dynamic-matmul", qw.path)):
            s = ort_session(path, threads=1)
            calls[f"whole-{small_key}-{prec}"] = lambda s=s: s.run(None, pg_feeds)
        rows[f"whole-{small_key}-fp32"] = {"bytes": (w / "whole.onnx").stat().st_size,
                                           "parity_max_abs_err": whole.parity.max_abs_err}  # fmt: skip
        rows[f"whole-{small_key}-int8-dynamic-matmul"] = {"bytes": qw.size_bytes,
                                                          "rel_err_random_feeds": qw.rel_err}  # fmt: skip
        clock.lap("export samplers + whole policy")
        times = time_interleaved(calls, rounds=budget.rounds, per_round=5, warmup=3)
        clock.lap("timing")
    med = {k: float(np.median(v) * 1e3) for k, v in times.items()}
    best = {k: float(np.min(v) * 1e3) for k, v in times.items()}
    for k in calls:
        rows.setdefault(k, {}).update(median_ms=med[k], min_ms=best[k])

    # -- whole-policy latency vs the target --------------------------------------------------
    t_enc, t_enc_best = med["enc-teacher-fp32"], best["enc-teacher-fp32"]
    teacher_ms = t_enc + 100 * med["teacher-call-fp32"]
    teacher_best = t_enc_best + 100 * best["teacher-call-fp32"]
    policy_rows: dict[str, dict[str, Any]] = {
        "teacher (ResNet-18 fp32 + 8L x 100 DDPM fp32)": {
            "median_ms": teacher_ms,
            "min_ms": teacher_best,
            "parts": "enc-teacher-fp32 + 100 x teacher-call-fp32",
        },  # fmt: skip
        "teacher sampler alone (8L x 100)": {
            "median_ms": 100 * med["teacher-call-fp32"],
            "min_ms": 100 * best["teacher-call-fp32"],
            "parts": "100 x teacher-call-fp32",
        },  # fmt: skip
    }
    for key in students:
        for e_prec in ("fp32", "int8-static"):
            for s_prec in ("fp32", "int8-dynamic"):
                e, s = f"enc-{key}-{e_prec}", f"d2x4-{s_prec}"
                policy_rows[f"{key} encoder {e_prec} + D2 x 4 {s_prec}"] = {
                    "median_ms": med[e] + med[s], "min_ms": best[e] + best[s], "parts": f"{e} + {s}",
                }  # fmt: skip
    for prec in ("fp32", "int8-dynamic-matmul"):
        k = f"whole-{small_key}-{prec}"
        policy_rows[f"one graph: {small_key} encoder + D2 x 4, {prec}"] = {
            "median_ms": med[k], "min_ms": best[k], "parts": k,
        }  # fmt: skip
    for r in policy_rows.values():
        r["speedup_vs_teacher_median"] = teacher_ms / r["median_ms"]
        r["speedup_vs_teacher_best"] = teacher_best / r["min_ms"]
    compressed = {k: v for k, v in policy_rows.items() if not k.startswith("teacher")}
    best_name = max(compressed, key=lambda k: compressed[k]["speedup_vs_teacher_median"])
    best_ratio = compressed[best_name]["speedup_vs_teacher_median"]
    fp32_rows = {k: v for k, v in compressed.items() if "int8" not in k}
    fp32_name = max(fp32_rows, key=lambda k: fp32_rows[k]["speedup_vs_teacher_median"])

    # -- open-loop action error (random-weight denoisers) ------------------------------------
    n_act = budget.action_windows
    img, pos = held["image"][:n_act], held["agent_pos"][:n_act]
    with torch.no_grad():
        cond_t = torch.cat([teacher(img[c], pos[c]) for c in chunks(n_act, 32)])
        conds = {
            k: torch.cat([s(img[c], pos[c]) for c in chunks(n_act, 32)])
            for k, s in students.items()
        }
    a_t = sample(spec.sampler, cond_t, seed=1)
    # how far the denoiser moves when the observation is another window's altogether: the
    # scale the encoder's share is read against (a random denoiser barely reads its input)
    other = torch.roll(cond_t, shifts=n_act // 2, dims=0)
    actions: dict[str, Any] = {
        "windows": n_act,
        "teacher vs itself, other noise (the sampler's own spread)": action_error(sample(spec.sampler, cond_t, seed=2), a_t),
        "teacher sampler, another window's observation (its sensitivity to the observation)": action_error(sample(spec.sampler, other, seed=1), a_t),
        "D2 x 4 sampler, teacher encoder": action_error(sample(d2.sampler, cond_t, seed=1), a_t),
    }  # fmt: skip
    for key, cond in conds.items():
        actions[f"teacher sampler, {key} encoder (the encoder's share)"] = action_error(
            sample(spec.sampler, cond, seed=1), a_t
        )
        actions[f"D2 x 4 sampler, {key} encoder (the whole compressed policy)"] = action_error(
            sample(d2.sampler, cond, seed=1), a_t
        )
    actions["demonstrated actions vs teacher (random weights: no skill)"] = action_error(
        held["action"][:n_act], a_t
    )
    # squared error as a share of the other-window row's: for a denoiser that responds about
    # linearly to small changes of its conditioning this is what survives random weights
    ref = actions[
        "teacher sampler, another window's observation (its sensitivity to the observation)"
    ]
    for name, e in actions.items():
        if isinstance(e, dict) and ("encoder's share" in name or e is ref) and ref["rmse"]:
            e["vs_other_window_sq"] = e["rmse"] ** 2 / ref["rmse"] ** 2
    clock.lap("open-loop actions")

    # -- write ----------------------------------------------------------------------------------
    total = round(sum(clock.seconds.values()), 1)
    data_out = {
        "command": command,
        "quick": bool(a.quick),
        "started": started,
        "finished": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "load_avg_1m": {"start": load0[0], "end": os.getloadavg()[0]},
        "machine": machine_info(threads=1),
        "budget": dataclasses.asdict(budget),
        "train_threads": a.threads,
        "data": {
            "store": str(DATA.relative_to(ROOT)),
            **data["episodes"],
            "frames": data["frames"],
            "split": f"episode_split(val_ratio=0.1, seed={a.seed})",
        },  # fmt: skip
        "teacher": {
            "encoder": "dp-t preset PushTObsEncoder: ResNet-18 trunk (random weights) + spatial "
            "softmax (32 keypoints) + linear 64, GroupNorm(C // 16, C)",
            "params": sum(p.numel() for p in teacher.parameters()),
            "gflops": flops0 / 1e9,
            "head_random_features": random_head,
            "probe_head": probe,
            "denoiser": "dp-t preset: 8 layers x 256, DDPM 100 steps, random weights",
        },
        "encoders": encoders,
        "onnx": rows,
        "policy": policy_rows,
        "target": {
            "speedup": TARGET,
            "best": best_name,
            "best_speedup_median": best_ratio,
            "met": best_ratio >= TARGET,
            "best_fp32": fp32_name,
            "best_fp32_speedup_median": fp32_rows[fp32_name]["speedup_vs_teacher_median"],
        },  # fmt: skip
        "actions": actions,
        "cost_seconds": {**clock.seconds, "total": total},
    }
    md = render(data_out)
    a.out.mkdir(parents=True, exist_ok=True)
    stem = "encoder-quick" if a.quick else "encoder"
    for name, text in ((f"{stem}.json", json.dumps(data_out, indent=2)), (f"{stem}.md", md)):
        with atomic_path(a.out / name) as tmp:
            Path(tmp).write_text(text)
    print(md)
    return 0


def render(r: dict[str, Any]) -> str:
    """The Markdown report."""
    t = r["teacher"]
    quick = " (**quick run**: a smoke test, small budget)" if r["quick"] else ""
    lines = [
        f"# Compressed observation encoder and whole DP-T image policy{quick}",
        "",
        f"- **command**: `{r['command']}`",
        f"- **measured (UTC)**: {r['started']} to {r['finished']}; load average (1 min) "
        f"{r['load_avg_1m']['start']:.2f} / {r['load_avg_1m']['end']:.2f}; "
        f"{r['machine'].get('processor')}, ONNX Runtime CPU, **one thread**, batch 1, timed "
        "round-robin in one process (read the ratios on a shared machine)",
        f"- **data**: {r['data']['store']}: {r['data']['train']} training / "
        f"{r['data']['held_out']} held-out episodes ({r['data']['split']}); features and "
        "actions are measured on held-out windows only",
        f"- **teacher encoder**: {t['encoder']}; {t['params'] / 1e6:.2f} M params, "
        f"{t['gflops']:.3f} GFLOPs per 2-frame observation. With the head's random weights its "
        f"features barely depend on the frame (std across held-out frames "
        f"{t['head_random_features']['std_across_frames']:.4f} vs mean |f| "
        f"{t['head_random_features']['mean_abs']:.4f}), so the keypoint head and projection "
        f"were fitted by a linear probe of the state ({t['probe_head']['steps']} steps on cached "
        f"trunk maps; held-out R^2 "
        + ", ".join(f"{k} {v:.2f}" for k, v in t["probe_head"]["held_out_r2"].items())
        + f"): features std {t['probe_head']['features']['std_across_frames']:.4f} vs mean "
        f"|f| {t['probe_head']['features']['mean_abs']:.4f}. A stand-in for a trained encoder "
        "(the trunk stays random), not Diffusion Policy's end-to-end training.",
        f"- **denoisers**: {t['denoiser']}; the D2 x 4 sampler is the preset's what-if (2:8 "
        "SVD selection, consistency sampler), not step-distilled: latency is real, its actions "
        "are not a quality number",
        "",
        "## Encoders (held-out feature error: squared error / the teacher features' variance; "
        "0 exact, 1 = predicting their mean)",
        "",
        "| encoder | params | GFLOPs | ms (median) | ms (best) | vs teacher fp32 | rel feature err | cosine |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    o = r["onnx"]
    tm = o["enc-teacher-fp32"]["median_ms"]
    for key in ["teacher", *r["encoders"]]:
        e = r["encoders"].get(key)
        params = t["params"] if e is None else e["params"]
        gf = t["gflops"] if e is None else e["gflops"]
        if e is not None:
            po = e["feature_error"]["pruned_only"]
            lines.append(
                f"| {key} pruned only (torch) | {params / 1e6:.3f} M | {gf:.3f} | | | | "
                f"{po['rel_mse']:.3f} | {po['cosine']:.3f} |"
            )
        precs = ("fp32", "int8-static") if e is None else ("fp32", "int8-static", "int8-dynamic")
        for prec in precs:
            row = o[f"enc-{key}-{prec}"]
            fe = row["feature_error"]
            label = f"{key} {prec}" + ("" if e is None else " (distilled)")
            lines.append(
                f"| {label} | {params / 1e6:.3f} M | {gf:.3f} | {row['median_ms']:.3f} | "
                f"{row['min_ms']:.3f} | {tm / row['median_ms']:.1f}x | {fe['rel_mse']:.3f} | "
                f"{fe['cosine']:.3f} |"
            )
    lines += ["", "Pruning and distillation:", ""]
    for key, e in r["encoders"].items():
        pr, di = e["prune"], e["distill"]
        widths = sorted({v[1] for v in pr["channels"].values()})
        lines.append(
            f"- **{key}**: {pr['ratio']:.3f} of every conv's channels removed (kept widths "
            f"{widths}; every GroupNorm keeps its groups), params {pr['params_before'] / 1e6:.2f} M "
            f"-> {pr['params_after'] / 1e6:.3f} M ({pr['param_fraction']:.3f}); left alone: "
            + "; ".join(f"{k} ({v})" for k, v in pr["skipped"].items())
            + f"; distilled {di['steps']} steps x {di['batch_windows']} windows (bank "
            f"{di['bank_windows']} training windows, standardised features, AdamW "
            f"{di['lr']:g}): {di['seconds']:.0f} s at {r['train_threads']} torch thread(s)"
        )
    lines += [
        "",
        "## Whole policy (observations -> action), ONNX Runtime, one thread",
        "",
        f"| policy | ms (median) | ms (best) | vs teacher (median) | vs teacher (best) | >= {TARGET:.0f}x |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for name, p in r["policy"].items():
        ok = "" if name.startswith("teacher") else (
            "yes" if p["speedup_vs_teacher_median"] >= TARGET else "no")  # fmt: skip
        lines.append(
            f"| {name} | {p['median_ms']:.3f} | {p['min_ms']:.3f} | "
            f"{p['speedup_vs_teacher_median']:.1f}x | {p['speedup_vs_teacher_best']:.1f}x | {ok} |"
        )
    tg = r["target"]
    status = "**met**" if tg["met"] else "**missed**"
    lines += [
        "",
        f"Target whole policy >= {tg['speedup']:.0f}x faster than the teacher's whole policy on "
        f"ONNX Runtime (median): {status}, best {tg['best_speedup_median']:.1f}x ({tg['best']}); "
        f"without int8 anywhere {tg['best_fp32_speedup_median']:.1f}x ({tg['best_fp32']}).",
        'Rows "A + B" add the medians of separately timed graphs (the teacher\'s 100 denoiser '
        'calls as 100 x one call, as in quantized.md); "one graph" rows are the whole policy '
        "exported by export_policy and timed as one ONNX Runtime call.",
        "",
        f"## Open-loop actions on {r['actions']['windows']} held-out windows (**random-weight "
        "denoisers**: only the encoder's share is meaningful)",
        "",
        "Same initial and step noise for every row except the first; normalised action units "
        "([-1, 1]); rel = squared error / the teacher's action variance across windows. Read the "
        "encoder's share against the second row (the same sampler given another window's "
        "observation): a random denoiser reacts little to its observation, so absolute action "
        "errors here say nothing about a trained policy; the last column is the encoder rows' "
        "squared error over that row's.",
        "",
        "| compared with the teacher policy | RMSE | rel | vs another window (squared) |",
        "|---|---:|---:|---:|",
    ]
    for name, e in r["actions"].items():
        if name == "windows":
            continue
        share = e.get("vs_other_window_sq")
        shown = "" if share is None else f"{share:.3f}"
        lines.append(f"| {name} | {e['rmse']:.4f} | {e['rel_mse']:.3f} | {shown} |")
    cost = r["cost_seconds"]
    lines += [
        "",
        f"Cost of this run: {cost['total']:.0f} s (" + ", ".join(
            f"{k} {v:.0f} s" for k, v in cost.items() if k != "total") + ").",
    ]  # fmt: skip
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
