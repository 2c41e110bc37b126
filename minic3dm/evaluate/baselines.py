"""Baselines of Sec. 4 (Tables 1-2, Fig. 4) and the clouds ``d_pcl`` compares, on ``data_synth``.

Every function returns per-sample predictions in the formats the metrics take: depth maps
(B, 1, H, W) for ``d_depth``, point clouds (B, N, 3) (one (N, 3) cloud per sample) for
``d_pcl`` / ``fscore_curve``.

| baseline | knows | depth | cloud |
|---|---|---|---|
| template (``alpha = 0``) posed by the ground-truth R, t | oracle: true mean shape and pose | ``mean_shape_depth`` | ``template_clouds`` |
| template posed by C3DM's R, t (teacher frame) | oracle: true mean shape | ``mean_shape_depth(frame=)`` | same cloud: d_pcl is pose-free |
| rigid C3DM (D = 0) | user | train with ``rigid_teacher`` | ``c3dm_clouds`` |

A sparse keypoint set has no depth map: a depth map needs a depth at every mask pixel, and
K points cover a handful of pixels; ``user_baselines`` makes the keypoints dense (their hull)
and adds the mean-shape ellipsoid. Table 1's "interpolation through mesh" baseline (basis
vectors regressed at mesh vertices and rasterised) would be a second model with its own
differentiable rasteriser and training loop; it is not implemented.

Teacher frame -> object frame. C3DM predicts R in the frame of its NR-SFM teacher, which is
the object's canonical frame only up to a similarity: C3DPO picks its own orientation,
its own scale and, under orthography, possibly the mirror image. ``teacher_frame`` fits
``B*_0 ~ s M k + c`` (Umeyama, reflection allowed) between the template's keypoints ``k``
and the teacher's mean shape; the template in the teacher frame is ``s M X0 + c``, which the
predicted ``R, t`` then pose.

Ground-truth clouds for ``d_pcl`` (App. E asks for zero mean and unit variance per axis).
Decision: the headline ``d_pcl`` uses ISOTROPIC normalisation (``gt_cloud(per_axis=False)``:
zero mean, one common factor, total variance 3), and App. E's per-axis version is reported
beside it, normalised in the object (canonical) frame, as a secondary number. Why:
- ``d_pcl`` rescales the prediction isotropically, so against a per-axis-normalised ground
  truth even the ground-truth surface itself scores far from 0 (measured, 1000 points per
  cloud, an independent resample of the same surface as the prediction: car 0.50, face
  0.13, bird 0.14, against 0.09, 0.10, 0.10 with isotropic normalisation; a car is 2.7x
  longer than tall, and per-axis normalisation makes it as tall as long).
- Normalising the prediction per axis as well removes that floor only if the prediction is
  given in the ground truth's axes: per-axis scaling does not commute with rotation, so for
  a rotated copy the two normalised clouds differ by a non-rigid map that ICP cannot undo
  (measured: car 0.35 for a randomly rotated copy, 0.07 for an unrotated one, at 2000
  points). Aligning the prediction's axes first needs the very pose ICP is there to find,
  and per-axis rescaling would also forgive a squashed (e.g. depth-flattened) prediction,
  the main failure of monocular reconstruction.
- Isotropic normalisation keeps the shape, is invariant to rotation, and gives ~0 for a
  rigidly moved and rescaled copy of the ground truth (tests/test_baselines.py).
The residual for two different samplings of one surface (~0.09 at 1000 points per cloud) is
Chamfer's sampling floor; benchmarks report it as a "ground-truth surface" row.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy import ndimage

from data_synth.raster import rasterize
from minic3dm.geometry import procrustes
from minic3dm.model import upsample_maps
from minic3dm.validation import check_int, describe

from .pointclouds import normalise_gt_points, sample_mesh_points


def _rotations(R, name: str = "R") -> torch.Tensor:
    if not isinstance(R, torch.Tensor) or R.dim() != 3 or tuple(R.shape[1:]) != (3, 3):
        raise ValueError(f"{name} must be a tensor of shape (B, 3, 3), got "
                         f"{describe(R)}")
    return R.detach().float().cpu()


@dataclass(frozen=True)
class Similarity:
    """``X -> s M X + c`` with ``M`` orthogonal (``det M = -1`` is a mirror image).

    Attributes:
        s: scale > 0; M: (3, 3); c: (3,).
    """

    s: float
    M: torch.Tensor
    c: torch.Tensor

    def apply(self, X: torch.Tensor) -> torch.Tensor:
        """(..., 3) points -> (..., 3) points ``s M X + c``."""
        return self.s * X @ self.M.T.to(X) + self.c.to(X)


def teacher_frame(category, teacher) -> Similarity:
    """The similarity mapping the object frame onto the teacher's: ``B*_0 ~ s M k + c``.

    Args:
        category: the ``data_synth`` category (its template keypoints ``k``, (K, 3)).
        teacher: a fitted teacher with ``basis`` (D+1, K, 3) (``fit_c3dpo``); B*_0 = basis[0].

    Returns:
        ``Similarity`` fitted by least squares over the K keypoints, reflection allowed.
    """
    template_kp = category.keypoints_on(category.template_mesh()[0]).double()  # (K, 3)
    B0 = torch.as_tensor(teacher.basis)[0].detach().double().cpu()
    if tuple(B0.shape) != tuple(template_kp.shape):
        raise ValueError(f"teacher.basis[0] must have shape {tuple(template_kp.shape)} (the category's keypoints), "
                         f"got {tuple(B0.shape)}")
    M, c, s = procrustes(template_kp[None], B0[None], allow_scale=True, allow_reflection=True)
    return Similarity(float(s[0]), M[0].float(), c[0].float())


def _template_vertices(category, frame: Similarity | None) -> tuple[torch.Tensor, torch.Tensor]:
    V, faces = category.template_mesh()  # (V, 3) canonical frame
    return (V if frame is None else frame.apply(V)), faces


def template_depth(category, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, camera: str, image_size: int,
                   frame: Similarity | None = None) -> torch.Tensor:
    """Depth of the template (``alpha = 0``, rest pose) posed by ``X_cam = R X + t``, rasterised.

    Args:
        category: the category; R: (B, 3, 3); t: (B, 3); K: (3, 3) or (B, 3, 3).
        camera: ``"orthographic"`` or ``"perspective"``; image_size: H = W.
        frame: None (R, t act on the object frame, e.g. the ground-truth pose) or the
            ``teacher_frame`` (R, t are a prediction in the teacher's frame).

    Returns:
        (B, 1, H, W) depth, 0 where the template covers no pixel (see ``fill_missing``).
    """
    R = _rotations(R)
    t = torch.as_tensor(t).detach().float().cpu()
    if tuple(t.shape) != (R.shape[0], 3):
        raise ValueError(f"t must have shape (B, 3) = ({R.shape[0]}, 3), got {tuple(t.shape)}")
    V, faces = _template_vertices(category, frame)
    X = V[None] @ R.transpose(1, 2) + t[:, None]  # (B, V, 3) camera frame
    return rasterize(X, faces, torch.as_tensor(K).float().cpu(), camera, image_size).depth[:, None]


def fill_missing(depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mask pixels without depth (``<= 0``) take the depth of the nearest pixel that has one.

    A posed template does not cover the true silhouette exactly; ``d_depth`` needs a value at
    every mask pixel. An image with no depth at all gets the constant 1 (``d_depth`` then
    scores it as the ground truth's mean).

    Args:
        depth: (B, 1, H, W); mask: (B, 1, H, W) bool.

    Returns:
        (B, 1, H, W), 0 outside the mask.
    """
    if not isinstance(depth, torch.Tensor) or depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth must be a tensor of shape (B, 1, H, W), got "
                         f"{describe(depth)}")
    if not isinstance(mask, torch.Tensor) or mask.shape != depth.shape or mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool tensor of shape {tuple(depth.shape)}")
    d = depth.detach().cpu().numpy()
    out = np.ones_like(d)
    for b in range(len(d)):
        covered = d[b, 0] > 0
        if covered.any():
            _, (i, j) = ndimage.distance_transform_edt(~covered, return_indices=True)
            out[b, 0] = d[b, 0][i, j]
    return torch.from_numpy(out) * mask.cpu()


