"""Where fitting fails: each case succeeds within tolerance or fails naming the cause.

Never a confident wrong answer. The full joint-against-staged study is bench/stability.py
(docs/stability.md); the test below is its light version.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from accuracy import held_out_pairs, relative_rms

from carpaint import bundle as bundle_io
from carpaint import extract
from carpaint.bundle import write_exr
from carpaint.fit import FitOptions, fit_samples
from carpaint.fit.stability import gloss_recovery, recovery_rates
from carpaint.virtual_paint import preset

TOLERANCE = 0.02  # relative RMS error of f_hom accepted for an in-family paint under stress
GLOSS_M_TOLERANCE = 0.10


def _copy(b: bundle_io.Bundle, tmp_path) -> str:
    root = tmp_path / "bundle"
    shutil.copytree(b.root, root)
    return root


def _altered(b: bundle_io.Bundle, tmp_path, change, refs=None) -> extract.Samples:
    """Samples of a copy of ``b`` whose images (all, or ``refs``) are replaced by ``change(image)``."""
    root = _copy(b, tmp_path)
    for ref in b.images if refs is None else refs:
        write_exr(root / ref.file, change(b.read_image(ref)))
    return extract.extract(bundle_io.open_bundle(root))


def _check(result, paint, *, cause: str, tolerance: float = TOLERANCE):
    """Success within tolerance, or a failure whose message names ``cause``."""
    if not result.success:
        assert cause in result.message, result.message
        return
    wi, wo = held_out_pairs(5000)
    error = relative_rms(result.f_hom(wi, wo), paint.mean_brdf(wi, wo))
    assert error < tolerance, f"confident but wrong: error {error:.3f} ({result.message})"
    assert result.brdf.gloss_lobe[1] == pytest.approx(paint.base.gloss_lobe[1], rel=GLOSS_M_TOLERANCE)


@pytest.fixture(scope="module")
def clean(make_samples):
    return make_samples("solid-3-lobe", flakes=False)


def test_staged_fit_recovers_the_gloss_lobe_over_20_seeds(make_samples):
    """The light version of the stability study (bench/stability.py has all optimisers).

    The default optimiser in stages recovers the gloss lobe from every seed; the paper's
    SR1 does so more often in stages than fitting all lobes jointly (the paper's claim).
    """
    b, samples = make_samples("dark-blue-metallic", noise=0.02)
    true_m = preset("dark-blue-metallic").base.gloss_lobe[1]
    # One weighting: the study is of the optimisers and strategies on one objective.
    options = FitOptions(lobes=3, max_samples=2000, starts_diffuse=2, starts_gloss=2, weighting="pixels")
    rates = recovery_rates(
        gloss_recovery(samples, true_m, seeds=range(20), methods=(FitOptions.method,), strategies=("staged",),
                       options=options)
        + gloss_recovery(samples, true_m, seeds=range(20), methods=("sr1",), strategies=("staged", "joint"),
                         options=options))
    assert rates[(FitOptions.method, "staged")] >= 0.95, rates
    assert rates[("sr1", "staged")] > rates[("sr1", "joint")], rates


@pytest.mark.parametrize("kept", [0, 5, 30])
def test_very_few_gloss_samples(clean, kept):
    b, samples = clean
    gloss = samples.gloss.subset(np.arange(min(kept, samples.gloss.size)))
    result = fit_samples(extract.Samples(samples.diffuse, gloss, camera_ids=samples.camera_ids,
                                         cameras_m=samples.cameras_m))
    _check(result, preset("solid-3-lobe"), cause="gloss")
    assert result.success, result.message  # the gloss set falls back, it does not refuse
    assert result.gloss_source == ("near-specular" if kept < 12 else "highlights")
    assert result.confidence != "high"
    assert any("few interior highlights" in w for w in result.warnings), result.warnings


def test_strong_noise(make_samples):
    b, samples = make_samples("solid-3-lobe", flakes=False, noise=0.2, seed=3)
    _check(fit_samples(samples), preset("solid-3-lobe"), cause="noise", tolerance=0.03)


def test_all_black_input(clean, tmp_path):
    b, _ = clean
    result = fit_samples(_altered(b, tmp_path, np.zeros_like))
    assert not result.success and result.status == "black"
    assert "black" in result.message


def test_saturated_input_is_refused(clean, tmp_path):
    b, _ = clean
    # An exposure far too long for this paint: nine images in ten reach the clipping level.
    level = float(np.percentile([np.nanmax(b.read_image(ref)) for ref in b.images], 10))
    result = fit_samples(_altered(b, tmp_path, lambda image: np.minimum(image, level)))
    assert not result.success and result.status == "saturated"
    assert "saturated" in result.message


def test_clipped_highlights_are_masked_not_fitted(clean, tmp_path):
    b, samples = clean
    highlighted = {(c.camera, c.light) for c in samples.highlights}
    refs = [r for r in b.images if (r.camera, r.light) in highlighted]
    s = _altered(b, tmp_path, lambda image: np.minimum(image, 0.5 * float(np.nanmax(image))), refs)
    assert s.details["clipped_images"] == len(refs) > 0
    assert any("clipped" in w for w in s.warnings)
    _check(fit_samples(s), preset("solid-3-lobe"), cause="gloss")


@pytest.mark.parametrize("which", ["with-highlight", "without-highlight"])
def test_camera_position_far_off(clean, tmp_path, which):
    """A camera 5 cm from where the manifest says: found and excluded, by name."""
    b, samples = clean
    with_highlight = sorted({c.camera for c in samples.highlights if c.accepted})
    camera = with_highlight[0] if which == "with-highlight" else "c005"
    assert (camera in with_highlight) == (which == "with-highlight")
    root = _copy(b, tmp_path)
    manifest = json.loads((root / "manifest.json").read_text())
    for entry in manifest["cameras"]:
        if entry["id"] == camera:
            entry["position_m"][0] += 0.05
    (root / "manifest.json").write_text(json.dumps(manifest))
    result = fit_samples(extract.extract(bundle_io.open_bundle(root)))
    assert any(w.startswith(f"camera {camera}:") and "excluded" in w for w in result.warnings), result.warnings
    assert camera in result.details["excluded_cameras"]
    _check(result, preset("solid-3-lobe"), cause="camera")
