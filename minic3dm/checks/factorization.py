"""Checkers for notebook 02: rigid factorisation (Tomasi-Kanade) and Procrustes alignment.

Neither exercise has a library function of student size, so the signatures are fixed here:

- ``rigid_factorization(W) -> (M, S)``: W (2F, P) is the centred measurement matrix of F
  orthographic views of P points, rows ``2f`` and ``2f + 1`` holding frame f's x and y (the
  layout of ``minic3dm.nrsfm.factorization``). It returns the motion M (2F, 3), whose row
  pairs ``M[2f:2f+2]`` are orthonormal (the metric constraints), and the shape S (3, P) with
  ``M S ~ W``. The answer is unique up to the gauge ``M O, O^T S`` with O orthogonal, so the
  checker tests properties and compares S with the library's shape after the best orthogonal
  alignment, never entry by entry.
- ``procrustes(X, Y) -> (R, t)``: X, Y (N, 3) corresponding points; R (3, 3) a proper
  rotation (det +1) and t (3,) minimising ``sum_k |Y_k - (R X_k + t)|^2``. A third returned
  value (a scale) is ignored, and a function written for the batched library signature
  ``geometry.procrustes(X (B, N, 3), Y (B, N, 3))`` is accepted too.
"""
from __future__ import annotations

import torch

from minic3dm import geometry
from minic3dm.checks._harness import CheckFailed, as_tensor, call, compare, require
from minic3dm.nrsfm import fit_rigid_factorization


def _views(F: int, P: int, g: torch.Generator, noise: float):
    """Centred W (2F, P) of a random rigid shape, and the library's shape S (3, P) for it."""
    S_true = torch.randn(3, P, generator=g) * torch.tensor([[1.0], [0.7], [0.4]])
    S_true = S_true - S_true.mean(1, keepdim=True)
    R = geometry.random_rotations(F, g)
    W = (R[:, :2] @ S_true).reshape(2 * F, P) + noise * torch.randn(2 * F, P, generator=g)
    W = W - W.mean(1, keepdim=True)
    keypoints = W.reshape(F, 2, P).transpose(1, 2)  # (F, P, 2), the library's input layout
    S_lib = fit_rigid_factorization(keypoints).basis[0].T  # (3, P)
    return W, S_lib


def _gauge_error(S: torch.Tensor, S_ref: torch.Tensor) -> float:
    """RMS of S - O S_ref over RMS of S_ref, O the best orthogonal matrix (reflection allowed)."""
    X, Y = S_ref.T[None].double(), S.T[None].double()
    R, t, _ = geometry.procrustes(X, Y, allow_reflection=True)
    aligned = X @ R.transpose(1, 2) + t[:, None]
    return float((aligned - Y).norm() / X.norm())


def check_rigid_factorization(fn) -> str:
    """``rigid_factorization(W) -> (M (2F, 3), S (3, P))``, see the module docstring.

    Cases: 8 noise-free views of 12 points; 3 views (the fewest the metric upgrade needs in
    practice); 10 views with 1% noise. Checked: shapes; ``|M S - W| / |W|`` (noise-free: below
    1e-4, float32 SVD rounding is ~1e-6; noisy: within 5% of the library's rank-3 residual);
    the metric constraints ``M_f M_f^T = I`` per frame (noise-free: 1e-3; noisy: 0.05, as
    noise of 1% perturbs the least-squares upgrade by a few %); S against the library's shape
    up to an orthogonal gauge (noise-free: 1e-3; noisy: 0.05 relative RMS).
    """
    g = torch.Generator().manual_seed(10)
    cases = [("8 noise-free views of 12 points", 8, 12, 0.0, 1e-4, 1e-3),
             ("3 noise-free views of 10 points", 3, 10, 0.0, 1e-4, 1e-3),
             ("10 views of 15 points with 1% noise", 10, 15, 0.01, None, 0.05)]
    for case, F, P, noise, repro_tol, tol in cases:
        W, S_lib = _views(F, P, g, noise)
        got = call(fn, case, W)
        if not isinstance(got, (tuple, list)) or len(got) != 2:
            raise CheckFailed(f"on {case}: return the pair (M, S), got {type(got).__name__}")
        M = as_tensor(got[0], case, (2 * F, 3), "M")
        S = as_tensor(got[1], case, (3, P), "S")
        Wd = W.double()
        repro = float((M @ S - Wd).norm() / Wd.norm())
        if repro_tol is None:
            U, sigma, Vh = torch.linalg.svd(Wd)
            repro_tol = 1.05 * float(sigma[3:].norm() / sigma.norm()) + 1e-4
        pairs = M.reshape(F, 2, 3)
        metric = float((pairs @ pairs.transpose(1, 2) - torch.eye(2, dtype=M.dtype)).abs().max())
        blocks = torch.stack([M[:F], M[F:]], 1)  # rows (f, F + f): the [all x; all y] layout
        block_metric = float((blocks @ blocks.transpose(1, 2) - torch.eye(2, dtype=M.dtype)).abs().max())
        if repro > repro_tol:
            hint = ("M and S should be U_3 sqrt(Sigma_3) Q and Q^-1 sqrt(Sigma_3) V_3^T: keep the 3 largest singular "
                    "values and put them (split as square roots) into M and S")
            raise CheckFailed(f"on {case}: M S does not reproduce W, |M S - W| / |W| = {repro:.3g} "
                              f"(expected <= {repro_tol:.3g}). Likely cause: {hint}")
        if metric > tol:
            if block_metric <= tol:
                hint = "rows paired as (f, F + f); frame f's x and y are rows 2f and 2f + 1 of W"
            else:
                hint = ("the metric upgrade is missing or wrong: find L = Q Q^T from a^T L a = 1, b^T L b = 1, "
                        "a^T L b = 0 for each frame's rows a, b of M_hat, then M = M_hat Q, S = Q^-1 S_hat")
            raise CheckFailed(f"on {case}: the row pairs of M are not orthonormal, max |M_f M_f^T - I| = "
                              f"{metric:.3g} (expected <= {tol:g}). Likely cause: {hint}")
        error = _gauge_error(S, S_lib)
        require(error <= tol, f"on {case}: S differs from the library's shape beyond a rotation/reflection, "
                              f"relative RMS {error:.3g} (expected <= {tol:g}); is M S = W with orthonormal "
                              "row pairs?")
    return "3 cases: 8 and 3 noise-free views, 10 noisy views; M S = W, metric constraints, shape up to gauge"


