"""Render accuracy against the virtual paint: the fitted and compressed model beside the truth.

:func:`model_and_truth` builds the two BSDFs of one virtual paint for the same scene:

* the model: the fitted f_hom (a :class:`carpaint.fit.FitResult`) plus the compressed
  difference BTF of a patch of the paint (tiled, MIP-mapped, interpolated between the
  dome's directions: :class:`carpaint.render.flakes.CompressedFlakes`);
* the truth: the paint's own homogeneous part plus its flake texture's reflection at the
  same tiled texel (:class:`carpaint.render.flakes.VirtualFlakes`), unfiltered.

:func:`compare` renders both with the same seed and measures, over the pixels where the
surface is seen from inside the dome's measured cap (the model is a measurement: beyond
the cap it extrapolates), the mean relative error of the luminance, the relative error of
the mean (the per-pixel ratio is biased upwards where an unconverged truth sparkles: a
pixel that missed its sparkles has a small denominator), and the structure of
the difference image: the ratio of the RMS of its 5 x 5 box-blurred version to the RMS
expected of white noise of the same per-pixel RMS (1 for noise; a smooth bias gives
about 5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from carpaint import compress, flake_btf, synth
from carpaint.render import integrator
from carpaint.render.bsdf import CarPaintBSDF
from carpaint.render.envmap import LUMINANCE, EnvironmentMap
from carpaint.render.flakes import CompressedFlakes, VirtualFlakes
from carpaint.render.scene import Scene
from carpaint.synth import DOME_MAX_THETA_DEG
from carpaint.virtual_paint import VirtualPaint

BLUR = 5


@dataclass(frozen=True)
class Comparison:
    mean_relative_error: float  # mean over pixels of |model - truth| / truth
    signed_relative_error: float  # mean over pixels of (model - truth) / truth
    error_of_mean: float  # (sum of model - sum of truth) / sum of truth: no ratio bias where the truth sparkles
    structure: float  # 1 for white noise; see the module docstring
    pixels: int
    model: np.ndarray
    truth: np.ndarray
    difference: np.ndarray  # relative, 0 outside the compared pixels
    mask: np.ndarray


def model_and_truth(paint: VirtualPaint, fit, workdir, *, views: int = 40, side: int = 32, texel_m: float = 5e-5,
                    seed: int = 7, tile_seed: int = 3, budget: compress.Budget | None = None,
                    layout_name: str = "light-rgb", group_size: int = 1) -> tuple[CarPaintBSDF, CarPaintBSDF, dict]:
    """(model BSDF, truth BSDF, info) for ``paint``; the flake BTF and its compression go to ``workdir``."""
    btf = flake_btf.virtual_difference(paint, f"{workdir}/btf.zarr", geometry=synth.dome(views), side=side,
                                       texel_m=texel_m, seed=seed)
    report = compress.compress(btf, f"{workdir}/model.zarr", budget=budget or compress.Budget(rms=0.0),
                               layout_name=layout_name, group_size=group_size)
    model = compress.open_compressed(f"{workdir}/model.zarr")
    flakes = CompressedFlakes(model, btf.view_dirs, btf.light_dirs, texel_m=texel_m, seed=tile_seed)
    texture = paint.texture((side, side), seed, size_m=btf.patch.size_m)
    truth = CarPaintBSDF.from_virtual_paint(paint, VirtualFlakes(texture, seed=tile_seed))
    return CarPaintBSDF.from_fit(fit, flakes), truth, {"compression": report.to_json()}


def visible_within_cap(scene: Scene, *, max_theta_deg: float = DOME_MAX_THETA_DEG) -> np.ndarray:
    """Pixels whose centre sees the surface from within ``max_theta_deg`` of its normal, (H, W)."""
    width, height = scene.camera.resolution
    rows, cols = np.divmod(np.arange(width * height), width)
    origin, direction = scene.camera.rays(rows, cols, np.full((rows.size, 2), 0.5))
    hit = scene.shape.intersect(origin, direction)
    cos_view = -np.sum(hit.normal * direction, axis=-1)
    return (hit.hit & (cos_view >= np.cos(np.deg2rad(max_theta_deg)))).reshape(height, width)


def compare(scene: Scene, model: CarPaintBSDF, truth: CarPaintBSDF, env: EnvironmentMap, *, spp: int, seed: int = 11,
            texel_m: float = 5e-5, processes: int = 1) -> Comparison:
    """Render both with the same seed; the error over the pixels :func:`visible_within_cap`."""
    a = integrator.render(scene, model, env, spp=spp, seed=seed, texel_m=texel_m, processes=processes).image
    b = integrator.render(scene, truth, env, spp=spp, seed=seed, texel_m=texel_m, processes=processes).image
    mask = visible_within_cap(scene)
    la, lb = a @ LUMINANCE, b @ LUMINANCE
    rel = np.where(mask, (la - lb) / np.where(mask, lb, 1.0), 0.0)
    blurred = ndimage.uniform_filter(rel, BLUR) / np.maximum(ndimage.uniform_filter(mask.astype(float), BLUR), 1e-9)
    inner = ndimage.binary_erosion(mask, iterations=BLUR // 2)
    per_pixel = float(np.sqrt(np.mean(rel[mask] ** 2)))
    if per_pixel == 0:
        structure = 0.0
    else:
        structure = float(np.sqrt(np.mean(blurred[inner] ** 2)) / (per_pixel / BLUR)) if inner.any() else float("nan")
    return Comparison(float(np.abs(rel[mask]).mean()), float(rel[mask].mean()),
                      float(la[mask].sum() / lb[mask].sum() - 1.0), structure, int(mask.sum()), a, b, rel, mask)
