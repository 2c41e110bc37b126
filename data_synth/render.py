"""Rendering a batch of category samples: every ground-truth channel from one rasterisation.

For each sample the shape ``X = X0 + sum_d alpha_d D_d`` (parts rotated by ``pose``) is moved
to the camera frame, ``X_cam = R X + t``, and rasterised once (``data_synth.raster``). The
fragments give, per pixel: the depth, the mask (``depth > 0``), ``kappa`` (barycentric
interpolation of the vertex ``kappa``, renormalised onto S^2), the shading normal and the
template point used by the texture. Keypoints sit exactly on the rendered mesh (barycentric
points of sphere-mesh faces) and are visible when they fall in the image and pass a z-buffer
test at their exact position (see ``keypoint_visibility``). Shading is Lambertian:
``image = albedo * (AMBIENT + DIFFUSE * max(0, n . l))``.
"""
from __future__ import annotations

import torch

from data_synth.cameras import project
from data_synth.categories import Category
from data_synth.raster import interpolate, rasterize
from data_synth.shapes import normalize, ray_triangle

LIGHT = (-0.55, -0.5, -0.67)
"""Camera-frame direction towards the light: from above-left of the camera."""
AMBIENT, DIFFUSE = 0.3, 0.8
VISIBILITY_TOLERANCE_PX = 1.0
"""A keypoint is occluded when the surface crosses its camera ray more than this many pixel
footprints (the size of a pixel at the keypoint's depth) in front of it."""
BACKGROUND_TOP, BACKGROUND_BOTTOM = (0.80, 0.84, 0.88), (0.62, 0.62, 0.60)


