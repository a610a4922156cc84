"""HDR environment maps: the project's own (a sunny sky, an overcast sky), lookup and importance sampling.

An environment map is an equirectangular (latitude-longitude) image of radiance
L(w) in the world frame, +z up (the sample frame of :mod:`carpaint.frame` with the
sample lying flat). Row r, column c covers

    theta in [r, r + 1] * pi / H      (from +z, the zenith)
    phi   in [c, c + 1] * 2 pi / W    (from +x towards +y)

and the radiance is constant over a texel (piecewise constant, no filtering), so that
importance sampling is exact: :meth:`EnvironmentMap.sample` draws a texel with
probability proportional to its luminance times its solid angle (marginal row, then
conditional column [PBRT4] 2D piecewise-constant distribution) and a direction uniform
in solid angle inside it; :meth:`EnvironmentMap.pdf` is that density per steradian.

Nothing can be downloaded, so the two maps the renderer ships are generated here,
deterministically, in closed form:

* :func:`sunny_sky` - a clear sky (blue at the zenith, brighter towards the horizon), a
  sun disc of 0.5 degree radius (enlarged from the real 0.27 so a small map resolves
  it) at a given elevation carrying most of the energy, like the paper's entrance map,
  and a grey ground;
* :func:`overcast_sky` - the CIE standard overcast sky, L(theta) = L_z (1 + 2 cos theta) / 3
  [CIE2003], and a darker ground.

Domain: directions (..., 3) unit vectors, world frame. Range: radiance, linear RGB,
arbitrary but consistent units (W / (sr m^2) per channel, up to a scale).

References
----------
[PBRT4] M. Pharr, W. Jakob, G. Humphreys, "Physically Based Rendering", 4th ed., 2023,
    sections A.5 (piecewise-constant 2D distributions) and 12.5 (image infinite lights).
[CIE2003] CIE S 011/E:2003, "Spatial Distribution of Daylight - CIE Standard General Sky"
    (type 1, the standard overcast sky).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from carpaint.bundle import write_exr

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709


@dataclass(frozen=True, eq=False)
class EnvironmentMap:
    """Radiance (H, W, 3) on the latitude-longitude grid above; ``name`` for reports."""

    radiance: np.ndarray
    name: str = "environment"

    def __post_init__(self):
        r = np.asarray(self.radiance, np.float64)
        if r.ndim != 3 or r.shape[2] != 3 or r.shape[0] < 2 or r.shape[1] < 2:
            raise ValueError(f"radiance must be (H, W, 3) with H, W >= 2, got shape {r.shape}")
        if not np.isfinite(r).all() or (r < 0).any():
            raise ValueError("radiance must be finite and non-negative")
        object.__setattr__(self, "radiance", r)

    @property
    def shape(self) -> tuple[int, int]:
        return self.radiance.shape[:2]

    def _texel(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        height, width = self.shape
        theta = np.arccos(np.clip(w[..., 2], -1.0, 1.0))
        phi = np.mod(np.arctan2(w[..., 1], w[..., 0]), 2 * np.pi)
        row = np.clip((theta / np.pi * height).astype(int), 0, height - 1)
        col = np.clip((phi / (2 * np.pi) * width).astype(int), 0, width - 1)
        return row, col

    def __call__(self, w: np.ndarray) -> np.ndarray:
        """Radiance (..., 3) arriving from directions w (..., 3)."""
        row, col = self._texel(np.asarray(w, float))
        return self.radiance[row, col]

    @cached_property
    def _distribution(self):
        height, width = self.shape
        edges = np.linspace(0.0, np.pi, height + 1)
        solid = (np.cos(edges[:-1]) - np.cos(edges[1:])) * (2 * np.pi / width)  # per texel of a row
        weight = (self.radiance @ LUMINANCE) * solid[:, None]
        total = weight.sum()
        if total <= 0:
            raise ValueError(f"environment map {self.name!r} is black: it cannot be importance sampled")
        row_cdf = np.concatenate([[0.0], np.cumsum(weight.sum(axis=1))]) / total
        col_cdf = np.concatenate([np.zeros((height, 1)), np.cumsum(weight, axis=1)], axis=1)
        row_sums = col_cdf[:, -1:]
        col_cdf = np.divide(col_cdf, row_sums, out=np.zeros_like(col_cdf), where=row_sums > 0)
        texel_pdf = weight / total / solid[:, None]  # per steradian, inside each texel
        return edges, row_cdf, col_cdf, texel_pdf

    def pdf(self, w: np.ndarray) -> np.ndarray:
        """Density per steradian of :meth:`sample` at directions w (..., 3)."""
        row, col = self._texel(np.asarray(w, float))
        return self._distribution[3][row, col]

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Directions from uniform numbers u (N, 2) in [0, 1): (w (N, 3), pdf (N,), radiance (N, 3))."""
        height, width = self.shape
        edges, row_cdf, col_cdf, texel_pdf = self._distribution
        u = np.asarray(u, float)
        row = np.clip(np.searchsorted(row_cdf, u[:, 0], side="right") - 1, 0, height - 1)
        # Reuse the remainder of u0 within the chosen row for the position inside the texel.
        span = row_cdf[row + 1] - row_cdf[row]
        v0 = np.clip((u[:, 0] - row_cdf[row]) / np.where(span > 0, span, 1.0), 0.0, 1.0 - 1e-12)
        cdf = col_cdf[row]
        col = np.clip((cdf <= u[:, 1:2]).sum(axis=1) - 1, 0, width - 1)
        span = cdf[np.arange(len(row)), col + 1] - cdf[np.arange(len(row)), col]
        v1 = np.clip((u[:, 1] - cdf[np.arange(len(row)), col]) / np.where(span > 0, span, 1.0), 0.0, 1.0 - 1e-12)
        # Uniform in solid angle inside the texel: uniform in cos(theta) and in phi.
        cos_t = np.cos(edges[row]) + v0 * (np.cos(edges[row + 1]) - np.cos(edges[row]))
        phi = (col + v1) * 2 * np.pi / width
        sin_t = np.sqrt(np.clip(1.0 - cos_t**2, 0.0, 1.0))
        w = np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=-1)
        return w, texel_pdf[row, col], self.radiance[row, col]

    def irradiance_up(self) -> float:
        """Luminance irradiance on a horizontal surface facing +z (for exposure choices)."""
        height, width = self.shape
        edges = np.linspace(0.0, np.pi, height + 1)
        # integral of cos(theta) over the row's band: (sin^2(t1) - sin^2(t0)) / 2 per unit phi
        band = 0.5 * (np.sin(edges[1:]) ** 2 - np.sin(edges[:-1]) ** 2)
        upper = (edges[1:] <= np.pi / 2 + 1e-12)
        return float(((self.radiance @ LUMINANCE).sum(axis=1) * band * upper).sum() * 2 * np.pi / width)

    def save_exr(self, path) -> None:
        """Write the map as a float32 RGB EXR (row 0 = zenith)."""
        write_exr(path, self.radiance, half=False)


