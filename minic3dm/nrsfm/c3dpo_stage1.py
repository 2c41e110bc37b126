"""Stage 1 of ``fit_c3dpo``: C3DPO's networks (Novotny et al. 2019) trained on random minibatches.

The losses of ``c3dpo_losses`` (reprojection or ray projection of the best of Phi's hypotheses,
canonicalisation by Psi, deformation energy) with in-plane rotation augmentation, Adam with a
linear warm-up and cosine decay; then Phi's best hypothesis for every frame, where the
refinement (``c3dpo_refine``) starts. ``config`` is the fit's ``C3DPOConfig``.
"""
from __future__ import annotations

import math

import torch
from tqdm.auto import tqdm

from minic3dm.geometry import random_rotations

from .c3dpo_losses import (best_hypothesis_loss, canonicalization_loss, check_finite_loss, deformation_energy,
                           network_input, rotate_in_plane)
from .c3dpo_mirror import mirror_rotations
from .c3dpo_net import C3DPOModel
from .c3dpo_views import Views


def train_networks(model: C3DPOModel, views: Views, config, generator: torch.Generator,
                   progress: bool) -> dict:
    """Stage 1: C3DPO's losses on random minibatches, Adam with warm-up and cosine decay."""
    N, device = len(views.q), views.q.device
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    n_warm = max(1, round(config.warmup * config.n_steps))
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: warmup_cosine(step, n_warm, config.n_steps))
    history = {"reprojection": [], "canonicalization": []}
    for step in tqdm(range(config.n_steps), desc="C3DPO", disable=not progress):
        index = torch.randint(0, N, (config.batch_size,), generator=generator).to(device)
        q, w = views.q[index], views.w[index]
        if config.augment_in_plane:
            q = rotate_in_plane(q, (2 * math.pi * torch.rand(config.batch_size, generator=generator)).to(device))
        alpha, R = model.phi(network_input(q, w, views.perspective), w)  # (B, M, D), (B, M, 3, 3)
        l_repro, alpha, R, X = best_hypothesis_loss(alpha, R, model.basis(alpha), q, w, views.perspective,
                                                    config.eps)
        R_tilde = random_rotations(config.batch_size, generator).to(device)
        l_canon = canonicalization_loss(model.psi, model.basis, X, R_tilde, config.eps)
        l_deform = deformation_energy(X, model.basis.basis()[0])
        loss = (l_repro.mean() + config.canonicalization_weight * l_canon.mean()
                + config.deformation_weight * l_deform.mean())
        check_finite_loss(loss, "stage-1", step)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        history["reprojection"].append(l_repro.mean().item())
        history["canonicalization"].append(l_canon.mean().item())
    return history


def warmup_cosine(step: int, n_warm: int, n_steps: int) -> float:
    """Learning-rate factor: linear warm-up over ``n_warm`` steps, then cosine decay to 0."""
    if step < n_warm:
        return (step + 1) / n_warm
    return 0.5 * (1 + math.cos(math.pi * (step - n_warm) / max(n_steps - n_warm, 1)))


def best_hypotheses(model: C3DPOModel, views: Views, eps: float, reflected: bool = False, chunk: int = 4096):
    """Phi's best hypothesis for every frame: alpha (N, D), R (N, 3, 3); ``reflected``: Phi's
    rotations mirrored to match a mirrored basis (``C3DPOResult.reflected``)."""
    alphas, Rs = [], []
    for start in range(0, len(views.q), chunk):
        q, w = views.q[start:start + chunk], views.w[start:start + chunk]
        alpha, R = model.phi(network_input(q, w, views.perspective), w)
        if reflected:
            R = mirror_rotations(R)
        _, alpha, R, _ = best_hypothesis_loss(alpha, R, model.basis(alpha), q, w, views.perspective, eps)
        alphas.append(alpha)
        Rs.append(R)
    return torch.cat(alphas), torch.cat(Rs)
