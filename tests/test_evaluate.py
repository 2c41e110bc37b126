"""The metrics of minic3dm.evaluate against brute-force references and hand-computed answers."""
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from minic3dm.evaluate import (ICPSettings, align_for_pcl, canonical_map_error, chamfer, d_depth, d_pcl,
                               fit_kappa_alignment, fscore, fscore_curve,
                               normalise_gt_points, sample_mesh_points)
from minic3dm.evaluate.alignment import _icp, _rigid_procrustes, cube_rotations
from minic3dm.geometry import procrustes


def chiral_cloud(n: int, seed: int) -> np.ndarray:
    """An ellipsoid shell with three lobes: no rotation maps it onto its mirror image."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    shell = u / np.linalg.norm(u, axis=1, keepdims=True) * [1.0, 0.6, 0.35]
    lobes = np.array([[0.9, 0.5, 0.2], [-0.4, -0.5, 0.3], [0.2, -0.4, -0.3]])
    blobs = lobes[rng.integers(0, 3, n // 3)] + 0.08 * rng.normal(size=(n // 3, 3))
    return np.concatenate([shell, blobs])


def rotation(deg: float, axis) -> np.ndarray:
    return Rotation.from_rotvec(np.deg2rad(deg) * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix()


def brute_nearest(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    """For each point of C the distance to the nearest point of X, by an explicit loop."""
    return np.array([min(np.sqrt(((x - c) ** 2).sum()) for x in X) for c in C])


# ----------------------------------------------------------------------------- Chamfer, F-score


def test_chamfer_matches_brute_force_and_the_hand_value():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(37, 3)), rng.normal(size=(23, 3)) + 0.3
    reference = 0.5 * (brute_nearest(a, b).mean() + brute_nearest(b, a).mean())
    assert chamfer(a, b) == pytest.approx(reference, rel=1e-12)
    assert chamfer(torch.from_numpy(a).float(), torch.from_numpy(b)) == pytest.approx(reference, rel=1e-6)
    # d_Ch(a, b): b's points at 1 and 3 from a's single point -> 2; d_Ch(b, a) = 1.
    assert chamfer([[0.0, 0, 0]], [[1.0, 0, 0], [3.0, 0, 0]]) == pytest.approx(1.5)
    assert chamfer(a, a) == 0.0


def test_fscore_hand_case_curve_and_identity():
    pred = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    gt = np.array([[0.0, 0, 0.5], [0.0, 0, -0.5], [5.0, 0, 0]])
    # pred -> gt: 0.5, 5 (P = 1/2); gt -> pred: 0.5, 0.5, 5 (R = 2/3); F = 4/7.
    assert fscore(pred, gt, 1.0) == pytest.approx(4.0 / 7.0)
    # Distances must be strictly below the threshold: at exactly 0.5 nothing counts.
    assert fscore(pred, gt, 0.5) == 0.0
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(40, 3)), rng.normal(size=(30, 3))
    thresholds = np.array([0.05, 0.2, 0.5, 1.0, 3.0])
    to_b, to_a = brute_nearest(b, a), brute_nearest(a, b)
    P = np.array([(to_b < d).mean() for d in thresholds])
    R = np.array([(to_a < d).mean() for d in thresholds])
    reference = np.where(P + R > 0, 2 * P * R / np.maximum(P + R, 1e-300), 0.0)
    assert np.allclose(fscore_curve(a, b, thresholds), reference, atol=1e-12)
    assert fscore(a, a, 1e-9) == 1.0


# ----------------------------------------------------------------------------- ground truth


def test_normalise_gt_points_per_axis_and_isotropic():
    X = np.random.default_rng(2).normal(size=(500, 3)) * [3.0, 1.0, 0.2] + [5.0, -1.0, 2.0]
    Y = normalise_gt_points(X)
    assert np.allclose(Y.mean(0), 0.0, atol=1e-12) and np.allclose(Y.std(0), 1.0)
    Z = normalise_gt_points(torch.from_numpy(X), per_axis=False)
    assert (Z**2).sum(1).mean() == pytest.approx(3.0)
    assert np.allclose(Z / (Z[1] - Z[0])[0], (X - X.mean(0)) / (X[1] - X[0])[0])  # same shape, one scale


def test_sample_mesh_points_is_area_weighted_and_on_the_surface():
    # Two triangles in different planes with areas 1/2 and 3/2.
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 1, 1]])
    F = np.array([[0, 1, 2], [3, 4, 5]])
    n = 4000
    X = sample_mesh_points(V, torch.from_numpy(F), n, seed=3)
    assert X.shape == (n, 3) and np.array_equal(X, sample_mesh_points(V, F, n, seed=3))
    upper = X[:, 2] > 0.5
    assert np.allclose(X[~upper, 2], 0.0) and np.allclose(X[upper, 2], 1.0)
    # Inside each triangle: x, y >= 0 and x / width + y <= 1.
    width = np.where(upper, 3.0, 1.0)
    assert (X[:, :2] >= -1e-12).all() and (X[:, 0] / width + X[:, 1] <= 1 + 1e-12).all()
    assert abs(upper.mean() - 0.75) < 4 * math.sqrt(0.75 * 0.25 / n)
    # Uniform inside a triangle: the sample mean is its centroid.
    assert np.allclose(X[upper].mean(0), V[3:].mean(0), atol=0.05)


# ----------------------------------------------------------------------------- d_pcl


def brute_d_pcl(pred: np.ndarray, gt: np.ndarray, n_starts: int = 60, steps: int = 60) -> float:
    """An independent reference: variance matching, then dense-matrix symmetric ICP from many
    random starts (det-fixed Kabsch from scipy's Rotation.align_vectors), best Chamfer kept."""
    P, G = pred - pred.mean(0), gt - gt.mean(0)
    P = P * np.sqrt((G**2).sum(1).mean() / (P**2).sum(1).mean())
    best = np.inf
    for R0 in Rotation.random(n_starts, random_state=7).as_matrix():
        R, t = R0, np.zeros(3)
        for _ in range(steps):
            A = P @ R.T + t
            D = np.linalg.norm(A[:, None] - G[None], axis=-1)  # (N, M)
            best = min(best, 0.5 * (D.min(1).mean() + D.min(0).mean()))
            X = np.concatenate([P, P[D.argmin(0)]])
            Y = np.concatenate([G[D.argmin(1)], G])
            w = np.concatenate([np.full(len(P), 0.5 / len(P)), np.full(len(G), 0.5 / len(G))])
            mx, my = w @ X, w @ Y
            rot, _ = Rotation.align_vectors(Y - my, X - mx, weights=w)
            R = rot.as_matrix()
            t = my - R @ mx
    return best


def test_rigid_procrustes_matches_geometry_procrustes():
    rng = np.random.default_rng(4)
    X, Y = rng.normal(size=(5, 20, 3)), rng.normal(size=(5, 20, 3))
    w = rng.random(20)
    R, t = _rigid_procrustes(X, Y, w / w.sum())
    R_ref, t_ref, _ = procrustes(torch.from_numpy(X), torch.from_numpy(Y),
                                 torch.from_numpy(w).expand(5, -1))
    assert np.allclose(R, R_ref.numpy()) and np.allclose(t, t_ref.numpy())
    assert np.allclose(np.linalg.det(R), 1.0)


def test_cube_rotations_are_the_24_distinct_proper_rotations():
    Q = cube_rotations()
    assert Q.shape == (24, 3, 3) and np.allclose(Q[0], np.eye(3))
    assert np.allclose(np.linalg.det(Q), 1.0) and len({q.tobytes() for q in Q}) == 24


def test_d_pcl_matches_a_brute_force_search():
    rng = np.random.default_rng(5)
    gt = chiral_cloud(45, seed=6)
    pred = 1.7 * (gt[:40] + 0.05 * rng.normal(size=(40, 3))) @ rotation(120, [1, 2, -1]).T + 4.0
    reference = brute_d_pcl(pred, gt)
    # ICP converges to a minimum of squared distances, which is within a fraction of a percent
    # of the lowest mean distance the brute force meets on its way; a wrong basin is far off.
    assert d_pcl(pred, gt) == pytest.approx(reference, rel=1e-2)


@pytest.mark.parametrize("deg, axis", [(30, [0, 0, 1]), (150, [1, 2, 3])])
def test_d_pcl_of_a_moved_and_rescaled_copy_is_zero(deg, axis):
    gt = chiral_cloud(600, seed=8)
    order = np.random.default_rng(9).permutation(len(gt))
    pred = 2.5 * gt[order] @ rotation(deg, axis).T + [3.0, -1.0, 2.0]
    assert d_pcl(pred, gt) < 1e-9
    assert d_pcl(torch.from_numpy(pred).float(), gt) < 1e-5


def test_d_pcl_needs_its_multiple_starts():
    # ICP started at the identity stays in a wrong minimum for a 150-degree rotation.
    gt = chiral_cloud(600, seed=8)
    gt = gt - gt.mean(0)
    pred = gt @ rotation(150, [0, 1, 0]).T
    _, _, from_identity = _icp(pred, gt, pred, gt, np.eye(3)[None], 100, 0.0)
    assert from_identity[0] > 0.05
    assert d_pcl(pred, gt) < 1e-9


def test_d_pcl_does_not_forgive_a_mirror_image():
    gt = chiral_cloud(600, seed=8)
    mirrored = gt * [-1.0, 1.0, 1.0]
    noise_floor = chamfer(gt[::2], gt[1::2])  # two half-samples of the same surface
    assert d_pcl(mirrored, gt) > 0.05
    assert d_pcl(mirrored, gt) > 1.1 * noise_floor
    # The aligned cloud is s R (mirrored) + t with det R = +1 and s the variance ratio.
    aligned = align_for_pcl(mirrored, gt)
    R, t, s = procrustes(*(torch.from_numpy(x)[None] for x in (mirrored, aligned)),
                         allow_scale=True, allow_reflection=True)
    assert torch.linalg.det(R).item() == pytest.approx(1.0)
    assert s.item() == pytest.approx(np.sqrt(gt.var(0).sum() / mirrored.var(0).sum()))
    assert np.allclose(s.item() * mirrored @ R[0].numpy().T + t.numpy(), aligned, atol=1e-9)


def test_d_pcl_on_resampled_surfaces_reaches_the_true_alignment():
    V = chiral_cloud(300, seed=10)
    F = np.array([[i, (i + 1) % 300, (i + 7) % 300] for i in range(300)])  # a chiral triangle soup
    gt = sample_mesh_points(V, F, 800, seed=1)
    R = rotation(150, [1, -1, 0.5])
    pred = 0.3 * sample_mesh_points(V, F, 700, seed=2) @ R.T + 5.0
    # The true motion undone, with d_pcl's own centring and variance matching.
    P = (pred - pred.mean(0)) @ R
    truth = chamfer(P * np.sqrt(((gt - gt.mean(0)) ** 2).sum(1).mean() / (P**2).sum(1).mean()), gt - gt.mean(0))
    value = d_pcl(pred, gt)
    assert value == pytest.approx(truth, rel=0.05)
    aligned = align_for_pcl(pred, gt)
    assert chamfer(aligned, gt) == pytest.approx(value, rel=1e-9)
    # Units: the ground truth's. Scaling it scales d_pcl; scaling the prediction does not.
    assert d_pcl(pred, 2.0 * gt) == pytest.approx(2.0 * value, rel=1e-3)
    assert d_pcl(7.0 * pred, gt) == pytest.approx(value, rel=1e-3)


# ----------------------------------------------------------------------------- d_depth


def test_d_depth_hand_value_affine_invariance_and_flip():
    gt = np.array([[5.0, 5.0], [9.0, 9.0]])  # mean 7, std 2
    pred = np.array([[0.0, 1.0], [1.0, 2.0]])  # mean 1, std 1/sqrt(2)
    mask = np.ones((2, 2), dtype=bool)
    # Normalised pred = 7 + 2 sqrt(2) (pred - 1) = [7 - 2.83, 7, 7, 7 + 2.83]; mean |err| = sqrt(2).
    assert d_depth(pred, gt, mask) == pytest.approx(math.sqrt(2))
    assert d_depth(pred, gt, mask, relative=True) == pytest.approx(math.sqrt(2) / 2)
    rng = np.random.default_rng(11)
    depth = 3.0 + rng.random((1, 8, 8))
    m = rng.random((1, 8, 8)) > 0.3
    outside = np.where(m, 0.3 * depth - 7.0, np.nan)  # NaN outside the mask is never read
    assert d_depth(outside, depth, m) == pytest.approx(0.0, abs=1e-12)
    assert d_depth(-depth, depth, m) > 0.1
    assert d_depth(-depth, depth, m, flip=True) == pytest.approx(0.0, abs=1e-12)


def test_d_depth_batched_is_per_image_and_matches_a_loop():
    rng = np.random.default_rng(12)
    gt, pred = 4.0 + rng.random((3, 1, 6, 7)), rng.random((3, 1, 6, 7))
    mask = rng.random((3, 1, 6, 7)) > 0.4
    out = d_depth(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(mask), flip=True)
    assert out.shape == (3,)
    for b in range(3):
        g, p = gt[b][mask[b]], pred[b][mask[b]]
        errors = [np.abs((s * p - (s * p).mean()) / p.std() * g.std() + g.mean() - g).mean() for s in (1, -1)]
        assert out[b] == pytest.approx(min(errors), rel=1e-12)


# ----------------------------------------------------------------------------- canonical maps


def random_kappa(B: int, H: int, W: int, seed: int):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(B, 3, H, W))
    return k / np.linalg.norm(k, axis=1, keepdims=True), rng.random((B, 1, H, W)) > 0.3


