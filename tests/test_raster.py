"""Tests of the z-buffer rasteriser against hand computations and analytic geometry."""
import math

import numpy as np
import pytest
import torch
import trimesh

from data_synth.raster import IMAGES_PER_CHUNK, Fragments, interpolate, rasterize

ORTHO_ID = torch.eye(3, dtype=torch.float64)  # pixel (x, y) = camera (X, Y)


def intrinsics(f, c, dtype=torch.float64):
    return torch.tensor([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]], dtype=dtype)


def pixel_centres(H, dtype=torch.float64):
    """(H, W) x and y coordinates of the pixel centres."""
    c = torch.arange(H, dtype=dtype) + 0.5
    y, x = torch.meshgrid(c, c, indexing="ij")
    return x, y


def camera_rays(K, H):
    """(H, W, 3) rays K^-1 [x, y, 1] through the pixel centres (z component 1)."""
    x, y = pixel_centres(H, K.dtype)
    pix = torch.stack([x, y, torch.ones_like(x)], -1)
    return pix @ torch.linalg.inv(K).T


def icosphere(radius, subdivisions=4):
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    faces = torch.tensor(mesh.faces, dtype=torch.int64)
    # The mesh is convex, so it contains the ball whose radius is its smallest face-plane distance.
    r_in = float(np.abs((mesh.triangles_center * mesh.face_normals).sum(1)).min())
    return torch.tensor(mesh.vertices, dtype=torch.float64), faces, r_in


def ray_sphere_depth(rays, centre, radius):
    """(H, W) z of the first intersection of rays s * r (r_z = 1) with a sphere; NaN on a miss."""
    rr = (rays * rays).sum(-1)
    rc = rays @ centre
    disc = rc ** 2 - rr * (centre @ centre - radius ** 2)
    return (rc - disc.sqrt()) / rr  # NaN where disc < 0


@pytest.mark.parametrize("reverse", [False, True])
def test_single_triangle_covers_hand_computed_pixels(reverse):
    # Inside: x >= 0.8, y >= 1.3, x + y <= 8.2. Pixel centres (j + .5, i + .5) qualify exactly
    # when j >= 1, i >= 1 and i + j <= 7 (no centre lies on an edge).
    V = torch.tensor([[[0.8, 1.3, 2.0], [6.9, 1.3, 2.0], [0.8, 7.4, 2.0]]], dtype=torch.float64)
    faces = torch.tensor([[0, 2, 1]] if reverse else [[0, 1, 2]])
    frag = rasterize(V, faces, ORTHO_ID, "orthographic", 9)
    i, j = torch.meshgrid(torch.arange(9), torch.arange(9), indexing="ij")
    expected = (i >= 1) & (j >= 1) & (i + j <= 7)
    assert torch.equal(frag.face_index[0] == 0, expected)
    assert torch.equal(frag.face_index[0] == -1, ~expected)
    assert torch.allclose(frag.depth[0][expected], torch.tensor(2.0, dtype=torch.float64))
    assert (frag.depth[0][~expected] == 0).all() and (frag.bary[0][~expected] == 0).all()
    assert torch.allclose(frag.bary[0][expected].sum(-1), torch.tensor(1.0, dtype=torch.float64))


def test_same_triangle_under_perspective():
    # At depth z = 2 with f = 2 and c = 0, pixel coordinates equal X and Y: same pixels as above.
    V = torch.tensor([[[0.8, 1.3, 2.0], [6.9, 1.3, 2.0], [0.8, 7.4, 2.0]]], dtype=torch.float64)
    frag = rasterize(V, torch.tensor([[0, 1, 2]]), intrinsics(2.0, 0.0), "perspective", 9)
    i, j = torch.meshgrid(torch.arange(9), torch.arange(9), indexing="ij")
    assert torch.equal(frag.face_index[0] == 0, (i >= 1) & (j >= 1) & (i + j <= 7))


