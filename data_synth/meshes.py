"""A user's mesh on the unit sphere: its radial hull, default keypoints and a camera that fits it.

``Category.from_mesh`` turns any triangle soup that surrounds a point into a category. It casts a
ray from a *centre* ``c`` in every direction ``kappa`` and keeps the farthest crossing with any
triangle (all parts at once), so the template is the *radial hull*

    X0(kappa) = c + r(kappa) kappa,     r(kappa) = max { s > 0 : c + s kappa on the mesh },

a star-shaped closed surface, one-to-one with the sphere whatever the mesh's topology. Rays that
miss (through a hole, an open end, a gap between parts) get the smoothest radius over the hole
(harmonic interpolation on the sphere mesh), so holes are capped. What the radial hull loses:
everything a ray from the centre meets *before* its last crossing (inner faces, the inside of a
cup, a through-hole, a limb's hidden side) is bridged over, and a limb thinner than the sphere
mesh's spacing between directions (about 4 degrees seen from the centre) ends short of its tip or
breaks up; ``hull_loss`` measures the difference.

The pieces, in the order ``from_mesh`` uses them: ``load_mesh`` (files), ``check_mesh`` (named
errors for meshes that cannot work), ``mesh_centre`` and ``radial_hull`` (``RadialHull``),
``farthest_point_keypoints``, ``fitted_camera``.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import trimesh

from data_synth.cameras import Camera
from data_synth.shapes import locate_on_sphere, ray_triangle

MAX_MISSED_FRACTION = 1 / 3
"""At most this fraction of the rays from the centre may miss the mesh (they are capped); the
hex nut PyVista ships misses 28% through its hole. More means the mesh does not surround it."""
FLATNESS = 1e-6
"""A mesh thinner than this fraction of its extent in every direction is flat (one plane)."""
FIT_RADIUS = 1.4
"""The default cameras (``categories.default_camera``) see a normalised shape whole if its
bounding radius about its centre is at most this (with the default translation jitter);
``fitted_camera`` moves back for larger ones."""
DEFAULT_KEYPOINTS = 16
"""Default keypoint count of ``from_mesh`` (``farthest_point_keypoints``): the rigid teacher
needs 3 visible keypoints a view, and 16 spread points leave at least 3, and about 10, visible
in nearly every view of long, limbed and holed meshes (``tests/test_meshes.py``); 8 leave fewer
than 3 in up to a sixth of the views of a thin-limbed one."""


class MeshError(ValueError):
    """A mesh that ``from_mesh`` cannot turn into a category; the message says why and what to do."""


def as_trimesh(mesh) -> trimesh.Trimesh:
    """A ``trimesh.Trimesh``, or a ``trimesh.Scene`` (a ``.glb``, several objects) merged into one."""
    if isinstance(mesh, trimesh.Scene):
        parts = [g for g in mesh.dump() if isinstance(g, trimesh.Trimesh)] if mesh.geometry else []
        if not parts:
            raise MeshError("mesh is empty: the scene holds no triangle mesh.")
        return trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"mesh must be a trimesh.Trimesh (e.g. trimesh.load(path, process=False)), "
                         f"got {type(mesh).__name__}.")
    return mesh


MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")


def load_mesh(path) -> trimesh.Trimesh:
    """Reads a mesh file (``MESH_SUFFIXES``) with its vertex order kept; a scene is merged.

    Raises:
        MeshError: naming ``path``, if it is missing, of another kind, or unreadable.
    """
    path = Path(path)
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"{path}: not a mesh file, expected one of {', '.join(MESH_SUFFIXES)}.")
    if not path.is_file():
        raise MeshError(f"{path}: no such file.")
    try:
        mesh = trimesh.load(path, process=False)
    except Exception as error:  # trimesh raises many kinds for a damaged file
        raise MeshError(f"{path}: cannot be read as a mesh ({type(error).__name__}: {error}).") from None
    return as_trimesh(mesh)


def check_mesh(mesh: trimesh.Trimesh) -> None:
    """Raises ``MeshError`` for a mesh no radial hull can come from: empty, faces that index no
    vertex, vertices that are not finite, a single triangle, or all vertices in one plane."""
    vertices, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    if len(faces) == 0 or len(vertices) == 0:
        raise MeshError(f"mesh is empty ({len(vertices)} vertices, {len(faces)} faces); load a file with "
                        f"triangles (trimesh.load(path, process=False)).")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"mesh faces index vertices 0..{len(vertices) - 1}, got {faces.min()}..{faces.max()}.")
    bad = np.flatnonzero(~np.isfinite(vertices).all(1))
    if len(bad):
        raise MeshError(f"mesh vertices must be finite: {len(bad)} are not (vertex {bad[0]} is "
                        f"{vertices[bad[0]].tolist()}); drop the faces that use them "
                        f"(mesh.update_faces(np.isfinite(mesh.vertices).all(1)[mesh.faces].all(1))).")
    if len(faces) == 1:
        raise MeshError("mesh is a single flat triangle: it has no volume to see from every view; "
                        "give the category a solid or a surface that encloses a point.")
    used = vertices[np.unique(faces)]
    spread = np.linalg.svd(used - used.mean(0), compute_uv=False)  # (3,) extents along the principal axes
    if spread[-1] <= FLATNESS * spread[0]:
        raise MeshError(f"mesh is flat: all its {len(used)} vertices lie in one plane, so it has no volume to "
                        f"see from every view; give it thickness (e.g. trimesh.creation.extrude_polygon) "
                        f"or use a solid.")


def mesh_centre(mesh: trimesh.Trimesh) -> torch.Tensor:
    """(3,) float64 the centre rays are cast from: the volume centroid of a closed mesh with a
    volume, else the area-weighted centroid of the surface (which needs no volume)."""
    scale = float(np.ptp(mesh.vertices, axis=0).max())
    if mesh.is_watertight and abs(float(mesh.volume)) > FLATNESS * scale ** 3:
        return torch.tensor(np.asarray(mesh.center_mass), dtype=torch.float64)
    area = np.asarray(mesh.area_faces)
    centre = (np.asarray(mesh.triangles).mean(1) * area[:, None]).sum(0) / area.sum()
    return torch.tensor(centre, dtype=torch.float64)


def radial_hull(mesh: trimesh.Trimesh, kappa: torch.Tensor, faces: torch.Tensor, centre=None) -> "RadialHull":
    """The ``RadialHull`` of a checked mesh about ``centre``, or by default about ``mesh_centre``;
    if too many rays miss from there (the centroid of an L or a C lies outside it), about the
    centre of the mesh's largest part by area, when that one works."""
    if centre is not None:
        return RadialHull(mesh, centre, kappa, faces)
    try:
        return RadialHull(mesh, mesh_centre(mesh), kappa, faces)
    except MeshError as error:
        parts = mesh.split(only_watertight=False)
        if len(parts) < 2:
            raise
        largest = max(parts, key=lambda part: part.area)
        try:
            return RadialHull(mesh, mesh_centre(largest), kappa, faces)
        except MeshError:
            raise error from None


