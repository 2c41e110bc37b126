"""PCK, the percentage of correct keypoints (Sec. 4.1 reports PCK@0.1).

A visible ground-truth keypoint counts as correct when the predicted one lies within
``threshold * reference`` pixels of it (distance ``<=``). ``reference`` is a per-image object
size; CUB-style PCK uses the larger side of the object's bounding box, e.g.
``max(rows.ptp(), cols.ptp())`` of the mask pixels. Without a reference this module uses the
larger side of the bounding box of the image's visible ground-truth keypoints, which is
smaller than the object's box, so that PCK is the stricter of the two.
"""
from __future__ import annotations

import numpy as np

from ._inputs import as_float, as_mask, as_positive


def pck(pred_kp, gt_kp, visibility, threshold: float = 0.1, reference=None) -> float:
    """Fraction of visible keypoints within ``threshold * reference`` of the ground truth.

    Args:
        pred_kp: (N, K, 2) predicted keypoints in pixels (x, y); only visible ones are read.
        gt_kp: (N, K, 2) ground-truth keypoints in pixels; only visible ones are read.
        visibility: (N, K) bool (or 0/1): which ground-truth keypoints count.
        threshold: fraction of the reference size, > 0.
        reference: None (per image, the larger side of the visible ground-truth keypoints'
            bounding box; each image with a visible keypoint needs two that differ), a number
            > 0 for every image, or an (N,) array of sizes > 0 in pixels.

    Returns:
        PCK in [0, 1], pooled over all visible keypoints of all images (an image with more
        visible keypoints weighs more).
    """
    gt = as_float(gt_kp, "gt_kp", "(N, K, 2)", finite=False)
    if gt.ndim != 3 or gt.shape[-1] != 2:
        raise ValueError(f"gt_kp must have shape (N, K, 2), got {gt.shape}")
    pred = as_float(pred_kp, "pred_kp", str(gt.shape), finite=False)
    if pred.shape != gt.shape:
        raise ValueError(f"pred_kp must have the shape of gt_kp {gt.shape}, got {pred.shape}")
    N, K, _ = gt.shape
    visible = as_mask(visibility, "visibility", (N, K))
    if not visible.any():
        raise ValueError("visibility must mark at least one keypoint as visible")
    threshold = as_positive(threshold, "threshold")
    for name, x in (("gt_kp", gt), ("pred_kp", pred)):
        if not np.isfinite(x[visible]).all():
            raise ValueError(f"{name} must be finite at visible keypoints")

    if reference is None:
        seen = visible.any(1)  # (N,)
        upper = np.where(visible[..., None], gt, -np.inf).max(1)  # (N, 2); -inf for unseen images
        lower = np.where(visible[..., None], gt, np.inf).min(1)
        side = np.where(seen, (upper - lower).max(-1), 0.0)  # (N,)
        degenerate = seen & ~(side > 0)
        if degenerate.any():
            bad = int(np.flatnonzero(degenerate)[0])
            raise ValueError(f"visibility: image {bad} has no two distinct visible keypoints to size the "
                             "default reference; pass reference= (e.g. the object's bounding-box side)")
        size = np.where(seen, side, 1.0)
    else:
        size = as_float(reference, "reference", f"a number or ({N},)")
        size = np.full(N, float(size)) if size.ndim == 0 else size
        if size.shape != (N,) or not (size > 0).all():
            raise ValueError(f"reference must be a number > 0 or an ({N},) array of numbers > 0, got {size.shape}")

    pred, gt = (np.where(visible[..., None], x, 0.0) for x in (pred, gt))
    distance = np.linalg.norm(pred - gt, axis=-1)  # (N, K)
    correct = distance <= threshold * size[:, None]
    return float(correct[visible].mean())
