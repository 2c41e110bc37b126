"""The teacher's reliability: rotation error, the pose search, rigid and occlusion-heavy data, and
frames with too few visible keypoints, all against the renderer's ground truth."""
import math

import pytest
import torch

from data_synth import make_dataset
from data_synth.spiky import spiky
from minic3dm.geometry import random_rotations, rotation_angle, so3_exp
from minic3dm.nrsfm import C3DPOConfig, flat_depth_baseline, normalised_error, rotation_error
from minic3dm.nrsfm.c3dpo_losses import reprojection_loss
from minic3dm.nrsfm.pose_search import octahedral_rotations, search_poses
from minic3dm.teacher import MIN_VISIBLE, fit_teacher, lift, teacher_inputs
from minic3dm.train import TrainConfig, default_model_config, train_c3dm


def test_rotation_error_forgives_one_global_rotation_only():
    R = random_rotations(50, torch.Generator().manual_seed(0), dtype=torch.float64)
    G = random_rotations(1, torch.Generator().manual_seed(1), dtype=torch.float64)[0]
    assert rotation_error(R @ G.T, R).max() < 1e-3  # the fit's own canonical frame is free
    turned = R.clone()
    turned[0] = R[0] @ so3_exp(torch.tensor([0.0, math.pi / 2, 0.0], dtype=torch.float64))
    errors = rotation_error(turned @ G.T, R)
    assert abs(errors[0] - 90) < 5 and errors[1:].median() < 2


def test_rotation_error_mirror_is_forgiven_only_when_asked():
    R = random_rotations(50, torch.Generator().manual_seed(0), dtype=torch.float64)
    Z = torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    mirrored = R * Z[:, None] * Z  # the depth-flipped solution of an orthographic fit
    assert rotation_error(mirrored, R).mean() > 20
    assert rotation_error(mirrored, R, allow_mirror=True).max() < 1e-3


def test_rotation_error_rejects_bad_shapes():
    with pytest.raises(ValueError, match="R_pred"):
        rotation_error(torch.eye(3), torch.eye(3)[None])
    with pytest.raises(ValueError, match="same shape"):
        rotation_error(torch.eye(3).expand(2, 3, 3), torch.eye(3).expand(3, 3, 3))


