"""Tests for data_synth categories: the sphere mesh, shape model, priors, viewpoints, from_mesh."""
import math

import numpy as np
import pytest
import torch
import trimesh

import data_synth
from data_synth.categories import ALPHA_TRUNCATION, Category, sphere_mesh
from data_synth.viewpoints import Viewpoint, view_rotation
from data_synth.raster import rasterize

torch.set_num_threads(1)
CUB_NAMES = {"back", "beak", "belly", "breast", "crown", "forehead", "left_eye", "left_leg", "left_wing",
             "nape", "right_eye", "right_leg", "right_wing", "tail", "throat"}


@pytest.fixture(scope="module")
def categories():
    return {name: data_synth.get_category(name) for name in data_synth.CATEGORIES}


def fibonacci_rotations(n):
    """(n, 3, 3) rotations whose viewing directions cover the sphere evenly."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    elevation = torch.asin(1 - 2 * i / n)
    azimuth = math.pi * (1 + 5 ** 0.5) * i
    return view_rotation(azimuth, elevation, torch.zeros(n))


def visible_backfacing_pixels(vertices, faces, n_views=24, image_size=96):
    """Pixels, over views from all around, whose visible face points away from the camera.

    For an embedded (fold-free, self-intersection-free) closed mesh with outward faces, the
    first face a ray from outside meets is always front-facing; a fold or a part pushed
    through the surface shows up as visible back-facing faces. Pixels next to the silhouette
    or to an occluding contour are left out (3x3 neighbourhood not all covered, or a depth
    range over 3 pixels' worth): there a front and a back face meet at equal depth and either
    may win.
    """
    R = fibonacci_rotations(n_views).float()
    radius = float(vertices.norm(dim=-1).max())
    X = vertices[None] @ R.transpose(-1, -2) + torch.tensor([0.0, 0.0, 3 * radius])
    f = image_size / (2.2 * radius)
    K = torch.tensor([[f, 0, image_size / 2], [0, f, image_size / 2], [0, 0, 1.0]])
    fragments = rasterize(X, faces, K, "orthographic", image_size)
    corners = X[:, faces]  # (B, F, 3, 3)
    n = torch.linalg.cross(corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0], dim=-1)
    n_z = (n[..., 2] / n.norm(dim=-1))  # (B, F): > 0 means facing away from the camera
    covered = (fragments.face_index >= 0).float()[:, None]
    interior = torch.nn.functional.avg_pool2d(covered, 3, stride=1, padding=1)[:, 0] > 1 - 1e-6
    depth = fragments.depth[:, None]
    depth_range = (torch.nn.functional.max_pool2d(depth, 3, stride=1, padding=1)
                   + torch.nn.functional.max_pool2d(-depth, 3, stride=1, padding=1))[:, 0]
    interior &= depth_range < 3.0 / f
    b, i, j = torch.nonzero(interior, as_tuple=True)
    return int((n_z[b, fragments.face_index[b, i, j]] > 1e-3).sum())


def test_sphere_mesh():
    kappa, faces = sphere_mesh()
    assert kappa.shape == (2562, 3) and faces.shape == (5120, 3) and faces.dtype == torch.int64
    torch.testing.assert_close(kappa.norm(dim=-1), torch.ones(2562, dtype=torch.float64))
    assert (torch.linalg.det(kappa[faces]) > 0).all()  # outward orientation


@pytest.mark.parametrize("name", data_synth.CATEGORIES)
def test_template_is_normalised_and_exposed(categories, name):
    c = categories[name]
    vertices, faces = c.template_mesh()
    assert vertices.shape == (2562, 3) and torch.equal(faces, sphere_mesh()[1])
    assert vertices.mean(0).abs().max() < 1e-5
    assert abs(float(vertices.norm(dim=-1).pow(2).mean().sqrt()) - 1.0) < 1e-5
    torch.testing.assert_close(c.shape(), vertices)
    torch.testing.assert_close(c.X0(sphere_mesh()[0]).float(), vertices)
    assert c.deformation_fields.shape == (2562, c.n_alpha, 3)
    assert len(c.keypoint_names) == c.keypoint_kappa.shape[0]
    # the shape is linear in alpha: X0 + sum_d alpha_d D_d
    alpha = torch.linspace(-0.1, 0.1, c.n_alpha, dtype=torch.float64)
    expected = vertices + torch.einsum("d,vdc->vc", alpha.float(), c.deformation_fields)
    torch.testing.assert_close(c.shape(alpha), expected, atol=1e-5, rtol=0)


def test_keypoint_counts_and_names(categories):
    assert 12 <= len(categories["car"].keypoint_names) <= 20
    assert len(categories["face"].keypoint_names) >= 40
    assert set(categories["bird"].keypoint_names) == CUB_NAMES
    for c in categories.values():
        assert len(set(c.keypoint_names)) == len(c.keypoint_names)


@pytest.mark.parametrize("name", data_synth.CATEGORIES)
def test_keypoints_sit_on_their_sphere_face(categories, name):
    c = categories[name]
    kappa, faces = sphere_mesh()
    assert (c.keypoint_bary >= -1e-9).all()
    torch.testing.assert_close(c.keypoint_bary.sum(-1), torch.ones(len(c.keypoint_names), dtype=torch.float64))
    on_sphere_mesh = (c.keypoint_bary[..., None] * kappa[faces[c.keypoint_faces]]).sum(-2)
    cos = torch.nn.functional.cosine_similarity(on_sphere_mesh, c.keypoint_kappa, dim=-1)
    assert (cos > 1 - 1e-9).all()


def test_face_features_protrude(categories):
    """The nose tip is the face's frontmost keypoint; the eyes sit behind the nose."""
    c = categories["face"]
    X = c.keypoints_on(c.template_mesh()[0])
    names = list(c.keypoint_names)
    z = X[:, 2]  # the face looks towards -z
    assert names[int(z.argmin())] == "nose_tip"
    assert float(z[names.index("left_eye_0")] - z[names.index("nose_tip")]) > 0.15


def test_rotation_conventions():
    torch.testing.assert_close(view_rotation(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(0.0)),
                               torch.eye(3, dtype=torch.float64))
    R = view_rotation(torch.tensor(math.pi / 2, dtype=torch.float64), torch.tensor(0.0), torch.tensor(0.0))
    # azimuth 90 deg turns the object's left side (+x) towards the camera (-z)
    torch.testing.assert_close(R @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                               torch.tensor([0.0, 0, -1], dtype=torch.float64), atol=1e-12, rtol=0)
    R = view_rotation(torch.tensor(0.0), torch.tensor(0.3), torch.tensor(0.0))
    top = R @ torch.tensor([0.0, -1, 0], dtype=torch.float64)  # the object's top (-y)
    assert top[2] < 0  # elevation > 0 tilts the top towards the camera: seen from above
    R = view_rotation(torch.randn(5, dtype=torch.float64), torch.randn(5, dtype=torch.float64),
                      torch.randn(5, dtype=torch.float64))
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(5, 3, 3))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(5, dtype=torch.float64))


