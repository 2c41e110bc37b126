"""The paper's Tables 1-2 and Figures 4-5 on synthetic data, at fixed step budgets, in one command.

    python benchmarks/reproduce_tables.py             # car and face, 3 seeds, 500 steps per run (about 55 min, 2 cores)
    python benchmarks/reproduce_tables.py --quick     # the same code path: 2 seeds, tiny sets and runs (< 10 min)
    python benchmarks/reproduce_tables.py --results   # also write its section of benchmarks/RESULTS.md

Per category and seed (one job; ``--workers`` jobs run side by side, one torch thread each):

1. Data and teacher: the held-out protocol's split (``minic3dm.evaluate.protocol``) and the
   category's recipe (``minic3dm.recipes``): its training images, teacher D, lifting steps.
2. C3DM runs, each the recipe for exactly ``steps`` steps (the same for every row, so rows
   compare; the recipe's own budget is larger, ``--steps`` sets another): Table 1's variants
   (the full recipe and one loss off at a time; "no basis" switches off the first term of
   Eq. 4 only, ``LossWeights.w_basis = 0``), which train on the same fresh pools (a
   ``PoolCache``: each pool rendered and lifted once), and a rigid C3DM (D = 0, trained under
   ``rigid_teacher``) for Table 2. Fig. 4's C3DM under teachers of other D (``fig4_category``,
   ``fig4_seeds``, ``fig4_D``) are jobs of their own, one per teacher.
3. Every model is scored by the protocol (``score_model``: d_depth, d_pcl, F-score, canonical-map
   error); the full model's predicted poses place the baselines (``score_baselines``: the ones
   a user could build, then the oracles that use the true mean shape).

The tables give mean ± sd over the seeds, with the paper's numbers beside them (Freiburg Cars
and Florence Face: real data, other units for the face's d_pcl; they show the trend to compare,
not a target value), and the evidence's targets checked on the numbers: full C3DM
beats every user-available baseline on d_depth and d_pcl on every seed of car and face; every
ablation is worse than full on d_depth in the mean; the gap to each oracle.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))

from data_synth import get_category  # noqa: E402
from minic3dm import recipes  # noqa: E402
from minic3dm.evaluate import ICPSettings, rigid_teacher  # noqa: E402
from minic3dm.evaluate import protocol as P  # noqa: E402
from minic3dm.io import save_figure, write_text  # noqa: E402
from minic3dm.nrsfm import C3DPOConfig  # noqa: E402
from minic3dm.pools import PoolCache  # noqa: E402
from minic3dm.train import fit_c3dm  # noqa: E402
from results_page import command, commit, provenance, write_section  # noqa: E402
from workers import pool_map  # noqa: E402
from ablations import ablated  # noqa: E402

SECTION = "## Paper Tables 1-2 and Figures 4-5 (benchmarks/reproduce_tables.py)"
RESULTS = Path(__file__).resolve().parent / "RESULTS.md"
VARIANTS = ("no repro", "no basis", "no percep", "no emb-align", "no mask", "full")
"""Table 1's rows (``ablations.py``; the paper's, plus "no mask" for the recipes that train the mask loss, Eq. 9)."""
PAPER_TABLE1 = {  # Table 1 of the paper: Frei. Cars d_depth and d_pcl, Fl. Face d_pcl (other units)
    "no repro": (0.548, 0.247, 6.582), "no basis": (0.550, 0.462, 7.406), "no percep": (0.361, 0.141, 5.647),
    "no emb-align": (0.498, 0.186, 5.592), "full": (0.311, 0.123, 5.574),
    "interpolation through mesh": (0.596, 0.182, 13.721)}
TABLES_JSON = "tables.json"
"""With ``--results``: every job's rows, next to the results page (the course's notebooks load it)."""
PAPER_TABLE2 = ("the paper's Table 2: Frei. Cars d_pcl / d_depth C3DM 0.12 / 0.31, CMR 0.20 / 0.50; "
                "Fl. Face d_pcl C3DM 5.57, CMR 13.09")
USER_BASELINES = (P.RIGID, P.HULL, P.ELLIPSOID)


@dataclasses.dataclass(frozen=True)
class Settings:
    """The size of the run; ``QUICK`` is the same code path at smoke-test size.

    Attributes:
        categories: the tables' categories; seeds: one job per (category, seed).
        steps: the training steps of every run (fixed: rows compare at equal steps).
        fig4_category / fig4_seeds / fig4_D: Fig. 4's category, seeds and the basis sizes
            beyond 0 (the rigid run) and the recipe's (the full run); each needs a teacher fit.
        recipe: recipe fields to override for every category (``{}``: the recipes as they are).
        teacher_steps: C3DPO's steps of each stage (None: ``C3DPOConfig``'s).
        protocol: the held-out protocol.
        workers / threads: jobs run side by side, torch threads per job.
    """

    categories: tuple = ("car", "face")
    seeds: tuple = (0, 1, 2)
    steps: int = 500
    fig4_category: str = "car"
    fig4_seeds: tuple = (0,)
    fig4_D: tuple = (1, 6)
    recipe: dict = dataclasses.field(default_factory=dict)
    teacher_steps: int | None = None
    protocol: P.Protocol = P.PROTOCOL
    workers: int = 2
    threads: int = 1


QUICK = Settings(seeds=(0, 1), steps=20, fig4_D=(2,), teacher_steps=40,
                 recipe=dict(n_train=120, fresh_pool=30, fresh_every=10, predict_refine_steps=10, image_size=32),
                 protocol=dataclasses.replace(P.PROTOCOL, n_test=16, n_align=16, bank_images=8, points=400,
                                              pcl_images=3, n_init=8,
                                              icp=ICPSettings(n_coarse=100, coarse_iter=3, max_iter=10)))


def job_recipe(name: str, s: Settings) -> recipes.Recipe:
    return dataclasses.replace(recipes.get(name), steps=s.steps, **s.recipe)


def variants(name: str) -> list[str]:
    """The Table 1 rows of a category: "no mask" only where its recipe trains the mask loss."""
    uses_mask = recipes.get(name).weights.w_mask > 0
    return [v for v in VARIANTS if v != "no mask" or uses_mask]


def train(recipe: recipes.Recipe, teacher, data, seed: int, cache: PoolCache | None = None) -> tuple[object, dict]:
    """One run of the recipe under ``teacher``: (model, {"steps", "minutes"}); ``cache``: a
    ``PoolCache`` shared with other runs (its source renders the fresh pools), or None."""
    config = recipe.train_config(data[0], teacher, seed=seed, progress=False)
    start = time.monotonic()
    source = recipe.fresh_source() if cache is None else cache.source
    result = fit_c3dm(data, teacher, config, fresh_source=source, pool_cache=cache)
    return result.model, {"steps": result.steps, "minutes": (time.monotonic() - start) / 60}


def jobs(s: Settings) -> list[tuple]:
    """The run's jobs, longest first: (category, seed, None, s) for the tables of one category and
    seed, then (category, seed, D, s) for one of Fig. 4's teachers of other D."""
    tables = [(name, seed, None, s) for name in sorted(s.categories, key=lambda n: -len(variants(n)))
              for seed in s.seeds]
    return tables + [(s.fig4_category, seed, D, s) for seed in s.fig4_seeds for D in s.fig4_D
                     if s.fig4_category in s.categories and seed in s.seeds]


