"""The model family's floor: the best fit of f_hom to a known truth, densely sampled.

Flakes under a refracting clear coat average to a lobe that outer-frame Beckmann lobes
cannot match exactly, so even a perfect measurement leaves an error. This module
measures that floor for a virtual paint: it samples the exact, noise-free spatial
average densely (uniform direction pairs over the dome's cap, plus pairs near the mirror
direction standing in for S_s) and fits it with many starts. Accuracy tests compare a
fit from a bundle with this floor instead of pretending the floor is zero.
"""

from __future__ import annotations

import numpy as np

from carpaint.extract import Samples, SampleSet
from carpaint.fit.result import FitResult
from carpaint.fit.staged import FitOptions, fit_samples
from carpaint.frame import uniform_cap_directions
from carpaint.virtual_paint import VirtualPaint


def dense_truth_samples(paint: VirtualPaint, *, pairs: int = 20000, gloss_pairs: int = 3000,
                        max_theta_deg: float = 75.0, seed: int = 0) -> Samples:
    """Exact truth at uniform direction pairs (S_d) and at pairs near the mirror direction (S_s)."""
    rng = np.random.default_rng(seed)
    cap = np.deg2rad(max_theta_deg)
    wi = uniform_cap_directions(rng, pairs, max_theta_rad=cap)
    wo = uniform_cap_directions(rng, pairs, max_theta_rad=cap)
    h = uniform_cap_directions(rng, gloss_pairs, max_theta_rad=0.15)
    wi_s = uniform_cap_directions(rng, gloss_pairs, max_theta_rad=np.deg2rad(60.0))
    wo_s = 2 * np.sum(wi_s * h, axis=-1, keepdims=True) * h - wi_s
    keep = (wo_s[:, 2] > np.cos(cap)) & (np.sum(wi_s * h, axis=-1) > 0)
    wi_s, wo_s = wi_s[keep], wo_s[keep]

    def sample_set(a, b):
        n = len(a)
        return SampleSet(a, b, paint.mean_brdf(a, b), np.zeros(n, int), np.arange(n))

    return Samples(diffuse=sample_set(wi, wo), gloss=sample_set(wi_s, wo_s))


def model_floor(paint: VirtualPaint, *, starts: int = 12, seed: int = 0, method: str = "trf",
                error: str = "gamma") -> FitResult:
    """The best fit of the model family to ``paint``'s exact truth (many starts, no noise).

    ``error`` is the fit error (``carpaint.fit.objective.ERRORS``); on exact data every
    unbiased form has the same target, but where the family cannot match the truth each
    settles on a different compromise.
    """
    samples = dense_truth_samples(paint, seed=seed)
    options = FitOptions(starts_diffuse=starts, starts_gloss=starts, max_samples=samples.diffuse.size,
                         method=method, seed=seed, error=error)
    return fit_samples(samples, options)