def mean_shape_depth(category, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, camera: str,
                     mask: torch.Tensor, frame: Similarity | None = None) -> torch.Tensor:
    """The mean-shape baseline's depth map: ``template_depth`` then ``fill_missing`` on ``mask``.

    Args:
        as ``template_depth``; mask: (B, 1, H, W) bool, the image's mask (sets H = W).

    Returns:
        (B, 1, H, W) depth for ``d_depth``.
    """
    return fill_missing(template_depth(category, R, t, K, camera, mask.shape[-1], frame), mask.cpu())


def template_points(category, n: int, seed: int = 0) -> torch.Tensor:
    """(n, 3) float32 points drawn uniformly on the template's surface, object frame."""
    V, faces = category.template_mesh()
    return torch.from_numpy(sample_mesh_points(V, faces, n, seed)).float()


def template_clouds(category, R: torch.Tensor, n: int, seed: int = 0, frame: Similarity | None = None) -> torch.Tensor:
    """The template as a point cloud posed by each R (camera frame up to translation).

    ``d_pcl`` searches the pose itself, so the rotation only changes ICP's starting point;
    it is given for plots and PLY files.

    Args:
        category: the category; R: (B, 3, 3); n: points per cloud; seed: the sampling seed
            (the same points for every sample); frame: as ``template_depth``.

    Returns:
        (B, n, 3) float32.
    """
    R = _rotations(R)
    X = template_points(category, n, seed)
    X = X if frame is None else frame.apply(X)
    return X[None] @ R.transpose(1, 2)


