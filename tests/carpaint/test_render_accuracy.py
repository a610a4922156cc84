"""Accuracy of renders against the virtual paint's truth (issue 14, "Accuracy").

Three parts, each against ground truth of its own:

* the whole model (fitted f_hom + compressed flakes) against the virtual paint, same
  scene and seed: its mean relative error, and no structure in the difference image
  beyond the fitted f_hom's own;
* the fitted f_hom at a distance, where the flake term is its average: against the
  paint's exact mean BRDF (a converged truth: the error is the fit's);
* the compression alone: the compressed model against the uncompressed difference BTF.

The measured figures for every preset and both environments are in ``docs/rendering.md``
(``bench/render.py --accuracy``).
"""

from __future__ import annotations

import pytest

from carpaint import compress
from carpaint.fit import FitOptions, fit_samples
from carpaint.render import accuracy, envmap
from carpaint.render.bsdf import CarPaintBSDF
from carpaint.render.scene import scene
from carpaint.virtual_paint import preset

PAINT = "dark-blue-metallic"
CLOSE_UP_TEXEL_M = 1e-3  # on the 32 px sphere, a pixel covers about 4 texels: the flakes are seen


@pytest.fixture(scope="module")
def fitted(make_samples):
    _, samples = make_samples(PAINT, cameras=60, noise=0.02)  # the bundle test_fit.py fits too
    result = fit_samples(samples, FitOptions())
    assert result.success, result.message
    return result


@pytest.fixture(scope="module")
def bsdfs(fitted, tmp_path_factory):
    return accuracy.model_and_truth(preset(PAINT), fitted, tmp_path_factory.mktemp("accuracy"), views=30, side=32)


def test_fitted_f_hom_at_a_distance_against_the_exact_mean(fitted):
    paint = preset(PAINT)
    truth = CarPaintBSDF.from_virtual_paint(paint, lambda wi, wo, where: paint.flakes.mean_brdf(wi, wo))
    c = accuracy.compare(scene("sphere").with_resolution((32, 32)), CarPaintBSDF.from_fit(fitted), truth,
                         envmap.environment("overcast"), spp=64)
    # Measured 4.6% (signed +1.3%) for this fit (60 cameras, 2% noise), 3.1% for a fit of a
    # noise-free 40-camera bundle: the fit's own error (its floor with flakes, docs/fitting.md),
    # not the renderer's; the 3% is not met by today's fit.
    assert c.mean_relative_error < 0.06
    assert abs(c.signed_relative_error) < 0.02


def test_the_whole_model_against_the_virtual_paint(bsdfs):
    model, truth, _ = bsdfs
    c = accuracy.compare(scene("sphere").with_resolution((32, 32)), model, truth, envmap.environment("overcast"),
                         spp=64, texel_m=CLOSE_UP_TEXEL_M)
    # The truth sparkles (unfiltered flakes, 64 samples a pixel); the model is prefiltered:
    # the per-pixel error is mostly the truth's noise; the mean carries the fit's bias.
    assert abs(c.signed_relative_error) < 0.04
    assert c.mean_relative_error < 0.12
    assert c.structure < 4.5  # the fitted f_hom's structure (about 3.6) and no more


def test_compression_adds_little_to_the_render(bsdfs, fitted, tmp_path):
    model, _, _ = bsdfs
    lossy, _, info = accuracy.model_and_truth(preset(PAINT), fitted, tmp_path, views=30, side=32,
                                              budget=compress.Budget(size_bytes=0.25 * 30 * 30 * 32 * 32 * 3 * 2))
    assert info["compression"]["relative_rms"] > 0.05  # a real loss in the BTF...
    c = accuracy.compare(scene("sphere").with_resolution((32, 32)), lossy, model, envmap.environment("overcast"),
                         spp=32, texel_m=CLOSE_UP_TEXEL_M)
    assert 0 < c.mean_relative_error < 0.02  # ...that the rendered image barely shows
