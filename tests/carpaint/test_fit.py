"""Fitting the homogeneous model: objective, optimisers, lobe choice and accuracy against truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from accuracy import held_out_pairs, relative_rms

from carpaint.brdf import CookTorrance
from carpaint.extract import Samples, SampleSet
from carpaint.fit import FIT_METHODS, FitOptions, FitResult, fit_samples
from carpaint.fit.floor import dense_truth_samples, model_floor
from carpaint.fit.objective import ERRORS, PENALTY, RelativeError, plausible
from carpaint.fit.staged import fit_intensity
from carpaint.frame import uniform_cap_directions
from carpaint.virtual_paint import preset

FLAKE_PRESETS = ("silver-metallic", "dark-blue-metallic", "green-blue-pearl")


def _random_samples(x: np.ndarray, count: int = 3000, seed: int = 0) -> SampleSet:
    rng = np.random.default_rng(seed)
    wi = uniform_cap_directions(rng, count, max_theta_rad=1.2)
    wo = uniform_cap_directions(rng, count, max_theta_rad=1.2)
    value = CookTorrance.from_vector(x)(wi, wo)
    return SampleSet(wi, wo, np.repeat(value[:, None], 3, axis=1), np.zeros(count, int), np.arange(count),
                     rng.uniform(1, 16, count))


@pytest.mark.parametrize("error", sorted(ERRORS))
def test_gradient_matches_finite_differences(error):
    x = np.array([0.1, 0.5, 0.3, 0.2, 1.0, 0.06, 0.05])
    samples = _random_samples(x)
    objective = RelativeError.build(samples, scale=1.0, template=x * [1.3, 0.7, 1.2, 0.8, 1.1, 1.3, 0.9],
                                    error=error)
    x0 = objective.template.copy()
    value, gradient = objective.value_and_gradient(x0)
    numeric = np.empty_like(x0)
    for n in range(x0.size):
        step = 1e-6 * max(abs(x0[n]), 1e-3)
        up, down = x0.copy(), x0.copy()
        up[n] += step
        down[n] -= step
        numeric[n] = (objective.value(up) - objective.value(down)) / (2 * step)
    assert value == pytest.approx(objective.value(x0))
    np.testing.assert_allclose(gradient, numeric, rtol=1e-4, atol=1e-9)


def _glinting_patch(count: int = 4000, seed: int = 0) -> SampleSet:
    """One direction, many texels: a dim base and rare, heavy-tailed flake glints (CV > 1)."""
    rng = np.random.default_rng(seed)
    base = 0.02 * (1 + 0.02 * rng.standard_normal(count))
    glint = np.where(rng.random(count) < 0.08, 0.15 * (rng.pareto(2.5, count) + 1), 0.0)
    value = base + glint
    wi = np.tile([0.3, 0.1, np.sqrt(1 - 0.1)], (count, 1))
    wo = np.tile([-0.5, 0.2, np.sqrt(1 - 0.29)], (count, 1))
    return SampleSet(wi, wo, np.repeat(value[:, None], 3, axis=1), np.zeros(count, int), np.arange(count),
                     rng.choice([4.0, 16.0, 64.0], count))


def _constant_minimiser(samples: SampleSet, error: str) -> float:
    """argmin over a constant BRDF M (kd alone) of the fit error on ``samples``."""
    from scipy.optimize import minimize_scalar

    scale = float(np.median(samples.intensity))
    objective = RelativeError.build(samples, scale=scale, template=np.array([1.0]), error=error)
    best = minimize_scalar(lambda kd: objective.value(np.array([kd])), bounds=(1e-6, 100.0), method="bounded",
                           options={"xatol": 1e-9})
    return best.x / np.pi * scale


@pytest.mark.parametrize("error", ["gamma", "log-mean", "cell-variance"])
def test_minimiser_on_a_heavy_tailed_patch_is_its_mean(error):
    """The homogeneous BRDF is the spatial mean: the error's minimiser must be it, glints and all."""
    samples = _glinting_patch()
    mean = np.average(samples.intensity, weights=samples.weight)
    cv = np.sqrt(np.average((samples.intensity - mean) ** 2, weights=samples.weight)) / mean
    assert cv > 1.0  # sparkle-dominated, as in the issue
    assert _constant_minimiser(samples, error) == pytest.approx(mean, rel=0.02)


def test_the_papers_error_is_biased_by_one_plus_cv_squared():
    """The diagnosis of issue 11: (M - s) / (M + eps) is minimised at E[s^2] / E[s]."""
    samples = _glinting_patch()
    w, s = samples.weight, samples.intensity
    mean = np.average(s, weights=w)
    expected = np.average(s**2, weights=w) / mean
    assert expected > 1.9 * mean
    assert _constant_minimiser(samples, "paper") == pytest.approx(expected, rel=0.02)


def test_penalty_marks_implausible_parameters():
    x = np.array([0.1, 1.0, 0.05, 0.04])
    objective = RelativeError.build(_random_samples(x), scale=1.0, template=x)
    assert objective.value(x) < 1e-20
    for bad in ([-0.1, 1.0, 0.05, 0.04], [0.1, -1.0, 0.05, 0.04], [0.1, 1.0, 0.0, 0.04], [0.1, 1.0, 0.05, 1.5]):
        assert not plausible(np.array(bad))
        assert objective.value(np.array(bad)) >= PENALTY