@dataclass
class RigidTeacher:
    """A fitted teacher seen as rigid (D = 0): its mean shape B*_0 and rotations R* only.

    ``fit_c3dpo`` needs ``n_basis >= 1``, so the rigid C3DM of Fig. 4's left-most point is
    trained under this view of a deformable teacher: the prior (Eq. 4) then anchors
    ``B(kappa)`` at the keypoints to B*_0 and R to R*, with no shape code.

    Attributes:
        teacher: the wrapped ``C3DPOResult``; basis (1, K, 3); alpha (N, 0); R (N, 3, 3);
        keypoints_3d (N, K, 3): the posed mean shape ``R B_0 + t``.
    """

    teacher: object

    def __post_init__(self):
        base = self.teacher
        self.basis = torch.as_tensor(base.basis)[:1]
        self.R = torch.as_tensor(base.R)
        self.alpha = self.R.new_zeros(self.R.shape[0], 0)
        self.keypoints_3d = self.basis[0] @ self.R.transpose(1, 2) + torch.as_tensor(base.t)[:, None]

    def predict(self, *args, **kwargs) -> "RigidTeacher":
        """``teacher.predict`` (same arguments), seen as rigid."""
        return RigidTeacher(self.teacher.predict(*args, **kwargs))


def rigid_teacher(teacher) -> RigidTeacher:
    """The D = 0 view of a fitted teacher (``RigidTeacher``) for ``train_c3dm``."""
    for name in ("basis", "R", "t", "predict"):
        if not hasattr(teacher, name):
            raise ValueError(f"teacher must be a fitted teacher (fit_c3dpo) with .{name}")
    return RigidTeacher(teacher)


def _batches(model, images: torch.Tensor, masks: torch.Tensor, batch: int, intrinsics: torch.Tensor | None = None):
    check_int(batch, "batch", 1)
    if intrinsics is not None and tuple(intrinsics.shape) not in ((3, 3), (images.shape[0], 3, 3)):
        raise ValueError(f"intrinsics must be None, (3, 3) or (B, 3, 3) with B = {images.shape[0]}, "
                         f"got {tuple(intrinsics.shape)}")
    device = next(model.parameters()).device
    for start in range(0, images.shape[0], batch):
        K = None if intrinsics is None else (intrinsics if intrinsics.dim() == 2 else intrinsics[start:start + batch])
        yield model.reconstruct(images[start:start + batch].to(device), masks[start:start + batch].to(device),
                                None if K is None else K.float().to(device))


