"""Benchmark of C3DM (issue 4, section 4): dense depth and canonical maps after minutes of CPU training.

Setting (per category, per seed):
1. Data: ``data_synth.make_dataset(category, n_train, seed=1000 + seed)`` for training and a
   fixed held-out set ``make_dataset(category, n_test, seed=7)`` of other instances, 64 x 64.
2. Teacher: ``minic3dm.teacher.fit_teacher`` (C3DPO) on the training keypoints only (orthographic: image-plane units from
   ``unproject_orthographic``; perspective: pixels and K), ``n_basis`` = ``--n-basis``
   (default ``minic3dm.teacher.teacher_basis``).
3. C3DM: the category's settings (``minic3dm.presets``: loss weights, features, networks),
   ``train_c3dm`` for ``--minutes`` of wall-clock training (rendering, teacher fit and
   evaluation not counted; ``--steps`` trains a fixed number of steps instead, which makes
   ablations comparable on a shared machine), fresh samples on by default (``--fresh-pool``; 0 trains on the
   fixed training set); the pools' teacher targets come from ``teacher.predict`` with
   ``--predict-refine-steps`` refinement steps.
4. Metrics on the held-out set, against the renderer's ground truth:
   - ``d_depth`` (paper protocol, ``minic3dm.evaluate.d_depth``, ``relative=True``: units of
     the ground-truth depth std inside the mask; the model's H/2 maps are read at the H x W
     pixels by ``minic3dm.model.upsample_maps``). Orthographic categories
     report the flip-forgiving variant (``flip=True``; the mirror ambiguity of orthography),
     for the model and the baselines alike.
   - baselines: the category's ground-truth template (``alpha = 0``) rendered with the
     model's predicted R and t ("template @ pred R"), and with the ground-truth R and t
     ("template @ GT R"). The predicted pose lives in the teacher's frame; the template is
     moved there by the similarity (reflection allowed) that best maps the template's
     keypoints onto the teacher's mean shape B*_0. Mask pixels the template misses take the
     depth of the nearest pixel it covers (``minic3dm.evaluate.baselines``).
   - canonical-map error (``canonical_map_error``, degrees), the orthogonal alignment fitted
     on 200 training images (``fit_kappa_alignment``) and applied to the held-out ones.
   - rotation error (degrees) after the same teacher-to-object frame alignment, and the
     texture error (mean absolute RGB error of C(kappa; beta) on the mask, App. B).
5. ``--ablations [NAME ...]``: the full loss stack against runs with one loss switched off (and
   with the other feature extractor than the category's own); no names: every ablation that
   changes something for the category.

Run: ``python benchmarks/bench_c3dm.py --category car --minutes 5 --seeds 0 1 2 [--ablations]``
(``--help`` for the rest). Prints a markdown table; ``--results benchmarks/RESULTS.md`` also
writes it into the "C3DM" section of that file.
"""
from __future__ import annotations

import argparse
import dataclasses
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from data_synth import get_category, make_dataset  # noqa: E402
from minic3dm.evaluate import (c3dm_predictions, canonical_map_error, d_depth, fit_kappa_alignment,  # noqa: E402
                               mean_shape_depth, teacher_frame)
from minic3dm.geometry import rotation_angle  # noqa: E402
from minic3dm.io import write_text  # noqa: E402
from minic3dm.losses import LossWeights  # noqa: E402
from minic3dm.presets import CATEGORY_FEATURES, CATEGORY_WEIGHTS, category_setup  # noqa: E402
from minic3dm.teacher import fit_teacher, teacher_basis  # noqa: E402
from minic3dm.sampling import synthetic_source  # noqa: E402
from minic3dm.train import TrainConfig, train_c3dm  # noqa: E402

SECTION = "## C3DM: {category}"
TEST_SEED = 7
ABLATIONS = {
    "no repro": ("weights", {"w_repro": 0.0}),
    "no percep": ("weights", {"w_percep": 0.0}),
    "no emb-align": ("weights", {"w_emb_align": 0.0}),
    "no mask": ("weights", {"w_mask": 0.0}),
    "no tex": ("weights", {"w_tex_photo": 0.0, "w_tex_percep": 0.0}),
    "photometric features": ("features", "photometric"),
    "filter-bank features": ("features", "filterbank"),
}
TARGETS = {"no repro": "d_depth", "no percep": "kappa err", "no emb-align": "kappa err", "no mask": "d_depth",
           "no tex": "tex err", "photometric features": "kappa err", "filter-bank features": "kappa err"}


def applies(variant: str, name: str) -> bool:
    """Whether an ablation changes anything for the category (not a loss it has off, not its own features)."""
    if variant == "no mask":
        return bool(CATEGORY_WEIGHTS[name].get("w_mask"))
    kind, change = ABLATIONS[variant]
    return kind != "features" or change != CATEGORY_FEATURES[name]


