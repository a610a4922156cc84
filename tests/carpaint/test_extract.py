"""BRDF sample extraction (carpaint.extract): S_d patches, the S_s highlight search, clipping, memory.

Every geometric expectation is recomputed here from the bundle v1 contract (DESIGN.md
"Contracts"): pixel (column i, row j) has its centre at x = (i + 0.5) sx / W - sx / 2,
y = sy / 2 - (j + 0.5) sy / H on the plane z = 0, and wi, wo point from that point to the
light and the camera. A sample's surface point is recovered by intersecting the ray
from the light along -wi (and, independently, from the camera along -wo) with z = 0.

The S_s tests use tiny hand-built bundles whose images are drawn here (a Gaussian
highlight on a dark background plus single bright "sparkle" pixels), so where the
highlight is, and where it should be, is known exactly.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpaint import extract, synth
from carpaint.bundle import BundleWriter, open_bundle
from carpaint.frame import directions_from_points, half_vector, pixel_centres_m
from carpaint.virtual_paint import preset

SIZE_M = (0.1, 0.1)
GEOMETRY_ATOL_M = 1e-9  # float64 ray intersection over ~1 m
PATCH_RTOL = 1e-6  # float32 image means against float64 recomputation


# ---------------------------------------------------------------------------
# helpers: the contract, written out independently of carpaint.extract


def contract_pixel(points_m: np.ndarray, size_m, resolution) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (column, row) of plane points (..., 3): the inverse of the contract's pixel centres."""
    (sx, sy), (width, height) = size_m, resolution
    col = (points_m[..., 0] + sx / 2) * width / sx - 0.5
    row = (sy / 2 - points_m[..., 1]) * height / sy - 0.5
    return col, row


def surface_points(bundle, samples: extract.SampleSet) -> tuple[np.ndarray, np.ndarray]:
    """The surface point of each sample, from the light ray and from the camera ray."""
    refs = [bundle.images[i] for i in samples.image]
    lights = np.array([bundle.lights_m[r.light_index] for r in refs]).reshape(-1, 3)
    cameras = np.array([bundle.cameras_m[r.camera_index] for r in refs]).reshape(-1, 3)
    from_light = lights - (lights[:, 2] / samples.wi[:, 2])[:, None] * samples.wi
    from_camera = cameras - (cameras[:, 2] / samples.wo[:, 2])[:, None] * samples.wo
    return from_light, from_camera


