"""Point-cloud distances of Sec. 4 "Benchmarks": Chamfer (Eq. 10), F-score, ground-truth clouds.

Conventions:
- Point clouds are ``(N, 3)`` numpy arrays or torch tensors; results are Python floats (or
  numpy arrays for curves), computed in float64.
- Distances are Euclidean (L2, not squared), in the units of the inputs. Nearest neighbours
  come from ``scipy.spatial.cKDTree``.
- ``chamfer`` and ``fscore`` compare the clouds as given: no centring, scaling or rotation.
  ``d_pcl`` (``minic3dm.evaluate.alignment``) aligns first; ``align_for_pcl`` exposes that
  alignment so the F-score can be computed on the same aligned cloud.

Ground truth: points are sampled uniformly on the ground-truth surface
(``sample_mesh_points``) and normalised (``normalise_gt_points``). The CALLER (benchmark)
applies both to the ground truth once; ``d_pcl`` never changes the ground truth beyond
centring it. App. E normalises to unit variance per axis (``per_axis=True``); the project's
headline numbers use ``per_axis=False`` (isotropic) and report the per-axis variant beside
it, because per-axis scaling does not commute with rotation (``baselines``' docstring and
``baselines.gt_cloud``).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ._inputs import as_count, as_float, as_numpy, as_points, as_positive


def nearest_distances(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(|C|,) distance from each point of ``C`` to its nearest neighbour in ``X`` (float64)."""
    distances, _ = cKDTree(X).query(C, k=1)
    return distances


def chamfer(a, b) -> float:
    """Symmetric Chamfer distance, Eq. (10): ``0.5 (d_Ch(a, b) + d_Ch(b, a))``.

    ``d_Ch(X, C) = 1/|C| sum_{c in C} min_{x in X} |x - c|`` (the paper's argument order: the
    mean runs over the SECOND cloud). Each direction is a mean over its own cloud, so clouds of
    different sizes weigh equally.

    Args:
        a: (N, 3) points.
        b: (M, 3) points.

    Returns:
        The distance (>= 0) in the units of the points; 0 iff the clouds are equal as sets.
    """
    a = as_points(a, "a")
    b = as_points(b, "b")
    return float(0.5 * (nearest_distances(a, b).mean() + nearest_distances(b, a).mean()))


def _thresholds(thresholds) -> np.ndarray:
    t = as_float(thresholds, "thresholds", "(T,)")
    if t.ndim != 1 or t.size == 0 or (t <= 0).any():
        raise ValueError(f"thresholds must be a non-empty 1-D array of numbers > 0, got shape {t.shape}")
    return t


def fscore_curve(pred, gt, thresholds) -> np.ndarray:
    """The F-score (Tatarchenko et al. 2019) at each threshold ``d`` (Fig. 5 of the paper).

    ``precision(d)`` = fraction of predicted points whose nearest ground-truth point is closer
    than ``d`` (strictly); ``recall(d)`` = fraction of ground-truth points whose nearest
    predicted point is closer than ``d``; ``F = 2 P R / (P + R)`` and ``F = 0`` when
    ``P + R = 0``. The clouds are compared as given: pass a cloud already aligned to the
    ground truth (``align_for_pcl``).

    Args:
        pred: (N, 3) predicted points, aligned to ``gt``.
        gt: (M, 3) ground-truth points.
        thresholds: (T,) distances > 0, in the units of the points.

    Returns:
        (T,) float64 F-scores in [0, 1].
    """
    pred = as_points(pred, "pred")
    gt = as_points(gt, "gt")
    d = _thresholds(thresholds)
    to_gt = np.sort(nearest_distances(gt, pred))  # (N,)
    to_pred = np.sort(nearest_distances(pred, gt))  # (M,)
    # searchsorted(..., "left") counts the distances strictly below each threshold.
    precision = np.searchsorted(to_gt, d, side="left") / len(to_gt)
    recall = np.searchsorted(to_pred, d, side="left") / len(to_pred)
    total = precision + recall
    return np.where(total > 0, 2 * precision * recall / np.where(total > 0, total, 1.0), 0.0)


def fscore(pred, gt, threshold) -> float:
    """F-score at one distance ``threshold`` > 0; see ``fscore_curve`` for the definition.

    Args:
        pred: (N, 3) predicted points, aligned to ``gt``.
        gt: (M, 3) ground-truth points.
        threshold: distance > 0 in the units of the points.

    Returns:
        F in [0, 1] (1 when every point of each cloud is within ``threshold`` of the other).
    """
    threshold = as_positive(threshold, "threshold")
    return float(fscore_curve(pred, gt, np.array([threshold]))[0])


def normalise_gt_points(points, per_axis: bool = True) -> np.ndarray:
    """App. E: ground truth normalised to zero mean and unit variance along each axis.

    Note that the per-axis normalisation changes the aspect ratio of the shape (a car becomes
    as tall as it is long), while ``d_pcl`` only rescales the prediction isotropically: even a
    perfect reconstruction then scores ``d_pcl > 0``. Measure that floor by passing the
    un-normalised ground truth as the prediction. ``per_axis=False`` divides by one common
    standard deviation instead, ``sqrt(total variance / 3)``, which keeps the shape and gives
    the same overall size (total variance 3).

    Args:
        points: (N, 3) ground-truth points, N >= 2.
        per_axis: normalise each axis separately (App. E) or all axes by one factor.

    Returns:
        (N, 3) float64 points with zero mean and unit variance per axis (or total variance 3).
    """
    X = as_points(points, "points", min_points=2)
    X = X - X.mean(0)
    std = X.std(0) if per_axis else np.full(3, np.sqrt((X**2).sum(1).mean() / 3))
    if (std <= 1e-12 * max(1.0, np.abs(X).max())).any():
        raise ValueError(f"points must have non-zero spread along every axis to normalise, std {std}")
    return X / std


def sample_mesh_points(vertices, faces, n: int, seed: int = 0) -> np.ndarray:
    """Points drawn uniformly on a triangle mesh's surface (area-weighted, then barycentric).

    A face is chosen with probability proportional to its area; inside it the point
    ``(1 - sqrt(u)) A + sqrt(u) (1 - v) B + sqrt(u) v C`` with ``u, v ~ U(0, 1)`` is uniform.
    Use it on a ``data_synth`` sample's ``mesh_vertices`` and its category's ``faces``.

    Args:
        vertices: (V, 3) vertex positions.
        faces: (F, 3) integer vertex indices in [0, V).
        n: number of points, >= 1.
        seed: seed of the numpy Generator (same seed -> same points).

    Returns:
        (n, 3) float64 points on the surface.
    """
    V = as_points(vertices, "vertices", min_points=3)
    F = as_numpy(faces, "faces")
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0 or not np.issubdtype(F.dtype, np.integer):
        raise ValueError(f"faces must be a non-empty integer array of shape (F, 3), got {F.shape} {F.dtype}")
    if F.min() < 0 or F.max() >= len(V):
        raise ValueError(f"faces must index vertices in [0, {len(V)}), got range [{F.min()}, {F.max()}]")
    n = as_count(n, "n")
    A, B, C = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]  # (F, 3) each
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
    if not area.sum() > 0:
        raise ValueError("vertices and faces must span a surface of non-zero area")
    rng = np.random.default_rng(seed)
    face = rng.choice(len(F), size=n, p=area / area.sum())
    u, v = rng.random((2, n, 1))
    su = np.sqrt(u)
    return (1 - su) * A[face] + su * (1 - v) * B[face] + su * v * C[face]
