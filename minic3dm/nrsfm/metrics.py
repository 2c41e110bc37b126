"""Keypoint metrics for NR-SFM: how far a 3D reconstruction is from the ground truth.

Each metric is a per-sample mean distance between predicted and ground-truth keypoints after
an alignment; the metrics differ only in which alignment they forgive:

| metric            | translation | depth flip z -> -z     | rotation | scale        |
|-------------------|-------------|------------------------|----------|--------------|
| ``mpjpe``         | centring    | best of both (default) | no       | optional     |
| ``normalised_error`` | as ``mpjpe``, divided by the RMS radius of the ground truth |
| ``pa_mpjpe``      | yes         | no (no reflections)    | yes      | yes          |
| ``rotation_error`` | the rotations alone, after one global rotation for all frames  |

``mpjpe`` is the C3DPO protocol (Novotny et al. 2019) for camera-frame reconstructions: an
orthographic camera cannot see the depth offset (hence centring) nor tell a shape from its
mirror image in depth (hence the best of the flip, per sample). It does not forgive a wrong
rotation, so it measures the predicted viewpoint as well as the shape. ``pa_mpjpe`` measures
the shape alone.

Inputs: ``pred`` and ``gt`` (N, K, 3); ``visibility`` (N, K) bool (a float is read as
``> 0``) or None for all visible. Invisible keypoints take no part in any metric (nor in the
centring) and may hold anything, NaN included; a NaN at a visible keypoint is an error.
"""
from __future__ import annotations

import torch

from ..geometry import procrustes, rotation_angle
from ..validation import describe


def _prepare(pred, gt, visibility, min_visible: int = 1):
    """Validates the inputs; returns pred, gt (invisible entries zeroed) and a float mask."""
    for name, x in (("pred", pred), ("gt", gt)):
        if not torch.is_tensor(x) or x.ndim != 3 or x.shape[-1] != 3:
            raise ValueError(f"{name} must be a tensor of shape (N, K, 3), got {describe(x)}.")
    if pred.shape != gt.shape:
        raise ValueError(
            f"pred and gt must have the same shape (N, K, 3), got {tuple(pred.shape)} and {tuple(gt.shape)}."
        )
    N, K, _ = gt.shape
    dtype = torch.promote_types(torch.promote_types(pred.dtype, gt.dtype), torch.float32)
    if visibility is None:
        v = torch.ones(N, K, dtype=dtype, device=gt.device)
    else:
        if not torch.is_tensor(visibility) or tuple(visibility.shape) != (N, K):
            raise ValueError(f"visibility must have shape (N, K) = {(N, K)}, got {describe(visibility)}.")
        if visibility.is_floating_point() and torch.isnan(visibility).any():
            raise ValueError("visibility must not contain NaN.")
        v = (visibility.to(gt.device) > 0).to(dtype)
    if (v.sum(1) < min_visible).any():
        raise ValueError(f"visibility: every sample needs at least {min_visible} visible keypoint(s).")
    seen = v[..., None] > 0
    for name, x in (("pred", pred), ("gt", gt)):
        if not torch.isfinite(x[seen.expand_as(x)]).all():
            raise ValueError(f"{name} must be finite (no NaN or inf) at visible keypoints.")
    zero = torch.zeros((), dtype=dtype, device=gt.device)
    pred = torch.where(seen, pred.to(dtype), zero)
    gt = torch.where(seen, gt.to(dtype), zero)
    return pred, gt, v


