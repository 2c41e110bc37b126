"""The closed-form translations: orthographic (centring, Eq. 5's min over t) and perspective
(App. C Eq. 17, the least-squares point nearest the pixel rays), and the distance to a ray (Eq. 16)."""
from __future__ import annotations

import math

import torch

from minic3dm.validation import check_float, check_point_weights


def orthographic_translation(X_rot: torch.Tensor, y: torch.Tensor, weights: torch.Tensor, *,
                             check: bool = True) -> torch.Tensor:
    """Closed-form orthographic translation: centring the 2D data (App. C, "Camera models").

    ``argmin_t sum_k w_k |y_k - (X_rot_k[:2] + t[:2])|^2`` gives ``t_xy`` = the weighted mean
    of ``y - X_rot[..., :2]``; depth is unobservable, so ``t_z = 0``.

    Args:
        X_rot: (B, N, 3) rotated points ``R X`` (no translation yet).
        y: (B, N, 2) observed points in metric image-plane units (``unproject_orthographic``).
        weights: (B, N) visibility in [0, 1] (bool is accepted); each sample needs one > 0.
        check: validate the arguments (named errors); False for callers that vouch for them
            (``geometry``'s module docstring).

    Returns:
        (B, 3) translations with ``t[:, 2] = 0``.
    """
    if check:
        _check_points_and(X_rot, y, "y", 2)
    w = check_point_weights(weights, *X_rot.shape[:2], X_rot) if check else weights.to(X_rot.dtype)
    t_xy = (w[..., None] * (y - X_rot[..., :2])).sum(1) / w.sum(1, keepdim=True)  # (B, 2)
    return torch.cat([t_xy, torch.zeros_like(t_xy[:, :1])], dim=-1)


def perspective_translation(X_rot: torch.Tensor, rays: torch.Tensor, weights: torch.Tensor,
                            damping: float = 1e-6, *, check: bool = True,
                            normal: torch.Tensor | None = None) -> torch.Tensor:
    """App. C Eq. (17) with visibility weights: the translation minimising the ray loss (16).

    ``t* = [sum_k w_k (I - Gamma_k)]^-1 [sum_k w_k (Gamma_k - I) X_rot_k]``, Gamma_k = r_k r_k^T.

    Guard: the 3x3 matrix ``A = sum_k w_k (I - Gamma_k)`` is singular exactly when all visible
    rays are parallel (in particular with one visible point: depth along the ray is free). We
    solve ``(A + lambda I) t = b`` with ``lambda = damping * sum_k w_k`` (Tikhonov towards 0),
    which picks the smallest ``t`` in that case and biases a well-posed solution by only
    about ``damping / lambda_min(A / sum w)`` relatively; pass ``damping=0`` for Eq. (17)
    exactly. A sample with no visible point raises ValueError.

    Args:
        X_rot: (B, N, 3) rotated points ``R X`` (no translation yet).
        rays: (B, N, 3) unit rays through the observed pixels (``pixel_rays``).
        weights: (B, N) visibility in [0, 1] (bool is accepted); each sample needs one > 0.
        damping: relative Tikhonov weight, >= 0.
        check: validate the arguments (named errors); False for callers that vouch for them
            (``geometry``'s module docstring).
        normal: the (B, 3, 3) matrix ``perspective_normal_matrix(rays, weights, damping)``, for a
            caller that solves for many shapes on the same rays (None: computed here).

    Returns:
        (B, 3) translations t such that ``X_rot + t`` lies closest to the rays.
    """
    if check:
        _check_points_and(X_rot, rays, "rays", 3)
        if not (isinstance(damping, (int, float)) and damping >= 0 and math.isfinite(damping)):
            raise ValueError(f"damping must be a finite float >= 0, got {damping!r}")
    w = check_point_weights(weights, *X_rot.shape[:2], X_rot) if check else weights.to(X_rot.dtype)
    if normal is None:
        normal = perspective_normal_matrix(rays, w, damping)
    b = -(w[..., None] * ray_distance(X_rot, rays, check=False)).sum(1)  # (Gamma_k - I) X_k = -(ray residual)
    return torch.linalg.solve(normal, b)


def perspective_normal_matrix(rays: torch.Tensor, weights: torch.Tensor, damping: float = 1e-6) -> torch.Tensor:
    """The left side of Eq. (17), damped: ``sum_k w_k (I - Gamma_k) + lambda I`` (``perspective_translation``).

    It depends on the rays alone, not on the shape: C3DPO's refinement computes it once per frame.

    Args:
        rays: (B, N, 3) unit rays; weights: (B, N) float visibility; damping: as ``perspective_translation``.

    Returns:
        (B, 3, 3).
    """
    eye = torch.eye(3, dtype=rays.dtype, device=rays.device)
    I_minus_Gamma = eye - rays[..., :, None] * rays[..., None, :]  # (B, N, 3, 3)
    A = (weights[..., None, None] * I_minus_Gamma).sum(1)  # (B, 3, 3)
    lam = damping * weights.sum(1)  # (B,)
    return A + lam[:, None, None] * eye


def ray_distance(X_cam: torch.Tensor, rays: torch.Tensor, *, check: bool = True) -> torch.Tensor:
    """The residual of the ray-projection loss, App. C Eq. (16): ``X - (r^T X) r``.

    Args:
        X_cam: (..., N, 3) camera-frame points ``R X + t``.
        rays: (..., N, 3) unit rays, broadcastable against X_cam.
        check: validate the arguments (named errors); False for callers that vouch for them
            (``geometry``'s module docstring).

    Returns:
        (..., N, 3) the component of X_cam orthogonal to its ray (feed it to pseudo_huber).
    """
    if check:
        check_float(X_cam, "X_cam", (..., 3), "(..., N, 3)")
        check_float(rays, "rays", (..., 3), "(..., N, 3)")
    return X_cam - (rays * X_cam).sum(-1, keepdim=True) * rays


def _check_points_and(X_rot: torch.Tensor, observed: torch.Tensor, name: str, C: int) -> None:
    """Named errors unless X_rot is (B, N, 3) and ``observed`` (called ``name``) is (B, N, C)."""
    check_float(X_rot, "X_rot", (None, None, 3), "(B, N, 3)")
    B, N, _ = X_rot.shape
    expected = f"(B, N, {C}) = ({B}, {N}, {C})"
    check_float(observed, name, (None, N, C), expected)
    if observed.shape[0] != B:
        raise ValueError(f"{name} must have shape {expected}, got {tuple(observed.shape)}")
