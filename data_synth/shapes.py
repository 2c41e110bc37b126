"""Closed surfaces as maps from the unit sphere: the building blocks of the built-in categories.

A category's template is a map ``X0: S^2 -> R^3`` evaluated at canonical coordinates ``kappa``
(paper Sec. 3.1). When the map is smooth and one-to-one, the sphere mesh it is applied to
becomes a closed surface without folds, and ``kappa`` indexes its points. Three constructions
keep the map one-to-one, and every built-in shape is a composition of them:

1. *Radial maps* ``X(kappa) = r(kappa) kappa`` with ``r > 0`` (star-shaped surfaces):
   ``radial_ellipsoid``, bumps added to ``r`` (``angular_bump``), and the outer boundary of an
   implicit solid seen from the origin (``radial_hull``).
2. *Invertible linear maps* and small smooth displacements applied on top.
3. *Limbs* (``Limb``): a spherical cap is pulled out into a tube along an axis, like a finger
   of a glove (wings, beak, tail, legs).

Design frame (``minic3dm/conventions.md``): ``+x`` right, ``+y`` down, ``+z`` away from the
camera, so the front of a shape faces ``-z``. Angles in the ``(yaw, pitch)`` chart are measured
from the front: ``yaw`` towards ``+x``, ``pitch`` towards ``+y`` (down).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

Map = Callable[[torch.Tensor], torch.Tensor]


def normalize(v: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Scales (..., 3) vectors to unit length."""
    return v / v.norm(dim=-1, keepdim=True).clamp(min=eps)


