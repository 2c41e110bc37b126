"""The paper's Tables 1-2 and Figures 2-3 on synthetic data (issue 5, section 3), in one command.

    python benchmarks/reproduce_tables.py             # full run: about 60 min on 2 CPU cores
    python benchmarks/reproduce_tables.py --quick     # smoke run of every code path (a minute or two)

Fixed seeds, CPU, progress bars. Per category (car: perspective; face, bird: orthographic):

1. Data: ``make_dataset(category, n_train, seed=1000)`` (teacher fit, kappa bank, kappa
   alignment) and a held-out set ``make_dataset(category, n_test, seed=7)`` of other instances.
   C3DM itself trains on fresh pools (``synthetic_source``), as ``bench_c3dm.py`` does.
2. Teacher: ``minic3dm.teacher.fit_teacher`` (C3DPO) on the training keypoints, D = ``minic3dm.teacher.teacher_basis`` (car: 3), else the category's number of modes.
3. C3DM runs, each for ``--minutes`` of wall-clock training (``--steps`` for a fixed count):
   Table 1's variants (full and one loss off at a time) and a rigid C3DM (D = 0) trained under
   ``rigid_teacher``; for Figure 2 (``--fig2-category``) also C3DM with teachers of other D.
   Runs with fewer losses take more steps in the same minutes (the tables list the steps).
4. Metrics on the held-out set (``minic3dm.evaluate``):
   - ``d_pcl``: 360 deg cloud (``c3dm_clouds``, a bank of ``--points`` embeddings from training
     images) against ``--points`` points on the sample's mesh, ISOTROPICALLY normalised (see
     ``minic3dm.evaluate.baselines`` for why); Table 2 also gives App. E's per-axis version.
   - ``d_depth`` (``relative=True``: units of the ground-truth depth std in the mask; orthographic
     categories take the better of z and -z, for every method alike).
   - canonical-map error (degrees; alignment fitted on training images).
   - F-score curves (Figure 3) of the ICP-aligned clouds, thresholds in ground-truth units.

Table 1's "no basis" switches off the first term of Eq. (4) only (``LossWeights.w_basis = 0``):
the alpha and rotation terms of L_pr keep their weight.
"""
from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_c3dm import write_section  # noqa: E402
from data_synth import get_category, make_dataset  # noqa: E402
from minic3dm.evaluate import (ICPSettings, align_for_pcl, c3dm_clouds, c3dm_predictions,  # noqa: E402
                               canonical_map_error, chamfer, d_depth, fit_kappa_alignment, fscore_curve, gt_cloud,
                               keypoint_clouds, mean_shape_depth, rigid_teacher, teacher_frame, template_points)
from minic3dm.io import save_figure  # noqa: E402
from minic3dm.losses import LossWeights  # noqa: E402
from minic3dm.nrsfm.c3dpo import C3DPOConfig  # noqa: E402
from minic3dm.presets import category_setup, category_weights  # noqa: E402
from minic3dm.sampling import synthetic_source  # noqa: E402
from minic3dm.teacher import fit_teacher as fit_c3dpo_teacher, lift, teacher_basis  # noqa: E402
from minic3dm.train import TrainConfig, train_c3dm  # noqa: E402

TRAIN_SEED, TEST_SEED, RUN_SEED = 1000, 7, 0
VARIANTS = ("no repro", "no basis", "no percep", "no emb-align", "full")
THRESHOLDS = np.linspace(0.02, 1.0, 50)  # F-score thresholds, ground-truth units
F_AT = 0.2  # the F-score threshold of Table 2


@dataclasses.dataclass
class Settings:
    """Sizes of the run; ``QUICK`` is the smoke-test version.

    Attributes:
        categories: the categories of the tables; n_train / n_test: rendered training images
            and held-out images of new instances; image_size: H = W.
        minutes / steps: the training budget of every run (wall clock, or a step count).
        fresh_pool / fresh_every: fresh samples per pool and steps between pools (``TrainConfig``).
        teacher_steps / teacher_refine_steps: C3DPO's two stages (None: ``C3DPOConfig``'s).
        predict_refine_steps: refinement steps when the teacher lifts fresh samples.
        points: points per cloud for d_pcl; n_align: training images for the kappa alignment.
        fig2_category / fig2_extra_D: Figure 2's category and basis sizes beyond 0 and the default.
        n_init / icp: ICP initialisations and settings (``minic3dm.evaluate.d_pcl``).
    """

    categories: tuple = ("car", "face", "bird")
    n_train: int = 2000  # C3DPO on car needs ~2000 frames (notebook 3)
    n_test: int = 20
    image_size: int = 64
    minutes: float = 1.75
    steps: int | None = None
    fresh_pool: int = 200
    fresh_every: int = 40
    teacher_steps: int | None = None  # None: the C3DPOConfig defaults
    teacher_refine_steps: int | None = None
    predict_refine_steps: int = 100  # as bench_c3dm: ~1 deg of R* for a fifth of the time
    points: int = 1000
    n_align: int = 100
    fig2_category: str = "car"
    fig2_extra_D: tuple = (1, 10)
    n_init: int = 48
    icp: ICPSettings = dataclasses.field(default_factory=ICPSettings)