def _call_procrustes(fn, case: str, X: torch.Tensor, Y: torch.Tensor):
    """(R (3, 3), t (3,)) from the student's function, unbatched or with the batched signature."""
    try:
        got = call(fn, case, X, Y)
        batched = False
    except CheckFailed as unbatched_error:
        try:
            got = call(fn, case, X[None], Y[None])
            batched = True
        except CheckFailed:
            raise unbatched_error from None
    if not isinstance(got, (tuple, list)) or len(got) not in (2, 3):
        raise CheckFailed(f"on {case}: return (R, t), got {type(got).__name__}")
    R, t = got[0], got[1]
    if batched:
        R, t = as_tensor(R, case, (1, 3, 3), "R")[0], as_tensor(t, case, (1, 3), "t")[0]
    return as_tensor(R, case, (3, 3), "R"), as_tensor(t, case, (3,), "t")


def check_procrustes(fn) -> str:
    """``procrustes(X, Y) -> (R, t)``, see the module docstring; compared with
    ``geometry.procrustes`` in float64.

    Cases: an exact rigid motion; 1% noise; a mirrored target (the best orthogonal matrix is a
    reflection, the answer must still have det +1); planar points (a zero singular value);
    three points. Tolerance 1e-5 on R and t (float64 SVD on well-separated singular values).
    """
    g = torch.Generator().manual_seed(11)
    R_true = geometry.random_rotations(1, g, dtype=torch.float64)[0]
    t_true = torch.randn(3, generator=g, dtype=torch.float64)
    X = torch.randn(20, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 0.8, 0.5], dtype=torch.float64)
    planar = X * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    cases = [("an exact rigid motion of 20 points", X, X @ R_true.T + t_true),
             ("20 points with 1% noise", X, X @ R_true.T + t_true + 0.01 * torch.randn(20, 3, generator=g,
                                                                                      dtype=torch.float64)),
             ("a mirrored target (best orthogonal fit is a reflection)", X, X @ (R_true @ mirror).T + t_true),
             ("planar points (z = 0)", planar, planar @ R_true.T + t_true),
             ("three points", X[:3], X[:3] @ R_true.T + t_true)]
    for case, A, B in cases:
        R_lib, t_lib, _ = geometry.procrustes(A[None], B[None])
        R_lib, t_lib = R_lib[0], t_lib[0]
        R, t = _call_procrustes(fn, case, A, B)
        Ac, Bc = A - A.mean(0), B - B.mean(0)
        U, _, Vh = torch.linalg.svd(Bc.T @ Ac)
        mistakes = [
            ("det R = -1: without the correction D = diag(1, 1, sign det(U V^T)) the SVD can return a "
             "reflection", lambda: U @ Vh),
            ("R is transposed: with Sigma = sum_k (Y_k - mean Y)(X_k - mean X)^T = U S V^T, R = U D V^T",
             lambda: R_lib.T),
            ("the points were not centred before the SVD", lambda: _uncentred_rotation(A, B)),
        ]
        compare(R, R_lib, case, atol=1e-5, what="R", mistakes=mistakes)
        compare(t, t_lib, case, atol=1e-5, what="t", mistakes=[
            ("mean(X) not rotated: t = mean(Y) - R mean(X)", lambda: B.mean(0) - A.mean(0)),
            ("wrong sign: t = mean(Y) - R mean(X)", lambda: -t_lib)])
    return "5 cases: exact, noisy, mirrored target, planar points, three points"


def _uncentred_rotation(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """The rotation from the SVD of B^T A without centring (a typical mistake)."""
    U, _, Vh = torch.linalg.svd(B.T @ A)
    d = torch.sign(torch.linalg.det(U @ Vh))
    return U @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ Vh
