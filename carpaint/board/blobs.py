"""Step 1 of :func:`carpaint.board.detect_board`, blobs: the LED candidates of an image and their centres
(the top-hat by reconstruction, local maxima, plateaus merged, intensity-weighted centroids)."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

OPENING_DIAMETER_PX = 5  # wider than a line of merged LEDs (~3 px), narrower than a standard seen obliquely
RECONSTRUCTION_STEPS = 12  # geodesic dilations: enough to restore a standard's corners
PEAK_SNR = 6.0  # candidate peaks stand this many pixel-noise sigmas above the background
PEAK_FRACTION = 0.2  # ... and above this fraction of the typical LED peak
REFERENCE_PEAKS = 60  # the typical LED peak is the median of this many brightest peaks
PLATEAU_REACH_PX = 5.0  # peaks this close ...
PLATEAU_RATIO = 0.85  # ... with no dip below this fraction of the lower one between them are one LED
FLAT_MIN_AREA_PX = 8  # a blob at least this large (and FLAT_AREA_FACTOR times the typical blob) ...
FLAT_AREA_FACTOR = 3.0
FLAT_MEAN_RATIO = 0.8  # ... whose mean is this close to its peak is a plateau, not an LED
CROWDED_PX = 4.0  # nearer neighbours than this shrink the centroid window from 5 x 5 to 3 x 3
SQUARE_3 = np.ones((3, 3), np.uint8)
# A disc symmetric under 90-degree rotations (OpenCV's MORPH_ELLIPSE is not), so that a
# rotated image gives the rotated result.
_DISC = (np.hypot(*np.mgrid[-(OPENING_DIAMETER_PX // 2): OPENING_DIAMETER_PX // 2 + 1,
                            -(OPENING_DIAMETER_PX // 2): OPENING_DIAMETER_PX // 2 + 1])
         <= OPENING_DIAMETER_PX / 2).astype(np.uint8)


def sample(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at (x, y) pixel coordinates."""
    p = points.astype(np.float32)
    return cv2.remap(image, p[:, :1].T.copy(), p[:, 1:].T.copy(), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0.0).ravel()