def benchmark_teacher(train, n_basis: int, seed: int, predict_refine_steps: int = 100):
    """The C3DPO teacher on the training keypoints (``minic3dm.teacher.fit_teacher``), set to
    refine each fresh pool's lifting for ``predict_refine_steps`` (the fit keeps its own).

    100 instead of the fit's 1500: face R* error 1.7 deg either way, car (D = 5) 29.2 vs 28.1
    deg, at 1.0 s instead of 5.5 s per 200 car samples (300 fresh samples, seed 1e9+5).
    """
    teacher = fit_teacher(train, n_basis, seed)
    return dataclasses.replace(teacher, config=dataclasses.replace(teacher.config, n_refine_steps=predict_refine_steps))


def stack(data, key: str) -> torch.Tensor:
    return torch.from_numpy(data.arrays[key])


@torch.no_grad()
def texture_error(model, data, batch: int = 50) -> torch.Tensor:
    """(N,) mean absolute RGB error of C(kappa; beta) on each image's mask, at map resolution (App. B)."""
    errors = []
    for start in range(0, len(data), batch):
        index = np.arange(start, min(start + batch, len(data)))
        images, masks = stack(data, "image")[index], stack(data, "mask")[index]
        out = model.reconstruct(images, masks)
        rendered = model.C(out.kappa, out.beta)  # (B, 3, H', W')
        target = F.interpolate(images, size=rendered.shape[-2:], mode="area")
        m = out.mask.float()
        errors.append(((rendered - target).abs().mean(1, keepdim=True) * m).sum((1, 2, 3)) / m.sum((1, 2, 3)))
    return torch.cat(errors)


def evaluate(model, category, teacher, train, test) -> dict:
    flip = test.camera == "orthographic"
    n_align = min(200, len(train))
    pred_train = c3dm_predictions(model, stack(train, "image")[:n_align], stack(train, "mask")[:n_align])
    Q = fit_kappa_alignment(pred_train["kappa"], stack(train, "kappa")[:n_align], stack(train, "mask")[:n_align])
    pred = c3dm_predictions(model, stack(test, "image"), stack(test, "mask"))
    gt_depth, mask, K = stack(test, "depth"), stack(test, "mask"), stack(test, "intrinsics")
    frame = teacher_frame(category, teacher)
    tmpl_pred = mean_shape_depth(category, pred["R"], pred["t"], K, test.camera, mask, frame)
    tmpl_gt = mean_shape_depth(category, stack(test, "R"), stack(test, "t"), K, test.camera, mask)
    Z = torch.diag(torch.tensor([1.0, 1.0, float(torch.linalg.det(frame.M).sign())]))  # orthographic mirror
    rot_err = torch.rad2deg(rotation_angle(pred["R"] @ frame.M, Z @ stack(test, "R"))).mean()
    depth_error = lambda d: float(d_depth(d, gt_depth, mask, flip=flip, relative=True).mean())
    return {"d_depth": depth_error(pred["depth"]), "tmpl pred R": depth_error(tmpl_pred),
            "tmpl GT R": depth_error(tmpl_gt),
            "kappa err": canonical_map_error(pred["kappa"], stack(test, "kappa"), mask, alignment=Q),
            "rot err": float(rot_err), "tex err": float(texture_error(model, test).mean())}


def run(args, category, train, test, teacher, seed: int, variant: str) -> dict:
    weights = dict(CATEGORY_WEIGHTS[args.category])
    setup = category_setup(args.category, train[0], teacher)
    if variant != "full":
        kind, change = ABLATIONS[variant]
        if kind == "weights":
            weights.update(change)
        else:
            setup["features"] = change
    config = TrainConfig(max_steps=args.steps, max_minutes=None if args.steps else args.minutes, seed=seed, weights=LossWeights(**weights),
                         fresh_pool=args.fresh_pool, fresh_every=args.fresh_every, progress=args.progress, **setup)
    source = synthetic_source(category, image_size=args.image_size) if args.fresh_pool else None
    start = time.monotonic()
    model = train_c3dm(train, teacher, config, fresh_source=source)
    minutes = (time.monotonic() - start) / 60
    return {"category": args.category, "variant": variant, "seed": seed, "steps": len(model.history),
            "minutes": minutes, **evaluate(model, category, teacher, train, test)}


COLUMNS = ("d_depth", "tmpl pred R", "tmpl GT R", "kappa err", "rot err", "tex err")


