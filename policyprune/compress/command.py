"""``policyprune compress``: a Diffusion Policy checkpoint -> a deployed few-step student.

``policyprune compress latest.ckpt --data pusht.zarr --scheme 4:8 --nfe 4 --minutes 60
--out student/`` hands the checkpoint to the reader a family registered for it
(:mod:`policyprune.compress.sources`; DP-T: the workspace's EMA weights, schedule, normaliser
and observation recipe, read without running pickled code), cuts the windows from the zarr
replay buffer, and runs :func:`policyprune.compress.compress`. Rerun the same command to resume
a killed run.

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
    # plain ints here: CompressConfig validates every count (field, expected, got; exit 2)
    _positive_int = _nonneg_int = int
    p = sub.add_parser(
        "compress",
        help="a Diffusion Policy checkpoint -> pruned, distilled, exported student",
        description="Prune, distil and export a trained policy checkpoint; every stage "
        "resumes when the command is rerun on the same --out.",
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
    p.add_argument(
        "--prune-steps", type=_positive_int, default=1000, help="gate-training steps (1000)"
    )
    p.add_argument(
        "--finetune-steps", type=_nonneg_int, default=6500, help="cut-model fine-tune steps (6500)"
    )
    p.add_argument(
        "--distill-steps", type=_positive_int, default=4000, help="distillation steps (4000)"
    )
    p.add_argument("--batch-size", type=_positive_int, default=64, help="windows per step (64)")
    p.add_argument(
        "--bank-passes",
        type=_positive_int,
        default=2,
        help="passes over the windows in the teacher-trajectory bank (2)",
    )
    p.add_argument(
        "--obs-keys",
        default=None,
        help="observation recipe, e.g. 'keypoint,state:2' (key:K = first K columns); default: "
        "the checkpoint's task.dataset",
    )
    p.add_argument("--seed", type=_nonneg_int, default=0, help="seed of everything random (0)")
    p.add_argument("--threads", type=_positive_int, default=None, help="torch threads")
    p.add_argument("--no-onnx", action="store_true", help="skip the ONNX export")
    p.set_defaults(func=run_compress)


def run_compress(args: argparse.Namespace) -> int:
    """Read the checkpoint (a registered reader: :mod:`.sources`), compress, print where
    everything went."""
    import torch

    from ..errors import check_int
    from .pipeline import CompressConfig, compress
    from .sources import read_source

    if args.threads is not None:
        torch.set_num_threads(check_int("--threads", args.threads, low=1))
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
    source = read_source(args.checkpoint, args.data, args.obs_keys)
    print(f"teacher: {source.description}", flush=True)
    result = compress(
        source.teacher,
        source.schedule,
        source.windows,
        args.out,
        config,
        val_windows=source.val_windows,
        export_onnx=not args.no_onnx,
        unnormalize_action=source.unnormalize_action,
        log=lambda m: print(m, flush=True),
        progress=sys.stderr.isatty(),
    )
    f = result.fidelity
    print(f"student: {result.student_dir} (kept {result.kept}, sampler {result.sampler})")
    if result.onnx is not None:
        print(f"onnx: {result.onnx}")
    write_back = source.extra.get("write_back")
    if write_back is not None:  # the reader can save the student in the checkpoint's own layout
        from ..errors import InvalidValue

        try:
            print(
                f"checkpoint (the source's own format): {write_back(result.student_dir, Path(args.out) / 'student.ckpt')}"
            )
        except (InvalidValue, ModuleNotFoundError) as err:
            print(f"checkpoint: not written back ({err})")
    print(
        f"fidelity ({f['windows']} held-out windows, same noise): MSE student vs teacher "
        f"{f['mse_student_vs_teacher']:.5f}, teacher vs demo {f['mse_teacher_vs_demo']:.5f}; "
        f"report: {Path(args.out) / 'report'}"
    )
    return 0


__all__ = ["add_compress", "run_compress"]