def run_job(job: tuple) -> dict:
    """One job of ``jobs``: Table 1's variants, the rigid run and the baselines of (category, seed),
    or (D given) the C3DM run of Fig. 4 under a teacher of basis size D."""
    name, seed, D, s = job
    torch.set_num_threads(s.threads)
    recipe, category = job_recipe(name, s), get_category(name)
    teacher_config = None if s.teacher_steps is None else C3DPOConfig(n_steps=s.teacher_steps,
                                                                      n_refine_steps=s.teacher_steps)
    data, test = P.synthetic_split(category, recipe.n_train, seed, recipe.image_size, s.protocol)
    start = time.monotonic()
    teacher = recipe.fit_teacher(data, seed, n_basis=D, config=teacher_config)
    out = {"category": name, "seed": seed, "D": D, "teacher_minutes": (time.monotonic() - start) / 60,
           "table1": {}, "runs": []}
    held = P.HeldOut(data, test, teacher, category, s.protocol)

    def scored(run_recipe, run_teacher, row_name, cache=None):
        model, run = train(run_recipe, run_teacher, data, seed, cache)
        outputs = P.model_outputs(model, held)
        out["runs"].append(run)
        print(f"[{name} seed {seed}] {row_name}: {run['steps']} steps in {run['minutes']:.1f} min", flush=True)
        return {**P.score_model(model, held, row_name, outputs), **run}, outputs

    if D is not None:
        out["row"], _ = scored(recipe, teacher, f"C3DM, D = {D}")
        return out
    source = recipe.fresh_source()  # the variants train on the same fresh pools: rendered and lifted once
    cache = PoolCache(source, teacher) if source is not None else None
    for variant in variants(name):
        out["table1"][variant], outputs = scored(ablated(recipe, variant), teacher, variant, cache)
        if variant == "full":
            full_outputs = outputs
    del cache  # frees the pools: the rigid run's teacher lifts its own
    rigid, _ = scored(recipe, rigid_teacher(teacher), P.RIGID)
    out["table2"] = [{**out["table1"]["full"], "method": P.C3DM}, rigid] + P.score_baselines(held, full_outputs)
    return out


