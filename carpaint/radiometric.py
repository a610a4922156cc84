"""Radiometric calibration: each camera's per-channel response curve from an exposure series.

A camera maps the linear exposure s it collects (radiance x exposure time, here in units
of the full well) to a digital number DN = f(s), 12-bit, clipped at saturation. HDR
merging needs the inverse f^-1; this module recovers it, per camera and per channel, from
an exposure series of a static scene (the grey reflectance standards, the black velvet
around them and the LED board under the continuous calibration lamp; ``docs/capture-format.md``,
plan ``exposure-series``). The unknowns are the inverse curve and every sample pixel's
radiance; the data are the pixel's DN at each known exposure time. The scale of the curve
is arbitrary (radiance and curve trade it off), so every curve is normalised to 1 at its
saturation level.

Three methods, one registry (:data:`RESPONSE_METHODS`):

* ``"parametric"`` - the curve is the gamma family s = a (DN / 4095)^p, fitted on the full
  12-bit data. With ln s_ij = ln E_i + ln t_j the model is linear in (p, ln E_i), so it is
  solved in closed form by weighted least squares after centring every pixel's samples
  (the radiances drop out), with the noise in ln DN (not in ln t, which is known) and
  weights 1 / var(ln DN) from a fitted noise model (dark noise plus shot noise). Samples
  are selected by their *predicted* DN (iterated twice), not their observed DN, so that
  the cut at the noise floor and at saturation does not truncate the noise and bias the
  fit, and ln DN is corrected to second order for the bias of a log of a noisy value.
  One parameter per channel: robust and unbiased *if the sensor is in the gamma family*.
  The simulator's sensor is exactly that family (``rig_driver.sim.cameras``), so this
  method's accuracy on simulated data is an upper bound; a real camera with a toe or a
  shoulder needs a richer curve (a Mitsunaga-Nayar polynomial [Mitsunaga1999]), which is
  not implemented here.
* ``"debevec"`` - the non-parametric least-squares solution of [Debevec1997] (OpenCV's
  ``CalibrateDebevec``): a free log-exposure value per DN level with a second-difference
  smoothness penalty and a hat weighting. It makes no assumption about the curve's shape
  but is solved for a few hundred sample pixels only (its dense SVD grows with the cube of
  their number); they are chosen here to span the scene's radiances evenly, instead of
  OpenCV's grid over the frame, which would sample mostly the black background.
* ``"robertson"`` - the iterative maximum-likelihood estimate of [Robertson2003] (OpenCV's
  ``CalibrateRobertson``): alternates the radiance of every pixel with the mean exposure
  of every DN level. Non-parametric, cheap, noise-aware through its weights, but not
  smoothed, so sparsely populated levels are noisy; and a level's value is the mean of
  the samples that fell in it, which is biased where a large uniform area (a plateau: the
  background, a standard) spreads over a few levels by noise alone (errors in variables).
  It is given the same kind of radiance-balanced subset (:data:`ROBERTSON_PIXELS`), which
  halves that bias on this scene compared with every pixel.

OpenCV's calibrators accept 8-bit images only (``CV_8UC3``, 256 levels). For those two
methods the 12-bit data are quantised to 8 bits (DN >> 4, 16 DN per level), OpenCV's
256-entry curve is placed at the level centres (16 k + 7.5 DN) and expanded back to 4096
DN by linear interpolation (through 0 at DN 0, extrapolated linearly above the last
level). The quantisation costs them accuracy at low DN, where a level spans a large part
of the value (DN 40 lies in level 2, DN 32-47), and lets saturated values into their
solutions at the low hat weight of level 255. OpenCV takes exposure times in seconds as
float32; its channel order (BGR for its own image I/O) does not matter here, since the
channels are solved independently and the order is kept as given (RGB in captures).

Saturation is detected as the top level at which values pile up in the series (the
nominal 4095 if none do) less a margin of :data:`SATURATION_MARGIN_DN`. The temporal
dark noise ``noise_dn`` is estimated from the darkest quarter of the pixels (by their value
in the longest exposure) in the shortest exposures, by fitting a rounded Gaussian censored
at 0 DN (the sensor clips negative values, so the raw standard deviation would
underestimate it) and extrapolating its variance to zero signal (those pixels still see
some light). Values below :data:`NOISE_FLOOR_SIGMAS` times it are dropped. Through a
response with gamma < 1 the dark electrons are amplified near 0 DN, so the dark noise in
DN depends on the channel (about 1.5 to 2 DN in the simulator).

Memory and time: :func:`calibrate_responses` keeps :data:`SAMPLE_PIXELS` pixels per
camera and exposure (16384 x 8 x 3 x 2 bytes, 0.8 MB per camera). Per camera, the
parametric fit is a few vectorised passes over those samples, Debevec a dense SVD of
about 1900 x 460 per channel, Robertson a few iterations over 1000 pixels
(``bench/response.py`` has the numbers).

Domain: 12-bit frames, uint16, 0 .. 4095 DN, in (H, W, 3); exposure times in seconds.
Range: an inverse table (3, 4096) of linear exposure, monotonic, 0 at DN 0 for the
parametric method, 1 at ``saturation_dn``.

References
----------
[Debevec1997] P. Debevec, J. Malik, "Recovering High Dynamic Range Radiance Maps from
    Photographs", SIGGRAPH 1997.
[Robertson2003] M. Robertson, S. Borman, R. Stevenson, "Estimation-theoretic approach to
    dynamic range enhancement using multiple exposures", J. Electronic Imaging 12(2), 2003.
[Mitsunaga1999] T. Mitsunaga, S. Nayar, "Radiometric Self Calibration", CVPR 1999.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import optimize, special

from carpaint.raw_capture import RawCapture

log = logging.getLogger(__name__)

FORMAT = "paintlab-response"
VERSION = 1
MAX_DN = 4095
LEVELS = MAX_DN + 1
SATURATION_MARGIN_DN = 15  # saturated values scatter a few DN below the clip level (read noise)
NOISE_FLOOR_SIGMAS = 3.0  # values below this many dark-noise sigmas are noise, not signal
SAMPLE_PIXELS = 16384  # pixels per camera kept from every exposure (a fixed random subset of larger frames)
MIN_PIXELS = 20  # well-exposed pixels (in two exposures or more) a channel needs
DEBEVEC_PIXELS = 200  # Debevec's dense SVD is O(n^3) in its sample count
DEBEVEC_LAMBDA = 10.0  # OpenCV's default smoothness
ROBERTSON_PIXELS = 1000  # balanced subset: plateaus' noise biases the levels they crowd (see above)
ROBERTSON_ITERATIONS = 30
ROBERTSON_THRESHOLD = 0.01
# Parametric fit: samples whose predicted DN lies between this many noise sigmas above 0 and
# this many below saturation (the noise is then neither clipped nor cut off asymmetrically).
FIT_LOW_SIGMAS = 10.0
FIT_HIGH_SIGMAS = 4.0
FIT_ITERATIONS = 3
EXPONENT_RANGE = (0.1, 10.0)  # a gamma-type exponent outside it means the fit failed


@dataclass(frozen=True, eq=False)
class ResponseCurve:
    """One camera's inverse response, per channel, as a table over every 12-bit DN.

    ``inverse[c, dn]`` is the linear exposure (arbitrary scale per channel, 1 at
    ``saturation_dn``) that gives ``dn`` in channel c; monotonic non-decreasing and
    non-negative. ``saturation_dn``: values at or above it are saturated. ``noise_dn``:
    the temporal dark noise sigma in DN.
    """

    camera: str
    method: str
    inverse: np.ndarray
    saturation_dn: int
    noise_dn: float

    def __post_init__(self):
        inverse = np.array(self.inverse, dtype=np.float64)
        if inverse.shape != (3, LEVELS):
            raise ValueError(f"camera {self.camera}: inverse must be (3, {LEVELS}), got {inverse.shape}")
        if not np.isfinite(inverse).all():
            raise ValueError(f"camera {self.camera}: inverse has non-finite values")
        if (inverse[:, 0] < 0).any() or (np.diff(inverse, axis=1) < 0).any():
            raise ValueError(f"camera {self.camera}: inverse must be non-negative and non-decreasing")
        if not 0 < int(self.saturation_dn) <= MAX_DN:
            raise ValueError(f"camera {self.camera}: saturation_dn must be in 1..{MAX_DN}, got {self.saturation_dn}")
        if not (np.isfinite(self.noise_dn) and self.noise_dn >= 0):
            raise ValueError(f"camera {self.camera}: noise_dn must be finite and >= 0, got {self.noise_dn}")
        inverse.setflags(write=False)
        object.__setattr__(self, "inverse", inverse)
        object.__setattr__(self, "saturation_dn", int(self.saturation_dn))
        object.__setattr__(self, "noise_dn", float(self.noise_dn))

    def linearize(self, dn: np.ndarray) -> np.ndarray:
        """Linear exposure of 12-bit values by table lookup per channel.

        Domain: integer array (..., 3), 0 .. 4095 DN. Range: float32 (..., 3), 1 at saturation.
        Saturated values map to the table's value there and are not flagged: compare
        ``dn >= saturation_dn`` to find them."""
        dn = np.asarray(dn)
        if dn.ndim < 1 or dn.shape[-1] != 3:
            raise ValueError(f"camera {self.camera}: linearize expects (..., 3) values, got shape {dn.shape}")
        if not np.issubdtype(dn.dtype, np.integer):
            raise ValueError(f"camera {self.camera}: linearize expects integer DN, got {dn.dtype}")
        if dn.size and (int(dn.min()) < 0 or int(dn.max()) > MAX_DN):
            raise ValueError(f"camera {self.camera}: values outside 0..{MAX_DN} DN")
        table = self.inverse.T.astype(np.float32)  # (4096, 3)
        return table[dn, np.arange(3)]

    def dynamic_range_stops(self) -> float:
        """log2 of saturation over the noise floor, in linear exposure (the worst channel)."""
        floor = min(max(int(np.ceil(NOISE_FLOOR_SIGMAS * self.noise_dn)), 1), self.saturation_dn)
        low = self.inverse[:, floor]
        return float(np.log2(1.0 / low.max())) if (low > 0).all() else float("inf")

    def to_json(self) -> dict:
        return {"camera": self.camera, "method": self.method, "saturation_dn": self.saturation_dn,
                "noise_dn": round(self.noise_dn, 4),
                "inverse": [[float(f"{v:.6g}") for v in row] for row in self.inverse.tolist()]}

    @classmethod
    def from_json(cls, data: dict) -> ResponseCurve:
        missing = {"camera", "method", "inverse", "saturation_dn", "noise_dn"} - set(data)
        if missing:
            raise ValueError(f"response curve {data.get('camera', '?')}: missing {sorted(missing)}")
        return cls(str(data["camera"]), str(data["method"]), np.asarray(data["inverse"], dtype=np.float64),
                   int(data["saturation_dn"]), float(data["noise_dn"]))


# --------------------------------------------------------------------------- the fit


def fit_response(images: Sequence[np.ndarray], exposure_s: Sequence[float], *, method: str = "parametric",
                 camera: str = "") -> ResponseCurve:
    """One camera's response from frames of a static scene at several exposure times.

    Parameters
    ----------
    images : sequence of (H, W, 3) integer arrays, 12-bit DN (0 .. 4095), one per exposure.
    exposure_s : exposure times in seconds, positive, distinct, one per image (any order).
    method : one of :data:`RESPONSE_METHODS`.
    camera : the camera's id, for the result and for error messages.

    Frames larger than :data:`SAMPLE_PIXELS` pixels are subsampled (a fixed random subset).
    Raises ValueError, naming the camera, when the series cannot give a curve: fewer than 3
    exposures, exposures not distinct, frames all dark or all saturated, too few pixels
    well exposed at two exposures, an unknown method. (A bad series is refused rather than
    returned as a failed result: a calibration run is set up by a technician who must
    repeat it, and there is no partial curve worth keeping.)
    """
    name = camera or "?"
    _check_method(method, name)
    _check_exposure_count(len(images), name)
    if len(exposure_s) != len(images):
        raise ValueError(f"camera {name}: {len(images)} images but {len(exposure_s)} exposure times")
    arrays = [np.asarray(image) for image in images]
    shape = arrays[0].shape
    for n, image in enumerate(arrays):
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"camera {name}: image {n} must be (H, W, 3), got shape {image.shape}")
        if image.shape != shape:
            raise ValueError(f"camera {name}: image {n} is {image.shape}, image 0 is {shape}")
        if not np.issubdtype(image.dtype, np.integer):
            raise ValueError(f"camera {name}: image {n} must hold integer DN, got {image.dtype}")
        if image.size and (int(image.min()) < 0 or int(image.max()) > MAX_DN):
            raise ValueError(f"camera {name}: image {n} has values outside 0..{MAX_DN} DN (12-bit expected)")
    index = _sample_index(shape[0] * shape[1])
    values = np.stack([image.reshape(-1, 3)[index] for image in arrays], axis=1).astype(np.uint16)
    return _fit_series(values, np.asarray(exposure_s, dtype=np.float64), method=method, camera=camera)


def calibrate_responses(capture: RawCapture, *, method: str = "parametric",
                        progress: Callable[[str, int, int], None] | None = None) -> dict[str, ResponseCurve]:
    """Every camera's response from an exposure-series capture, keyed by camera id.

    Streams: each step's file is read once, and only every camera's sample pixels
    (:data:`SAMPLE_PIXELS` at most) are kept, so memory is cameras x steps x samples,
    not the capture's size. ``progress(stage, done, total)`` is called after each step
    read (stage ``"read"``) and each camera fitted (``"fit"``).
    """
    _check_method(method, "(all)")
    capture.require("exposure-series")
    steps = capture.steps
    _check_exposure_count(len(steps), "(all)")
    height, width = capture.frame_shape()
    index = _sample_index(height * width)
    samples: list[list[np.ndarray]] = [[] for _ in capture.cameras]
    exposures = np.empty((len(capture.cameras), len(steps)))
    for n, step in enumerate(steps):
        frames = capture.frames(step)
        for c in range(len(capture.cameras)):
            samples[c].append(frames[c].reshape(-1, 3)[index])
            exposures[c, n] = capture.exposure_us(step, c) * 1e-6
        del frames
        if progress is not None:
            progress("read", n + 1, len(steps))
    curves = {}
    for c, camera in enumerate(capture.cameras):
        curves[camera] = _fit_series(np.stack(samples[c], axis=1), exposures[c], method=method, camera=camera)
        samples[c] = []
        if progress is not None:
            progress("fit", c + 1, len(capture.cameras))
    return curves


def _check_method(method: str, camera: str) -> None:
    if method not in _FITTERS:
        raise ValueError(f"camera {camera}: unknown response method {method!r}; valid: {', '.join(_FITTERS)}")


def _check_exposure_count(count: int, camera: str) -> None:
    if count < 3:
        raise ValueError(f"camera {camera}: a response curve needs at least 3 exposures, got {count}")


def _sample_index(pixels: int) -> np.ndarray:
    """Which pixels of a frame are kept: all, or a fixed random subset of SAMPLE_PIXELS."""
    if pixels <= SAMPLE_PIXELS:
        return np.arange(pixels)
    return np.sort(np.random.default_rng(0).choice(pixels, SAMPLE_PIXELS, replace=False))


def _fit_series(values: np.ndarray, exposure_s: np.ndarray, *, method: str, camera: str) -> ResponseCurve:
    """The common path: values (N pixels, P exposures, 3) uint16, exposure_s (P,) seconds."""
    name = camera or "?"
    if not (np.isfinite(exposure_s).all() and (exposure_s > 0).all()):
        raise ValueError(f"camera {name}: exposure times must be positive and finite, got {exposure_s.tolist()}")
    if np.unique(exposure_s).size != exposure_s.size:
        raise ValueError(f"camera {name}: exposure times must be distinct, got {exposure_s.tolist()}")
    order = np.argsort(exposure_s)
    values, exposure_s = values[:, order], exposure_s[order]
    saturation = _saturation_dn(values)
    if np.quantile(values, 0.001) >= saturation:
        raise ValueError(f"camera {name}: all frames are saturated (>= {saturation} DN); "
                         "shorten the exposures or dim the lamp")
    noise = _dark_noise_dn(values, saturation)
    floor = max(NOISE_FLOOR_SIGMAS * noise, 1.0)
    if np.quantile(values[:, -1], 0.99) < floor:  # even the longest exposure is noise
        raise ValueError(f"camera {name}: all frames are dark (below the noise floor of {floor:.1f} DN); "
                         "is the calibration lamp on?")
    valid = (values >= floor) & (values < saturation)
    usable = (valid.sum(axis=1) >= 2).sum(axis=0)  # (3,) pixels well exposed at two exposures or more
    if (usable < MIN_PIXELS).any():
        raise ValueError(f"camera {name}: too few pixels are well exposed ({floor:.0f} .. {saturation} DN) in "
                         f"two exposures or more: {usable.tolist()} per channel, {MIN_PIXELS} needed")
    inverse = _FITTERS[method](values, exposure_s, valid=valid, saturation_dn=saturation, noise_dn=noise,
                               camera=name)
    if not np.isfinite(inverse).all():
        raise ValueError(f"camera {name}: the {method} fit gave a non-finite curve")
    inverse = np.maximum.accumulate(np.clip(inverse, 0.0, None), axis=1)
    top = inverse[:, saturation]
    if (top <= 0).any():
        raise ValueError(f"camera {name}: the {method} fit gave a flat curve")
    inverse = inverse / top[:, None]
    inverse[:, saturation] = 1.0
    log.debug("camera %s: %s response, saturation %d DN, dark noise %.2f DN", name, method, saturation, noise)
    return ResponseCurve(camera, method, inverse, saturation, noise)


def _saturation_dn(values: np.ndarray) -> int:
    """The clip level (the top value, where values pile up) less the margin; the nominal
    full scale when nothing piles up (or the top is implausibly low: a dark series)."""
    top = int(values.max())
    piled = np.count_nonzero(values == top) >= max(10, 1e-4 * values.size)
    clip = top if piled and top > MAX_DN // 2 else MAX_DN
    return clip - SATURATION_MARGIN_DN


def _dark_noise_dn(values: np.ndarray, saturation_dn: int) -> float:
    """Temporal dark noise sigma (DN), extrapolated to zero signal.

    The darkest quarter of the pixels (by their value in the longest exposure) is uniform
    enough to be one group; in each of the (up to three) shortest exposures its values are
    fitted as a rounded Gaussian censored at 0 DN, giving (mean, sigma) per exposure and
    channel. The dark pixels still collect some light, whose shot noise adds to the dark
    noise, so sigma^2 = sigma_0^2 + k mean is fitted over those exposures and sigma_0 (its
    value at zero signal) kept; the channels' mean is returned. Selecting the pixels in
    one exposure and measuring them in others keeps the selection out of the noise."""
    longest = values[:, -1].mean(axis=1)
    dark = values[longest <= np.quantile(longest, 0.25)][:, : min(3, values.shape[1] - 1)]
    sigmas = []
    for c in range(3):  # a few small 2-parameter fits
        points = []
        for j in range(dark.shape[1]):
            x = dark[:, j, c]
            x = x[x < saturation_dn]
            if x.size >= 50 and np.unique(x).size >= 2:
                points.append(_censored_gaussian(x.astype(np.int64)))
        if not points:
            continue
        mean, sigma = np.array(points).T
        if mean.size >= 2 and np.ptp(mean) > 0.5:
            slope, intercept = np.polyfit(mean, sigma**2, 1)
            sigma0 = np.sqrt(intercept) if 0 < intercept <= sigma[0] ** 2 and slope >= 0 else sigma[0]
        else:
            sigma0 = sigma[0]
        sigmas.append(float(sigma0))
    if not sigmas:
        log.warning("no dark pixels to estimate the dark noise from; assuming 1 DN")
        return 1.0
    return float(np.mean(sigmas))


def _censored_gaussian(x: np.ndarray) -> tuple[float, float]:
    """Maximum-likelihood (mu, sigma) of integer values x = clip(round(mu + sigma N(0, 1)), 0, None)."""
    counts = np.bincount(x).astype(np.float64)
    k = np.arange(counts.size, dtype=np.float64)

    def nll(theta):
        mu, sigma = theta[0], np.exp(theta[1])
        upper = special.ndtr((k + 0.5 - mu) / sigma)
        lower = special.ndtr((k - 0.5 - mu) / sigma)
        lower[0] = 0.0  # everything below 0 DN reads as 0
        return -np.sum(counts * np.log(np.maximum(upper - lower, 1e-300)))

    start = np.array([x.mean(), np.log(max(x.std(), 0.5))])
    result = optimize.minimize(nll, start, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-6})
    return float(result.x[0]), float(np.exp(result.x[1]))


# --------------------------------------------------------------------------- methods


def _fit_parametric(values, exposure_s, *, valid, saturation_dn, noise_dn, camera):
    """Gamma-type inverse s = a (DN / 4095)^p per channel, by weighted least squares in logs.

    Model: ln(DN_ij / 4095) = q ln t_j + b_i (q = 1 / p, b_i absorbs the pixel's radiance
    and a). Centring every pixel's samples by their weighted mean removes b_i, leaving one
    linear unknown per channel. Vectorised over (pixels, exposures, channels)."""
    dn = values.astype(np.float64)
    log_t = np.log(exposure_s)[None, :, None]
    sigma2 = noise_dn**2
    with np.errstate(divide="ignore"):
        log_dn = np.log(np.maximum(dn, 0.5) / MAX_DN)
    # first pass, on observed values; 100 DN is about 3 sigma of shot noise near full well
    use = (dn >= max(FIT_LOW_SIGMAS * noise_dn, 1.0)) & (dn < saturation_dn - 100)
    if ((use.sum(axis=1) >= 2).sum(axis=0) < MIN_PIXELS).any():
        use = valid  # a series too dark for the strict cut: the plain noise-floor cut
    weight = np.where(use, dn**2 / (sigma2 + dn), 0.0)  # first pass: shot-noise guess of 1 DN per DN
    q, b = _solve_log_linear(log_dn, log_t, weight, camera)
    for _ in range(FIT_ITERATIONS):
        predicted = MAX_DN * np.exp(q * log_t + b)  # (N, P, 3); nan where a pixel had no samples
        count = use.sum(axis=1, keepdims=True)
        fitted = use & (count >= 2)  # a pixel's own radiance absorbs 1 of its n samples' freedom
        residual2 = np.where(fitted, (dn - predicted) ** 2 * count / np.maximum(count - 1, 1), 0.0)
        pred_use = np.where(fitted, predicted, 0.0)
        kappa = np.clip(((residual2 - sigma2 * fitted) * pred_use).sum(axis=(0, 1))
                        / np.maximum((pred_use**2).sum(axis=(0, 1)), 1e-12), 0.0, None)  # (3,) shot noise DN/DN
        with np.errstate(invalid="ignore"):
            variance = sigma2 + kappa * predicted
            high = saturation_dn - FIT_HIGH_SIGMAS * np.sqrt(sigma2 + kappa * saturation_dn)
            use = ((predicted >= max(FIT_LOW_SIGMAS * noise_dn, 1.0)) & (predicted <= high)
                   & (dn >= 1) & (dn < saturation_dn))
        if ((use.sum(axis=1) >= 2).sum(axis=0) < MIN_PIXELS).any():
            break  # keep the previous solution
        # E[ln DN] = ln mu - var / (2 mu^2) to second order: undo that bias before fitting
        corrected = np.where(use, log_dn + variance / (2 * np.where(use, predicted, 1.0) ** 2), 0.0)
        weight = np.where(use, predicted**2 / np.where(use, variance, 1.0), 0.0)
        q, b = _solve_log_linear(corrected, log_t, weight, camera)
    exponent = 1.0 / q
    if not ((exponent > EXPONENT_RANGE[0]) & (exponent < EXPONENT_RANGE[1])).all():
        raise ValueError(f"camera {camera}: the parametric fit gave implausible exponents {exponent.round(3).tolist()}")
    x = np.arange(LEVELS, dtype=np.float64) / MAX_DN
    return x[None, :] ** exponent[:, None]


def _solve_log_linear(log_dn, log_t, weight, camera):
    """Weighted least squares of log_dn = q log_t + b_i per channel; q (3,), b (N, 1, 3)."""
    total = weight.sum(axis=1, keepdims=True)
    has = total > 0
    safe = np.where(has, total, 1.0)
    mean_l = (weight * log_dn).sum(axis=1, keepdims=True) / safe
    mean_t = (weight * log_t).sum(axis=1, keepdims=True) / safe
    dt = log_t - mean_t
    sxx = (weight * dt * dt).sum(axis=(0, 1))
    if (sxx <= 0).any():
        raise ValueError(f"camera {camera}: no pixel is well exposed at two different exposures")
    q = (weight * dt * (log_dn - mean_l)).sum(axis=(0, 1)) / sxx
    b = np.where(has, mean_l - q * mean_t, np.nan)
    return q, b


def _balanced_pixels(values, valid, count):
    """Up to ``count`` pixels spread evenly over the scene's radiances (for the OpenCV
    methods), ranked by their summed DN over the series, which grows with radiance whatever
    the curve: ``count`` equal bins in log of that sum, filled round-robin (one random pixel
    from every bin that has one, then a second, ...), so the large uniform areas (the
    background, the standards) do not crowd out the rest."""
    candidates = np.flatnonzero((valid.sum(axis=1) >= 2).all(axis=1))
    if candidates.size <= count:
        return candidates
    proxy = np.log1p(values[candidates].astype(np.float64).sum(axis=(1, 2)))
    span = max(float(proxy.max() - proxy.min()), 1e-12)
    bins = np.minimum(((proxy - proxy.min()) / span * count).astype(np.int64), count - 1)
    shuffled = np.random.default_rng(1).permutation(candidates.size)
    by_bin = shuffled[np.argsort(bins[shuffled], kind="stable")]
    sorted_bins = bins[by_bin]
    rank = np.arange(by_bin.size) - np.searchsorted(sorted_bins, sorted_bins)  # position within its bin
    chosen = by_bin[np.lexsort((sorted_bins, rank))[:count]]
    return np.sort(candidates[chosen])


def _to_8bit(values):
    """(N, P, 3) 12-bit -> list of P (1, N, 3) uint8 images, DN >> 4."""
    eight = (values >> 4).astype(np.uint8)
    return [np.ascontiguousarray(eight[None, :, j]) for j in range(values.shape[1])]


def _expand_8bit(curve, values, camera):
    """OpenCV's (256, 1, 3) exposure per 8-bit level -> (3, 4096) per DN: the level k
    at its centre 16 k + 7.5, linear between, through 0 at DN 0.

    Levels 0 (noise floor), 255 (saturated values mixed in) and levels no sample has
    (Robertson leaves them undefined) are not used. The top end, where few pixels are
    (one or two per level in a small frame), is replaced by a sample-count-weighted line
    in log-log over the levels in the top quarter of the used range, extrapolated up to
    4095, so that the normalisation at saturation does not rest on one noisy level."""
    curve = np.asarray(curve, dtype=np.float64).reshape(256, 3).T
    counts = np.stack([np.bincount((values[..., c] >> 4).ravel(), minlength=256) for c in range(3)])
    dn = np.arange(LEVELS, dtype=np.float64)
    out = np.empty((3, LEVELS))
    for c in range(3):  # per channel: the used levels differ
        inner = curve[c, 1:255]
        levels = np.flatnonzero((counts[c, 1:255] > 0) & np.isfinite(inner) & (inner > 0)) + 1
        if levels.size < 4:
            raise ValueError(f"camera {camera}: too few 8-bit levels observed for an OpenCV response curve")
        x = 16.0 * levels + 7.5
        y = curve[c, levels]
        top = x >= 0.75 * x[-1]
        if top.sum() < 4:
            top[-4:] = True
        slope, offset = np.polyfit(np.log(x[top]), np.log(y[top]), 1, w=np.sqrt(counts[c, levels[top]]))
        y = np.where(top, np.exp(offset + slope * np.log(x)), y)
        out[c] = np.interp(dn, np.concatenate([[0.0], x]), np.concatenate([[0.0], y]))
        above = dn > x[-1]
        out[c, above] = np.exp(offset + slope * np.log(dn[above]))
    return out


def _fit_debevec(values, exposure_s, *, valid, saturation_dn, noise_dn, camera):
    pixels = _balanced_pixels(values, valid, DEBEVEC_PIXELS)
    calibrate = cv2.createCalibrateDebevec(samples=int(pixels.size), lambda_=DEBEVEC_LAMBDA, random=False)
    # a 1 x n image and n samples: OpenCV's grid then takes every pixel
    curve = calibrate.process(_to_8bit(values[pixels]), exposure_s.astype(np.float32))
    return _expand_8bit(curve, values[pixels], camera)


def _fit_robertson(values, exposure_s, *, valid, saturation_dn, noise_dn, camera):
    values = values[_balanced_pixels(values, valid, ROBERTSON_PIXELS)]
    calibrate = cv2.createCalibrateRobertson(max_iter=ROBERTSON_ITERATIONS, threshold=ROBERTSON_THRESHOLD)
    # OpenCV divides every iteration's curve by its value at level 128, which is NaN (0 / 0)
    # when no sample has that level, and the NaN then spreads to the whole curve. A sentinel
    # pixel that reads level 128 at every exposure (level 0 in channels that do see 128)
    # defines it; a pixel only informs the levels it reads, so the rest is untouched, and
    # those levels are not used from the result (_expand_8bit sees the real values only).
    seen_128 = ((values >> 4) == 128).any(axis=(0, 1))
    sentinel = np.broadcast_to(np.where(seen_128, 0, 128 << 4), (1, values.shape[1], 3)).astype(values.dtype)
    feed = np.concatenate([values, sentinel]) if not seen_128.all() else values
    curve = calibrate.process(_to_8bit(feed), exposure_s.astype(np.float32))
    return _expand_8bit(curve, values, camera)


_FITTERS = {"parametric": _fit_parametric, "debevec": _fit_debevec, "robertson": _fit_robertson}
RESPONSE_METHODS = tuple(_FITTERS)


# --------------------------------------------------------------------------- files


def save_responses(path: str | os.PathLike, curves: dict[str, ResponseCurve]) -> None:
    """Write curves as ``{"format", "version", "method", "cameras": {id: curve}}`` (atomically)."""
    path = Path(path)
    methods = {curve.method for curve in curves.values()}
    document = {"format": FORMAT, "version": VERSION,
                "method": methods.pop() if len(methods) == 1 else "mixed",
                "cameras": {camera: curve.to_json() for camera, curve in curves.items()}}
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(document, separators=(",", ":")), encoding="utf-8")
    os.replace(tmp, path)


def load_responses(path: str | os.PathLike) -> dict[str, ResponseCurve]:
    """Curves written by :func:`save_responses`; a ValueError naming the file otherwise."""
    path = Path(path)
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read response curves ({exc.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a {FORMAT} file (invalid JSON: {exc})") from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} file")
    if document.get("version") != VERSION:
        raise ValueError(f"{path}: {FORMAT} version {document.get('version')!r} is not supported "
                         f"(this reader knows version {VERSION})")
    cameras = document.get("cameras")
    if not isinstance(cameras, dict):
        raise ValueError(f"{path}: 'cameras' must be an object of camera id -> curve")
    curves = {}
    for camera, data in cameras.items():
        try:
            curve = ResponseCurve.from_json(data)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: camera {camera}: {exc}") from None
        if curve.camera != camera:
            raise ValueError(f"{path}: the curve stored under {camera} is camera {curve.camera}'s")
        curves[camera] = curve
    return curves
