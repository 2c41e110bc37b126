"""``d_depth`` of Sec. 4 "Benchmarks": depth error after matching mean and variance in the mask.

A depth map predicted from one image is known only up to an offset and a scale (perspective
scale ambiguity; for an orthographic camera depth is not observed at all), so the prediction
is first normalised to the ground truth's mean and standard deviation inside the object mask
``Omega``; then ``d_depth = 1/|Omega| sum_{y in Omega} |D_hat_y - D_y|``.

An orthographic camera cannot tell a shape from its mirror image in depth (``z -> -z``
reprojects to the same image), so with ``flip=True`` the better of ``z`` and ``-z`` counts.
That number forgives an error the plain metric does not: report it separately (e.g. as
``d_depth (flip)``), never mixed with ``flip=False`` numbers.
"""
from __future__ import annotations

import numpy as np

from ._inputs import as_float, as_mask


def _normalised_error(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean |pred' - gt| with pred' = pred normalised to gt's mean and std (1-D arrays)."""
    spread = pred.std()
    if spread <= 1e-12 * max(1.0, np.abs(pred).max()):
        # A constant prediction carries no shape: its best normalisation is the gt's mean.
        matched = np.full_like(gt, gt.mean())
    else:
        matched = (pred - pred.mean()) / spread * gt.std() + gt.mean()
    return float(np.abs(matched - gt).mean())


def d_depth(pred_depth, gt_depth, mask, flip: bool = False, relative: bool = False):
    """Depth error after normalising the prediction to the ground truth inside the mask.

    Only pixels inside ``mask`` are read (NaN elsewhere is allowed). Mean and standard
    deviation are the population ones (``ddof = 0``), of the pixels inside the mask.

    Args:
        pred_depth: (H, W), (1, H, W) or (B, 1, H, W) predicted depth (any offset and scale;
            e.g. the camera-frame ``z`` of ``R X(y)``).
        gt_depth: ground-truth depth, same shape (``data_synth``: canonical units).
        mask: bool, same shape; each image needs at least one pixel inside.
        flip: also try ``-pred_depth`` and keep the smaller error, per image (orthographic
            cameras; report separately).
        relative: divide each error by the ground truth's standard deviation inside the mask,
            a unit-free number comparable across categories and camera distances.

    Returns:
        For (H, W) or (1, H, W) inputs a float; for (B, 1, H, W) a (B,) float64 array, one
        error per image. Units: those of ``gt_depth`` (or its standard deviations with
        ``relative``). 0 for any positive affine transform ``a z + b`` (a > 0) of the truth,
        and with ``flip`` also for a < 0.
    """
    gt = as_float(gt_depth, "gt_depth", "(H, W), (1, H, W) or (B, 1, H, W)", finite=False)
    if gt.ndim not in (2, 3, 4) or (gt.ndim >= 3 and gt.shape[-3] != 1):
        raise ValueError(f"gt_depth must have shape (H, W), (1, H, W) or (B, 1, H, W), got {gt.shape}")
    pred = as_float(pred_depth, "pred_depth", str(gt.shape), finite=False)
    if pred.shape != gt.shape:
        raise ValueError(f"pred_depth must have the shape of gt_depth {gt.shape}, got {pred.shape}")
    omega = as_mask(mask, "mask", gt.shape)
    batched = gt.ndim == 4
    gt, pred, omega = (x.reshape((-1,) + x.shape[-2:]) for x in (gt, pred, omega))  # (B, H, W)

    errors = []
    for b in range(len(gt)):
        where = f" (image {b})" if batched else ""
        if not omega[b].any():
            raise ValueError(f"mask must have at least one pixel inside{where}")
        g, p = gt[b][omega[b]], pred[b][omega[b]]
        for name, x in (("gt_depth", g), ("pred_depth", p)):
            if not np.isfinite(x).all():
                raise ValueError(f"{name} must be finite inside the mask{where}")
        error = _normalised_error(p, g)
        if flip:
            error = min(error, _normalised_error(-p, g))
        if relative:
            spread = g.std()
            if spread <= 0:
                raise ValueError(f"gt_depth must vary inside the mask for relative=True{where}")
            error /= spread
        errors.append(error)
    return np.array(errors) if batched else errors[0]
