"""BRDF sample extraction from a rectified bundle (the seed paper, section 4.2).

Two sample sets come out of one streaming pass over the images:

* **S_d** (diffuse and glitter lobes): each image is box-filtered with a patch size that
  adapts to theta_h: small patches near the specular peak, where the BRDF changes fast,
  large ones away from it, where averaging over many flakes tames their sparkle. Each
  patch average gets the exact wi, wo at its centre from the geometry.
* **S_s** (gloss lobe): only from images that contain the mirror direction. The highlight
  is found by the paper's procedure: take the n brightest pixels as seeds in turn, flood
  fill from the seed with a tolerance relative to its value, and accept the region if
  its area passes a threshold (a single flake's sparkle is a pixel or two); otherwise
  the next seed. The distance between the highlight's peak and the reflection point
  predicted from the geometry measures the calibration: an image whose highlight is too
  far off is dropped, and named. Accepted highlights are cut into 4 x 4 pixel patches.

Only samples are kept, never the images, so memory is bounded by the sample count.
"""

from __future__ import annotations

import logging
import warnings as python_warnings
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from carpaint.bundle import Bundle, ImageRef
from carpaint.frame import directions_from_points, half_diff, normalize

log = logging.getLogger(__name__)

FOOTPRINT_FIELDS = 5  # SampleSet.footprint: light and camera distance, half sides x and y, grid points per side
FOOTPRINT_GRID = 2  # quadrature points per side of a patch at most (exact up to 2 x 2 pixels, the midpoint rule beyond)
FOOTPRINT_MAX_THETA_H_RAD = np.deg2rad(30.0)  # beyond this the BRDF is smooth across any patch: centres