def test_bird_prefers_side_views(categories):
    vp = categories["bird"].viewpoint
    rng = np.random.default_rng(0)
    azimuth = np.array([vp.sample(rng)[0] for _ in range(4000)])
    side = np.mean(np.abs(np.abs(azimuth) - math.pi / 2) < math.pi / 6)
    front_back = np.mean((np.abs(azimuth) < math.pi / 6) | (np.abs(azimuth) > 5 * math.pi / 6))
    assert side > 3 * front_back
    grid = torch.linspace(-math.pi, math.pi, 2001, dtype=torch.float64)
    assert abs(float(torch.trapezoid(vp.azimuth_pdf(grid), grid)) - 1.0) < 1e-3
    # the density the samples follow is the one reported
    hist, edges = np.histogram(azimuth, bins=12, range=(-math.pi, math.pi), density=True)
    centres = torch.tensor((edges[1:] + edges[:-1]) / 2)
    np.testing.assert_allclose(hist, vp.azimuth_pdf(centres).numpy(), atol=0.05)


def test_priors_per_instance_and_per_image(categories):
    c = categories["face"]
    rng = np.random.default_rng(0)
    alpha_instance, beta = c.sample_instance(rng)
    assert beta.shape == (c.texture_dim,) and ((beta >= 0) & (beta <= 1)).all()
    alpha, pose = c.sample_image(rng, alpha_instance)
    fixed = ~np.array(c.alpha_per_image)
    assert fixed.any() and (~fixed).any()
    np.testing.assert_array_equal(alpha[fixed], alpha_instance[fixed])
    assert not np.array_equal(alpha[~fixed], alpha_instance[~fixed])
    assert np.all(np.abs(alpha) <= ALPHA_TRUNCATION * np.array(c.alpha_std) + 1e-12)
    low, high = c.parts[0].angle_range
    assert pose.shape == (1,) and low <= pose[0] <= high
    assert categories["car"].n_pose == 0 and not any(categories["car"].alpha_per_image)
    assert categories["bird"].n_pose == 4


