"""Command line: ``python -m data_synth preview|generate ...``.

``preview`` renders a few samples and writes a PNG grid: for each sample its image, mask,
depth, ``kappa`` as colour ``(kappa + 1) / 2`` and the keypoints over the image (visible: green
dots, occluded: red crosses). ``generate`` writes a dataset to one ``.npz``. Either renders a
built-in category (``--category``) or your own mesh file (``--mesh``, through
``Category.from_mesh`` with its default keypoints and camera).
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from data_synth.builtin import CATEGORIES  # noqa: E402
from data_synth.dataset import SyntheticDataset, make_dataset  # noqa: E402
from data_synth.categories import Category  # noqa: E402
from data_synth.files import replace_atomically  # noqa: E402
from data_synth.meshes import MESH_SUFFIXES, load_mesh  # noqa: E402

ROWS = ("image", "mask", "depth", "kappa", "keypoints")
COLUMNS = 8


def preview_tiles(ds: SyntheticDataset, i: int) -> list[np.ndarray]:
    """The five (H, W, 3) tiles of sample ``i``, in the order of ``ROWS`` (keypoints drawn later)."""
    a = ds.arrays
    image = a["image"][i].transpose(1, 2, 0)
    mask = np.repeat(a["mask"][i, 0, :, :, None], 3, -1).astype(np.float32)
    depth = a["depth"][i, 0]
    inside = depth > 0
    lo, hi = (depth[inside].min(), depth[inside].max()) if inside.any() else (0.0, 1.0)
    shade = plt.get_cmap("viridis")(np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1))[..., :3]
    depth_tile = np.where(inside[..., None], shade, 1.0)
    kappa = np.where(inside[..., None], (a["kappa"][i].transpose(1, 2, 0) + 1) / 2, 1.0)
    return [image, mask, depth_tile, kappa, image]


def save_preview(ds: SyntheticDataset, out: str) -> None:
    """Writes the preview grid of every sample of ``ds`` to ``out`` (PNG)."""
    n, S = len(ds), ds.meta["image_size"]
    groups = math.ceil(n / COLUMNS)
    cols = min(n, COLUMNS)
    pad = max(1, S // 16)
    mosaic = np.ones((groups * len(ROWS) * (S + pad), cols * (S + pad), 3), dtype=np.float32)
    points = []  # (x, y, visible) in mosaic pixels
    for i in range(n):
        g, c = divmod(i, COLUMNS)
        for r, tile in enumerate(preview_tiles(ds, i)):
            y0, x0 = (g * len(ROWS) + r) * (S + pad), c * (S + pad)
            mosaic[y0:y0 + S, x0:x0 + S] = tile
        y0 = (g * len(ROWS) + ROWS.index("keypoints")) * (S + pad)
        for (x, y), v in zip(ds.arrays["keypoints"][i], ds.arrays["keypoint_visibility"][i]):
            if 0 <= x < S and 0 <= y < S:
                points.append((x0 + x, y0 + y, v))
    scale = max(1.0, 1024 / mosaic.shape[1])
    fig = plt.figure(figsize=(mosaic.shape[1] * scale / 100, mosaic.shape[0] * scale / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(mosaic, extent=(0, mosaic.shape[1], mosaic.shape[0], 0), interpolation="nearest")
    if points:
        p = np.array(points, dtype=np.float64)
        vis = p[:, 2] > 0
        ax.scatter(p[vis, 0], p[vis, 1], s=6 * scale, c="lime", edgecolors="black", linewidths=0.3)
        ax.scatter(p[~vis, 0], p[~vis, 1], s=8 * scale, c="red", marker="x", linewidths=0.6)
    for g in range(groups):
        for r, name in enumerate(ROWS):
            ax.text(1, (g * len(ROWS) + r) * (S + pad) + 2, name, fontsize=5 * scale, va="top", color="black",
                    bbox=dict(facecolor="white", alpha=0.6, pad=0.5, linewidth=0))
    ax.set_axis_off()
    try:  # format given: the file is written at ``out`` whatever its suffix
        replace_atomically(out, lambda tmp: fig.savefig(tmp, format="png"))
    finally:
        plt.close(fig)


def _output_problem(out: Path, suffix: str) -> str | None:
    """Why ``out`` cannot take the command's output file (None: it can), checked before rendering."""
    if out.suffix.lower() != suffix:
        return f"must be a {suffix} file, got {str(out)!r}"
    if out.is_dir():
        return f"{out} is a folder, expected a {suffix} file"
    parent = out.absolute().parent
    if not parent.is_dir():
        return f"the folder {parent} does not exist"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"the folder {parent} is not writable"
    return None


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m data_synth", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("preview", "generate"):
        p = commands.add_parser(name)
        source = p.add_mutually_exclusive_group(required=True)
        source.add_argument("--category", help=f"one of {CATEGORIES}")
        source.add_argument("--mesh", help=f"a mesh file ({', '.join(MESH_SUFFIXES)}): your own rigid category")
        p.add_argument("--keypoints", type=int, default=None, help="with --mesh: the number of default keypoints")
        p.add_argument("--n", type=int, default=16, help="number of samples")
        p.add_argument("--out", required=True, help="output file (.png for preview, .npz for generate) in an "
                                                    "existing folder")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--image-size", type=int, default=64)
        p.add_argument("--n-instances", type=int, default=None)
        p.add_argument("--keypoint-noise", type=float, default=0.0, help="pixels")
        p.add_argument("--keypoint-dropout", type=float, default=0.0, help="probability")
        p.add_argument("--mask-noise", type=int, default=0, help="pixels")
        p.add_argument("--clutter", type=int, default=0, help="number of background shapes")
    args = parser.parse_args(argv)
    problem = _output_problem(Path(args.out), ".png" if args.command == "preview" else ".npz")
    if problem:
        parser.error(f"argument --out: {problem}")
    if args.keypoints is not None and not args.mesh:
        parser.error("argument --keypoints: only with --mesh")
    try:
        category = args.category
        if args.mesh:
            kwargs = {} if args.keypoints is None else {"keypoints": args.keypoints}
            category = Category.from_mesh(load_mesh(args.mesh), name=Path(args.mesh).stem, **kwargs)
        ds = make_dataset(category, args.n, args.seed, image_size=args.image_size,
                          n_instances=args.n_instances, keypoint_noise=args.keypoint_noise,
                          keypoint_dropout=args.keypoint_dropout, mask_noise=args.mask_noise,
                          clutter=args.clutter)
    except ValueError as error:
        parser.error(str(error))
    if args.command == "preview":
        save_preview(ds, args.out)
    else:
        ds.save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