def test_octahedral_rotations_are_the_cube_group():
    G = octahedral_rotations(torch.float64)
    assert G.shape == (24, 3, 3) and torch.equal(G[0], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(torch.linalg.det(G), torch.ones(24, dtype=torch.float64))
    products = (G[:, None] @ G[None]).reshape(-1, 9)
    assert len({tuple(p.round().tolist()) for p in products}) == 24  # closed under composition


@pytest.mark.parametrize("perspective", [False, True])
def test_pose_search_turns_wrong_frames_back(perspective):
    """Frames started a half or quarter turn away from their true pose come back; right ones stay."""
    g = torch.Generator().manual_seed(0)
    X = torch.randn(10, 3, generator=g)
    X = X - X.mean(0)
    R_true = random_rotations(60, g)
    X_cam = X @ R_true.transpose(1, 2)
    if perspective:
        X_cam = X_cam + torch.tensor([0.0, 0.0, 5.0])
        q = X_cam[..., :2] / X_cam[..., 2:]
    else:
        q = X_cam[..., :2] - X_cam[..., :2].mean(1, keepdim=True)
    w = torch.ones(60, 10)
    wrong = torch.arange(60) % 3 != 0
    axes = torch.tensor([[0.0, math.pi, 0.0], [math.pi / 2, 0.0, 0.0]]).repeat(30, 1)
    start = torch.where(wrong[:, None, None], R_true @ so3_exp(axes), R_true)  # turned in the canonical frame
    start = start @ so3_exp(0.1 * torch.randn(60, 3, generator=g))  # and a little off

    def frame_loss(index, alpha, R):
        return reprojection_loss(X.expand(len(index), 10, 3), R, q[index], w[index], perspective, 0.01)

    _, R_found, switched = search_poses(frame_loss, torch.zeros(60, 0), start, n_steps=40, lr=1e-2)
    angle = lambda R: torch.rad2deg(rotation_angle(R, R_true))  # the shape is the true one: no gauge
    assert angle(start)[wrong].min() > 60
    assert angle(R_found).max() < 10  # the search only settles candidates; the refinement after it converges
    assert switched[wrong].all()


@pytest.fixture(scope="module")
def spiky_ortho():
    return make_dataset(spiky("orthographic"), 400, seed=0, progress=False)


def test_spiky_is_occlusion_heavy(spiky_ortho):
    visible = spiky_ortho.arrays["keypoint_visibility"].sum(1)
    assert spiky_ortho.arrays["keypoints"].shape[1] == 12
    assert (visible <= 7).mean() > 0.9 and visible.mean() < 6


@pytest.mark.slow
def test_rigid_teacher_on_an_occlusion_heavy_category_beats_flat_depth(spiky_ortho):
    """3-7 of 12 keypoints per view: C3DPO with a rigid basis (D = 0) recovers the shape."""
    teacher = fit_teacher(spiky_ortho, n_basis=0, seed=0,
                          config=C3DPOConfig(n_steps=300, n_refine_steps=400))
    X = torch.from_numpy(spiky_ortho.arrays["keypoints_3d"])
    v = torch.from_numpy(spiky_ortho.arrays["keypoint_visibility"])
    kp, _, _ = teacher_inputs(spiky_ortho)
    error = normalised_error(teacher.keypoints_3d, X, v).mean().item()
    flat = normalised_error(flat_depth_baseline(torch.where(v[..., None], kp, 0)), X, v).mean().item()
    rotations = rotation_error(teacher.R, torch.from_numpy(spiky_ortho.arrays["R"])).mean().item()
    print(f"normalised error {error:.3f}, flat depth {flat:.3f}, R* error {rotations:.1f} deg")
    assert teacher.basis.shape == (1, 12, 3)
    assert error < 0.25 * flat and rotations < 5


@pytest.fixture(scope="module")
def sparse_views():
    """Spiky views with half the visible keypoints dropped: some frames keep fewer than three."""
    data = make_dataset(spiky("perspective"), 120, seed=1, image_size=32, keypoint_dropout=0.5, progress=False)
    assert (data.arrays["keypoint_visibility"].sum(1) < MIN_VISIBLE).any()
    return data


@pytest.mark.slow
def test_teacher_leaves_out_frames_without_information(sparse_views):
    few = torch.from_numpy(sparse_views.arrays["keypoint_visibility"].sum(1) < MIN_VISIBLE)
    with pytest.warns(UserWarning, match=f"{int(few.sum())} of 120 frames have fewer than 3"):
        teacher = fit_teacher(sparse_views, n_basis=0, seed=0, config=C3DPOConfig(n_steps=50, n_refine_steps=50))
    assert torch.equal(teacher.fitted, ~few)
    assert teacher.R.shape == (120, 3, 3) and teacher.alpha.shape == (120, 0)
    assert torch.equal(teacher.R[few], torch.eye(3).expand(int(few.sum()), 3, 3))
    lifted = lift(teacher, sparse_views.subset(range(40)))
    assert torch.equal(lifted.fitted, ~few[:40])


@pytest.mark.slow
def test_make_dataset_fit_teacher_train_c3dm_runs_end_to_end(sparse_views):
    """The whole pipeline on data where some frames have no usable keypoints: those frames are
    left out of training with a warning, and training runs."""
    with pytest.warns(UserWarning, match="left out of the teacher fit"):
        teacher = fit_teacher(sparse_views, n_basis=0, seed=0, config=C3DPOConfig(n_steps=50, n_refine_steps=50))
    n_left_out = int((~teacher.fitted).sum())
    tiny = dict(widths=(8, 16, 16, 16), fused_channels=8, head_hidden=16, mlp_hidden=16, D_beta=4)
    config = TrainConfig(max_steps=3, batch_size=4, progress=False, model=default_model_config(sparse_views[0], 0, **tiny))
    with pytest.warns(UserWarning, match=f"train_c3dm: {n_left_out} of 120 samples have no teacher targets"):
        model = train_c3dm(sparse_views, teacher, config)
    assert len(model.history) == 3 and all(math.isfinite(h["total"]) for h in model.history)
