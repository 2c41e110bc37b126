"""Input validation shared by the metrics: everything becomes a float64 numpy array.

The metrics accept numpy arrays or torch tensors (any device; they are detached and copied to
the CPU) and do their arithmetic in float64 numpy, because scipy's KD-tree needs it and
evaluation should not inherit float32 rounding from the model.
"""
from __future__ import annotations

import math

import numpy as np
import torch


def as_numpy(x, name: str) -> np.ndarray:
    """A numpy view/copy of ``x`` (array, tensor or nested list); raises on non-numeric data."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        x = np.asarray(x)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numpy array or torch tensor, got {type(x).__name__}") from error
    if x.dtype == object or not (np.issubdtype(x.dtype, np.number) or x.dtype == bool):
        raise ValueError(f"{name} must hold numbers, got dtype {x.dtype}")
    return x


def as_float(x, name: str, expected: str, finite: bool = True) -> np.ndarray:
    """``x`` as float64; with ``finite`` any NaN or inf raises."""
    x = as_numpy(x, name).astype(np.float64)
    if finite and not np.isfinite(x).all():
        raise ValueError(f"{name} must be finite (no NaN or inf), shape {expected}")
    return x


def as_points(x, name: str, min_points: int = 1) -> np.ndarray:
    """A finite (N, 3) float64 point cloud with at least ``min_points`` points."""
    x = as_float(x, name, "(N, 3)", finite=False)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {x.shape}")
    if x.shape[0] < min_points:
        raise ValueError(f"{name} must have at least {min_points} point(s), got {x.shape[0]}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return x


def as_mask(x, name: str, shape: tuple) -> np.ndarray:
    """A bool mask of exactly ``shape``: bool, or numbers that are all 0 or 1."""
    x = as_numpy(x, name)
    if x.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {x.shape}")
    if x.dtype != bool:
        if not np.isin(x, (0, 1)).all():
            raise ValueError(f"{name} must be bool (or hold only 0 and 1)")
        x = x.astype(bool)
    return x


def as_positive(x, name: str, allow_zero: bool = False) -> float:
    """A finite float > 0 (or >= 0 with ``allow_zero``)."""
    ok = isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)
    ok = ok and math.isfinite(x) and (x >= 0 if allow_zero else x > 0)
    if not ok:
        raise ValueError(f"{name} must be a finite number {'>=' if allow_zero else '>'} 0, got {x!r}")
    return float(x)


def as_count(x, name: str, minimum: int = 1) -> int:
    """An int >= ``minimum``."""
    if not isinstance(x, (int, np.integer)) or isinstance(x, bool) or x < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {x!r}")
    return int(x)