def farthest_hits(triangles: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Distance to the farthest crossing of rays from the origin with triangles.

    Args:
        triangles: (F, 3, 3) float64 triangle corners.
        directions: (..., 3) unit ray directions.

    Returns:
        (...,) distances, ``-1`` where a ray misses every triangle.
    """
    d = directions.reshape(-1, 3).double()
    out = torch.empty(d.shape[0], dtype=torch.float64)
    chunk = max(1, 1_000_000 // triangles.shape[0])
    for s in range(0, d.shape[0], chunk):
        ray = d[s:s + chunk, None, :]  # (n, 1, 3)
        hits = ray_triangle(torch.zeros_like(ray), ray, triangles)  # (n, F)
        out[s:s + chunk] = torch.where(hits.isinf(), torch.full_like(hits, -1.0), hits).max(-1).values
    return out.reshape(directions.shape[:-1])


def harmonic_fill(values: torch.Tensor, known: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(V,) ``values`` with the unknown vertices replaced by the harmonic interpolation of the
    known ones on the mesh graph (each unknown vertex is the mean of its neighbours)."""
    V = values.shape[0]
    edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = torch.zeros(V, V, dtype=torch.float64)
    A[edges[:, 0], edges[:, 1]] = 1.0
    A[edges[:, 1], edges[:, 0]] = 1.0
    u, k = ~known, known
    L_uu = torch.diag(A[u].sum(1)) - A[u][:, u]  # graph Laplacian restricted to the unknowns
    out = values.clone()
    out[u] = torch.linalg.solve(L_uu, A[u][:, k] @ values[k])
    return out


class RadialHull:
    """The radial hull of a mesh about ``centre`` as a template map (see the module docstring).

    Args:
        mesh: a checked ``trimesh.Trimesh`` (``check_mesh``).
        centre: (3,) float64 ray origin.
        kappa: (V, 3) float64 sphere-mesh vertices, faces (F, 3): where the radius is tabulated
            and holes are filled.

    Raises:
        MeshError: if more than ``MAX_MISSED_FRACTION`` of the rays miss the mesh.
    """

    def __init__(self, mesh: trimesh.Trimesh, centre: torch.Tensor, kappa: torch.Tensor, faces: torch.Tensor):
        self.centre, self.kappa, self.faces = centre, kappa, faces
        self.triangles = torch.tensor(np.asarray(mesh.triangles), dtype=torch.float64) - centre  # (F, 3, 3)
        r = farthest_hits(self.triangles, kappa)  # (V,)
        hit = r > 0
        missed = 1.0 - float(hit.double().mean())
        self.missed_fraction = missed
        if missed > MAX_MISSED_FRACTION:
            raise MeshError(f"from_mesh: {missed:.0%} of the rays from the centre {centre.tolist()} miss the mesh "
                            f"(at most {MAX_MISSED_FRACTION:.0%} may: holes are capped), so its parts do not "
                            f"surround the centre (the mesh is not star-shaped about it). Pass centre= a point "
                            f"the surface surrounds, or give the category one object at a time.")
        self.radius = r if bool(hit.all()) else harmonic_fill(r, hit, faces)  # (V,)

    def __call__(self, kappa: torch.Tensor) -> torch.Tensor:
        """(..., 3) unit directions -> (..., 3) points ``c + r(kappa) kappa`` in mesh coordinates."""
        if kappa.shape == self.kappa.shape and torch.equal(kappa, self.kappa):
            return self.centre + kappa * self.radius[:, None]
        r = farthest_hits(self.triangles, kappa)
        if (r <= 0).any():  # through a hole: the capped radius, interpolated on the sphere mesh
            flat = kappa.reshape(-1, 3).double()
            missed = (r <= 0).reshape(-1)
            face, bary = locate_on_sphere(flat[missed], self.kappa, self.faces)
            r = r.reshape(-1).clone()
            r[missed] = (bary * self.radius[self.faces[face]]).sum(-1)
            r = r.reshape(kappa.shape[:-1])
        return self.centre + kappa * r[..., None]


def farthest_point_keypoints(points: torch.Tensor, K: int) -> torch.Tensor:
    """(K,) indices of ``K`` well-spread points among (V, 3) ``points``: farthest-point sampling,
    started at the point farthest from the points' mean (the lowest index among ties), so the
    same mesh always gives the same keypoints. On a radial hull the first picks are the tips of
    limbs and the corners; later ones fill the surface evenly."""
    if K == 0:
        return torch.zeros(0, dtype=torch.int64)
    chosen = [int((points - points.mean(0)).norm(dim=-1).argmax())]
    nearest = (points - points[chosen[0]]).norm(dim=-1)  # (V,) distance to the chosen set
    for _ in range(K - 1):
        chosen.append(int(nearest.argmax()))
        nearest = torch.minimum(nearest, (points - points[chosen[-1]]).norm(dim=-1))
    return torch.tensor(chosen, dtype=torch.int64)


def fitted_camera(camera: Camera, radius: float) -> Camera:
    """``camera`` moved back for a normalised shape of bounding radius ``radius`` > ``FIT_RADIUS``.

    Perspective: the distance scales by ``s = radius / FIT_RADIUS`` and the focal length stays,
    so the bounding sphere projects to the size it has at ``FIT_RADIUS``. Orthographic: the focal
    length scales by ``1 / s`` (and the distance by ``s``). Either way a long limb stays in front
    of the camera and inside the image under any allowed translation jitter.
    """
    s = max(1.0, radius / FIT_RADIUS)
    if s == 1.0:
        return camera
    focal = camera.focal if camera.model == "perspective" else camera.focal / s
    return replace(camera, focal=focal, distance=camera.distance * s)


def hull_loss(mesh: trimesh.Trimesh, hull: trimesh.Trimesh, n: int = 4000, seed: int = 0) -> dict:
    """What the radial hull loses: distances between ``n`` random points of each surface.

    Args:
        mesh: the user's mesh.
        hull: its radial hull in mesh coordinates, e.g. ``trimesh.Trimesh(category.
            template_design_vertices, category.faces)``.

    Returns:
        ``{"mesh_to_hull", "hull_to_mesh"}``: mean distance from a point of one surface to the
        nearest sample of the other, as fractions of the mesh's bounding-box diagonal. A large
        ``mesh_to_hull`` means surface the hull bridges over (concavities, inner faces).
    """
    extent = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    P = torch.tensor(np.asarray(trimesh.sample.sample_surface(mesh, n, seed=seed)[0]), dtype=torch.float64)
    H = torch.tensor(np.asarray(trimesh.sample.sample_surface(hull, n, seed=seed)[0]), dtype=torch.float64)
    d = torch.cdist(P, H)  # (n, n)
    return {"mesh_to_hull": float(d.min(1).values.mean()) / extent,
            "hull_to_mesh": float(d.min(0).values.mean()) / extent}
