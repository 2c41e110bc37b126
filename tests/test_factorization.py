"""Classic NR-SFM baselines: rigid Tomasi-Kanade factorisation and EM-PPCA.

Every test compares the recovered 3D with the ground truth of ``data_synth.lowrank``, up to
the documented ambiguity (one global depth flip of the camera frame; a global rotation and
reflection of the canonical frame).
"""
import torch
import pytest

from data_synth.lowrank import random_lowrank_keypoints
from minic3dm.geometry import procrustes, random_rotations
from minic3dm.nrsfm.empca import fit_empca
from minic3dm.nrsfm.factorization import fit_rigid_factorization
from minic3dm.nrsfm.metrics import flat_depth_baseline, mpjpe, normalised_error


def _hemisphere_rigid_data(n_frames=200, seed=0):
    """A rigid shape seen from one hemisphere of viewing directions, with 2D translations."""
    shape = random_lowrank_keypoints(n_frames=1, seed=seed, rigid=True)["mean_shape"].double()
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(4 * n_frames, generator=g, dtype=torch.float64)
    R = R[R[:, 2, 2] > 0][:n_frames]  # the optical axis, in the canonical frame, has z > 0
    t = torch.zeros(n_frames, 3, dtype=torch.float64)
    t[:, :2] = torch.randn(n_frames, 2, generator=g, dtype=torch.float64)
    X_cam = shape @ R.transpose(1, 2) + t[:, None]
    return X_cam[..., :2], X_cam, shape, t


def test_rigid_random_views_recovered_up_to_one_global_flip():
    data = random_lowrank_keypoints(n_frames=300, rigid=True)
    result = fit_rigid_factorization(data["keypoints"])
    assert result.keypoints_3d.shape == (300, 15, 3)
    assert result.basis.shape == (1, 15, 3) and result.alpha.shape == (300, 0)
    assert normalised_error(result.keypoints_3d, data["keypoints_3d"]).max() < 1e-3
    # The ambiguity is a single flip for all frames, not one per frame.
    gt = data["keypoints_3d"].double()
    radius = gt.pow(2).sum(-1).mean(-1).sqrt()
    direct = mpjpe(result.keypoints_3d, gt, flip=False) / radius
    flipped = mpjpe(result.keypoints_3d * torch.tensor([1.0, 1.0, -1.0]), gt, flip=False) / radius
    assert min(direct.max(), flipped.max()) < 1e-3


def test_rigid_hemisphere_views_shape_rotations_and_translations():
    y, X_cam, shape, t = _hemisphere_rigid_data()
    result = fit_rigid_factorization(y)
    assert normalised_error(result.keypoints_3d, X_cam).max() < 1e-3
    assert torch.allclose(result.t, t, atol=1e-9)
    assert torch.allclose(result.keypoints_3d[..., :2], y, atol=1e-9)
    R = result.R
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=R.dtype).expand_as(R), atol=1e-9)
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(R), dtype=R.dtype), atol=1e-9)
    # The canonical shape is recovered up to a global rotation and reflection.
    Q, t_align, _ = procrustes(result.basis, shape[None], allow_reflection=True)
    aligned = result.basis @ Q.transpose(1, 2) + t_align[:, None]
    assert (aligned - shape).norm(dim=-1).max() < 1e-6


def test_rigid_factorization_rejects_missing_points_and_bad_input():
    data = random_lowrank_keypoints(n_frames=20, rigid=True)
    visibility = torch.ones(20, 15, dtype=torch.bool)
    visibility[3, 4] = False
    with pytest.raises(ValueError, match="fit_empca"):
        fit_rigid_factorization(data["keypoints"], visibility)
    with pytest.raises(ValueError, match="keypoints"):
        fit_rigid_factorization(data["keypoints"][0])
    with pytest.raises(ValueError, match="visibility"):
        fit_rigid_factorization(data["keypoints"], visibility[:, :3])
    nan = data["keypoints"].clone()
    nan[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        fit_rigid_factorization(nan)
    with pytest.raises(ValueError, match="N >= 2"):
        fit_rigid_factorization(data["keypoints"][:1])


def _dropout(n_frames, rate, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n_frames, 15, generator=g) >= rate


def test_empca_beats_flat_depth_on_nonrigid_random_views():
    # Measured on 300 frames, 60 iterations, seeds 0-3: EM-PPCA 0.0002-0.0085, flat depth
    # 0.44-0.48, rigid factorisation about 0.48.
    data = random_lowrank_keypoints(n_frames=300)
    result = fit_empca(data["keypoints"], None, n_basis=4, n_iter=60)
    assert result.basis.shape == (5, 15, 3) and result.alpha.shape == (300, 4)
    error = normalised_error(result.keypoints_3d, data["keypoints_3d"]).mean()
    flat = normalised_error(flat_depth_baseline(data["keypoints"]), data["keypoints_3d"]).mean()
    assert flat > 0.4
    assert error < 0.02
    R = result.R
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(R), dtype=R.dtype), atol=1e-5)


def test_empca_handles_missing_points():
    # Measured on 300 frames, 60 iterations, 30% dropout, seeds 0-3: 0.006-0.033 over all
    # keypoints (the invisible ones included), against 0.44-0.48 for flat depth.
    data = random_lowrank_keypoints(n_frames=300)
    visibility = _dropout(300, 0.3, seed=100)
    keypoints = data["keypoints"].clone()
    keypoints[~visibility] = float("nan")  # missing points must not be read
    result = fit_empca(keypoints, visibility, n_basis=4, n_iter=60)
    for name in ("keypoints_3d", "R", "t", "basis", "alpha"):
        assert torch.isfinite(getattr(result, name)).all(), name
    assert normalised_error(result.keypoints_3d, data["keypoints_3d"]).mean() < 0.06


def test_empca_likelihood_decreases_and_is_deterministic():
    data = random_lowrank_keypoints(n_frames=100, seed=3)
    visibility = _dropout(100, 0.2, seed=4)
    first = fit_empca(data["keypoints"], visibility, n_basis=2, n_iter=20, seed=5)
    second = fit_empca(data["keypoints"], visibility, n_basis=2, n_iter=20, seed=5)
    history = torch.tensor(first.history)
    assert len(history) == 21
    assert (history[1:] <= history[:-1] + 1e-9).all()  # EM never increases the NLL
    assert torch.equal(first.keypoints_3d, second.keypoints_3d)


def test_empca_rejects_bad_input():
    data = random_lowrank_keypoints(n_frames=20)
    with pytest.raises(ValueError, match="n_basis"):
        fit_empca(data["keypoints"], None, n_basis=0)
    with pytest.raises(ValueError, match="visibility"):
        fit_empca(data["keypoints"], torch.ones(20, 14, dtype=torch.bool), n_basis=2)
    few = torch.ones(20, 15, dtype=torch.bool)
    few[0, 1:] = False
    with pytest.raises(ValueError, match="at least 2 visible"):
        fit_empca(data["keypoints"], few, n_basis=2)
    with pytest.raises(ValueError, match="weights in"):
        fit_empca(data["keypoints"], torch.full((20, 15), 2.0), n_basis=2)
