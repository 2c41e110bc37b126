"""Random low-rank keypoints: the random-view NR-SFM benchmark.

The simplest world in which non-rigid structure from motion is well posed (Bregler et al.
2000): every frame ``n`` shows a shape from a linear model,

    S_n = S_0 + sum_d alpha_nd B_d,        alpha_nd ~ N(0, 1),

seen by an orthographic camera from a rotation ``R_n`` drawn uniformly over SO(3):

    X_n = R_n S_n   (camera frame),        y_n = X_n[:, :2]   (no noise, no translation).

This is the model C3DPO and the classic factorisation baselines assume, so their errors on
it measure the method and not a model mismatch. There are no pixels here: the 2D keypoints
are in canonical units (an orthographic camera of unit focal length centred on the object).
"""
from __future__ import annotations

import torch


def _uniform_rotations(n: int, generator: torch.Generator) -> torch.Tensor:
    """(n, 3, 3) rotations uniform over SO(3), from uniform unit quaternions.

    A 4D standard normal vector normalised to unit length is uniform on S^3, and the
    quaternion double cover maps the uniform measure on S^3 to the Haar measure on SO(3).
    """
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(n, 3, 3)


def _rms_radius(points: torch.Tensor) -> torch.Tensor:
    """RMS distance of (..., K, 3) points from the origin, shape (...)."""
    return points.pow(2).sum(-1).mean(-1).sqrt()


def random_lowrank_keypoints(
    n_frames: int = 2000,
    n_keypoints: int = 15,
    n_modes: int = 4,
    magnitude: float = 0.3,
    seed: int = 0,
    rigid: bool = False,
) -> dict[str, torch.Tensor]:
    """Samples the random-view low-rank benchmark.

    Construction (all draws from one ``torch.Generator(seed)``):
    - the mean shape ``S_0`` has ``n_keypoints`` i.i.d. standard normal points, centred and
      scaled to unit RMS radius, ``sqrt(mean_k |S_0k|^2) = 1``;
    - each deformation mode ``B_d`` is i.i.d. standard normal, centred (so every ``S_n`` stays
      centred at the origin) and scaled to RMS radius ``magnitude``. This is what "relative
      magnitude" means: since ``alpha_nd ~ N(0, 1)``, the RMS over frames and keypoints of one
      mode's displacement ``alpha_nd B_d`` is ``magnitude`` times the RMS radius of ``S_0``
      (the modes are not orthogonalised, so the total deformation is about
      ``sqrt(n_modes) * magnitude``);
    - ``R_n`` uniform over SO(3); orthographic projection ``y_n = (R_n S_n)[:, :2]``.

    Args:
        n_frames: number of frames N.
        n_keypoints: number of keypoints K (at least 3).
        n_modes: number of deformation modes D (ignored, i.e. 0, when ``rigid``).
        magnitude: relative magnitude of each mode, >= 0.
        seed: seed of the generator; the same seed gives the same data.
        rigid: if True, no deformation (``n_modes = 0``): a rigid shape.

    Returns:
        dict of float32 tensors (``visibility`` bool):
        ``keypoints`` (N, K, 2) orthographic 2D keypoints;
        ``visibility`` (N, K) all True;
        ``keypoints_3d`` (N, K, 3) camera-frame points ``R_n S_n`` (centred, ``t = 0``);
        ``R`` (N, 3, 3) camera rotations;
        ``shape`` (N, K, 3) canonical-frame shapes ``S_n``;
        ``mean_shape`` (K, 3) ``S_0``; ``modes`` (D, K, 3) ``B_d``; ``alpha`` (N, D).
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}.")
    if n_keypoints < 3:
        raise ValueError(f"n_keypoints must be >= 3, got {n_keypoints}.")
    if n_modes < 0:
        raise ValueError(f"n_modes must be >= 0, got {n_modes}.")
    if not magnitude >= 0:
        raise ValueError(f"magnitude must be >= 0, got {magnitude}.")
    if rigid:
        n_modes = 0
    g = torch.Generator().manual_seed(seed)

    mean_shape = torch.randn(n_keypoints, 3, generator=g, dtype=torch.float64)
    mean_shape = mean_shape - mean_shape.mean(0)
    mean_shape = mean_shape / _rms_radius(mean_shape)  # (K, 3), unit RMS radius

    modes = torch.randn(n_modes, n_keypoints, 3, generator=g, dtype=torch.float64)
    modes = modes - modes.mean(1, keepdim=True)
    modes = magnitude * modes / _rms_radius(modes)[:, None, None]  # (D, K, 3)

    alpha = torch.randn(n_frames, n_modes, generator=g, dtype=torch.float64)  # (N, D)
    shape = mean_shape + torch.einsum("nd,dkc->nkc", alpha, modes)  # (N, K, 3)
    R = _uniform_rotations(n_frames, g)  # (N, 3, 3)
    keypoints_3d = shape @ R.transpose(-1, -2)  # (N, K, 3)

    return {
        "keypoints": keypoints_3d[..., :2].float(),
        "visibility": torch.ones(n_frames, n_keypoints, dtype=torch.bool),
        "keypoints_3d": keypoints_3d.float(),
        "R": R.float(),
        "shape": shape.float(),
        "mean_shape": mean_shape.float(),
        "modes": modes.float(),
        "alpha": alpha.float(),
    }
