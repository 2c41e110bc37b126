"""Checkers for notebook 08: the Chamfer distance (Eq. 10) and d_depth (Sec. 4).

Inputs are float64 torch tensors (``minic3dm.evaluate`` computes in float64; a numpy-based
answer can call ``np.asarray`` on them); results may be floats or 0-d tensors. Tolerances:
d_depth 1e-6 relative (a float32 implementation is exact to ~1e-7); chamfer 1e-3 absolute on
distances ~0.1-1, because ``torch.cdist`` computes ``sqrt(|a|^2 + |b|^2 - 2 a.b)``, which near
zero distance loses up to sqrt(float32 eps) ~ 3e-4. Every listed mistake is off by far more.
"""
from __future__ import annotations

import torch

from minic3dm import evaluate
from minic3dm.checks._harness import call, compare, require_parameters

f64 = torch.float64


def _nearest(X: torch.Tensor, C: torch.Tensor, squared: bool = False) -> torch.Tensor:
    """(|C|,) distance from each point of C to its nearest neighbour in X."""
    d = torch.cdist(C, X).min(1).values
    return d**2 if squared else d


def check_chamfer(fn) -> str:
    """``chamfer(a (N, 3), b (M, 3)) -> float``: ``0.5 (d_Ch(a, b) + d_Ch(b, a))``, Eq. (10).

    Cases: clouds of different sizes (30 and 70 points, so a mean over the wrong cloud
    shows); b a subset of a (one direction is 0, the other not); a cloud against itself (0);
    a shifted copy.
    """
    g = torch.Generator().manual_seed(40)
    a = torch.randn(30, 3, generator=g, dtype=f64)
    b = torch.randn(70, 3, generator=g, dtype=f64) * 1.5
    cases = [("clouds of 30 and 70 points", a, b),
             ("b a subset of a (b = a[:10])", a, a[:10].clone()),
             ("a cloud against itself", a, a.clone()),
             ("a shifted copy (b = a + 0.1)", a, a + 0.1)]
    for case, A, B in cases:
        expected = torch.tensor(evaluate.chamfer(A, B), dtype=f64)
        ab, ba = _nearest(A, B), _nearest(B, A)
        mistakes = [
            ("one-sided: Eq. (10) averages both directions, 0.5 (d_Ch(a, b) + d_Ch(b, a))", lambda: ab.mean()),
            ("one-sided: Eq. (10) averages both directions, 0.5 (d_Ch(a, b) + d_Ch(b, a))", lambda: ba.mean()),
            ("one-sided, halved: the other direction d_Ch(b, a) is missing", lambda: 0.5 * ab.mean()),
            ("one-sided, halved: the other direction d_Ch(a, b) is missing", lambda: 0.5 * ba.mean()),
            ("squared distances: the Chamfer distance here is Euclidean (L2, not squared)",
             lambda: 0.5 * (_nearest(A, B, True).mean() + _nearest(B, A, True).mean())),
            ("missing the 0.5", lambda: 2 * expected),
            ("one mean over both clouds: each direction is a mean over its own cloud",
             lambda: 0.5 * torch.cat([ab, ba]).mean()),
            ("one mean over both clouds: each direction is a mean over its own cloud",
             lambda: torch.cat([ab, ba]).mean()),
            ("sums instead of means", lambda: 0.5 * (ab.sum() + ba.sum())),
        ]
        compare(call(fn, case, A, B), expected, case, atol=1e-3, rtol=1e-5, mistakes=mistakes)
    return "4 cases: different sizes, a subset, identical clouds, a shifted copy"


def check_d_depth(fn) -> str:
    """``d_depth(pred_depth (H, W), gt_depth (H, W), mask (H, W) bool[, flip][, relative]) -> float``.

    The prediction is an affine transform of the truth plus noise inside the mask and
    garbage (1000) outside it. Cases: an 8 x 10 mask; a mask of 3 pixels; a negative scale
    with ``flip=False`` and ``flip=True``; ``relative=True``, alone and with ``flip=True`` (the
    function must take both arguments).
    """
    require_parameters(fn, ("flip", "relative"), "d_depth(pred_depth, gt_depth, mask, flip=False, relative=False)")
    g = torch.Generator().manual_seed(41)
    H, W = 12, 16
    gt = 3 + torch.rand(H, W, generator=g, dtype=f64)
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[2:10, 3:13] = True
    tiny = torch.zeros(H, W, dtype=torch.bool)
    tiny[5, 5:8] = True
    noise = 0.05 * torch.randn(H, W, generator=g, dtype=f64)

    def predict(scale: float, m: torch.Tensor) -> torch.Tensor:
        return torch.where(m, scale * gt - 7 + noise, torch.full_like(gt, 1000.0))

    cases = [("a 8 x 10 mask, pred = 2.5 gt - 7 + noise", predict(2.5, mask), mask, {}),
             ("a 3-pixel mask", predict(2.5, tiny), tiny, {}),
             ("pred = -2 gt - 7 + noise, flip=False", predict(-2.0, mask), mask, {"flip": False}),
             ("pred = -2 gt - 7 + noise, flip=True", predict(-2.0, mask), mask, {"flip": True}),
             ("relative=True", predict(2.5, mask), mask, {"relative": True}),
             ("pred = -2 gt - 7 + noise, flip=True, relative=True", predict(-2.0, mask), mask,
              {"flip": True, "relative": True})]
    for case, pred, m, kwargs in cases:
        expected = torch.tensor(evaluate.d_depth(pred, gt, m, **kwargs), dtype=f64)
        p, q = pred[m], gt[m]
        flip, relative = kwargs.get("flip", False), kwargs.get("relative", False)
        mistakes = [
            ("flip=True ignored: keep the smaller error of the prediction and of its negative",
             lambda: torch.tensor(evaluate.d_depth(pred, gt, m, relative=relative), dtype=f64) if flip else None),
            ("relative=True ignored: divide the error by the ground truth's standard deviation in the mask",
             lambda: torch.tensor(evaluate.d_depth(pred, gt, m, flip=flip), dtype=f64) if relative else None),
            ("no normalisation: match the prediction's mean and std to the ground truth's inside the mask first",
             lambda: (p - q).abs().mean()),
            ("statistics over the whole image: mean and std must be those of the mask pixels",
             lambda: ((p - pred.mean()) / pred.std(correction=0) * gt.std(correction=0) + gt.mean() - q).abs().mean()),
            ("only the mean matched: also scale by std(gt) / std(pred)", lambda: (p - p.mean() + q.mean() - q).abs().mean()),
        ]
        compare(call(fn, case, pred, gt, m, **kwargs), expected, case, atol=1e-9, rtol=1e-6, what="d_depth",
                mistakes=mistakes)
    return f"{len(cases)} cases: large and 3-pixel masks, negative scale, flip, relative"