def table(rows) -> str:
    head = ("category", "variant", "seed", "steps") + COLUMNS
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 4 + "---:|" * len(COLUMNS)]
    groups = {}
    for r in rows:
        lines.append(f"| {r['category']} | {r['variant']} | {r['seed']} | {r['steps']} | "
                     + " | ".join(f"{r[c]:.3f}" if c != "kappa err" and c != "rot err" else f"{r[c]:.1f}"
                                  for c in COLUMNS) + " |")
        groups.setdefault((r["category"], r["variant"]), []).append(r)
    for (cat, variant), rs in groups.items():
        if len(rs) > 1:
            mean = {c: np.mean([r[c] for r in rs]) for c in COLUMNS}
            std = {c: np.std([r[c] for r in rs]) for c in COLUMNS}
            lines.append(f"| {cat} | {variant} | mean of {len(rs)} | {int(np.mean([r['steps'] for r in rs]))} | "
                         + " | ".join(f"{mean[c]:.3f} ± {std[c]:.3f}" for c in COLUMNS) + " |")
    return "\n".join(lines)


def write_section(path: Path, title: str, text: str) -> None:
    """Replaces (or appends) the section ``title`` of the results file, leaving the others alone."""
    lines = path.read_text().splitlines() if path.exists() else ["# Benchmark results"]
    out, skipping = [], False
    for line in lines:
        if line.startswith("## "):
            skipping = line.strip() == title
        if not skipping:
            out.append(line)
    write_text(path, "\n".join(out).rstrip() + "\n\n" + title + "\n\n" + text.rstrip() + "\n")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--category", choices=sorted(CATEGORY_WEIGHTS), default="car")
    parser.add_argument("--minutes", type=float, default=5.0, help="training wall-clock budget per run")
    parser.add_argument("--steps", type=int, default=None,
                        help="train for this many steps instead of --minutes (load-independent comparisons)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--ablations", nargs="*", choices=sorted(ABLATIONS), default=None,
                        help="also run these single-loss ablations (no names: all of them)")
    parser.add_argument("--ablation-seeds", type=int, nargs="+", default=None,
                        help="seeds of the ablation runs (default: the first of --seeds)")
    parser.add_argument("--n-train", type=int, default=2000)
    parser.add_argument("--n-test", type=int, default=200)
    parser.add_argument("--n-basis", type=int, default=None,
                        help="teacher basis size D (default: minic3dm.teacher.teacher_basis)")
    parser.add_argument("--fresh-pool", type=int, default=200, help="samples per fresh pool; 0: fixed training set")
    parser.add_argument("--fresh-every", type=int, default=40, help="steps between fresh pools")
    parser.add_argument("--predict-refine-steps", type=int, default=100,
                        help="refinement steps of teacher.predict on fresh pools (the fit keeps its own)")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--progress", action="store_true")
    parser.add_argument("--results", type=Path, default=None, help="write the table into this RESULTS.md")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    category = get_category(args.category)
    n_basis = args.n_basis or teacher_basis(category)
    test = make_dataset(category, args.n_test, seed=TEST_SEED, image_size=args.image_size, progress=False)
    rows = []
    if args.ablations is not None:
        chosen = args.ablations or list(ABLATIONS)
        args.ablations = [v for v in ABLATIONS if v in chosen and applies(v, args.category)]
        skipped = [v for v in chosen if v not in args.ablations]
        if skipped:
            print(f"skipped (no change for {args.category}): {', '.join(skipped)}", flush=True)
    variants = ["full"] + (args.ablations or [])
    ablation_seeds = args.ablation_seeds or args.seeds[:1]
    for seed in sorted(set(args.seeds) | (set(ablation_seeds) if args.ablations else set())):
        train = make_dataset(category, args.n_train, seed=1000 + seed, image_size=args.image_size, progress=False)
        start = time.monotonic()
        teacher = benchmark_teacher(train, n_basis, seed, args.predict_refine_steps)
        print(f"[{args.category} seed {seed}] teacher fitted in {(time.monotonic() - start) / 60:.1f} min",
              flush=True)
        for variant in variants:
            if (variant == "full" and seed not in args.seeds) or (variant != "full" and seed not in ablation_seeds):
                continue
            row = run(args, category, train, test, teacher, seed, variant)
            rows.append(row)
            print({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}, flush=True)

    text = table(rows)
    load = open("/proc/loadavg").read().split()[0] if Path("/proc/loadavg").exists() else "?"
    notes = [f"- command: `python benchmarks/bench_c3dm.py {' '.join(sys.argv[1:])}`",
             f"- {platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} thread(s); "
             f"load average at the end: {load}",
             f"- training {f'{args.steps} steps' if args.steps else f'{args.minutes} min'} per run, fresh pool {args.fresh_pool} every {args.fresh_every} steps; "
             f"teacher C3DPO with D = {n_basis}; held-out set: {args.n_test} images of new instances"]
    if args.ablations:
        notes.append("- ablation targets: " + ", ".join(f"{v} -> {m}" for v, m in TARGETS.items()))
    print(text)
    print("\n".join(notes))
    if args.results:
        write_section(args.results, SECTION.format(category=args.category), text + "\n\n" + "\n".join(notes))


if __name__ == "__main__":
    main()