def image_intensity(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, got {type(image).__name__}")
    if image.ndim == 3:
        if image.shape[-1] < 1:
            raise ValueError(f"image must have at least one channel, got shape {image.shape}")
        image = image.mean(axis=-1, dtype=np.float64 if image.dtype == np.float64 else np.float32)
    elif image.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
    if not (np.issubdtype(image.dtype, np.integer) or np.issubdtype(image.dtype, np.floating)):
        raise TypeError(f"image must be a real array, got dtype {image.dtype}")
    if min(image.shape) < 3:
        raise ValueError(f"image must be at least 3 x 3 pixels, got shape {image.shape}")
    intensity = image.astype(np.float32)
    if not np.all(np.isfinite(intensity)):
        raise ValueError("image must be finite")
    return intensity


def top_hat(intensity: np.ndarray) -> np.ndarray:
    """The image less its background by reconstruction: point sources and thin lines stay."""
    background = cv2.morphologyEx(intensity, cv2.MORPH_OPEN, _DISC)
    for _ in range(RECONSTRUCTION_STEPS):
        grown = np.minimum(cv2.dilate(background, SQUARE_3), intensity)
        if np.array_equal(grown, background):
            break
        background = grown
    return intensity - background


def find_blobs(top: np.ndarray, intensity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel centres (n, 2) (x, y) and top-hat peaks (n,) of the LED-like blobs.

    Every step treats the image's two axes alike (no raster-order tie-breaks), so a
    rotated image gives the rotated blobs.
    """
    # Pixel noise from the differences of neighbouring pixels (robust to the few edges and LEDs).
    steps = np.r_[np.diff(intensity, axis=0).ravel(), np.diff(intensity, axis=1).ravel()]
    noise = 1.4826 * np.median(np.abs(steps)) / np.sqrt(2.0)
    floor = max(PEAK_SNR * noise, 1e-6 * float(np.abs(intensity).max()), np.finfo(np.float32).tiny)
    local_max = (top >= cv2.dilate(top, SQUARE_3)) & (top > floor)
    if not local_max.any():
        return np.zeros((0, 2)), np.zeros(0)
    # A plateau (equal neighbouring maxima, a saturated LED) is one peak, at its middle.
    count, plateau, _, middles = cv2.connectedComponentsWithStats(local_max.astype(np.uint8), connectivity=8)
    ys, xs = np.nonzero(local_max)
    values = np.zeros(count)
    values[plateau[ys, xs]] = top[ys, xs]
    peaks, values = middles[1:], values[1:]
    reference = np.median(np.sort(values)[-REFERENCE_PEAKS:])
    threshold = max(floor, PEAK_FRACTION * reference)
    keep = values > threshold
    peaks, values = _merge_plateaus(top, peaks[keep], values[keep])
    if not len(peaks):
        return np.zeros((0, 2)), np.zeros(0)
    # Large flat blobs are what is left of a reflectance standard, not LEDs.
    count, labels, stats, _ = cv2.connectedComponentsWithStats((top > 0.5 * threshold).astype(np.uint8),
                                                                connectivity=8)
    sums = np.bincount(labels.ravel(), weights=top.ravel(), minlength=count)
    pixel = np.clip(np.round(peaks).astype(int), 0, np.array(top.shape[::-1]) - 1)
    blob = labels[pixel[:, 1], pixel[:, 0]]
    area = stats[blob, cv2.CC_STAT_AREA]
    large = np.maximum(FLAT_MIN_AREA_PX, FLAT_AREA_FACTOR * np.median(area))
    # A clipped (saturated) LED is flat too: its top reaches the image's highest value.
    clipped = intensity[pixel[:, 1], pixel[:, 0]] >= intensity.max()
    flat = (blob > 0) & (area >= large) & (sums[blob] / area >= FLAT_MEAN_RATIO * values) & ~clipped
    peaks, values = peaks[~flat], values[~flat]
    if not len(peaks):
        return np.zeros((0, 2)), np.zeros(0)
    return _centroids(np.maximum(top, 0.0), peaks), values


def _merge_plateaus(top: np.ndarray, peaks: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One peak for each LED whose top is flat (a saturated channel) with noise maxima on it.

    Two peaks a few pixels apart are one LED when the light between them never drops much
    below the lower of the two; neighbouring LEDs always leave a dip between them. Each
    group of such peaks becomes one at their value-weighted mean position.
    """
    if len(peaks) < 2:
        return peaks, values
    pairs = cKDTree(peaks).query_pairs(PLATEAU_REACH_PX, output_type="ndarray")
    if not len(pairs):
        return peaks, values
    fractions = np.linspace(0.25, 0.75, 3)
    between = peaks[pairs[:, :1]] + fractions[None, :, None] * (peaks[pairs[:, 1:]] - peaks[pairs[:, :1]])
    lowest = sample(top, between.reshape(-1, 2)).reshape(len(pairs), -1).min(axis=1)
    same = pairs[lowest >= PLATEAU_RATIO * np.minimum(values[pairs[:, 0]], values[pairs[:, 1]])]
    if not len(same):
        return peaks, values
    graph = coo_matrix((np.ones(len(same)), (same[:, 0], same[:, 1])), shape=(len(peaks), len(peaks)))
    _, group = connected_components(graph, directed=False)
    weight = np.bincount(group, weights=values)
    merged = np.stack([np.bincount(group, weights=values * peaks[:, k]) for k in (0, 1)], axis=-1) / weight[:, None]
    highest = np.zeros(len(weight))
    np.maximum.at(highest, group, values)
    return merged, highest


def _centroids(weight: np.ndarray, peaks: np.ndarray) -> np.ndarray:
    """Intensity-weighted centroids around the peaks (x, y), in a window that shrinks for crowded peaks.

    The window holds the pixels within half + 1/2 px of the peak along each axis, so that
    it is symmetric about a peak between pixels (a saturated plateau's middle).
    """
    if len(peaks) > 1:
        nearest = cKDTree(peaks).query(peaks, k=2)[0][:, 1]
    else:
        nearest = np.full(1, np.inf)
    pad = 3
    padded = np.pad(weight, pad).astype(np.float64)
    centres = peaks.astype(np.float64).copy()
    for half, chosen in ((2, nearest >= CROWDED_PX), (1, nearest < CROWDED_PX)):
        if not chosen.any():
            continue
        base = np.floor(peaks[chosen]).astype(int) - half - 1  # (m, 2) lowest candidate pixel
        grid = np.arange(2 * half + 3)
        px, py = base[:, :1] + grid, base[:, 1:] + grid  # (m, k) candidate columns and rows
        in_x = np.abs(px - peaks[chosen, :1]) <= half + 0.5 + 1e-9
        in_y = np.abs(py - peaks[chosen, 1:]) <= half + 0.5 + 1e-9
        rows = np.clip(py + pad, 0, padded.shape[0] - 1)
        cols = np.clip(px + pad, 0, padded.shape[1] - 1)
        window = padded[rows[:, :, None], cols[:, None, :]] * (in_y[:, :, None] & in_x[:, None, :])
        total = window.sum(axis=(1, 2))
        ok = total > 0
        cx = (window * px[:, None, :]).sum(axis=(1, 2)) / np.where(ok, total, 1.0)
        cy = (window * py[:, :, None]).sum(axis=(1, 2)) / np.where(ok, total, 1.0)
        centres[chosen] = np.where(ok[:, None], np.stack([cx, cy], axis=-1), centres[chosen])
    return centres
