"""Rendering bundles of a virtual paint: ideal measurements with known truth.

The default geometry mirrors the lab's dome: 151 camera positions spread evenly
(Fibonacci) over a hemisphere of radius 0.64 m up to 75 degrees from the zenith, around
a 10 x 10 cm sample, each with its flash a few centimetres beside the lens. Other
makers' domes place their cameras on rings of equal elevation (``layout="rings"``);
``DOME_LAYOUTS`` lists the layouts. Every camera sees every flash, so a bundle holds
cameras x lights images. Every pixel has its own wi and wo (near-field geometry), as in
the bundle contract.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from carpaint.bundle import BundleWriter
from carpaint.frame import directions_from_points, fibonacci_hemisphere, pixel_centres_m
from carpaint.virtual_paint import VirtualPaint

log = logging.getLogger(__name__)

DOME_RADIUS_M = 0.64
DOME_MAX_THETA_DEG = 75.0
FLASH_OFFSET_M = 0.03
SAMPLE_SIZE_M = (0.1, 0.1)


@dataclass(frozen=True)
class DomeGeometry:
    """Camera and light positions in metres in the sample frame."""

    camera_ids: tuple[str, ...]
    cameras_m: np.ndarray  # (C, 3)
    light_ids: tuple[str, ...]
    lights_m: np.ndarray  # (L, 3)


def ring_hemisphere(count: int, *, max_theta_rad: float) -> np.ndarray:
    """``count`` unit vectors on rings of equal elevation over the cap theta <= max_theta.

    One position at the zenith and rings at equal steps of theta up to ``max_theta``
    (the lowest ring at the cap's edge), as many rings as keep the spacing along a ring
    near the spacing between rings; each ring holds positions in proportion to its
    circumference (largest remainder, at least one), every other ring turned by half a
    step. Returns (count, 3), ordered from the zenith outwards.
    """
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if count == 1:
        return np.array([[0.0, 0.0, 1.0]])
    solid_angle = 2 * np.pi * (1 - np.cos(max_theta_rad))
    rings = max(1, int(round(max_theta_rad / np.sqrt(solid_angle / count))))
    theta = max_theta_rad * np.arange(1, rings + 1) / rings
    share = (count - 1) * np.sin(theta) / np.sin(theta).sum()
    per_ring = np.maximum(np.floor(share).astype(int), 1)
    while per_ring.sum() > count - 1:  # the minimum of one per ring overshot: take from the largest
        per_ring[np.argmax(per_ring)] -= 1
    order = np.argsort(-(share - np.floor(share)))
    per_ring[order[: count - 1 - per_ring.sum()]] += 1
    out = [np.array([0.0, 0.0, 1.0])]
    for k, (t, n) in enumerate(zip(theta, per_ring, strict=True)):
        phi = 2 * np.pi * (np.arange(n) + 0.5 * (k % 2)) / max(n, 1)
        out.extend(np.stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.full(n, np.cos(t))], -1))
    return np.array(out)


DOME_LAYOUTS = {"fibonacci": fibonacci_hemisphere, "rings": ring_hemisphere}


def dome(count: int = 151, *, layout: str = "fibonacci", radius_m: float = DOME_RADIUS_M,
         max_theta_deg: float = DOME_MAX_THETA_DEG, flash_offset_m: float = FLASH_OFFSET_M) -> DomeGeometry:
    """``count`` cameras on a hemispherical dome, each with a flash beside its lens.

    ``layout`` is one of ``DOME_LAYOUTS``: "fibonacci" (a spiral, the default) or "rings".
    The flash is offset along the local azimuthal direction (along +y for the zenith
    camera) and pulled back onto the sphere.
    """
    if layout not in DOME_LAYOUTS:
        raise ValueError(f"unknown dome layout {layout!r}; valid layouts: {', '.join(DOME_LAYOUTS)}")
    directions = DOME_LAYOUTS[layout](count, max_theta_rad=np.deg2rad(max_theta_deg))
    cameras_m = radius_m * directions
    phi = np.arctan2(directions[:, 1], directions[:, 0])
    tangent = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], axis=-1)
    at_zenith = np.hypot(directions[:, 0], directions[:, 1]) < 1e-9
    tangent[at_zenith] = [0.0, 1.0, 0.0]
    lights = cameras_m + flash_offset_m * tangent
    lights_m = radius_m * lights / np.linalg.norm(lights, axis=-1, keepdims=True)
    return DomeGeometry(
        camera_ids=tuple(f"c{n:03d}" for n in range(count)),
        cameras_m=cameras_m,
        light_ids=tuple(f"l{n:03d}" for n in range(count)),
        lights_m=lights_m,
    )


def render_image(paint: VirtualPaint, texture, light_m: np.ndarray, camera_m: np.ndarray,
                 points_m: np.ndarray) -> np.ndarray:
    """The noise-free BTF image (H, W, 3) of one (camera, light) pair, in 1/sr."""
    wi, wo = directions_from_points(light_m, camera_m, points_m)
    value = paint.homogeneous(wi, wo)
    if texture is not None:
        value = value + texture.brdf(wi, wo)
    return value


def synthesize(paint: VirtualPaint, out_dir: str | Path, *, geometry: DomeGeometry | None = None,
               resolution: tuple[int, int] = (32, 32), size_m: tuple[float, float] = SAMPLE_SIZE_M,
               noise: float = 0.0, flakes: bool = True, seed: int = 0,
               progress: Callable[[int, int], None] | None = None) -> Path:
    """Write a bundle of ``paint`` as seen by ``geometry`` (default: the 151-camera dome).

    Parameters
    ----------
    noise : relative standard deviation of Gaussian measurement noise per pixel and
        channel (0.02 for 2%).
    flakes : render the flake layer (if the paint has one).
    seed : seeds the flake population and the noise; equal seeds give equal bundles.
    progress : called as ``progress(done, total)`` after each image.
    """
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    geometry = geometry or dome()
    rng = np.random.default_rng(seed)
    texture = paint.texture(resolution, seed, size_m=size_m) if flakes else None
    points_m = pixel_centres_m(size_m, resolution)
    writer = BundleWriter(
        out_dir, size_m=size_m, resolution=resolution,
        camera_ids=geometry.camera_ids, cameras_m=geometry.cameras_m,
        light_ids=geometry.light_ids, lights_m=geometry.lights_m,
        metadata={"source": "paintlab synth", "paint": paint.name, "noise": noise,
                  "flakes": bool(flakes and paint.flakes is not None), "seed": seed},
    )
    total = len(geometry.camera_ids) * len(geometry.light_ids)
    done = 0
    for c, camera in enumerate(geometry.camera_ids):
        for li, light in enumerate(geometry.light_ids):
            image = render_image(paint, texture, geometry.lights_m[li], geometry.cameras_m[c], points_m)
            if noise:
                image = image * (1.0 + noise * rng.standard_normal(image.shape))
            writer.add(camera, light, image)
            done += 1
            if progress is not None:
                progress(done, total)
    log.info("wrote %d images of %s to %s", total, paint.name, out_dir)
    return writer.close()
