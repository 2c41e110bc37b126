"""C3DM training speed on the CPU: seconds per step with fresh pools, as ``bench_c3dm`` trains.

Setting: ``data_synth`` category at 64x64, a C3DPO teacher fitted on ``--n-train`` images
(not timed), then ``train_c3dm`` for ``--steps`` steps with a fresh pool of ``--fresh-pool``
samples every ``--fresh-every`` steps (``minic3dm.sampling.FreshPools`` renders the next pool
in a background thread). Timed: the whole ``train_c3dm`` call, so model construction, the first
pool (rendered in the loop's thread) and the optimiser's start-up count too. ``--fresh-every``
larger than ``--steps`` gives the cost of the training step alone (one pool, no refresh).

Run: ``python benchmarks/bench_train_step.py --category face --threads 1`` (``--help`` for the
rest). Prints seconds per step and the steps that fit in five minutes.
"""
from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from bench_c3dm import benchmark_teacher  # noqa: E402
from data_synth import get_category, make_dataset  # noqa: E402
from minic3dm.presets import CATEGORY_WEIGHTS, category_setup, category_weights  # noqa: E402
from minic3dm.sampling import synthetic_source  # noqa: E402
from minic3dm.teacher import teacher_basis  # noqa: E402
from minic3dm.train import TrainConfig, train_c3dm  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--category", choices=sorted(CATEGORY_WEIGHTS), default="face")
    parser.add_argument("--steps", type=int, default=160)
    parser.add_argument("--n-train", type=int, default=200, help="images the teacher is fitted on")
    parser.add_argument("--fresh-pool", type=int, default=200)
    parser.add_argument("--fresh-every", type=int, default=40)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if args.steps < 1 or args.fresh_pool < 1 or args.fresh_every < 1 or args.threads < 1:
        parser.error("--steps, --fresh-pool, --fresh-every and --threads must be >= 1")
    torch.set_num_threads(args.threads)

    category = get_category(args.category)
    train = make_dataset(category, args.n_train, seed=1000 + args.seed, image_size=64, progress=False)
    teacher = benchmark_teacher(train, teacher_basis(category), args.seed)
    config = TrainConfig(max_steps=args.steps, seed=args.seed, weights=category_weights(args.category),
                         fresh_pool=args.fresh_pool, fresh_every=args.fresh_every, progress=False,
                         **category_setup(args.category, train[0], teacher))
    start = time.monotonic()
    train_c3dm(train, teacher, config, fresh_source=synthetic_source(category, image_size=64))
    per_step = (time.monotonic() - start) / args.steps
    print(f"{args.category}: {per_step:.3f} s/step over {args.steps} steps ({300 / per_step:.0f} steps in 5 min); "
          f"{platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} thread(s), "
          f"fresh pool {args.fresh_pool} every {args.fresh_every} steps")


if __name__ == "__main__":
    main()
