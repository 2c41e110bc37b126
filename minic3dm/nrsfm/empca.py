"""Non-rigid SFM as probabilistic PCA: EM-PPCA (Torresani, Hertzmann and Bregler, PAMI 2008).

Why this method. Its generative model is exactly the low-rank model C3DPO later learns,
with a Gaussian prior on the coefficients, and because the likelihood is a product over
observed points, missing keypoints are handled natively: an invisible point simply drops out
of the sums below. Factorisation methods such as Dai et al. (2012) need a complete
measurement matrix, and our keypoints are often occluded.

Model (orthographic, unit scale, frame n, keypoint k):

    y_nk = R_n (B_k0 + sum_d B_kd z_nd) + t_n + eps,    z_n ~ N(0, I_D),  eps ~ N(0, s2 I_2),

with ``R_n`` the first two rows of a rotation, ``B_k`` (3, D + 1) the mean shape and the D
basis shapes at keypoint k, and ``t_n`` (2,) a translation. EM alternates:

- E-step: the posterior of ``z_n`` is Gaussian, ``N(mu_n, Sigma_n)`` with
  ``Sigma_n = (I + sum_k M_nk^T M_nk / s2)^-1``, ``M_nk = R_n B_k[:, 1:]``, and
  ``mu_n = Sigma_n sum_k M_nk^T (y_nk - t_n - R_n B_k0) / s2`` (sums over visible k).
- M-step, each step lowering the expected negative log-likelihood given the posterior:
  the shape basis ``B`` (a linear least-squares problem per keypoint), the rotations (a
  quadratic on the Stiefel manifold, lowered by a majorise-minimise Procrustes step), the
  translations (weighted means) and the noise variance ``s2``.

Initialisation: a rigid Tomasi-Kanade fit (missing points imputed by iterated rank-3 SVD)
gives ``R_n``, ``t_n`` and the mean shape; the basis starts as small random shapes drawn
from ``seed``, and the noise variance as the rigid fit's residual.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .factorization import (
    FactorizationResult,
    complete_rotations,
    fit_rigid_factorization,
    validate_keypoints,
)


@dataclass
class EMPPCAResult(FactorizationResult):
    """``FactorizationResult`` plus the EM quantities.

    Attributes:
        alpha: (N, D) posterior means ``mu_n`` of the coefficients.
        noise_variance: the fitted ``s2`` (squared input units).
        history: negative log-likelihood per keypoint coordinate after each iteration
            (a float per iteration; it decreases, as EM guarantees).
    """

    noise_variance: float = 0.0
    history: list[float] = field(default_factory=list)


def impute_rank3(y: torch.Tensor, w: torch.Tensor, n_iter: int = 50) -> torch.Tensor:
    """Fills missing keypoints with the best rank-3 (rigid) reconstruction, by iterated SVD.

    Args:
        y: (N, K, 2) keypoints, w: (N, K) weights (0 = missing).

    Returns:
        (N, K, 2) keypoints with visible entries unchanged.
    """
    visible = (w > 0)[..., None]
    counts = w.gt(0).sum(1, keepdim=True).clamp_min(1)[..., None]
    filled = torch.where(visible, y, (y * visible).sum(1, keepdim=True) / counts)
    if visible.all():
        return filled
    N, K, _ = y.shape
    for _ in range(n_iter):
        centre = filled.mean(1, keepdim=True)
        W = (filled - centre).transpose(1, 2).reshape(2 * N, K)
        U, sigma, Vh = torch.linalg.svd(W, full_matrices=False)
        low_rank = (U[:, :3] * sigma[:3]) @ Vh[:3]
        filled = torch.where(visible, y, low_rank.reshape(N, 2, K).transpose(1, 2) + centre)
    return filled


def _expected_products(mu: torch.Tensor, Sigma: torch.Tensor):
    """E[z_hat] (N, D+1) and E[z_hat z_hat^T] (N, D+1, D+1) for ``z_hat = [1; z]``."""
    z_hat = torch.cat([torch.ones_like(mu[:, :1]), mu], dim=1)
    zz = z_hat[:, :, None] * z_hat[:, None, :]
    zz[:, 1:, 1:] += Sigma
    return z_hat, zz


def _e_step(y, w, R2, t, B, s2):
    """Posterior of z_n; returns ``mu`` (N, D), ``Sigma`` (N, D, D) and the negative
    log-likelihood summed over visible coordinates."""
    D = B.shape[-1] - 1
    r = y - t[:, None] - torch.einsum("nij,kj->nki", R2, B[..., 0])  # (N, K, 2)
    M = torch.einsum("nij,kjd->nkid", R2, B[..., 1:])  # (N, K, 2, D)
    eye = torch.eye(D, dtype=y.dtype, device=y.device)
    precision = eye + torch.einsum("nk,nkid,nkie->nde", w, M, M) / s2  # (N, D, D)
    b = torch.einsum("nk,nkid,nki->nd", w, M, r) / s2  # (N, D)
    chol = torch.linalg.cholesky(precision)
    mu = torch.cholesky_solve(b[..., None], chol)[..., 0]
    Sigma = torch.cholesky_inverse(chol)
    # Marginal likelihood via Woodbury: r^T C^-1 r = |r|^2/s2 - b^T P^-1 b, and
    # log det C = n_obs log s2 + log det P, with C = s2 I + M M^T over the visible rows.
    n_obs = 2 * w.sum()
    quadratic = (w[..., None] * r.pow(2)).sum() / s2 - (b * mu).sum()
    log_det = n_obs * math.log(s2) + 2 * torch.diagonal(chol, dim1=-2, dim2=-1).log().sum()
    nll = 0.5 * (quadratic + log_det + n_obs * math.log(2 * math.pi))
    return mu, Sigma, nll.item() / n_obs.item()


def _update_basis(y, w, R2, t, z_hat, zz):
    """Least-squares ``B_k`` (3, D+1) for every keypoint, given the posterior moments."""
    K, D1 = y.shape[1], z_hat.shape[1]
    RtR = R2.transpose(1, 2) @ R2  # (N, 3, 3)
    G = torch.einsum("nk,nab,ncd->kacbd", w, RtR, zz).reshape(K, 3 * D1, 3 * D1)
    rhs = torch.einsum("nk,nia,nki,nc->kac", w, R2, y - t[:, None], z_hat).reshape(K, 3 * D1)
    # A tiny ridge keeps the solve defined for a keypoint seen in too few frames.
    ridge = 1e-9 * torch.diagonal(G, dim1=-2, dim2=-1).mean(-1)[:, None, None]
    G = G + ridge * torch.eye(3 * D1, dtype=y.dtype, device=y.device)
    return torch.linalg.solve(G, rhs).reshape(K, 3, D1)


def _update_rotations(y, w, R2, t, B, z_hat, zz):
    """One majorise-minimise step on ``f(R) = tr(R A R^T) - 2 tr(R C)`` over orthonormal rows.

    ``A = sum_k w B_k E[zz^T] B_k^T`` (3, 3) and ``C = sum_k w B_k E[z] (y - t)^T`` (3, 2).
    Since ``f`` is a quadratic with curvature at most ``lambda_max(A)``, the minimiser of its
    majoriser is the Procrustes solution ``polar(R (lambda I - A) + C^T)``: the step can only
    lower ``f`` (one step per iteration suffices for a generalised EM, and converged as
    fast as five in our measurements).
    """
    A = torch.einsum("nk,kad,nde,kbe->nab", w, B, zz, B)  # (N, 3, 3)
    C = torch.einsum("nk,kad,nd,nki->nai", w, B, z_hat, y - t[:, None])  # (N, 3, 2)
    lam = torch.linalg.eigvalsh(A)[:, -1:, None]  # (N, 1, 1)
    eye = torch.eye(3, dtype=y.dtype, device=y.device)
    return complete_rotations(R2 @ (lam * eye - A) + C.transpose(1, 2))[:, :2]


def _update_translation_and_noise(y, w, R2, B, z_hat, zz):
    """Weighted-mean translations (N, 2) and the expected squared residual per coordinate."""
    mean_fit = torch.einsum("nij,kjd,nd->nki", R2, B, z_hat)  # (N, K, 2) = R B E[z_hat]
    t = (w[..., None] * (y - mean_fit)).sum(1) / w.sum(1, keepdim=True)
    r = y - t[:, None]
    # E|r - R B z_hat|^2 = |r|^2 - 2 r^T R B E[z_hat] + tr(R B E[zz^T] B^T R^T)
    RB = torch.einsum("nij,kjd->nkid", R2, B)  # (N, K, 2, D+1)
    second = torch.einsum("nkid,nde,nkie->nk", RB, zz, RB)
    expected = r.pow(2).sum(-1) - 2 * (r * mean_fit).sum(-1) + second  # (N, K)
    s2 = (w * expected).sum() / (2 * w.sum())
    return t, s2


def fit_empca(
    keypoints: torch.Tensor,
    visibility: torch.Tensor | None,
    n_basis: int,
    n_iter: int = 100,
    seed: int = 0,
) -> EMPPCAResult:
    """Fits the EM-PPCA non-rigid model to orthographic keypoints with missing points.

    Args:
        keypoints: (N, K, 2) orthographic 2D keypoints (any image-plane units).
        visibility: (N, K) bool or weights in [0, 1] (0 = missing), or None (all visible).
            Every frame needs at least 2 visible keypoints.
        n_basis: number D >= 1 of deformation basis shapes.
        n_iter: number of EM iterations.
        seed: seed of the random initial basis; the same seed gives the same result.

    Returns:
        ``EMPPCAResult``: ``keypoints_3d`` (N, K, 3) camera frame, including the invisible
        keypoints, ``R`` (N, 3, 3), ``t`` (N, 3) with ``t_z = 0``, ``basis`` (D + 1, K, 3),
        ``alpha`` (N, D). As for the rigid factorisation, the result is determined up to a
        global rotation of the canonical frame and one global depth flip.
    """
    y, w = validate_keypoints(keypoints, visibility)
    if n_basis < 1:
        raise ValueError(f"n_basis must be >= 1, got {n_basis}.")
    if n_iter < 1:
        raise ValueError(f"n_iter must be >= 1, got {n_iter}.")
    if (w.gt(0).sum(1) < 2).any():
        raise ValueError("visibility: every frame needs at least 2 visible keypoints.")
    K = y.shape[1]

    rigid = fit_rigid_factorization(impute_rank3(y, w))
    R2, t = rigid.R[:, :2], rigid.t[:, :2]
    scale = rigid.basis[0].pow(2).sum(-1).mean().sqrt()
    g = torch.Generator().manual_seed(seed)
    V = 0.1 * scale * torch.randn(K, 3, n_basis, generator=g, dtype=torch.float64) / math.sqrt(n_basis)
    B = torch.cat([rigid.basis[0][..., None], V.to(y.device)], dim=-1)  # (K, 3, D+1)
    residual = y - rigid.keypoints_3d[..., :2]
    s2 = (w * residual.pow(2).sum(-1)).sum() / (2 * w.sum())
    floor = 1e-10 * scale**2  # noise-free data would drive s2 to 0 and the precision to inf
    s2 = s2.clamp_min(floor)

    history = []
    for _ in range(n_iter):
        mu, Sigma, nll = _e_step(y, w, R2, t, B, s2.item())
        history.append(nll)
        z_hat, zz = _expected_products(mu, Sigma)
        B = _update_basis(y, w, R2, t, z_hat, zz)
        R2 = _update_rotations(y, w, R2, t, B, z_hat, zz)
        t, s2 = _update_translation_and_noise(y, w, R2, B, z_hat, zz)
        s2 = s2.clamp_min(floor)

    mu, _, nll = _e_step(y, w, R2, t, B, s2.item())
    history.append(nll)
    R = complete_rotations(R2)
    t3 = torch.cat([t, torch.zeros_like(t[:, :1])], dim=1)
    shapes = B[..., 0] + torch.einsum("kjd,nd->nkj", B[..., 1:], mu)  # (N, K, 3)
    keypoints_3d = shapes @ R.transpose(1, 2) + t3[:, None]
    dtype = keypoints.dtype
    return EMPPCAResult(
        keypoints_3d=keypoints_3d.to(dtype),
        R=R.to(dtype),
        t=t3.to(dtype),
        basis=B.permute(2, 0, 1).to(dtype),
        alpha=mu.to(dtype),
        noise_variance=s2.item(),
        history=history,
    )
