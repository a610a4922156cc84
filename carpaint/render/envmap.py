"""HDR environment maps: the project's own (a sunny sky, an overcast sky), lookup and importance sampling.

An environment map is a latitude-longitude image of radiance L(w) in the world frame,
+z up (the sample frame of :mod:`carpaint.frame` with the sample lying flat). Its H x W
values are samples at grid nodes, interpolated bilinearly:

    row y    at theta = pi y / (H - 1)          (from +z: row 0 is the zenith, row H - 1 the nadir)
    column x at phi   = 2 pi (x + 1/2) / W      (from +x towards +y, periodic)

This is Mitsuba 3's ``envmap`` convention (its ``eval_spectrum``) in our frame, so the
same array is the same radiance function in both renderers (the cross-check,
:mod:`carpaint.render.mitsuba_check`). Importance sampling follows the same bilinear function, as Mitsuba's
does: the density over (u, v) = (phi / 2 pi, theta / pi) is the bilinear interpolation of
luminance x sin(theta) at the nodes, drawn as a cell (one cumulative distribution over the
cells) and then a point in the cell from the bilinear density (linear marginal, linear
conditional, each inverted in closed form) [PBRT4];
:meth:`EnvironmentMap.pdf` is that density per steradian.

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

    def __call__(self, w: np.ndarray) -> np.ndarray:
        """Radiance (..., 3) arriving from directions w (..., 3), bilinear between nodes."""
        width = self.shape[1]
        y0, x0, tx, ty, _ = self._cell_coordinates(np.asarray(w, float))
        x1 = np.mod(x0 + 1, width)
        r = self.radiance
        ty, tx = ty[..., None], tx[..., None]
        return ((1 - ty) * ((1 - tx) * r[y0, x0] + tx * r[y0, x1])
                + ty * ((1 - tx) * r[y0 + 1, x0] + tx * r[y0 + 1, x1]))

    @cached_property
    def _distribution(self):
        height, width = self.shape
        theta = np.arange(height) * np.pi / (height - 1)
        # q = luminance x sin(theta) at the nodes, bilinear in between: the density in
        # (u, v) = (phi / 2 pi, theta / pi) is proportional to it, so the density per
        # steradian follows the radiance (dw = 2 pi^2 sin(theta) du dv).
        q = (self.radiance @ LUMINANCE) * np.sin(theta)[:, None]
        q = np.concatenate([q, q[:, :1]], axis=1)  # periodic in phi: column W is column 0
        corners = np.stack([q[:-1, :-1], q[:-1, 1:], q[1:, :-1], q[1:, 1:]], axis=-1)  # (H-1, W, 4)
        weight = corners.mean(axis=-1)  # a cell's integral of the bilinear q, up to its (equal) area
        total = weight.sum()
        if total <= 0:
            raise ValueError(f"environment map {self.name!r} is black: it cannot be importance sampled")
        # One cumulative distribution over all cells (row-major): a cell is one binary search.
        cdf = np.concatenate([[0.0], np.cumsum(weight.ravel())]) / total
        uv_norm = total / (width * (height - 1))  # the integral of q over the unit (u, v) square
        return cdf, corners.reshape(-1, 4), uv_norm

    def _cell_coordinates(self, w: np.ndarray):
        """(row, col) of the cell between nodes that holds w, its position (s, t) in it, and theta."""
        height, width = self.shape
        theta = np.arccos(np.clip(w[..., 2], -1.0, 1.0))
        phi = np.mod(np.arctan2(w[..., 1], w[..., 0]), 2 * np.pi)
        fy = theta / np.pi * (height - 1)
        row = np.clip(np.floor(fy).astype(int), 0, height - 2)
        fx = np.mod(phi / (2 * np.pi) * width - 0.5, width)
        col = np.clip(np.floor(fx).astype(int), 0, width - 1)
        return row, col, fx - col, fy - row, theta

    def pdf(self, w: np.ndarray) -> np.ndarray:
        """Density per steradian of :meth:`sample` at directions w (..., 3)."""
        width = self.shape[1]
        cdf, corners, uv_norm = self._distribution
        row, col, s, t, theta = self._cell_coordinates(np.asarray(w, float))
        c = corners[row * width + col]
        q = (1 - t) * ((1 - s) * c[..., 0] + s * c[..., 1]) + t * ((1 - s) * c[..., 2] + s * c[..., 3])
        return q / uv_norm / (2 * np.pi**2 * np.maximum(np.sin(theta), 1e-12))

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Directions from uniform numbers u (N, 2) in [0, 1): (w (N, 3), pdf (N,), radiance (N, 3)).

        A cell from the cumulative distribution, then (s, t) inside it from the bilinear
        density: t from its linear marginal, s from its linear conditional.
        """
        height, width = self.shape
        cdf, corners, _ = self._distribution
        u = np.asarray(u, float)
        # cdf[cell] <= u0 < cdf[cell + 1]: a cell of zero weight is never chosen.
        cell = np.clip(np.searchsorted(cdf, u[:, 0], side="right") - 1, 0, cdf.size - 2)
        row, col = np.divmod(cell, width)
        xi = np.clip((u[:, 0] - cdf[cell]) / (cdf[cell + 1] - cdf[cell]), 0.0, 1.0)
        c = corners[cell]
        t = _sample_linear(c[:, 0] + c[:, 1], c[:, 2] + c[:, 3], xi)
        s = _sample_linear((1 - t) * c[:, 0] + t * c[:, 2], (1 - t) * c[:, 1] + t * c[:, 3], u[:, 1])
        theta = (row + t) * np.pi / (height - 1)
        phi = (col + 0.5 + s) * 2 * np.pi / width
        w = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
        return w, self.pdf(w), self(w)

    def irradiance_up(self, *, theta_rad: tuple[float, float] = (0.0, np.pi / 2),
                      phi_rad: tuple[float, float] = (0.0, 2 * np.pi), resolution: int = 384) -> float:
        """Luminance irradiance on a horizontal surface facing +z from the directions in a
        (theta, phi) box (default: the whole upper hemisphere), by a midpoint rule."""
        (t0, t1), (p0, p1) = theta_rad, phi_rad
        dt, dp = (t1 - t0) / resolution, (p1 - p0) / (2 * resolution)
        t, p = np.meshgrid(t0 + (np.arange(resolution) + 0.5) * dt, p0 + (np.arange(2 * resolution) + 0.5) * dp,
                           indexing="ij")
        w = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)
        return float(np.sum((self(w) @ LUMINANCE) * np.sin(t) * np.clip(np.cos(t), 0, None) * dt * dp))

    def save_exr(self, path) -> None:
        """Write the map as a float32 RGB EXR (row 0 = zenith)."""
        write_exr(path, self.radiance, half=False)


