"""Detector-like corruption of clean renders: what real keypoint and mask detectors deliver.

C3DM trains on keypoints and masks from detectors (HRNet, Mask R-CNN; paper App. E), not on
perfect annotations. These pure functions degrade one clean sample, each with its own
``numpy`` Generator, and are all switched off at 0.
"""
from __future__ import annotations

import numpy as np


def corrupt_keypoints(keypoints: np.ndarray, visibility: np.ndarray, rng: np.random.Generator,
                      noise: float, dropout: float) -> tuple[np.ndarray, np.ndarray]:
    """Adds N(0, noise^2) pixel noise to (K, 2) keypoints and drops visible ones with prob. ``dropout``."""
    keypoints, visibility = keypoints.copy(), visibility.copy()
    if noise > 0:
        keypoints += (noise * rng.standard_normal(keypoints.shape)).astype(keypoints.dtype)
    if dropout > 0:
        visibility &= rng.uniform(size=visibility.shape) >= dropout
    return keypoints, visibility


def corrupt_mask(mask: np.ndarray, rng: np.random.Generator, max_radius: int) -> np.ndarray:
    """Dilates (radius > 0) or erodes (radius < 0) an (H, W) bool mask by a random radius in
    ``[-max_radius, max_radius]`` pixels, with a square structuring element."""
    if max_radius == 0:
        return mask.copy()
    radius = int(rng.integers(-max_radius, max_radius + 1))
    grown = ~mask if radius < 0 else mask  # erosion is the dilation of the complement
    out = grown.copy()
    H, W = mask.shape
    padded = np.pad(grown, abs(radius))
    for di in range(2 * abs(radius) + 1):
        for dj in range(2 * abs(radius) + 1):
            out |= padded[di:di + H, dj:dj + W]
    return ~out if radius < 0 else out


def clutter_background(background: np.ndarray, rng: np.random.Generator, n_shapes: int) -> np.ndarray:
    """Paints ``n_shapes`` random elliptical blobs and striped patches over a (3, H, W) background."""
    out = background.copy()
    _, H, W = out.shape
    y, x = np.mgrid[0:H, 0:W] + 0.5
    for _ in range(n_shapes):
        cx, cy = rng.uniform(0, W), rng.uniform(0, H)
        a, b = rng.uniform(0.05, 0.3, 2) * W
        theta = rng.uniform(0, np.pi)
        u = (x - cx) * np.cos(theta) + (y - cy) * np.sin(theta)
        v = -(x - cx) * np.sin(theta) + (y - cy) * np.cos(theta)
        region = (u / a) ** 2 + (v / b) ** 2 <= 1.0
        if rng.uniform() < 0.5:  # a stripe patch rather than a plain blob
            region &= np.sin(2 * np.pi * u / rng.uniform(2.0, 8.0)) > 0
        out[:, region] = rng.uniform(0.0, 1.0, (3, 1))
    return out
