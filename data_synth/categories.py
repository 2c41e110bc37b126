"""A deformable object category defined on the unit sphere (paper Sec. 3.1, Eq. 1).

Every category shares one mesh of the sphere: an icosphere at subdivision 4 (2562 vertices,
5120 faces) whose vertices *are* the canonical coordinates ``kappa_v``. A shape is

    X(kappa) = X0(kappa) + sum_d alpha_d D_d(kappa)          (then articulated parts rotate)

evaluated at the vertices, which gives a closed mesh with fixed faces; a pixel's ``kappa`` is
the barycentric interpolation of the vertex ``kappa`` of the face it sees, renormalised. The
paper's ``B(kappa) alpha`` is this model with the template folded into ``B``.

A category also carries a texture on ``kappa`` tinted by a per-instance code ``beta`` (Eq. 3),
named keypoints at fixed ``kappa``, a viewpoint distribution and a camera. Shapes are given in
a *design frame* (the frame they were modelled in) and normalised here so that the mean shape
(``alpha = 0``, rest pose) has zero vertex mean and unit RMS radius.

Built-in categories: ``data_synth.builtin`` (``get_category(name)`` with ``name`` in
``CATEGORIES``), built on this module; your own mesh: ``Category.from_mesh`` (``data_synth.meshes``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Callable

import numpy as np
import torch
import trimesh

from data_synth.cameras import CAMERA_MODELS, Camera
from data_synth.meshes import (DEFAULT_KEYPOINTS, as_trimesh, check_mesh, farthest_point_keypoints, fitted_camera,
                               radial_hull)
from data_synth.shapes import Map, locate_on_sphere, normalize
from data_synth.textures import pattern_texture
from data_synth.viewpoints import Viewpoint

SPHERE_SUBDIVISIONS = 4
ALPHA_TRUNCATION = 2.5
"""Shape coefficients are drawn from N(0, std^2) clipped to +-2.5 std: no extreme, folded shapes."""


@lru_cache(maxsize=1)
def sphere_mesh() -> tuple[torch.Tensor, torch.Tensor]:
    """The shared sphere mesh: ``kappa_v`` (2562, 3) float64 unit vertices, faces (5120, 3) int64.

    Faces are oriented outwards (counter-clockwise seen from outside).
    """
    ico = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIVISIONS)
    kappa = normalize(torch.tensor(np.asarray(ico.vertices), dtype=torch.float64))
    return kappa, torch.tensor(np.asarray(ico.faces), dtype=torch.int64)


def axis_angle_rotate(points: torch.Tensor, axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: rotates (..., 3) points about a unit (3,) axis by (...,) angles."""
    cos, sin = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    axis = axis.to(points)
    a_x, a_y, a_z = axis.tolist()
    # axis x p = p @ skew.T: one small matmul instead of a broadcast cross product
    skew = points.new_tensor([[0.0, -a_z, a_y], [a_z, 0.0, -a_x], [-a_y, a_x, 0.0]])
    return points * cos + (points @ skew.T) * sin + (points @ axis)[..., None] * axis * (1.0 - cos)


@dataclass(frozen=True)
class ArticulatedPart:
    """A surface region that rotates about an axis through a pivot by a per-image angle.

    A vertex with region weight ``w`` rotates by ``w * angle``, so the region turns rigidly
    where ``w = 1`` and bends smoothly into the rest of the surface where ``0 < w < 1``.

    Attributes:
        name: e.g. ``"left_wing"``.
        weight: smooth region weight on the sphere, (..., 3) kappa -> (...,) in [0, 1].
        axis: (3,) rotation axis (design frame; right-hand rule).
        pivot: (3,) a point of the axis (design frame).
        angle_range: (low, high) radians; images draw angles uniformly in it.
    """

    name: str
    weight: Callable[[torch.Tensor], torch.Tensor]
    axis: tuple[float, float, float]
    pivot: tuple[float, float, float]
    angle_range: tuple[float, float]