def _sample_linear(a: np.ndarray, b: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """x in [0, 1] with density proportional to (1 - x) a + x b (a, b >= 0), by inversion."""
    root = np.sqrt(np.clip(a * a + (b * b - a * a) * xi, 0.0, None))
    denominator = a + root
    x = np.where(denominator > 0, xi * (a + b) / np.where(denominator > 0, denominator, 1.0), xi)
    return np.clip(x, 0.0, 1.0)


def node_directions(height: int, width: int) -> np.ndarray:
    """World directions (H, W, 3) of the map's grid nodes (module docstring)."""
    theta = np.arange(height) * np.pi / (height - 1)
    phi = (np.arange(width) + 0.5) * 2 * np.pi / width
    t, p = np.meshgrid(theta, phi, indexing="ij")
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def sunny_sky(*, height: int = 129, sun_elevation_deg: float = 35.0, sun_azimuth_deg: float = 200.0,
              sun_radius_deg: float = 0.5, sun_to_sky: float = 8.0) -> EnvironmentMap:
    """A clear sky with a sun disc: the sun's irradiance is ``sun_to_sky`` times the sky's.

    The map is ``height`` x 2 (``height`` - 1) nodes; the sun is every node within
    ``sun_radius_deg`` of its direction (at least the nearest), which bilinear
    interpolation spreads over one node spacing (1.4 degrees at the default size).
    """
    width = 2 * (height - 1)
    w = node_directions(height, width)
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
    disc = cos_to_sun >= min(np.cos(np.deg2rad(sun_radius_deg)), cos_to_sun.max())
    sky_irradiance = EnvironmentMap(radiance, "sunny").irradiance_up()
    colour = np.array([1.0, 0.95, 0.88]) / (np.array([1.0, 0.95, 0.88]) @ LUMINANCE)
    only_sun = np.zeros_like(radiance)
    only_sun[disc] = colour
    # The sun's nodes are non-zero within one node spacing of it: integrate that box finely.
    spacing = np.pi / (height - 1)
    theta_s = np.pi / 2 - elev
    reach = 2 * spacing + np.deg2rad(sun_radius_deg)
    reach_phi = reach / max(np.sin(theta_s), 0.05)
    sun_irradiance_per_unit = EnvironmentMap(only_sun, "sun").irradiance_up(
        theta_rad=(max(theta_s - reach, 0.0), min(theta_s + reach, np.pi / 2)),
        phi_rad=(azim - reach_phi, azim + reach_phi))
    radiance = radiance.copy()
    radiance[disc] = colour * sun_to_sky * sky_irradiance / sun_irradiance_per_unit
    return EnvironmentMap(radiance, "sunny")


def overcast_sky(*, height: int = 65) -> EnvironmentMap:
    """The CIE standard overcast sky (zenith three times the horizon) over a dark ground."""
    width = 2 * (height - 1)
    w = node_directions(height, width)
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
