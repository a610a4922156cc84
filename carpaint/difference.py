"""The difference (flake) BTF of a whole bundle: the measured BTF minus f_hom per texel, RGB, signed (DESIGN.md,
step 6), written as a bundle of the same geometry, one image at a time.

The pipeline's ``pipeline.difference`` job and ``paintlab difference`` both make it here.
(:func:`carpaint.flake_btf.difference_from_bundle` makes the same quantity on one patch, as a Zarr flake BTF.)
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from carpaint.bundle import Bundle, BundleWriter
from carpaint.frame import directions_from_points, pixel_centres_m


@dataclass(frozen=True)
class DifferenceSummary:
    """How large the difference is: its RMS over every finite value, and relative to the measured signal's."""

    images: int
    rms: float
    relative_rms: float


def difference_bundle(source: Bundle, f_hom: Callable[[np.ndarray, np.ndarray], np.ndarray],
                      out: str | os.PathLike, *, metadata: dict | None = None,
                      progress: Callable[[int, int], None] | None = None) -> DifferenceSummary:
    """Write ``source`` minus ``f_hom(wi, wo)`` (e.g. ``FitResult.f_hom``) as a bundle at ``out``.

    Streams: one image in memory at a time. ``progress(done, total)`` after each image;
    ``metadata`` joins the bundle's (``source`` and ``quantity`` are set here).
    """
    texels = pixel_centres_m(source.size_m, source.resolution)
    writer = BundleWriter(Path(out), size_m=source.size_m, resolution=source.resolution,
                          camera_ids=source.camera_ids, cameras_m=source.cameras_m, light_ids=source.light_ids,
                          lights_m=source.lights_m)
    squares, count, signal = 0.0, 0, 0.0
    total = len(source.images)
    for n, (ref, image) in enumerate(source.iter_images()):
        light_m, camera_m = source.image_positions(ref)
        wi, wo = directions_from_points(light_m, camera_m, texels)
        delta = (image - f_hom(wi, wo)).astype(np.float32)
        writer.add(ref.camera, ref.light, delta)
        good = np.isfinite(delta)
        squares += float(np.sum(delta[good] ** 2))
        signal += float(np.sum(image[good] ** 2))
        count += int(good.sum())
        if progress is not None:
            progress(n + 1, total)
    writer.close(metadata={"source": "paintlab difference BTF", "quantity": "brdf minus f_hom", **(metadata or {})})
    rms = (squares / max(count, 1)) ** 0.5
    return DifferenceSummary(images=total, rms=rms, relative_rms=rms / max((signal / max(count, 1)) ** 0.5, 1e-30))