@pytest.mark.parametrize("diagonal", [[[0, 1, 2], [0, 2, 3]], [[0, 1, 3], [1, 2, 3]]])
def test_shared_edge_through_pixel_centres_leaves_no_crack(diagonal):
    # A square with corners on pixel centres, split along a diagonal that passes through centres.
    V = torch.tensor([[[0.5, 0.5, 1.0], [6.5, 0.5, 1.0], [6.5, 6.5, 1.0], [0.5, 6.5, 1.0]]])
    frag = rasterize(V, torch.tensor(diagonal), ORTHO_ID, "orthographic", 9)
    covered = frag.face_index[0] >= 0
    assert covered[:7, :7].all() and covered.sum() == 49


@pytest.mark.parametrize("model", ["perspective", "orthographic"])
def test_tilted_plane_depth_is_exact(model):
    # The plane z = z0 + a X + b Y, as a quad of two triangles, seen by both camera models.
    z0, a, b, H = 3.0, 0.5, 0.3, 32
    XY = torch.tensor([[-1.5, -1.5], [1.5, -1.5], [1.5, 1.5], [-1.5, 1.5]], dtype=torch.float64)
    V = torch.cat([XY, (z0 + XY @ torch.tensor([a, b], dtype=torch.float64))[:, None]], 1)[None]
    faces = torch.tensor([[0, 1, 2], [0, 2, 3]])
    K = intrinsics(12.0, H / 2) if model == "perspective" else intrinsics(8.0, H / 2)
    frag = rasterize(V, faces, K, model, H)
    mask = frag.face_index[0] >= 0
    rays = camera_rays(K, H)
    if model == "perspective":  # s r on the plane: s = z0 / (1 - a r_x - b r_y)
        expected = z0 / (1 - a * rays[..., 0] - b * rays[..., 1])
    else:  # rays[..., :2] are the camera X, Y seen by the pixel
        expected = z0 + a * rays[..., 0] + b * rays[..., 1]
    assert mask.sum() > 100
    assert torch.allclose(frag.depth[0][mask], expected[mask], rtol=0, atol=1e-9)

    X = interpolate(frag, V, faces)[0]  # (3, H, W) the camera-frame point seen by each pixel
    assert torch.allclose(X[2][mask], frag.depth[0][mask], atol=1e-9)
    if model == "perspective":  # on the ray through the pixel centre
        assert torch.allclose((X[:2] / X[2:]).permute(1, 2, 0)[mask], rays[..., :2][mask], atol=1e-9)
        # Screen-space (not perspective-correct) interpolation would be visibly wrong here.
        z_k = V[0, :, 2][faces[frag.face_index[0].clamp(min=0)]]  # (H, W, 3)
        l = frag.bary[0] * z_k  # back to screen-space weights, up to normalisation
        naive = (l * z_k).sum(-1) / l.sum(-1)
        assert (naive[mask] - expected[mask]).abs().max() > 1e-2


