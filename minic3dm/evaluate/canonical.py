"""Beyond the paper: how right the canonical map ``kappa = Phi_y(I)`` itself is.

The paper evaluates canonical maps only qualitatively (Sec. 4.1) because real data has no
ground-truth ``kappa``; ``data_synth`` renders it, so here is a number:

- ``canonical_map_error``: mean angle (degrees) between predicted and ground-truth ``kappa``
  over the mask. The learned canonical frame is arbitrary, so the prediction is first mapped
  by the orthogonal ``Q`` maximising ``sum <Q kappa_pred, kappa_gt>`` (orthogonal Procrustes on
  unit vectors, ``fit_kappa_alignment``). ``Q`` may be a reflection: on a left-right symmetric
  category a mirrored canonical frame is as good as any. Fit ``Q`` on training images and pass
  it as ``alignment=`` for held-out ones; fitting it on the evaluated images (the default) is
  optimistic, because ``Q`` then absorbs part of the test error.
``kappa`` maps are (B, 3, H, W) (or (3, H, W)) with masks (B, 1, H, W) (or (1, H, W));
vectors inside the mask are normalised to unit length (they must be non-zero and finite),
anything outside the mask is ignored.
"""
from __future__ import annotations

import numpy as np

from ._inputs import as_float, as_mask


def _maps(kappa, name: str) -> np.ndarray:
    """A kappa map as a (B, 3, H, W) float64 array ((3, H, W) becomes B = 1)."""
    expected = "(B, 3, H, W) or (3, H, W)"
    k = as_float(kappa, name, expected, finite=False)
    if k.ndim not in (3, 4) or k.shape[-3] != 3:
        raise ValueError(f"{name} must have shape {expected}, got {k.shape}")
    return k.reshape((-1, 3) + k.shape[-2:])


def _mask_for(mask, name: str, k: np.ndarray) -> np.ndarray:
    """The mask of a (B, 3, H, W) map as non-empty (B, H, W) bool; (B, 1, H, W) is expected,
    (1, H, W) and (H, W) are accepted when B = 1."""
    B, _, H, W = k.shape
    accepted = [(B, 1, H, W)] + ([(1, H, W), (H, W)] if B == 1 else [])
    if tuple(np.shape(mask)) not in accepted:
        raise ValueError(f"{name} must have shape {' or '.join(map(str, accepted))} to match the kappa map, "
                         f"got {tuple(np.shape(mask))}")
    m = as_mask(mask, name, tuple(np.shape(mask))).reshape(B, H, W)
    if not m.any():
        raise ValueError(f"{name} must have at least one pixel inside")
    return m


def _unit_pixels(k: np.ndarray, m: np.ndarray, name: str, mask_name: str) -> np.ndarray:
    """(M, 3) unit vectors of a (B, 3, H, W) map at the True pixels of a (B, H, W) mask."""
    vectors = k.transpose(0, 2, 3, 1)[m]
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    if not (np.isfinite(vectors).all() and (norm > 0).all()):
        raise ValueError(f"{name} must be finite and non-zero inside {mask_name}")
    return vectors / norm


def _pair(kappa_pred, kappa_gt, mask, pred_name: str, gt_name: str, mask_name: str):
    """Validates predicted and ground-truth maps of the same images; returns their unit
    vectors (M, 3) inside the mask and the mask (B, H, W)."""
    k_pred, k_gt = _maps(kappa_pred, pred_name), _maps(kappa_gt, gt_name)
    if k_gt.shape != k_pred.shape:
        raise ValueError(f"{gt_name} must have the shape of {pred_name} {np.shape(kappa_pred)}, "
                         f"got {np.shape(kappa_gt)}")
    m = _mask_for(mask, mask_name, k_pred)
    return _unit_pixels(k_pred, m, pred_name, mask_name), _unit_pixels(k_gt, m, gt_name, mask_name), m


def _check_alignment(Q) -> np.ndarray:
    Q = as_float(Q, "alignment", "(3, 3)")
    if Q.shape != (3, 3) or not np.allclose(Q.T @ Q, np.eye(3), atol=1e-5):
        raise ValueError(f"alignment must be an orthogonal (3, 3) matrix (Q^T Q = I), got shape {Q.shape}")
    return Q


def _procrustes_unit(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The orthogonal Q maximising sum_i <Q pred_i, gt_i>: with sum_i gt_i pred_i^T = U S V^T,
    Q = U V^T (no determinant fix: reflections are allowed)."""
    U, _, Vt = np.linalg.svd(gt.T @ pred)
    return U @ Vt


def _angles_deg(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(M,) angles between rows of unit vectors, via atan2 (accurate near 0 and 180)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), (u * v).sum(-1)))


def fit_kappa_alignment(kappa_pred, kappa_gt, mask) -> np.ndarray:
    """The best orthogonal map from the predicted to the ground-truth canonical frame.

    Args:
        kappa_pred: (B, 3, H, W) predicted canonical maps (e.g. of training images).
        kappa_gt: (B, 3, H, W) ground-truth canonical maps.
        mask: (B, 1, H, W) bool; the pixels used.

    Returns:
        (3, 3) float64 orthogonal Q (det +1 or -1) maximising ``sum <Q kappa_pred, kappa_gt>``.
    """
    pred, gt, _ = _pair(kappa_pred, kappa_gt, mask, "kappa_pred", "kappa_gt", "mask")
    return _procrustes_unit(pred, gt)


def canonical_map_error(kappa_pred, kappa_gt, mask, alignment=None) -> float:
    """Mean angle in degrees between ``alignment @ kappa_pred`` and ``kappa_gt`` over the mask.

    Args:
        kappa_pred: (B, 3, H, W) predicted canonical maps.
        kappa_gt: (B, 3, H, W) ground-truth canonical maps.
        mask: (B, 1, H, W) bool; every pixel inside counts once (pooled over the batch).
        alignment: (3, 3) orthogonal Q from ``fit_kappa_alignment`` on other (training)
            images, or None to fit it on these images (optimistic).

    Returns:
        The mean angle in [0, 180] degrees; 0 when the prediction is a rotation or a
        reflection of the ground truth (with ``alignment=None``).
    """
    pred, gt, _ = _pair(kappa_pred, kappa_gt, mask, "kappa_pred", "kappa_gt", "mask")
    Q = _procrustes_unit(pred, gt) if alignment is None else _check_alignment(alignment)
    return float(_angles_deg(pred @ Q.T, gt).mean())
