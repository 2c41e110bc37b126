"""Textures on the sphere: albedo as a function of ``kappa`` tinted by a code ``beta`` (Eq. 3).

The paper models the colour of landmark ``kappa`` as ``C(kappa; beta)``. Here a texture is a
function ``(kappa (N, 3), P (N, 3), beta (N, T)) -> (N, 3)`` RGB in [0, 1], where ``P`` is the
design-frame template point of ``kappa`` (handy for painting regions such as windows). Because
it depends on ``kappa`` only (``P`` is itself a function of ``kappa``), the pattern is glued to
the surface: it follows every deformation, articulation and viewpoint.

This module holds the generic pieces; each built-in category composes them in
``data_synth.builtin``.
"""
from __future__ import annotations

import math

import torch

from data_synth.shapes import smoothstep


def hsv_to_rgb(h: torch.Tensor, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """HSV in [0, 1] (tensors of one shape) -> (..., 3) RGB in [0, 1]."""
    k = torch.stack([(5.0 + 6.0 * h) % 6.0, (3.0 + 6.0 * h) % 6.0, (1.0 + 6.0 * h) % 6.0], -1)
    return v[..., None] - (v * s)[..., None] * torch.minimum(k, 4.0 - k).clamp(0.0, 1.0)


def lerp(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Paints ``b`` over ``a`` with coverage ``w`` (...,) in [0, 1]: (..., 3) colours."""
    return a + w[..., None] * (b - a)


def colour(rgb, like: torch.Tensor) -> torch.Tensor:
    """A constant (3,) colour with the dtype and device of ``like``."""
    return torch.as_tensor(rgb, dtype=like.dtype, device=like.device)


def stripes(coordinate: torch.Tensor, frequency: float, sharpness: float = 6.0) -> torch.Tensor:
    """Soft stripes in [0, 1] along a scalar coordinate (``frequency`` stripes per unit)."""
    return torch.sigmoid(sharpness * torch.sin(2.0 * math.pi * frequency * coordinate))


def disc(kappa: torch.Tensor, centre: torch.Tensor, radius_deg: float, edge_deg: float = 1.0) -> torch.Tensor:
    """Soft indicator (...,) of a spherical disc of angular radius ``radius_deg``."""
    angle = torch.rad2deg(torch.acos((kappa @ centre.to(kappa)).clamp(-1.0, 1.0)))
    return smoothstep(angle, radius_deg + edge_deg, radius_deg)


def pattern_texture(kappa: torch.Tensor, P: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """A generic texture for spheres and user meshes: two-tone bands and polar patches.

    ``beta[:, 0]`` picks the hue, ``beta[:, 1]`` the band orientation, ``beta[:, 2]`` the band
    frequency. The bands and the patches make rotations and ``kappa`` visible in images.
    """
    angle = math.pi * beta[:, 1]
    axis = torch.stack([torch.cos(angle), torch.sin(angle), 0.5 * torch.ones_like(angle)], -1)
    band = stripes((kappa * axis).sum(-1), 1.0 + 2.0 * beta[:, 2])
    hue = beta[:, 0]
    base = hsv_to_rgb(hue, 0.65 * torch.ones_like(hue), 0.9 * torch.ones_like(hue))
    second = hsv_to_rgb((hue + 0.5) % 1.0, 0.5 * torch.ones_like(hue), 0.8 * torch.ones_like(hue))
    rgb = lerp(base, second, band)
    front = torch.tensor([0.0, 0.0, -1.0], dtype=kappa.dtype)
    top = torch.tensor([0.0, -1.0, 0.0], dtype=kappa.dtype)
    rgb = lerp(rgb, colour([0.1, 0.1, 0.1], rgb), disc(kappa, front, 15.0, 2.0))
    return lerp(rgb, colour([0.95, 0.95, 0.95], rgb), disc(kappa, top, 20.0, 2.0))
