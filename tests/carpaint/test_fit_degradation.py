"""Graceful degradation: sparse domes fit, with the gloss lobe's source and confidence said;
only unusable data are refused, each refusal naming its cause (issue 11).

The zoo (bench/zoo.py, docs/stability.md) measures many more paints and domes; these are
the cases CI holds.
"""

from __future__ import annotations

import numpy as np
import pytest
from accuracy import held_out_pairs, relative_rms

from carpaint import bundle as bundle_io
from carpaint import extract, synth
from carpaint.brdf import CookTorrance
from carpaint.bundle import BundleWriter
from carpaint.fit import FitOptions, FitResult, fit_samples
from carpaint.virtual_paint import VirtualPaint, preset


def test_a_36_camera_dome_fits_with_its_gloss_source_reported(make_samples):
    """No mirror point lies inside the sample's margin on 36 cameras: the gloss comes from elsewhere."""
    b, samples = make_samples("solid-3-lobe", cameras=36, resolution=32, noise=0.02, flakes=False)
    assert samples.gloss.size < 12  # the old refusal: "no-gloss"
    result = fit_samples(samples)
    assert result.success, result.message
    assert result.gloss_source in ("edge-highlights", "near-specular")
    assert result.gloss_samples[result.gloss_source] > 0
    assert result.confidence in ("medium", "low")
    assert any("gloss lobe fitted from" in w for w in result.warnings), result.warnings
    wi, wo = held_out_pairs(5000)
    paint = preset("solid-3-lobe")
    assert relative_rms(result.f_hom(wi, wo), paint.mean_brdf(wi, wo)) < 0.05
    round_trip = FitResult.from_json(result.to_json())
    assert (round_trip.gloss_source, round_trip.gloss_samples, round_trip.confidence) == (
        result.gloss_source, result.gloss_samples, result.confidence)


def test_a_dense_dome_uses_its_interior_highlights(make_samples):
    b, samples = make_samples("solid-3-lobe", cameras=60, flakes=False)
    result = fit_samples(samples)
    assert result.success and result.gloss_source == "highlights" and result.confidence == "high"
    assert result.gloss_samples["highlights"] == samples.gloss.size


def _write(root, geometry: synth.DomeGeometry, resolution: int, image) -> bundle_io.Bundle:
    writer = BundleWriter(root, size_m=synth.SAMPLE_SIZE_M, resolution=(resolution, resolution),
                          camera_ids=geometry.camera_ids, cameras_m=geometry.cameras_m,
                          light_ids=geometry.light_ids, lights_m=geometry.lights_m)
    for camera in geometry.camera_ids:
        for light in geometry.light_ids:
            writer.add(camera, light, image())
    return bundle_io.open_bundle(writer.close())


@pytest.mark.parametrize("draw", ["uniform", "exponential"])
def test_a_bundle_of_pure_noise_is_refused(tmp_path, draw):
    rng = np.random.default_rng(5)
    size = (24, 24, 3)
    image = {"uniform": lambda: rng.random(size), "exponential": lambda: rng.exponential(0.1, size)}[draw]
    b = _write(tmp_path / "noise", synth.dome(40), 24, image)
    result = fit_samples(extract.extract(b))
    assert not result.success and result.status == "noise", result.message
    assert "do not depend on direction" in result.message
    assert result.quality["explained"] < 0.5


def test_a_matte_paint_is_not_mistaken_for_noise(tmp_path):
    """Flat in direction like noise, but the samples at one direction agree: a paint."""
    matte = VirtualPaint("matte", CookTorrance(0.2, ((0.05, 0.4, 0.04),)))
    root = synth.synthesize(matte, tmp_path / "matte", geometry=synth.dome(20), resolution=(16, 16), noise=0.02)
    result = fit_samples(extract.extract(bundle_io.open_bundle(root)), FitOptions(lobes=1))
    assert result.success, result.message
    wi, wo = held_out_pairs(5000)
    assert relative_rms(result.f_hom(wi, wo), matte.mean_brdf(wi, wo)) < 0.02
