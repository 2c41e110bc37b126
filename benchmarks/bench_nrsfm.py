"""Benchmark of the NR-SFM methods of ``minic3dm.nrsfm`` on ``data_synth`` keypoints.

Settings: the built-in categories ``car`` (perspective camera), ``face`` and ``bird``
(orthographic), the occlusion-heavy rigid ``data_synth.spiky`` ball (1000 frames, 3-7 of 12
keypoints visible per view, orthographic and perspective; C3DPO rigid, D = 0), each clean and with detector-like corruption (Gaussian keypoint noise and
random dropout of visible keypoints, applied to the same rendered scenes with
``data_synth.corruption.corrupt_keypoints``; frames left with fewer than 3 visible keypoints
are dropped), and the random-view low-rank benchmark
(``data_synth.lowrank.random_lowrank_keypoints()`` defaults: 15 keypoints, 4 modes of 30%,
uniform SO(3) views, orthographic, 2000 frames).

Methods: flat depth; rigid Tomasi-Kanade (only where every keypoint is visible); EM-PPCA;
C3DPO (``fit_c3dpo`` with its default ``C3DPOConfig`` but ``n_basis``); on the low-rank
benchmark also C3DPO without its refinement stage (``n_refine_steps=0``).

Inputs: orthographic keypoints are converted from pixels to canonical image-plane units
(``unproject_orthographic``), so every method and the ground truth share units. For ``car``
the orthographic baselines read calibrated coordinates ``(K^-1 [y; 1])_xy`` and C3DPO reads
pixels and intrinsics; its errors are scale-aligned per sample (``scale_align=True``), as
the perspective reconstruction has an overall scale ambiguity.

Metrics (``minic3dm.nrsfm.metrics``): normalised error = camera-frame MPJPE after centring and
the best of the depth flip, divided by the ground truth's RMS radius; PA-MPJPE (similarity
alignment, proper rotations only) in canonical units, after the better of one depth flip shared
by all frames (orthographic NR-SFM cannot tell a reconstruction from its global mirror image,
and PA-MPJPE does not forgive reflections); fit time, process CPU and wall clock (the wall
time of a fit on idle cores is what a user waits; on a shared machine the CPU time is the
steadier measure).

Reliability (``--reliability``): the teacher exactly as C3DM gets it (``minic3dm.teacher.fit_teacher``
with the category's D and the default ``C3DPOConfig``) on data seeds 0-9 of each category (teacher
seed 0), then teacher seeds 0-2 on the data seed with the largest error. Rotation error: the angle
between the teacher's ``R*`` and the true rotations after the best global rotation
(``metrics.rotation_error``; a mirrored fit is not forgiven: C3DM trained on it fails). Beside it,
the ground truth's own floor (``rotation_floor``): deformations that turn many keypoints together
(the bird's head) move the rotation that keypoints alone can recover away from the body's.

Run: ``python benchmarks/bench_nrsfm.py`` (about 30 CPU minutes; ``--workers 2`` runs the
categories side by side); ``--help``. ``--results benchmarks/RESULTS.md`` writes the table into the
section "NR-SFM" (with ``--reliability``: "NR-SFM reliability: the teacher over data seeds").
"""
from __future__ import annotations

import argparse
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from data_synth.corruption import corrupt_keypoints
from data_synth.dataset import make_dataset
from data_synth.lowrank import random_lowrank_keypoints
from data_synth.spiky import spiky
from minic3dm.geometry import unproject_orthographic
from minic3dm.nrsfm.c3dpo import C3DPOConfig, fit_c3dpo
from minic3dm.nrsfm.empca import fit_empca
from minic3dm.nrsfm.factorization import fit_rigid_factorization
from minic3dm.nrsfm.metrics import flat_depth_baseline, normalised_error, pa_mpjpe, rotation_error
from minic3dm import recipes
from minic3dm.teacher import fit_teacher

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results_page import provenance, write_section  # noqa: E402  (same folder)
from workers import pool_map  # noqa: E402

SECTION = "## NR-SFM"
RELIABILITY_SECTION = "## NR-SFM reliability: the teacher over data seeds"

