"""The difference (flake) BTF of a whole bundle (carpaint.difference): the bundle minus f_hom, image by image."""

from __future__ import annotations

import numpy as np

from carpaint import bundle as bundle_io
from carpaint.difference import difference_bundle
from carpaint.frame import directions_from_points, pixel_centres_m
from carpaint.virtual_paint import preset

HALF_STEP = 2.0**-24  # the spacing of half-precision floats below their normal range (6e-8)


def test_with_the_true_mean_brdf_the_difference_is_the_flakes(make_bundle, tmp_path):
    paint = preset("silver-metallic")
    homogeneous = make_bundle("silver-metallic", cameras=6, resolution=12, flakes=False)
    flaky = make_bundle("silver-metallic", cameras=6, resolution=12)
    reports = []
    flat = difference_bundle(homogeneous, paint.homogeneous, tmp_path / "flat",
                             progress=lambda done, total: reports.append((done, total)))
    assert reports == [(n, 36) for n in range(1, 37)] and flat.images == 36
    assert flat.relative_rms < 2e-3  # nothing but the bundles' half precision
    sparkle = difference_bundle(flaky, paint.homogeneous, tmp_path / "sparkle", metadata={"paint": paint.name})
    assert sparkle.relative_rms > 20 * flat.relative_rms
    written = bundle_io.open_bundle(tmp_path / "sparkle")
    assert written.metadata == {"source": "paintlab difference BTF", "quantity": "brdf minus f_hom",
                                "paint": paint.name}
    texels = pixel_centres_m(flaky.size_m, flaky.resolution)
    for ref in flaky.images[::7]:
        wi, wo = directions_from_points(*flaky.image_positions(ref), texels)
        expected = flaky.read_image(ref) - paint.homogeneous(wi, wo)
        np.testing.assert_allclose(written.read_image(ref), expected,
                                   atol=2e-3 * np.abs(expected).max() + HALF_STEP)
