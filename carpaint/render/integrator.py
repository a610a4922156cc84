"""Direct lighting from an environment map with multiple importance sampling (the paper, section 6).

For each pixel sample, a camera ray is jittered inside the pixel (a box filter) and
intersected with the scene's one convex shape (:mod:`carpaint.render.scene`); a miss
sees the environment. At a hit, with wo towards the camera in the shading frame,

    L(wo) = integral over the hemisphere of L_env(wi) f(wi, wo) cos(theta_i) dwi

is estimated by one BSDF sample and one environment sample, combined with the balance
heuristic [Veach1995]: each sample x from technique a contributes
f(x) L(x) / (p_bsdf(x) + p_env(x)), so the BSDF's peaks (the gloss lobe, a flake) and the
environment's (the sun) are both sampled where they matter. The surface is convex and
alone, so the only occluder is its own horizon (the BSDF is 0 below it).

The image is split into bands of rows; each band has its own random stream
(``numpy`` Generator seeded by (seed, band)), so an image is the same whatever the
number of ``processes`` that render the bands (forked workers share the scene and the
flake model read-only).

The flake term's MIP level comes from the pixel's footprint on the surface: the
camera's pixel angle times the distance, divided by |cos| of the viewing angle (the
long axis of the footprint), in texels.

References
----------
[Veach1995] E. Veach, L. Guibas, "Optimally Combining Sampling Techniques for Monte Carlo
    Rendering", SIGGRAPH 1995.
[Owen1998] A. Owen, "Scrambling Sobol' and Niederreiter-Xing points", J. Complexity 14, 1998.
"""

from __future__ import annotations

import multiprocessing
import time
import warnings
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import qmc

from carpaint.render.bsdf import BSDF
from carpaint.render.envmap import EnvironmentMap
from carpaint.render.flakes import FlakeQuery
from carpaint.render.scene import Hit, Scene

BAND_PIXELS = 4096  # pixels per band: one band's arrays stay near 50 MB

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class RenderResult:
    """An HDR image (H, W, 3) of linear radiance, and what it took."""

    image: np.ndarray
    spp: int
    seconds: float
    stats: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class _Job:
    scene: Scene
    bsdf: BSDF
    env: EnvironmentMap
    spp: int
    seed: int
    texel_m: float
    mis: str
    sampler: str


_STATE: dict = {}  # the job, set in the parent before forking the workers


def _footprint_texels(scene: Scene, hit, direction: np.ndarray, texel_m: float) -> np.ndarray:
    cos_view = np.abs(np.sum(hit.normal * direction, -1))
    return hit.distance * scene.camera.pixel_angle_rad / np.maximum(cos_view, 0.05) / texel_m


def _shade(job: _Job, u: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, dict]:
    """One sample of every pixel (rows, cols) from its uniform numbers u (N, DIMENSIONS)."""
    scene, bsdf, env = job.scene, job.bsdf, job.env
    origin, direction = scene.camera.rays(rows, cols, u[:, 0:2])
    hit = scene.shape.intersect(origin, direction)
    out = np.zeros((len(rows), 3))
    miss = ~hit.hit
    out[miss] = env(direction[miss])
    idx = np.flatnonzero(hit.hit)
    if idx.size == 0:
        return out, {"hits": 0, "flake_evaluations": 0}
    sub = _subset(hit, idx)
    wo = sub.to_local(-direction[idx])
    wo[:, 2] = np.maximum(wo[:, 2], 1e-6)  # grazing camera rays: keep wo above the horizon
    wo /= np.linalg.norm(wo, axis=-1, keepdims=True)
    footprint = _footprint_texels(scene, sub, direction[idx], job.texel_m)
    texel = np.floor(sub.uv_m / job.texel_m).astype(np.int64)
    u = u[idx]
    where = FlakeQuery(texel[:, 1], texel[:, 0], np.log2(np.maximum(footprint, 1.0)), u[:, 7])
    total = np.zeros((idx.size, 3))
    if job.mis in ("balance", "bsdf"):
        wi, weight, pdf_b = bsdf.sample(wo, u[:, 2:5], where)
        wi_world = sub.to_world(wi)
        radiance = env(wi_world)
        if job.mis == "balance":
            pdf_e = env.pdf(wi_world)
            share = np.where(pdf_b > 0, pdf_b / np.maximum(pdf_b + pdf_e, 1e-300), 0.0)
        else:
            share = np.ones(idx.size)
        total += weight * radiance * share[:, None]
    if job.mis in ("balance", "env"):
        wi_world, pdf_e, radiance = env.sample(u[:, 5:7])
        wi = sub.to_local(wi_world)
        value, pdf_b = bsdf.eval_pdf(wi, wo, where)
        denominator = pdf_e + pdf_b if job.mis == "balance" else pdf_e
        total += value * radiance / np.maximum(denominator, 1e-300)[:, None]
    out[idx] = total
    return out, {"hits": int(idx.size)}


