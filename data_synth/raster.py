"""A vectorised z-buffer rasteriser: which surface point does each pixel see?

The synthetic world renders its images, masks, depth maps and canonical maps ``kappa`` by
rasterising a triangle mesh given in the camera frame. No OpenGL: the whole computation is
a handful of batched torch operations, so it runs on CPU and unchanged on CUDA.

The idea, in four steps (conventions: ``minic3dm/conventions.md``):

1. *Project* the vertices with ``data_synth.cameras.project`` and take each face's pixel
   bounding box: the pixels whose centres ``(j + 0.5, i + 0.5)`` may lie in the face.
2. *Expand* every (face, pixel-in-its-box) pair into one flat list of candidates with
   ``repeat_interleave`` and an ``arange``: no Python loop over faces or pixels.
3. *Inside test* with the three edge functions of the screen-space triangle. Each edge is
   evaluated with its vertices in a canonical order (lower vertex index first), so the two
   faces sharing an edge compute bitwise-opposite values there: a pixel centre on a shared
   edge belongs to at least one of them, and a closed mesh shows no cracks.
4. *Z-buffer*: the nearest candidate of each pixel wins (``scatter_reduce(amin)`` on a flat
   buffer of the chunk's pixels); equal depths go to the lowest face index, so results are
   deterministic.

Depth is exact for planar triangles. Under perspective ``1/z`` is affine in screen space, so
with the screen-space barycentrics ``l`` the depth is ``z = 1 / sum_k l_k / z_k`` and the
perspective-correct weights are ``b_k = z l_k / z_k``. Under the orthographic model depth and
weights are affine in screen space: ``z = sum_k l_k z_k`` and ``b = l``.

Per-face and per-candidate quantities are stored as rows of ``(rows, N)`` tensors
("structure of arrays"), which keeps every operation a contiguous, vectorised sweep.
"""
from __future__ import annotations

import numbers
from dataclasses import dataclass

import torch

from data_synth.cameras import CAMERA_MODELS, project

NEAR_PLANE = 1e-4
"""Perspective faces with a vertex at camera-frame ``z <= NEAR_PLANE`` are dropped."""

MIN_AREA = 1e-12
"""Faces whose screen-space doubled area is at most this (pixels^2) are degenerate and dropped."""

IMAGES_PER_CHUNK = 8
"""Images are rasterised a few at a time: this bounds memory and keeps the work cache-sized."""


@dataclass
class Fragments:
    """What each pixel sees.

    Attributes:
        face_index: (B, H, W) int64 index into ``faces`` of the visible face, -1 on background.
        bary: (B, H, W, 3) perspective-correct barycentric weights of the visible face's three
            vertices (0 on background): interpolating camera-frame vertex attributes with them
            gives the attribute at the surface point seen through the pixel centre.
        depth: (B, H, W) camera-frame z of the visible point, 0 on background.
    """

    face_index: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor


