"""The fit on domes and paints it was not tuned on (issue 11): direction weights, the
one-standard-error lobe rule, and the noise refusal, each on a paint of the zoo
(bench/zoo.py, docs/zoo.md) that failed before it.

The error bars are the zoo's: within 1.3 x the oracle (the model family's best fit to
the exact mean BRDF, measured by bench/zoo.py for the same paint and dome) + 0.02.
"""

from __future__ import annotations

import numpy as np
import pytest
from accuracy import held_out_pairs, relative_rms

from carpaint import bundle as bundle_io
from carpaint import extract, synth
from carpaint.brdf import CookTorrance
from carpaint.fit import FitOptions, fit_samples
from carpaint.fit.cells import direction_weights
from carpaint.frame import rusinkiewicz, uniform_cap_directions
from carpaint.virtual_paint import ColourShift, FlakeLayer, VirtualPaint

CAP = np.deg2rad(70.0)


def _ring(rng, count: int, lo_deg: float, hi_deg: float) -> np.ndarray:
    z = rng.uniform(np.cos(np.deg2rad(hi_deg)), np.cos(np.deg2rad(lo_deg)), count)
    phi = rng.uniform(0, 2 * np.pi, count)
    r = np.sqrt(1 - z**2)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def _histogram_distance(coords, weight, target, bins) -> float:
    """Total variation distance between weighted histograms of one Rusinkiewicz angle."""
    h = np.histogram(coords, bins, weights=weight)[0]
    t = np.histogram(target, bins)[0].astype(float)
    return 0.5 * float(np.abs(h / h.sum() - t / t.sum()).sum())


def test_direction_weights_make_a_crowded_horizon_weigh_as_the_cap_does():
    """Half the views at 72-80 degrees, as a ring dome has them: weighted, they cover the BRDF as the cap does.

    The weights act on the (theta_h, theta_d, phi_d) cells an isotropic BRDF depends on:
    a grazing pair measures the same value as any other pair of its cell, so it is not
    dropped, but a cell crowded by the horizon no longer outweighs the others.
    """
    rng = np.random.default_rng(3)
    n = 40_000
    wi = uniform_cap_directions(rng, n, max_theta_rad=CAP)
    wo = np.concatenate([uniform_cap_directions(rng, n // 2, max_theta_rad=CAP), _ring(rng, n // 2, 72, 80)])
    pixels = rng.choice([4.0, 16.0], n)
    w = direction_weights(wi, wo, pixels)
    assert w.sum() == pytest.approx(pixels.sum())
    grazing = np.arccos(wo[:, 2]) > CAP
    assert pixels[grazing].sum() / pixels.sum() == pytest.approx(0.5, abs=0.02)
    assert w[grazing].sum() / w.sum() < 0.15
    target = rusinkiewicz(*held_out_pairs(200_000, seed=9))
    mine = rusinkiewicz(wi, wo)
    for axis, top in ((0, np.pi / 2), (1, np.pi / 2)):
        bins = np.linspace(0, top, 19)
        before = _histogram_distance(mine[:, axis], pixels, target[:, axis], bins)
        after = _histogram_distance(mine[:, axis], w, target[:, axis], bins)
        assert after < 0.08 and after < 0.5 * before, (axis, before, after)
    # Samples of one cell keep their relative (pixel) weights.
    ratio = w / pixels
    same = np.isclose(ratio, ratio[0])
    assert same.sum() > 1 and np.unique(pixels[same]).size == 2


def _bundle(tmp_path, paint, cameras, layout, texels, noise, seed):
    root = synth.synthesize(paint, tmp_path / paint.name, geometry=synth.dome(cameras, layout=layout),
                            resolution=(texels, texels), noise=noise, seed=seed)
    return extract.extract(bundle_io.open_bundle(root))


def test_a_ring_dome_crowded_at_the_horizon_fits_the_cap(tmp_path):
    """Zoo z17: a narrow gloss and medium glitter on 36 cameras in rings at 16 x 16 px.

    45% of the samples lie at 70-80 degrees. Weighted by pixels the fit traded the cap
    for that ring (0.39 against the truth, the oracle's 0.16); weighted by directions it
    holds, and ``auto`` keeps it.
    """
    flakes = FlakeLayer(coverage=0.38, reflectance_rgb=(0.86, 0.46, 1.0), orientation_spread=0.25,
                        lobe_width=0.094, flakes_per_mm2=44.5)
    paint = VirtualPaint("z17", CookTorrance(0.063, ((0.77, 0.036, 0.033),)), ColourShift(), flakes)
    samples = _bundle(tmp_path, paint, 36, "rings", 16, 0.01, 1017)
    wi, wo = held_out_pairs()
    truth = paint.mean_brdf(wi, wo)
    result = fit_samples(samples)
    assert result.success, result.message
    assert result.details["weighting"] == "directions", result.details["weighting_held_out"]
    error = relative_rms(result.f_hom(wi, wo), truth)
    assert error < 1.3 * 0.162 + 0.02
    by_pixels = fit_samples(samples, FitOptions(weighting="pixels"))
    assert relative_rms(by_pixels.f_hom(wi, wo), truth) > 1.5 * error


def test_a_real_gloss_lobe_is_kept_on_clean_sparse_data(tmp_path):
    """Zoo z29: an in-family 2-lobe paint on 12 cameras at 8 x 8 px (the oracle: 0).

    The narrow gloss lobe cuts the held-out error from 0.8% to 0.7%, more than its
    standard error; the former fixed tolerance (5% + 0.002) threw it away (K = 1, 0.076).
    """
    paint = VirtualPaint("z29", CookTorrance(0.039, ((0.31, 0.25, 0.29), (0.81, 0.031, 0.052))))
    samples = _bundle(tmp_path, paint, 12, "fibonacci", 8, 0.014, 1029)
    result = fit_samples(samples)
    assert result.success, result.message
    assert result.lobe_count == 2, (result.lobe_errors, result.details["lobe_standard_errors"])
    wi, wo = held_out_pairs()
    assert relative_rms(result.f_hom(wi, wo), paint.mean_brdf(wi, wo)) < 0.02


def test_a_near_black_glittering_paint_is_not_refused_as_noise(tmp_path):
    """Zoo z14: kd = 0.001, a narrow gloss and fine glitter on 20 cameras at 8 x 8 px.

    Samples at one direction spread by 100%, and the model explains only a fifth of the
    spread about a constant, but pure noise explains none (tests/carpaint/test_fit_degradation.py).
    """
    flakes = FlakeLayer(coverage=0.34, reflectance_rgb=(0.38, 0.6, 0.58), orientation_spread=0.38,
                        lobe_width=0.072, flakes_per_mm2=371.0, interference_rgb=(0.7, 0.72, 0.45))
    colour = ColourShift((0.91, 0.94, 0.98), (1.1, 0.66, 1.25), 0.65, (1.01, 0.98, 0.99))
    paint = VirtualPaint("z14", CookTorrance(0.00094, ((0.77, 0.039, 0.057),)), colour, flakes)
    samples = _bundle(tmp_path, paint, 20, "fibonacci", 8, 0.012, 1014)
    result = fit_samples(samples)
    assert result.success, result.message
    assert 0.05 < result.quality["explained"] < 0.5
    wi, wo = held_out_pairs()
    assert relative_rms(result.f_hom(wi, wo), paint.mean_brdf(wi, wo)) < 1.3 * 0.194 + 0.02
