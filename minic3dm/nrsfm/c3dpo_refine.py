"""Stages 2 and 3 of ``fit_c3dpo``: per-frame refinement (bundle adjustment) and pose-search rounds.

Starting from the networks' predictions, every frame's alpha and R (6D) become free parameters
and are optimised with the basis (or with the basis fixed, for ``C3DPOResult.predict``) on the
reprojection loss plus the deformation energy, full batch; the pose search (``pose_search``)
then lets each frame jump to the best of the 24 octahedral turns of its pose, and the
refinement runs again (see the ``c3dpo`` module docstring). ``config`` is the fit's
``C3DPOConfig``; these functions read its refinement fields.
"""
from __future__ import annotations

import torch
from tqdm.auto import tqdm

from minic3dm.geometry import matrix_to_rotation_6d, rotation_6d_to_matrix

from .c3dpo_losses import check_finite_loss, deformation_energy, reprojection_loss
from .c3dpo_net import C3DPOModel
from .c3dpo_views import Views
from .pose_search import search_poses


def frame_loss(model: C3DPOModel, views: Views, basis: torch.Tensor, config):
    """The refinement's per-frame loss, reprojection + deformation energy, as a function of
    (frame index (M,), alpha (M, D), R (M, 3, 3)) -> (M,), for a given basis (D + 1, K, 3)."""
    def loss(index: torch.Tensor, alpha: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
        X = model.basis(alpha, basis)
        return (reprojection_loss(X, R, views.q[index], views.w[index], views.perspective, config.eps)
                + config.deformation_weight * deformation_energy(X, basis[0]))
    return loss


def refine(model: C3DPOModel, views: Views, alpha: torch.Tensor, R: torch.Tensor, config,
            fix_basis: bool, progress: bool):
    """Stage 2: per-frame alpha and R (6D) as free parameters, with the basis unless
    ``fix_basis``, minimising the mean of ``frame_loss`` over all frames (Adam, cosine decay).

    Returns:
        alpha (N, D), R (N, 3, 3) detached, and the loss per step; the refined basis is
        written into ``model.basis``.
    """
    alpha = alpha.detach().clone().requires_grad_(True)
    d6 = matrix_to_rotation_6d(R.detach()).requires_grad_(True)
    params = [alpha, d6] + ([] if fix_basis else list(model.basis.parameters()))
    optimizer = torch.optim.Adam(params, lr=config.refine_lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(config.n_refine_steps, 1))
    every = torch.arange(len(views.q), device=views.q.device)
    history = []
    for step in tqdm(range(config.n_refine_steps), desc="C3DPO refine", disable=not progress):
        with torch.set_grad_enabled(not fix_basis):
            basis = model.basis.basis()
        loss = frame_loss(model, views, basis, config)(every, alpha, rotation_6d_to_matrix(d6, check=False)).mean()
        check_finite_loss(loss, "refinement", step)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        history.append(loss.item())
    return alpha.detach(), rotation_6d_to_matrix(d6.detach(), check=False), history


def refine_with_search(model: C3DPOModel, views: Views, alpha: torch.Tensor, R: torch.Tensor,
                        config, fix_basis: bool, progress: bool):
    """``refine``, then ``config.n_pose_rounds`` rounds of (pose search, ``refine``).

    Returns:
        alpha (N, D), R (N, 3, 3), the refinement losses of every round in one list, and the
        fraction of frames the search turned in each round.
    """
    alpha, R, history = refine(model, views, alpha, R, config, fix_basis, progress)
    switched = []
    for _ in range(config.n_pose_rounds if config.n_refine_steps > 0 else 0):
        with torch.no_grad():
            basis = model.basis.basis()
        alpha, R, turned = search_poses(frame_loss(model, views, basis, config), alpha, R,
                                        config.pose_search_steps, config.refine_lr)
        switched.append(turned.float().mean().item())
        alpha, R, more = refine(model, views, alpha, R, config, fix_basis, progress)
        history += more
    return alpha, R, history, switched
