"""``d_pcl`` of Sec. 4 "Benchmarks": scale correction, rigid ICP, symmetric Chamfer (Eq. 10).

The protocol, step by step:

1. Both clouds are centred (the prediction's translation is unknown).
2. Scale: the prediction is multiplied by ``s = sqrt(tr Cov(C) / tr Cov(C_hat))`` so that its
   total variance equals the ground truth's (the paper: "normalising the variance of the
   predicted point cloud to match ground truth"; one factor for all axes, so the predicted
   shape keeps its proportions).
3. Rigid ICP (Besl and McKay 1992): rotation and translation only, ``det R = +1`` (a mirror
   image is an error, not an alignment), no further scale. Each step matches every point of
   either cloud to its nearest neighbour in the other (both directions, as in Eq. 10) and
   solves the weighted rigid Procrustes (Kabsch) problem over those pairs, each direction
   weighted by ``1 / |cloud|``.
4. ICP only finds a local minimum, so it starts from ``n_init`` rotations: the 24 rotations of
   the cube group expressed in the principal-axis frames of the two clouds (so the first
   start aligns the principal axes, and the others try every proper signed permutation of
   them), then the same 24 in the original axes (the first is the identity), then uniformly
   random rotations (seeded). Every start runs a few ICP steps on a random subsample of each
   cloud; the best few distinct results are refined against the full clouds, and the pose
   with the smallest symmetric Chamfer distance over all points is kept (``ICPSettings``).

The result is in the units of the ground truth (after ``normalise_gt_points``: ground-truth
standard deviations). Same inputs and seed give the same number.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from ..geometry import random_rotations
from ._inputs import as_count, as_points, as_positive
from .pointclouds import nearest_distances

N_CUBE = 24


def cube_rotations() -> np.ndarray:
    """The 24 proper rotations of the cube: signed permutation matrices with det +1.

    Returns:
        (24, 3, 3) float64, the identity first. Any rotation is within 62.8 degrees of one.
    """
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = np.zeros((3, 3))
            M[np.arange(3), perm] = signs
            if np.linalg.det(M) > 0:
                out.append(M)
    return np.stack(out)


def _principal_frame(X: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose columns are the principal axes of centred X, largest first."""
    _, U = np.linalg.eigh(X.T @ X)  # ascending eigenvalues
    U = U[:, ::-1].copy()
    U[:, 2] *= np.sign(np.linalg.det(U))
    return U


def _initial_rotations(P: np.ndarray, G: np.ndarray, n_init: int, seed: int) -> np.ndarray:
    """(n_init, 3, 3) starts for ICP, in the order of the module docstring."""
    cube = cube_rotations()
    U_P, U_G = _principal_frame(P), _principal_frame(G)
    starts = [U_G @ cube @ U_P.T, cube]  # R maps the prediction onto the ground truth
    n_random = max(0, n_init - 2 * N_CUBE)
    if n_random:
        generator = torch.Generator().manual_seed(seed)
        starts.append(random_rotations(n_random, generator, dtype=torch.float64).numpy())
    return np.concatenate(starts)[:n_init]


def _rigid_procrustes(X: np.ndarray, Y: np.ndarray, w: np.ndarray):
    """Batched weighted Kabsch: ``min_{R in SO(3), t} sum_k w_k |Y_k - (R X_k + t)|^2``.

    The numpy twin of ``minic3dm.geometry.procrustes`` (no scale, no reflection), kept in
    numpy so the small batched steps of the ICP loop avoid torch's per-call and threading
    overhead (tens of times slower on a busy CPU).

    Args:
        X, Y: (B, N, 3) paired points; w: (N,) weights summing to 1.

    Returns:
        R (B, 3, 3) with det +1, t (B, 3).
    """
    mu_X, mu_Y = np.einsum("n,bnc->bc", w, X), np.einsum("n,bnc->bc", w, Y)  # (B, 3)
    Sigma = np.einsum("n,bni,bnj->bij", w, Y - mu_Y[:, None], X - mu_X[:, None])  # (B, 3, 3)
    U, _, Vt = np.linalg.svd(Sigma)
    # D = diag(1, 1, det(U V^T)) turns a reflection into the nearest rotation.
    U[:, :, 2] *= np.sign(np.linalg.det(U @ Vt))[:, None]
    R = U @ Vt
    return R, mu_Y - np.einsum("bij,bj->bi", R, mu_X)