N_BASIS = {"car": 4, "face": 8, "bird": 8, "lowrank": 4, "spiky-orthographic": 0, "spiky-perspective": 0}
SPIKY_FRAMES = 1000  # the occlusion-heavy rigid category (data_synth.spiky): 3-7 of 12 keypoints per view


def category_setting(name: str, n: int, seed: int, noise: float, dropout: float):
    """Renders ``n`` frames of a built-in category; returns the clean and corrupted settings,
    each a dict with keypoints, visibility, ground truth and camera."""
    if name.startswith("spiky-"):
        dataset = make_dataset(spiky(name.split("-")[1]), SPIKY_FRAMES, seed=seed, progress=False)
    else:
        dataset = make_dataset(name, n, seed=seed, progress=False)
    arrays, perspective = dataset.arrays, dataset.meta["camera"] == "perspective"
    y = torch.from_numpy(arrays["keypoints"])
    v = torch.from_numpy(arrays["keypoint_visibility"])
    K = torch.from_numpy(arrays["intrinsics"])
    X = torch.from_numpy(arrays["keypoints_3d"])
    rng = np.random.default_rng([seed, 1])
    noisy = [corrupt_keypoints(a, b, rng, noise, dropout) for a, b in zip(arrays["keypoints"],
                                                                           arrays["keypoint_visibility"])]
    y_noisy = torch.from_numpy(np.stack([a for a, _ in noisy]))
    v_noisy = torch.from_numpy(np.stack([b for _, b in noisy]))
    keep = v_noisy.sum(1) >= 3  # the metrics and EM-PPCA need a few visible keypoints per frame
    return [dict(name=name, corruption="clean", y=y, v=v, K=K, X=X, perspective=perspective),
            dict(name=name, corruption=f"noise {noise:g} px, dropout {dropout:g}", y=y_noisy[keep], v=v_noisy[keep],
                 K=K[keep], X=X[keep], perspective=perspective)]


def lowrank_setting():
    d = random_lowrank_keypoints()
    N = len(d["keypoints"])
    return dict(name="lowrank", corruption="clean", y=d["keypoints"], v=d["visibility"], K=torch.eye(3).expand(N, 3, 3),
                X=d["keypoints_3d"], perspective=False)


def orthographic_input(s):
    """(N, K, 2) keypoints in canonical image-plane units (perspective: calibrated coordinates)."""
    y = torch.where(s["v"][..., None], s["y"], torch.zeros_like(s["y"]))
    if not s["perspective"]:
        return unproject_orthographic(y, s["K"])
    h = torch.cat([y, torch.ones_like(y[..., :1])], dim=-1)
    calibrated = torch.linalg.solve(s["K"], h.transpose(1, 2)).transpose(1, 2)
    return calibrated[..., :2] / calibrated[..., 2:]


def timed(fit):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fit()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def run_setting(s, args):
    """Fits every method to one setting; returns table rows."""
    y_ortho, v, X, n_basis = orthographic_input(s), s["v"], s["X"], N_BASIS[s["name"]]
    flip = torch.tensor([1.0, 1.0, -1.0])
    score = lambda P: (normalised_error(P, X, v, scale_align=s["perspective"]).mean().item(),
                       min(pa_mpjpe(P, X, v).mean().item(), pa_mpjpe(P * flip, X, v).mean().item()))
    fits = [("flat depth", lambda: flat_depth_baseline(y_ortho))]
    if bool(v.all()):
        fits.append(("rigid Tomasi-Kanade", lambda: fit_rigid_factorization(y_ortho, v).keypoints_3d))
    em_basis = max(n_basis, 1)  # EM-PPCA needs a deformation mode
    fits.append((f"EM-PPCA (D={em_basis})", lambda: fit_empca(y_ortho, v, n_basis=em_basis, seed=args.seed).keypoints_3d))
    camera = s["K"] if s["perspective"] else "orthographic"
    y_c3dpo = s["y"] if s["perspective"] else y_ortho
    config = C3DPOConfig(n_basis=n_basis, seed=args.seed)
    if args.c3dpo_steps is not None:
        config.n_steps = args.c3dpo_steps
    fits.append((f"C3DPO (D={n_basis})", lambda: fit_c3dpo(y_c3dpo, v, camera=camera, config=config,
                                                          progress=False).keypoints_3d))
    if s["name"] == "lowrank":
        stage1 = C3DPOConfig(**{**config.__dict__, "n_refine_steps": 0})
        fits.append((f"C3DPO without refinement (D={n_basis})",
                     lambda: fit_c3dpo(y_c3dpo, v, camera=camera, config=stage1, progress=False).keypoints_3d))
    rows = []
    for method, fit in fits:
        P, wall, cpu = timed(fit)
        error, pa = score(P)
        rows.append((s["name"], "perspective" if s["perspective"] else "orthographic", s["corruption"], method,
                     error, pa, wall, cpu))
        print(f"  {s['name']:8s} {s['corruption']:28s} {method:34s} error {error:.4f}  PA {pa:.4f}  "
              f"{wall:6.1f} s", file=sys.stderr, flush=True)
    return rows