def _directions(height: int, width: int) -> np.ndarray:
    theta = (np.arange(height) + 0.5) * np.pi / height
    phi = (np.arange(width) + 0.5) * 2 * np.pi / width
    t, p = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def sunny_sky(*, height: int = 128, sun_elevation_deg: float = 35.0, sun_azimuth_deg: float = 200.0,
              sun_radius_deg: float = 0.5, sun_to_sky: float = 8.0) -> EnvironmentMap:
    """A clear sky with a sun disc: the sun's irradiance is ``sun_to_sky`` times the sky's.

    The map is ``height`` x 2 ``height``; the sun covers the texels whose centres lie
    within ``sun_radius_deg`` of its direction (at least one texel, so it never vanishes).
    """
    width = 2 * height
    w = _directions(height, width)
    up = np.clip(w[..., 2], 0.0, 1.0)
    zenith = np.array([0.25, 0.45, 1.0])
    horizon = np.array([0.85, 0.9, 1.0])
    t = (1.0 - up)[..., None] ** 3
    sky = 0.6 * ((1 - t) * zenith + t * horizon)
    ground = np.array([0.12, 0.11, 0.10]) * 0.6
    radiance = np.where((w[..., 2] > 0)[..., None], sky, ground)
    elev, azim = np.deg2rad(sun_elevation_deg), np.deg2rad(sun_azimuth_deg)
    sun = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    cos_to_sun = w @ sun
    disc = cos_to_sun >= np.cos(np.deg2rad(sun_radius_deg))
    if not disc.any():
        disc = cos_to_sun >= cos_to_sun.max()
    env = EnvironmentMap(radiance, "sunny")
    sky_irradiance = env.irradiance_up()
    edges = np.linspace(0.0, np.pi, height + 1)
    solid = ((np.cos(edges[:-1]) - np.cos(edges[1:])) * (2 * np.pi / width))[:, None] * np.ones((1, width))
    sun_cos_solid = float((solid * np.clip(w[..., 2], 0, None))[disc].sum())
    sun_radiance = sun_to_sky * sky_irradiance / max(sun_cos_solid, 1e-12)
    radiance = radiance.copy()
    radiance[disc] = np.array([1.0, 0.95, 0.88]) * sun_radiance / (np.array([1.0, 0.95, 0.88]) @ LUMINANCE)
    return EnvironmentMap(radiance, "sunny")


def overcast_sky(*, height: int = 64) -> EnvironmentMap:
    """The CIE standard overcast sky (zenith three times the horizon) over a dark ground."""
    width = 2 * height
    w = _directions(height, width)
    up = w[..., 2]
    sky = (1.0 + 2.0 * np.clip(up, 0, None))[..., None] / 3.0 * np.array([0.95, 0.97, 1.0])
    ground = np.array([0.08, 0.08, 0.08])
    return EnvironmentMap(np.where((up > 0)[..., None], sky, ground), "overcast")


ENVIRONMENTS = {"sunny": sunny_sky, "overcast": overcast_sky}


def environment(name: str) -> EnvironmentMap:
    """One of the project's environment maps by name."""
    try:
        return ENVIRONMENTS[name]()
    except KeyError:
        raise ValueError(f"unknown environment {name!r}; valid environments: {', '.join(ENVIRONMENTS)}") from None
