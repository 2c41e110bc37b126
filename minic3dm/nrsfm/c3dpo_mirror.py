"""Handedness in ``fit_c3dpo``: a fit and its mirror image (depth negated) explain the keypoints alike.

An orthographic camera cannot tell a shape from its mirror image ``Z X`` (``Z = diag(1, 1, -1)``),
a weak perspective hardly can; ``fit_c3dpo`` mirrors a fit whose hidden keypoints lie in front of
its visible ones (``C3DPOConfig.hidden_behind``) and starts perspective fits from both
(``C3DPOConfig.mirror_start``). These are the two maps and the test.
"""
from __future__ import annotations

import torch

from .c3dpo_net import C3DPOModel
from .c3dpo_views import Views


def mirror_depth(X: torch.Tensor) -> torch.Tensor:
    """``Z X`` with ``Z = diag(1, 1, -1)`` for points X (..., 3): the mirror image, depth negated."""
    return X * torch.tensor([1.0, 1.0, -1.0], dtype=X.dtype, device=X.device)


def mirror_rotations(R: torch.Tensor) -> torch.Tensor:
    """``Z R Z`` for R (..., 3, 3): the rotation that shows the mirrored shape ``Z X`` as the
    mirror image ``Z (R X)`` of the original view (``mirror_depth``)."""
    Z = torch.tensor([1.0, 1.0, -1.0], dtype=R.dtype, device=R.device)
    return R * Z[:, None] * Z  # row i and column j scaled by Z_i Z_j


@torch.no_grad()
def hidden_in_front(model: C3DPOModel, views: Views, alpha: torch.Tensor, R: torch.Tensor) -> bool:
    """True if, averaged over the frames with both kinds, the hidden keypoints of the fit are
    nearer the camera (smaller camera-frame z) than the visible ones."""
    z = (model.basis(alpha) @ R.transpose(1, 2))[..., 2]  # (N, K) camera-frame depth, normalised units
    visible, hidden = views.w, 1 - views.w
    both = (visible.sum(1) > 0) & (hidden.sum(1) > 0)
    if not both.any():
        return False
    gap = (z * hidden).sum(1) / hidden.sum(1).clamp(min=1e-8) - (z * visible).sum(1) / visible.sum(1).clamp(min=1e-8)
    return bool(gap[both].mean() < 0)