def with_fig4(done: list[dict], s: Settings) -> list[dict]:
    """The tables jobs of ``done`` in the order of ``s.categories`` and ``s.seeds``, each given
    (in place) its Fig. 4 points ``"fig4"``: {D: row} with 0 the rigid run, the recipe's D the
    full run and the other D their own jobs; {} where the job is not one of Fig. 4's."""
    results = sorted((r for r in done if r["D"] is None),
                     key=lambda r: (s.categories.index(r["category"]), s.seeds.index(r["seed"])))
    for r in results:
        r["fig4"] = {}
        if r["category"] == s.fig4_category and r["seed"] in s.fig4_seeds:
            rigid = next(row for row in r["table2"] if row["method"] == P.RIGID)
            r["fig4"] = {0: rigid, job_recipe(r["category"], s).n_basis: r["table1"]["full"]}
            r["fig4"].update({o["D"]: o["row"] for o in done if o["D"] is not None
                              and (o["category"], o["seed"]) == (r["category"], r["seed"])})
    return results


# ----------------------------------------------------------------------------- tables


def paper_table1(name: str, variant: str) -> str:
    """The paper's Table 1 entry beside one of our rows: Frei. Cars for car, Fl. Face for face."""
    if variant not in PAPER_TABLE1:
        return "-"
    depth, pcl, face_pcl = PAPER_TABLE1[variant]
    return {"car": f"d_depth {depth:.3f}, d_pcl {pcl:.3f}", "face": f"d_pcl {face_pcl:.3f}"}.get(name, "-")


def table1(results: list[dict], s: Settings) -> str:
    lines = ["| category | variant | steps | d_depth | d_pcl | kappa err (deg) | paper (Frei. Cars / Fl. Face) |",
             "|---|---|---:|---:|---:|---:|---|"]
    for name in s.categories:
        rows = P.mean_over_seeds([[{**r["table1"][v], "method": v} for v in variants(name)] for r in results
                                  if r["category"] == name])
        for row in rows:
            lines.append(f"| {name} | {row['method']} ({row['seeds']} seeds) | {s.steps} | "
                         + " | ".join(P.format_value(row.get(c), c) for c in ("d_depth", "d_pcl", "kappa err"))
                         + f" | {paper_table1(name, row['method'])} |")
    for name in s.categories:
        lines.append(f"| {name} | interpolation through mesh | - | not implemented | - | - | "
                     f"{paper_table1(name, 'interpolation through mesh')} |")
    return "\n".join(lines)


def table2(results: list[dict], name: str) -> list[dict]:
    return P.mean_over_seeds([r["table2"] for r in results if r["category"] == name])


TABLE2_METRICS = ("d_depth", "d_pcl", "kappa err")


