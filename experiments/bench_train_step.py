"""C3DM training speed on the CPU: seconds per step of the category's recipe, fresh pools included.

Setting: ``data_synth`` category at the recipe's image size, the recipe's C3DPO teacher fitted on
``--n-train`` images (not timed), then ``train_c3dm`` with the recipe (``minic3dm.recipes``) for
``--steps`` steps with a fresh pool of ``--fresh-pool`` samples every ``--fresh-every`` steps
(default: the recipe's) (``minic3dm.pools.FreshPools`` renders the next pool
in a background thread). Timed: the whole ``train_c3dm`` call, so model construction, the first
pool (rendered in the loop's thread) and the optimiser's start-up count too. ``--fresh-every``
larger than ``--steps`` gives the cost of the training step alone (one pool, no refresh).

Run: ``python experiments/bench_train_step.py --category face --threads 1`` (``--help`` for the
rest). Prints seconds per step and the steps that fit in five minutes.
"""
from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from data_synth import make_dataset  # noqa: E402
from minic3dm import recipes  # noqa: E402
from minic3dm.evaluate import PROTOCOL  # noqa: E402
from minic3dm.train import train_c3dm  # noqa: E402


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--category", choices=sorted(recipes.RECIPES), default="face")
    parser.add_argument("--steps", type=int, default=160)
    parser.add_argument("--n-train", type=int, default=200, help="images the teacher is fitted on")
    parser.add_argument("--fresh-pool", type=int, default=None, help="default: the recipe's")
    parser.add_argument("--fresh-every", type=int, default=None, help="default: the recipe's")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    recipe = recipes.get(args.category)
    args.fresh_pool = args.fresh_pool or recipe.fresh_pool
    args.fresh_every = args.fresh_every or recipe.fresh_every
    if args.steps < 1 or args.fresh_pool < 1 or args.fresh_every < 1 or args.threads < 1:
        parser.error("--steps, --fresh-pool, --fresh-every and --threads must be >= 1")
    torch.set_num_threads(args.threads)

    recipe = dataclasses.replace(recipe, fresh_pool=args.fresh_pool, fresh_every=args.fresh_every, steps=args.steps)
    train = make_dataset(args.category, args.n_train, seed=PROTOCOL.train_seed + args.seed,
                         image_size=recipe.image_size, progress=False)
    teacher = recipe.fit_teacher(train, args.seed)
    config = recipe.train_config(train[0], teacher, seed=args.seed, progress=False)
    start = time.monotonic()
    train_c3dm(train, teacher, config, fresh_source=recipe.fresh_source())
    per_step = (time.monotonic() - start) / args.steps
    print(f"{args.category}: {per_step:.3f} s/step over {args.steps} steps ({300 / per_step:.0f} steps in 5 min); "
          f"{platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} thread(s), "
          f"fresh pool {args.fresh_pool} every {args.fresh_every} steps")


if __name__ == "__main__":
    main()
