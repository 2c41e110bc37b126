"""Viewpoints: where the camera looks from, as a distribution over azimuth, elevation and roll.

A sample's rotation is ``R = R_z(roll) R_x(elevation) R_y(azimuth)`` (``X_cam = R X + t``,
``minic3dm/conventions.md``). Datasets like CUB are dominated by side views; a non-uniform
azimuth density reproduces that bias, and ``Viewpoint.azimuth_pdf`` reports the propensity
that the inverse-propensity sampling of the paper (App. B) corrects for.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch


def view_rotation(azimuth: torch.Tensor, elevation: torch.Tensor, roll: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation ``R = R_z(roll) R_x(elevation) R_y(azimuth)`` from angles in radians.

    ``azimuth`` turns the object about its vertical axis (``R = I`` shows its front);
    ``elevation > 0`` tilts its top towards the camera (the camera looks down on it); ``roll``
    turns the image about the viewing axis.
    """
    def about(axis: int, a: torch.Tensor) -> torch.Tensor:
        c, s = torch.cos(a), torch.sin(a)
        R = torch.zeros(a.shape + (3, 3), dtype=a.dtype)
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        R[..., axis, axis] = 1.0
        R[..., i, i], R[..., i, j], R[..., j, i], R[..., j, j] = c, -s, s, c
        return R
    azimuth, elevation, roll = (torch.as_tensor(a, dtype=torch.float64) for a in (azimuth, elevation, roll))
    return about(2, roll) @ about(0, elevation) @ about(1, azimuth)


@dataclass(frozen=True)
class Viewpoint:
    """Ranges (degrees) of azimuth, elevation and roll; optionally a non-uniform azimuth density.

    Attributes:
        azimuth, elevation, roll: (low, high) in degrees, sampled uniformly (low == high: fixed).
        azimuth_density: optional unnormalised density of the azimuth (radians tensor ->
            tensor >= 0); e.g. more side views than front views.
    """

    azimuth: tuple[float, float] = (-180.0, 180.0)
    elevation: tuple[float, float] = (0.0, 0.0)
    roll: tuple[float, float] = (0.0, 0.0)
    azimuth_density: Callable[[torch.Tensor], torch.Tensor] | None = None

    def azimuth_pdf(self, azimuth: torch.Tensor) -> torch.Tensor:
        """Normalised density (per radian) of the azimuth: the propensity of a viewpoint."""
        lo, hi = (math.radians(a) for a in self.azimuth)
        inside = (azimuth >= lo) & (azimuth <= hi)
        if self.azimuth_density is None:
            return inside / max(hi - lo, 1e-12)
        grid = torch.linspace(lo, hi, 3601, dtype=torch.float64)
        Z = torch.trapezoid(self.azimuth_density(grid), grid)
        return inside * self.azimuth_density(azimuth) / Z

    def sample(self, rng: np.random.Generator) -> tuple[float, float, float]:
        """One (azimuth, elevation, roll) in radians."""
        lo, hi = (math.radians(a) for a in self.azimuth)
        if self.azimuth_density is None or lo == hi:
            azimuth = rng.uniform(lo, hi)
        else:  # inverse CDF on a fine grid
            grid = torch.linspace(lo, hi, 3601, dtype=torch.float64)
            p = self.azimuth_density(grid).numpy()
            cdf = np.concatenate([[0.0], np.cumsum(0.5 * (p[1:] + p[:-1]))])
            azimuth = float(np.interp(rng.uniform(0.0, cdf[-1]), cdf, grid.numpy()))
        elevation, roll = (math.radians(rng.uniform(*r)) for r in (self.elevation, self.roll))
        return azimuth, elevation, roll