@pytest.mark.parametrize("model", ["orthographic", "perspective"])
def test_icosphere_depth_and_mask_match_the_sphere(model):
    r, d, H = 1.0, 4.0, 64
    V, faces, r_in = icosphere(r)
    V = V + torch.tensor([0.0, 0.0, d], dtype=torch.float64)
    f = 24.0 if model == "orthographic" else 90.0
    K = intrinsics(f, H / 2)
    frag = rasterize(V[None], faces, K, model, H)
    mask, depth = frag.face_index[0] >= 0, frag.depth[0]
    rays = camera_rays(K, H)
    centre = torch.tensor([0.0, 0.0, d], dtype=torch.float64)
    if model == "orthographic":
        rho2 = (rays[..., :2] ** 2).sum(-1)
        near_outer, near_inner = d - (r ** 2 - rho2).sqrt(), d - (r_in ** 2 - rho2).sqrt()
    else:
        near_outer, near_inner = ray_sphere_depth(rays, centre, r), ray_sphere_depth(rays, centre, r_in)
    # Ball(r_in) inside the mesh inside Ball(r): rays hitting the inner ball see the mesh, rays
    # missing the outer ball do not, and the visible depth lies between the two spheres.
    hits_inner, misses_outer = ~near_inner.isnan(), near_outer.isnan()
    assert mask[hits_inner].all() and not mask[misses_outer].any()
    assert (depth[hits_inner] >= near_outer[hits_inner] - 1e-9).all()
    assert (depth[hits_inner] <= near_inner[hits_inner] + 1e-9).all()
    centre_depth = depth[H // 2 - 1: H // 2 + 1, H // 2 - 1: H // 2 + 1]
    assert ((centre_depth - (d - r)).abs() < 2 * (r - r_in)).all()
    if model == "orthographic":
        area = math.pi * (f * r) ** 2
        assert abs(mask.sum().item() - area) / area < 0.02


def test_nearest_triangle_wins_whatever_the_face_order():
    far = [[1.0, 1.0, 5.0], [9.0, 1.0, 5.0], [1.0, 9.0, 5.0]]
    near = [[2.0, 2.0, 3.0], [9.0, 2.0, 3.0], [2.0, 9.0, 3.0]]
    V = torch.tensor([far + near], dtype=torch.float64)
    for faces, near_index in ((torch.tensor([[0, 1, 2], [3, 4, 5]]), 1),
                              (torch.tensor([[3, 4, 5], [0, 1, 2]]), 0)):
        frag = rasterize(V, faces, ORTHO_ID, "orthographic", 10)
        both = frag.face_index[0] >= 0
        x, y = pixel_centres(10)
        in_near = (x >= 2) & (y >= 2) & (x + y <= 11)
        assert (frag.face_index[0][in_near] == near_index).all()
        assert torch.allclose(frag.depth[0][in_near], torch.tensor(3.0, dtype=torch.float64))
        assert torch.allclose(frag.depth[0][both & ~in_near], torch.tensor(5.0, dtype=torch.float64))
        assert (both & ~in_near).sum() > 10


def test_equal_depth_goes_to_lowest_face_index():
    tri = [[1.0, 1.0, 2.0], [9.0, 1.0, 2.0], [1.0, 9.0, 2.0]]
    V = torch.tensor([tri + tri])
    frag = rasterize(V, torch.tensor([[3, 5, 4], [0, 1, 2]]), ORTHO_ID, "orthographic", 10)
    x, y = pixel_centres(10)
    inside = (x >= 1) & (y >= 1) & (x + y <= 10)
    assert inside.sum() > 30
    assert (frag.face_index[0][inside] == 0).all() and (frag.face_index[0][~inside] == -1).all()


def test_degenerate_and_behind_camera_faces_are_dropped():
    V = torch.tensor([[[-1.0, -1.0, 3.0], [1.0, -1.0, 3.0], [-1.0, 1.0, 3.0],  # a good face
                       [0.0, 0.0, 2.0], [0.5, 0.5, 2.0], [1.0, 1.0, 2.0],  # collinear: zero area
                       [-1.0, -1.0, 0.0], [1.0, -1.0, 1.0], [-1.0, 1.0, 1.0]]])  # a vertex at z = 0
    faces = torch.tensor([[3, 4, 5], [6, 7, 8], [0, 1, 2]])
    frag = rasterize(V, faces, intrinsics(10.0, 16.0, torch.float32), "perspective", 32)
    assert set(frag.face_index.unique().tolist()) == {-1, 2}
    assert torch.isfinite(frag.depth).all() and torch.isfinite(frag.bary).all()
    assert torch.allclose(frag.depth[frag.face_index >= 0], torch.tensor(3.0))


def random_rotations(B, generator):
    q = torch.randn(B, 4, generator=generator, dtype=torch.float64)
    w, x, y, z = (q / q.norm(dim=1, keepdim=True)).unbind(1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).view(B, 3, 3)


def posed_spheres(B, seed=0):
    V, faces, _ = icosphere(1.0, subdivisions=2)
    # Squash it so that rotations change the image.
    V = V * torch.tensor([1.0, 0.6, 0.8], dtype=torch.float64)
    R = random_rotations(B, torch.Generator().manual_seed(seed))
    return (V @ R.transpose(1, 2) + torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)).float(), faces