def rasterize(vertices: torch.Tensor, faces: torch.Tensor, K: torch.Tensor, model: str,
              image_size: int) -> Fragments:
    """Rasterises a batch of meshes that share one face list, sampling at pixel centres.

    Args:
        vertices: (B, V, 3) float camera-frame vertex positions.
        faces: (F, 3) int64 vertex indices, shared by the batch.
        K: (3, 3) or (B, 3, 3) intrinsics.
        model: ``"orthographic"`` or ``"perspective"``.
        image_size: image height and width H = W in pixels (>= 1).

    Returns:
        ``Fragments`` with (B, H, W) ``face_index`` and ``depth`` and (B, H, W, 3) ``bary``,
        in the dtype and on the device of ``vertices``.
    """
    _check_inputs(vertices, faces, K, model, image_size)
    B, F, H = vertices.shape[0], faces.shape[0], int(image_size)
    device, dtype = vertices.device, vertices.dtype
    K = K.to(dtype=dtype, device=device).expand(B, 3, 3)
    faces = faces.to(device)
    xy = project(vertices, K, model)  # (B, V, 2)

    face_index = torch.full((B, H * H), -1, dtype=torch.int64, device=device)
    bary = torch.zeros(B, H * H, 3, dtype=dtype, device=device)
    depth = torch.zeros(B, H * H, dtype=dtype, device=device)
    for b0 in range(0, B, IMAGES_PER_CHUNK):
        b1 = min(b0 + IMAGES_PER_CHUNK, B)
        edges, terms, box = _setup_faces(xy[b0:b1], vertices[b0:b1, :, 2], faces, model, H)
        flat_face, i, j = _expand_candidates(box)
        flat_face, pixel, w, z = _shade_candidates(edges, terms, flat_face, i, j, model, H)
        face = flat_face % F
        pixel = pixel + (flat_face // F) * (H * H)  # (N,) index into the chunk's pixels
        winner = _z_buffer(face, pixel, z, (b1 - b0) * H * H, F)
        pixel = pixel[winner]
        face_index[b0:b1].view(-1)[pixel] = face[winner]
        bary[b0:b1].view(-1, 3)[pixel] = w[:, winner].T
        depth[b0:b1].view(-1)[pixel] = z[winner]
    return Fragments(face_index.view(B, H, H), bary.view(B, H, H, 3), depth.view(B, H, H))


def interpolate(fragments: Fragments, attributes: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Interpolates per-vertex attributes at the visible surface points.

    Args:
        fragments: output of ``rasterize`` for a batch of B meshes.
        attributes: (B, V, C) per-vertex attributes (e.g. normals, ``kappa``, positions).
        faces: (F, 3) int64, the faces given to ``rasterize``.

    Returns:
        (B, C, H, W) per-pixel attributes, 0 on background.
    """
    B, H, W = fragments.face_index.shape
    if not isinstance(attributes, torch.Tensor) or attributes.dim() != 3 or attributes.shape[0] != B:
        raise ValueError(f"attributes must have shape ({B}, V, C), got "
                         f"{getattr(attributes, 'shape', type(attributes))}.")
    if not isinstance(faces, torch.Tensor) or faces.dim() != 2 or faces.shape[1] != 3 \
            or faces.dtype != torch.int64:
        raise ValueError(f"faces must be an int64 tensor of shape (F, 3), got "
                         f"{getattr(faces, 'dtype', type(faces))} {getattr(faces, 'shape', '')}.")
    V, C = attributes.shape[1:]
    if faces.numel() and int(faces.max()) >= V:
        raise ValueError(f"faces index vertex {int(faces.max())} but attributes has {V} vertices.")
    out = attributes.new_zeros(B * H * W, C)
    flat_index = fragments.face_index.reshape(-1)
    fg = torch.nonzero(flat_index >= 0).squeeze(1)  # (P,) foreground pixels
    vert = faces.to(attributes.device).index_select(0, flat_index.index_select(0, fg))
    vert = vert + (fg // (H * W) * V)[:, None]  # (P, 3) rows of the flattened (B * V, C)
    values = attributes.reshape(B * V, C).index_select(0, vert.view(-1)).view(-1, 3, C)
    weights = fragments.bary.reshape(-1, 3).index_select(0, fg).to(attributes.dtype)  # (P, 3)
    out[fg] = torch.einsum("pk,pkc->pc", weights, values)
    return out.view(B, H, W, C).permute(0, 3, 1, 2).contiguous()


def _check_inputs(vertices, faces, K, model, image_size):
    if not isinstance(vertices, torch.Tensor) or vertices.dim() != 3 or vertices.shape[-1] != 3 \
            or not vertices.is_floating_point():
        raise ValueError(f"vertices must be a float tensor of shape (B, V, 3), got "
                         f"{getattr(vertices, 'dtype', type(vertices))} "
                         f"{getattr(vertices, 'shape', '')}.")
    if not torch.isfinite(vertices).all():
        raise ValueError("vertices must be finite, found NaN or inf.")
    if not isinstance(faces, torch.Tensor) or faces.dim() != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {getattr(faces, 'shape', type(faces))}.")
    if faces.dtype != torch.int64:
        raise ValueError(f"faces must have dtype torch.int64, got {faces.dtype}.")
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= vertices.shape[1]):
        raise ValueError(f"faces indices must lie in [0, {vertices.shape[1] - 1}], got "
                         f"[{int(faces.min())}, {int(faces.max())}].")
    B = vertices.shape[0]
    if not isinstance(K, torch.Tensor) or tuple(K.shape) not in ((3, 3), (B, 3, 3)):
        raise ValueError(f"K must have shape (3, 3) or ({B}, 3, 3), got "
                         f"{getattr(K, 'shape', type(K))}.")
    if model not in CAMERA_MODELS:
        raise ValueError(f"model must be one of {CAMERA_MODELS}, got {model!r}.")
    if isinstance(image_size, bool) or not isinstance(image_size, numbers.Integral) or image_size < 1:
        raise ValueError(f"image_size must be an int >= 1, got {image_size!r}.")


def _setup_faces(xy, z, faces, model, H):
    """Per-face edge functions, depth terms and pixel bounding boxes of a chunk of images.

    Args:
        xy: (b, V, 2) projected vertices; z: (b, V) camera-frame depths; faces: (F, 3).

    Returns:
        Rows over the M = b * F flattened (image, face) pairs:
        edges (9, M): ``A_0, A_1, A_2, B_0, B_1, B_2, C_0, C_1, C_2`` of the edge functions
        ``E_k(x, y) = A_k x + B_k y + C_k`` of the edges opposite vertices k = 0, 1, 2, signed so
        that ``E_k >= 0`` inside the face and ``E_k = |2 area|`` at vertex k;
        terms (4, M): ``|2 area|`` and the vertices' ``1/z`` (perspective) or ``z`` (orthographic);
        box (4, M) int64: first column, first row, number of columns and number of pixels of the
        bounding box (0 pixels for dropped faces).
    """
    x, y = xy[..., 0], xy[..., 1]  # (b, V)
    px, py, pz = ([c.index_select(1, faces[:, k]) for k in range(3)] for c in (x, y, z))  # (b, F)
    area2 = (px[1] - px[0]) * (py[2] - py[0]) - (py[1] - py[0]) * (px[2] - px[0])  # sign: orientation
    # area2 is non-finite whenever a projected coordinate overflowed.
    keep = torch.isfinite(area2) & (area2.abs() > MIN_AREA)
    if model == "perspective":
        keep &= torch.minimum(pz[0], torch.minimum(pz[1], pz[2])) > NEAR_PLANE

    A, Bc, C = [], [], []
    for k in range(3):  # the edge opposite vertex k joins vertices k+1 and k+2
        va, vb = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3]
        flip = va > vb  # evaluate with the lower vertex index first
        a, b = torch.where(flip, vb, va), torch.where(flip, va, vb)
        xa, ya, xb, yb = (c.index_select(1, v) for v in (a, b) for c in (x, y))  # (b, F)
        # Negation is exact, so re-signed coefficients stay bitwise opposite on shared edges.
        sign = torch.where(flip, -1.0, 1.0).to(xy.dtype) * torch.sign(area2)
        A_k, B_k = ya - yb, xb - xa
        A.append(sign * A_k)
        Bc.append(sign * B_k)
        C.append(-sign * (A_k * xa + B_k * ya))
    edges = torch.stack(A + Bc + C).reshape(9, -1)
    depth_terms = [1.0 / zk for zk in pz] if model == "perspective" else pz
    terms = torch.stack([area2.abs()] + depth_terms).reshape(4, -1)

    def pixel_range(p):  # pixel centres c + 0.5 inside [min p, max p], clipped to the image
        p = [torch.where(keep, pk, torch.zeros_like(pk)).clamp(-1.0, H + 1.0) for pk in p]
        lo = torch.ceil(torch.minimum(p[0], torch.minimum(p[1], p[2])) - 0.5).clamp(min=0).long()
        hi = torch.floor(torch.maximum(p[0], torch.maximum(p[1], p[2])) - 0.5).clamp(max=H - 1).long()
        return lo, (hi - lo + 1).clamp(min=0) * keep

    j_lo, n_cols = pixel_range(px)
    i_lo, n_rows = pixel_range(py)
    return edges, terms, torch.stack([j_lo, i_lo, n_cols, n_cols * n_rows]).reshape(4, -1)


def _expand_candidates(box):
    """Lists every (face, pixel) pair of the bounding boxes.

    Args:
        box: (4, M) int64 from ``_setup_faces``.

    Returns:
        flat_face, i, j: (N,) int64 with N = box[3].sum(): the flattened (image, face) index
        and the pixel row and column of each candidate.
    """
    n_cand = box[3]
    total = int(n_cand.sum())
    flat_face = torch.repeat_interleave(torch.arange(n_cand.numel(), device=box.device),
                                        n_cand, output_size=total)
    first = torch.cumsum(n_cand, 0) - n_cand  # (M,) position of each face's first candidate
    box = torch.cat([box[:3], first[None]]).index_select(1, flat_face)  # (4, N)
    offset = torch.arange(total, device=box.device) - box[3]
    row = offset // box[2]
    return flat_face, box[1] + row, box[0] + offset - row * box[2]


def _shade_candidates(edges, terms, flat_face, i, j, model, H):
    """Inside test, depth and perspective-correct barycentrics of the candidates.

    Args:
        edges: (9, M) and terms: (4, M) from ``_setup_faces``; flat_face, i, j: (N,) candidates
        from ``_expand_candidates``; H: image size.

    Returns:
        For the N' candidates inside their face: flat_face (N',), pixel ``i * H + j`` (N',),
        weights (3, N') and depth (N',).
    """
    e = edges.index_select(1, flat_face)  # (9, N)
    x, y = (j + 0.5).to(e.dtype), (i + 0.5).to(e.dtype)
    E = e[0:3] * x + e[3:6] * y + e[6:9]  # (3, N)
    inside = torch.nonzero(torch.minimum(E[0], torch.minimum(E[1], E[2])) >= 0).squeeze(1)
    flat_face, pixel = flat_face.index_select(0, inside), (i * H + j).index_select(0, inside)
    t = terms.index_select(1, flat_face)  # (4, N')
    l = E.index_select(1, inside) / t[0]  # (3, N') screen-space barycentrics
    if model == "perspective":
        w = l * t[1:]  # l_k / z_k
        inv_z = w.sum(0)
        return flat_face, pixel, w / inv_z, 1.0 / inv_z
    return flat_face, pixel, l, (l * t[1:]).sum(0)


def _z_buffer(face, pixel, z, n_pixels, n_faces):
    """(N,) bool mask of each pixel's winning candidate: the nearest, then the lowest face index."""
    z_min = torch.full((n_pixels,), float("inf"), dtype=z.dtype, device=z.device)
    z_min.scatter_reduce_(0, pixel, z, reduce="amin")
    nearest = z == z_min[pixel]
    first = torch.full((n_pixels,), n_faces, dtype=face.dtype, device=face.device)
    first.scatter_reduce_(0, pixel[nearest], face[nearest], reduce="amin")
    return nearest & (face == first[pixel])
