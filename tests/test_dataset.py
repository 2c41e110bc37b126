"""Tests for data_synth datasets: rendered ground truth against geometry, determinism, files, splits."""
import math
import zipfile

import numpy as np
import pytest
import torch
import trimesh

import data_synth
from data_synth import SAMPLE_KEYS, Category, Viewpoint, make_dataset, project
from data_synth.dataset import SyntheticDataset

torch.set_num_threads(1)
SIZE = 48


@pytest.fixture(scope="module")
def datasets():
    return {name: make_dataset(name, n=6, seed=3, image_size=SIZE) for name in ("car", "face", "bird")}


def first_hits(X_cam, faces, points, model):
    """Depth of the first mesh crossing on each camera ray through ``points`` (K, 3), in numpy.

    Written independently of the renderer: Moller-Trumbore against every face.
    """
    tri = X_cam[faces].astype(np.float64)  # (F, 3, 3)
    if model == "perspective":
        origins, dirs = np.zeros_like(points), points / points[:, 2:]
    else:
        origins, dirs = points * [1, 1, 0], np.tile([0.0, 0.0, 1.0], (len(points), 1))
    out = np.full(len(points), np.inf)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    for k, (o, d) in enumerate(zip(origins, dirs)):
        p = np.cross(d, e2)
        det = (e1 * p).sum(-1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
        s = o - tri[:, 0]
        u = (s * p).sum(-1) * inv
        q = np.cross(s, e1)
        v = (q * d).sum(-1) * inv
        depth = (e2 * q).sum(-1) * inv  # dirs have unit z, so the ray parameter is the depth
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (depth > 0)
        if hit.any():
            out[k] = depth[hit].min()
    return out


def footprint(sample):
    """Size of one pixel at each keypoint's depth (canonical units)."""
    f = float(sample["intrinsics"][0, 0])
    z = sample["keypoints_3d"][:, 2].numpy().astype(np.float64)
    return (z if sample["camera"] == "perspective" else np.ones_like(z)) / f


def test_projection_hand_values():
    K = torch.tensor([[2.0, 0.0, 3.0], [0.0, 2.0, 4.0], [0.0, 0.0, 1.0]])
    X = torch.tensor([[1.0, 2.0, 5.0], [-1.0, 0.5, 2.0]])
    torch.testing.assert_close(project(X, K, "perspective"), torch.tensor([[3.4, 4.8], [2.0, 4.5]]))
    torch.testing.assert_close(project(X, K, "orthographic"), torch.tensor([[5.0, 8.0], [1.0, 5.0]]))


@pytest.mark.parametrize("name", ["car", "face", "bird"])
def test_sample_keys_shapes_and_channels(datasets, name):
    ds = datasets[name]
    c = data_synth.get_category(name)
    s = ds[0]
    assert tuple(s) == SAMPLE_KEYS
    K = len(ds.meta["keypoint_names"])
    assert s["image"].shape == (3, SIZE, SIZE) and s["image"].dtype == torch.float32
    assert 0 <= float(s["image"].min()) and float(s["image"].max()) <= 1
    assert s["mask"].dtype == torch.bool and s["mask"].shape == (1, SIZE, SIZE)
    assert s["keypoints"].shape == (K, 2) and s["keypoint_visibility"].shape == (K,)
    assert s["instance_id"].dtype == torch.int64 and s["instance_id"].dim() == 0
    assert s["mesh_faces"].shape == (5120, 3) and s["mesh_faces"].dtype == torch.int64
    assert s["mesh_vertices"].shape == (2562, 3)
    assert s["alpha"].shape == (c.n_alpha,) and s["pose"].shape == (c.n_pose,)
    assert s["beta"].shape == (c.texture_dim,) and s["camera"] == c.camera.model
    for s in ds:
        torch.testing.assert_close(s["R"] @ s["R"].T, torch.eye(3), atol=1e-5, rtol=0)
        assert torch.equal(s["mask"], s["depth"] > 0)
        norm = s["kappa"].norm(dim=0)
        assert torch.allclose(norm[s["mask"][0]], torch.ones(()), atol=1e-5)
        assert torch.all(s["kappa"][:, ~s["mask"][0]] == 0)
        assert s["mask"].sum() > 0.05 * SIZE * SIZE  # the object is in view
        torch.testing.assert_close(project(s["keypoints_3d"], s["intrinsics"], s["camera"]), s["keypoints"],
                                   atol=1e-4, rtol=0)
        # the mesh is the sample's shape moved to the camera: X_cam = R X + t
        X = c.shape(s["alpha"], s["pose"])
        torch.testing.assert_close(s["mesh_vertices"], X @ s["R"].T + s["t"], atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", ["car", "face", "bird"])
def test_keypoint_visibility_against_the_mesh(datasets, name):
    """Visible keypoints are first on their camera ray and sit on the mask and the depth buffer;
    occluded ones are behind the surface; the others are off the rendered mask."""
    ds = datasets[name]
    n_visible = n_occluded = 0
    for s in ds:
        kp, vis, X = s["keypoints"].numpy(), s["keypoint_visibility"].numpy(), s["keypoints_3d"].numpy()
        depth, mask = s["depth"][0].numpy(), s["mask"][0].numpy()
        hits = first_hits(s["mesh_vertices"].numpy(), s["mesh_faces"].numpy(), X.astype(np.float64), s["camera"])
        tol = footprint(s)  # one pixel's worth of depth
        z = X[:, 2]
        inside = (kp[:, 0] >= 0) & (kp[:, 0] < SIZE) & (kp[:, 1] >= 0) & (kp[:, 1] < SIZE)
        assert not (vis & ~inside).any()
        for k in np.flatnonzero(inside):
            j, i = int(kp[k, 0]), int(kp[k, 1])
            window = (slice(max(i - 1, 0), i + 2), slice(max(j - 1, 0), j + 2))
            if vis[k]:
                n_visible += 1
                assert hits[k] >= z[k] - tol[k] - 1e-5  # nothing in front of it
                assert mask[window].any()  # in the mask (up to one pixel on the silhouette)
                if mask[window].all():  # away from silhouettes: depth = buffer up to a pixel's variation
                    assert abs(z[k] - depth[i, j]) <= np.ptp(depth[window]) + tol[k]
            elif mask[window].any():
                n_occluded += 1
                assert hits[k] < z[k] - tol[k] + 1e-5  # the surface crosses its ray in front of it
                assert depth[window][mask[window]].min() < z[k]  # the depth buffer sees the occluder
            else:  # on a part thinner than a pixel that no pixel centre hits: not in the image
                assert hits[k] >= z[k] - tol[k] - 1e-5
    assert n_visible > 20 and n_occluded > 10  # both cases were exercised


@pytest.mark.parametrize("model", ["orthographic", "perspective"])
def test_sphere_centre_depth_is_analytic(model):
    category = data_synth.get_category("sphere", camera=model)
    ds = make_dataset(category, n=4, seed=0, image_size=32)
    kappa, faces = data_synth.sphere_mesh()
    corners = kappa[faces]
    normal = torch.nn.functional.normalize(torch.linalg.cross(corners[:, 1] - corners[:, 0],
                                                              corners[:, 2] - corners[:, 0], dim=-1), dim=-1)
    sagitta = float(1 - (normal * corners[:, 0]).sum(-1).min())  # deepest flat face below the sphere
    for s in ds:
        t = s["t"].double()
        K = s["intrinsics"].double()
        x = y = 16.5  # centre of pixel [16, 16]
        if model == "perspective":  # ray X = lam (u, v, 1): |lam d - t|^2 = 1, nearest root
            d = torch.tensor([(x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1], 1.0], dtype=torch.float64)
            b, a = float(d @ t), float(d @ d)
            expected = (b - math.sqrt(b * b - a * (float(t @ t) - 1))) / a
        else:  # ray (X, Y) fixed, z = t_z - sqrt(1 - |(X, Y) - t_xy|^2)
            X, Y = (x - K[0, 2]) / K[0, 0], (y - K[1, 2]) / K[1, 1]
            expected = float(t[2]) - math.sqrt(1 - (X - t[0]) ** 2 - (Y - t[1]) ** 2)
        got = float(s["depth"][0, 16, 16])
        assert expected - 1e-5 <= got <= expected + 1.5 * sagitta  # the mesh lies just inside the sphere


@pytest.mark.parametrize("model", ["orthographic", "perspective"])
def test_from_mesh_renders_with_correct_depth(model):
    front = Viewpoint(azimuth=(0.0, 0.0))  # R = I: the -z faces look at the camera
    extents = np.array([1.6, 1.0, 1.2])
    box = Category.from_mesh(trimesh.creation.box(extents=extents), camera=model, viewpoint=front)
    ball = Category.from_mesh(trimesh.creation.icosphere(subdivisions=3, radius=3.0), camera=model, viewpoint=front)
    for category, name in ((box, "box"), (ball, "ball")):
        s = make_dataset(category, n=1, seed=0, image_size=48, translation_jitter=0.0)[0]
        torch.testing.assert_close(s["R"], torch.eye(3))
        vertices, _ = category.template_mesh()
        half = (vertices.max(0).values - vertices.min(0).values) / 2
        d = s["depth"][0][s["mask"][0]]
        t_z = float(s["t"][2])
        f = float(s["intrinsics"][0, 0])
        if name == "box":  # the front face is flat: depth t_z - half_z on most of the mask
            assert abs(float(d.min()) - (t_z - half[2])) < 1e-4
            assert float(d.max()) < t_z + half[2]
            if model == "orthographic":  # the front face's projected area, up to its outline
                area = float(2 * half[0] * f * 2 * half[1] * f)
                assert abs(int(s["mask"].sum()) - area) < 2 * (2 * half[0] + 2 * half[1]) * f
        else:  # a unit sphere after normalisation
            assert abs(float(d.min()) - (t_z - 1)) < 0.02
            if model == "orthographic":
                assert float(d.max()) <= t_z + 1e-4
                assert abs(int(s["mask"].sum()) / (math.pi * f * f) - 1) < 0.05


def test_same_arguments_same_tensors_and_bytes(tmp_path):
    a = make_dataset("face", n=5, seed=7, image_size=32, n_instances=2)
    b = make_dataset("face", n=5, seed=7, image_size=32, n_instances=2, batch_size=2)
    c = make_dataset("face", n=5, seed=8, image_size=32, n_instances=2)
    for key in a.arrays:
        np.testing.assert_allclose(a.arrays[key], b.arrays[key], atol=1e-5, err_msg=key)
    assert not np.array_equal(a.arrays["image"], c.arrays["image"])
    a.save(tmp_path / "a.npz")
    make_dataset("face", n=5, seed=7, image_size=32, n_instances=2).save(tmp_path / "again.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "again.npz").read_bytes()
    with zipfile.ZipFile(tmp_path / "a.npz") as zf:
        assert {info.date_time for info in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    loaded = SyntheticDataset.load(tmp_path / "a.npz")
    assert loaded.meta == a.meta and len(loaded) == len(a)
    for key in a.arrays:
        assert loaded.arrays[key].dtype == a.arrays[key].dtype
        np.testing.assert_array_equal(loaded.arrays[key], a.arrays[key])
    for x, y in zip(loaded[3].values(), a[3].values()):
        assert x == y if isinstance(x, str) else torch.equal(x, y)
    with np.load(tmp_path / "a.npz") as raw:  # a plain npz
        assert raw["image"].shape == (5, 3, 32, 32)


def test_split_by_instance_and_dataloader():
    ds = make_dataset("car", n=12, seed=1, image_size=24, n_instances=5)
    ids = ds.arrays["instance_id"]
    assert sorted(np.unique(ids)) == list(range(5))
    for j in range(5):  # an instance is one rigid car: same alpha and beta in all its images
        rows = ds.arrays["alpha"][ids == j]
        assert np.all(rows == rows[0]) and np.all(ds.arrays["beta"][ids == j] == ds.arrays["beta"][ids == j][0])
    train, test = ds.split(0.4, seed=0)
    assert len(train) + len(test) == len(ds) and len(test) > 0 and len(train) > 0
    assert not set(train.arrays["instance_id"]) & set(test.arrays["instance_id"])
    loader = torch.utils.data.DataLoader(train, batch_size=3)
    batch = next(iter(loader))
    assert batch["image"].shape == (3, 3, 24, 24) and batch["camera"] == ["perspective"] * 3
    assert batch["mesh_faces"].shape == (3, 5120, 3)


def test_corruption_changes_only_what_it_should():
    clean = make_dataset("bird", n=4, seed=2, image_size=32)
    noisy = make_dataset("bird", n=4, seed=2, image_size=32, keypoint_noise=1.5, keypoint_dropout=1.0,
                         mask_noise=2, clutter=6)
    for key in ("depth", "kappa", "keypoints_3d", "R", "t", "alpha", "pose", "mesh_vertices"):
        np.testing.assert_array_equal(clean.arrays[key], noisy.arrays[key], err_msg=key)  # same scenes
    error = noisy.arrays["keypoints"] - clean.arrays["keypoints"]
    assert 1.0 < error.std() < 2.0
    assert not noisy.arrays["keypoint_visibility"].any()  # dropout = 1 drops every keypoint
    assert not np.array_equal(noisy.arrays["mask"], clean.arrays["mask"])
    inside = clean.arrays["mask"].repeat(3, axis=1)
    np.testing.assert_array_equal(noisy.arrays["image"][inside], clean.arrays["image"][inside])
    assert not np.array_equal(noisy.arrays["image"][~inside], clean.arrays["image"][~inside])


@pytest.mark.parametrize("kwargs, match", [
    (dict(category="dog"), "category must be one of"),
    (dict(category=3), "category must be one of"),
    (dict(n=0), "n must be an int >= 1"),
    (dict(n=-2), "n must be an int >= 1"),
    (dict(n=2.5), "n must be an int >= 1"),
    (dict(image_size=8), "image_size must be an int >= 16"),
    (dict(seed=-1), "seed must be an int >= 0"),
    (dict(n_instances=5), "n_instances must be in"),
    (dict(keypoint_noise=-1.0), "keypoint_noise must be"),
    (dict(keypoint_noise=float("nan")), "keypoint_noise must be"),
    (dict(keypoint_dropout=1.5), "keypoint_dropout must be a probability"),
    (dict(mask_noise=-1), "mask_noise must be an int >= 0"),
    (dict(clutter=-3), "clutter must be an int >= 0"),
    (dict(batch_size=0), "batch_size must be an int >= 1"),
    (dict(progress="yes"), "progress must be"),
    (dict(colour="red"), "unknown option"),
])
def test_bad_inputs(kwargs, match):
    args = dict(category="sphere", n=2, seed=0, image_size=16)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        make_dataset(**args)


def test_bad_split():
    ds = make_dataset("sphere", n=3, seed=0, image_size=16)
    with pytest.raises(ValueError, match="test_fraction must be in"):
        ds.split(1.0)
    with pytest.raises(ValueError, match="at least 2 instances"):
        make_dataset("sphere", n=3, seed=0, image_size=16, n_instances=1).split(0.5)


def test_preview_cli(tmp_path):
    from data_synth.__main__ import main
    out = tmp_path / "grid.png"
    main(["preview", "--category", "sphere", "--n", "3", "--image-size", "16", "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
