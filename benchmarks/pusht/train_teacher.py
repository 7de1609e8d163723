"""Train the DP-T low-dim Push-T teacher on CPU (resumable).

Recipe (Diffusion Policy's ``train_diffusion_transformer_lowdim_pusht_workspace`` unless noted):
DDPM epsilon loss, 100 steps, squaredcos_cap_v2; AdamW (betas 0.9/0.95, weight decay 0.1 on
matrices) with linear warmup + cosine decay; EMA with power-0.75 warmup (max 0.9999) whose
weights are the ones evaluated; horizon 16, 2 observation steps, 8 action steps; windows padded
as upstream; 2 % validation episodes. CPU deviations, on purpose: width 64 (upstream 256),
attention dropout 0 (upstream 0.01), 24000 steps at batch 128 and lr 1e-3 on both cores
(upstream: 1e-4 at batch 256 for 8000 epochs), all 200 training episodes (upstream caps the
human set at 90).

Files in ``--out``: ``config.json`` + ``model.safetensors`` (EMA weights + normaliser, what
everything downstream loads), ``train_state/`` (raw weights, EMA, optimizer, data position,
random states, step: a :mod:`policyprune.checkpoint` directory; a rerun resumes from it, and a
``train_state.safetensors`` of older runs is converted once), ``log.jsonl``. Each is written
atomically. The steps run through :func:`policyprune.train.fit`.

Example:
    python -m benchmarks.pusht.train_teacher --out benchmarks/pusht/runs/full/teacher \\
        --eval-every 4000 --max-minutes 60
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich import get_console

from policyprune.bench.latency import torch_threads
from policyprune.checkpoint import save_state
from policyprune.data import MinMaxNormalizer, SequenceSampler, episode_split
from policyprune.train import BatchStream, fit

from .obs import load_lowdim
from .policy import (
    ModelConfig,
    ema_decay,
    ema_update,
    load_checkpoint,
    save_checkpoint,
)

DEFAULT_DATA = Path(__file__).resolve().parent / "data" / "pusht_expert_train.zarr"  # vendored


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of the teacher (see the module docstring for the deviations)."""

    steps: int = 24000
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.1
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_steps: int = 300
    ema_power: float = 0.75
    val_ratio: float = 0.02
    max_train_episodes: int | None = None
    seed: int = 42
    checkpoint_every: int = 250
    eval_every: int = 0  # rollout check every N steps (0: off)
    eval_states: int = 10
    eval_nfe: int = 10
    #: intra-op threads while training: the teacher trains alone, before the sweep's workers
    threads: int = 2

    def lr_at(self, step: int) -> float:
        """Linear warmup then cosine to 0 (diffusers' ``cosine`` schedule)."""
        if step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        p = (step - self.warmup_steps) / max(1, self.steps - self.warmup_steps)
        return self.lr * 0.5 * (1.0 + math.cos(math.pi * min(p, 1.0)))


@dataclass
class Data:
    """Normalised training / validation windows."""

    normalizer: MinMaxNormalizer
    train: SequenceSampler
    val: SequenceSampler | None
    n_obs_steps: int

    def __len__(self) -> int:
        """Training windows (what :func:`policyprune.distill.bank.build_bank` iterates)."""
        return len(self.train)

    def batch(self, index: np.ndarray, split: str = "train") -> dict[str, Any]:
        """``{"action": (B, T, 2), "cond": {"cond": (B, To, 20)}}`` tensors."""
        sampler = self.train if split == "train" else self.val
        b = sampler.batch(index)
        return {
            "action": torch.from_numpy(b["action"]),
            "cond": {"cond": torch.from_numpy(b["obs"][:, : self.n_obs_steps])},
        }


