"""The one frame convention of paintlab, and the direction arithmetic built on it.

The sample plane is z = 0 with normal n = +z. ``wi`` points from the surface towards
the light, ``wo`` towards the camera; both are unit vectors. The half vector is
``h = (wi + wo) / |wi + wo|``. Every function here takes and returns arrays shaped
``(..., 3)`` for directions and ``(...)`` for angles, and broadcasts.

References
----------
[Rusinkiewicz1998] S. Rusinkiewicz, "A New Change of Variables for Efficient BRDF
    Representation", EGWR 1998.
"""

from __future__ import annotations

import numpy as np


def normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along ``v`` (..., 3); a zero vector stays zero."""
    v = np.asarray(v, dtype=float)
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, length, out=np.zeros_like(v), where=length > 0)


def half_vector(wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """Half vector h of (wi, wo), both (..., 3) unit vectors."""
    return normalize(np.asarray(wi, float) + np.asarray(wo, float))


def directions_from_points(
    light_m: np.ndarray, camera_m: np.ndarray, points_m: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """wi and wo at surface points for a light and a camera at finite distance.

    Parameters
    ----------
    light_m, camera_m : array (..., 3)
        Positions in metres in the sample frame.
    points_m : array (..., 3)
        Surface points in metres (z = 0 for the sample plane).
    """
    return normalize(light_m - points_m), normalize(camera_m - points_m)


def pixel_centres_m(size_m: tuple[float, float], resolution: tuple[int, int]) -> np.ndarray:
    """Centres of the rectified pixels on the sample plane, shape (H, W, 3).

    Column i, row j has centre x = (i + 0.5) sx / W - sx / 2, y = sy / 2 - (j + 0.5) sy / H
    (the bundle v1 contract).
    """
    width, height = resolution
    sx, sy = size_m
    x = (np.arange(width) + 0.5) * sx / width - sx / 2
    y = sy / 2 - (np.arange(height) + 0.5) * sy / height
    xx, yy = np.meshgrid(x, y)
    return np.stack([xx, yy, np.zeros_like(xx)], axis=-1)


def rusinkiewicz(wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """Half/difference angles (theta_h, theta_d, phi_d) of [Rusinkiewicz1998].

    Range: theta_h in [0, pi/2], theta_d in [0, pi/2], phi_d folded to [0, pi/2] using
    reciprocity (phi_d ~ phi_d + pi) and isotropic mirror symmetry (phi_d ~ -phi_d).
    Returns an array (..., 3).
    """
    wi = np.asarray(wi, float)
    h = half_vector(wi, wo)
    theta_h = np.arccos(np.clip(h[..., 2], -1.0, 1.0))
    cos_d = np.clip(np.sum(wi * h, axis=-1), -1.0, 1.0)
    theta_d = np.arccos(cos_d)
    # Rotate wi into the frame where h is the pole: first about z by -phi_h, then
    # about y by -theta_h.
    phi_h = np.arctan2(h[..., 1], h[..., 0])
    cp, sp = np.cos(phi_h), np.sin(phi_h)
    x1 = cp * wi[..., 0] + sp * wi[..., 1]
    y1 = -sp * wi[..., 0] + cp * wi[..., 1]
    z1 = wi[..., 2]
    ct, st = np.cos(theta_h), np.sin(theta_h)
    x2 = ct * x1 - st * z1
    phi_d = np.abs(np.arctan2(y1, x2))  # in [0, pi], mirror symmetry applied
    phi_d = np.where(phi_d > np.pi / 2, np.pi - phi_d, phi_d)  # reciprocity
    return np.stack([theta_h, theta_d, phi_d], axis=-1)


def half_diff(wi: np.ndarray, wo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(theta_h, theta_d) in radians: the coordinates of the compact colour table."""
    h = half_vector(wi, wo)
    theta_h = np.arccos(np.clip(h[..., 2], -1.0, 1.0))
    theta_d = np.arccos(np.clip(np.sum(np.asarray(wi, float) * h, axis=-1), -1.0, 1.0))
    return theta_h, theta_d


def refract_into(w: np.ndarray, ior: float) -> np.ndarray:
    """Direction inside a dielectric layer of index ``ior`` for an outside direction w.

    Both point away from the surface (upper hemisphere): the refracted vector keeps
    the tangential direction with its sine divided by ``ior`` (Snell).
    """
    w = np.asarray(w, float)
    tangential = w[..., :2] / ior
    z = np.sqrt(np.clip(1.0 - np.sum(tangential**2, axis=-1), 0.0, 1.0))
    return np.concatenate([tangential, z[..., None]], axis=-1)


def fresnel_dielectric(cos_outside: np.ndarray, ior: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance at a dielectric interface (exact, not Schlick).

    Domain: cos_outside in [0, 1], the cosine to the normal on the outside (air) side.
    Range: [0, 1].
    """
    ci = np.clip(cos_outside, 0.0, 1.0)
    st2 = (1.0 - ci**2) / ior**2
    ct = np.sqrt(np.clip(1.0 - st2, 0.0, 1.0))
    rs = (ci - ior * ct) / (ci + ior * ct)
    rp = (ior * ci - ct) / (ior * ci + ct)
    return 0.5 * (rs**2 + rp**2)


def fibonacci_hemisphere(count: int, *, max_theta_rad: float) -> np.ndarray:
    """``count`` unit vectors spread evenly over the cap theta <= max_theta (Fibonacci).

    Returns (count, 3), ordered from the zenith outwards.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    golden = np.pi * (3.0 - np.sqrt(5.0))
    k = np.arange(count) + 0.5
    cos_min = np.cos(max_theta_rad)
    z = 1.0 - (1.0 - cos_min) * k / count
    r = np.sqrt(1.0 - z**2)
    phi = golden * np.arange(count)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def uniform_cap_directions(
    rng: np.random.Generator, count: int, *, max_theta_rad: float
) -> np.ndarray:
    """Random directions uniform in solid angle over the cap theta <= max_theta, (count, 3)."""
    cos_min = np.cos(max_theta_rad)
    z = rng.uniform(cos_min, 1.0, count)
    phi = rng.uniform(0.0, 2 * np.pi, count)
    r = np.sqrt(1.0 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)