@dataclass(eq=False)
class Category:
    """A deformable category on S^2 (see the module docstring for the shape model).

    Attributes:
        name: category name.
        template: design-frame template ``X0``, (..., 3) kappa -> (..., 3).
        camera: camera model and intrinsics, defined for ``camera.image_size`` pixels and
            rescaled to other sizes by ``camera_at``.
        viewpoint: the viewpoint distribution.
        texture: albedo ``(kappa (N, 3), P (N, 3), beta (N, T)) -> (N, 3)`` in [0, 1]; ``P`` is
            the design-frame template point of ``kappa``, so regions can be painted on it.
        texture_dim: T, the length of the texture code ``beta`` (drawn uniform in [0, 1]^T).
        keypoint_names: K names.
        keypoint_kappa: (K, 3) canonical coordinates of the keypoints.
        deformations: design-frame fields ``D``, (..., 3) kappa -> (..., D, 3), or None.
        alpha_std: (D,) prior standard deviation of each ``alpha_d``.
        alpha_per_image: (D,) True for modes redrawn in every image (expressions), False for
            modes fixed per instance (identity); default: all per instance.
        parts: articulated parts; ``pose`` holds one angle per part.
    """

    name: str
    template: Map
    camera: Camera
    viewpoint: Viewpoint
    texture: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
    texture_dim: int
    keypoint_names: tuple[str, ...]
    keypoint_kappa: torch.Tensor
    deformations: Map | None = None
    alpha_std: tuple[float, ...] = ()
    alpha_per_image: tuple[bool, ...] | None = None
    parts: tuple[ArticulatedPart, ...] = field(default_factory=tuple)

    def __post_init__(self):
        kappa, self.faces = sphere_mesh()
        self.kappa_vertices = kappa.float()  # (V, 3)
        self.keypoint_kappa = normalize(torch.as_tensor(self.keypoint_kappa, dtype=torch.float64))
        if self.keypoint_kappa.dim() != 2 or tuple(self.keypoint_kappa.shape) != (len(self.keypoint_names), 3):
            raise ValueError(f"keypoint_kappa must have shape ({len(self.keypoint_names)}, 3), got "
                             f"{tuple(self.keypoint_kappa.shape)}.")
        P = self.template(kappa)  # (V, 3) design frame
        self._centre = P.mean(0)
        self._scale = float((P - self._centre).norm(dim=-1).pow(2).mean().sqrt())
        self.template_design_vertices = P.float()
        self._X0 = (P - self._centre) / self._scale
        self._D = self.D(kappa)  # (V, D, 3)
        self.alpha_std = tuple(float(s) for s in self.alpha_std)
        if len(self.alpha_std) != self._D.shape[1]:
            raise ValueError(f"alpha_std must have {self._D.shape[1]} entries (one per deformation "
                             f"field), got {len(self.alpha_std)}.")
        if self.alpha_per_image is None:
            self.alpha_per_image = (False,) * len(self.alpha_std)
        self.alpha_per_image = tuple(bool(b) for b in self.alpha_per_image)
        if len(self.alpha_per_image) != len(self.alpha_std):
            raise ValueError(f"alpha_per_image must have {len(self.alpha_std)} entries.")
        self._weights = torch.stack([p.weight(kappa) for p in self.parts]) if self.parts \
            else torch.zeros(0, kappa.shape[0], dtype=torch.float64)  # (P, V)
        self._moving = [torch.nonzero(w, as_tuple=True)[0] for w in self._weights]  # (V_p,) each
        self._pivots = [(torch.tensor(p.pivot, dtype=torch.float64) - self._centre) / self._scale
                        for p in self.parts]
        self._axes = [normalize(torch.tensor(p.axis, dtype=torch.float64)) for p in self.parts]
        self.keypoint_faces, self.keypoint_bary = locate_on_sphere(self.keypoint_kappa, kappa, self.faces)

    # --- the shape model --------------------------------------------------------------------
    def X0(self, kappa: torch.Tensor) -> torch.Tensor:
        """Normalised template: (..., 3) kappa -> (..., 3) points."""
        return (self.template(kappa.double()) - self._centre) / self._scale

    def D(self, kappa: torch.Tensor) -> torch.Tensor:
        """Normalised deformation fields: (..., 3) kappa -> (..., D, 3)."""
        if self.deformations is None:
            return torch.zeros(kappa.shape[:-1] + (0, 3), dtype=torch.float64)
        return self.deformations(kappa.double()) / self._scale

    @property
    def deformation_fields(self) -> torch.Tensor:
        """(V, D, 3) float32 deformation fields at the sphere vertices."""
        return self._D.float()

    @property
    def n_alpha(self) -> int:
        return len(self.alpha_std)

    @property
    def n_pose(self) -> int:
        return len(self.parts)

    def template_mesh(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean shape (alpha = 0, rest pose): vertices (V, 3) float32, faces (F, 3) int64."""
        return self._X0.float(), self.faces

    def shape(self, alpha: torch.Tensor | None = None, pose: torch.Tensor | None = None) -> torch.Tensor:
        """Vertices of the shape ``X0 + sum_d alpha_d D_d`` with the parts rotated by ``pose``.

        Args:
            alpha: (D,) or (B, D) shape coefficients (None: zeros).
            pose: (P,) or (B, P) part angles in radians (None: rest pose).

        Returns:
            (V, 3) or (B, V, 3) float32 canonical-frame vertices (batched if either input is).
        """
        batched = any(x is not None and np.ndim(x) == 2 for x in (alpha, pose))
        alpha = _as_batch(alpha, self.n_alpha, "alpha")
        pose = _as_batch(pose, self.n_pose, "pose")
        B = max(alpha.shape[0], pose.shape[0])
        X = self._X0 + torch.einsum("bd,vdc->bvc", alpha.expand(B, -1), self._D)  # (B, V, 3)
        for p in range(self.n_pose):
            moving = self._moving[p]  # only the part's region rotates: elsewhere the angle is 0
            angle = pose.expand(B, -1)[:, p:p + 1] * self._weights[p, moving]  # (B, V_p)
            X[:, moving] = self._pivots[p] + axis_angle_rotate(X[:, moving] - self._pivots[p], self._axes[p],
                                                               angle)
        X = X.float()
        return X if batched else X[0]

    def keypoints_on(self, vertices: torch.Tensor) -> torch.Tensor:
        """(..., V, 3) mesh vertices -> (..., K, 3) keypoints, placed exactly on the mesh."""
        corners = vertices[..., self.faces[self.keypoint_faces], :]  # (..., K, 3, 3)
        return (self.keypoint_bary.to(vertices)[..., None] * corners).sum(-2)

    def camera_at(self, image_size: int) -> Camera:
        """The category camera for ``image_size`` pixels (focal length scales with the size)."""
        return replace(self.camera, focal=self.camera.focal * image_size / self.camera.image_size,
                       image_size=image_size)

    # --- the priors -------------------------------------------------------------------------
    def sample_instance(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Per-instance draws: ``alpha`` (D,) (per-image modes set later) and ``beta`` (T,)."""
        std = np.asarray(self.alpha_std)
        alpha = np.clip(rng.standard_normal(len(std)), -ALPHA_TRUNCATION, ALPHA_TRUNCATION) * std
        return alpha, rng.uniform(0.0, 1.0, self.texture_dim)

    def sample_image(self, rng: np.random.Generator, alpha_instance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-image draws: ``alpha`` with its per-image modes redrawn, and ``pose`` (P,)."""
        std = np.asarray(self.alpha_std)
        fresh = np.clip(rng.standard_normal(len(std)), -ALPHA_TRUNCATION, ALPHA_TRUNCATION) * std
        alpha = np.where(np.asarray(self.alpha_per_image, dtype=bool), fresh, alpha_instance)
        pose = np.array([rng.uniform(*p.angle_range) for p in self.parts])
        return alpha, pose

    # --- a user's mesh ----------------------------------------------------------------------
    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, keypoints: dict | int | None = None,
                  camera: str | Camera = "perspective", viewpoint: Viewpoint | None = None,
                  name: str = "mesh", centre=None) -> "Category":
        """Turns a triangle mesh into a rigid category (no deformation fields).

        Any mesh that surrounds a point works: closed or open, one part or many (a
        ``trimesh.Scene`` is merged). The rendered shape is the mesh's *radial hull*
        (``data_synth.meshes``): ``X0(kappa)`` is the farthest crossing of the ray from the centre
        in direction ``kappa`` with any triangle, and rays through holes are capped smoothly. It is
        the mesh itself exactly when the mesh is star-shaped about the centre (convex shapes, most
        blobby ones); otherwise whatever a ray meets before its last crossing is lost: a cup's
        inside, a through-hole, the inner faces of overlapping parts, a limb's side hidden from
        the centre (``meshes.hull_loss`` measures it). Casting the 2562 rays costs time in
        proportion to the faces (about 10 s for 20k faces on one core): decimate a larger mesh
        first.

        Args:
            mesh: a ``trimesh.Trimesh`` (load files with ``trimesh.load(path, process=False)``).
            keypoints: ``{name: (3,) point}`` in mesh coordinates (a keypoint's ``kappa`` is the
                direction from the centre to the point, so a point must be finite and away from
                the centre); an int ``K``: ``K`` well-spread points of the radial hull
                (``meshes.farthest_point_keypoints``); None: ``meshes.DEFAULT_KEYPOINTS`` of them.
            camera: ``"perspective"`` or ``"orthographic"`` (the default camera of that model,
                moved back to fit the shape: ``meshes.fitted_camera``), or a ``Camera`` (as is).
            viewpoint: defaults to full azimuth, elevation in [-10, 30] degrees.
            name: the category name.
            centre: (3,) the point rays are cast from, in mesh coordinates; None:
                ``meshes.radial_hull`` picks it (the volume centroid of a closed mesh, else the
                surface's; the largest part's if rays from there miss).

        Raises:
            MeshError: a mesh that cannot work (empty, non-finite, flat, or parts that do not
                surround the centre); the message says what to do.
        """
        mesh = as_trimesh(mesh)
        check_mesh(mesh)
        if centre is not None:
            centre = torch.as_tensor(np.asarray(centre, dtype=np.float64))
            if tuple(centre.shape) != (3,) or not torch.isfinite(centre).all():
                raise ValueError(f"centre must be a finite (3,) point, got {centre.tolist()}.")
        kappa, faces = sphere_mesh()
        template = radial_hull(mesh, kappa, faces, centre)
        centre = template.centre
        radius = float(template.triangles.pow(2).sum(-1).mean().sqrt())
        if isinstance(keypoints, (int, np.integer)) and not isinstance(keypoints, bool) or keypoints is None:
            K = DEFAULT_KEYPOINTS if keypoints is None else int(keypoints)
            if not 0 <= K <= kappa.shape[0]:
                raise ValueError(f"keypoints as a count must be in [0, {kappa.shape[0]}], got {K}.")
            index = farthest_point_keypoints(template(kappa), K)
            names, kp = tuple(f"kp{n:02d}" for n in range(K)), kappa[index]
        else:
            kp = _mesh_keypoints(keypoints, centre, radius)
            names = tuple(keypoints) if keypoints else ()
        category = cls(name=name, template=template, camera=default_camera(camera),
                       viewpoint=viewpoint or Viewpoint(elevation=(-10.0, 30.0)),
                       texture=pattern_texture, texture_dim=3, keypoint_names=names, keypoint_kappa=kp)
        if not isinstance(camera, Camera):
            category.camera = fitted_camera(category.camera, float(category._X0.norm(dim=-1).max()))
        return category


CENTROID_TOLERANCE = 1e-6
"""A ``from_mesh`` keypoint closer to the centre than this fraction of the mesh's RMS radius
has no direction, hence no ``kappa``."""


def _mesh_keypoints(keypoints: dict | None, centroid: torch.Tensor, radius: float) -> torch.Tensor:
    """The (K, 3) float64 keypoints of ``from_mesh`` relative to the centroid, checked."""
    if not keypoints:
        return torch.zeros(0, 3, dtype=torch.float64)
    if not isinstance(keypoints, dict):
        raise ValueError(f"keypoints must be a dict {{name: (3,) point}} or an int count, got "
                         f"{type(keypoints).__name__}.")
    points = []
    for name, point in keypoints.items():
        try:
            p = torch.as_tensor(np.asarray(point, dtype=np.float64))
        except (TypeError, ValueError):
            raise ValueError(f"keypoint {name!r} must be a (3,) point, got {point!r}.") from None
        if tuple(p.shape) != (3,):
            raise ValueError(f"keypoint {name!r} must be a (3,) point, got shape {tuple(p.shape)}.")
        if not torch.isfinite(p).all():
            raise ValueError(f"keypoint {name!r} must be finite, got {p.tolist()}.")
        if (p - centroid).norm() <= CENTROID_TOLERANCE * radius:
            raise ValueError(f"keypoint {name!r} lies at the mesh's centroid {centroid.tolist()}, where it has no "
                             f"direction (kappa); place it on the surface.")
        points.append(p - centroid)
    return torch.stack(points)


def default_camera(camera: str | Camera) -> Camera:
    """A camera in which a unit-RMS-radius shape fills most of the image (64-pixel reference)."""
    if isinstance(camera, Camera):
        return camera
    if camera == "perspective":
        return Camera("perspective", focal=70.0, image_size=64, distance=4.0)
    if camera == "orthographic":
        return Camera("orthographic", focal=22.0, image_size=64, distance=4.0)
    raise ValueError(f"camera must be a Camera or one of {CAMERA_MODELS}, got {camera!r}.")


def _as_batch(x: torch.Tensor | None, n: int, name: str) -> torch.Tensor:
    if x is None:
        return torch.zeros(1, n, dtype=torch.float64)
    x = torch.as_tensor(x, dtype=torch.float64)
    x = x[None] if x.dim() == 1 else x
    if x.dim() != 2 or x.shape[1] != n:
        raise ValueError(f"{name} must have shape ({n},) or (B, {n}), got {tuple(x.shape)}.")
    return x