def _centre(X: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Subtracts the centroid of the visible points of each sample; invisible stay 0."""
    centroid = (v[..., None] * X).sum(1, keepdim=True) / v.sum(1)[:, None, None]
    return (X - centroid) * v[..., None]


def _mean_distance(X: torch.Tensor, Y: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """(N,) mean Euclidean distance over the visible keypoints."""
    return ((X - Y).norm(dim=-1) * v).sum(1) / v.sum(1)


def mpjpe(pred, gt, visibility=None, flip: bool = True, scale_align: bool = False) -> torch.Tensor:
    """Camera-frame mean per-joint position error (the C3DPO protocol).

    Alignment allowed: both point sets are centred per sample (the orthographic depth offset
    is unobservable); with ``flip`` the prediction may also be mirrored in depth about its
    centroid (``z -> -z``), keeping the better of the two per sample. No rotation. With
    ``scale_align`` each candidate is first scaled by the least-squares factor
    ``s = <pred, gt> / <pred, pred>`` (clamped at 0), for perspective reconstructions whose
    overall size is unobservable.

    Args:
        pred, gt: (N, K, 3) camera-frame keypoints.
        visibility: (N, K) or None; at least one visible keypoint per sample.
        flip: allow the per-sample depth flip.
        scale_align: allow a per-sample scale.

    Returns:
        (N,) mean distance over the visible keypoints, in the units of ``gt``.
    """
    pred, gt, v = _prepare(pred, gt, visibility)
    pred, gt = _centre(pred, v), _centre(gt, v)
    candidates = [pred]
    if flip:
        candidates.append(pred * pred.new_tensor([1.0, 1.0, -1.0]))
    errors = []
    for X in candidates:
        if scale_align:
            s = (X * gt).sum((1, 2)) / X.pow(2).sum((1, 2)).clamp_min(torch.finfo(X.dtype).tiny)
            X = s.clamp_min(0)[:, None, None] * X
        errors.append(_mean_distance(X, gt, v))
    return torch.stack(errors).min(0).values


def normalised_error(pred, gt, visibility=None, flip: bool = True, scale_align: bool = False) -> torch.Tensor:
    """``mpjpe`` divided by the RMS radius of the centred ground truth, per sample.

    Alignment allowed: as ``mpjpe`` (centring, optional depth flip and scale). A
    scale-free number: flat depth scores about 0.45 on random views of random shapes.

    Args:
        pred, gt: (N, K, 3) camera-frame keypoints.
        visibility: (N, K) or None; the radius is taken over the visible keypoints.
        flip, scale_align: as in ``mpjpe``.

    Returns:
        (N,) normalised errors.
    """
    error = mpjpe(pred, gt, visibility, flip=flip, scale_align=scale_align)
    _, gt, v = _prepare(pred, gt, visibility)
    radius = ((_centre(gt, v).pow(2).sum(-1) * v).sum(1) / v.sum(1)).sqrt()
    if (radius <= 0).any():
        raise ValueError("gt must not collapse to a single point (zero RMS radius) in any sample.")
    return error / radius


def pa_mpjpe(pred, gt, visibility=None) -> torch.Tensor:
    """Procrustes-aligned mean per-joint position error: the error of the shape alone.

    Alignment allowed: per sample, the similarity ``s R pred + t`` closest to ``gt`` in the
    least-squares sense (Umeyama 1991) with a proper rotation (``det R = +1``), a translation
    and a scale ``s > 0``. Reflections are *not* allowed, so a mirrored reconstruction (for
    example the wrong side of the orthographic depth flip) keeps a positive error: score an
    orthographic reconstruction, known only up to that flip, with ``mpjpe`` or resolve the
    flip first.

    Args:
        pred, gt: (N, K, 3) keypoints (any frames: the alignment absorbs the rotation).
        visibility: (N, K) or None; at least 3 visible keypoints per sample.

    Returns:
        (N,) mean distance over the visible keypoints after alignment, in the units of ``gt``.
    """
    pred, gt, v = _prepare(pred, gt, visibility, min_visible=3)
    R, t, s = procrustes(pred, gt, weights=v, allow_scale=True, allow_reflection=False)
    aligned = s[:, None, None] * pred @ R.transpose(1, 2) + t[:, None]
    return _mean_distance(aligned, gt, v)


def rotation_error(R_pred: torch.Tensor, R_true: torch.Tensor, allow_mirror: bool = False) -> torch.Tensor:
    """Per-frame angle between predicted and true camera rotations after the best global alignment.

    An NR-SFM fit chooses its own canonical frame: ``R_pred_n = R_true_n G^T`` for one rotation
    G shared by all frames when every frame is right. G is the least-squares one (the rotation
    nearest ``sum_n R_pred_n^T R_true_n``, Procrustes); the error of frame n is then the angle of
    ``(R_pred_n G)^T R_true_n``. With ``allow_mirror`` the fit's global mirror image
    ``Z R_pred Z`` (``Z = diag(1, 1, -1)``, the orthographic depth ambiguity) is scored as well,
    and the better of the two is kept.

    Args:
        R_pred, R_true: (N, 3, 3) rotations, canonical to camera frame.
        allow_mirror: forgive one global depth flip.

    Returns:
        (N,) angles in degrees.
    """
    for name, R in (("R_pred", R_pred), ("R_true", R_true)):
        if not torch.is_tensor(R) or R.ndim != 3 or R.shape[1:] != (3, 3):
            raise ValueError(f"{name} must be a tensor of shape (N, 3, 3), got {describe(R)}.")
    if R_pred.shape != R_true.shape:
        raise ValueError(f"R_pred and R_true must have the same shape, got {tuple(R_pred.shape)} and "
                         f"{tuple(R_true.shape)}.")
    R_pred, R_true = R_pred.double(), R_true.double().to(R_pred.device)
    candidates = [R_pred]
    if allow_mirror:
        Z = torch.tensor([1.0, 1.0, -1.0], dtype=R_pred.dtype, device=R_pred.device)
        candidates.append(R_pred * Z[:, None] * Z)
    errors = []
    for R in candidates:
        U, _, Vh = torch.linalg.svd((R.transpose(1, 2) @ R_true).sum(0))
        d = torch.sign(torch.linalg.det(U @ Vh))
        G = U @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ Vh
        errors.append(torch.rad2deg(rotation_angle(R @ G, R_true)))
    return min(errors, key=lambda e: float(e.mean())).float()


def flat_depth_baseline(keypoints_2d: torch.Tensor, depth: float = 0.0) -> torch.Tensor:
    """The flat-depth baseline: every keypoint at the same depth, ``X = (x, y, depth)``.

    The reconstruction that knows nothing about 3D; any NR-SFM method should beat it. Under
    ``mpjpe`` the constant does not matter (centring removes it).

    Args:
        keypoints_2d: (N, K, 2) orthographic keypoints in camera-frame units (finite).
        depth: the constant depth.

    Returns:
        (N, K, 3) camera-frame points.
    """
    if not torch.is_tensor(keypoints_2d) or keypoints_2d.ndim != 3 or keypoints_2d.shape[-1] != 2:
        raise ValueError(f"keypoints_2d must be a tensor of shape (N, K, 2), got {describe(keypoints_2d)}.")
    if not torch.isfinite(keypoints_2d).all():
        raise ValueError("keypoints_2d must be finite (no NaN or inf).")
    return torch.cat([keypoints_2d, torch.full_like(keypoints_2d[..., :1], depth)], dim=-1)