def reliability_row(name: str, data_seed: int, teacher_seed: int, n: int) -> tuple:
    """One teacher fit as C3DM gets it; returns (category, data seed, teacher seed, mean and median
    rotation error in degrees, normalised error, wall and CPU seconds)."""
    dataset = make_dataset(name, n, seed=data_seed, progress=False)
    perspective = dataset.meta["camera"] == "perspective"
    teacher, wall, cpu = timed(lambda: fit_teacher(dataset, recipes.get(name).n_basis, seed=teacher_seed))
    angles = rotation_error(teacher.R.cpu(), torch.from_numpy(dataset.arrays["R"]))
    X, v = torch.from_numpy(dataset.arrays["keypoints_3d"]), torch.from_numpy(dataset.arrays["keypoint_visibility"])
    error = normalised_error(teacher.keypoints_3d.cpu(), X, v, scale_align=perspective).mean().item()
    row = (name, data_seed, teacher_seed, angles.mean().item(), angles.median().item(), error, wall, cpu)
    print("  {} data seed {} teacher seed {}: R* error mean {:.1f} median {:.1f} deg, normalised error {:.3f}, "
          "{:.0f} s wall, {:.0f} s CPU".format(*row), file=sys.stderr, flush=True)
    return row


def rotation_floor(dataset) -> float:
    """Mean angle (deg) between each frame's true rotation and the rotation that best aligns its
    true deformed keypoints to the true mean shape (orthogonal Procrustes, det +1): how far the
    deformations alone move "the" rotation of a frame, a floor for any keypoint-only estimate."""
    X = torch.from_numpy(dataset.arrays["keypoints_3d"]).double()
    R = torch.from_numpy(dataset.arrays["R"]).double()
    t = torch.from_numpy(dataset.arrays["t"]).double()
    canonical = (X - t[:, None]) @ R  # R^T (X - t), row vectors: (N, K, 3)
    canonical = canonical - canonical.mean(1, keepdim=True)
    U, _, Vh = torch.linalg.svd(canonical.mean(0).T @ canonical)  # (N, 3, 3) cross-covariances
    flip = torch.ones(len(X), 3, dtype=X.dtype)
    flip[:, 2] = torch.det(U @ Vh).sign()
    Q = U @ torch.diag_embed(flip) @ Vh  # rotates each deformed shape onto the mean shape
    return rotation_error((R @ Q.transpose(1, 2)).float(), R.float()).mean().item()


def reliability_job(job: tuple, n: int, threads: int) -> tuple:
    """``reliability_row`` of ``job`` = (category, data seed, teacher seed) with ``threads`` torch threads."""
    torch.set_num_threads(threads)
    return reliability_row(*job, n)