@torch.no_grad()
def c3dm_predictions(model, images: torch.Tensor, masks: torch.Tensor, batch: int = 50,
                     intrinsics: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """A trained C3DM's per-image outputs at the input resolution (``upsample_maps``), on the CPU.

    Args:
        model: a ``C3DM``; images: (B, 3, H, W); masks: (B, 1, H, W) bool; batch: images per pass.
        intrinsics: None (the model's stored camera) or (3, 3) / (B, 3, 3) K of the images.

    Returns:
        dict: ``depth`` (B, 1, H, W) (for ``d_depth``), ``points`` (B, 3, H, W) camera frame,
        ``kappa`` (B, 3, H, W) (for ``canonical_map_error``), ``R`` (B, 3, 3), ``t`` (B, 3),
        ``alpha`` (B, D), ``beta`` (B, D_beta) (the texture code).
    """
    size = tuple(images.shape[-2:])
    outs = {k: [] for k in ("depth", "points", "kappa", "R", "t", "alpha", "beta")}
    for out in _batches(model, images, masks, batch, intrinsics):
        full = upsample_maps(out, size)
        for k in outs:
            outs[k].append((full[k] if k in full else getattr(out, k)).cpu())
    return {k: torch.cat(v) for k, v in outs.items()}


@torch.no_grad()
def c3dm_clouds(model, images: torch.Tensor, masks: torch.Tensor, kappa_bank: torch.Tensor,
                batch: int = 50, intrinsics: torch.Tensor | None = None) -> torch.Tensor:
    """Sec. 4 "Benchmarks": each image's 360 deg cloud ``{R B(kappa) [1; alpha] + t : kappa in bank}``.

    Args:
        model: a ``C3DM``; images: (B, 3, H, W); masks: (B, 1, H, W) bool.
        kappa_bank: (M, 3) embeddings from training images (``model.kappa_bank``).
        batch: images per pass; intrinsics: as ``c3dm_predictions`` (they set t).

    Returns:
        (B, M, 3) camera-frame points on the CPU, for ``d_pcl`` against ``gt_cloud``.
    """
    device = next(model.parameters()).device
    bank = kappa_bank.to(device)
    return torch.cat([model.full_shape(out.alpha, out.R, bank, out.t).cpu()
                      for out in _batches(model, images, masks, batch, intrinsics)])


def gt_cloud(mesh_vertices, faces, n: int, seed: int = 0, per_axis: bool = False, R=None, t=None) -> np.ndarray:
    """The ground-truth cloud of one sample: ``n`` points on its mesh, normalised (see module).

    Args:
        mesh_vertices: (V, 3) the sample's mesh, camera frame (``sample["mesh_vertices"]``).
        faces: (F, 3) its faces. n: number of points; seed: the sampling seed.
        per_axis: False: isotropic normalisation (the headline ``d_pcl``); True: App. E's
            zero mean and unit variance per axis, in the object frame, which needs R, t.
        R: (3, 3) and t: (3,), the sample's pose (``X_cam = R X + t``); only for ``per_axis``.

    Returns:
        (n, 3) float64.
    """
    points = sample_mesh_points(mesh_vertices, faces, n, seed)  # camera frame
    if per_axis:
        if R is None or t is None or np.shape(R) != (3, 3) or np.shape(t) != (3,):
            raise ValueError("per_axis=True needs the sample's R (3, 3) and t (3,) to normalise in the object frame")
        R, t = (np.asarray(torch.as_tensor(v).detach().cpu(), dtype=np.float64) for v in (R, t))
        points = (points - t) @ R  # R^T (X - t), row vectors
    return normalise_gt_points(points, per_axis=per_axis)
