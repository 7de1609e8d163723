"""``policyprune compress``: a Diffusion Policy checkpoint -> a deployed few-step student.

``policyprune compress latest.ckpt --data pusht.zarr --scheme 4:8 --nfe 4 --minutes 60
--out student/`` reads the workspace checkpoint safely (:func:`policyprune.load_diffusion_policy`:
EMA weights, schedule, normaliser), cuts Diffusion Policy windows from the zarr replay buffer with
the checkpoint's own observation recipe and normaliser, and runs
:func:`policyprune.compress.compress`. Rerun the same command to resume a killed run.

Building the parser imports no torch (the CLI's rule); the work happens in :func:`run_compress`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_compress(sub: Any) -> None:
    """Register ``policyprune compress``.

    >>> from policyprune.cli import build_parser
    >>> build_parser().parse_args(["compress", "x.ckpt", "--data", "d.zarr", "--out", "o"]).nfe
    4
    """
    from ..cli import _nonneg_int, _positive_int

    p = sub.add_parser(
        "compress",
        help="a Diffusion Policy checkpoint -> pruned, distilled, exported student",
        description=__doc__.splitlines()[0],
    )
    p.add_argument(
        "checkpoint", type=Path, help="a Diffusion Policy workspace .ckpt (low-dim DP-T)"
    )
    p.add_argument(
        "--data",
        type=Path,
        required=True,
        help="the training demonstrations: a Diffusion Policy zarr replay buffer "
        "(data/<key>, meta/episode_ends), e.g. pusht_cchi_v7_replay.zarr",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (resumed when it exists)")
    p.add_argument("--scheme", default="4:8", help="N:M depth scheme (default 4:8)")
    p.add_argument("--nfe", type=_positive_int, default=4, help="student network calls (default 4)")
    p.add_argument(
        "--minutes",
        type=float,
        default=None,
        help="scale the step counts to about this many minutes here (measured at the start)",
    )
    p.add_argument("--prune-steps", type=_positive_int, default=1000)
    p.add_argument("--finetune-steps", type=_nonneg_int, default=6500)
    p.add_argument("--distill-steps", type=_positive_int, default=4000)
    p.add_argument("--batch-size", type=_positive_int, default=64)
    p.add_argument("--bank-passes", type=_positive_int, default=2)
    p.add_argument(
        "--obs-keys",
        default=None,
        help="observation recipe, e.g. 'keypoint,state:2' (key:K = first K columns); default: "
        "the checkpoint's task.dataset",
    )
    p.add_argument("--seed", type=_nonneg_int, default=0)
    p.add_argument("--threads", type=_positive_int, default=None, help="torch threads")
    p.add_argument("--no-onnx", action="store_true", help="skip the ONNX export")
    p.set_defaults(func=run_compress)


def run_compress(args: argparse.Namespace) -> int:
    """Load, build windows, compress, print where everything went."""
    import torch

    from ..cli import CLIError
    from ..data import ReplayBuffer, episode_split
    from ..errors import InvalidValue, ValidationError
    from .pipeline import CompressConfig, compress
    from .windows import Windows, parse_obs_keys

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    from ..adapters.dpt.checkpoint import load_checkpoint

    ckpt = load_checkpoint(args.checkpoint)
    hints = ckpt.dataset_hints()
    obs_text = args.obs_keys or hints["obs_keys"]
    if obs_text is None:
        raise InvalidValue(
            "--obs-keys",
            "the observation recipe (the checkpoint's dataset class "
            f"{hints['dataset_class']!r} does not say it)",
            "nothing",
        )
    obs_keys = parse_obs_keys(obs_text)
    keys = sorted({k.key for k in obs_keys} | {hints["action_key"]})
    try:
        # the data layer says what is wrong with a store in plain ValueErrors: bad input here
        buf = ReplayBuffer.load(args.data, keys=keys)
        train_eps, val_eps = episode_split(buf.n_episodes, hints["val_ratio"], hints["split_seed"])
    except ValidationError:
        raise
    except ValueError as err:
        raise CLIError(f"--data {args.data}: {err}") from None
    meta, kwargs = ckpt.meta, ckpt.model_kwargs
    common = dict(
        horizon=meta.horizon,
        n_obs_steps=meta.n_obs_steps,
        n_action_steps=meta.n_action_steps,
        normalize=ckpt.normalizer.normalize,
        action_key=hints["action_key"],
        obs_dim=kwargs.get("cond_dim"),
    )
    try:
        windows = Windows(buf, obs_keys, episodes=train_eps, **common)
        val = Windows(buf, obs_keys, episodes=val_eps if len(val_eps) else train_eps, **common)
    except ValidationError:
        raise
    except ValueError as err:  # the sequence sampler's (e.g. episodes shorter than a window)
        raise CLIError(f"--data {args.data}: {err}") from None
    config = CompressConfig(
        scheme=args.scheme,
        nfe=args.nfe,
        prune_steps=args.prune_steps,
        finetune_steps=args.finetune_steps,
        distill_steps=args.distill_steps,
        minutes=args.minutes,
        batch_size=args.batch_size,
        bank_passes=args.bank_passes,
        seed=args.seed,
    )
    print(
        f"teacher: {meta.model_class} ({kwargs.get('n_layer')} layers, {meta.weights} weights), "
        f"{ckpt.schedule!r}; data: {len(windows)} training / {len(val)} held-out windows "
        f"({len(train_eps)} / {len(val_eps)} episodes), obs = {obs_text}",
        flush=True,
    )
    result = compress(
        ckpt.denoiser,
        ckpt.schedule,
        windows,
        args.out,
        config,
        val_windows=val,
        export_onnx=not args.no_onnx,
        unnormalize_action=ckpt.normalizer.unnormalize_action,
        log=lambda m: print(m, flush=True),
        progress=sys.stderr.isatty(),
    )
    f = result.fidelity
    print(f"student: {result.student_dir} (kept {result.kept}, sampler {result.sampler})")
    if result.onnx is not None:
        print(f"onnx: {result.onnx}")
    print(
        f"fidelity ({f['windows']} held-out windows, same noise): MSE student vs teacher "
        f"{f['mse_student_vs_teacher']:.5f}, teacher vs demo {f['mse_teacher_vs_demo']:.5f}; "
        f"report: {Path(args.out) / 'report'}"
    )
    return 0


__all__ = ["add_compress", "run_compress"]