QUICK = Settings(n_train=40, n_test=2, steps=2, fresh_pool=10, fresh_every=2, teacher_steps=20, teacher_refine_steps=10,
                 predict_refine_steps=5, points=150, n_align=10, fig2_extra_D=(2,), n_init=4,
                 icp=ICPSettings(n_coarse=50, coarse_iter=2, n_refine=1, n_fine=100, max_iter=5))


def variant_weights(name: str, variant: str) -> LossWeights:
    """The category's weights (``minic3dm.presets``) with the variant's loss switched off."""
    w = category_weights(name)
    if variant == "no repro":
        return dataclasses.replace(w, w_repro=0.0)
    if variant == "no basis":
        return dataclasses.replace(w, w_basis=0.0)
    if variant == "no percep":
        return dataclasses.replace(w, w_percep=0.0)
    if variant == "no emb-align":
        return dataclasses.replace(w, w_emb_align=0.0)
    return w


def arrays(data, key: str) -> torch.Tensor:
    return torch.from_numpy(data.arrays[key])


def fit_teacher(data, n_basis: int, s: Settings):
    overrides = {k: v for k, v in (("n_steps", s.teacher_steps), ("n_refine_steps", s.teacher_refine_steps)) if v}
    teacher = fit_c3dpo_teacher(data, n_basis, RUN_SEED, dataclasses.replace(C3DPOConfig(), **overrides))
    # Fresh pools are lifted with fewer refinement steps than the fit (bench_c3dm.py measured the cost).
    return dataclasses.replace(teacher, config=dataclasses.replace(teacher.config,
                                                                   n_refine_steps=s.predict_refine_steps))


def score_cloud(job):
    """(d_pcl, F-score curve) of one cloud: one ICP alignment serves both. Runs in worker processes."""
    pred, gt, n_init, icp, with_curve = job
    aligned = align_for_pcl(pred, gt, n_init=n_init, icp=icp)
    return chamfer(aligned, gt), (fscore_curve(aligned, gt, THRESHOLDS) if with_curve else None)


class Scorer:
    """Scores lists of clouds, in ``workers`` processes (ICP is the slow part of the evaluation)."""

    def __init__(self, s: Settings, workers: int):
        self.s = s
        self.pool = ProcessPoolExecutor(workers, mp_context=get_context("spawn")) if workers > 1 else None

    def __call__(self, preds, gts, with_curve: bool = True) -> dict:
        jobs = [(np.asarray(p, dtype=np.float64), g, self.s.n_init, self.s.icp, with_curve) for p, g in zip(preds, gts)]
        results = list(self.pool.map(score_cloud, jobs) if self.pool else map(score_cloud, jobs))
        out = {"d_pcl": float(np.mean([r[0] for r in results]))}
        if with_curve:
            out["curve"] = np.mean([r[1] for r in results], axis=0)
        return out


@dataclasses.dataclass
class Context:
    """One category's data, ground truth and teacher."""

    name: str
    category: object
    train: object
    test: object
    teacher: object
    teacher_minutes: float
    gt_iso: list
    gt_axis: list

    @property
    def flip(self) -> bool:
        return self.test.camera == "orthographic"

    def depth_error(self, depth: torch.Tensor) -> float:
        return float(d_depth(depth, arrays(self.test, "depth"), arrays(self.test, "mask"), flip=self.flip,
                             relative=True).mean())


def prepare(name: str, s: Settings) -> Context:
    category = get_category(name)
    train = make_dataset(category, s.n_train, seed=TRAIN_SEED, image_size=s.image_size, progress=False)
    test = make_dataset(category, s.n_test, seed=TEST_SEED, image_size=s.image_size, progress=False)
    start = time.monotonic()
    teacher = fit_teacher(train, teacher_basis(category), s)
    teacher_minutes = (time.monotonic() - start) / 60
    V, R, t, faces = arrays(test, "mesh_vertices"), arrays(test, "R"), arrays(test, "t"), test.mesh_faces
    gt_iso = [gt_cloud(V[i], faces, s.points, seed=i) for i in range(len(test))]
    gt_axis = [gt_cloud(V[i], faces, s.points, seed=i, per_axis=True, R=R[i], t=t[i]) for i in range(len(test))]
    return Context(name, category, train, test, teacher, teacher_minutes, gt_iso, gt_axis)


