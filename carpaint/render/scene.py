"""Scenes of the renderer: a pinhole camera and one convex shape (a sphere, a curved car-body panel).

Both shapes are convex and alone in their environment, so nothing shadows the
environment map but the surface's own horizon: a hit point sees every direction of its
upper hemisphere. That is why the integrator needs no ray tracing beyond the camera ray.

Each shape intersects rays in closed form and returns, per hit, the point, the shading
frame (normal n, tangent t, bitangent b = n x t, right-handed), surface coordinates in
metres (the flake texture's parametrisation: arc lengths), and the distance.

* :class:`Sphere` - centre, radius; surface coordinates (R phi sin(theta), R theta), the
  tangent along increasing phi.
* :class:`Panel` - a doubly curved panel like a bonnet: z = z0 - x^2 / (2 Rx) - y^2 / (2 Ry)
  over |x| <= a, |y| <= b (a paraboloid cap, convex); surface coordinates (x, y).

:data:`SCENES` names the standard set-ups (``docs/rendering.md``).

Domain: metres, world frame with +z up (as the environment maps).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from carpaint.frame import normalize


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: position, target, up, horizontal field of view and (W, H) pixels."""

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_deg: float = 30.0
    resolution: tuple[int, int] = (128, 128)

    def __post_init__(self):
        if not 0 < self.fov_deg < 180:
            raise ValueError(f"fov_deg must be in (0, 180), got {self.fov_deg}")
        if min(self.resolution) < 1:
            raise ValueError(f"resolution must be positive, got {self.resolution}")

    def with_resolution(self, resolution: tuple[int, int]) -> Camera:
        return Camera(self.origin, self.target, self.up, self.fov_deg, tuple(resolution))

    @property
    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        forward = normalize(np.subtract(self.target, self.origin))
        right = normalize(np.cross(forward, self.up))
        return forward, right, np.cross(right, forward)

    @property
    def pixel_angle_rad(self) -> float:
        return 2 * np.tan(np.deg2rad(self.fov_deg) / 2) / self.resolution[0]

    def rays(self, rows: np.ndarray, cols: np.ndarray, jitter: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray origins and unit directions (N, 3) through pixels (rows, cols) at sub-pixel jitter (N, 2)."""
        width, height = self.resolution
        forward, right, up = self.basis
        scale = np.tan(np.deg2rad(self.fov_deg) / 2)
        x = ((cols + jitter[:, 0]) / width * 2 - 1) * scale
        y = (1 - (rows + jitter[:, 1]) / height * 2) * scale * height / width
        d = normalize(forward + x[:, None] * right + y[:, None] * up)
        return np.broadcast_to(np.asarray(self.origin, float), d.shape), d


@dataclass(frozen=True)
class Hit:
    """Per-ray intersection data; rows where ``hit`` is False are undefined."""

    hit: np.ndarray  # (N,) bool
    distance: np.ndarray  # (N,) metres
    point: np.ndarray  # (N, 3)
    normal: np.ndarray  # (N, 3)
    tangent: np.ndarray  # (N, 3)
    uv_m: np.ndarray  # (N, 2) surface coordinates in metres

    def to_local(self, w: np.ndarray) -> np.ndarray:
        """World directions (N, 3) in the shading frame (t, b, n)."""
        b = np.cross(self.normal, self.tangent)
        return np.stack([np.sum(w * self.tangent, -1), np.sum(w * b, -1), np.sum(w * self.normal, -1)], -1)

    def to_world(self, w: np.ndarray) -> np.ndarray:
        b = np.cross(self.normal, self.tangent)
        return w[:, :1] * self.tangent + w[:, 1:2] * b + w[:, 2:3] * self.normal


def _frame(normal: np.ndarray, tangent_guess: np.ndarray) -> np.ndarray:
    """A unit tangent orthogonal to the normal, from a guess (any vector not along n)."""
    t = tangent_guess - np.sum(tangent_guess * normal, -1, keepdims=True) * normal
    bad = np.linalg.norm(t, axis=-1) < 1e-9
    if bad.any():
        other = np.where(np.abs(normal[bad, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
        t[bad] = other - np.sum(other * normal[bad], -1, keepdims=True) * normal[bad]
    return normalize(t)


@dataclass(frozen=True)
class Sphere:
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.05

    def intersect(self, origin: np.ndarray, direction: np.ndarray) -> Hit:
        oc = origin - np.asarray(self.centre)
        b = np.sum(oc * direction, -1)
        c = np.sum(oc * oc, -1) - self.radius**2
        disc = b * b - c
        hit = disc >= 0
        t = -b - np.sqrt(np.where(hit, disc, 0.0))
        hit &= t > 0
        point = origin + t[:, None] * direction
        normal = normalize(point - np.asarray(self.centre))
        theta = np.arccos(np.clip(normal[:, 2], -1, 1))
        phi = np.arctan2(normal[:, 1], normal[:, 0])
        tangent = _frame(normal, np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], -1))
        uv = np.stack([self.radius * phi * np.sin(theta), self.radius * theta], -1)
        return Hit(hit, np.where(hit, t, np.inf), point, normal, tangent, uv)


@dataclass(frozen=True)
class Panel:
    """A convex bonnet-like panel: z = z0 - x^2/(2 Rx) - y^2/(2 Ry), |x| <= half_x, |y| <= half_y."""

    half_x: float = 0.35
    half_y: float = 0.25
    radius_x: float = 0.9
    radius_y: float = 1.6
    z0: float = 0.0

    def intersect(self, origin: np.ndarray, direction: np.ndarray) -> Hit:
        ox, oy, oz = origin[:, 0], origin[:, 1], origin[:, 2]
        dx, dy, dz = direction[:, 0], direction[:, 1], direction[:, 2]
        a = dx**2 / (2 * self.radius_x) + dy**2 / (2 * self.radius_y)
        b = dz + ox * dx / self.radius_x + oy * dy / self.radius_y
        c = oz - self.z0 + ox**2 / (2 * self.radius_x) + oy**2 / (2 * self.radius_y)
        disc = b * b - 4 * a * c
        ok = disc >= 0
        root = np.sqrt(np.where(ok, disc, 0.0))
        small = np.abs(a) < 1e-12
        safe_a = np.where(small, 1.0, a)
        # The first crossing from above (c > 0 for a camera above the surface).
        t1 = np.where(small, -c / np.where(np.abs(b) > 1e-12, b, 1e-12), (-b - root) / (2 * safe_a))
        t2 = np.where(small, np.inf, (-b + root) / (2 * safe_a))
        t = np.where(t1 > 0, t1, t2)
        point = origin + t[:, None] * direction
        inside = (np.abs(point[:, 0]) <= self.half_x) & (np.abs(point[:, 1]) <= self.half_y)
        hit = ok & (t > 0) & np.isfinite(t) & inside
        normal = normalize(np.stack([point[:, 0] / self.radius_x, point[:, 1] / self.radius_y,
                                     np.ones(len(t))], -1))
        tangent = _frame(normal, np.stack([np.ones(len(t)), np.zeros(len(t)), -point[:, 0] / self.radius_x], -1))
        return Hit(hit, np.where(hit, t, np.inf), point, normal, tangent, point[:, :2].copy())


@dataclass(frozen=True)
class Scene:
    name: str
    camera: Camera
    shape: Sphere | Panel

    def with_resolution(self, resolution: tuple[int, int]) -> Scene:
        return Scene(self.name, self.camera.with_resolution(resolution), self.shape)


SCENES = {
    # A 10 cm sphere from 30 cm: about 5 texels of 0.1 mm per pixel at 128 px (sparkle resolved).
    "sphere": Scene("sphere", Camera((0.0, -0.3, 0.12), (0.0, 0.0, 0.0), fov_deg=24.0), Sphere(radius=0.05)),
    # The same sphere from 3.2 m (the distant view): a pixel covers about 25 texels across.
    "sphere-far": Scene("sphere-far", Camera((0.0, -3.0, 1.2), (0.0, 0.0, 0.0), fov_deg=6.0), Sphere(radius=0.05)),
    # A bonnet seen from the front, from 1.2 m.
    "panel": Scene("panel", Camera((0.0, -1.0, 0.75), (0.0, 0.0, -0.05), fov_deg=40.0), Panel()),
}


def scene(name: str) -> Scene:
    try:
        return SCENES[name]
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; valid scenes: {', '.join(SCENES)}") from None