def table2_side_by_side(results: list[dict], s: Settings) -> str:
    """Table 2 of every category side by side (mean ± sd): user-available rows, a line, the oracles."""
    by_name = {name: {row["method"]: row for row in table2(results, name)} for name in s.categories}
    methods = list(dict.fromkeys(m for rows in by_name.values() for m in rows))
    knows = {m: rows[m].get("knows", "user") for rows in by_name.values() for m in rows}
    lines = ["| method | " + " | ".join(f"{name} {m}" for name in s.categories for m in TABLE2_METRICS) + " |",
             "|---|" + "---:|" * (len(s.categories) * len(TABLE2_METRICS))]
    for oracle in (False, True):
        chosen = [m for m in methods if (knows[m] != "user") == oracle]
        if oracle and chosen:
            lines.append(f"| {P.ORACLE_LINE} |" + " |" * (len(s.categories) * len(TABLE2_METRICS)))
        for m in chosen:
            cells = [P.format_value(by_name[name].get(m, {}).get(metric), metric)
                     for name in s.categories for metric in TABLE2_METRICS]
            if set(cells) == {"-"}:  # a row of other metrics (the colour baseline)
                continue
            lines.append(f"| {'oracle: ' if oracle else ''}{m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def targets(results: list[dict], s: Settings) -> list[str]:
    """The targets of the module docstring, checked on the numbers (one bullet per target and category)."""
    lines = []
    for name in s.categories:
        jobs = [r for r in results if r["category"] == name]
        misses, compared = [], 0
        for r in jobs:
            rows = {row["method"]: row for row in r["table2"]}
            for baseline in USER_BASELINES:
                for metric in ("d_depth", "d_pcl"):
                    mine, theirs = rows[P.C3DM].get(metric), rows[baseline].get(metric)
                    if mine is None or theirs is None:
                        continue
                    compared += 1
                    if not mine < theirs:
                        misses.append(f"seed {r['seed']} {metric} {mine:.3f} vs {baseline} {theirs:.3f}")
        verdict = "met" if compared and not misses else "NOT met"
        lines.append(f"- {name}: full C3DM beats every user-available baseline on d_depth and d_pcl on every seed: "
                     f"{verdict} ({compared - len(misses)} of {compared} comparisons"
                     + (f"; misses: {'; '.join(misses)})" if misses else ")"))
        t1 = P.mean_over_seeds([[{**r["table1"][v], "method": v} for v in variants(name)] for r in jobs])
        by = {row["method"]: row for row in t1}
        full = by["full"]["d_depth"][0]
        worse = {v: by[v]["d_depth"][0] for v in variants(name) if v != "full"}
        not_worse = [f"{v} {d:.3f}" for v, d in worse.items() if not d > full]
        lines.append(f"- {name}: every ablation worse than full on mean d_depth (full {full:.3f}): "
                     + ("met" if not not_worse else f"NOT met for {', '.join(not_worse)}"))
        t2 = {row["method"]: row for row in table2(results, name)}
        gaps = [f"{oracle} {metric} {t2[P.C3DM][metric][0] - t2[oracle][metric][0]:+.3f}"
                for oracle in (P.TEMPLATE_PRED, P.TEMPLATE_TRUE) for metric in ("d_depth", "d_pcl")
                if oracle in t2 and metric in t2[oracle] and metric in t2[P.C3DM]]
        lines.append(f"- {name}: gap of C3DM to the oracles (C3DM minus oracle, mean): {'; '.join(gaps)}")
    return lines


def figures(results: list[dict], s: Settings, folder: Path) -> list[Path]:
    """Fig. 4 (d_pcl against D) and Fig. 5 (F-score curves), as PNG files in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    fig4 = [r["fig4"] for r in results if r["fig4"]]
    if fig4:
        Ds = sorted(set().union(*fig4))
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        ax.plot(Ds, [np.mean([f[D]["d_pcl"] for f in fig4 if D in f]) for D in Ds], "o-", label="C3DM")
        t2 = {row["method"]: row for row in table2(results, s.fig4_category)}
        ax.axhline(t2[P.HULL]["d_pcl"][0], ls=":", c="tab:orange", label=P.HULL)
        ax.axhline(t2[P.TEMPLATE_TRUE]["d_pcl"][0], ls="--", c="gray", label="oracle: template")
        ax.set(xlabel="basis size D (0: rigid)", ylabel="d_pcl", title=f"Fig. 4 analogue: {s.fig4_category}")
        ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(folder / "fig4_dpcl_vs_D.png")
        save_figure(paths[-1], fig)
    fig, axes = plt.subplots(1, len(s.categories), figsize=(4.4 * len(s.categories), 3.4), squeeze=False)
    thresholds = np.asarray(s.protocol.thresholds)
    for ax, name in zip(axes[0], s.categories):
        for row in table2(results, name):
            if "fscore" in row and row["method"] != P.TEMPLATE_PRED:  # the same cloud as the true-pose template
                oracle = row["knows"] == "oracle"
                ax.plot(thresholds, row["fscore"], ls="--" if oracle else "-",
                        label=("oracle: " if oracle else "") + row["method"])
        ax.set(xlabel="threshold (ground-truth units)", ylabel="F-score", title=name, ylim=(0, 1.02))
    axes[0, 0].legend(fontsize=6)
    fig.suptitle("Fig. 5 analogue: F-score of the aligned point clouds")
    fig.tight_layout()
    paths.append(folder / "fig5_fscore.png")
    save_figure(paths[-1], fig)
    return paths


def report(results: list[dict], s: Settings, paths: list[Path], base: Path, minutes: float, quick: bool,
           made_at: str, done: list[dict]) -> str:
    """The section's text: Table 1, Table 2, the targets, the figures, the run (``done``: every job)."""
    parts = ["### Table 1 analogue: ablations (mean ± sd over seeds)", table1(results, s), "",
             "### Table 2 analogue: C3DM against the baselines (mean ± sd over seeds)",
             table2_side_by_side(results, s), ""]
    parts += [f"- {PAPER_TABLE2}; F-scores: Fig. 5 below", "- the template rows share d_pcl and F (ICP searches the pose); "
              "the resampled ground-truth surface is Chamfer's sampling floor", "",
              "### Targets: C3DM against what a user could do, the ablation trend, the oracles"]
    parts += targets(results, s)
    parts += ["", "### Figures", ""]
    parts += [" ".join(f"![{p.stem}]({p.relative_to(base).as_posix() if p.is_relative_to(base) else p})"
                       for p in paths)]
    teacher = np.mean([r["teacher_minutes"] for r in done])
    runs = [run for r in done for run in r["runs"]]
    parts += ["", "### Run", ""] + provenance("benchmarks/reproduce_tables.py", s.threads, made_at) + [
        f"- {'QUICK settings (a smoke test, not results); ' if quick else ''}categories {', '.join(s.categories)}; "
        f"seeds {', '.join(map(str, s.seeds))}; {s.steps} steps per run (fixed); recipes (minic3dm.recipes)"
        + (f" with {s.recipe}" if s.recipe else "") + f"; held-out protocol: {s.protocol.n_test} images, "
        f"d_pcl on {s.protocol.pcl_images}",
        f"- {len(done)} jobs on {s.workers} worker(s) x {s.threads} thread(s): whole run {minutes:.1f} min wall; "
        f"teacher fit {teacher:.1f} min, {len(runs)} C3DM runs of {np.mean([r['minutes'] for r in runs]):.1f} min "
        f"({np.mean([r['steps'] for r in runs]):.0f} steps) on average"]
    return "\n".join(parts)


def tables_json(results: list[dict], s: Settings, quick: bool, made_at: str) -> dict:
    """What the course loads: how the rows were made (command, commit ``made_at``, settings) and every job's rows."""
    return {"command": command("benchmarks/reproduce_tables.py"),
            "commit": made_at, "quick": quick, "steps": s.steps, "seeds": list(s.seeds),
            "categories": list(s.categories),
            "jobs": [{"category": r["category"], "seed": r["seed"], "table1": r["table1"], "table2": r["table2"]}
                     for r in results]}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="the same code path at smoke-test size (< 10 min)")
    parser.add_argument("--categories", nargs="+", choices=sorted(recipes.RECIPES), default=None)
    parser.add_argument("--seeds", type=int, nargs="+", default=None)
    parser.add_argument("--steps", type=int, default=None, help="training steps of every run (default 500)")
    parser.add_argument("--workers", type=int, default=None, help="jobs side by side (default 2)")
    parser.add_argument("--results", type=Path, nargs="?", const=RESULTS, default=None,
                        help="write the section into benchmarks/RESULTS.md (or into PATH)")
    args = parser.parse_args()
    s = QUICK if args.quick else Settings()
    changes = {k: v for k, v in (("categories", args.categories and tuple(args.categories)),
                                 ("seeds", args.seeds and tuple(args.seeds)), ("steps", args.steps),
                                 ("workers", args.workers)) if v is not None}
    s = dataclasses.replace(s, **changes)
    for name, value in (("--steps", s.steps), ("--workers", s.workers)):
        if value < 1:
            parser.error(f"argument {name}: must be >= 1, got {value}")
    if min(s.seeds) < 0:
        parser.error("argument --seeds: seeds must be >= 0")
    folder = (args.results.parent if args.results else Path(tempfile.mkdtemp(prefix="minic3dm_tables_"))) / "figures"

    made_at = commit()  # before this run writes its figures into the working tree
    start = time.monotonic()
    todo, finished = jobs(s), []

    def report_done(r: dict) -> None:
        finished.append(r)
        what = "" if r["D"] is None else f" (Fig. 4, D = {r['D']})"
        print(f"done: {r['category']} seed {r['seed']}{what} ({len(finished)} of {len(todo)})", flush=True)

    done = pool_map(run_job, todo, s.workers, on_done=report_done)
    results = with_fig4(done, s)
    paths = figures(results, s, folder)
    text = report(results, s, paths, folder.parent, (time.monotonic() - start) / 60, args.quick, made_at,
                  done)
    print(text)
    if args.results:
        write_section(args.results, SECTION, text)
        tables = args.results.parent / TABLES_JSON
        write_text(tables, json.dumps(tables_json(results, s, args.quick, made_at), indent=1) + "\n")
        print(f"wrote the section to {args.results} and every row to {tables}")


if __name__ == "__main__":
    main()
