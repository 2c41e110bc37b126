"""Camera models of the synthetic world: orthographic and perspective projection.

Conventions (see ``minic3dm/conventions.md``): camera frame x right, y down, z forward;
pixels (x, y) with the origin at the top-left image corner and pixel centres at
``(j + 0.5, i + 0.5)``; intrinsics ``K = [[f, 0, c_x], [0, f, c_y], [0, 0, 1]]``.

``data_synth`` does not import ``minic3dm``; ``minic3dm.geometry`` has its own projection
functions and the tests check that both agree.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

CAMERA_MODELS = ("orthographic", "perspective")


@dataclass(frozen=True)
class Camera:
    """A camera model and its intrinsics.

    Attributes:
        model: ``"orthographic"`` or ``"perspective"``.
        focal: pixels per canonical unit (orthographic) or per unit of depth (perspective).
        image_size: image height and width in pixels; the principal point is the image centre.
        distance: camera-frame depth ``t_z`` of the object centre (canonical units).
    """

    model: str
    focal: float
    image_size: int
    distance: float

    def __post_init__(self):
        if self.model not in CAMERA_MODELS:
            raise ValueError(f"camera model must be one of {CAMERA_MODELS}, got {self.model!r}.")
        if not self.focal > 0:
            raise ValueError(f"camera focal must be > 0, got {self.focal}.")
        if not self.distance > 0:
            raise ValueError(f"camera distance must be > 0, got {self.distance}.")

    def intrinsics(self, dtype=torch.float32) -> torch.Tensor:
        """Returns K of shape (3, 3) with the principal point at the image centre."""
        c = self.image_size / 2.0
        return torch.tensor([[self.focal, 0.0, c], [0.0, self.focal, c], [0.0, 0.0, 1.0]], dtype=dtype)


def project(points: torch.Tensor, K: torch.Tensor, model: str) -> torch.Tensor:
    """Projects camera-frame points to pixels.

    Args:
        points: (..., N, 3) camera-frame points.
        K: (..., 3, 3) intrinsics, broadcastable against ``points``' leading dimensions.
        model: ``"orthographic"`` (``y = K[:2,:2] X[:2] + K[:2,2]``) or ``"perspective"``
            (``y = (K X)[:2] / (K X)[2]``).

    Returns:
        (..., N, 2) pixel coordinates (x, y).
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., N, 3), got {tuple(points.shape)}.")
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (..., 3, 3), got {tuple(K.shape)}.")
    if model == "orthographic":
        return points[..., :2] @ K[..., :2, :2].transpose(-1, -2) + K[..., None, :2, 2]
    if model == "perspective":
        u = points @ K.transpose(-1, -2)  # (..., N, 3)
        return u[..., :2] / u[..., 2:3]
    raise ValueError(f"model must be one of {CAMERA_MODELS}, got {model!r}.")