def apply(Q: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    return np.einsum("ij,bjhw->bihw", Q, kappa)


def test_canonical_map_error_forgives_rotations_and_reflections():
    gt, mask = random_kappa(2, 9, 10, seed=14)
    R = rotation(70, [1, 2, 3])
    assert canonical_map_error(apply(R, gt), gt, mask) == pytest.approx(0.0, abs=1e-5)
    mirror = R @ np.diag([-1.0, 1.0, 1.0])
    assert canonical_map_error(torch.from_numpy(apply(mirror, gt)), gt, mask) == pytest.approx(0.0, abs=1e-5)
    Q = fit_kappa_alignment(apply(mirror, gt), gt, mask)
    assert np.allclose(Q, mirror.T) and np.linalg.det(Q) == pytest.approx(-1.0)


def test_canonical_map_error_known_angle_with_a_fitted_alignment():
    train, train_mask = random_kappa(2, 8, 8, seed=15)
    test, test_mask = random_kappa(2, 8, 8, seed=16)
    R = rotation(40, [0, 1, 1])
    Q = fit_kappa_alignment(apply(R, train), train, train_mask)  # fitted on "training images"
    # Tilt every test vector by exactly 10 degrees towards a random perpendicular direction.
    rng = np.random.default_rng(17)
    u = rng.normal(size=test.shape)
    u -= (u * test).sum(1, keepdims=True) * test
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    theta = np.deg2rad(10.0)
    tilted = math.cos(theta) * test + math.sin(theta) * u
    assert canonical_map_error(apply(R, tilted), test, test_mask, alignment=Q) == pytest.approx(10.0, rel=1e-6)
    # Fitting on the evaluated images themselves can only do better (optimistic).
    assert canonical_map_error(apply(R, tilted), test, test_mask) <= 10.0 + 1e-9


def test_fit_kappa_alignment_beats_every_other_orthogonal_matrix():
    gt, mask = random_kappa(1, 7, 7, seed=18)
    pred = apply(rotation(30, [1, 0, 0]), gt) + 0.3 * random_kappa(1, 7, 7, seed=19)[0]
    Q = fit_kappa_alignment(pred, gt, mask)
    p = pred.transpose(0, 2, 3, 1)[mask[:, 0]]
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    g = gt.transpose(0, 2, 3, 1)[mask[:, 0]]
    others = Rotation.random(2000, random_state=20).as_matrix()
    others = np.concatenate([others, others @ np.diag([1.0, 1.0, -1.0])])  # rotations and reflections
    scores = np.einsum("kij,nj,ni->k", others, p, g)  # sum_n <M_k p_n, g_n>
    assert np.einsum("ij,nj,ni->", Q, p, g) >= scores.max()


# ----------------------------------------------------------------------------- bad inputs

GOOD = np.random.default_rng(21).normal(size=(10, 3))
KAPPA, KMASK = random_kappa(1, 4, 4, seed=22)


@pytest.mark.parametrize("call, name", [
    (lambda: chamfer(GOOD[:, :2], GOOD), "a"),
    (lambda: chamfer(GOOD, np.zeros((0, 3))), "b"),
    (lambda: chamfer(GOOD, np.where(GOOD > 1, np.nan, GOOD)), "b"),
    (lambda: fscore(GOOD, GOOD, 0.0), "threshold"),
    (lambda: fscore_curve(GOOD, GOOD, [[0.1]]), "thresholds"),
    (lambda: d_pcl(np.ones((10, 3)), GOOD), "pred_points"),
    (lambda: d_pcl(GOOD, GOOD, n_init=0), "n_init"),
    (lambda: ICPSettings(n_fine=1), "n_fine"),
    (lambda: normalise_gt_points(GOOD * [1, 1, 0]), "points"),
    (lambda: sample_mesh_points(GOOD, [[0, 1, 10]], 5), "faces"),
    (lambda: sample_mesh_points(GOOD, [[0, 1, 2]], 0), "n"),
    (lambda: d_depth(np.ones((2, 3)), np.ones((3, 3)), np.ones((3, 3), bool)), "pred_depth"),
    (lambda: d_depth(np.ones((3, 3)), np.ones((3, 3)), np.zeros((3, 3), bool)), "mask"),
    (lambda: d_depth(np.full((3, 3), np.nan), np.ones((3, 3)), np.ones((3, 3), bool)), "pred_depth"),
    (lambda: d_depth(np.ones((1, 2, 3, 3)), np.ones((1, 2, 3, 3)), np.ones((1, 2, 3, 3), bool)), "gt_depth"),
    (lambda: canonical_map_error(KAPPA, KAPPA, np.zeros_like(KMASK)), "mask"),
    (lambda: canonical_map_error(KAPPA * 0, KAPPA, KMASK | True), "kappa_pred"),
    (lambda: canonical_map_error(KAPPA, KAPPA[:, :2], KMASK), "kappa_gt"),
    (lambda: canonical_map_error(KAPPA, KAPPA, KMASK, alignment=2 * np.eye(3)), "alignment"),
])
def test_bad_inputs_raise_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        call()