def _subset(hit: Hit, idx: np.ndarray) -> Hit:
    return Hit(hit.hit[idx], hit.distance[idx], hit.point[idx], hit.normal[idx], hit.tangent[idx], hit.uv_m[idx])


def _render_band(band: int) -> tuple[int, np.ndarray, dict]:
    job: _Job = _STATE["job"]
    width, height = job.scene.camera.resolution
    pixels = np.arange(band * BAND_PIXELS, min((band + 1) * BAND_PIXELS, width * height))
    rows, cols = pixels // width, pixels % width
    rng = np.random.default_rng([job.seed, band])
    samples = _sample_points(job.sampler, job.spp, rng)
    shift = rng.random((len(pixels), DIMENSIONS))
    acc = np.zeros((len(pixels), 3))
    hits = 0
    for s in range(job.spp):
        u = samples[s] + shift if samples is not None else shift
        u -= np.floor(u)
        value, stats = _shade(job, u, rows, cols)
        acc += value
        hits += stats["hits"]
        if samples is None:
            shift = rng.random((len(pixels), DIMENSIONS))
    return band, acc / job.spp, {"hits": hits}


MIS_STRATEGIES = ("balance", "bsdf", "env")
SAMPLERS = ("sobol", "independent")
DIMENSIONS = 8  # pixel jitter 2, BSDF sample 3, environment sample 2, MIP level choice 1


def _sample_points(sampler: str, spp: int, rng: np.random.Generator) -> np.ndarray | None:
    """The band's sample pattern (spp, DIMENSIONS), or None for independent samples.

    ``"sobol"``: one scrambled Sobol' sequence [Owen1998] for the band, each pixel's copy
    shifted by its own random offset modulo 1 (a Cranley-Patterson rotation: every sample
    stays uniform, so the estimate stays unbiased, and a pixel's samples stay stratified).
    """
    if sampler == "independent":
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy's balance warning for spp that are not powers of 2
        return qmc.Sobol(DIMENSIONS, scramble=True, seed=rng).random(spp)


def render(scene: Scene, bsdf: BSDF, env: EnvironmentMap, *, spp: int = 16, seed: int = 0,
           texel_m: float = 1e-4, processes: int = 1, mis: str = "balance", sampler: str = "sobol",
           progress: Progress | None = None) -> RenderResult:
    """Render ``scene`` with ``bsdf`` under ``env``: an HDR image (H, W, 3).

    Parameters
    ----------
    spp : samples per pixel (each one BSDF and one environment sample with ``mis="balance"``).
    seed : equal seeds give equal images (for any ``processes``).
    texel_m : the flake texture's texel size on the surface, metres.
    processes : worker processes over bands of pixels (forked; 1 renders in this process).
    mis : ``"balance"`` (the default), or one technique alone (``"bsdf"``, ``"env"``) for comparison.
    sampler : ``"sobol"`` (stratified per pixel, the default) or ``"independent"`` uniform numbers.
    progress : called as ``progress(done_bands, total_bands)``.
    """
    if spp < 1:
        raise ValueError(f"spp must be >= 1, got {spp}")
    if mis not in MIS_STRATEGIES:
        raise ValueError(f"unknown mis strategy {mis!r}; valid: {', '.join(MIS_STRATEGIES)}")
    if sampler not in SAMPLERS:
        raise ValueError(f"unknown sampler {sampler!r}; valid: {', '.join(SAMPLERS)}")
    width, height = scene.camera.resolution
    bands = -(-width * height // BAND_PIXELS)
    start = time.perf_counter()
    _STATE["job"] = _Job(scene, bsdf, env, spp, seed, texel_m, mis, sampler)
    image = np.zeros((width * height, 3))
    hits = 0
    try:
        if processes > 1 and bands > 1:
            context = multiprocessing.get_context("fork")
            with ProcessPoolExecutor(min(processes, bands), mp_context=context) as pool:
                results = pool.map(_render_band, range(bands))
                for done, (band, values, stats) in enumerate(results, start=1):
                    image[band * BAND_PIXELS:band * BAND_PIXELS + len(values)] = values
                    hits += stats["hits"]
                    if progress is not None:
                        progress(done, bands)
        else:
            for band in range(bands):
                _, values, stats = _render_band(band)
                image[band * BAND_PIXELS:band * BAND_PIXELS + len(values)] = values
                hits += stats["hits"]
                if progress is not None:
                    progress(band + 1, bands)
    finally:
        _STATE.clear()
    return RenderResult(image.reshape(height, width, 3), spp, time.perf_counter() - start,
                        {"hit_samples": hits, "processes": processes, "mis": mis, "sampler": sampler})