@pytest.mark.parametrize("method", sorted(FIT_METHODS))
class TestOptimisers:
    """Every optimiser recovers an in-family BRDF from exact samples (one suite, all methods)."""

    def test_recovers_two_lobes(self, method):
        truth = CookTorrance(0.08, ((0.3, 0.3, 0.1), (1.0, 0.05, 0.04))).vector
        s_d = _random_samples(truth, 4000, seed=1)
        rng = np.random.default_rng(2)
        h = uniform_cap_directions(rng, 800, max_theta_rad=0.12)
        wi = uniform_cap_directions(rng, 800, max_theta_rad=1.0)
        wo = 2 * np.sum(wi * h, -1, keepdims=True) * h - wi
        keep = wo[:, 2] > 0.2
        value = CookTorrance.from_vector(truth)(wi[keep], wo[keep])
        s_s = SampleSet(wi[keep], wo[keep], np.repeat(value[:, None], 3, 1), np.zeros(keep.sum(), int),
                        np.arange(keep.sum()))
        fit = fit_intensity(s_d, s_s, 2, FitOptions(method=method, starts_diffuse=4, starts_gloss=4), rng)
        test_wi, test_wo = held_out_pairs(5000)
        model = CookTorrance.from_vector(fit.x)(test_wi, test_wo)
        assert relative_rms(model, CookTorrance.from_vector(truth)(test_wi, test_wo)) < 0.01
        assert fit.x[-2] == pytest.approx(0.05, rel=0.02)  # gloss m

    def test_deterministic_for_a_seed(self, method, make_samples):
        b, samples = make_samples("solid-1-lobe", flakes=False, cameras=30, resolution=24)
        options = FitOptions(method=method, lobes=2, seed=7)
        first = fit_samples(samples, options).to_json()
        second = fit_samples(samples, options).to_json()
        assert json.dumps(first, sort_keys=True) == json.dumps(second, sort_keys=True)


@pytest.mark.parametrize(("name", "expected"), [("solid-1-lobe", 1), ("solid-3-lobe", 3)])
def test_lobes_auto_picks_what_the_paint_needs(make_samples, name, expected):
    b, samples = make_samples(name, flakes=False)
    result = fit_samples(samples, FitOptions())
    assert result.success, result.message
    assert result.lobe_count == expected, result.lobe_errors


@pytest.mark.parametrize("name", ["solid-1-lobe", "solid-3-lobe"])
def test_in_family_noise_free_within_two_percent(make_samples, name):
    b, samples = make_samples(name, flakes=False)
    result = fit_samples(samples, FitOptions())
    wi, wo = held_out_pairs()
    truth = preset(name).without_flakes().mean_brdf(wi, wo)
    assert relative_rms(result.f_hom(wi, wo), truth) < 0.02


@pytest.mark.parametrize("name", FLAKE_PRESETS)
def test_presets_with_flakes_and_noise(make_samples, name):
    """Below 6%, or within 1.25x of the model family's floor, and the gloss m within 10%."""
    b, samples = make_samples(name, cameras=60, noise=0.02)
    paint = preset(name)
    result = fit_samples(samples, FitOptions())
    assert result.success, result.message
    wi, wo = held_out_pairs()
    truth = paint.mean_brdf(wi, wo)
    error = relative_rms(result.f_hom(wi, wo), truth)
    if error >= 0.06:
        floor = relative_rms(model_floor(paint).f_hom(wi, wo), truth)
        assert floor >= 0.06 * 0.8, f"floor {floor:.3f} is low, yet the fit's error is {error:.3f}"
        assert error <= 1.25 * floor, f"error {error:.3f} against a floor of {floor:.3f}"
    true_m = paint.base.gloss_lobe[1]
    assert result.brdf.gloss_lobe[1] == pytest.approx(true_m, rel=0.10)


def test_floor_of_an_in_family_paint_is_near_zero():
    paint = preset("solid-3-lobe")
    wi, wo = held_out_pairs(5000)
    floor = model_floor(paint, starts=4)
    assert relative_rms(floor.f_hom(wi, wo), paint.mean_brdf(wi, wo)) < 0.01


def test_result_round_trips_through_json(tmp_path, make_samples):
    b, samples = make_samples("solid-3-lobe", flakes=False)
    result = fit_samples(samples, FitOptions(lobes=3))
    path = tmp_path / "fit.json"
    result.save(path)
    loaded = FitResult.load(path)
    wi, wo = held_out_pairs(500)
    np.testing.assert_allclose(loaded.f_hom(wi, wo), result.f_hom(wi, wo), rtol=1e-12)
    assert loaded.lobe_count == 3 and loaded.success


def test_failed_result_refuses_evaluation():
    samples = Samples(diffuse=SampleSet.empty(), gloss=SampleSet.empty())
    result = fit_samples(samples)
    assert not result.success and result.status == "no-data"
    with pytest.raises(ValueError, match="failed"):
        result.f_hom(np.array([[0, 0, 1.0]]), np.array([[0, 0, 1.0]]))


@pytest.mark.parametrize(("options", "match"), [
    (FitOptions(method="newton"), "valid methods: sr1, trf, lbfgsb"),
    (FitOptions(lobes=4), "lobes must be"),
    (FitOptions(strategy="random"), "valid: staged, joint"),
    (FitOptions(starts_diffuse=0), "starts_diffuse"),
    (FitOptions(colour="rgb"), "valid: auto"),
])
def test_bad_options_name_the_valid_choices(options, match):
    samples = dense_truth_samples(preset("solid-1-lobe"), pairs=500, gloss_pairs=200)
    with pytest.raises(ValueError, match=match):
        fit_samples(samples, options)
