"""HDR merge of the four exposure loops: estimated exposure factors and a weighted merge.

A measurement shoots every light in four loops, (FQ2, ISO 50), (FQ1, ISO 50), (FQ0, ISO
50) and (FQ0, ISO 400). Their exposure ratios are nominally known, but the flash energy
varies from shot to shot, so the factor of each loop is estimated from the data: for
every pair of loops of one light, the median ratio of linearised values over pixels
that are well exposed in both (all cameras together), then a least-squares solve of
the log factors over all pairs, with the first loop fixed at 1. A loop that overlaps no
other loop cannot be placed and is dropped with a warning naming it.

The merge is a weighted mean of value / factor over the loops. Weights trust
well-exposed pixels: zero at and above the response's saturation level, ramping up
from the noise floor, times the square of the exposure factor (Robertson et al. 2003:
the inverse variance of value / factor when read noise dominates; where shot noise
dominates it still favours the loop with the most light, which has the best
signal-to-noise ratio). A pixel that is below the noise floor
in every loop keeps the value of its brightest unsaturated loop (a real, if noisy,
measurement of something dark); a pixel saturated in every loop is NaN.

The dynamic range achieved is the ratio of the brightest value the merge can represent
(saturation in the dimmest loop) to the dark noise in the brightest loop, in dB
(20 log10), as EMVA 1288 defines it for a sensor.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

OVERLAP_LOW_NOISE = 10.0  # pixels used for ratios are this many noise sigmas above black
MIN_OVERLAP = 50  # pixels needed in both loops to trust their ratio
RAMP_NOISE = 4.0  # weights ramp from 0 at the noise floor to 1 at this many sigmas above it
SATURATION_MARGIN = 0.98  # weights fall to 0 at this fraction of the saturation level in DN


@dataclass(frozen=True)
class ExposureFactors:
    factors: np.ndarray  # (L,) relative to loop 0; NaN for a loop that could not be placed
    overlaps: np.ndarray  # (L, L) pixel counts used
    warnings: tuple[str, ...]


def _well_exposed(dn: np.ndarray, saturation_dn: int, noise_dn: float) -> np.ndarray:
    return (dn >= OVERLAP_LOW_NOISE * noise_dn) & (dn < SATURATION_MARGIN * saturation_dn)


def estimate_factors(samples: Sequence[tuple[np.ndarray, np.ndarray]], *, saturation_dn: int, noise_dn: float,
                     loops: Sequence[str] = ()) -> ExposureFactors:
    """Exposure factors of L loops from matching pixel samples.

    ``samples[k] = (dn, linear)``: the same pixels (any shape, matching across loops) in
    loop k, as raw DN and linearised values. Returns factors relative to loop 0."""
    count = len(samples)
    names = list(loops) or [f"loop {k}" for k in range(count)]
    good = [_well_exposed(dn, saturation_dn, noise_dn) for dn, _ in samples]
    rows, rhs, weights = [], [], []
    overlaps = np.zeros((count, count), int)
    for a in range(count):
        for b in range(a + 1, count):
            both = good[a] & good[b]
            n = int(np.count_nonzero(both))
            overlaps[a, b] = overlaps[b, a] = n
            if n < MIN_OVERLAP:
                continue
            ratio = np.median(np.log(samples[b][1][both].astype(float)) - np.log(samples[a][1][both].astype(float)))
            row = np.zeros(count)
            row[a], row[b] = -1.0, 1.0
            rows.append(row)
            rhs.append(ratio)
            weights.append(np.sqrt(n))
    # Loops connected to loop 0 through overlapping pairs can be placed; the rest cannot.
    placed, frontier = {0}, [0]
    while frontier:
        a = frontier.pop()
        for b in range(count):
            if b not in placed and overlaps[a, b] >= MIN_OVERLAP:
                placed.add(b)
                frontier.append(b)
    # A loop with hardly any well-exposed pixel carries no information the others lack
    # (a dim loop of a dark view): leaving it out is silent. Otherwise it is a warning.
    warnings = tuple(f"{names[k]} shares too few well-exposed pixels with the other loops to estimate its "
                     f"exposure; it is left out of the merge" for k in range(count)
                     if k not in placed and np.count_nonzero(good[k]) >= MIN_OVERLAP)
    factors = np.full(count, np.nan)
    factors[0] = 1.0
    if rows:
        A = np.array(rows) * np.array(weights)[:, None]
        y = np.array(rhs) * np.array(weights)
        A = np.vstack([A, np.eye(count)[0] * 1e3])  # loop 0 is the reference
        y = np.append(y, 0.0)
        keep = sorted(placed)
        solution, *_ = np.linalg.lstsq(A[:, keep], y, rcond=None)
        factors[keep] = np.exp(solution)
    return ExposureFactors(factors, overlaps, warnings)


def weights(dn: np.ndarray, *, saturation_dn: int, noise_dn: float) -> np.ndarray:
    """Trust in each pixel value: 0 at saturation and at the noise floor, 1 when well exposed."""
    dn = dn.astype(np.float32)
    low = np.clip((dn - noise_dn) / (RAMP_NOISE * noise_dn), 0.0, 1.0)
    top = SATURATION_MARGIN * saturation_dn
    high = np.clip((top - dn) / (0.05 * saturation_dn), 0.0, 1.0)
    return low * high


def merge(dn: Sequence[np.ndarray], linear: Sequence[np.ndarray], factors: np.ndarray, *, saturation_dn: int,
          noise_dn: float) -> np.ndarray:
    """One HDR image (..., 3) float32 from the loops' DN and linearised images, in units of
    loop 0's linear values. Loops whose factor is NaN are skipped."""
    use = [k for k in range(len(dn)) if np.isfinite(factors[k])]
    total = np.zeros(dn[use[0]].shape, np.float32)
    weight_sum = np.zeros_like(total)
    fallback = np.full(total.shape, np.nan, np.float32)
    fallback_factor = np.zeros(total.shape, np.float32)
    fallback_weight = np.zeros(total.shape, np.float32)
    for k in use:
        hat = weights(dn[k], saturation_dn=saturation_dn, noise_dn=noise_dn)
        value = linear[k] / np.float32(factors[k])
        total += hat * np.float32(factors[k]) ** 2 * value
        weight_sum += hat * np.float32(factors[k]) ** 2
        # The brightest loop that is not saturated, for pixels no loop exposes well.
        unsaturated = dn[k] < SATURATION_MARGIN * saturation_dn
        better = unsaturated & (np.float32(factors[k]) > fallback_factor)
        fallback = np.where(better, value, fallback)
        fallback_weight = np.where(better, hat, fallback_weight)
        fallback_factor = np.where(better, np.float32(factors[k]), fallback_factor)
    with np.errstate(invalid="ignore", divide="ignore"):
        merged = total / weight_sum
    # A pixel whose brightest unsaturated loop is at the noise floor is dark: dimmer loops
    # can only be darker, so what they read there is noise, amplified by 1 / factor.
    dark = fallback_weight <= 0
    return np.where((weight_sum > 0) & ~dark, merged, fallback).astype(np.float32)


def dynamic_range_db(factors: np.ndarray, *, saturation_linear: float, noise_linear: float) -> float:
    """20 log10 of (saturation in the dimmest loop) / (dark noise in the brightest loop)."""
    finite = factors[np.isfinite(factors)]
    if noise_linear <= 0 or not len(finite):
        return float("nan")
    return float(20 * np.log10((saturation_linear / finite.min()) / (noise_linear / finite.max())))