def test_fold_detector_catches_a_fold():
    kappa, faces = sphere_mesh()
    assert visible_backfacing_pixels(kappa.float(), faces) == 0
    # drag a vertex across its neighbours, slightly outwards: some of its faces turn inside out
    neighbour = faces[(faces == 0).any(1)][0].max()
    folded = kappa.clone()
    folded[0] = 1.02 * torch.nn.functional.normalize(kappa[0] + 3 * (kappa[neighbour] - kappa[0]), dim=0)
    assert visible_backfacing_pixels(folded.float(), faces) > 0


@pytest.mark.parametrize("name", ["car", "face", "bird"])
def test_prior_samples_do_not_fold(categories, name):
    """Template, random prior samples and the extremes of the prior render without folds."""
    c = categories[name]
    rng = np.random.default_rng(1)
    std = np.array(c.alpha_std)
    samples = [(np.zeros(c.n_alpha), np.zeros(c.n_pose))]
    for _ in range(2):
        a, _ = c.sample_instance(rng)
        samples.append(c.sample_image(rng, a))
    for _ in range(2):
        extreme = rng.choice([-1.0, 1.0], size=c.n_alpha) * ALPHA_TRUNCATION * std
        samples.append((extreme, np.array([p.angle_range[rng.integers(2)] for p in c.parts])))
    for alpha, pose in samples:
        vertices = c.shape(torch.tensor(alpha), torch.tensor(pose))
        assert visible_backfacing_pixels(vertices, c.faces) == 0, (alpha, pose)


def test_from_mesh_icosphere():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=2.0)
    mesh.apply_translation([0.3, -0.2, 0.5])
    c = Category.from_mesh(mesh, keypoints={"north": [0.3, -2.2, 0.5]}, camera="orthographic")
    vertices, _ = c.template_mesh()
    r = vertices.norm(dim=-1)
    assert float(r.max() - r.min()) < 0.01  # a sphere again, of unit RMS radius
    assert c.n_alpha == 0 and c.n_pose == 0 and c.camera.model == "orthographic"
    torch.testing.assert_close(c.keypoint_kappa[0], torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64))


def test_from_mesh_box_is_star_shaped_exactly():
    extents = np.array([2.0, 1.0, 1.5])
    c = Category.from_mesh(trimesh.creation.box(extents=extents), keypoints={"right_face": [1.0, 0.0, 0.0]})
    vertices, _ = c.template_mesh()
    half = (vertices.max(0).values - vertices.min(0).values) / 2
    np.testing.assert_allclose((half / half[0]).numpy(), extents / extents[0], rtol=1e-5)
    assert (vertices.abs() <= half + 1e-5).all()  # every vertex on the box surface, none outside
    on_a_face = ((vertices.abs() - half).abs() < 1e-5).any(-1)
    assert on_a_face.all()
    kp = c.keypoints_on(vertices)[0]
    assert abs(float(kp[0] - half[0])) < 1e-5  # on the +x face


def test_bad_inputs():
    with pytest.raises(ValueError, match="category must be one of"):
        data_synth.get_category("dog")
    with pytest.raises(ValueError, match="camera must be one of"):
        data_synth.get_category("sphere", camera="fisheye")
    with pytest.raises(ValueError, match="trimesh"):
        Category.from_mesh(np.zeros((4, 3)))
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    with pytest.raises(ValueError, match="do not surround the centre"):
        Category.from_mesh(torus)
    sphere = data_synth.get_category("sphere")
    with pytest.raises(ValueError, match="alpha must have shape"):
        sphere.shape(torch.zeros(3))
    with pytest.raises(ValueError, match="camera must be"):
        Category.from_mesh(trimesh.creation.box(), camera="pinhole")
    with pytest.raises(ValueError, match="camera model"):
        data_synth.Camera("fisheye", 10.0, 64, 3.0)
    assert isinstance(Viewpoint().sample(np.random.default_rng(0))[0], float)