def background(image_size: int) -> torch.Tensor:
    """(3, H, W) the default background: a soft vertical gradient."""
    w = (torch.arange(image_size, dtype=torch.float32) + 0.5) / image_size  # (H,)
    top, bottom = torch.tensor(BACKGROUND_TOP), torch.tensor(BACKGROUND_BOTTOM)
    column = top[:, None] + w[None] * (bottom - top)[:, None]  # (3, H)
    return column[:, :, None].expand(3, image_size, image_size).clone()


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(B, V, 3) area-weighted unit vertex normals of outward-oriented meshes."""
    v0, v1, v2 = (vertices.index_select(1, faces[:, k]) for k in range(3))  # (B, F, 3) corners
    n = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)
    out = torch.zeros_like(vertices)
    for k in range(3):
        out.index_add_(1, faces[:, k], n)
    return normalize(out)


def keypoint_visibility(keypoints: torch.Tensor, keypoints_3d: torch.Tensor, vertices: torch.Tensor,
                        faces: torch.Tensor, K: torch.Tensor, model: str, mask: torch.Tensor) -> torch.Tensor:
    """Visible = inside the image, next to the mask and not occluded.

    Occlusion is a z-buffer test at the keypoint's exact position: the camera ray through
    each keypoint is cast against its mesh, and the keypoint is occluded when the mesh crosses
    the ray more than ``VISIBILITY_TOLERANCE_PX`` pixel footprints in front of it. (Sampling the
    depth image instead would misjudge keypoints on silhouettes, where the nearest pixel centre
    sees the background or a much nearer part of the surface.) Only faces whose screen-space
    bounding box contains the keypoint are tested. A keypoint must also have a mask pixel
    among the 3 x 3 around it: a part thinner than a pixel that no pixel centre hits is not
    seen in the image either.

    Args:
        keypoints: (B, K, 2) pixels (x, y); keypoints_3d: (B, K, 3) camera frame;
        vertices: (B, V, 3) camera frame; faces: (F, 3); K: (3, 3) intrinsics;
        model: camera model; mask: (B, H, W) bool.

    Returns:
        (B, K) bool.
    """
    B, H, W = mask.shape
    x, y = keypoints[..., 0], keypoints[..., 1]
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    near_mask = torch.nn.functional.max_pool2d(mask[:, None].float(), 3, stride=1, padding=1)[:, 0] > 0
    i, j = y.floor().long().clamp(0, H - 1), x.floor().long().clamp(0, W - 1)
    inside &= near_mask[torch.arange(B, device=mask.device)[:, None], i, j]
    pixels = project(vertices, K, model)  # (B, V, 2)
    a, b, c = (pixels.index_select(1, faces[:, i]) for i in range(3))  # (B, F, 2) face corners
    lo = torch.minimum(torch.minimum(a, b), c) - 1e-3  # (B, F, 2) face boxes
    hi = torch.maximum(torch.maximum(a, b), c) + 1e-3
    b, k, f = _box_pairs(x, y, lo, hi, inside, W)
    X = keypoints_3d[b, k]  # (N, 3): each ray reaches its keypoint at parameter 1
    along_z = torch.tensor([0.0, 0.0, 1.0], dtype=X.dtype, device=X.device)
    origin, ray = (torch.zeros_like(X), X) if model == "perspective" else (X * (1 - along_z), X * along_z)
    s = ray_triangle(origin, ray, vertices[b[:, None], faces[f]])  # (N,), corners (N, 3, 3)
    first = torch.ones_like(x).view(-1).scatter_reduce(0, b * x.shape[1] + k, s, reduce="amin").view_as(x)
    z = keypoints_3d[..., 2]
    focal = float(K[0, 0])
    footprint = (z if model == "perspective" else torch.ones_like(z)) / focal  # units per pixel
    return inside & (first * z >= z - VISIBILITY_TOLERANCE_PX * footprint)


CELL_PX = 4.0
"""Cell size of the screen grid that ``_box_pairs`` sorts faces into."""


def _box_pairs(x: torch.Tensor, y: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor,
               wanted: torch.Tensor, image_size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """All (image, keypoint, face) triples with the keypoint inside the face's box.

    Testing every pair costs B x K x F comparisons, and few pass. Instead the screen is cut
    into square cells of ``CELL_PX`` and each face whose box fits in a cell goes to the cell of
    its top-left corner ``lo``. A box at most one cell wide and high that holds the keypoint has
    ``lo`` within one cell to the left of and above it: its cell is one of the 2 x 2 (3 x 3
    with the rounding margin) cells ending at the keypoint's own, which form short runs of
    consecutive cells in each row. Sorting faces by cell makes each run a contiguous slice.
    The few larger boxes are paired with every keypoint. All candidates then get the exact
    box test, so the triples are exactly those of the full test (in another order).

    Args:
        x, y: (B, K) keypoint pixels; lo, hi: (B, F, 2) box corners;
        wanted: (B, K) bool, the keypoints to pair (the others get no triples);
        image_size: W = H.

    Returns:
        (N,) image, keypoint and face indices.
    """
    (B, F), K, device = lo.shape[:2], x.shape[1], x.device
    side = int(-(-image_size // CELL_PX)) + 2  # cells per row: one more on each side for the margins
    per_image = side * side + 1  # the last one holds the large boxes and is never a candidate

    def cell_of(v):  # grid row / column of a coordinate, the outside clamped to the border cells
        return ((v / CELL_PX).floor().clamp(-1, side - 2) + 1).long()

    small = ((hi - lo) <= CELL_PX).all(-1)  # (B, F)
    cell = torch.where(small, cell_of(lo[..., 1]) * side + cell_of(lo[..., 0]), per_image - 1)
    cell = (cell + per_image * torch.arange(B, device=device)[:, None]).view(-1)  # (B F,) global cell
    order = cell.sort(stable=True).indices  # flat face ids b F + f, grouped by cell
    end = torch.bincount(cell, minlength=B * per_image).cumsum(0)  # cell c is order[end[c-1]:end[c]]
    begin = end - torch.bincount(cell, minlength=B * per_image)

    # per keypoint and candidate row: the run of cells from column c0 to c1 (rounding margin 1e-3)
    x, y = (torch.where(wanted, v, float("nan")) for v in (x, y))  # NaN fails every box test
    x_safe, y_safe = x.nan_to_num(0.0), y.nan_to_num(0.0)
    row0, row1 = cell_of(y_safe - CELL_PX - 1e-3), cell_of(y_safe)  # (B, K)
    c0, c1 = cell_of(x_safe - CELL_PX - 1e-3), cell_of(x_safe)
    row = row0[..., None] + torch.arange(3, device=device)  # (B, K, 3)
    first = per_image * torch.arange(B, device=device)[:, None, None] + row.clamp(max=side - 1) * side
    start, stop = begin[first + c0[..., None]], end[first + c1[..., None]]
    count = torch.where(wanted[..., None] & (row <= row1[..., None]), stop - start, 0).view(-1)
    run = torch.repeat_interleave(torch.arange(count.numel(), device=device), count)  # (N,)
    offset = torch.arange(run.numel(), device=device) - (count.cumsum(0) - count).index_select(0, run)
    face = order.index_select(0, start.view(-1).index_select(0, run) + offset)  # flat b F + f
    keypoint = run // 3  # flat b K + k

    b_large, f_large = torch.nonzero(~small, as_tuple=True)
    keypoint = torch.cat([keypoint, (b_large[:, None] * K + torch.arange(K, device=device)).view(-1)])
    face = torch.cat([face, (b_large * F + f_large).repeat_interleave(K)])
    px, py = x.reshape(-1).index_select(0, keypoint), y.reshape(-1).index_select(0, keypoint)
    lo, hi = lo.reshape(-1, 2).index_select(0, face), hi.reshape(-1, 2).index_select(0, face)
    fits = (px >= lo[:, 0]) & (px <= hi[:, 0]) & (py >= lo[:, 1]) & (py <= hi[:, 1])
    keypoint, face = keypoint[fits], face[fits]
    return keypoint // K, keypoint % K, face % F


def render_batch(category: Category, R: torch.Tensor, t: torch.Tensor, image_size: int,
                 alpha: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                 beta: torch.Tensor | None = None, device: str | torch.device | None = None) -> dict:
    """Renders B samples of a category with all ground-truth channels (no corruption).

    Args:
        category: the category.
        R: (B, 3, 3) rotations, canonical -> camera; t: (B, 3) translations.
        image_size: H = W in pixels.
        alpha: (B, D) shape coefficients; pose: (B, P) part angles; beta: (B, T) texture codes
            (None: zeros, rest pose, 0.5).
        device: where to render (default: CPU); outputs stay on it.

    Returns:
        dict of batched tensors: ``image`` (B, 3, H, W) float32 in [0, 1], ``mask`` (B, 1, H, W)
        bool, ``depth`` (B, 1, H, W), ``kappa`` (B, 3, H, W), ``keypoints`` (B, K, 2),
        ``keypoint_visibility`` (B, K) bool, ``keypoints_3d`` (B, K, 3), ``R``, ``t``,
        ``intrinsics`` (B, 3, 3), ``mesh_vertices`` (B, V, 3) camera frame.
    """
    device = torch.device(device or "cpu")
    B = R.shape[0]
    alpha = torch.zeros(B, category.n_alpha) if alpha is None else alpha
    pose = torch.zeros(B, category.n_pose) if pose is None else pose
    beta = torch.full((B, category.texture_dim), 0.5) if beta is None else beta
    camera = category.camera_at(image_size)
    K = camera.intrinsics().to(device)
    R, t, beta = (v.to(device=device, dtype=torch.float32) for v in (R, t, beta))
    faces = category.faces.to(device)

    X = category.shape(alpha, pose).to(device)  # (B, V, 3) canonical frame
    X_cam = X @ R.transpose(-1, -2) + t[:, None]  # (B, V, 3)
    fragments = rasterize(X_cam, faces, K, camera.model, image_size)
    mask = fragments.face_index >= 0  # (B, H, W)

    per_vertex = torch.cat([category.kappa_vertices.to(device).expand(B, -1, -1),
                            vertex_normals(X_cam, faces),
                            category.template_design_vertices.to(device).expand(B, -1, -1)], -1)
    seen = interpolate(fragments, per_vertex, faces).permute(0, 2, 3, 1)[mask]  # (N, 9) mask pixels
    kappa_seen, normal, P = normalize(seen[:, 0:3]), normalize(seen[:, 3:6]), seen[:, 6:9]
    lambert = (normal @ normalize(torch.tensor(LIGHT, device=device))).clamp(min=0)  # (N,)
    b = torch.nonzero(mask, as_tuple=True)[0]  # (N,) image of each pixel
    albedo = category.texture(kappa_seen, P, beta[b]).to(torch.float32)  # (N, 3)

    image = background(image_size).to(device).expand(B, -1, -1, -1).permute(0, 2, 3, 1).clone()
    image[mask] = (albedo * (AMBIENT + DIFFUSE * lambert)[:, None]).clamp(0.0, 1.0)
    kappa = torch.zeros(B, image_size, image_size, 3, device=device)
    kappa[mask] = kappa_seen

    keypoints_3d = category.keypoints_on(X_cam)  # (B, K, 3) on the mesh
    keypoints = project(keypoints_3d, K, camera.model)
    visible = keypoint_visibility(keypoints, keypoints_3d, X_cam, faces, K, camera.model, mask)
    return {
        "image": image.permute(0, 3, 1, 2).contiguous(),
        "mask": mask[:, None],
        "depth": fragments.depth[:, None],
        "kappa": kappa.permute(0, 3, 1, 2).contiguous(),
        "keypoints": keypoints,
        "keypoint_visibility": visible,
        "keypoints_3d": keypoints_3d,
        "R": R,
        "t": t,
        "intrinsics": K.expand(B, 3, 3).clone(),
        "mesh_vertices": X_cam,
    }