def test_interpolated_positions_are_the_seen_points():
    V, faces = posed_spheres(3)
    K = intrinsics(40.0, 16.0, torch.float32)
    frag = rasterize(V, faces, K, "perspective", 32)
    X = interpolate(frag, V, faces)  # (B, 3, H, W)
    mask = frag.face_index >= 0
    assert X.shape == (3, 3, 32, 32) and mask.sum() > 300
    assert torch.allclose(X[:, 2][mask], frag.depth[mask], atol=1e-5)
    rays = camera_rays(K.double(), 32).float()
    seen = (X[:, :2] / X[:, 2:].clamp(min=1e-6)).permute(0, 2, 3, 1)
    assert torch.allclose(seen[mask], rays[..., :2].expand(3, -1, -1, -1)[mask], atol=1e-5)
    assert (X.permute(0, 2, 3, 1)[~mask] == 0).all()


@pytest.mark.parametrize("model", ["perspective", "orthographic"])
def test_batch_matches_single_images_and_is_deterministic(model):
    B = IMAGES_PER_CHUNK + 3
    V, faces = posed_spheres(B, seed=1)
    K = torch.stack([intrinsics(30.0 + k, 16.0, torch.float32) for k in range(B)])
    frag = rasterize(V, faces, K, model, 32)
    again = rasterize(V, faces, K, model, 32)
    for name in ("face_index", "bary", "depth"):
        assert torch.equal(getattr(frag, name), getattr(again, name))
    for k in (0, B - 1):
        one = rasterize(V[k:k + 1], faces, K[k], model, 32)
        assert torch.equal(one.face_index[0], frag.face_index[k])
        assert torch.equal(one.depth[0], frag.depth[k])


def test_bad_inputs_raise():
    V, faces = posed_spheres(2)
    K = intrinsics(30.0, 16.0, torch.float32)
    with pytest.raises(ValueError, match="vertices"):
        rasterize(V[0], faces, K, "perspective", 32)
    with pytest.raises(ValueError, match="vertices"):
        rasterize(V.clone().fill_(float("nan")), faces, K, "perspective", 32)
    with pytest.raises(ValueError, match="faces"):
        rasterize(V, faces.int(), K, "perspective", 32)
    with pytest.raises(ValueError, match="faces"):
        rasterize(V, faces[:, :2], K, "perspective", 32)
    with pytest.raises(ValueError, match="faces"):
        rasterize(V, faces + V.shape[1], K, "perspective", 32)
    with pytest.raises(ValueError, match="K"):
        rasterize(V, faces, K[:2], "perspective", 32)
    with pytest.raises(ValueError, match="K"):
        rasterize(V, faces, K.expand(3, 3, 3), "perspective", 32)
    with pytest.raises(ValueError, match="model"):
        rasterize(V, faces, K, "fisheye", 32)
    with pytest.raises(ValueError, match="image_size"):
        rasterize(V, faces, K, "perspective", 0)
    frag = rasterize(V, faces, K, "perspective", 8)
    with pytest.raises(ValueError, match="attributes"):
        interpolate(frag, V[:1], faces)
    with pytest.raises(ValueError, match="faces"):
        interpolate(frag, V[:, :10], faces)
    assert isinstance(frag, Fragments)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    V, faces = posed_spheres(4)
    K = intrinsics(30.0, 16.0, torch.float32)
    cpu = rasterize(V, faces, K, "perspective", 32)
    gpu = rasterize(V.cuda(), faces.cuda(), K.cuda(), "perspective", 32)
    assert (gpu.face_index.cpu() == cpu.face_index).float().mean() > 0.99
    same = gpu.face_index.cpu() == cpu.face_index
    assert torch.allclose(gpu.depth.cpu()[same], cpu.depth[same], atol=1e-5)
