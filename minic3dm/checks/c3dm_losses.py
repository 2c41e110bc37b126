"""Checkers for two C3DM losses: the NR-SFM prior (Eq. 4, notebook 04, with d_eps of App. D Eq. 18)
and the mask reprojection loss (Eq. 9, notebook 07).

Float64 inputs (every library function involved is dtype-agnostic), so the tolerances (relative
1e-6) sit far above rounding and far below every listed mistake. Maps are smaller than the
images (6 x 8 maps of 12 x 16 images) so that a point read in the wrong pixel units shows.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from minic3dm import geometry, losses
from minic3dm.checks._harness import CheckFailed, as_tensor, call, compare, require_parameters

f64 = torch.float64


# ----------------------------------------------------------------------------- Eq. (4)


def _prior_inputs(g: torch.Generator):
    """B = 3 images of 12 x 16 pixels, 6 x 8 basis maps, K = 6 keypoints, D = 2.

    Image 0 sees 4 keypoints, image 1 all 6, image 2 none (it contributes only its alpha and R
    terms); the invisible keypoints of images 0 and 2 lie inside the image (a visibility-blind
    answer differs). Rotations: random for image 0, a half turn for 1, 1e-2 rad for 2.
    """
    B, K, D, H, W, Hp, Wp = 3, 6, 2, 12, 16, 6, 8
    basis_map = torch.randn(B, 3, D + 1, Hp, Wp, generator=g, dtype=f64)
    alpha, alpha_star = torch.randn(B, D, generator=g, dtype=f64), torch.randn(B, D, generator=g, dtype=f64)
    keypoints = torch.rand(B, K, 2, generator=g, dtype=f64) * torch.tensor([W - 1.0, H - 1.0], dtype=f64) + 0.5
    visibility = torch.tensor([[1, 1, 0, 1, 0, 1], [1] * 6, [0] * 6], dtype=torch.bool)
    basis_star = torch.randn(B, K, 3, D + 1, generator=g, dtype=f64)
    R = geometry.random_rotations(B, g, dtype=f64)
    axes = F.normalize(torch.randn(B, 3, generator=g, dtype=f64), dim=-1)
    R_star = torch.stack([geometry.random_rotations(1, g, dtype=f64)[0],
                          R[1] @ geometry.so3_exp(torch.pi * axes[1]),
                          R[2] @ geometry.so3_exp(1e-2 * axes[2])])
    return basis_map, alpha, R, keypoints, visibility, basis_star, alpha_star, R_star, (H, W)


def _prior_variant(basis_map, alpha, R, keypoints, visibility, basis_star, alpha_star, R_star, size,
                   w_alpha, w_R, eps, *, blind=False, per_k=False, pooled=False, squared=False,
                   per_entry=False, map_units=False, rotation="d_eps"):
    """Eq. (4) with one typical mistake switched on."""
    B, _, D1, Hp, Wp = basis_map.shape
    K = keypoints.shape[1]
    vis = torch.ones_like(visibility) if blind else visibility
    y = keypoints * torch.tensor([Wp / size[1], Hp / size[0]], dtype=f64) if map_units else keypoints
    read = losses.sample_at_pixels(basis_map.flatten(1, 2), y, size).unflatten(-1, (3, D1))  # (B, K, 3, D+1)
    diff = (read - basis_star).flatten(2)  # (B, K, 3(D+1))
    if squared:
        per_kp = (diff ** 2).sum(-1)
    elif per_entry:
        per_kp = geometry.pseudo_huber(diff[..., None], eps).sum(-1)
    else:
        per_kp = geometry.pseudo_huber(diff, eps)
    v = vis.to(f64)
    if pooled:
        basis_term = (per_kp * v).sum() / v.sum()
    else:
        basis_term = ((per_kp * v).sum(1) / (K if per_k else v.sum(1).clamp(min=1))).mean()
    alpha_term = ((alpha - alpha_star) ** 2).sum(-1).mean() if squared else geometry.pseudo_huber(alpha - alpha_star, eps).mean()
    d = {"d_eps": geometry.rotation_distance(R, R_star), "angle": geometry.rotation_angle(R, R_star),
         "no_half": 2 * geometry.rotation_distance(R, R_star),
         "no_transpose": (3 - (R @ R_star).diagonal(dim1=-2, dim2=-1).sum(-1)) / 2}[rotation]
    return basis_term + w_alpha * alpha_term + w_R * d.mean()


def check_prior_loss(fn) -> str:
    """``prior_loss(basis_map, alpha, R, keypoints, visibility, basis_star, alpha_star, R_star,
    image_size, w_alpha=1.0, w_R=1.0, eps=0.1)`` -> (), Eq. (4) with d_eps = (3 - tr(R^T R*)) / 2.

    Inputs from ``_prior_inputs``: partial visibility, an image with no visible keypoint, a half
    turn and a small rotation. Cases (the function must take the weights and eps): each term
    alone (``w_alpha = w_R = 0``; ``w_R = 1`` alone added; ``w_alpha = 1`` alone added), App. F's
    weights, ``eps = 0.5``, the library defaults (nothing passed); and the invisible keypoints
    set to NaN (they must be ignored, not read).
    """
    require_parameters(fn, ("w_alpha", "w_R", "eps"), "prior_loss(basis_map, alpha, R, keypoints, visibility, "
                       "basis_star, alpha_star, R_star, image_size, w_alpha=1.0, w_R=1.0, eps=0.1)")
    g = torch.Generator().manual_seed(40)
    args = _prior_inputs(g)
    cases = [("the basis term alone (w_alpha = 0, w_R = 0)", dict(w_alpha=0.0, w_R=0.0)),
             ("basis and rotation terms (w_alpha = 0, w_R = 1)", dict(w_alpha=0.0, w_R=1.0)),
             ("basis and alpha terms (w_alpha = 1, w_R = 0)", dict(w_alpha=1.0, w_R=0.0)),
             ("w_alpha = 1, w_R = 10", dict(w_alpha=1.0, w_R=10.0)),
             ("the defaults (nothing passed: w_alpha = w_R = 1, eps = 0.1)", {}),
             ("w_alpha = 1, w_R = 1, eps = 0.5", dict(w_alpha=1.0, w_R=1.0, eps=0.5))]
    for case, kwargs in cases:
        expected = losses.prior_loss(*args, **kwargs)
        w_alpha, w_R, eps = kwargs.get("w_alpha", 1.0), kwargs.get("w_R", 1.0), kwargs.get("eps", 0.1)
        variant = lambda **mistake: _prior_variant(*args, w_alpha, w_R, eps, **mistake)
        mistakes = [
            ("eps ignored: every pseudo-Huber penalty of Eq. (4) takes the eps passed in",
             lambda: _prior_variant(*args, w_alpha, w_R, 0.1) if eps != 0.1 else None),
            ("w_R ignored: the rotation term is weighted by the w_R passed in",
             lambda: _prior_variant(*args, w_alpha, 1.0, eps) if w_R != 1 else None),
            ("w_alpha ignored: the alpha term is weighted by the w_alpha passed in",
             lambda: _prior_variant(*args, 1.0, w_R, eps) if w_alpha != 1 else None),
            ("used the invisible keypoints: average over the visible set V* only", lambda: variant(blind=True)),
            ("divided by K instead of |V*| (the number of visible keypoints of each image)",
             lambda: variant(per_k=True)),
            ("one mean over all visible keypoints of the batch: Eq. (4) averages over V* per image, then over images",
             lambda: variant(pooled=True)),
            ("squared errors: Eq. (4) uses the pseudo-Huber penalty |.|_eps", lambda: variant(squared=True)),
            ("pseudo-Huber per entry and summed: |.|_eps is over all 3 (D+1) entries of B - B*_k at once",
             lambda: variant(per_entry=True)),
            ("read the basis map at the keypoints divided by the map size: keypoints are in input pixels, "
             "sample_at_pixels(..., image_size) takes them as they are", lambda: variant(map_units=True)),
            ("the rotation term is d_eps = 1 - cos(theta) = (3 - tr(R^T R*)) / 2, not the angle theta",
             lambda: variant(rotation="angle")),
            ("missing the / 2 of d_eps = (3 - tr(R^T R*)) / 2", lambda: variant(rotation="no_half")),
            ("tr(R R*) instead of tr(R^T R*)", lambda: variant(rotation="no_transpose")),
        ]
        compare(call(fn, case, *args, **kwargs), expected, case, atol=1e-10, rtol=1e-6, what="L_pr", mistakes=mistakes)
    nan_args = list(args)
    nan_args[3] = torch.where(args[4][..., None], args[3], torch.full_like(args[3], float("nan")))
    case = "invisible keypoints at NaN"
    got = call(fn, case, *nan_args)
    if isinstance(got, torch.Tensor) and not torch.isfinite(got).all():
        raise CheckFailed(f"on {case}: the loss is NaN. Likely cause: the invisible keypoints were sampled (their "
                          "coordinates may be anything, NaN included); replace them before sampling, e.g. "
                          "torch.where(visibility[..., None], keypoints, torch.zeros_like(keypoints))")
    compare(got, losses.prior_loss(*nan_args), case, atol=1e-10, rtol=1e-6, what="L_pr")
    return f"{len(cases) + 1} cases: each term, App. F weights, partial and empty visibility, half turn, NaN keypoints"


# ----------------------------------------------------------------------------- Eq. (9)


def _mask_inputs(g: torch.Generator, camera: str):
    """S = 60 sphere bases, D = 2, B = 3 images of 16 x 16 with elliptic masks that stay 5 px away
    from the border (so the relaxed mask is 0 at the border whatever the padding), poses that put
    most of each surface on its mask. The last 6 bases sit 6 units behind the mean shape; under
    perspective, image 2 (R = I) then has them 2 units behind the camera, where a raw projection
    would land on the mask: they count as outside."""
    S, D, B, H = 60, 2, 3, 16
    kappa = F.normalize(torch.randn(S, 3, generator=g, dtype=f64), dim=-1)
    basis = torch.cat([kappa[..., None], 0.2 * torch.randn(S, 3, D, generator=g, dtype=f64)], -1)  # (S, 3, D+1)
    basis[-6:, :, 0] = torch.tensor([0.0, 0.0, -6.0], dtype=f64) + 0.1 * torch.randn(6, 3, generator=g, dtype=f64)
    basis[-6:, :, 1:] *= 0.1
    alpha = torch.randn(B, D, generator=g, dtype=f64)
    R = geometry.random_rotations(B, g, dtype=f64)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=f64) + 0.5, torch.arange(H, dtype=f64) + 0.5, indexing="ij")
    masks = torch.zeros(B, 1, H, H, dtype=torch.bool)
    for b, (cx, cy, rx, ry) in enumerate([(8.0, 8.0, 3.0, 2.5), (7.5, 8.5, 2.0, 3.0), (8.5, 7.5, 2.5, 2.0)]):
        masks[b, 0] = ((xs - cx) / rx) ** 2 + ((ys - cy) / ry) ** 2 < 1
    K = torch.tensor([[2.6, 0.0, 8.2], [0.0, 2.4, 7.9], [0.0, 0.0, 1.0]], dtype=f64).expand(B, 3, 3).clone()
    t = torch.tensor([[0.1, -0.2, 4.0], [-0.3, 0.1, 4.0], [0.2, 0.3, 4.0]], dtype=f64)
    if camera == "perspective":
        K[:, :2, :2] *= 4.0  # ~ the same image size at depth 4
        R[2] = torch.eye(3, dtype=f64)
    return basis, alpha, R, t, masks, K


def _mask_variant(basis, alpha, R, t, masks, K, camera, radius, *, no_mean=False, inside=False,
                  raw_behind=False, swap_xy=False, min_depth=1e-3):
    """Eq. (9) with one typical mistake switched on."""
    X = torch.einsum("scd,bd->bsc", basis[..., 1:], alpha)
    if not no_mean:
        X = X + basis[None, ..., 0]
    X_cam = X @ R.transpose(1, 2) + t[:, None]  # (B, S, 3)
    behind = torch.zeros_like(X_cam[..., 2], dtype=torch.bool)
    if camera == "perspective" and not raw_behind:
        behind = X_cam[..., 2] <= min_depth
        X_cam = torch.cat([X_cam[..., :2], X_cam[..., 2:].clamp(min=min_depth)], -1)
    y = geometry.project(X_cam, K, camera)
    if swap_xy:
        y = y.flip(-1)
    H, W = masks.shape[-2:]
    soft = F.pad(losses.relaxed_mask(masks, radius, f64), (1, 1, 1, 1))
    out = 1 - losses.sample_at_pixels(soft, y + 1, (H + 2, W + 2))[..., 0]
    out = torch.where(behind, torch.ones_like(out), out)
    return (1 - out).mean() if inside else out.mean()


def check_mask_loss(fn) -> str:
    """``mask_loss(basis_sphere (S, 3, D+1), alpha (B, D), R, t, masks, K, camera_model, radius=2)``
    -> (), Eq. (9) relaxed by ``1 - relaxed_mask(masks, radius)``.

    Inputs from ``_mask_inputs``. Cases (the function must take ``radius``): orthographic with
    radius not passed (the default, 2) and 0; perspective with some points behind the camera
    (they count as outside), radius 2 passed. Tolerance relative 1e-6.
    """
    require_parameters(fn, ("radius",), "mask_loss(basis_sphere, alpha, R, t, masks, K, camera_model, radius=2)")
    g = torch.Generator().manual_seed(41)
    cases = [("orthographic, radius not passed (default 2)", "orthographic", None),
             ("orthographic, radius 0", "orthographic", 0),
             ("perspective, points behind the camera, radius 2", "perspective", 2)]
    for case, camera, passed in cases:
        basis, alpha, R, t, masks, K = _mask_inputs(g, camera)
        kwargs = {} if passed is None else {"radius": passed}
        radius = 2 if passed is None else passed
        expected = losses.mask_loss(basis, alpha, R, t, masks, K, camera, radius)
        variant = lambda **mistake: _mask_variant(basis, alpha, R, t, masks, K, camera, radius, **mistake)
        mistakes = [
            ("forgot the mean shape: X = B(kappa) [1; alpha] = B_0 + sum_d alpha_d B_d", lambda: variant(no_mean=True)),
            ("returned the share of the surface INSIDE the mask: Eq. (9) counts the points outside",
             lambda: variant(inside=True)),
            ("the relaxation was ignored: sample 1 - relaxed_mask(masks, radius), not the mask itself",
             lambda: _mask_variant(basis, alpha, R, t, masks, K, camera, 0) if radius else None),
            ("radius ignored: relax the mask over the radius passed in (here 0: the hard mask)",
             lambda: _mask_variant(basis, alpha, R, t, masks, K, camera, 2) if radius != 2 else None),
            ("x and y swapped when reading the mask: pixels are (x, y) = (column, row)", lambda: variant(swap_xy=True)),
            ("points behind the camera (depth <= min_depth) have no projection: count them as outside "
             "(projected as they are, they land on the mask, mirrored through the camera centre)",
             lambda: variant(raw_behind=True) if camera == "perspective" else None),
        ]
        got = as_tensor(call(fn, case, basis, alpha, R, t, masks, K, camera, **kwargs), case, ())
        compare(got, expected, case, atol=1e-10, rtol=1e-6, what="L_mask", mistakes=mistakes)
    return "3 cases: orthographic with radius 2 (default) and 0, perspective with points behind the camera"