def reliability_table(rows: list[tuple], categories: list[str], data_seeds: list[int]) -> str:
    """One line per data seed, one column per category (teacher seed 0)."""
    cell = {(r[0], r[1]): r for r in rows if r[2] == 0}
    header = " | ".join(f"{c}: R* mean / median (deg), norm. err, CPU s / wall s" for c in categories)
    lines = [f"| data seed | {header} |",
             "|---|" + "---|" * len(categories)]
    for seed in data_seeds:
        lines.append(f"| {seed} | " + " | ".join("{3:.1f} / {4:.1f}, {5:.3f}, {7:.0f} / {6:.0f}".format(*cell[c, seed])
                                                for c in categories) + " |")
    return "\n".join(lines)


def reliability(args) -> None:
    first = pool_map(partial(reliability_job, n=args.n, threads=args.threads),
                     [(name, seed, 0) for name in args.categories for seed in args.data_seeds], args.workers)
    worst = {name: max((r for r in first if r[0] == name), key=lambda r: r[3])[1] for name in args.categories}
    others = pool_map(partial(reliability_job, n=args.n, threads=args.threads),
                      [(name, worst[name], t) for name in args.categories for t in (1, 2)], args.workers)
    rows = first + others
    notes = []
    for name in args.categories:
        by_teacher = [r[3] for r in rows if r[0] == name and r[1] == worst[name]]
        floor = rotation_floor(make_dataset(name, args.n, seed=args.data_seeds[0], progress=False))
        mine = [r for r in rows if r[0] == name]
        worst_error = max(r[3] for r in mine if r[2] == 0)
        notes.append(f"- {name}: worst mean R* error over the data seeds {worst_error:.1f} deg; "
                     f"teacher seeds 0 / 1 / 2 on its worst data seed {worst[name]}: "
                     + " / ".join(f"{a:.1f}" for a in by_teacher)
                     + f" deg; the ground truth's own rotation floor (`rotation_floor`, data seed "
                     f"{args.data_seeds[0]}) {floor:.1f} deg; fit {min(r[7] for r in mine):.0f}-"
                     f"{max(r[7] for r in mine):.0f} CPU s, {min(r[6] for r in mine):.0f}-"
                     f"{max(r[6] for r in mine):.0f} s wall")
    text = "\n".join(provenance("benchmarks/bench_nrsfm.py", args.threads) + [
        f"- `fit_teacher` with the recipe's D ({', '.join(f'{c} {recipes.get(c).n_basis}' for c in args.categories)}), "
        f"{args.n} frames, teacher seed 0, {args.workers} worker(s). R* error: the angle to the true rotations after "
        "one best global rotation (mirrors not forgiven)", "",
        reliability_table(rows, args.categories, args.data_seeds), ""] + notes)
    print(text)
    if args.results:
        write_section(args.results, RELIABILITY_SECTION, text)


def category_job(name: str, args) -> list[tuple]:
    """Every setting of one category (``lowrank``: the random-view benchmark): table rows."""
    torch.set_num_threads(args.threads)
    settings = [lowrank_setting()] if name == "lowrank" else category_setting(name, args.n, args.seed, args.noise,
                                                                              args.dropout)
    return [row for setting in settings for row in run_setting(setting, args)]