def train_run(ctx: Context, teacher, weights: LossWeights, s: Settings):
    config = TrainConfig(max_steps=s.steps, max_minutes=None if s.steps else s.minutes, seed=RUN_SEED, weights=weights,
                         fresh_pool=s.fresh_pool, fresh_every=s.fresh_every, progress=True,
                         **category_setup(ctx.name, ctx.train[0], teacher))
    start = time.monotonic()
    model = train_c3dm(ctx.train, teacher, config, fresh_source=synthetic_source(ctx.category, s.image_size))
    return model, (time.monotonic() - start) / 60


def evaluate_model(model, ctx: Context, s: Settings, scorer: Scorer, per_axis: bool = False) -> dict:
    images, masks = arrays(ctx.test, "image"), arrays(ctx.test, "mask")
    n = min(s.n_align, len(ctx.train))
    train_images, train_masks = arrays(ctx.train, "image")[:n], arrays(ctx.train, "mask")[:n]
    Q = fit_kappa_alignment(c3dm_predictions(model, train_images, train_masks)["kappa"],
                            arrays(ctx.train, "kappa")[:n], train_masks)
    bank = model.kappa_bank(train_images, train_masks, s.points, torch.Generator().manual_seed(RUN_SEED))
    pred = c3dm_predictions(model, images, masks)
    start = time.monotonic()
    clouds = c3dm_clouds(model, images, masks, bank)
    infer_ms = 1000 * (time.monotonic() - start) / len(images)
    row = {"pred": pred, "infer_ms": infer_ms, "d_depth": ctx.depth_error(pred["depth"]),
           "kappa err": canonical_map_error(pred["kappa"], arrays(ctx.test, "kappa"), masks, alignment=Q),
           **scorer(clouds, ctx.gt_iso)}
    if per_axis:
        row["d_pcl axis"] = scorer(clouds, ctx.gt_axis, with_curve=False)["d_pcl"]
    return row


def evaluate_baselines(ctx: Context, full: dict, s: Settings, scorer: Scorer) -> dict:
    """Table 2's baselines (``minic3dm.evaluate.baselines``); ``full`` holds C3DM's predictions."""
    test, cat = ctx.test, ctx.category
    V, faces = arrays(test, "mesh_vertices"), test.mesh_faces
    K, mask, camera = arrays(test, "intrinsics"), arrays(test, "mask"), test.camera
    resampled = [gt_cloud(V[i], faces, s.points, seed=10_000 + i) for i in range(len(test))]
    template = [template_points(cat, s.points, seed=20_000 + i).numpy() for i in range(len(test))]  # not the GT seeds
    lifted = lift(ctx.teacher, test)
    sparse = {"teacher mean shape (K keypoints)": keypoint_clouds(lifted, mean_only=True),
              "C3DPO keypoints only (K)": keypoint_clouds(lifted)}
    frame = teacher_frame(cat, ctx.teacher)
    both = lambda clouds: {**scorer(clouds, ctx.gt_iso), "d_pcl axis": scorer(clouds, ctx.gt_axis, False)["d_pcl"]}
    rows = {"ground-truth surface (resampled)": {**both(resampled), "d_depth": None}}
    template_scores = both(template)  # d_pcl searches the pose: one number for both template rows
    rows["template (alpha = 0) @ GT R"] = {**template_scores, "d_depth": ctx.depth_error(
        mean_shape_depth(cat, arrays(test, "R"), arrays(test, "t"), K, camera, mask))}
    rows["template @ C3DM R"] = {**template_scores, "d_depth": ctx.depth_error(
        mean_shape_depth(cat, full["pred"]["R"], full["pred"]["t"], K, camera, mask, frame=frame))}
    for label, clouds in sparse.items():
        rows[label] = {**both(clouds), "d_depth": None}
    return rows


