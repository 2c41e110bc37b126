"""Benchmark of C3DM on one category: each seed's run with the category's recipe, scored by the protocol.

Setting (per category, per seed):
1. Data: the held-out protocol's split (``minic3dm.evaluate.protocol.synthetic_split``): the
   recipe's ``n_train`` training images of seed ``1000 + seed`` and the fixed held-out set of
   ``PROTOCOL.n_test`` images of other instances (seed 7), at the recipe's image size.
2. Teacher: ``Recipe.fit_teacher`` (C3DPO with the recipe's D, lifting fresh samples with the
   recipe's refinement steps) on the training keypoints only.
3. C3DM: ``train_c3dm`` with the recipe (``minic3dm.recipes``: loss weights, features,
   networks, fresh pools) for its step budget (``--steps`` for another, ``--minutes`` for a
   wall-clock budget instead; rendering, teacher fit and evaluation are not counted). Every
   recipe field can be overridden from the command line (``--fresh-pool 0`` trains on the fixed
   training set).
4. Metrics and baselines: ``protocol.evaluate`` (d_depth, d_pcl, F@0.2, canonical-map error,
   rotation error, colour error; the baselines a user could build, then the oracles that use
   the true mean shape).
5. ``--ablations [NAME ...]``: the full recipe against runs with one loss switched off (and
   with the other feature extractor than the category's own); no names: every ablation that
   changes something for the category.

Run: ``python benchmarks/bench_c3dm.py --category car --seeds 0 1 2 [--ablations]`` (``--help``
for the rest). One job per seed (teacher, then its runs, which at a step budget share the
seed's fresh pools through a ``PoolCache``: rendered and lifted once, in memory while the
seed's runs last, about 30 MB per 200-image pool at 64 x 64); ``--workers`` jobs run side by side, each
with ``--threads`` torch threads, and give the same numbers as one after another. Prints two
markdown tables (every run; C3DM against the baselines, mean ± sd over the seeds);
``--results benchmarks/RESULTS.md`` also writes them into the section "C3DM: <category>" and every
run's protocol rows into ``c3dm_<category>.json`` beside it (with the command, commit and seeds),
which the course loads.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from data_synth import get_category  # noqa: E402
from minic3dm import recipes  # noqa: E402
from minic3dm.evaluate import protocol  # noqa: E402
from minic3dm.io import write_text  # noqa: E402
from minic3dm.pools import PoolCache  # noqa: E402
from minic3dm.train import fit_c3dm  # noqa: E402
from results_page import command, commit, provenance, write_section  # noqa: E402  (same folder)
from workers import pool_map  # noqa: E402
from ablations import ablated  # noqa: E402  (same folder)

SECTION = "## C3DM: {category}"
RUNS_JSON = "c3dm_{category}.json"
"""With ``--results``: every run's rows, next to the results page (notebook 08 loads the car's)."""
ABLATIONS = ("no repro", "no percep", "no emb-align", "no mask", "no tex", "photometric features", "filter-bank features")
"""The ablations this script can train (``ablations.py``), in the order of its table."""
TARGETS = {"no repro": "d_depth", "no percep": "kappa err", "no emb-align": "kappa err", "no mask": "d_depth",
           "no tex": "tex err", "photometric features": "kappa err", "filter-bank features": "kappa err"}
RUN_COLUMNS = ("d_depth", "d_pcl", "kappa err", "rot err", "tex err")


def variant_recipe(recipe: recipes.Recipe, variant: str) -> recipes.Recipe:
    """The recipe with the ablation ``variant`` applied ("full": unchanged)."""
    return ablated(recipe, variant)


def applies(variant: str, recipe: recipes.Recipe) -> bool:
    """Whether an ablation changes anything for the recipe (not a loss it has off, not its own features)."""
    return variant_recipe(recipe, variant) != recipe


def run(recipe: recipes.Recipe, train, held: protocol.HeldOut, seed: int, minutes: float | None,
        progress: bool, cache: PoolCache | None = None) -> tuple[dict, list[dict]]:
    """One training run and its evaluation: (run summary, the protocol's rows); ``cache``: the
    seed's ``PoolCache`` (its source renders the fresh pools) or None."""
    config = recipe.train_config(train[0], held.teacher, seed=seed, progress=progress,
                                 max_steps=None if minutes else recipe.steps, max_minutes=minutes)
    start = time.monotonic()
    source = recipe.fresh_source() if cache is None else cache.source
    result = fit_c3dm(train, held.teacher, config, fresh_source=source, pool_cache=cache)
    summary = {"seed": seed, "steps": result.steps, "minutes": (time.monotonic() - start) / 60}
    rows, _ = protocol.evaluate(result.model, held)
    return summary, rows


@dataclasses.dataclass(frozen=True)
class Job:
    """One seed's work: its data and teacher, then one run per variant (picklable, for the workers)."""

    category: str
    recipe: recipes.Recipe
    seed: int
    variants: tuple
    minutes: float | None
    threads: int
    progress: bool


def run_seed(job: Job) -> list[tuple[str, dict, list[dict]]]:
    """The seed's split, its teacher, and each variant's run: [(variant, run summary, protocol rows)]."""
    torch.set_num_threads(job.threads)
    category = get_category(job.category)
    train, test = protocol.synthetic_split(category, job.recipe.n_train, job.seed, job.recipe.image_size)
    start = time.monotonic()
    teacher = job.recipe.fit_teacher(train, job.seed)
    print(f"[{job.category} seed {job.seed}] teacher fitted in {(time.monotonic() - start) / 60:.1f} min", flush=True)
    held = protocol.HeldOut(train, test, teacher, category)
    # The variants change losses or features, not the fresh pools: render and lift them once. Not
    # under a wall-clock budget, where the first run would pay for the pools and the others not.
    source = job.recipe.fresh_source()
    shared = source is not None and len(job.variants) > 1 and job.minutes is None
    cache = PoolCache(source, teacher) if shared else None
    runs = []
    for variant in job.variants:
        summary, rows = run(variant_recipe(job.recipe, variant), train, held, job.seed, job.minutes, job.progress,
                            cache)
        runs.append((variant, summary, rows))
        print(f"[{job.category} seed {job.seed}] {variant}: {summary['steps']} steps, "
              f"d_depth {rows[0].get('d_depth', float('nan')):.3f}", flush=True)
    return runs


def runs_json(category: str, recipe: recipes.Recipe, runs, seeds, ablation_seeds, made_at: str) -> dict:
    """What the course loads: how the runs were made (command, commit ``made_at``, seeds) and every run's rows."""
    return {"command": command("benchmarks/bench_c3dm.py"), "commit": made_at, "category": category,
            "steps": recipe.steps, "seeds": sorted(seeds), "ablation_seeds": sorted(ablation_seeds),
            "runs": [{"variant": variant, **summary, "rows": rows} for variant, summary, rows in runs]}


def effects_table(category: str, runs: list[tuple[str, dict, list[dict]]]) -> str:
    """Each ablation's effect, the ablation's C3DM row minus the full run's of the same seed (errors:
    positive means the switched-off term helps), per seed and in the mean; "" without ablations."""
    full = {summary["seed"]: rows[0] for variant, summary, rows in runs if variant == "full"}
    lines = []
    for variant in dict.fromkeys(v for v, _, _ in runs if v != "full"):
        paired = [(summary["seed"], rows[0]) for v, summary, rows in runs if v == variant and summary["seed"] in full]
        cells = []
        for column, digits in (("d_depth", 3), ("d_pcl", 3), ("kappa err", 1)):
            diffs = [row[column] - full[seed][column] for seed, row in paired]
            mean = sum(diffs) / len(diffs)
            cells.append(" / ".join(f"{d:+.{digits}f}" for d in diffs) + f" (mean {mean:+.{digits}f})")
        seeds = ", ".join(str(seed) for seed, _ in paired)
        lines.append(f"| {category} | {variant} | {seeds} | " + " | ".join(cells) + " |")
    if not lines:
        return ""
    return "\n".join(["| category | ablation minus full | seeds | d_depth | d_pcl | kappa err (deg) |",
                      "|---|---|---|---|---|---|"] + lines)


def tables(category: str, runs: list[tuple[str, dict, list[dict]]]) -> str:
    """The section's tables: every run, each ablation's effect (if any), C3DM against the baselines."""
    full = [rows for variant, _, rows in runs if variant == "full"]
    effects = effects_table(category, runs)
    return (runs_table(category, runs) + "\n\n"
            + (f"Effect of each switched-off term, paired by seed:\n\n{effects}\n\n" if effects else "")
            + f"C3DM against the baselines, mean ± sd over {len(full)} seed(s):\n\n"
            + protocol.table(protocol.mean_over_seeds(full)))


def runs_table(category: str, runs: list[tuple[str, dict, list[dict]]]) -> str:
    """Every run's C3DM row: category, variant, seed, steps and ``RUN_COLUMNS``."""
    lines = ["| category | variant | seed | steps | " + " | ".join(RUN_COLUMNS) + " |",
             "|---|---|---:|---:|" + "---:|" * len(RUN_COLUMNS)]
    for variant, summary, rows in runs:
        c3dm = rows[0]
        lines.append(f"| {category} | {variant} | {summary['seed']} | {summary['steps']} | "
                     + " | ".join(protocol.format_value(c3dm.get(c), c) for c in RUN_COLUMNS) + " |")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--category", choices=sorted(recipes.RECIPES), default="car")
    parser.add_argument("--steps", type=int, default=None, help="training steps per run (default: the recipe's)")
    parser.add_argument("--minutes", type=float, default=None,
                        help="train for this many wall-clock minutes per run instead of a step budget")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--ablations", nargs="*", choices=sorted(ABLATIONS), default=None,
                        help="also run these single-loss ablations (no names: all of them)")
    parser.add_argument("--ablation-seeds", type=int, nargs="+", default=None,
                        help="seeds of the ablation runs (default: the first of --seeds)")
    for field in ("n_train", "n_basis", "fresh_pool", "fresh_every", "predict_refine_steps", "image_size"):
        parser.add_argument("--" + field.replace("_", "-"), type=int, default=None,
                            help=f"override the recipe's {field}")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per job")
    parser.add_argument("--workers", type=int, default=1, help="seeds (jobs) run side by side")
    parser.add_argument("--progress", action="store_true")
    parser.add_argument("--results", type=Path, default=None, help="write the tables into this RESULTS.md")
    args = parser.parse_args()
    if args.minutes is not None and args.steps is not None:
        parser.error("give --steps or --minutes, not both")
    torch.set_num_threads(args.threads)

    overrides = {f: getattr(args, f) for f in ("n_train", "n_basis", "fresh_pool", "fresh_every",
                                               "predict_refine_steps", "image_size", "steps")
                 if getattr(args, f) is not None}
    recipe = dataclasses.replace(recipes.get(args.category), **overrides)
    variants = ["full"]
    if args.ablations is not None:
        chosen = args.ablations or list(ABLATIONS)
        variants += [v for v in ABLATIONS if v in chosen and applies(v, recipe)]
        skipped = [v for v in chosen if v not in variants]
        if skipped:
            print(f"skipped (no change for {args.category}): {', '.join(skipped)}", flush=True)
    if args.ablation_seeds is not None and args.ablations is None:
        parser.error("argument --ablation-seeds: needs --ablations")
    ablation_seeds = (args.ablation_seeds or args.seeds[:1]) if len(variants) > 1 else []
    if args.workers < 1:
        parser.error(f"argument --workers: must be >= 1, got {args.workers}")
    jobs = []
    for seed in sorted(set(args.seeds) | set(ablation_seeds)):
        runs_of_seed = [v for v in variants if seed in (args.seeds if v == "full" else ablation_seeds)]
        jobs.append(Job(args.category, recipe, seed, tuple(runs_of_seed), args.minutes, args.threads, args.progress))
    runs = [one for seed_runs in pool_map(run_seed, jobs, args.workers) for one in seed_runs]

    text = tables(args.category, runs)
    budget = f"{args.minutes} min" if args.minutes else f"{recipe.steps} steps"
    notes = provenance("benchmarks/bench_c3dm.py", args.threads) + [
        f"- recipe {args.category} (minic3dm.recipes){' with ' + str(overrides) if overrides else ''}: {budget} per "
        f"run, fresh pools of {recipe.fresh_pool} every {recipe.fresh_every} steps, teacher C3DPO with D = "
        f"{recipe.n_basis}; held-out protocol (minic3dm.evaluate.protocol): {protocol.PROTOCOL.n_test} images of "
        f"new instances, d_pcl on the first {protocol.PROTOCOL.pcl_images}"]
    if len(variants) > 1:
        notes.append("- ablation targets: " + ", ".join(f"{v} -> {TARGETS[v]}" for v in variants[1:]))
    print(text + "\n\n" + "\n".join(notes))
    if args.results:
        made_at = commit()  # before the writes below change the working tree
        write_section(args.results, SECTION.format(category=args.category), text + "\n\n" + "\n".join(notes))
        path = args.results.parent / RUNS_JSON.format(category=args.category)
        write_text(path, json.dumps(runs_json(args.category, recipe, runs, args.seeds, ablation_seeds, made_at),
                                    indent=1) + "\n")
        print(f"wrote the section to {args.results} and every run's rows to {path}")


if __name__ == "__main__":
    main()