def smoothstep(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """C1 ramp from 0 (x <= lo) to 1 (x >= hi); ``lo > hi`` gives the falling ramp."""
    s = ((x - lo) / (hi - lo)).clamp(0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def direction(yaw_deg: float, pitch_deg: float) -> torch.Tensor:
    """(3,) float64 unit vector at ``(yaw, pitch)`` degrees from the front direction ``-z``."""
    y, p = math.radians(yaw_deg), math.radians(pitch_deg)
    return torch.tensor([math.sin(y) * math.cos(p), math.sin(p), -math.cos(y) * math.cos(p)],
                        dtype=torch.float64)


def yaw_pitch(kappa: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(yaw, pitch)`` chart of (..., 3) unit vectors, in degrees (inverse of ``direction``)."""
    yaw = torch.rad2deg(torch.atan2(kappa[..., 0], -kappa[..., 2]))
    pitch = torch.rad2deg(torch.asin(kappa[..., 1].clamp(-1.0, 1.0)))
    return yaw, pitch


def angular_bump(kappa: torch.Tensor, yaw: float, pitch: float, sigma_yaw: float,
                 sigma_pitch: float) -> torch.Tensor:
    """Gaussian bump in the (yaw, pitch) chart, 1 at its centre: (..., 3) -> (...,).

    Meant for features on the front half (|yaw| < 120 deg), away from the chart's seam at the
    back and its poles.
    """
    k_yaw, k_pitch = yaw_pitch(kappa)
    return torch.exp(-0.5 * (((k_yaw - yaw) / sigma_yaw) ** 2 + ((k_pitch - pitch) / sigma_pitch) ** 2))


def cap_weight(kappa: torch.Tensor, centre: torch.Tensor, inner_deg: float, outer_deg: float) -> torch.Tensor:
    """Smooth indicator of a spherical cap: 1 within ``inner_deg`` of ``centre``, 0 beyond ``outer_deg``."""
    angle = torch.rad2deg(torch.acos((kappa @ centre.to(kappa)).clamp(-1.0, 1.0)))
    return smoothstep(angle, outer_deg, inner_deg)


def radial_ellipsoid(kappa: torch.Tensor, semi_axes, rotation: torch.Tensor | None = None) -> torch.Tensor:
    """Point of an origin-centred ellipsoid in direction ``kappa``: (..., 3) -> (..., 3).

    Args:
        kappa: (..., 3) unit directions.
        semi_axes: the three semi-axes in the ellipsoid's own frame.
        rotation: optional (3, 3) rotation from the ellipsoid's frame to the design frame.
    """
    k = kappa if rotation is None else kappa @ rotation.to(kappa)  # components in the ellipsoid frame
    r = 1.0 / (k / torch.as_tensor(semi_axes, dtype=kappa.dtype)).norm(dim=-1, keepdim=True)
    return r * kappa


def superellipsoid(points: torch.Tensor, centre, half_size, exponent: float) -> torch.Tensor:
    """Level function of a superellipsoid (a rounded box for large exponents): <= 1 inside.

    Args:
        points: (..., 3) design-frame points.
        centre, half_size: its centre and its half-extents along x, y, z.
        exponent: 2 gives an ellipsoid; larger values give flatter faces and sharper edges.
    """
    d = (points - torch.as_tensor(centre, dtype=points.dtype)).abs() / torch.as_tensor(half_size, dtype=points.dtype)
    return (d ** exponent).sum(-1) ** (1.0 / exponent)


def radial_hull(level: Map, kappa: torch.Tensor, r_max: float, n_steps: int = 128,
                n_bisect: int = 40) -> torch.Tensor:
    """Outer boundary of the solid ``{p : level(p) <= 1}`` seen from the origin.

    ``X(kappa) = r(kappa) kappa`` with ``r`` the farthest boundary crossing on the ray of
    direction ``kappa``: found by marching ``n_steps`` samples out to ``r_max`` and bisecting
    the last inside-to-outside crossing. The result is star-shaped, hence one-to-one; where the
    solid is not star-shaped about the origin, the hull bridges the hidden concavity.

    Args:
        level: (..., 3) -> (...,) level function, <= 1 inside; the origin must be inside.
        kappa: (..., 3) unit directions.
        r_max: a radius the solid does not reach.

    Returns:
        (..., 3) surface points.
    """
    r = torch.linspace(0.0, r_max, n_steps + 1, dtype=kappa.dtype)[1:]  # (S,)
    inside = level(kappa[..., None, :] * r[:, None]) <= 1.0  # (..., S)
    if not inside[..., 0].all():
        raise ValueError("radial_hull: the origin must lie inside the solid.")
    if inside[..., -1].any():
        raise ValueError(f"radial_hull: the solid reaches r_max={r_max}; increase it.")
    last = (inside * torch.arange(1, n_steps + 1)).argmax(-1)  # (...,) last inside sample
    lo, hi = r[last], r[last + 1]
    for _ in range(n_bisect):
        mid = 0.5 * (lo + hi)
        inside_mid = level(kappa * mid[..., None]) <= 1.0
        lo, hi = torch.where(inside_mid, mid, lo), torch.where(inside_mid, hi, mid)
    return kappa * lo[..., None]


@dataclass
class Limb:
    """A spherical cap of ``base`` pulled out into a tube: ``X = base + beta(tau) (L - base)``.

    Inside the cap of angular radius ``cap_deg`` around ``centre``, a direction ``kappa`` at
    angle ``s`` from the centre and angle ``phi`` around it gets the limb coordinates
    ``tau = 1 - s / cap`` (0 on the cap's rim, 1 at its centre) and ``phi``, and the tube point

        L = p0 + tau * length * axis + rho(tau) (cos(phi) width e1 + sin(phi) thickness e2),
        rho(tau) = (1 - tau^exponent)^(1 / exponent)

    where ``p0 = base(centre)`` is the root, ``e1 = across`` and ``e2 = axis x e1`` (both
    normalised). The profile ``rho`` closes the tube at the tip (``tau = 1``): exponent 1 gives
    a cone, 2 a half-ellipsoid, larger values a rounded cylinder. ``beta = smoothstep(tau, 0,
    blend)`` blends the tube into the base surface near the rim. Rings of constant ``tau`` lie in
    parallel planes spanned by ``e1, e2``, shifted along the axis (sheared when ``across`` is not
    orthogonal to it), so the limb is one-to-one as long as it leaves the base outwards without
    touching it again.

    Attributes:
        base: the map being extended, (..., 3) unit -> (..., 3) design points.
        centre: (3,) unit cap centre; its ``kappa`` becomes the limb's tip.
        cap_deg: cap radius in degrees.
        axis: (3,) direction of the limb (normalised here).
        length, width, thickness: tube length and cross-section semi-axes at the root.
        across: (3,) direction of the ``width`` semi-axis (not parallel to ``axis``).
        exponent: profile exponent (see above).
        blend: the part of the cap (in ``tau``) that blends into the base.
    """

    base: Map
    centre: torch.Tensor
    cap_deg: float
    axis: torch.Tensor
    length: float
    width: float
    thickness: float
    across: torch.Tensor
    exponent: float = 2.0
    blend: float = 0.3

    def __post_init__(self):
        c = normalize(torch.as_tensor(self.centre, dtype=torch.float64))
        a = normalize(torch.as_tensor(self.axis, dtype=torch.float64))
        e1 = normalize(torch.as_tensor(self.across, dtype=torch.float64))
        e2 = normalize(torch.linalg.cross(a, e1))
        u1 = normalize(e1 - (e1 @ c) * c)  # the cap direction that maps to e1
        self.centre, self.axis = c, a
        self._e = torch.stack([e1, e2])  # (2, 3) cross-section axes
        self._u = torch.stack([u1, torch.linalg.cross(c, u1)])  # (2, 3) matching cap axes

    def tau(self, kappa: torch.Tensor) -> torch.Tensor:
        """(..., 3) -> (...,) limb coordinate: 1 at the tip, 0 on the cap's rim and beyond."""
        s = torch.acos((kappa @ self.centre.to(kappa)).clamp(-1.0, 1.0))
        return (1.0 - s / math.radians(self.cap_deg)).clamp(min=0.0)

    def weight(self, kappa: torch.Tensor) -> torch.Tensor:
        """(...,) smooth region weight of the limb: 1 on the tube, 0 off the cap (articulation)."""
        return smoothstep(self.tau(kappa), 0.0, self.blend)

    def kappa_at(self, tau: float, phi_deg: float) -> torch.Tensor:
        """(3,) canonical coordinate of the limb point at ``(tau, phi)``: places keypoints."""
        s = (1.0 - tau) * math.radians(self.cap_deg)
        phi = math.radians(phi_deg)
        return math.cos(s) * self.centre + math.sin(s) * (math.cos(phi) * self._u[0] + math.sin(phi) * self._u[1])

    def __call__(self, kappa: torch.Tensor) -> torch.Tensor:
        X = self.base(kappa)
        tau = self.tau(kappa)[..., None]  # (..., 1)
        c, u, e = (v.to(kappa) for v in (self.centre, self._u, self._e))
        tangent = normalize(kappa - (kappa @ c)[..., None] * c)  # (..., 3) direction of phi
        cos_sin = tangent @ u.T  # (..., 2) = (cos phi, sin phi)
        rho = (1.0 - tau.clamp(max=1.0) ** self.exponent).clamp(min=0.0) ** (1.0 / self.exponent)
        section = cos_sin[..., :1] * self.width * e[0] + cos_sin[..., 1:] * self.thickness * e[1]
        root = self.base(c)
        L = root + tau * self.length * self.axis.to(kappa) + rho * section
        beta = smoothstep(tau, 0.0, self.blend)
        return X + beta * (L - X)


def ray_triangle(origins: torch.Tensor, directions: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """Ray parameter ``s`` where rays ``o + s d`` cross triangles (Moller-Trumbore), broadcasting.

    Used to cast rays at meshes (``Category.from_mesh``, keypoint visibility).

    Args:
        origins, directions: (..., 3) rays.
        triangles: (..., 3, 3) corners, broadcastable against the rays.

    Returns:
        (...) ray parameter of the crossing, ``inf`` where the ray misses the triangle
        (crossings at ``s <= 0``, behind the origin, count as misses).
    """
    v0 = triangles[..., 0, :]
    e1, e2 = triangles[..., 1, :] - v0, triangles[..., 2, :] - v0
    directions, e2 = torch.broadcast_tensors(directions, e2)
    p = torch.linalg.cross(directions, e2, dim=-1)
    det = (e1 * p).sum(-1)
    ok = det.abs() > 1e-12
    inv = 1.0 / torch.where(ok, det, torch.ones_like(det))
    o, e1 = torch.broadcast_tensors(origins - v0, e1)
    u = (o * p).sum(-1) * inv
    q = torch.linalg.cross(o, e1, dim=-1)
    v = (directions * q).sum(-1) * inv
    s = (e2 * q).sum(-1) * inv
    eps = 1e-9
    hit = ok & (u >= -eps) & (v >= -eps) & (u + v <= 1.0 + eps) & (s > 0)
    return torch.where(hit, s, torch.full_like(s, float("inf")))


def locate_on_sphere(points: torch.Tensor, kappa: torch.Tensor, faces: torch.Tensor):
    """Face of the sphere mesh hit by each ray from the centre towards ``points`` (K, 3).

    Returns (K,) face indices and (K, 3) barycentric weights ``b`` (sum 1, >= 0) such that the
    ray through ``sum_i b_i kappa_{f_i}`` has direction ``points``.
    """
    if points.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64), torch.zeros(0, 3, dtype=torch.float64)
    corners = kappa[faces].transpose(1, 2)  # (F, 3, 3), columns are the corners
    w = torch.linalg.solve(corners[None], points[:, None, :, None]).squeeze(-1)  # (K, F, 3)
    score = w.min(-1).values  # >= 0 for the face whose cone contains the ray
    face = score.argmax(-1)  # (K,)
    w = w[torch.arange(points.shape[0]), face]
    return face, w / w.sum(-1, keepdim=True)