@dataclass(frozen=True)
class SampleSet:
    """BRDF samples: directions (N, 3), linear RGB (N, 3) in 1/sr and their source.

    ``weight`` is the number of pixels a sample averages: weighting the fit error by it
    makes every measured pixel count the same, however finely the adaptive patches cut
    the image near the specular peak.

    ``footprint`` (N, 5) says what a sample averages, so that a model can be averaged the
    same way (:meth:`quadrature`): the distances from the patch centre to the light and
    to the camera (m), the patch's half sides in x and y on the sample plane (m), and the
    quadrature points per side. A patch mean is the mean of the BRDF over the patch's
    pixels, not its value at the centre: across a 2-pixel patch at 16 px a side a narrow
    gloss lobe's flank changes fivefold, so centre values would read the flank 1.5 x too
    bright and pull the fitted lobe wide. Zeros: a point sample (its centre is exact).
    """

    wi: np.ndarray
    wo: np.ndarray
    rgb: np.ndarray
    camera: np.ndarray  # (N,) camera index in the bundle
    image: np.ndarray  # (N,) image index in the bundle
    weight: np.ndarray | None = None
    footprint: np.ndarray | None = None

    def __post_init__(self):
        if self.weight is None:
            object.__setattr__(self, "weight", np.ones(len(self.rgb)))
        if self.footprint is None:
            object.__setattr__(self, "footprint", np.zeros((len(self.rgb), FOOTPRINT_FIELDS)))

    @property
    def size(self) -> int:
        return len(self.rgb)

    @property
    def intensity(self) -> np.ndarray:
        """I = (R + G + B) / 3 (eq. 2)."""
        return self.rgb.mean(axis=-1)

    @property
    def theta_h(self) -> np.ndarray:
        return half_diff(self.wi, self.wo)[0]

    def subset(self, mask_or_index: np.ndarray) -> SampleSet:
        return SampleSet(*(a[mask_or_index] for a in self._arrays()))

    def _arrays(self):
        return self.wi, self.wo, self.rgb, self.camera, self.image, self.weight, self.footprint

    def quadrature(self, max_theta_h_rad: float = FOOTPRINT_MAX_THETA_H_RAD):
        """Directions that average a model over each sample's patch, and the matrix that averages them.

        Returns (wi (M, 3), wo (M, 3), average: sparse (N, M) or None when every sample is a
        point). Samples with a footprint and theta_h below ``max_theta_h_rad`` (where the
        BRDF bends fast: the gloss lobe and its flanks) get a g x g grid of points at the
        centres of g x g equal parts of the patch (g = the pixels per side, at most
        ``FOOTPRINT_GRID``: exact for patches of up to that many pixels a side, the midpoint
        rule beyond; 4 x 4 points cost the fit twice the time of 2 x 2 for little more); the
        others keep their centre.
        """
        cache = self.__dict__.setdefault("_quadrature_cache", {})  # the fit builds many errors on one set
        if max_theta_h_rad not in cache:
            cache[max_theta_h_rad] = self._quadrature(max_theta_h_rad)
        return cache[max_theta_h_rad]

    def _quadrature(self, max_theta_h_rad: float):
        grid = self.footprint[:, 4].astype(int)
        spread = (grid > 1) & (self.theta_h < max_theta_h_rad)
        if not spread.any():
            return self.wi, self.wo, None
        from scipy import sparse

        counts = np.where(spread, grid**2, 1)
        rows = np.repeat(np.arange(self.size), counts)
        # Each sample's points: its own index k in 0..g^2-1 gives (k // g, k % g) on its grid.
        k = np.arange(rows.size) - np.repeat(np.cumsum(counts) - counts, counts)
        g = np.where(spread, grid, 1)[rows]
        u = ((k % g) + 0.5) / g * 2 - 1
        v = ((k // g) + 0.5) / g * 2 - 1
        f = self.footprint[rows]
        offset = np.stack([u * f[:, 2], v * f[:, 3], np.zeros(rows.size)], axis=-1)
        lit = np.where(spread[rows, None], self.wi[rows] * f[:, :1] - offset, self.wi[rows])
        seen = np.where(spread[rows, None], self.wo[rows] * f[:, 1:2] - offset, self.wo[rows])
        wi, wo = normalize(lit), normalize(seen)
        average = sparse.csr_matrix((1.0 / counts[rows], (rows, np.arange(rows.size))), shape=(self.size, rows.size))
        return wi, wo, average

    @staticmethod
    def concatenate(sets: list[SampleSet]) -> SampleSet:
        sets = [s for s in sets if s.size] or sets[:1]
        if not sets:
            return SampleSet.empty()
        return SampleSet(*(np.concatenate(parts) for parts in zip(*(s._arrays() for s in sets), strict=True)))

    @staticmethod
    def empty() -> SampleSet:
        z3 = np.zeros((0, 3))
        zi = np.zeros(0, dtype=int)
        return SampleSet(z3, z3, z3, zi, zi, np.zeros(0), np.zeros((0, FOOTPRINT_FIELDS)))


def footprints(light_m: np.ndarray, camera_m: np.ndarray, points_m: np.ndarray, patch_px,
               size_m, resolution) -> np.ndarray:
    """``SampleSet.footprint`` of square patches of ``patch_px`` pixels centred at ``points_m``."""
    (sx, sy), (width, height) = size_m, resolution
    patch = np.broadcast_to(np.asarray(patch_px, float), points_m.shape[:-1])
    return np.stack([np.linalg.norm(light_m - points_m, axis=-1), np.linalg.norm(camera_m - points_m, axis=-1),
                     patch * sx / width / 2, patch * sy / height / 2, np.minimum(patch, FOOTPRINT_GRID)], axis=-1)


@dataclass(frozen=True)
class PatchRule:
    """S_d patch sizes by theta_h.

    The largest patch is ``1/blocks_per_side`` of the image side; it is halved once
    for every threshold theta_h is below (``halve_below_deg``, from the outside in), down
    to 2 pixels.
    """

    blocks_per_side: int = 4
    halve_below_deg: tuple[float, ...] = (20.0, 8.0)

    def base_patch(self, width: int) -> int:
        return max(2, width // self.blocks_per_side)

    def smallest_patch(self, width: int) -> int:
        """2 px, or 1 px for a coarse rectification (under 16 px a side: a texel is 6 mm or more)."""
        return 2 if width >= 16 else 1

    def level(self, theta_h_rad: np.ndarray) -> np.ndarray:
        deg = np.rad2deg(theta_h_rad)
        return sum((deg < t).astype(int) for t in self.halve_below_deg)


@dataclass(frozen=True)
class HighlightRule:
    """Parameters of the gloss highlight search (the paper's procedure)."""

    seeds: int = 20  # the n brightest pixels tried as seeds
    tolerance: float = 0.5  # flood fill keeps pixels >= tolerance * seed value
    min_area_fraction: float = 0.004  # area threshold, as a fraction of the image
    min_area_px: int = 4
    patch_px: int = 4  # S_s patch side, and at most 1/8 of the image side (see ``patch``)
    # Calibration: allowed highlight-to-prediction distance, the larger of a fixed
    # number of pixels and a fraction of the highlight's radius (a broad lobe's peak is
    # shifted by the cosine and Fresnel factors and the diffuse background).
    max_offset_px: float = 3.0
    max_offset_radius_fraction: float = 0.5
    margin_fraction: float = 0.1  # the predicted point must lie this far inside (of the side)
    # Edge highlights: a predicted point inside the margin or at most ``edge_reach_fraction``
    # of the side outside the image gives the patches within ``edge_window_fraction`` of
    # the side from it, cut to the part inside the sample (no search, no calibration check:
    # the peak may be cut off). The fit uses them only where interior highlights are few.
    edge_reach_fraction: float = 0.25
    edge_window_fraction: float = 0.35

    def patch(self, width: int) -> int:
        """S_s patch side for an image ``width`` px wide: ``patch_px``, but no more than 1/8 of
        the side (at 8 px a 4 px patch would average half a narrow gloss highlight into one
        sample, widening the fitted lobe twofold)."""
        return max(1, min(self.patch_px, width // 8))


@dataclass(frozen=True)
class HighlightCheck:
    """Calibration quality of one image that should contain the mirror direction."""

    camera: str
    light: str
    predicted_px: tuple[float, float]
    found_px: tuple[float, float] | None
    offset_px: float | None
    accepted: bool
    reason: str


@dataclass(frozen=True)
class Samples:
    diffuse: SampleSet  # S_d
    gloss: SampleSet  # S_s: patches of interior highlights, found and checked
    highlights: tuple[HighlightCheck, ...] = ()
    warnings: tuple[str, ...] = ()
    excluded_cameras: tuple[str, ...] = field(default=())
    details: dict = field(default_factory=dict)
    camera_ids: tuple[str, ...] = ()  # the bundle's cameras: SampleSet.camera indexes these
    cameras_m: np.ndarray | None = None  # their positions (C, 3)
    edge_gloss: SampleSet = field(default_factory=lambda: SampleSet.empty())  # patches near edge highlights


CLIP_MIN_FRACTION = 0.003
CLIP_MIN_PIXELS = 4
EXTRACT_BATCH = 64  # images box-filtered together: bounded memory, less per-image overhead
READ_THREADS = 2  # images decoded ahead while a batch is processed
SATURATION_MIN_IMAGES = 3  # images sharing one exact top value before it is called a saturation level
SATURATION_MIN_FRACTION = 0.05


def inspect_clipping(image: np.ndarray) -> tuple[np.ndarray, int, set[float]]:
    """Mask clipped pixels; report the channels' top values that hold a plateau.

    Returns (image, pixels masked, plateau tops). A measured BRDF image has a unique
    brightest pixel or a few; many pixels at exactly the same top value mean the sensor
    or an upstream step clipped them, and those pixels are set to NaN. The plateau tops
    (channels with at least CLIP_MIN_PIXELS pixels exactly at their maximum) prove
    nothing alone (a flat, quantised image has one); many images sharing the *same* top
    value do: :func:`extract` calls that a saturation level.
    """
    with np.errstate(invalid="ignore"), python_warnings.catch_warnings():
        python_warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN channels
        top = np.nanmax(image, axis=(0, 1))
    if not np.isfinite(top).all() or not (top > 0).all():
        return image, 0, set()
    at = image >= top  # NaN compares False
    count = at.sum(axis=(0, 1))
    tops = {float(t) for t, n in zip(top, count, strict=True) if n >= CLIP_MIN_PIXELS}
    fraction = count / (image.shape[0] * image.shape[1])
    plateau = (count >= CLIP_MIN_PIXELS) & (fraction >= CLIP_MIN_FRACTION)
    if not plateau.any():
        return image, 0, tops
    # Half-float quantisation ties pixels at the top of an image only where it is flat
    # near its top; a clipped channel has a plateau well above its typical value, or
    # covers most of an image that is not flat.
    median, bottom = np.nanmedian(image, axis=(0, 1)), np.nanmin(image, axis=(0, 1))
    clipped = plateau & ((top >= 1.1 * median) | ((fraction >= 0.5) & (bottom < 0.9 * top)))
    # A clipped region is an area. Quantisation also ties a one-pixel-wide line at the
    # top where a smooth image peaks along its border with iso-lines parallel to it (121
    # of 1600 ideal images of solid-3-lobe at 32 x 32): keep channels whose top set holds
    # a 2 x 2 block.
    for c in np.flatnonzero(clipped):
        t = at[..., c]
        clipped[c] = (t[:-1, :-1] & t[1:, :-1] & t[:-1, 1:] & t[1:, 1:]).any()
    if not clipped.any():
        return image, 0, tops
    mask = at[..., clipped].any(axis=-1)
    image = image.copy()
    image[mask] = np.nan
    return image, int(mask.sum()), tops


def mask_clipped(image: np.ndarray) -> tuple[np.ndarray, int]:
    """NaN out clipped pixels (see :func:`inspect_clipping`); returns (image, pixels masked)."""
    image, masked, _ = inspect_clipping(image)
    return image, masked


def _patch_means(image: np.ndarray, patch: int, min_valid: float = 0.5):
    """Box filter: non-overlapping patch means (h, w, 3) and a validity mask (h, w)."""
    height, width = image.shape[:2]
    h, w = height // patch, width // patch
    blocks = image[: h * patch, : w * patch].reshape(h, patch, w, patch, 3)
    valid = ~np.isnan(blocks).any(axis=-1)
    count = valid.sum(axis=(1, 3))
    total = np.where(valid[..., None], blocks, 0.0).sum(axis=(1, 3))
    ok = count >= min_valid * patch * patch
    means = total / np.maximum(count, 1)[..., None]
    return means, ok


def _plane_to_pixel(point_m: np.ndarray, size_m, resolution) -> tuple[float, float]:
    """Continuous (column, row) pixel coordinates of a point on the sample plane."""
    (sx, sy), (width, height) = size_m, resolution
    col = (point_m[0] + sx / 2) * width / sx - 0.5
    row = (sy / 2 - point_m[1]) * height / sy - 0.5
    return float(col), float(row)


def _pixel_to_plane(col: np.ndarray, row: np.ndarray, size_m, resolution) -> np.ndarray:
    (sx, sy), (width, height) = size_m, resolution
    x = (np.asarray(col, float) + 0.5) * sx / width - sx / 2
    y = sy / 2 - (np.asarray(row, float) + 0.5) * sy / height
    return np.stack([x, y, np.zeros_like(x)], axis=-1)


def mirror_point(light_m: np.ndarray, camera_m: np.ndarray) -> np.ndarray:
    """Where the mirror reflection of the light appears on the plane z = 0 from the camera."""
    t = camera_m[2] / (camera_m[2] + light_m[2])
    mirrored = np.array([light_m[0], light_m[1], -light_m[2]])
    return camera_m + t * (mirrored - camera_m)


def diffuse_samples(bundle: Bundle, refs: list[ImageRef], indices: np.ndarray, images: np.ndarray,
                    rule: PatchRule, *, any_invalid: bool | None = None) -> SampleSet:
    """S_d samples of a batch of images (B, H, W, 3) (adaptive box filter), vectorised over the batch.

    ``any_invalid``: whether any pixel may be NaN (found out here when None).
    """
    width, height = bundle.resolution
    base = rule.base_patch(width)
    lights_m = bundle.lights_m[[r.light_index for r in refs]]
    cameras_m = bundle.cameras_m[[r.camera_index for r in refs]]
    # Level of each base block from theta_h at the block centre.
    bh, bw = height // base, width // base
    centres = _pixel_to_plane(*np.meshgrid(np.arange(bw) * base + (base - 1) / 2,
                                           np.arange(bh) * base + (base - 1) / 2),
                              bundle.size_m, bundle.resolution)
    wi_b, wo_b = directions_from_points(lights_m[:, None, None], cameras_m[:, None, None], centres[None])
    block_level = rule.level(half_diff(wi_b, wo_b)[0])  # (B, bh, bw)
    blocks = images[:, : bh * base, : bw * base].reshape(len(refs), bh, base, bw, base, 3)
    if any_invalid is None:
        any_invalid = bool(np.isnan(images).any())
    parts = []
    for level in range(len(rule.halve_below_deg) + 1):
        patch = max(rule.smallest_patch(width), base >> level)
        b, block_row, block_col = np.nonzero(block_level == level)
        if b.size == 0:
            continue
        # Tile each base block from its own corner, so a patch never leaves its block
        # and no pixel is averaged twice; where patch does not divide base (base 5 or
        # 175, say) the block's last base % patch rows and columns are left out.
        factor = base // patch
        chosen = blocks[b, block_row, : factor * patch, block_col, : factor * patch]  # (n, fp, fp, 3)
        sub = chosen.reshape(b.size, factor, patch, factor, patch, 3)
        if any_invalid:
            valid = ~np.isnan(sub).any(axis=-1)
            count = valid.sum(axis=(2, 4))
            means = np.where(valid[..., None], sub, 0.0).sum(axis=(2, 4)) / np.maximum(count, 1)[..., None]
            ok = count >= 0.5 * patch * patch
        else:
            means = sub.sum(axis=(2, 4), dtype=np.float64) / (patch * patch)
            ok = np.ones(means.shape[:3], bool)
        n, sub_row, sub_col = np.nonzero(ok)
        b, block_row, block_col = b[n], block_row[n], block_col[n]
        rows = block_row * base + sub_row * patch
        cols = block_col * base + sub_col * patch
        parts.append((b, means[n, sub_row, sub_col], np.full(b.size, float(patch * patch)),
                      _pixel_to_plane(cols + (patch - 1) / 2, rows + (patch - 1) / 2, bundle.size_m,
                                      bundle.resolution)))
    if not parts:
        return SampleSet.empty()
    b, rgb, weight, points = (np.concatenate(p) for p in zip(*parts, strict=True))
    wi, wo = directions_from_points(lights_m[b], cameras_m[b], points)
    camera = np.array([r.camera_index for r in refs])[b]
    footprint = footprints(lights_m[b], cameras_m[b], points, np.sqrt(weight), bundle.size_m, bundle.resolution)
    return SampleSet(wi, wo, rgb, camera, np.asarray(indices)[b], weight, footprint)


def find_highlight(intensity: np.ndarray, rule: HighlightRule) -> tuple[np.ndarray, str] | tuple[None, str]:
    """The paper's highlight search. Returns (region mask, "") or (None, reason)."""
    finite = np.where(np.isfinite(intensity), intensity, -np.inf)
    order = np.argsort(finite, axis=None)[::-1][: rule.seeds]
    min_area = max(rule.min_area_px, int(rule.min_area_fraction * intensity.size))
    visited = np.zeros(intensity.shape, bool)
    for flat in order:
        seed = np.unravel_index(flat, intensity.shape)
        value = finite[seed]
        if visited[seed] or not np.isfinite(value) or value <= 0:
            continue
        labels, _ = ndimage.label(finite >= rule.tolerance * value)
        region = labels == labels[seed]
        visited |= region
        if region.sum() >= min_area:
            return region, ""
    return None, f"no bright region of at least {min_area} px among the {rule.seeds} brightest pixels"


def _peak_px(smooth: np.ndarray) -> tuple[float, float]:
    """Sub-pixel (column, row) of the highlight's peak in a smoothed intensity (-inf outside it).

    A Gaussian (a quadratic in log intensity) is fitted by least squares to the pixels
    above 80% of the maximum, and its vertex is the peak. The weighted centroid of those
    pixels, used where the fit is not a maximum (too few pixels, a ridge), is biased
    towards the image centre when a broad highlight is cut by the image border: on an
    ideal bundle it put a well calibrated camera's highlight 3.5 px off and excluded it.
    """
    top = smooth.max()
    rows, cols = np.nonzero(smooth >= 0.8 * top)
    weights = smooth[rows, cols]
    centroid = (float(np.average(cols, weights=weights)), float(np.average(rows, weights=weights)))
    if rows.size < 6:
        return centroid
    r0, c0 = np.unravel_index(np.argmax(smooth), smooth.shape)
    x, y = (cols - c0).astype(float), (rows - r0).astype(float)
    design = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], axis=-1)
    coef, _, rank, _ = np.linalg.lstsq(design, np.log(weights / top), rcond=None)
    hessian = np.array([[2 * coef[3], coef[4]], [coef[4], 2 * coef[5]]])
    if rank < 6 or not (np.linalg.eigvalsh(hessian) < 0).all():
        return centroid
    dx, dy = np.linalg.solve(hessian, -coef[1:3])
    return float(c0 + dx), float(r0 + dy)


def gloss_samples(bundle: Bundle, ref: ImageRef, image_index: int, image: np.ndarray,
                  rule: HighlightRule) -> tuple[SampleSet, HighlightCheck | None]:
    """S_s samples of one image, with the calibration check of its highlight."""
    width, height = bundle.resolution
    light_m, camera_m = bundle.image_positions(ref)
    predicted = _plane_to_pixel(mirror_point(light_m, camera_m), bundle.size_m, bundle.resolution)
    mx, my = rule.margin_fraction * width, rule.margin_fraction * height
    if not (mx - 0.5 <= predicted[0] <= width - 0.5 - mx and my - 0.5 <= predicted[1] <= height - 0.5 - my):
        return SampleSet.empty(), None
    return _highlight_samples(bundle, ref, image_index, image, rule, predicted, light_m, camera_m)


def edge_gloss_samples(bundle: Bundle, ref: ImageRef, image_index: int, image: np.ndarray,
                       rule: HighlightRule) -> SampleSet:
    """Patches near a mirror point at (or just beyond) the sample's edge, cut to the part inside.

    Empty unless the predicted point lies within the margin of the edge or at most
    ``edge_reach_fraction`` of the side outside it. Nothing is searched or checked: a
    highlight cut by the edge has no reliable peak.
    """
    width, height = bundle.resolution
    light_m, camera_m = bundle.image_positions(ref)
    col, row = _plane_to_pixel(mirror_point(light_m, camera_m), bundle.size_m, bundle.resolution)
    mx, my = rule.margin_fraction * width, rule.margin_fraction * height
    if mx - 0.5 <= col <= width - 0.5 - mx and my - 0.5 <= row <= height - 0.5 - my:
        return SampleSet.empty()  # an interior highlight: gloss_samples' business
    rx, ry = rule.edge_reach_fraction * width, rule.edge_reach_fraction * height
    if not (-rx <= col <= width - 1 + rx and -ry <= row <= height - 1 + ry):
        return SampleSet.empty()
    p = rule.patch(width)
    means, ok = _patch_means(image, p)
    centre_col = np.arange(means.shape[1]) * p + (p - 1) / 2
    centre_row = np.arange(means.shape[0]) * p + (p - 1) / 2
    near = (np.hypot((centre_col[None, :] - col) / width, (centre_row[:, None] - row) / height)
            <= rule.edge_window_fraction)
    rows, cols = np.nonzero(ok & near)
    if rows.size == 0:
        return SampleSet.empty()
    points = _pixel_to_plane(centre_col[cols], centre_row[rows], bundle.size_m, bundle.resolution)
    wi, wo = directions_from_points(light_m, camera_m, points)
    n = rows.size
    return SampleSet(wi, wo, means[rows, cols], np.full(n, ref.camera_index), np.full(n, image_index),
                     np.full(n, float(p * p)),
                     footprints(light_m, camera_m, points, p, bundle.size_m, bundle.resolution))


def _highlight_samples(bundle: Bundle, ref: ImageRef, image_index: int, image: np.ndarray, rule: HighlightRule,
                       predicted: tuple[float, float], light_m: np.ndarray, camera_m: np.ndarray):
    width, height = bundle.resolution
    intensity = image.mean(axis=-1)
    region, reason = find_highlight(intensity, rule)

    def check(found, offset, accepted, why):
        return HighlightCheck(ref.camera, ref.light, predicted, found, offset, accepted, why)

    if region is None:
        return SampleSet.empty(), check(None, None, False, reason)
    if np.isnan(intensity[ndimage.binary_dilation(region)]).any():
        # Masked (clipped or invalid) pixels touch the highlight: its peak and shape are
        # unknown, so it can neither fit the gloss lobe nor judge the calibration.
        return SampleSet.empty(), check(None, None, False, "highlight touches clipped or invalid pixels")
    smooth = ndimage.uniform_filter(np.where(np.isfinite(intensity), intensity, 0.0), 3)
    found = _peak_px(np.where(region, smooth, -np.inf))
    offset = float(np.hypot(found[0] - predicted[0], found[1] - predicted[1]))
    radius_px = np.sqrt(region.sum() / np.pi)
    if offset > max(rule.max_offset_px, rule.max_offset_radius_fraction * radius_px):
        return SampleSet.empty(), check(found, offset, False,
                                        f"highlight {offset:.1f} px from the predicted reflection point")
    p = rule.patch(width)
    rr, cc = np.nonzero(region)
    r0, r1 = max(0, rr.min() - p), min(height, rr.max() + 1 + p)
    c0, c1 = max(0, cc.min() - p), min(width, cc.max() + 1 + p)
    # Align the patch grid on the found peak so a patch is centred on it.
    r0 = max(0, r0 - ((r0 - int(round(found[1])) + p // 2) % p))
    c0 = max(0, c0 - ((c0 - int(round(found[0])) + p // 2) % p))
    means, ok = _patch_means(image[r0:r1, c0:c1], p)
    rows, cols = np.nonzero(ok)
    points = _pixel_to_plane(c0 + cols * p + (p - 1) / 2, r0 + rows * p + (p - 1) / 2,
                             bundle.size_m, bundle.resolution)
    wi, wo = directions_from_points(light_m, camera_m, points)
    n = len(rows)
    samples = SampleSet(wi, wo, means[rows, cols], np.full(n, ref.camera_index), np.full(n, image_index),
                        np.full(n, float(p * p)), footprints(light_m, camera_m, points, p, bundle.size_m,
                                                            bundle.resolution))
    return samples, check(found, offset, True, "")


def _batch_tops(images: np.ndarray, any_invalid: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per image and channel of a batch (B, H, W, 3): the top value and how many pixels hold it."""
    if any_invalid:
        with np.errstate(invalid="ignore"), python_warnings.catch_warnings():
            python_warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN channels
            top = np.nanmax(images, axis=(1, 2))
    else:
        top = images.max(axis=(1, 2))
    count = np.count_nonzero(images >= top[:, None, None, :], axis=(1, 2))
    return top, count


def _mirror_pixels(bundle: Bundle) -> np.ndarray:
    """Predicted mirror point of every image, as continuous (column, row) pixel coordinates (N, 2)."""
    lights = bundle.lights_m[[r.light_index for r in bundle.images]]
    cameras = bundle.cameras_m[[r.camera_index for r in bundle.images]]
    t = cameras[:, 2] / (cameras[:, 2] + lights[:, 2])
    mirrored = lights * np.array([1.0, 1.0, -1.0])
    point = cameras + t[:, None] * (mirrored - cameras)
    (sx, sy), (width, height) = bundle.size_m, bundle.resolution
    return np.stack([(point[:, 0] + sx / 2) * width / sx - 0.5, (sy / 2 - point[:, 1]) * height / sy - 0.5], -1)


def _gloss_kind(bundle: Bundle, rule: HighlightRule) -> np.ndarray:
    """0: no mirror point near the sample; 1: an interior highlight; 2: an edge highlight."""
    width, height = bundle.resolution
    col, row = _mirror_pixels(bundle).T
    mx, my = rule.margin_fraction * width, rule.margin_fraction * height
    interior = (mx - 0.5 <= col) & (col <= width - 0.5 - mx) & (my - 0.5 <= row) & (row <= height - 0.5 - my)
    rx, ry = rule.edge_reach_fraction * width, rule.edge_reach_fraction * height
    reach = (-rx <= col) & (col <= width - 1 + rx) & (-ry <= row) & (row <= height - 1 + ry)
    return np.where(interior, 1, np.where(reach, 2, 0))


def extract(bundle: Bundle, *, patch_rule: PatchRule = PatchRule(),
            highlight_rule: HighlightRule = HighlightRule(),
            progress: Callable[[int, int], None] | None = None) -> Samples:
    """Extract S_d and S_s from every image of ``bundle``, streaming.

    Images are read ahead on ``READ_THREADS`` threads (the EXR decoder releases the GIL)
    and processed in batches of ``EXTRACT_BATCH``: memory holds two batches at most.
    Which images can hold a highlight follows from the geometry alone, before any pixel.
    """
    diffuse, gloss, edge, checks, clipped = [], [], [], [], []
    levels: Counter[float] = Counter()
    brightest = 0.0
    total = len(bundle.images)
    kind = _gloss_kind(bundle, highlight_rule)
    width, height = bundle.resolution
    buffer = np.empty((EXTRACT_BATCH, height, width, 3), np.float32)  # one batch, reused
    batch: list[tuple[int, ImageRef]] = []

    def flush():
        nonlocal brightest
        if not batch:
            return
        n_, refs = zip(*batch, strict=True)
        stacked = buffer[: len(batch)]
        any_invalid = bool(np.isnan(stacked).any())
        top, count = _batch_tops(stacked, any_invalid)
        if np.isfinite(top).any():
            brightest = max(brightest, float(np.nanmax(top)))
        # Only images with a plateau at their top can be clipped (inspect_clipping's first test).
        plateau = ((count >= CLIP_MIN_PIXELS) & (count >= CLIP_MIN_FRACTION * stacked.shape[1] * stacked.shape[2])
                   & np.isfinite(top) & (top > 0)).any(axis=1)
        keep = np.ones(len(batch), bool)
        for b in range(len(batch)):
            if plateau[b]:
                stacked[b], masked, tops = inspect_clipping(stacked[b])
                if masked:
                    clipped.append(f"{refs[b].camera}/{refs[b].light}")
                    keep[b] = not np.isnan(stacked[b]).all()
            elif np.isfinite(top[b]).all() and (top[b] > 0).all():
                tops = {float(t) for t, c in zip(top[b], count[b], strict=True) if c >= CLIP_MIN_PIXELS}
            else:
                tops = set()
            levels.update(tops)
            if keep[b] and kind[n_[b]] == 1:
                samples, check = gloss_samples(bundle, refs[b], n_[b], stacked[b], highlight_rule)
                if check is not None:
                    checks.append(check)
                    gloss.append(samples)
            elif keep[b] and kind[n_[b]] == 2:
                edge.append(edge_gloss_samples(bundle, refs[b], n_[b], stacked[b], highlight_rule))
        kept = np.flatnonzero(keep)
        if kept.size:
            diffuse.append(diffuse_samples(bundle, [refs[b] for b in kept], np.array(n_)[kept],
                                           stacked if kept.size == len(batch) else stacked[kept], patch_rule,
                                           any_invalid=any_invalid or bool(clipped)))
        batch.clear()

    for n, (ref, image) in enumerate(bundle.iter_images(threads=READ_THREADS)):
        buffer[len(batch)] = image
        batch.append((n, ref))
        if len(batch) >= EXTRACT_BATCH:
            flush()
        if progress is not None:
            progress(n + 1, total)
    flush()
    warnings, excluded = [], []
    # A camera whose highlights are consistently off is badly calibrated: drop all of it.
    by_camera: dict[str, list[HighlightCheck]] = {}
    for c in checks:
        if c.offset_px is not None:
            by_camera.setdefault(c.camera, []).append(c)
    for camera, camera_checks in by_camera.items():
        if all(not c.accepted for c in camera_checks):
            worst = max(c.offset_px for c in camera_checks)
            excluded.append(camera)
            warnings.append(f"camera {camera}: highlight {worst:.1f} px from the reflection point "
                            f"predicted by its position in {len(camera_checks)} image(s); camera excluded "
                            f"as badly calibrated")
    for c in checks:
        if not c.accepted and c.camera not in excluded:
            warnings.append(f"image {c.camera}/{c.light} dropped from S_s: {c.reason}")
    s_d = SampleSet.concatenate(diffuse)
    s_s = SampleSet.concatenate(gloss)
    s_e = SampleSet.concatenate(edge)
    if excluded:
        bad = np.array([bundle.camera_ids.index(c) for c in excluded])
        s_d = s_d.subset(~np.isin(s_d.camera, bad))
        s_s = s_s.subset(~np.isin(s_s.camera, bad))
        s_e = s_e.subset(~np.isin(s_e.camera, bad))
    # A saturation level is a ceiling: many images top out at exactly that value and no
    # pixel anywhere exceeds it. (Flat, noise-free images can share a top value too, but
    # brighter images then lie above it.)
    saturated, level = levels.most_common(1)[0][::-1] if levels else (0, None)
    if saturated < max(SATURATION_MIN_IMAGES, SATURATION_MIN_FRACTION * total) or level < brightest:
        saturated, level = 0, None
    else:
        warnings.append(f"{saturated} of {total} images top out at exactly {level:.6g}: the sensor or an upstream "
                        f"step saturated there")
    if clipped:
        warnings.append(f"{len(clipped)} of {total} images clipped at their maximum (first: {clipped[0]}); "
                        f"their clipped pixels were excluded")
    for w in warnings:
        log.warning(w)
    return Samples(diffuse=s_d, gloss=s_s, highlights=tuple(checks), warnings=tuple(warnings),
                   excluded_cameras=tuple(excluded),
                   details={"images": total, "clipped_images": len(clipped), "saturated_images": saturated,
                            "saturation_level": level},
                   camera_ids=bundle.camera_ids, cameras_m=bundle.cameras_m, edge_gloss=s_e)
