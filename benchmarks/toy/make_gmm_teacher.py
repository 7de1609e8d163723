"""Train the toy GMM teacher and save it to benchmarks/toy/gmm_teacher.safetensors.

Usage: ``python benchmarks/toy/make_gmm_teacher.py [--steps 12000]`` (about a minute on a
laptop CPU). The recipe is ``gmm.RECIPE``; tests/test_distill_toy.py loads the file (and trains
with the same recipe if it is missing).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import gmm


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=gmm.RECIPE["steps"])
    ap.add_argument("--out", type=Path, default=gmm.CHECKPOINT)
    args = ap.parse_args()
    from safetensors.torch import save_file

    torch.set_num_threads(1)  # bit-reproducible across thread counts
    recipe = dict(gmm.RECIPE, steps=args.steps)
    t0 = time.time()
    model = gmm.train_teacher(**recipe, log_every=1000)
    tensors = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    tmp = args.out.with_name(args.out.name + ".tmp")
    save_file(
        tensors, str(tmp), metadata={"recipe": json.dumps(recipe), "torch": torch.__version__}
    )
    os.chmod(tmp, 0o644)  # safetensors writes owner-only
    os.replace(tmp, args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KB) in {time.time() - t0:.0f}s")


if __name__ == "__main__":
    main()