def make_data(
    path: str | os.PathLike,
    model_cfg: ModelConfig,
    cfg: TrainConfig,
    normalizer: MinMaxNormalizer | None = None,
) -> Data:
    """Load, split by episode, fit the normaliser on the training episodes (unless given, e.g.
    the teacher's), cut windows."""
    buf = load_lowdim(path)
    train_eps, val_eps = episode_split(
        buf.n_episodes, cfg.val_ratio, cfg.seed, cfg.max_train_episodes
    )
    if normalizer is None:
        train_frames = buf.frames(train_eps)
        normalizer = MinMaxNormalizer.fit(
            {"obs": train_frames["obs"], "action": train_frames["action"]}
        )
    norm = buf.with_data(
        {k: normalizer.normalize(k, buf.data[k]).astype(np.float32) for k in ("obs", "action")}
    )
    kw = dict(
        horizon=model_cfg.horizon,
        n_obs_steps=model_cfg.n_obs_steps,
        n_action_steps=model_cfg.n_action_steps,
    )
    train = SequenceSampler.for_policy(norm, episodes=train_eps, **kw)
    val = SequenceSampler.for_policy(norm, episodes=val_eps, **kw) if len(val_eps) else None
    return Data(normalizer, train, val, model_cfg.n_obs_steps)


def diffusion_loss(
    model: torch.nn.Module, schedule: Any, batch: dict[str, Any], generator: torch.Generator
) -> torch.Tensor:
    """Epsilon-prediction MSE at uniformly drawn timesteps."""
    x0, cond = batch["action"], batch["cond"]["cond"]
    noise = torch.randn(x0.shape, generator=generator)
    t = torch.randint(0, schedule.num_train_timesteps, (x0.shape[0],), generator=generator)
    x_t = schedule.add_noise(x0, noise, t + 1)  # position t + 1 is timestep t
    return torch.nn.functional.mse_loss(model(x_t, t, cond), noise)


# ---- train state (resume) ---------------------------------------------------------------------
class StepBatches:
    """The teacher's batch stream: batch ``i`` holds the windows drawn by
    ``default_rng([seed, i])``, so it depends on the step alone (an iterator whose state is the
    step: a resumed run draws what an uninterrupted one would)."""

    def __init__(self, data: Data, batch_size: int, seed: int, step: int = 0) -> None:
        self.data, self.batch_size, self.seed, self.step = data, batch_size, seed, step

    def __iter__(self) -> StepBatches:
        return self

    def __next__(self) -> dict[str, Any]:
        rng = np.random.default_rng([self.seed, self.step])
        self.step += 1
        return self.data.batch(rng.integers(0, len(self.data.train), self.batch_size))

    def state_dict(self) -> dict[str, int]:
        return {"step": self.step}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.step = int(state["step"])


