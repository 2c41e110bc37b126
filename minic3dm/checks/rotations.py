"""Checkers for notebooks 03 and 04: pseudo-Huber, the 6D rotation and Eq. (1) (d_eps, Eq. 18, is part of
the prior-loss checker, ``c3dm_losses``).

These functions are elementwise or tiny linear algebra, so the checks run in float64 where a
numerically naive but correct formula (e.g. the paper's ``eps (sqrt(1 + (|z|/eps)^2) - 1)``)
would lose digits in float32: tolerances are then ~1e-6 relative, far below any mistake.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from minic3dm import geometry
from minic3dm.checks._harness import CheckFailed, call, compare, require_parameters
from minic3dm.nets import deform

f64 = torch.float64


def _naive_huber(z: torch.Tensor, eps: float, dim: int = -1) -> torch.Tensor:
    return eps * (torch.sqrt(1 + (z.norm(dim=dim) / eps) ** 2) - 1)


def check_pseudo_huber(fn) -> str:
    """``pseudo_huber(z, eps[, dim])``: ``eps (sqrt(1 + (|z|/eps)^2) - 1)`` per vector.

    Cases: random z with eps = 1; eps = 0.01 (linear regime) and 100 (quadratic); near-zero
    z (1e-7) with eps = 1e-3; ``dim=1`` on (2, 4, 5) (the function must take ``dim``); and a
    finite gradient at z = 0 (the loss is trained through). Float64, rtol 1e-6, atol 1e-15.
    """
    require_parameters(fn, ("dim",), "pseudo_huber(z, eps, dim=-1)")
    g = torch.Generator().manual_seed(20)
    z = torch.randn(6, 3, generator=g, dtype=f64)
    cases = [("random z (6, 3), eps=1", z, 1.0, {}),
             ("random z (6, 3), eps=0.01", z, 0.01, {}),
             ("random z (6, 3), eps=100", 3 * z, 100.0, {}),
             ("near-zero z (|z| ~ 1e-7), eps=1e-3", 1e-7 * z, 1e-3, {}),
             ("z (2, 4, 5) with dim=1, eps=0.5", torch.randn(2, 4, 5, generator=g, dtype=f64), 0.5, {"dim": 1})]
    for case, zz, eps, kwargs in cases:
        d = kwargs.get("dim", -1)
        expected = geometry.pseudo_huber(zz, eps, **kwargs)
        n = zz.norm(dim=d)
        mistakes = [
            ("missing the eps scaling: |z|_eps = eps (sqrt(1 + (|z| / eps)^2) - 1)", lambda: torch.sqrt(1 + n**2) - 1),
            ("missing the eps scaling inside the square root: (|z| / eps)^2", lambda: eps * (torch.sqrt(1 + n**2) - 1)),
            ("missing the factor eps in front of the square root", lambda: torch.sqrt(1 + (n / eps) ** 2) - 1),
            ("applied per component and summed: |z| is the L2 norm of the whole vector",
             lambda: _naive_huber(zz.unsqueeze(-1), eps).sum(d)),
            ("squared norm where the norm belongs: (|z| / eps)^2, not (|z|^2 / eps)^2",
             lambda: eps * (torch.sqrt(1 + (n**2 / eps) ** 2) - 1)),
            ("the norm must be taken over `dim`", lambda: _naive_huber(zz, eps, -1)),
        ]
        compare(call(fn, case, zz, eps, **kwargs), expected, case, atol=1e-15, rtol=1e-6, mistakes=mistakes)
    zero = torch.zeros(4, 3, dtype=f64, requires_grad=True)
    out = call(fn, "z = 0 (gradient)", zero, 1.0)
    if isinstance(out, torch.Tensor) and out.requires_grad:
        (grad,) = torch.autograd.grad(out.sum(), zero)
        if not torch.isfinite(grad).all():
            raise CheckFailed("on z = 0: the gradient is NaN or inf (expected 0). Likely cause: sqrt of the squared norm "
                              "(or a division by |z|); use |z|^2 = (z * z).sum(dim) directly")
    return f"{len(cases) + 1} cases: eps 1e-3 to 100, near-zero z, dim=1, gradient at 0"


def check_rotation_6d_to_matrix(fn) -> str:
    """``rotation_6d_to_matrix(d6 (..., 6)) -> R (..., 3, 3)``, Gram-Schmidt columns.

    Cases: random (10, 6); leading dims (2, 3, 6); the 6D codes of known rotations (must give
    them back exactly); very unequal scales (|a1| ~ 1e-3, |a2| ~ 1e3); nearly parallel a1, a2
    (angle 1e-3). Float64, atol 1e-8 (Gram-Schmidt loses at most ~1/angle = 1e3 ulps).
    """
    g = torch.Generator().manual_seed(21)
    R_known = geometry.random_rotations(5, g, dtype=f64)
    a1 = torch.randn(4, 3, generator=g, dtype=f64)
    nearly = torch.cat([a1, a1 + 1e-3 * torch.randn(4, 3, generator=g, dtype=f64)], -1)
    scales = torch.tensor([1e-3] * 3 + [1e3] * 3, dtype=f64)
    cases = [("random d6 (10, 6)", torch.randn(10, 6, generator=g, dtype=f64)),
             ("d6 with leading dims (2, 3, 6)", torch.randn(2, 3, 6, generator=g, dtype=f64)),
             ("the 6D codes [R[:, 0], R[:, 1]] of 5 rotations", geometry.matrix_to_rotation_6d(R_known)),
             ("|a1| ~ 1e-3, |a2| ~ 1e3", torch.randn(4, 6, generator=g, dtype=f64) * scales),
             ("nearly parallel a1, a2 (angle ~ 1e-3)", nearly)]
    for case, d6 in cases:
        expected = geometry.rotation_6d_to_matrix(d6)
        b1, n2 = F.normalize(d6[..., :3], dim=-1), F.normalize(d6[..., 3:], dim=-1)
        a2_perp = d6[..., 3:] - (b1 * d6[..., 3:]).sum(-1, keepdim=True) * b1
        mistakes = [
            ("no re-orthonormalisation: b2 = normalise(a2 - (b1 . a2) b1) (Gram-Schmidt), not normalise(a2)",
             lambda: torch.stack([b1, n2, torch.linalg.cross(b1, n2, dim=-1)], -1)),
            ("b1, b2, b3 are the COLUMNS of R (stack on dim=-1), not the rows", lambda: expected.transpose(-1, -2)),
            ("b3 = b1 x b2 (the order b2 x b1 gives det R = -1)", lambda: expected * torch.tensor([1.0, 1.0, -1.0], dtype=f64)),
            ("b2 must be normalised after removing its b1 component",
             lambda: torch.stack([b1, a2_perp, torch.linalg.cross(b1, a2_perp, dim=-1)], -1)),
        ]
        compare(call(fn, case, d6), expected, case, atol=1e-8, what="R", mistakes=mistakes)
    return "5 cases: random, leading dims, known rotations, unequal scales, nearly parallel"


def check_deform(fn) -> str:
    """``deform(basis, alpha) -> X``, Eq. (1): ``X = B(kappa) [1; alpha]``.

    Cases: per-point bases (2, 5, 3, 4) with alpha (2, 3); a basis map (2, 3, 4, 3, 5); D = 0
    (a rigid mean shape, alpha (2, 0)). Float64, atol 1e-10 (a sum of 4 products).
    """
    g = torch.Generator().manual_seed(22)
    cases = [("per-point bases (2, 5, 3, 4), alpha (2, 3)", torch.randn(2, 5, 3, 4, generator=g, dtype=f64),
              torch.randn(2, 3, generator=g, dtype=f64)),
             ("a basis map (2, 3, 4, 3, 5), alpha (2, 3)", torch.randn(2, 3, 4, 3, 5, generator=g, dtype=f64),
              torch.randn(2, 3, generator=g, dtype=f64)),
             ("D = 0: bases (2, 5, 3, 1), alpha (2, 0)", torch.randn(2, 5, 3, 1, generator=g, dtype=f64),
              torch.zeros(2, 0, dtype=f64))]
    for case, basis, alpha in cases:
        expected = deform(basis, alpha)
        mean = basis[:, :, 0] if basis.dim() == 5 else basis[..., 0]
        mistakes = [("forgot the mean shape: column 0 of B multiplies the constant 1 of [1; alpha]",
                     lambda: expected - mean),
                    ("the mean shape is column 0 of B and alpha weights columns 1..D",
                     lambda: deform(basis.roll(-1, dims=2 if basis.dim() == 5 else 3), alpha))]
        compare(call(fn, case, basis, alpha), expected, case, atol=1e-10, what="X", mistakes=mistakes)
    return "3 cases: per-point bases, a basis map, D = 0"
