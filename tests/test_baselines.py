"""Tests of minic3dm.evaluate.baselines against the renderer's ground truth: the posed template
reproduces the depth of an alpha = 0 render, the teacher-frame similarity is recovered, a
rigidly moved copy of the ground-truth cloud scores ~0 (and App. E's per-axis normalisation
does not: the documented reason for the isotropic default), C3DM's 360 deg cloud agrees with its
own depth map, and a rigid (D = 0) C3DM trains."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from data_synth import get_category, make_dataset, render_batch, view_rotation
from minic3dm.evaluate import (RigidTeacher, Similarity, c3dm_clouds, c3dm_predictions, d_depth, d_pcl,
                               fill_missing, gt_cloud, mean_shape_depth, normalise_gt_points,
                               rigid_teacher, teacher_frame, template_clouds, template_depth)
from minic3dm.geometry import random_rotations
from minic3dm.model import C3DM, C3DMConfig
from minic3dm.train import TrainConfig, train_c3dm

TINY = dict(widths=(8, 16, 16, 16), fused_channels=8, head_hidden=16, mlp_hidden=16, D_beta=4)


def poses(n: int, seed: int, distance: float):
    g = torch.Generator().manual_seed(seed)
    angles = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([6.0, 0.8, 0.4])  # azimuth, elevation, roll
    R = view_rotation(angles[:, 0], angles[:, 1], angles[:, 2]).float()
    t = torch.tensor([0.0, 0.0, distance]) + 0.05 * torch.randn(n, 3, generator=g)
    return R, t


def proper_rotation(seed: int) -> torch.Tensor:
    return random_rotations(1, torch.Generator().manual_seed(seed))[0].float()


@pytest.mark.parametrize("name", ["car", "face"])  # perspective and orthographic
def test_template_at_the_true_pose_reproduces_the_render_of_alpha_zero(name):
    category = get_category(name)
    R, t = poses(3, seed=1, distance=category.camera.distance)
    rendered = render_batch(category, R, t, 48)  # alpha = 0, rest pose
    K, mask = rendered["intrinsics"], rendered["mask"]
    depth = mean_shape_depth(category, R, t, K, category.camera.model, mask)
    assert float(d_depth(depth, rendered["depth"], mask, relative=True).max()) < 1e-5
    # ... and an instance with a deformation is measurably different from the template.
    alpha = torch.tensor(category.alpha_std).expand(3, -1) * 2.0
    deformed = render_batch(category, R, t, 48, alpha=alpha)
    both = deformed["mask"] & mask
    assert float(d_depth(depth, deformed["depth"], both, relative=True).mean()) > 0.02


def test_teacher_frame_recovers_the_similarity_and_poses_the_template_like_the_truth():
    category = get_category("car")
    template_kp = category.keypoints_on(category.template_mesh()[0])  # (K, 3)
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0]))
    M, c = proper_rotation(3) @ mirror, torch.tensor([0.3, -0.2, 0.5])
    frame = teacher_frame(category, SimpleNamespace(basis=(1.7 * template_kp @ M.T + c)[None]))
    assert abs(frame.s - 1.7) < 1e-4 and torch.allclose(frame.M, M, atol=1e-4) and torch.allclose(frame.c, c, atol=1e-4)

    # A teacher frame rotated by M (s = 1): the prediction R' = R M^T, t' = t - R' c poses the
    # template in the teacher frame exactly where the true pose puts it.
    M = proper_rotation(4)
    frame = teacher_frame(category, SimpleNamespace(basis=(template_kp @ M.T + c)[None]))
    R, t = poses(2, seed=2, distance=category.camera.distance)
    R_pred = R @ M.T
    t_pred = t - (R_pred @ c[:, None])[..., 0]
    K = category.camera_at(48).intrinsics()
    truth = template_depth(category, R, t, K, "perspective", 48)
    posed = template_depth(category, R_pred, t_pred, K, "perspective", 48, frame=frame)
    mask = truth > 0
    assert (posed[mask] > 0).float().mean() > 0.99
    assert float(d_depth(posed * mask, truth, mask).max()) < 1e-3


def test_fill_missing_takes_the_nearest_covered_pixel():
    depth = torch.zeros(2, 1, 5, 5)
    depth[0, 0, 1, 1], depth[0, 0, 3, 4] = 2.0, 7.0
    mask = torch.zeros(2, 1, 5, 5, dtype=torch.bool)
    mask[:, 0, 0:2, 0:2] = True
    mask[:, 0, 4, 4] = True
    out = fill_missing(depth, mask)
    assert torch.equal(out[0, 0, 0:2, 0:2], torch.full((2, 2), 2.0))
    assert out[0, 0, 4, 4] == 7.0 and out[0, 0, 3, 4] == 0.0  # outside the mask: 0
    assert torch.equal(out[1], mask[1].float())  # nothing rendered: the constant 1 on the mask
    with pytest.raises(ValueError, match="mask"):
        fill_missing(depth, mask.float())


@pytest.fixture(scope="module")
def car_sample():
    return make_dataset("car", 1, seed=5, progress=False)[0]


def test_a_rigidly_moved_and_rescaled_copy_of_the_ground_truth_scores_zero(car_sample):
    s = car_sample
    G = gt_cloud(s["mesh_vertices"], s["mesh_faces"], 800, seed=0)
    assert np.allclose(G.mean(0), 0, atol=1e-9) and abs((G**2).sum(1).mean() - 3) < 1e-9  # isotropic
    Q = proper_rotation(7).double().numpy()
    moved = 4.0 * G @ Q.T + np.array([1.0, -2.0, 3.0])
    assert d_pcl(moved, G) < 1e-6
    # App. E's per-axis normalisation: the same copy has a floor far above Chamfer's sampling
    # resolution, because ICP only rescales isotropically (a car becomes as tall as it is long).
    G_axis = gt_cloud(s["mesh_vertices"], s["mesh_faces"], 800, seed=0, per_axis=True, R=s["R"], t=s["t"])
    assert np.allclose(G_axis.std(0), 1, atol=1e-9)
    assert d_pcl(moved, G_axis) > 0.2
    # ... and normalising the rotated copy per axis too does not remove it (rotation mixes axes).
    assert d_pcl(normalise_gt_points(moved), G_axis) > 0.2


def test_per_axis_ground_truth_does_not_depend_on_the_camera():
    category = get_category("bird")
    R, t = poses(2, seed=3, distance=category.camera.distance)
    alpha = torch.tensor(category.alpha_std).expand(2, -1)
    out = render_batch(category, R, t, 32, alpha=alpha)
    clouds = [gt_cloud(out["mesh_vertices"][i], category.faces, 300, seed=1, per_axis=True, R=R[i], t=t[i])
              for i in range(2)]
    assert np.allclose(clouds[0], clouds[1], atol=1e-4)
    with pytest.raises(ValueError, match="R"):
        gt_cloud(out["mesh_vertices"][0], category.faces, 10, per_axis=True)


def test_template_clouds_are_one_shape_in_several_poses():
    category = get_category("face")
    R, t = poses(2, seed=4, distance=category.camera.distance)
    cloud = template_clouds(category, R, 200, seed=0)
    assert cloud.shape == (2, 200, 3)
    assert d_pcl(cloud[0], cloud[1]) < 1e-5  # one shape, two poses


def test_c3dm_cloud_at_its_own_pixels_is_its_depth_map():
    data = make_dataset("car", 2, seed=2, image_size=32, progress=False)
    images, masks = torch.from_numpy(data.arrays["image"]), torch.from_numpy(data.arrays["mask"])
    K = tuple(map(tuple, data.arrays["intrinsics"][0].tolist()))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = C3DM(C3DMConfig(D=3, image_size=32, camera_model="perspective", intrinsics=K, **TINY))
    out = model.reconstruct(images, masks)
    inside = out.mask[1, 0]
    bank = out.kappa[1].permute(1, 2, 0)[inside]  # (M, 3): image 1's own embeddings
    cloud = c3dm_clouds(model, images, masks, bank, batch=1)
    assert cloud.shape == (2, bank.shape[0], 3)
    assert torch.allclose(cloud[1], out.points[1].permute(1, 2, 0)[inside], atol=1e-5)
    pred = c3dm_predictions(model, images, masks, batch=1)
    assert pred["depth"].shape == (2, 1, 32, 32) and pred["kappa"].shape == (2, 3, 32, 32)
    assert torch.allclose(pred["R"], out.R) and pred["alpha"].shape == (2, 3)
    assert torch.equal(pred["points"][:, 2:3], pred["depth"]) and pred["beta"].shape == (2, model.config.D_beta)
    Ks = torch.from_numpy(data.arrays["intrinsics"])  # (2, 3, 3), equal to the stored K
    with_K = c3dm_predictions(model, images, masks, batch=1, intrinsics=Ks)
    assert all(torch.allclose(with_K[k], pred[k], atol=1e-5) for k in pred)
    farther = c3dm_predictions(model, images, masks, intrinsics=Ks * torch.tensor([2.0, 2.0, 1.0])[:, None])
    assert not torch.allclose(farther["t"], pred["t"])  # the per-image K reaches the translation solve
    with pytest.raises(ValueError, match="intrinsics"):
        c3dm_predictions(model, images, masks, intrinsics=Ks[:1])
    with pytest.raises(ValueError, match="batch"):
        c3dm_clouds(model, images, masks, bank, batch=0)


def test_a_rigid_c3dm_trains_under_the_rigid_view_of_a_teacher():
    data = make_dataset("car", 6, seed=3, image_size=32, progress=False)
    R = torch.from_numpy(data.arrays["R"])
    category = get_category("car")
    basis = torch.stack([category.keypoints_on(category.template_mesh()[0]),
                         torch.randn(len(category.keypoint_names), 3, generator=torch.Generator().manual_seed(0))])
    calls = []
    deformable = SimpleNamespace(basis=basis, alpha=torch.zeros(6, 1), R=R, t=torch.from_numpy(data.arrays["t"]),
                                 predict=lambda *a, **k: calls.append(a) or deformable)
    rigid = rigid_teacher(deformable)
    assert isinstance(rigid, RigidTeacher) and rigid.basis.shape == (1, basis.shape[1], 3)
    assert rigid.alpha.shape == (6, 0)
    assert torch.allclose(rigid.keypoints_3d, basis[0] @ R.transpose(1, 2) + deformable.t[:, None])
    assert isinstance(rigid.predict("keypoints"), RigidTeacher) and calls == [("keypoints",)]
    K = tuple(map(tuple, data.arrays["intrinsics"][0].tolist()))
    config = C3DMConfig(D=0, image_size=32, camera_model="perspective", intrinsics=K, **TINY)
    model = train_c3dm(data, rigid, TrainConfig(max_steps=1, batch_size=3, progress=False, model=config))
    assert model.config.D == 0 and len(model.history) == 1 and np.isfinite(model.history[0]["total"])
    with pytest.raises(ValueError, match="predict"):
        rigid_teacher(SimpleNamespace(basis=basis, R=R, t=deformable.t))


def test_bad_inputs_raise():
    category = get_category("face")
    with pytest.raises(ValueError, match="R"):
        template_depth(category, torch.eye(3), torch.zeros(1, 3), torch.eye(3), "orthographic", 16)
    with pytest.raises(ValueError, match="t"):
        template_depth(category, torch.eye(3)[None], torch.zeros(3), torch.eye(3), "orthographic", 16)
    with pytest.raises(ValueError, match="teacher.basis"):
        teacher_frame(category, SimpleNamespace(basis=torch.zeros(1, 3, 3)))
    assert torch.equal(Similarity(2.0, torch.eye(3), torch.ones(3)).apply(torch.ones(1, 3)), torch.full((1, 3), 3.0))