def fmt(x, digits: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def table1(results: dict) -> str:
    lines = ["| category | variant | steps | train min | d_pcl | d_depth | kappa err (deg) |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for cat, res in results.items():
        for v in VARIANTS:
            r = res["runs"][v]
            lines.append(f"| {cat} | {v} | {r['steps']} | {r['minutes']:.2f} | {fmt(r['d_pcl'])} | {fmt(r['d_depth'])} "
                         f"| {r['kappa err']:.1f} |")
    return "\n".join(lines)


def table2(results: dict) -> str:
    lines = [f"| category | method | d_pcl | d_pcl (App. E per-axis) | F@{F_AT} | d_depth |",
             "|---|---|---:|---:|---:|---:|"]
    i_f = int(np.argmin(np.abs(THRESHOLDS - F_AT)))
    for cat, res in results.items():
        for label, r in res["table2"].items():
            lines.append(f"| {cat} | {label} | {fmt(r['d_pcl'])} | {fmt(r['d_pcl axis'])} | {fmt(r['curve'][i_f])} "
                         f"| {fmt(r['d_depth'])} |")
    return "\n".join(lines)


def timing(results: dict) -> str:
    lines = ["| category | teacher fit (min) | C3DM runs | train min / run | steps / run | inference (ms / image) |",
             "|---|---:|---:|---:|---:|---:|"]
    for cat, res in results.items():
        runs = res["all_runs"]
        mean = lambda key: np.mean([r[key] for r in runs])
        lines.append(f"| {cat} | {res['teacher_minutes']:.2f} | {len(runs)} | {mean('minutes'):.2f} | {mean('steps'):.0f} "
                     f"| {mean('infer_ms'):.1f} |")
    return "\n".join(lines)


def figures(results: dict, fig2_category: str, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    if fig2_category in results:
        points = sorted(results[fig2_category]["fig2"].items())
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        ax.plot([D for D, _ in points], [r["d_pcl"] for _, r in points], "o-", label="C3DM")
        ax.axhline(results[fig2_category]["table2"]["template (alpha = 0) @ GT R"]["d_pcl"], ls="--", c="gray",
                   label="template (alpha = 0)")
        ax.set(xlabel="basis size D (0: rigid)", ylabel="d_pcl", title=f"Figure 2 analogue: {fig2_category}")
        ax.legend()
        fig.tight_layout()
        paths.append(out / "fig2_dpcl_vs_D.png")
        save_figure(paths[-1], fig)
    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 3.4), squeeze=False)
    for ax, (cat, res) in zip(axes[0], results.items()):
        for label, r in res["table2"].items():
            if label != "template @ C3DM R":  # the same cloud as the GT-posed template
                ax.plot(THRESHOLDS, r["curve"], label=label)
        ax.set(xlabel="threshold (ground-truth units)", ylabel="F-score", title=cat, ylim=(0, 1.02))
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Figure 3 analogue: F-score of the aligned point clouds")
    fig.tight_layout()
    paths.append(out / "fig3_fscore.png")
    save_figure(paths[-1], fig)
    return paths


def run_category(name: str, s: Settings, scorer: Scorer, bar) -> dict:
    ctx = prepare(name, s)
    bar.update(1)
    res = {"teacher_minutes": ctx.teacher_minutes, "runs": {}, "fig2": {}, "all_runs": []}
    for variant in VARIANTS:
        bar.set_description(f"{name}: {variant}")
        model, minutes = train_run(ctx, ctx.teacher, variant_weights(name, variant), s)
        res["runs"][variant] = {"steps": len(model.history), "minutes": minutes,
                                **evaluate_model(model, ctx, s, scorer, per_axis=variant == "full")}
        bar.update(1)
    bar.set_description(f"{name}: rigid")
    model, minutes = train_run(ctx, rigid_teacher(ctx.teacher), variant_weights(name, "full"), s)
    rigid = {"steps": len(model.history), "minutes": minutes, **evaluate_model(model, ctx, s, scorer, per_axis=True)}
    bar.update(1)
    full = res["runs"]["full"]
    res["table2"] = {**evaluate_baselines(ctx, full, s, scorer), "rigid C3DM (D = 0)": rigid, "C3DM": full}
    res["all_runs"] = list(res["runs"].values()) + [rigid]
    if name == s.fig2_category:
        res["fig2"] = {0: rigid, teacher_basis(ctx.category): full}
        for D in s.fig2_extra_D:
            bar.set_description(f"{name}: D = {D}")
            model, minutes = train_run(ctx, fit_teacher(ctx.train, D, s), variant_weights(name, "full"), s)
            res["fig2"][D] = {"steps": len(model.history), "minutes": minutes, **evaluate_model(model, ctx, s, scorer)}
            res["all_runs"].append(res["fig2"][D])
            bar.update(1)
    return res


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: tiny sets, 2 steps per run")
    parser.add_argument("--categories", nargs="+", choices=("car", "face", "bird"), default=None)
    parser.add_argument("--minutes", type=float, default=None, help="training wall-clock per run (default 1.75)")
    parser.add_argument("--steps", type=int, default=None, help="train this many steps per run instead of --minutes")
    parser.add_argument("--n-train", type=int, default=None)
    parser.add_argument("--n-test", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--workers", type=int, default=None, help="processes for ICP (default: --threads; quick: 1)")
    parser.add_argument("--results", type=Path, default=None,
                        help="results file (default benchmarks/RESULTS.md; --quick: a temporary folder)")
    args = parser.parse_args()
    s = dataclasses.replace(QUICK if args.quick else Settings())
    for field, value in (("categories", args.categories and tuple(args.categories)), ("minutes", args.minutes),
                         ("steps", args.steps), ("n_train", args.n_train), ("n_test", args.n_test)):
        if value is not None:
            setattr(s, field, value)
    if args.minutes is not None and args.steps is None:
        s.steps = None
    for name, value, least in (("--n-train", s.n_train, 10), ("--n-test", s.n_test, 1), ("--threads", args.threads, 1),
                               ("--steps", 1 if s.steps is None else s.steps, 1)):
        if value < least:
            parser.error(f"argument {name}: must be >= {least}, got {value}"
                         + (" (a batch holds 10 distinct instances)" if name == "--n-train" else ""))
    if not s.minutes > 0:
        parser.error(f"argument --minutes: must be > 0, got {s.minutes}")
    results_path = args.results or (Path(tempfile.gettempdir()) / "minic3dm_quick" / "RESULTS.md" if args.quick
                                    else Path(__file__).resolve().parent / "RESULTS.md")
    results_path.parent.mkdir(parents=True, exist_ok=True)
    figure_dir = results_path.parent / "figures"
    torch.set_num_threads(args.threads)
    workers = args.workers or (1 if args.quick else args.threads)

    start = time.monotonic()
    scorer = Scorer(s, workers)
    n_jobs = sum(1 + len(VARIANTS) + 1 + (len(s.fig2_extra_D) if c == s.fig2_category else 0) for c in s.categories)
    results = {}
    with tqdm(total=n_jobs, desc="reproduce_tables") as bar:
        for name in s.categories:
            results[name] = run_category(name, s, scorer, bar)
    paths = figures(results, s.fig2_category, figure_dir)
    total = (time.monotonic() - start) / 60

    load = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").exists() else "?"
    budget = f"{s.steps} steps" if s.steps else f"{s.minutes} min"
    notes = "\n".join([
        f"- command: `python benchmarks/reproduce_tables.py {' '.join(sys.argv[1:])}`; whole run {total:.1f} min wall",
        f"- {platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} torch thread(s), "
        f"{workers} ICP process(es); load average at the end: {load}",
        f"- per category: teacher C3DPO on {s.n_train} training images (D = minic3dm.teacher.teacher_basis: car 3, else the category's modes), C3DM {budget} "
        f"per run on fresh pools of {s.fresh_pool} every {s.fresh_every} steps, seed {RUN_SEED}; held-out set: "
        f"{s.n_test} images of new instances (seed {TEST_SEED})",
        f"- d_pcl: {s.points} predicted and {s.points} ground-truth points, ground truth isotropically normalised "
        "(zero mean, total variance 3; `minic3dm/evaluate/baselines.py` explains why not per axis); d_depth in "
        "ground-truth depth stds, best of z / -z for the orthographic face and bird"])
    see = "\n\n- setting, command and machine: see \"Run time of the paper tables\""
    sections = {
        "## Table 1 analogue: C3DM ablations (synthetic)": table1(results) + see + (
            "\n- \"no basis\": the first term of Eq. (4) switched off (LossWeights.w_basis = 0)"),
        "## Table 2 analogue: baselines vs C3DM (synthetic)": table2(results) + see + (
            "\n- the template rows share d_pcl (ICP searches the pose); sparse keypoint sets have no depth map (n/a);"
            " the resampled ground-truth surface is Chamfer's sampling floor (and the per-axis protocol's floor)"),
        "## Figures 2-3 analogues (synthetic)": "\n".join(
            f"![{p.stem}]({p.relative_to(results_path.parent).as_posix()})" for p in paths) + see,
        "## Run time of the paper tables": timing(results) + "\n\n" + notes,
    }
    for title, text in sections.items():
        write_section(results_path, title, text)
    print("\n\n".join(f"{t}\n\n{x}" for t, x in sections.items()))
    print(f"\nwrote {results_path} and {', '.join(map(str, paths))} in {total:.1f} min")
    if scorer.pool:
        scorer.pool.shutdown()


if __name__ == "__main__":
    main()
