"""Rendering a material from its files: FIT.json, optionally its compressed flake BTF.

:func:`render_material` is what ``paintlab render`` and the pipeline's preview jobs call:
it builds the BSDF (the fitted f_hom plus the compressed flakes, tiled and MIP-mapped),
renders one of :data:`carpaint.render.scene.SCENES` under one of the project's
environment maps, and tone-maps it through a measured response curve or the filmic
curve. Progress is reported as ``progress(done, total)`` over bands of pixels.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from carpaint.bundle import write_exr
from carpaint.compress import open_compressed
from carpaint.fit import FitResult
from carpaint.radiometric import ResponseCurve
from carpaint.render import envmap, integrator, tonemap
from carpaint.render.bsdf import CarPaintBSDF
from carpaint.render.flakes import CompressedFlakes
from carpaint.render.scene import scene as scene_named


@dataclass(frozen=True)
class MaterialRender:
    hdr: np.ndarray  # (H, W, 3) linear
    ldr: np.ndarray  # (H, W, 3) uint8
    exposure: float
    seconds: float


def material_bsdf(fit: FitResult, flakes_path: str | Path | None = None, *, tile_seed: int = 0) -> CarPaintBSDF:
    """The fitted model, with the compressed flake BTF at ``flakes_path`` if given."""
    if not fit.success:
        raise ValueError(f"this fit failed ({fit.message}); it has no model to render")
    if flakes_path is None:
        return CarPaintBSDF.from_fit(fit)
    model = open_compressed(flakes_path)
    if model.view_dirs is None or model.texel_m is None:
        raise ValueError(f"{flakes_path}: the compressed model has no view directions (written by an older version)")
    return CarPaintBSDF.from_fit(fit, CompressedFlakes(model, model.view_dirs, model.light_dirs,
                                                       texel_m=model.texel_m, seed=tile_seed))


def render_material(fit: FitResult, *, flakes_path: str | Path | None = None, scene: str = "sphere",
                    environment: str = "sunny", size: tuple[int, int] = (128, 128), spp: int = 64, seed: int = 0,
                    processes: int = 1, response: ResponseCurve | None = None, exposure: float | None = None,
                    progress: Callable[[int, int], None] | None = None) -> MaterialRender:
    """Render a fitted material; tone-mapped through ``response`` if given, else filmic.

    The texel size on the surface is the flake patch's own (a true-scale rendering).
    """
    bsdf = material_bsdf(fit, flakes_path)
    texel_m = bsdf.flakes.texel_m if bsdf.flakes is not None else 1e-4
    result = integrator.render(scene_named(scene).with_resolution(size), bsdf, envmap.environment(environment),
                               spp=spp, seed=seed, texel_m=texel_m, processes=processes, progress=progress)
    if exposure is None:
        exposure = 0.8 * tonemap.auto_exposure(result.image)
    ldr = (tonemap.through_response(result.image, response, exposure=exposure) if response is not None
           else tonemap.filmic(result.image, exposure=exposure))
    return MaterialRender(result.image, ldr, exposure, result.seconds)


def save(render: MaterialRender, png: str | Path, *, exr: str | Path | None = None) -> None:
    """Write the LDR image as PNG (and the HDR one as a float32 EXR if ``exr``)."""
    if not cv2.imwrite(str(png), cv2.cvtColor(render.ldr, cv2.COLOR_RGB2BGR)):
        raise ValueError(f"{png}: cannot write the image (is the extension .png?)")
    if exr is not None:
        write_exr(exr, render.hdr, half=False)
