"""How sharply does the min-k appearance loss (Eqs. 6-7) single out the true geometry?

The training ablation (``bench_c3dm.py --ablations "photometric features"``) asks whether the
download-free filter-bank features train a better model than raw colours. This benchmark asks
the question under the loss itself, with no training: on batches of rendered images of distinct
instances, ``min_k_perceptual_loss`` is evaluated at the ground truth that ``data_synth`` knows
(canonical map, basis ``[X0, D_1..D_n]`` at each pixel's kappa, alpha, R, t), then with one
thing made wrong:

- pose: every rotation given an azimuth error of +-a degrees (``R R_y(+-a)``, random sign:
  ``data_synth.view_rotation``'s azimuth turns the object about its vertical axis);
- shape: the mean shape blended a fraction lam toward a rounded stand-in, the ellipsoid with the
  template's half-extents (each landmark moves toward the ellipsoid point in the same direction
  from the box centre).

The table gives loss(wrong) / loss(true), averaged over batches: above 1 the loss prefers the
truth, and the larger, the sharper its minimum. Only categories without articulation qualify
(their per-pixel truth is ``X0 + D alpha``).

    python benchmarks/percep_landscape.py --category car --seeds 0 1 2
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
import torch.nn.functional as F

from data_synth import get_category, make_dataset, view_rotation
from minic3dm.features import FilterBankFeatures, PhotometricFeatures
from minic3dm.losses import min_k_perceptual_loss

AZIMUTH_ERRORS = (5.0, 10.0, 20.0, 40.0)
SHAPE_BLENDS = (0.1, 0.25, 0.5)
PLACEHOLDER = (0.0, 1.0, 0.0)
"""A placeholder direction for background map pixels."""


def ground_truth(category, data, map_size: int):
    """Per-pixel truth at map resolution: kappa (B, N, 3), mask (B, 1, H, W), X0 (B, N, 3), D (B, N, n, 3).

    The map pixel's kappa is the mean of its 2 x 2 input pixels, renormalised (background
    pixels get the placeholder ``PLACEHOLDER``; the loss reads mask pixels only).
    """
    kappa = torch.from_numpy(data.arrays["kappa"]).float()
    factor = kappa.shape[-1] // map_size
    kappa = F.avg_pool2d(kappa, factor)
    empty = kappa.norm(dim=1, keepdim=True) < 1e-3
    kappa = F.normalize(torch.where(empty, torch.tensor(PLACEHOLDER).view(1, 3, 1, 1), kappa), dim=1)
    kappa = kappa.permute(0, 2, 3, 1).reshape(len(data), -1, 3).double()
    return kappa, category.X0(kappa), category.D(kappa)


def rounded(category, X0: torch.Tensor, lam: float) -> torch.Tensor:
    """X0 (..., 3) blended a fraction lam toward the ellipsoid of the template's half-extents."""
    V = category.template_mesh()[0].double()
    lo, hi = V.min(0).values, V.max(0).values
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    direction = F.normalize(X0 - centre, dim=-1)
    E = centre + direction / ((direction / half) ** 2).sum(-1, keepdim=True).sqrt()
    return (1 - lam) * X0 + lam * E


def basis_map(X0: torch.Tensor, D: torch.Tensor, map_size: int) -> torch.Tensor:
    """(B, N, 3), (B, N, n, 3) -> the loss's layout (B, 3, n+1, H', W')."""
    basis = torch.cat([X0[..., None], D.transpose(-1, -2)], dim=-1).float()  # (B, N, 3, n+1)
    return basis.unflatten(1, (map_size, map_size)).permute(0, 3, 4, 1, 2)


def turned(R: torch.Tensor, degrees: float, generator: torch.Generator) -> torch.Tensor:
    """R (B, 3, 3) with an azimuth error of +-degrees: R R_y(+-degrees), random signs."""
    sign = torch.randint(0, 2, (R.shape[0],), generator=generator).double() * 2 - 1
    zero = torch.zeros_like(sign)
    return R @ view_rotation(sign * math.radians(degrees), zero, zero).to(R.dtype)


def batch_ratios(category, seed: int, batch: int, image_size: int, k: int) -> dict:
    """{(features, perturbation): loss(wrong) / loss(true)} on one batch of distinct instances."""
    data = make_dataset(category, batch, seed=seed, image_size=image_size, progress=False)
    read = lambda key: torch.from_numpy(data.arrays[key])
    images, masks, K = read("image").float(), read("mask"), read("intrinsics").float()
    R, t, alpha = read("R").float(), read("t").float(), read("alpha").float()
    map_size = image_size // 2
    kappa, X0, D = ground_truth(category, data, map_size)
    generator = torch.Generator().manual_seed(seed)
    geometries = {"truth": (basis_map(X0, D, map_size), R)}
    for a in AZIMUTH_ERRORS:
        geometries[f"azimuth {a:g} deg"] = (geometries["truth"][0], turned(R, a, generator))
    for lam in SHAPE_BLENDS:
        geometries[f"rounded {lam:g}"] = (basis_map(rounded(category, X0, lam), D, map_size), R)
    ratios = {}
    for name, extractor in (("filter bank", FilterBankFeatures()), ("photometric", PhotometricFeatures())):
        features = extractor(images)
        loss = {g: float(min_k_perceptual_loss(b, alpha, rot, t, masks, features, K, category.camera.model, k=k))
                for g, (b, rot) in geometries.items()}
        for g in geometries:
            if g != "truth":
                ratios[(name, g)] = loss[g] / loss["truth"]
    return ratios


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--category", default="car")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="one batch per seed")
    parser.add_argument("--batch", type=int, default=10, help="images per batch (App. A: 10)")
    parser.add_argument("--k", type=int, default=6, help="min-k's k (App. A: 6)")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    category = get_category(args.category)
    if category.n_pose:
        parser.error(f"--category {args.category} is articulated; its per-pixel truth is not X0 + D alpha")
    start = time.monotonic()
    rows = [batch_ratios(category, 100 + s, args.batch, args.image_size, args.k) for s in args.seeds]
    features = ("filter bank", "photometric")
    print(f"{args.category}, {len(rows)} batches of {args.batch}, k = {args.k}: loss(wrong) / loss(true)")
    print("| perturbation | " + " | ".join(features) + " |\n|---|" + "---:|" * len(features))
    for g in [g for f, g in rows[0] if f == features[0]]:
        print(f"| {g} | " + " | ".join(f"{np.mean([r[(f, g)] for r in rows]):.3f}" for f in features) + " |")
    print(f"({time.monotonic() - start:.0f} s)")


if __name__ == "__main__":
    main()