def compact_table(rows: list[tuple]) -> tuple[str, list[str]]:
    """One line per setting: flat depth, EM-PPCA and C3DPO side by side, and a line counting C3DPO's wins;
    the other methods as lines of text."""
    lines = ["| data | camera | corruption | D | flat depth | EM-PPCA | C3DPO | C3DPO CPU s | C3DPO wall s |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    others, settings, wins = [], list(dict.fromkeys(r[:3] for r in rows)), 0
    for data, camera, corruption in settings:
        mine = {r[3].split(" (D=")[0]: r for r in rows if r[:3] == (data, camera, corruption)}
        flat, em, c3dpo = mine["flat depth"], mine["EM-PPCA"], mine["C3DPO"]
        wins += c3dpo[4] < em[4]
        best = "**{:.3f}** ({:.3f})" if c3dpo[4] < em[4] else "{:.3f} ({:.3f})"
        lines.append(f"| {data} | {camera} | {corruption} | {N_BASIS[data]} | {flat[4]:.3f} ({flat[5]:.3f}) | "
                     f"{em[4]:.3f} ({em[5]:.3f}) | {best.format(c3dpo[4], c3dpo[5])} | {c3dpo[7]:.0f} | "
                     f"{c3dpo[6]:.0f} |")
        others += [f"{data} ({corruption}), {r[3]}: {r[4]:.3f} ({r[5]:.3f})" for m, r in mine.items()
                   if m not in ("flat depth", "EM-PPCA", "C3DPO")]
    lines += ["", f"- C3DPO beats EM-PPCA on {wins} of {len(settings)} settings."]
    return "\n".join(lines), others


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--categories", nargs="*", default=None,
                        help="default: car face bird spiky-orthographic spiky-perspective (--reliability: car face bird)")
    parser.add_argument("--n", type=int, default=2000, help="frames per category")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=1.0, help="keypoint noise sigma, pixels (64 px images)")
    parser.add_argument("--dropout", type=float, default=0.1, help="probability of dropping a visible keypoint")
    parser.add_argument("--no-lowrank", action="store_true", help="skip the random-view low-rank benchmark")
    parser.add_argument("--c3dpo-steps", type=int, default=None, help="override C3DPOConfig.n_steps")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--reliability", action="store_true",
                        help="the teacher's rotation error over data seeds instead of the method table")
    parser.add_argument("--data-seeds", type=int, nargs="+", default=list(range(10)), help="with --reliability")
    parser.add_argument("--workers", type=int, default=1, help="categories (--reliability: fits) side by side")
    parser.add_argument("--results", type=Path, default=None, help="write the section into this RESULTS.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    if args.workers < 1:
        parser.error(f"argument --workers: must be >= 1, got {args.workers}")
    if args.results and not args.reliability and (args.categories or args.no_lowrank or args.c3dpo_steps):
        parser.error("argument --results: writes the whole section, so it runs every setting with the default "
                     "C3DPOConfig (drop --categories, --no-lowrank and --c3dpo-steps)")
    if args.results and args.reliability and args.categories:
        parser.error("argument --results: writes the whole section, so it runs every category (drop --categories)")
    print("\n".join(provenance("benchmarks/bench_nrsfm.py", args.threads)) + "\n", flush=True)
    if args.reliability:
        args.categories = args.categories or ["car", "face", "bird"]
        return reliability(args)
    args.categories = args.categories or ["car", "face", "bird", "spiky-orthographic", "spiky-perspective"]
    jobs = args.categories + ([] if args.no_lowrank else ["lowrank"])
    rows = [row for done in pool_map(partial(category_job, args=args), jobs, args.workers) for row in done]

    print("| data | camera | corruption | method | normalised error | PA-MPJPE | fit time (s) | CPU time (s) |")
    print("|---|---|---|---|---|---|---|---|")
    for data, camera, corruption, method, error, pa, wall, cpu in rows:
        print(f"| {data} | {camera} | {corruption} | {method} | {error:.3f} | {pa:.3f} | {wall:.1f} | {cpu:.1f} |")
    if args.results:
        table, others = compact_table(rows)
        text = "\n".join(provenance("benchmarks/bench_nrsfm.py", args.threads) + [
            f"- {args.n} frames per category (spiky: {SPIKY_FRAMES}), data seed {args.seed}; corruption: noise "
            f"{args.noise:g} px, dropout {args.dropout:g}; C3DPO: default `C3DPOConfig` but D; "
            f"{args.workers} worker(s)",
            "- cells: normalised error (camera-frame MPJPE after centring and the best depth flip per sample, over "
            "the ground truth's RMS radius; perspective data: also a per-sample scale) and in brackets PA-MPJPE "
            "(similarity-aligned, proper rotations, the better of one global depth flip); bold where C3DPO beats "
            "EM-PPCA; EM-PPCA with D = max(D, 1), orthographic on perspective data", "",
            table,
            "- Other methods: " + ("; ".join(others) if others else "none") + "."])
        write_section(args.results, SECTION, text)
        print(f"wrote the section {SECTION!r} to {args.results}")


if __name__ == "__main__":
    main()
