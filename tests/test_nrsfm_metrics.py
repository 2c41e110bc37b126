"""Keypoint metrics against values computed by hand on tiny inputs."""
import math

import pytest
import torch

from minic3dm.geometry import random_rotations
from minic3dm.nrsfm.metrics import flat_depth_baseline, mpjpe, normalised_error, pa_mpjpe

FLIP = torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)

# Three points with centroid (1/3, 1/3, 0): the depth flip about it maps z to -z.
GT = torch.tensor([[[0.0, 0.0, 1.0], [1.0, 0.0, -1.0], [0.0, 1.0, 0.0]]], dtype=torch.float64)

# An asymmetric, non-planar tetrahedron-like shape, for the Procrustes tests.
SHAPE = torch.tensor(
    [[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.5], [1.0, 1.0, 1.0]]],
    dtype=torch.float64,
)


def test_mpjpe_forgives_translation_and_depth_flip_but_not_rotation():
    shifted = GT + torch.tensor([5.0, -3.0, 2.0], dtype=torch.float64)
    assert mpjpe(shifted, GT).item() == pytest.approx(0.0, abs=1e-12)
    flipped = shifted * FLIP
    assert mpjpe(flipped, GT, flip=True).item() == pytest.approx(0.0, abs=1e-12)
    # Without the flip: depths (1, -1, 0) against (-1, 1, 0) -> distances 2, 2, 0.
    assert mpjpe(flipped, GT, flip=False).item() == pytest.approx(4.0 / 3.0)
    R = random_rotations(1, torch.Generator().manual_seed(0), dtype=torch.float64)
    assert mpjpe(GT @ R.transpose(1, 2), GT).item() > 0.1


def test_mpjpe_hand_value_visibility_and_scale_align():
    gt = torch.tensor([[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [9.0, 9.0, 9.0]]], dtype=torch.float64)
    pred = torch.tensor([[[0.0, 0.0, 0.0], [2.0, 2.0, 0.0], [float("nan")] * 3]], dtype=torch.float64)
    visibility = torch.tensor([[True, True, False]])
    # Centred: gt (-1,0,0), (1,0,0); pred (-1,-1,0), (1,1,0) -> distances 1, 1.
    assert mpjpe(pred, gt, visibility).item() == pytest.approx(1.0)
    # The RMS radius of the centred visible gt is 1.
    assert normalised_error(pred, gt, visibility).item() == pytest.approx(1.0)
    # Twice the size: centred pred (-2,0,0), (2,0,0) -> distances 1, 1; scale 1/2 fixes it.
    double = 2 * gt
    assert mpjpe(double, gt, visibility).item() == pytest.approx(1.0)
    assert mpjpe(double, gt, visibility, scale_align=True).item() == pytest.approx(0.0, abs=1e-12)


def test_mpjpe_is_per_sample():
    gt = torch.cat([GT, GT + 1.0])
    pred = torch.cat([GT * FLIP, GT + 1.0])
    assert torch.allclose(mpjpe(pred, gt, flip=False), torch.tensor([4.0 / 3.0, 0.0], dtype=torch.float64))


def test_pa_mpjpe_forgives_similarity_but_not_reflection():
    R = random_rotations(1, torch.Generator().manual_seed(1), dtype=torch.float64)
    moved = 3.0 * SHAPE @ R.transpose(1, 2) + torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    assert pa_mpjpe(moved, SHAPE).item() == pytest.approx(0.0, abs=1e-9)
    mirrored = SHAPE * FLIP
    assert pa_mpjpe(mirrored, SHAPE).item() > 0.05
    # mpjpe with the flip forgives exactly this mirror image.
    assert mpjpe(mirrored, SHAPE).item() == pytest.approx(0.0, abs=1e-12)


def test_pa_mpjpe_hand_value():
    # gt: a square in the z = 0 plane; pred: the same square lifted into a saddle z = +-1/2.
    # The cross-covariance sum_k gt_k pred_k^T = diag(2, 2, 0) gives R = I, and the scale is
    # <pred, gt> / |pred|^2 = 4 / 5; each aligned point is then off by
    # |-0.2 gt_k +- 0.4 e_z| = sqrt(0.04 + 0.16).
    gt = torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]]], dtype=torch.float64)
    pred = gt.clone()
    pred[0, :, 2] = torch.tensor([0.5, -0.5, 0.5, -0.5], dtype=torch.float64)
    assert pa_mpjpe(pred, gt).item() == pytest.approx(math.sqrt(0.2))


def test_flat_depth_baseline():
    keypoints = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    flat = flat_depth_baseline(keypoints, depth=7.0)
    assert torch.equal(flat, torch.tensor([[[1.0, 2.0, 7.0], [3.0, 4.0, 7.0]]]))
    # On a shape of constant depth the baseline is exact.
    planar = torch.cat([SHAPE[..., :2], torch.full_like(SHAPE[..., :1], 2.0)], -1)
    assert mpjpe(flat_depth_baseline(planar[..., :2]), planar).item() == pytest.approx(0.0, abs=1e-12)


def test_metrics_reject_bad_input():
    with pytest.raises(ValueError, match="pred"):
        mpjpe(GT[0], GT[0])
    with pytest.raises(ValueError, match="same shape"):
        mpjpe(GT, torch.cat([GT, GT]))
    with pytest.raises(ValueError, match="visibility"):
        mpjpe(GT, GT, torch.ones(1, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="at least 1 visible"):
        mpjpe(GT, GT, torch.zeros(1, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="at least 3 visible"):
        pa_mpjpe(GT, GT, torch.tensor([[True, True, False]]))
    nan = GT.clone()
    nan[0, 1, 2] = math.nan
    with pytest.raises(ValueError, match="pred must be finite"):
        mpjpe(nan, GT)
    with pytest.raises(ValueError, match="gt must be finite"):
        pa_mpjpe(GT, nan)
    with pytest.raises(ValueError, match="zero RMS radius"):
        normalised_error(GT, torch.zeros_like(GT))
    with pytest.raises(ValueError, match="keypoints_2d"):
        flat_depth_baseline(GT)
    with pytest.raises(ValueError, match="finite"):
        flat_depth_baseline(nan[..., :2] * math.nan)