def _load_legacy_state(path: Path, model, ema, opt) -> int:
    """Read a ``train_state.safetensors`` written before the teacher used
    :mod:`policyprune.checkpoint` (model, EMA, optimizer, step); returns the step."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        md = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    ema.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
    om = json.loads(md["optimizer"])
    state = {
        int(pid): {n: tensors[f"opt.{pid}.{n}"] for n in names}
        for pid, names in om["state"].items()
    }
    groups = [
        {k: tuple(v) if k == "betas" else v for k, v in g.items()} for g in om["param_groups"]
    ]
    opt.load_state_dict({"state": state, "param_groups": groups})
    return int(md["step"])


# ---- the loop -------------------------------------------------------------------------------------
def quick_eval(
    ema: torch.nn.Module,
    data: Data,
    model_cfg: ModelConfig,
    n_states: int,
    nfe: int,
    states_path: Path | None = None,
) -> dict[str, Any]:
    """DDIM-``nfe`` rollouts of the EMA model on the first ``n_states`` test states."""
    from policyprune import get_adapter
    from policyprune.sampling import DDIMSampler

    from .env_runner import load_eval_states, run_policy
    from .policy import ChunkPolicy

    states = load_eval_states(states_path or DEFAULT_DATA.parent / "pusht_eval_states.json")
    model = copy.deepcopy(ema).eval()
    sampler = DDIMSampler(model, get_adapter(model), model_cfg.schedule(), nfe)
    pol = ChunkPolicy(sampler, data.normalizer, model_cfg.n_obs_steps, model_cfg.n_action_steps)
    r = run_policy(
        pol,
        states[:n_states],
        n_obs_steps=model_cfg.n_obs_steps,
        n_action_steps=model_cfg.n_action_steps,
        progress=False,
    )
    return {
        "eval_mean_score": r.mean,
        "eval_success": float(r.success.mean()),
        "eval_states": n_states,
        "eval_nfe": nfe,
    }


def train(
    data_path: str | os.PathLike,
    out: str | os.PathLike,
    model_cfg: ModelConfig,
    cfg: TrainConfig,
    *,
    max_minutes: float | None = None,
    progress: bool = True,
    states_path: Path | None = None,
) -> dict[str, Any]:
    """Train (or resume) the teacher into ``out``; returns the final ``config.json`` content.

    Stops early, with everything saved, once the wall time summed over all invocations passes
    ``max_minutes`` (a rerun then returns at once; raise the cap to continue). Runs on
    ``cfg.threads`` intra-op threads and restores the caller's setting afterwards.
    """
    with torch_threads(cfg.threads):
        return _train(data_path, out, model_cfg, cfg, max_minutes, progress, states_path)


def _train(
    data_path: str | os.PathLike,
    out: str | os.PathLike,
    model_cfg: ModelConfig,
    cfg: TrainConfig,
    max_minutes: float | None,
    progress: bool,
    states_path: Path | None,
) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    state_dir, log_path = out / "train_state", out / "log.jsonl"
    legacy_path = out / "train_state.safetensors"  # before policyprune.checkpoint
    if (out / "config.json").is_file():
        saved = json.loads((out / "config.json").read_text())["model"]
        if saved != model_cfg.to_dict():
            raise ValueError(
                f"{out}: holds a teacher with model config {saved}, not {model_cfg.to_dict()}; "
                "use another --out / --run folder"
            )
    data = make_data(data_path, model_cfg, cfg)
    torch.manual_seed(cfg.seed)
    model = model_cfg.build().train()
    ema = copy.deepcopy(model).eval().requires_grad_(False)
    opt = model.configure_optimizers(cfg.lr, cfg.weight_decay, cfg.betas)
    batches = BatchStream(StepBatches(data, cfg.batch_size, cfg.seed))
    objects = {"model": model, "ema": ema, "optimizer": opt, "data": batches}
    before = 0.0
    if not state_dir.exists() and legacy_path.exists():  # convert, then resume as usual
        batches.source.step = _load_legacy_state(legacy_path, model, ema, opt)
        fit_state = {"step": batches.source.step, "steps": cfg.steps, "losses": []}
        save_state(state_dir, objects, extra={"fit": fit_state})
    if state_dir.exists():
        before = _minutes_so_far(out)
    schedule = model_cfg.schedule()
    meta = {
        "train": dataclasses.asdict(cfg),
        "data": str(data_path),
        "n_train_windows": len(data.train),
        "threads": torch.get_num_threads(),
    }
    t0, shown = time.time(), {"val": float("nan")}
    gen: dict[str, torch.Generator] = {}

    def minutes() -> float:  # wall time over all (resumed) invocations
        return before + (time.time() - t0) / 60

    def checkpoint(step: int, finished: bool) -> None:  # what downstream loads (EMA weights)
        info = {**meta, "step": step, "finished": finished, "train_minutes": minutes()}
        save_checkpoint(out, ema, data.normalizer, model_cfg, info)

    if max_minutes is not None and minutes() >= max_minutes:
        return json.loads((out / "config.json").read_text())  # time budget already spent

    def start_step(step: int) -> None:
        for g in opt.param_groups:
            g["lr"] = cfg.lr_at(step)
        # Per-step seeds: a resumed run draws the same noise as an uninterrupted one.
        gen["now"] = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
        torch.manual_seed(cfg.seed + step)  # dropout

    def log(step: int, loss: float) -> None:
        if step % cfg.checkpoint_every and step != cfg.steps:
            return
        last = {
            "step": step,
            "loss": loss,
            "lr": cfg.lr_at(step - 1),
            "ema_decay": ema_decay(step, cfg.ema_power),
            "minutes": minutes(),
        }
        if data.val is not None:
            shown["val"] = last["val_loss_ema"] = _val_loss(ema, schedule, data, cfg.seed)
        if cfg.eval_every and step % cfg.eval_every == 0:
            last.update(
                quick_eval(ema, data, model_cfg, cfg.eval_states, cfg.eval_nfe, states_path)
            )
        checkpoint(step, step == cfg.steps)
        with log_path.open("a") as f:
            f.write(json.dumps(last) + "\n")
        get_console().log(last)

    def out_of_time(step: int) -> bool:
        if max_minutes is None or minutes() <= max_minutes or step == cfg.steps:
            return False
        checkpoint(step, False)
        get_console().log(f"time limit: stopped at step {step}; rerun to resume")
        return True

    fit(
        model,
        lambda batch: diffusion_loss(model, schedule, batch, gen["now"]),
        batches,
        opt,
        cfg.steps,
        before_step=[start_step],
        after_step=[lambda step: ema_update(ema, model, ema_decay(step + 1, cfg.ema_power))],
        callbacks=[log],
        state={"model": model, "ema": ema},
        checkpoint=state_dir,
        checkpoint_every=cfg.checkpoint_every,
        resume=True,
        stop=out_of_time,
        label="teacher",
        progress=progress,
        fields={"val": lambda: shown["val"]},
    )
    return json.loads((out / "config.json").read_text())


def _minutes_so_far(out: Path) -> float:
    """Training wall time already spent (``config.json``; older runs: the log's last entry)."""
    cfg = out / "config.json"
    if cfg.is_file() and "train_minutes" in (meta := json.loads(cfg.read_text())):
        return float(meta["train_minutes"])
    lines = (out / "log.jsonl").read_text().splitlines() if (out / "log.jsonl").is_file() else []
    return float(json.loads(lines[-1])["minutes"]) if lines else 0.0


@torch.no_grad()
def _val_loss(model: torch.nn.Module, schedule: Any, data: Data, seed: int, n: int = 512) -> float:
    """Validation loss on a fixed set of windows, timesteps and noise."""
    rng = np.random.default_rng([seed, 10**9])
    idx = rng.integers(0, len(data.val), min(n, len(data.val)))
    gen = torch.Generator().manual_seed(seed)
    return float(diffusion_loss(model.eval(), schedule, data.batch(idx, "val"), gen))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default=str(DEFAULT_DATA))
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=TrainConfig.steps)
    p.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--n-emb", type=int, default=ModelConfig.n_emb)
    p.add_argument("--n-layer", type=int, default=ModelConfig.n_layer)
    p.add_argument("--eval-every", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int, default=TrainConfig.checkpoint_every)
    p.add_argument("--max-minutes", type=float, default=None)
    p.add_argument("--threads", type=int, default=TrainConfig.threads)
    p.add_argument("--seed", type=int, default=TrainConfig.seed)
    a = p.parse_args(argv)
    mcfg = ModelConfig(n_emb=a.n_emb, n_layer=a.n_layer)
    tcfg = TrainConfig(
        steps=a.steps,
        batch_size=a.batch_size,
        lr=a.lr,
        eval_every=a.eval_every,
        checkpoint_every=a.checkpoint_every,
        seed=a.seed,
        threads=a.threads,
        warmup_steps=min(TrainConfig.warmup_steps, max(1, a.steps // 10)),
    )
    train(a.data, a.out, mcfg, tcfg, max_minutes=a.max_minutes)
    _, _, _, meta = load_checkpoint(a.out)
    print(json.dumps({k: meta[k] for k in ("step", "finished")}))


if __name__ == "__main__":
    main()