def _icp(P_query: np.ndarray, G_query: np.ndarray, P: np.ndarray, G: np.ndarray, R: np.ndarray,
         max_iter: int, tol: float):
    """Symmetric rigid ICP from B starting rotations (translations start at 0).

    Each query point of one cloud is paired with its nearest neighbour among ALL points of the
    other cloud; querying a subset keeps a step cheap for large clouds while the pairs stay
    exact.

    Args:
        P_query: (n, 3) points of P; G_query: (m, 3) points of G (subsets or the clouds).
        P: (N, 3) centred, rescaled prediction; G: (M, 3) centred ground truth.
        R: (B, 3, 3) starting rotations.
        max_iter: most Procrustes updates; tol: stop when no start improves by more.

    Returns:
        R (B, 3, 3), t (B, 3), score (B,): per start the best pose seen (``P @ R^T + t`` is
        the aligned prediction) and its symmetric Chamfer distance between the query sets.
    """
    B, n, m = len(R), len(P_query), len(G_query)
    tree_P, tree_G = cKDTree(P), cKDTree(G)
    t = np.zeros((B, 3))
    best_score, best_R, best_t = np.full(B, np.inf), R.copy(), t.copy()
    weights = np.concatenate([np.full(n, 0.5 / n), np.full(m, 0.5 / m)])  # each direction weighs 1/2
    for step in range(max_iter + 1):
        moved = P_query @ R.transpose(0, 2, 1) + t[:, None]  # (B, n, 3)
        d_G, i_G = tree_G.query(moved.reshape(-1, 3))
        # Matching R^T (G - t) against P gives the same pairs as G against R P + t.
        d_P, i_P = tree_P.query(((G_query[None] - t[:, None]) @ R).reshape(-1, 3))
        score = 0.5 * (d_G.reshape(B, n).mean(1) + d_P.reshape(B, m).mean(1))
        gain = best_score - score
        better = score < best_score
        best_score[better], best_R[better], best_t[better] = score[better], R[better], t[better]
        if step == max_iter or (step > 0 and not (gain > tol).any()):
            break
        X = np.concatenate([np.broadcast_to(P_query, (B, n, 3)), P[i_P.reshape(B, m)]], axis=1)
        Y = np.concatenate([G[i_G.reshape(B, n)], np.broadcast_to(G_query, (B, m, 3))], axis=1)
        R, t = _rigid_procrustes(X, Y, weights)
    return best_R, best_t, best_score


def _distinct_best(R: np.ndarray, score: np.ndarray, k: int, min_angle_deg: float = 10.0) -> np.ndarray:
    """Indices of the k lowest scores whose rotations differ pairwise by > min_angle_deg."""
    cos_min = np.cos(np.deg2rad(min_angle_deg))
    chosen: list[int] = []
    for i in np.argsort(score, kind="stable"):
        # The angle between R_i and R_j is acos((tr(R_i^T R_j) - 1) / 2).
        if all((np.sum(R[i] * R[j]) - 1) / 2 < cos_min for j in chosen):
            chosen.append(int(i))
        if len(chosen) == k:
            break
    return np.array(chosen)


