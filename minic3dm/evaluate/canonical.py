"""Beyond the paper: how right the canonical map ``kappa = Phi_y(I)`` itself is.

The paper evaluates canonical maps only qualitatively (Sec. 4.1) because real data has no
ground-truth ``kappa``; ``data_synth`` renders it, so here are two numbers:

- ``canonical_map_error``: mean angle (degrees) between predicted and ground-truth ``kappa``
  over the mask. The learned canonical frame is arbitrary, so the prediction is first mapped
  by the orthogonal ``Q`` maximising ``sum <Q kappa_pred, kappa_gt>`` (orthogonal Procrustes on
  unit vectors, ``fit_kappa_alignment``). ``Q`` may be a reflection: on a left-right symmetric
  category a mirrored canonical frame is as good as any. Fit ``Q`` on training images and pass
  it as ``alignment=`` for held-out ones; fitting it on the evaluated images (the default) is
  optimistic, because ``Q`` then absorbs part of the test error.
- ``dense_correspondence_accuracy``: for an image pair, how often the pixel of ``b`` whose
  predicted ``kappa`` is nearest to a pixel of ``a`` is the right one, up to a threshold in
  pixels. It needs no alignment (both predictions are in the same learned frame).

``kappa`` maps are (B, 3, H, W) (or (3, H, W)) with masks (B, 1, H, W) (or (1, H, W));
vectors inside the mask are normalised to unit length (they must be non-zero and finite),
anything outside the mask is ignored.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ._inputs import as_float, as_mask, as_positive


def _maps(kappa, name: str, single: bool = False) -> np.ndarray:
    """A kappa map as a (B, 3, H, W) float64 array ((3, H, W) becomes B = 1)."""
    expected = "(3, H, W)" if single else "(B, 3, H, W) or (3, H, W)"
    k = as_float(kappa, name, expected, finite=False)
    if k.ndim not in ((3,) if single else (3, 4)) or k.shape[-3] != 3:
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


def _pair(kappa_pred, kappa_gt, mask, pred_name: str, gt_name: str, mask_name: str, single: bool = False):
    """Validates predicted and ground-truth maps of the same images; returns their unit
    vectors (M, 3) inside the mask and the mask (B, H, W)."""
    k_pred, k_gt = _maps(kappa_pred, pred_name, single), _maps(kappa_gt, gt_name, single)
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


def _pixel_centres(m: np.ndarray) -> np.ndarray:
    """(M, 2) pixel centres (x, y) = (j + 0.5, i + 0.5) of the True pixels of an (H, W) mask."""
    i, j = np.nonzero(m)
    return np.stack([j + 0.5, i + 0.5], axis=-1)


def _neighbour_spacing_deg(gt: np.ndarray, m: np.ndarray) -> float:
    """Median angle between the unit vectors ``gt`` (M, 3) of horizontally or vertically
    adjacent True pixels of the (H, W) mask ``m``."""
    k = np.zeros(m.shape + (3,))
    k[m] = gt
    horizontal, vertical = m[:, 1:] & m[:, :-1], m[1:] & m[:-1]
    spacing = np.concatenate([_angles_deg(k[:, 1:][horizontal], k[:, :-1][horizontal]),
                              _angles_deg(k[1:][vertical], k[:-1][vertical])])
    if spacing.size == 0:
        raise ValueError("mask_b has no two adjacent pixels to set visible_angle; pass visible_angle=")
    return float(np.median(spacing))


def dense_correspondence_accuracy(kappa_a, kappa_gt_a, mask_a, kappa_b, kappa_gt_b, mask_b,
                                  threshold: float, visible_angle: float | None = None) -> float:
    """Fraction of pixels of ``a`` whose predicted match in ``b`` is within ``threshold`` pixels.

    For each pixel ``y`` of ``a`` in ``mask_a``:
    - predicted match: the pixel of ``b`` (in ``mask_b``) whose predicted kappa is nearest to
      ``kappa_a[y]``;
    - ground-truth match: the pixel of ``b`` whose ground-truth kappa is nearest to
      ``kappa_gt_a[y]``. Only pixels whose ground-truth match lies within ``visible_angle``
      degrees on the sphere count: the surface point of ``y`` must be visible in ``b`` too.
    The accuracy is the fraction of counted pixels whose two matches are at most
    ``threshold`` pixels apart (Euclidean distance between pixel centres).

    Args:
        kappa_a, kappa_gt_a: (3, H_a, W_a) predicted and ground-truth canonical maps of ``a``.
        mask_a: (1, H_a, W_a) or (H_a, W_a) bool.
        kappa_b, kappa_gt_b: (3, H_b, W_b) maps of ``b``; mask_b: (1, H_b, W_b) or (H_b, W_b).
        threshold: distance in pixels of ``b``, >= 0.
        visible_angle: degrees; None for twice the median angle between the ground-truth
            kappa of adjacent pixels of ``b`` (about two pixels of surface, at any resolution).

    Returns:
        Accuracy in [0, 1]; 1 for a perfect prediction with threshold >= 0.
    """
    threshold = as_positive(threshold, "threshold", allow_zero=True)
    pred_a, gt_a, _ = _pair(kappa_a, kappa_gt_a, mask_a, "kappa_a", "kappa_gt_a", "mask_a", single=True)
    pred_b, gt_b, m_b = _pair(kappa_b, kappa_gt_b, mask_b, "kappa_b", "kappa_gt_b", "mask_b", single=True)
    if visible_angle is None:
        visible_angle = 2.0 * _neighbour_spacing_deg(gt_b, m_b[0])
    visible_angle = as_positive(visible_angle, "visible_angle")

    _, predicted = cKDTree(pred_b).query(pred_a)  # on the unit sphere, nearest chord = nearest angle
    chord, truth = cKDTree(gt_b).query(gt_a)
    counted = np.degrees(2 * np.arcsin(np.clip(chord / 2, 0.0, 1.0))) <= visible_angle
    if not counted.any():
        raise ValueError(f"no pixel of mask_a has a ground-truth match in mask_b within visible_angle="
                         f"{visible_angle:.3g} degrees (the images share no visible surface)")
    centres = _pixel_centres(m_b[0])  # (M_b, 2)
    error = np.linalg.norm(centres[predicted[counted]] - centres[truth[counted]], axis=-1)
    return float((error <= threshold).mean())
