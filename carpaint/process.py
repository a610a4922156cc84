"""Raw capture to rectified BTF bundle: the chain behind ``paintlab process``.

For every light, one light at a time (memory holds one light's four loops, never the
whole measurement):

1. **Linearise** each camera's frames through its response curve (``radiometric``).
2. **Exposure factors** of the four loops, estimated from all cameras' well-exposed
   pixels (``hdr.estimate_factors``), then the **HDR merge** per camera (``hdr.merge``).
3. **White balance and absolute scale** from the four reflectance standards beside the
   sample: at points on each standard the merged value is compared with what a
   Lambertian standard of known albedo returns under this light, rho / pi *
   cos(theta_i) / d^2, with the light's calibrated position; the least-squares scale
   per channel turns merged values into the BRDF in 1/sr. How far the four standards
   disagree with one line through the origin is reported (linearity).
4. **Rectification**: every texel centre of the sample plane is projected into the
   camera with its calibrated model (distortion included) and the HDR image is sampled
   there (bilinear); divided by the scale and the texel's own cos(theta_i) / d^2 it is
   the BRDF. Invalid texels are NaN: outside the image, off the sample in the camera's
   view (its footprint reaches past the sample's edge), behind the camera, or
   saturated in every loop.
5. The image is written to the bundle (``bundle.BundleWriter``) with the camera and
   light positions of the calibration.

The steps are separate functions so that workers can run them as jobs per light or
per view.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from carpaint import hdr, rig_layout
from carpaint.bundle import BundleWriter
from carpaint.frame import pixel_centres_m
from carpaint.geometric import CameraModel, DomeCalibration
from carpaint.raw_capture import MAX_DN, CaptureError, RawCapture

log = logging.getLogger(__name__)

STANDARD_INNER = 0.6  # the central fraction of each standard that is sampled (edges blur into the velvet)
STANDARD_GRID = 5  # points per side sampled on each standard
LINEARITY_WARN = 0.05  # standards disagreeing by more than 5% with one scale are reported
FACTOR_SUBSAMPLE = 2  # every n-th pixel along each axis takes part in the exposure-factor estimate
Progress = Callable[[str, int, int], None]


class ProcessError(ValueError):
    """Processing that cannot go on, with the camera, light or file and the cause."""


@dataclass
class ProcessReport:
    """What processing measured and decided, for the quality report."""

    cameras: list[str] = field(default_factory=list)
    lights: list[str] = field(default_factory=list)
    images: int = 0
    skipped: list[str] = field(default_factory=list)  # "camera/light: why"
    warnings: list[str] = field(default_factory=list)
    exposure_factors: dict[str, list[float]] = field(default_factory=dict)  # light -> factors per loop
    dynamic_range_db: float = float("nan")
    standards_linearity: list[float] = field(default_factory=list)  # per image, RMS relative disagreement
    white_balance: dict[str, list[float]] = field(default_factory=dict)  # camera -> mean scale per channel
    seconds: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    raw_images: int = 0

    def to_json(self) -> dict:
        lin = np.array(self.standards_linearity) if self.standards_linearity else np.array([np.nan])
        return {"cameras": len(self.cameras), "lights": len(self.lights), "images": self.images,
                "raw_images": self.raw_images, "skipped": self.skipped, "warnings": self.warnings,
                "dynamic_range_db": self.dynamic_range_db,
                "exposure_factors": self.exposure_factors,
                "standards_linearity_median": float(np.nanmedian(lin)),
                "standards_linearity_max": float(np.nanmax(lin)),
                "white_balance": self.white_balance, "seconds": dict(self.seconds)}


# --------------------------------------------------------------------------- geometry helpers
def irradiance_factor(light_m: np.ndarray, points_m: np.ndarray) -> np.ndarray:
    """cos(theta_i) / d^2 of a point light at surface points (...,): the geometry of the
    irradiance (the flash's intensity is in the scale)."""
    offset = np.asarray(light_m) - points_m
    d2 = np.sum(offset**2, axis=-1)
    cos = offset[..., 2] / np.sqrt(d2)
    return np.clip(cos, 0.0, None) / d2


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples (..., 3) of an image at OpenCV pixel coordinates uv (..., 2); NaN outside."""
    shape = uv.shape[:-1]
    flat = uv.reshape(-1, 1, 2).astype(np.float32)
    out = cv2.remap(image.astype(np.float32), flat[..., 0], flat[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=(np.nan, np.nan, np.nan))
    return out.reshape(*shape, 3)


@dataclass(frozen=True)
class ViewMaps:
    """Where a camera sees the rectified texels and the standards (computed once per camera)."""

    uv: np.ndarray  # (H, W, 2) texel centres in the camera image
    valid: np.ndarray  # (H, W) bool: in front, inside the image, on the sample in the camera's view
    standard_uv: list[np.ndarray]  # per standard, (P, 2)
    standard_points: list[np.ndarray]  # per standard, (P, 3)
    standard_visible: list[bool]


def _standard_samples(model: CameraModel) -> tuple[list[np.ndarray], list[np.ndarray], list[bool]]:
    """Per standard: the image points sampled on it, their sample-plane points, whether any is in view."""
    w, h = model.image_size
    s_uv, s_pts, s_vis = [], [], []
    offsets = (np.arange(STANDARD_GRID) + 0.5) / STANDARD_GRID - 0.5
    for cx, cy in rig_layout.STANDARDS_CENTRES_M:
        gx, gy = np.meshgrid(cx + offsets * STANDARD_INNER * rig_layout.STANDARD_SIZE_M,
                             cy + offsets * STANDARD_INNER * rig_layout.STANDARD_SIZE_M)
        points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=-1)
        suv = model.project(points)
        seen = (suv[:, 0] >= 0) & (suv[:, 0] <= w - 1) & (suv[:, 1] >= 0) & (suv[:, 1] <= h - 1)
        s_uv.append(suv[seen])
        s_pts.append(points[seen])
        s_vis.append(bool(seen.any()))
    return s_uv, s_pts, s_vis


def view_maps(model: CameraModel, texels_m: np.ndarray, *, size_m=rig_layout.SAMPLE_SIZE_M) -> ViewMaps:
    w, h = model.image_size
    uv = model.project(texels_m)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)
    valid = inside & (model.depth(texels_m) > 0)
    # The camera's own pixels that see the sample: a texel is valid only when every
    # pixel its bilinear sample touches looks at the sample, not at the velvet around it.
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), axis=-1)
    rays = cv2.undistortPoints(grid.reshape(-1, 1, 2), model.K, model.dist).reshape(h, w, 2)
    directions = np.concatenate([rays, np.ones((h, w, 1))], axis=-1) @ model.R  # camera -> world
    centre = model.position_m
    t = -centre[2] / np.where(directions[..., 2] < -1e-9, directions[..., 2], -1e-9)
    hit = centre + t[..., None] * directions
    on_sample = ((np.abs(hit[..., 0]) < size_m[0] / 2) & (np.abs(hit[..., 1]) < size_m[1] / 2)
                 & (directions[..., 2] < 0)).astype(np.float32)
    coverage = _sample(np.repeat(on_sample[..., None], 3, axis=-1), uv)[..., 0]
    valid &= np.nan_to_num(coverage, nan=0.0) > 0.999
    s_uv, s_pts, s_vis = _standard_samples(model)
    return ViewMaps(uv, valid, s_uv, s_pts, s_vis)


def standards_scale(image: np.ndarray, maps: ViewMaps, light_m: np.ndarray) -> tuple[np.ndarray, float]:
    """The scale per channel (3,) that turns merged values into BRDF x irradiance factor,
    from the standards, and their RMS relative disagreement with that one scale."""
    values, predicted, which = [], [], []
    for n, albedo in enumerate(rig_layout.STANDARDS_ALBEDO):
        if not len(maps.standard_uv[n]):
            continue
        v = _sample(image, maps.standard_uv[n])
        g = albedo / np.pi * irradiance_factor(light_m, maps.standard_points[n])
        good = np.all(np.isfinite(v), axis=-1) & (g > 0)
        values.append(v[good])
        predicted.append(g[good])
        which.append(np.full(int(good.sum()), n))
    if not values or not sum(len(v) for v in values):
        raise ProcessError("no reflectance standard is in view and well exposed")
    v, g, which = np.concatenate(values), np.concatenate(predicted), np.concatenate(which)
    scale = (v * g[:, None]).sum(axis=0) / (g**2).sum()
    if not np.all(scale > 0):
        raise ProcessError(f"the reflectance standards read black (scale {scale.round(6).tolist()})")
    per_standard = [np.mean(v[which == n] / (scale * g[which == n, None])) - 1 for n in np.unique(which)]
    return scale, float(np.sqrt(np.mean(np.square(per_standard))))


def rectify(image: np.ndarray, maps: ViewMaps, scale: np.ndarray, light_m: np.ndarray,
            texels_m: np.ndarray) -> np.ndarray:
    """The BRDF (H, W, 3) in 1/sr on the sample's texels; NaN where invalid."""
    sampled = _sample(image, maps.uv)
    g = irradiance_factor(light_m, texels_m)
    with np.errstate(divide="ignore", invalid="ignore"):
        brdf = sampled / (scale[None, None, :] * g[..., None])
    brdf[~maps.valid | (g <= 0)] = np.nan
    return brdf.astype(np.float32)


# --------------------------------------------------------------------------- the chain
def _steps_by_light(capture: RawCapture) -> dict[int, dict[int, object]]:
    by_light: dict[int, dict[int, object]] = defaultdict(dict)
    for step in capture.steps:
        if step.kind == "flash":
            by_light[step.light][step.loop] = step
    return by_light


@dataclass
class ProcessPlan:
    """What a capture will be processed into: the cameras and lights that can be, and why others cannot.

    It is plain JSON (:meth:`to_json`), so that workers can hand it from job to job."""

    cameras: list[str]  # every camera of the capture; light n is the flash of cameras[n]
    usable: list[str]  # calibrated, with a reflectance standard in view
    lights: list[int]
    loops_planned: list[int]
    resolution: tuple[int, int]
    skipped: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def light_ids(self) -> list[str]:
        return [f"l{light:03d}" for light in self.lights]

    def to_json(self) -> dict:
        return {"cameras": self.cameras, "usable": self.usable, "lights": self.lights,
                "loops_planned": self.loops_planned, "resolution": list(self.resolution),
                "skipped": self.skipped, "warnings": self.warnings}

    @classmethod
    def from_json(cls, data: dict) -> ProcessPlan:
        return cls(list(data["cameras"]), list(data["usable"]), [int(x) for x in data["lights"]],
                   [int(x) for x in data["loops_planned"]], tuple(data["resolution"]), list(data["skipped"]),
                   list(data["warnings"]))


def _standards_visible(model: CameraModel) -> bool:
    return any(_standard_samples(model)[2])


def plan_processing(capture: RawCapture, geometry: DomeCalibration, responses: dict, *,
                    resolution: tuple[int, int] = (64, 64)) -> ProcessPlan:
    """Check a measurement capture against the calibration and decide which cameras and lights
    are processed; :class:`ProcessError` if none can be."""
    capture.require("measurement")
    cameras = list(capture.cameras)
    plan = ProcessPlan(cameras=cameras, usable=[], lights=[], resolution=tuple(int(r) for r in resolution),
                       loops_planned=sorted({s["loop"] for s in capture.header["plan"]["steps"]}))
    if not capture.complete:
        plan.warnings.append(f"partial capture: {capture.describe()}")
    usable = []
    for cam in cameras:
        if cam in geometry.failed:
            plan.skipped.append(f"{cam}: not calibrated ({geometry.failed[cam]})")
        elif cam not in geometry.cameras:
            plan.skipped.append(f"{cam}: not in the geometric calibration")
        elif cam not in responses:
            plan.skipped.append(f"{cam}: no response curve")
        else:
            model = geometry.cameras[cam]
            if model.status == "poor":
                plan.warnings.append(f"{cam}: poorly calibrated ({model.message})")
            usable.append(cam)
    if not usable:
        raise ProcessError("no camera is both geometrically and radiometrically calibrated: "
                           + "; ".join(plan.skipped[:5]))
    frame_hw = capture.frame_shape()
    for cam in usable:
        if tuple(geometry.cameras[cam].image_size) != (frame_hw[1], frame_hw[0]):
            raise ProcessError(f"{cam}: calibrated for {geometry.cameras[cam].image_size[0]}x"
                               f"{geometry.cameras[cam].image_size[1]} images, the capture has "
                               f"{frame_hw[1]}x{frame_hw[0]}")
    for cam in usable:
        if not _standards_visible(geometry.cameras[cam]):
            plan.skipped.append(f"{cam}: no reflectance standard in its view, so its images cannot be scaled")
    plan.usable = [c for c in usable if _standards_visible(geometry.cameras[c])]
    by_light = _steps_by_light(capture)
    plan.lights = [light for light in sorted(by_light) if light < len(cameras) and cameras[light] in plan.usable]
    for light in sorted(by_light):
        if light not in plan.lights:
            owner = cameras[light] if light < len(cameras) else f"#{light}"
            plan.skipped.append(f"light l{light:03d}: its camera {owner} is not calibrated, so the flash "
                                f"position is unknown")
    if not plan.lights:
        raise ProcessError("no light of the capture belongs to a calibrated camera")
    return plan


def _light_stacks(capture: RawCapture, plan: ProcessPlan, light: int, steps: dict, report: ProcessReport | None):
    lid = f"l{light:03d}"
    missing = [k for k in plan.loops_planned if k not in steps]
    if missing and report is not None:
        report.warnings.append(f"{lid}: loop(s) {', '.join(map(str, missing))} missing; merged from "
                               f"{len(steps)} loop(s)")
    loops = sorted(steps)
    try:
        return loops, [capture.frames(steps[k]) for k in loops]
    except CaptureError as exc:
        raise ProcessError(f"{lid}: {exc}") from None


def light_factors(plan: ProcessPlan, responses: dict, light: int, loops: list[int], stacks: list[np.ndarray]):
    """The exposure factors of one light's loops, from every usable camera's subsampled pixels
    (``hdr.estimate_factors``); returns the factors and the factors by planned loop (NaN where missing)."""
    lid = f"l{light:03d}"
    index = {cam: plan.cameras.index(cam) for cam in plan.usable}
    sub = np.s_[::FACTOR_SUBSAMPLE, ::FACTOR_SUBSAMPLE]
    samples = []
    for k in range(len(loops)):
        dn = np.concatenate([stacks[k][index[c]][sub].ravel() for c in plan.usable])
        lin = np.concatenate([responses[c].linearize(stacks[k][index[c]][sub]).ravel() for c in plan.usable])
        samples.append((dn, lin))
    per_sample = stacks[0][0][sub].size
    sat = np.repeat([responses[c].saturation_dn for c in plan.usable], per_sample)
    noi = np.repeat([responses[c].noise_dn for c in plan.usable], per_sample)
    factors = hdr.estimate_factors(samples, saturation_dn=sat, noise_dn=noi,
                                   loops=[f"{lid} loop {k}" for k in loops])
    by_loop = [float("nan")] * (max(plan.loops_planned + loops) + 1)
    for k, f in zip(loops, factors.factors, strict=True):
        by_loop[k] = float(f)
    return factors, by_loop


def exposure_factors(capture: RawCapture, plan: ProcessPlan, responses: dict, *,
                     progress: Progress | None = None) -> dict:
    """Every light's exposure factors (one pass over the capture), as JSON: ``{"factors": {lid: [by
    planned loop]}, "warnings": [...], "raw_images": n}``. The per-view jobs start from it."""
    out = {"factors": {}, "warnings": [], "raw_images": 0}
    report = ProcessReport()
    by_light = _steps_by_light(capture)
    for n, light in enumerate(plan.lights):
        loops, stacks = _light_stacks(capture, plan, light, by_light[light], report)
        factors, by_loop = light_factors(plan, responses, light, loops, stacks)
        out["factors"][f"l{light:03d}"] = by_loop
        report.warnings.extend(factors.warnings)
        out["raw_images"] += len(loops) * len(plan.cameras)
        if progress is not None:
            progress("exposure factors", n + 1, len(plan.lights))
    out["warnings"] = report.warnings
    return out


def process_image(dn: list[np.ndarray], curve, factors: np.ndarray, maps: ViewMaps, light_m: np.ndarray,
                  texels: np.ndarray, seconds: dict[str, float]) -> tuple[np.ndarray, np.ndarray, float]:
    """One camera's image under one light: linearise, HDR merge, scale from the standards, rectify.
    Returns the BRDF (H, W, 3), the scale per channel and the standards' disagreement;
    :class:`ProcessError` when no standard can scale it."""
    t0 = time.perf_counter()
    linear = [curve.linearize(d) for d in dn]
    seconds["linearise"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    merged = hdr.merge(dn, linear, factors, saturation_dn=curve.saturation_dn, noise_dn=curve.noise_dn)
    seconds["merge"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    scale, linearity = standards_scale(merged, maps, light_m)
    seconds["white balance"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    brdf = rectify(merged, maps, scale, light_m, texels)
    seconds["rectify"] += time.perf_counter() - t0
    return brdf, scale, linearity


def _record_image(report: ProcessReport, wb, cam: str, lid: str, outcome) -> np.ndarray | None:
    """Account for one processed image in the report; the BRDF if it is to be written."""
    if isinstance(outcome, ProcessError):
        report.skipped.append(f"{cam}/{lid}: {outcome}")
        return None
    brdf, scale, linearity = outcome
    report.standards_linearity.append(linearity)
    if linearity > LINEARITY_WARN:
        report.warnings.append(f"{cam}/{lid}: the four standards disagree by {linearity:.1%} "
                               f"with one scale (response or geometry off?)")
    wb[cam].append(scale / scale.mean())
    if not np.isfinite(brdf).any():
        report.skipped.append(f"{cam}/{lid}: no valid texel (the sample is out of view or saturated)")
        return None
    return brdf


def camera_frame(capture: RawCapture, step, index: int) -> np.ndarray:
    """Camera ``index``'s frame of a step, reading only its bytes: the stacked ``.npy`` is memory-mapped
    and the frame checked against the camera's own ``pixel_sha256`` (the engine records one per frame).
    Falls back to :meth:`RawCapture.frames` (the whole file, its checksum) without one."""
    entry = step.frames[index]
    expected = entry.get("pixel_sha256")
    path = capture.root / step.file
    if path.suffix != ".npy" or not expected:
        return capture.frames(step)[index]
    try:
        stack = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise CaptureError(f"{path}: unreadable frames ({exc})") from None
    if stack.dtype != np.uint16 or stack.ndim != 4 or stack.shape[0] != len(capture.cameras) or stack.shape[3] != 3:
        raise CaptureError(f"{path}: expected uint16 (cameras, H, W, 3), got {stack.dtype} {stack.shape}")
    frame = np.array(stack[index])
    del stack
    if hashlib.sha256(frame.tobytes()).hexdigest() != expected:
        raise CaptureError(f"{path}: camera {entry['camera']}'s frame does not match its pixel_sha256 (the file "
                           f"was damaged after it was written)")
    if int(frame.max(initial=0)) > MAX_DN:
        raise CaptureError(f"{path}: camera {entry['camera']}'s frame has values above {MAX_DN}")
    return frame


def process_view(capture: RawCapture, plan: ProcessPlan, geometry: DomeCalibration, responses: dict,
                 factors: dict, camera: str, out_dir: str | Path, *, progress: Progress | None = None) -> dict:
    """One camera's images under every light (the per-view job): each rectified BRDF is saved as
    ``OUT/<light>.npy`` (float32). Returns the view's part of the report, as JSON."""
    if camera not in plan.usable:
        raise ProcessError(f"{camera} is not one of the cameras to process")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = ProcessReport()
    wb = defaultdict(list)
    c = plan.cameras.index(camera)
    texels = pixel_centres_m(rig_layout.SAMPLE_SIZE_M, plan.resolution)
    t0 = time.perf_counter()
    maps = view_maps(geometry.cameras[camera], texels)
    report.seconds["view maps"] += time.perf_counter() - t0
    by_light = _steps_by_light(capture)
    images = []
    for n, light in enumerate(plan.lights):
        lid = f"l{light:03d}"
        steps = by_light[light]
        loops = sorted(steps)
        t0 = time.perf_counter()
        try:
            dn = [camera_frame(capture, steps[k], c) for k in loops]
        except CaptureError as exc:
            raise ProcessError(f"{camera}/{lid}: {exc}") from None
        report.seconds["read"] += time.perf_counter() - t0
        f = np.array([factors["factors"][lid][k] for k in loops], float)
        try:
            outcome = process_image(dn, responses[camera], f, maps, model_light(geometry, plan.cameras, light),
                                    texels, report.seconds)
        except ProcessError as exc:
            outcome = exc
        brdf = _record_image(report, wb, camera, lid, outcome)
        if brdf is not None:
            np.save(out / f"{lid}.npy", brdf)
            images.append(lid)
        if progress is not None:
            progress("view", n + 1, len(plan.lights))
    return {"camera": camera, "images": images, "skipped": report.skipped, "warnings": report.warnings,
            "standards_linearity": report.standards_linearity,
            "white_balance": np.mean(wb[camera], axis=0).round(5).tolist() if wb[camera] else None,
            "seconds": dict(report.seconds)}


def assemble_bundle(plan: ProcessPlan, geometry: DomeCalibration, responses: dict, factors: dict,
                    views: list[tuple[dict, str | Path]], out_dir: str | Path, *, capture_root: str = "",
                    metadata: dict | None = None) -> ProcessReport:
    """The reducer: the views' images (``(summary, directory)`` of each :func:`process_view`) into one
    bundle, with the whole report. Cameras appear in the plan's order, whichever view ended first."""
    report = ProcessReport(skipped=list(plan.skipped), warnings=list(plan.warnings) + list(factors["warnings"]))
    report.raw_images = int(factors["raw_images"])
    report.exposure_factors = {lid: list(v) for lid, v in factors["factors"].items()}
    by_camera = {summary["camera"]: (summary, Path(where)) for summary, where in views}
    missing = [c for c in plan.usable if c not in by_camera]
    if missing:
        raise ProcessError(f"views missing for camera(s) {', '.join(missing)}")
    cameras = list(plan.usable)
    writer = BundleWriter(out_dir, size_m=rig_layout.SAMPLE_SIZE_M, resolution=plan.resolution, camera_ids=cameras,
                          cameras_m=np.array([geometry.cameras[c].position_m for c in cameras]),
                          light_ids=plan.light_ids,
                          lights_m=np.array([geometry.cameras[plan.cameras[li]].light_m for li in plan.lights]),
                          metadata={})
    report.cameras, report.lights = cameras, plan.light_ids
    for cam in cameras:
        summary, _ = by_camera[cam]
        report.skipped.extend(summary["skipped"])
        report.warnings.extend(summary["warnings"])
        report.standards_linearity.extend(summary["standards_linearity"])
        for stage, value in summary["seconds"].items():
            report.seconds[stage] += value
        if summary["white_balance"] is not None:
            report.white_balance[cam] = summary["white_balance"]
    for lid in plan.light_ids:
        for cam in cameras:
            summary, where = by_camera[cam]
            if lid in summary["images"]:
                t0 = time.perf_counter()
                writer.add(cam, lid, np.load(where / f"{lid}.npy"))
                report.images += 1
                report.seconds["write"] += time.perf_counter() - t0
    report.dynamic_range_db = _dynamic_range(report, [responses[c] for c in cameras])
    if not report.images:
        raise ProcessError("no image could be processed: " + "; ".join(report.skipped[:5]))
    writer.close(metadata={"source": "paintlab process", "capture": capture_root,
                           "process": report.to_json(), **(metadata or {})})
    return report


def process_capture(capture: RawCapture, geometry: DomeCalibration, responses: dict, out_dir: str | Path, *,
                    resolution: tuple[int, int] = (64, 64), progress: Progress | None = None,
                    metadata: dict | None = None) -> ProcessReport:
    """Process a measurement capture into a bundle in one pass, one light at a time; returns the
    report (also in the bundle's metadata). Workers split the same steps per view
    (:func:`plan_processing`, :func:`exposure_factors`, :func:`process_view`, :func:`assemble_bundle`)."""
    plan = plan_processing(capture, geometry, responses, resolution=resolution)
    report = ProcessReport(skipped=list(plan.skipped), warnings=list(plan.warnings))
    usable, cameras = plan.usable, plan.cameras
    index = {cam: cameras.index(cam) for cam in usable}
    texels = pixel_centres_m(rig_layout.SAMPLE_SIZE_M, plan.resolution)
    t0 = time.perf_counter()
    maps = {cam: view_maps(geometry.cameras[cam], texels) for cam in usable}
    report.seconds["view maps"] += time.perf_counter() - t0
    writer = BundleWriter(out_dir, size_m=rig_layout.SAMPLE_SIZE_M, resolution=plan.resolution, camera_ids=usable,
                          cameras_m=np.array([geometry.cameras[c].position_m for c in usable]),
                          light_ids=plan.light_ids, lights_m=np.array([geometry.cameras[cameras[li]].light_m
                                                                      for li in plan.lights]),
                          metadata={})
    report.cameras, report.lights = list(usable), plan.light_ids
    wb = defaultdict(list)
    by_light = _steps_by_light(capture)
    for n, light in enumerate(plan.lights):
        lid = f"l{light:03d}"
        t0 = time.perf_counter()
        loops, stacks = _light_stacks(capture, plan, light, by_light[light], report)
        report.raw_images += len(loops) * len(cameras)
        report.seconds["read"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        factors, by_loop = light_factors(plan, responses, light, loops, stacks)
        report.warnings.extend(factors.warnings)
        report.exposure_factors[lid] = by_loop  # per planned loop; NaN where missing or left out
        report.seconds["exposure factors"] += time.perf_counter() - t0
        for cam in usable:
            dn = [stacks[k][index[cam]] for k in range(len(loops))]
            try:
                outcome = process_image(dn, responses[cam], factors.factors, maps[cam],
                                        model_light(geometry, cameras, light), texels, report.seconds)
            except ProcessError as exc:
                outcome = exc
            brdf = _record_image(report, wb, cam, lid, outcome)
            if brdf is None:
                continue
            t0 = time.perf_counter()
            writer.add(cam, lid, brdf)
            report.images += 1
            report.seconds["write"] += time.perf_counter() - t0
        if progress is not None:
            progress("process", n + 1, len(plan.lights))
    report.dynamic_range_db = _dynamic_range(report, [responses[c] for c in usable])
    report.white_balance = {c: np.mean(v, axis=0).round(5).tolist() for c, v in wb.items()}
    if not report.images:
        raise ProcessError("no image could be processed: " + "; ".join(report.skipped[:5]))
    writer.close(metadata={"source": "paintlab process", "capture": str(capture.root),
                           "process": report.to_json(), **(metadata or {})})
    return report


def _dynamic_range(report: ProcessReport, curves: list) -> float:
    """The merge's dynamic range in dB with the median loop factors and the median camera's
    saturation and dark noise (both in linear units)."""
    factors = np.array([f for f in report.exposure_factors.values()], float)
    if not len(factors):
        return float("nan")
    with np.errstate(all="ignore"):
        median = np.nanmedian(factors, axis=0)
    saturation = np.median([c.inverse[:, c.saturation_dn].mean() for c in curves])
    noise = np.median([np.mean([np.interp(c.noise_dn, np.arange(c.inverse.shape[1]), c.inverse[ch]) - c.inverse[ch, 0]
                                for ch in range(3)]) for c in curves])
    return hdr.dynamic_range_db(median, saturation_linear=float(saturation), noise_linear=float(noise))


def model_light(geometry: DomeCalibration, cameras: list[str], light: int) -> np.ndarray:
    """The position of light ``light``: the flash of the camera with that index."""
    return geometry.cameras[cameras[light]].light_m