def _subsample(X: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return X if len(X) <= n else X[rng.choice(len(X), size=n, replace=False)]


@dataclass(frozen=True)
class ICPSettings:
    """How hard ``d_pcl`` searches; the defaults take about a second for 3k points on one core.

    Attributes:
        n_coarse: points of each cloud in the coarse stage (every start runs on them).
        coarse_iter: ICP steps per start in the coarse stage.
        n_refine: number of best coarse results (at least 10 degrees apart) refined.
        n_fine: points of each cloud queried per refining step (nearest neighbours are still
            searched among all points); the final score always uses all points.
        max_iter: most ICP steps of the refining stage.
        tol: a stage stops once no start improves its Chamfer distance by more than ``tol``
            times the ground truth's RMS radius in one step.
    """

    n_coarse: int = 300
    coarse_iter: int = 8
    n_refine: int = 2
    n_fine: int = 2000
    max_iter: int = 50
    tol: float = 1e-5

    def __post_init__(self):
        for name in ("n_coarse", "n_refine", "n_fine"):
            as_count(getattr(self, name), name, minimum=2 if name != "n_refine" else 1)
        as_count(self.coarse_iter, "coarse_iter", minimum=0)
        as_count(self.max_iter, "max_iter", minimum=0)
        as_positive(self.tol, "tol", allow_zero=True)


def _align(pred, gt, n_init: int, seed: int, icp: ICPSettings | None):
    """The shared protocol: returns the aligned prediction (N, 3) and its d_pcl."""
    P = as_points(pred, "pred_points", min_points=2)
    G = as_points(gt, "gt_points", min_points=2)
    n_init, seed = as_count(n_init, "n_init"), as_count(seed, "seed", minimum=0)
    icp = ICPSettings() if icp is None else icp
    if not isinstance(icp, ICPSettings):
        raise ValueError(f"icp must be an ICPSettings or None, got {type(icp).__name__}")
    gt_mean = G.mean(0)
    P, G = P - P.mean(0), G - gt_mean
    var_P, var_G = (P**2).sum(1).mean(), (G**2).sum(1).mean()
    if not (var_G > 0 and var_P > 1e-24 * var_G):
        raise ValueError("pred_points and gt_points must not collapse to a single point")
    P = P * np.sqrt(var_G / var_P)  # step 2: total variance of the prediction := the ground truth's
    tol = icp.tol * np.sqrt(var_G)

    rng = np.random.default_rng(seed)
    P_coarse, G_coarse = _subsample(P, icp.n_coarse, rng), _subsample(G, icp.n_coarse, rng)
    R0 = _initial_rotations(P, G, n_init, seed)  # (n_init, 3, 3)
    R_coarse, _, score = _icp(P_coarse, G_coarse, P_coarse, G_coarse, R0, icp.coarse_iter, tol)
    R_start = R_coarse[_distinct_best(R_coarse, score, icp.n_refine)]
    P_fine, G_fine = _subsample(P, icp.n_fine, rng), _subsample(G, icp.n_fine, rng)
    R, t, _ = _icp(P_fine, G_fine, P, G, R_start, icp.max_iter, tol)
    aligned = P @ R.transpose(0, 2, 1) + t[:, None]  # (n_refine, N, 3)
    final = [0.5 * (nearest_distances(A, G).mean() + nearest_distances(G, A).mean()) for A in aligned]
    best = int(np.argmin(final))
    return aligned[best] + gt_mean, float(final[best])


def align_for_pcl(pred_points, gt_points, n_init: int = 48, seed: int = 0,
                  icp: ICPSettings | None = None) -> np.ndarray:
    """The alignment step of ``d_pcl``: the prediction rescaled and rigidly moved onto ``gt``.

    Use it to evaluate other metrics (``fscore``) on exactly the cloud ``d_pcl`` scores:
    ``chamfer(align_for_pcl(p, g), g)`` equals ``d_pcl(p, g)`` up to rounding. Arguments as
    for ``d_pcl``.

    Returns:
        (N, 3) float64 aligned prediction, in the ground truth's frame (not centred).
    """
    return _align(pred_points, gt_points, n_init, seed, icp)[0]


def d_pcl(pred_points, gt_points, n_init: int = 48, seed: int = 0, icp: ICPSettings | None = None) -> float:
    """Sec. 4, Eq. (10): symmetric Chamfer distance after scale correction and rigid ICP.

    See the module docstring for the protocol. The ground truth is only centred here; apply
    ``normalise_gt_points`` (App. E) to it beforehand when the benchmark asks for it.

    Args:
        pred_points: (N, 3) predicted cloud in any pose, position and scale; N >= 2.
        gt_points: (M, 3) ground-truth cloud; M >= 2.
        n_init: number of ICP starts (24 principal-frame cube rotations, 24 cube rotations,
            then random ones); 1 is principal-axis alignment alone.
        seed: seeds the subsampling and the random starts.
        icp: search settings (``ICPSettings``; None for the defaults).

    Returns:
        d_pcl >= 0 in ground-truth units: ~0 for a rigidly moved and rescaled copy of ``gt``,
        clearly > 0 for the mirror image of an asymmetric ``gt``.
    """
    return _align(pred_points, gt_points, n_init, seed, icp)[1]
