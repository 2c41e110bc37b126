"""Checker for notebook 09: a check of a dataset folder (the layout of ``minic3dm.userdata``) that
the student writes.

``outside_keypoints(folder) -> [(name, k), ...]``: every visible keypoint of the folder's
``annotations.npz`` that lies outside its image, as the image's name (its file stem) and the
keypoint's index, in any order. The rule is the loader's: rows follow the sorted image names; an
image of W x H pixels spans ``0 <= x < W``, ``0 <= y < H`` (W and H read from the image); a visible
keypoint at NaN is outside; invisible keypoints may hold anything and are never reported.
``load_user_dataset`` stops at the first such keypoint; this lists them all.

The checker writes small folders into a temporary directory with the problems planted where it
knows them, so the expected list is known by construction (``tests/test_checks.py`` confirms that
the loader accepts the clean folder and refuses the others). The answer is a list of pairs, so the
comparison is exact.
"""
from __future__ import annotations

import re
import tempfile
from pathlib import Path

import numpy as np

from minic3dm.checks._harness import CheckFailed, call
from minic3dm.io import save_png

NAN = float("nan")


def _write_folder(root: Path, names: list[str], size: int, keypoints: np.ndarray, visibility: np.ndarray) -> None:
    """A dataset folder: ``names`` in the order given (the rows of the arrays follow the SORTED
    names), random images, a square mask each."""
    rng = np.random.default_rng(len(names) * size)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    mask = np.zeros((size, size), np.uint8)
    mask[size // 4: 3 * size // 4, size // 4: 3 * size // 4] = 255
    for name in names:
        save_png(root / "images" / f"{name}.png", rng.integers(0, 256, (size, size, 3), dtype=np.uint8))
        save_png(root / "masks" / f"{name}.png", mask)
    np.savez(root / "annotations.npz", keypoints=keypoints.astype(np.float32), visibility=visibility)


def _inside_points(rng: np.random.Generator, n: int, k: int, size: int) -> np.ndarray:
    return rng.uniform(1.0, size - 1.0, (n, k, 2))


def folders(tmp: Path) -> list[tuple[str, Path, list[tuple[str, int]], dict]]:
    """(case, folder, expected pairs, arrays) for each case, written under ``tmp``; ``arrays``
    holds what was written (sorted names, the order written, size, keypoints, visibility)."""
    rng = np.random.default_rng(90)
    cases = []

    # 1. Clean: the invisible keypoints hold NaN and points far outside, which must not count.
    names, size = ["face_03", "face_01", "face_02", "face_00", "face_04"], 32
    kp, vis = _inside_points(rng, 5, 6, size), np.ones((5, 6), bool)
    vis[1, 2] = vis[3, 0] = vis[4, 5] = False
    kp[1, 2], kp[3, 0], kp[4, 5] = (NAN, NAN), (100.0, 7.0), (-3.0, 40.0)
    cases.append(("a clean folder of 5 images (32 x 32), invisible keypoints at NaN and far outside", names, size,
                  kp, vis, []))

    # 2. Problems at the edges; the names sort differently from the order they were written in.
    names, size = ["img10", "img2", "img1", "b", "a"], 32
    order = sorted(names)  # a, b, img1, img10, img2: the rows
    kp, vis = _inside_points(rng, 5, 6, size), np.ones((5, 6), bool)
    row = {name: order.index(name) for name in names}
    kp[row["img1"], 0] = (32.0, 10.0)  # x = W: outside
    kp[row["img1"], 1] = (31.99, 10.0)  # inside
    kp[row["img1"], 2] = (0.0, 0.0)  # the top-left corner: inside
    kp[row["img10"], 3] = (12.0, -0.01)  # outside
    kp[row["img10"], 4] = (NAN, 5.0)  # visible at NaN: outside
    kp[row["b"], 5] = (40.0, 5.0)  # outside
    kp[row["img2"], 1] = (16.0, 32.0)  # y = H: outside
    vis[row["a"], 0], kp[row["a"], 0] = False, (100.0, 100.0)  # invisible: never reported
    vis[row["b"], 2], kp[row["b"], 2] = False, (NAN, NAN)
    expected = [("b", 5), ("img1", 0), ("img10", 3), ("img10", 4), ("img2", 1)]
    cases.append(("5 images (32 x 32) named img10, img2, img1, b, a, keypoints on and just past the edges", names,
                  size, kp, vis, expected))

    # 3. Another image size: a check with the size written in fails here.
    names, size = ["car_0", "car_1", "car_2"], 48
    kp, vis = _inside_points(rng, 3, 4, size), np.ones((3, 4), bool)
    kp[0, 1] = (40.0, 40.0)  # inside a 48-pixel image, outside a 32-pixel one
    kp[1, 2] = (47.5, 48.0)  # outside
    kp[2, 0] = (50.0, 3.0)  # outside a 48-pixel image, inside a 64-pixel one
    kp[2, 3] = (-1.0, 20.0)  # outside
    cases.append(("3 images of 48 x 48", names, size, kp, vis, [("car_1", 2), ("car_2", 0), ("car_2", 3)]))

    out = []
    for i, (case, names, size, kp, vis, expected) in enumerate(cases):
        folder = tmp / f"folder_{i}"
        _write_folder(folder, names, size, kp, vis)
        arrays = dict(names=sorted(names), written=names, listed=[p.stem for p in (folder / "images").glob("*.png")],
                      size=size, keypoints=kp.astype(np.float32), visibility=vis)
        out.append((case, folder, expected, arrays))
    return out


def _outside(arrays: dict, *, names=None, size=None, blind=False, closed=False, nan_inside=False,
             one_based=False) -> list[tuple[str, int]]:
    """The answer, or with one typical mistake switched on."""
    kp, vis = arrays["keypoints"], arrays["visibility"]
    W = H = arrays["size"] if size is None else size
    x, y = kp[..., 0], kp[..., 1]
    with np.errstate(invalid="ignore"):
        if closed:
            outside = (x < 0) | (x > W) | (y < 0) | (y > H)
        else:
            outside = (x < 0) | (x >= W) | (y < 0) | (y >= H)
    if not nan_inside:
        outside |= np.isnan(x) | np.isnan(y)
    if not blind:
        outside &= vis
    names = arrays["names"] if names is None else names
    return sorted((names[n], int(k) + one_based) for n, k in zip(*np.nonzero(outside)))


def _natural(name: str) -> list:
    """The key of a "natural" sort, which puts img2 before img10 (a common mistake here)."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def _pairs(got, case: str) -> list[tuple[str, int]]:
    """The student's answer as a sorted list of (str, int), else CheckFailed."""
    if got is None or isinstance(got, (str, bytes)) or not hasattr(got, "__iter__"):
        raise CheckFailed(f"on {case}: return a list of (name, k) pairs, got {type(got).__name__}")
    pairs = []
    for item in got:
        try:
            name, k = item
            ok = isinstance(name, str) and int(k) == k
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise CheckFailed(f"on {case}: each entry must be a pair (image name: str, keypoint index: int), "
                              f"got {item!r}")
        pairs.append((name, int(k)))
    return sorted(pairs)


def check_outside_keypoints(fn) -> str:
    """``outside_keypoints(folder: Path) -> [(name, k), ...]``, see the module docstring.

    Cases (``folders``): a clean folder whose invisible keypoints are NaN or far outside; keypoints
    on and just past the edges (x = W and y = H outside, x = 0 and x = W - 0.01 inside, one visible
    at NaN) in a folder whose names sort differently from the order they were written in; images
    of 48 x 48 instead of 32 x 32.
    """
    with tempfile.TemporaryDirectory(prefix="outside_keypoints_") as tmp:
        for case, folder, expected, arrays in folders(Path(tmp)):
            got = _pairs(call(fn, case, folder), case)
            if got == expected:
                continue
            missing, extra = sorted(set(expected) - set(got)), sorted(set(got) - set(expected))
            message = f"on {case}: expected {expected}, got {got}"
            message += (f" (missing {missing})" if missing else "") + (f" (not expected: {extra})" if extra else "")
            if len(set(got)) < len(got):
                message += ". Likely cause: a keypoint reported more than once"
            elif got and all(name.endswith(".png") for name, _ in got):
                message += ". Likely cause: names are the file stems, without '.png' (as load_user_dataset names them)"
            else:
                mistakes = [
                    ("invisible keypoints reported: they may hold anything; only visible ones must lie inside",
                     _outside(arrays, blind=True)),
                    ("a keypoint at x = W (or y = H) is outside: the image spans 0 <= x < W, 0 <= y < H",
                     _outside(arrays, closed=True)),
                    ("a visible keypoint at NaN is outside (every comparison with NaN is False)",
                     _outside(arrays, nan_inside=True)),
                    ("the rows of annotations.npz follow the SORTED image names, not the order of the folder listing",
                     _outside(arrays, names=arrays["listed"])),
                    ("the rows of annotations.npz follow the SORTED image names", _outside(arrays, names=arrays["written"])),
                    ("the rows follow the names sorted as strings (Python's sorted), where img10 comes before img2",
                     _outside(arrays, names=sorted(arrays["names"], key=_natural))),
                    ("the image size is written into the check: read W and H from the images",
                     _outside(arrays, size=32)),
                    ("the image size is written into the check: read W and H from the images",
                     _outside(arrays, size=64)),
                    ("keypoint indices start at 0 (the column of the keypoint in annotations.npz)",
                     _outside(arrays, one_based=True)),
                ]
                cause = next((hint for hint, wrong in mistakes if wrong == got and wrong != expected), None)
                if cause:
                    message += f". Likely cause: {cause}"
            raise CheckFailed(message)
    return "3 folders: a clean one, keypoints on and past the edges with names out of order, 48 x 48 images"