def sample_patches(bundle, samples: extract.SampleSet) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first column, first row, side) in pixels of the square patch each sample averages."""
    point, _ = surface_points(bundle, samples)
    col, row = contract_pixel(point, bundle.size_m, bundle.resolution)
    side = np.sqrt(samples.weight)
    np.testing.assert_allclose(side, np.round(side))  # square patches
    c0, r0 = col - (side - 1) / 2, row - (side - 1) / 2
    # A patch is a whole number of pixels: its corner is on the pixel grid.
    np.testing.assert_allclose(c0, np.round(c0), atol=1e-6)
    np.testing.assert_allclose(r0, np.round(r0), atol=1e-6)
    return np.round(c0).astype(int), np.round(r0).astype(int), np.round(side).astype(int)


def patch_mean(image: np.ndarray, c0: int, r0: int, side: int) -> np.ndarray:
    block = image[r0:r0 + side, c0:c0 + side].reshape(-1, 3).astype(float)
    valid = ~np.isnan(block).any(axis=-1)
    return block[valid].mean(axis=0)


def write_bundle(root, images: dict[tuple[str, str], np.ndarray], cameras: dict[str, tuple], lights: dict[str, tuple],
                 resolution: tuple[int, int]):
    """A hand-built bundle; images keyed by (camera id, light id), each (H, W, 3)."""
    writer = BundleWriter(root, size_m=SIZE_M, resolution=resolution,
                          camera_ids=list(cameras), cameras_m=list(cameras.values()),
                          light_ids=list(lights), lights_m=list(lights.values()))
    for (camera, light), rgb in images.items():
        writer.add(camera, light, rgb)
    writer.close()
    return open_bundle(root)


def ref_of(bundle, camera: str, light: str):
    (index,) = [n for n, r in enumerate(bundle.images) if (r.camera, r.light) == (camera, light)]
    return index, bundle.images[index]


def gaussian_image(resolution, centre_px, *, peak=10.0, sigma_px=2.0, background=0.2) -> np.ndarray:
    """A grey Gaussian highlight at continuous (column, row) ``centre_px``, as float16 values."""
    width, height = resolution
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    d2 = (cols - centre_px[0]) ** 2 + (rows - centre_px[1]) ** 2
    grey = background + peak * np.exp(-d2 / (2 * sigma_px**2))
    rgb = grey[..., None] * np.array([0.9, 1.0, 1.1])
    return rgb.astype(np.float16).astype(np.float32)  # what the half-float bundle stores


# ---------------------------------------------------------------------------
# S_d: the adaptive box filter


@pytest.fixture(scope="module")
def solid(make_samples):
    """solid-1-lobe without flakes, 30 x 30 images at 32 x 32 (patches 8, 4 and 2 px)."""
    return make_samples("solid-1-lobe", cameras=30, resolution=32, flakes=False)


class TestDiffuseSamples:
    def test_patch_size_follows_theta_h(self, solid):
        bundle, samples = solid
        s_d = samples.diffuse
        theta_h = np.rad2deg(s_d.theta_h)
        # PatchRule(): base = 32 // 4 = 8 px, halved below theta_h = 20 and again below 8 degrees.
        assert set(np.unique(s_d.weight)) == {4.0, 16.0, 64.0}
        # The level is chosen at the 8 x 8 block's centre; across a block (2.5 cm seen from
        # 64 cm) theta_h changes by less than 3 degrees, so away from the thresholds by
        # more than that the patch size is fixed by the sample's own theta_h.
        slack = 3.0
        assert (s_d.weight[theta_h < 8 - slack] == 4).all()
        assert (s_d.weight[(theta_h > 8 + slack) & (theta_h < 20 - slack)] == 16).all()
        assert (s_d.weight[theta_h > 20 + slack] == 64).all()
        # Within one image: the samples nearest the specular peak come from the smallest
        # patches, those farthest from it from the largest.
        mixed = [i for i in np.unique(s_d.image) if len(np.unique(s_d.weight[s_d.image == i])) == 3]
        assert mixed, "no image spans all three patch sizes"
        for i in mixed:
            mine = s_d.image == i
            th, w = theta_h[mine], s_d.weight[mine]
            assert w[np.argmin(th)] == 4 and w[np.argmax(th)] == 64
            assert np.median(th[w == 4]) < np.median(th[w == 16]) < np.median(th[w == 64])

    def test_footprint_quadrature_is_the_patch_mean(self, solid):
        """A patch mean is the BRDF averaged over the patch's pixels, which SampleSet.quadrature reproduces.

        Up to FOOTPRINT_GRID pixels a side the quadrature points are the pixel centres, so on
        an ideal bundle the quadrature average equals the sample to half-float precision;
        beyond, the midpoint rule is closer than the centre. The value at the patch centre
        is off near the peak, where the lobe bends across a patch.
        """
        _, samples = solid
        paint = preset("solid-1-lobe")
        s = samples.diffuse
        near = s.subset(s.theta_h < extract.FOOTPRINT_MAX_THETA_H_RAD)
        wi, wo, average = near.quadrature()
        patch = average @ paint.mean_brdf(wi, wo).mean(axis=-1)
        centre = paint.mean_brdf(near.wi, near.wo).mean(axis=-1)
        patch_error, centre_error = np.abs(patch / near.intensity - 1), np.abs(centre / near.intensity - 1)
        exact = near.weight <= extract.FOOTPRINT_GRID**2
        assert exact.sum() > 100 and (~exact).sum() > 100
        np.testing.assert_allclose(patch[exact], near.intensity[exact], rtol=2e-3, atol=1e-4)
        # solid-1-lobe's gloss lobe is broad (m = 0.12): the centre is off by about 1%, 5 x more.
        assert 5 * patch_error[exact].max() < centre_error[exact].max()
        assert patch_error[~exact].max() < 0.5 * centre_error[~exact].max()

    def test_quadrature_leaves_point_samples_and_smooth_regions_alone(self, solid):
        _, samples = solid
        s = samples.diffuse
        wi, wo, average = s.quadrature()
        far = (s.theta_h >= extract.FOOTPRINT_MAX_THETA_H_RAD) | (s.weight == 1)
        assert average.shape == (s.size, wi.shape[0])
        np.testing.assert_allclose(average @ wi[:, 2], s.wi[:, 2], atol=0.02)  # points around each centre
        single = np.diff(average.indptr) == 1
        np.testing.assert_array_equal(single, far)
        point = extract.SampleSet(s.wi, s.wo, s.rgb, s.camera, s.image, s.weight)  # no footprint
        assert point.quadrature()[2] is None

    @pytest.mark.parametrize("resolution", [32, 20])
    def test_samples_sit_at_their_patch_centres(self, make_samples, resolution):
        """wi, wo are the exact directions at the patch centre, rgb is that patch's mean.

        Resolution 20 has 5 px base blocks, which halving cannot tile (5 -> 2 px): the
        patches must still stay inside their block and never share a pixel.
        """
        bundle, samples = make_samples("solid-1-lobe", cameras=12 if resolution == 20 else 30,
                                       resolution=resolution, flakes=False)
        s_d = samples.diffuse
        for w in (s_d.wi, s_d.wo):
            np.testing.assert_allclose(np.linalg.norm(w, axis=-1), 1.0, rtol=1e-12)
            assert (w[:, 2] > 0).all()
        from_light, from_camera = surface_points(bundle, s_d)
        np.testing.assert_allclose(from_light, from_camera, atol=GEOMETRY_ATOL_M)
        assert np.abs(from_light[:, 2]).max() < GEOMETRY_ATOL_M
        assert (np.abs(from_light[:, :2]) < np.array(SIZE_M) / 2).all()

        c0, r0, side = sample_patches(bundle, s_d)
        width, height = bundle.resolution
        assert (c0 >= 0).all() and (r0 >= 0).all()
        assert (c0 + side <= width).all() and (r0 + side <= height).all()
        # The images where patches were halved, and every 50th image.
        halved = [i for i in np.unique(s_d.image) if len(np.unique(s_d.weight[s_d.image == i])) > 1]
        assert halved
        chosen = set(halved[::max(1, len(halved) // 40)]) | set(range(0, len(bundle.images), 50))
        for n, (ref, image) in enumerate(bundle.iter_images()):
            if n not in chosen:
                continue
            image, masked = extract.mask_clipped(image)  # what extract averages (TestClipping tests this)
            mine = np.flatnonzero(s_d.image == n)
            coverage = np.zeros((height, width), int)
            for k in mine:
                coverage[r0[k]:r0[k] + side[k], c0[k]:c0[k] + side[k]] += 1
                np.testing.assert_allclose(s_d.rgb[k], patch_mean(image, c0[k], r0[k], side[k]), rtol=PATCH_RTOL)
            assert coverage.max() == 1, f"image {ref.camera}/{ref.light}: a pixel is averaged twice"
            if resolution == 32 and not masked:  # 8 px blocks halve exactly: the patches tile the image
                assert (coverage == 1).all()
                assert s_d.weight[mine].sum() == width * height

    def test_constant_image_gives_the_constant(self, tmp_path):
        # Camera and light close to the sample, so theta_h runs from 0 to beyond 20
        # degrees across it and all three patch sizes occur.
        resolution = (32, 32)
        value = np.array([0.25, 0.5, 0.75])  # exact in float16
        image = np.broadcast_to(value, (32, 32, 3)).copy()
        bundle = write_bundle(tmp_path, {("c000", "l000"): image}, {"c000": (0.0, 0.0, 0.12)},
                              {"l000": (0.03, 0.0, 0.12)}, resolution)
        samples = extract.extract(bundle)
        assert set(np.unique(samples.diffuse.weight)) == {4.0, 16.0, 64.0}
        np.testing.assert_allclose(samples.diffuse.rgb, np.broadcast_to(value, samples.diffuse.rgb.shape),
                                   rtol=1e-12)
        assert samples.details["clipped_images"] == 0  # a flat image is not a clipped one
        assert not samples.warnings

    def test_nan_pixels_are_left_out(self, tmp_path):
        # Light far to the side: theta_h > 25 degrees everywhere, so every patch is the
        # 4 x 4 base patch of a 16 x 16 image.
        resolution = (16, 16)
        rng = np.random.default_rng(3)
        image = rng.uniform(1.0, 2.0, (16, 16, 3)).astype(np.float16).astype(np.float32)
        nan_rows, nan_cols = np.unravel_index(np.arange(16), (4, 4))
        image[nan_rows[:9], nan_cols[:9]] = np.nan  # patch (0, 0): 9 of 16 NaN -> no sample
        image[nan_rows[:8], 4 + nan_cols[:8]] = np.nan  # patch (0, 1): 8 of 16 NaN -> mean of the other 8
        image[5, 6, 1] = np.nan  # patch (1, 1): one channel of one pixel -> the pixel is left out
        bundle = write_bundle(tmp_path, {("c000", "l000"): image}, {"c000": (0.0, 0.0, 0.64)},
                              {"l000": (0.6, 0.0, 0.35)}, resolution)
        s_d = extract.extract(bundle).diffuse
        assert (s_d.weight == 16).all()
        assert np.isfinite(s_d.rgb).all()
        c0, r0, side = sample_patches(bundle, s_d)
        corners = set(zip((r0 // 4).tolist(), (c0 // 4).tolist(), strict=True))
        assert len(corners) == s_d.size == 15
        assert (0, 0) not in corners
        for k in range(s_d.size):
            np.testing.assert_allclose(s_d.rgb[k], patch_mean(image, c0[k], r0[k], side[k]), rtol=PATCH_RTOL)
        half = s_d.rgb[(r0 == 0) & (c0 == 4)][0]
        np.testing.assert_allclose(half, image[2:4, 4:8].reshape(-1, 3).mean(axis=0), rtol=PATCH_RTOL)


# ---------------------------------------------------------------------------
# S_s: the highlight search and the calibration check

HIGHLIGHT_RESOLUTION = (32, 32)
CAMERAS = {"c000": (0.0, 0.0, 0.64), "c001": (0.03, 0.02, 0.64), "c002": (-0.03, -0.02, 0.64)}
LIGHTS = {"l000": (0.02, 0.0, 0.64), "l001": (-0.02, 0.01, 0.64)}
# c001 is badly calibrated: its highlights are 8 px from where its position puts them.
# c002 is fine, but one of its images is off (a single bad image, not a bad camera).
DISPLACED = {("c001", "l000"): (-8.0, 0.0), ("c001", "l001"): (-8.0, 0.0), ("c002", "l001"): (8.0, 0.0)}
SPARKLES = [(2, 2), (29, 3), (3, 29), (28, 28)]  # (column, row), far from every highlight
SPARKLE_VALUES = (30.0, 26.0, 22.0, 18.0)  # each brighter than the highlight's peak (10.2)


def _mirror(camera, light) -> tuple[float, float]:
    col, row = contract_pixel(extract.mirror_point(np.asarray(light, float), np.asarray(camera, float)),
                              SIZE_M, HIGHLIGHT_RESOLUTION)
    return float(col), float(row)


@pytest.fixture(scope="module")
def highlights(tmp_path_factory):
    images = {}
    for camera, c_m in CAMERAS.items():
        for light, l_m in LIGHTS.items():
            col, row = _mirror(c_m, l_m)
            dx, dy = DISPLACED.get((camera, light), (0.0, 0.0))
            image = gaussian_image(HIGHLIGHT_RESOLUTION, (col + dx, row + dy))
            for (c, r), value in zip(SPARKLES, SPARKLE_VALUES, strict=True):
                image[r, c] = value
            images[camera, light] = image
    return write_bundle(tmp_path_factory.mktemp("highlights"), images, CAMERAS, LIGHTS, HIGHLIGHT_RESOLUTION)


@given(st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(0.2, 0.8)),
       st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(0.2, 0.8)))
def test_mirror_point_is_where_the_half_vector_is_the_normal(light, camera):
    light_m, camera_m = np.array(light), np.array(camera)
    point = extract.mirror_point(light_m, camera_m)
    assert abs(point[2]) < 1e-12
    h = half_vector(*directions_from_points(light_m, camera_m, point))
    np.testing.assert_allclose(h, [0.0, 0.0, 1.0], atol=1e-9)


class TestGlossSamples:
    def test_sparkle_is_rejected_by_area(self, highlights):
        _, ref = ref_of(highlights, "c000", "l000")
        intensity = highlights.read_image(ref).mean(axis=-1)
        col, row = _mirror(CAMERAS["c000"], LIGHTS["l000"])
        region, reason = extract.find_highlight(intensity, extract.HighlightRule())
        assert reason == "" and region is not None
        assert region[int(round(row)), int(round(col))]
        assert not any(region[r, c] for c, r in SPARKLES)
        assert region.sum() >= 4
        # Without the area threshold the brightest sparkle would be taken instead.
        region, _ = extract.find_highlight(intensity, extract.HighlightRule(min_area_px=1, min_area_fraction=0.0))
        assert region.sum() == 1 and any(region[r, c] for c, r in SPARKLES)

    @pytest.mark.parametrize(("camera", "light"), [("c000", "l000"), ("c000", "l001"), ("c002", "l000")])
    def test_highlight_found_at_the_predicted_reflection_point(self, highlights, camera, light):
        n, ref = ref_of(highlights, camera, light)
        image = highlights.read_image(ref)
        samples, check = extract.gloss_samples(highlights, ref, n, image, extract.HighlightRule())
        col, row = _mirror(CAMERAS[camera], LIGHTS[light])
        assert check.accepted and check.reason == ""
        np.testing.assert_allclose(check.predicted_px, (col, row), atol=1e-9)
        assert np.hypot(check.found_px[0] - col, check.found_px[1] - row) < 1.0
        assert check.offset_px < 1.0
        # S_s: 4 x 4 patches at their exact geometry, one of them on the peak.
        assert samples.size > 0 and (samples.weight == 16).all()
        assert (samples.camera == ref.camera_index).all() and (samples.image == n).all()
        c0, r0, side = sample_patches(highlights, samples)
        for k in range(samples.size):
            np.testing.assert_allclose(samples.rgb[k], patch_mean(image, c0[k], r0[k], side[k]), rtol=PATCH_RTOL)
        centre_col, centre_row = c0 + 1.5, r0 + 1.5
        assert (np.maximum(np.abs(centre_col - col), np.abs(centre_row - row)) <= 1.0).any()
        for c, r in SPARKLES:  # the sparkles are outside the highlight's patches
            assert not ((c0 <= c) & (c < c0 + 4) & (r0 <= r) & (r < r0 + 4)).any()

    def test_displaced_highlight_drops_the_image(self, highlights):
        n, ref = ref_of(highlights, "c001", "l000")
        samples, check = extract.gloss_samples(highlights, ref, n, highlights.read_image(ref), extract.HighlightRule())
        assert samples.size == 0
        assert not check.accepted
        assert check.offset_px == pytest.approx(8.0, abs=1.0)
        assert "px from the predicted reflection point" in check.reason

    def test_extract_excludes_the_badly_calibrated_camera(self, highlights, caplog):
        samples = extract.extract(highlights)
        assert samples.excluded_cameras == ("c001",)
        (camera_warning,) = [w for w in samples.warnings if "c001" in w]
        assert "excluded" in camera_warning and "badly calibrated" in camera_warning
        assert any("c001" in r.getMessage() for r in caplog.records)  # logged too
        # c002's one bad image is dropped and named, the camera is kept.
        (image_warning,) = [w for w in samples.warnings if "c002" in w]
        assert "c002/l001" in image_warning and "dropped" in image_warning
        assert not any("c000" in w for w in samples.warnings)
        bad = highlights.camera_ids.index("c001")
        for s in (samples.diffuse, samples.gloss):
            assert s.size > 0 and bad not in s.camera
        checks = {(c.camera, c.light): c for c in samples.highlights}
        assert len(checks) == 6
        assert {k for k, c in checks.items() if not c.accepted} == set(DISPLACED)
        assert set(np.unique(samples.gloss.image)) == {ref_of(highlights, *k)[0] for k in checks if k not in DISPLACED}

    def test_ideal_broad_highlight_at_the_border_is_accepted(self, make_samples):
        """Regression: a perfectly calibrated camera must not be excluded.

        solid-1-lobe's gloss lobe is broad (m = 0.12); with 44 cameras at 16 x 16 one
        image (c025/l021) has its reflection point 1.8 px from the border. The weighted
        centroid of the brightest pixels, cut off by the border, put the peak 3.5 px inwards
        and excluded the camera; the true peak is within a pixel of the prediction.
        """
        _, samples = make_samples("solid-1-lobe", cameras=44, resolution=16, flakes=False)
        assert samples.excluded_cameras == ()
        assert len(samples.highlights) >= 5
        assert all(c.accepted for c in samples.highlights)
        assert max(c.offset_px for c in samples.highlights) < 1.0
        assert not any("calibrated" in w for w in samples.warnings)


# ---------------------------------------------------------------------------
# clipping


def smooth_image(resolution=(32, 32), centre=(13.3, 17.8), sigma_px=6.0) -> np.ndarray:
    width, height = resolution
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    grey = 0.3 + 4.0 * np.exp(-((cols - centre[0]) ** 2 + (rows - centre[1]) ** 2) / (2 * sigma_px**2))
    return (grey[..., None] * np.array([1.0, 0.8, 0.6])).astype(np.float32)


class TestClipping:
    def test_smooth_image_is_left_alone(self):
        image = smooth_image()
        out, count = extract.mask_clipped(image)
        assert count == 0
        np.testing.assert_array_equal(out, image)

    def test_nearly_flat_quantised_image_is_left_alone(self):
        # A diffuse image varying by 0.2% over the sample: float16 (step 2^-10 at 1)
        # makes large groups of pixels equal, including at the top.
        cols, rows = np.meshgrid(np.arange(32), np.arange(32))
        grey = 1.0 + 0.002 * (cols + rows) / 62
        image = np.repeat(grey[..., None], 3, axis=-1).astype(np.float16).astype(np.float32)
        assert (image[..., 0] == image[..., 0].max()).sum() >= 8  # the top is tied
        out, count = extract.mask_clipped(image)
        assert count == 0
        np.testing.assert_array_equal(out, image)

    def test_ideal_bundle_has_no_clipped_images(self, solid):
        """A noise-free synthetic bundle (float16, nothing clipped) reports no clipping."""
        _, samples = solid
        assert samples.details["clipped_images"] == 0
        assert not any("clipped" in w for w in samples.warnings)

    def test_quantised_ridge_along_the_border_is_left_alone(self):
        """Regression: a smooth image peaking along one border is not reported as clipped.

        In an ideal 16 x 16 image (solid-1-lobe, 50-camera dome, c049/l040) the blue
        channel rises towards column 0 with iso-lines parallel to it; float16 makes that
        column's values equal and 11% above the median: a tie at the top of 6% of the
        pixels, which was masked as a clip (and with 4-pixel thresholds, 121 of 1600 ideal
        solid-3-lobe images at 32 x 32). A clip is an area, not a one-pixel line.
        """
        cols, rows = np.meshgrid(np.arange(16), np.arange(16))
        blue = 0.0383 + 0.0044 * np.exp(-cols.astype(float)) + 1e-7 * rows
        image = np.stack([blue * 1.4, blue * 1.1, blue], axis=-1).astype(np.float16).astype(np.float32)
        assert (image[:, 0, 2] == image[..., 2].max()).sum() >= 8
        out, count = extract.mask_clipped(image)
        assert count == 0
        np.testing.assert_array_equal(out, image)

    @pytest.mark.parametrize("half", [False, True])
    @pytest.mark.parametrize("centre", [(13.3, 17.8), (-2.0, 12.5)], ids=["inside", "beyond-the-border"])
    def test_plateau_is_masked(self, half, centre):
        image = smooth_image(centre=centre)
        level = 0.6 * image.max(axis=(0, 1))
        clipped = np.minimum(image, level)
        if half:
            clipped = clipped.astype(np.float16).astype(np.float32)
        at_level = (clipped >= clipped.reshape(-1, 3).max(axis=0)).any(axis=-1)
        assert at_level.mean() > 0.02
        out, count = extract.mask_clipped(clipped)
        assert count == at_level.sum()
        assert np.isnan(out[at_level]).all()
        np.testing.assert_array_equal(out[~at_level], clipped[~at_level])
        assert not np.isnan(clipped).any()  # the input is not modified

    def test_extract_reports_clipped_images(self, tmp_path, caplog):
        clean = smooth_image()
        level = 0.6 * clean.max(axis=(0, 1))
        clipped = np.minimum(clean, level)
        lights = {"l000": (0.5, 0.0, 0.4), "l001": (-0.5, 0.0, 0.4)}  # no reflection point on the sample
        bundle = write_bundle(tmp_path, {("c000", "l000"): clean, ("c000", "l001"): clipped},
                              {"c000": (0.0, 0.0, 0.64)}, lights, (32, 32))
        samples = extract.extract(bundle)
        assert samples.details["clipped_images"] == 1
        (warning,) = [w for w in samples.warnings if "clipped" in w]
        assert "c000/l001" in warning
        assert any("clipped" in r.getMessage() for r in caplog.records)
        # The clipped pixels are out of every sample of that image, not averaged in.
        top = np.float16(level).astype(np.float32)
        from_clipped = samples.diffuse.image == ref_of(bundle, "c000", "l001")[0]
        assert from_clipped.any()
        assert (samples.diffuse.rgb[from_clipped] < top).all()


# ---------------------------------------------------------------------------
# memory


def test_memory_is_bounded_by_the_samples(make_bundle):
    """Images are streamed: the peak is a few copies of the samples and of one batch, not the images."""
    bundle = make_bundle("solid-1-lobe", cameras=30, resolution=64, flakes=False)  # 900 images
    width, height = bundle.resolution
    image_bytes = width * height * 3 * 4  # float32, as read
    all_images = len(bundle.images) * image_bytes
    tracemalloc.start()
    try:
        samples = extract.extract(bundle)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    sample_bytes = sum(a.nbytes for s in (samples.diffuse, samples.gloss) for a in s._arrays())
    assert samples.diffuse.size > 0
    batch_bytes = extract.EXTRACT_BATCH * image_bytes
    assert peak < 0.5 * all_images
    assert peak < 3 * sample_bytes + 4 * batch_bytes + 2**20


def test_synth_and_contract_pixel_centres_agree():
    """The helper above inverts the contract that synth renders with."""
    centres = pixel_centres_m(SIZE_M, (7, 5))
    col, row = contract_pixel(centres, SIZE_M, (7, 5))
    np.testing.assert_allclose(col, np.broadcast_to(np.arange(7), (5, 7)), atol=1e-12)
    np.testing.assert_allclose(row, np.broadcast_to(np.arange(5)[:, None], (5, 7)), atol=1e-12)
    assert synth.SAMPLE_SIZE_M == SIZE_M  # the synthetic bundles use the same sample size
