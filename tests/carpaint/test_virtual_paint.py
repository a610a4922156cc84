"""Tests of carpaint.virtual_paint: the synthetic paints every accuracy test relies on.

The key test here is that the flake layer's closed-form spatial average
(:meth:`FlakeLayer.mean_brdf`, a Beckmann lobe of roughness sqrt(spread^2 + width^2) over
the refracted half vector: the sum of two Gaussians in slope space is Gaussian) agrees
with the average of a large finite :class:`FlakeTexture`, within a tolerance derived from
the texture's own per-texel scatter. Texels are drawn independently, so the standard
error of the texel mean is std / sqrt(texels).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpaint import frame
from carpaint.virtual_paint import PRESETS, FlakeTexture, VirtualPaint, preset

RTOL = 1e-12
STANDARD_ERRORS = 4.0  # statistical tolerance of texture averages against the closed form
TEXTURE_RESOLUTION = (256, 256)


FLAKY_PRESETS = [name for name, paint in PRESETS.items() if paint.flakes is not None]
METALLIC_PRESETS = [name for name in FLAKY_PRESETS if PRESETS[name].flakes.interference_rgb is None]


def direction(theta_deg, phi_deg):
    t, p = np.deg2rad(theta_deg), np.deg2rad(phi_deg)
    return np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])


def chromaticity(rgb):
    rgb = np.asarray(rgb, float)
    return rgb / np.sum(rgb, axis=-1, keepdims=True)


# (wi, wo) as ((theta, phi), (theta, phi)) in degrees.
NEAR_SPECULAR = [((20.0, 0.0), (20.0, 180.0)), ((40.0, 30.0), (35.0, 215.0)), ((55.0, 10.0), (50.0, 200.0))]
OFF_SPECULAR = [((10.0, 0.0), (50.0, 90.0)), ((60.0, 0.0), (30.0, 0.0)), ((15.0, 0.0), (65.0, 120.0))]
PAIRS = NEAR_SPECULAR + OFF_SPECULAR


# --------------------------------------------------------------------------- presets, colour


class TestPresets:
    def test_unknown_name_lists_valid_ones(self):
        with pytest.raises(ValueError, match="nope") as info:
            preset("nope")
        for name in PRESETS:
            assert name in str(info.value)

    @pytest.mark.parametrize("name", sorted(PRESETS))
    def test_lookup(self, name):
        paint = preset(name)
        assert isinstance(paint, VirtualPaint)
        assert paint.name == name
        ms = [m for _, m, _ in paint.base.lobes]
        assert ms == sorted(ms, reverse=True)  # gloss lobe last

    @pytest.mark.parametrize("name", sorted(PRESETS))
    @given(st.floats(0.0, np.pi / 2), st.floats(0.0, np.pi / 2))
    def test_colour_shift_has_channel_mean_one(self, name, theta_h, theta_d):
        chi = PRESETS[name].colour(theta_h, theta_d)
        assert chi.shape == (3,)
        assert np.all(chi > 0)
        np.testing.assert_allclose(chi.mean(), 1.0, rtol=RTOL)

    def test_colour_shift_broadcasting(self):
        colour = PRESETS["dark-blue-metallic"].colour
        rng = np.random.default_rng(0)
        th, td = rng.uniform(0, np.pi / 2, (4, 5)), rng.uniform(0, np.pi / 2, (4, 5))
        chi = colour(th, td)
        assert chi.shape == (4, 5, 3)
        np.testing.assert_allclose(chi[2, 3], colour(th[2, 3], td[2, 3]), rtol=RTOL)
        np.testing.assert_allclose(chi.mean(axis=-1), 1.0, rtol=RTOL)


class TestHomogeneous:
    @pytest.mark.parametrize("name", sorted(PRESETS))
    def test_is_colour_times_base(self, name):
        paint = PRESETS[name]
        rng = np.random.default_rng(1)
        cap = np.deg2rad(80.0)
        wi = frame.uniform_cap_directions(rng, 60, max_theta_rad=cap).reshape(3, 4, 5, 3)
        wo = frame.uniform_cap_directions(rng, 60, max_theta_rad=cap).reshape(3, 4, 5, 3)
        angles = frame.rusinkiewicz(wi, wo)  # an independent route to (theta_h, theta_d)
        expected = paint.colour(angles[..., 0], angles[..., 1]) * paint.base(wi, wo)[..., None]
        value = paint.homogeneous(wi, wo)
        assert value.shape == (3, 4, 5, 3)
        np.testing.assert_allclose(value, expected, rtol=1e-9)
        # Intensity (channel mean) is f_CT: the colour table carries only chromaticity.
        np.testing.assert_allclose(value.mean(axis=-1), paint.base(wi, wo), rtol=RTOL)

    @pytest.mark.parametrize("name", sorted(PRESETS))
    def test_mean_brdf_is_homogeneous_plus_flakes(self, name):
        paint = PRESETS[name]
        wi = np.stack([direction(*a) for a, _ in PAIRS])
        wo = np.stack([direction(*b) for _, b in PAIRS])
        expected = paint.homogeneous(wi, wo)
        if paint.flakes is not None:
            expected = expected + paint.flakes.mean_brdf(wi, wo)
        np.testing.assert_allclose(paint.mean_brdf(wi, wo), expected, rtol=RTOL)

    @pytest.mark.parametrize("name", FLAKY_PRESETS)
    def test_without_flakes(self, name):
        paint = PRESETS[name]
        plain = paint.without_flakes()
        assert plain.flakes is None
        assert paint.flakes is not None  # the preset itself is untouched
        assert (plain.name, plain.base, plain.colour) == (paint.name, paint.base, paint.colour)
        assert plain.texture((8, 8), seed=0) is None
        wi, wo = direction(30.0, 0.0), direction(30.0, 180.0)
        np.testing.assert_array_equal(plain.mean_brdf(wi, wo), paint.homogeneous(wi, wo))
        assert np.all(paint.mean_brdf(wi, wo) > plain.mean_brdf(wi, wo))


# --------------------------------------------------------------------------- flake layer: closed form


def texture_average(texture: FlakeTexture, wi, wo):
    """Mean over texels and its standard error, both (3,), for one direction pair on every texel."""
    width, height = texture.resolution
    values = texture.brdf(np.broadcast_to(wi, (height, width, 3)), np.broadcast_to(wo, (height, width, 3)))
    values = values.reshape(-1, 3)
    return values.mean(axis=0), values.std(axis=0, ddof=1) / np.sqrt(len(values)), values.std(axis=0, ddof=1)


@pytest.fixture(scope="module")
def silver_layer():
    return PRESETS["silver-metallic"].flakes


@pytest.fixture(scope="module")
def silver_texture(silver_layer):
    return silver_layer.texture(TEXTURE_RESOLUTION, np.random.default_rng(0))


@pytest.fixture(scope="module")
def sparse_silver_texture(silver_layer):
    # About 0.46 flakes per texel instead of the capped 24: mostly empty texels.
    return replace(silver_layer, flakes_per_mm2=3.0).texture(TEXTURE_RESOLUTION, np.random.default_rng(0))


class TestFlakeMean:
    @pytest.mark.parametrize(("wi_deg", "wo_deg"), PAIRS)
    def test_closed_form_matches_large_texture(self, silver_layer, silver_texture, wi_deg, wo_deg):
        wi, wo = direction(*wi_deg), direction(*wo_deg)
        mean, se, _ = texture_average(silver_texture, wi, wo)
        closed = silver_layer.mean_brdf(wi, wo)
        assert np.all(closed > 0)
        assert np.all(se < 0.05 * closed)  # the texture is large enough for a sharp test
        assert np.all(np.abs(mean - closed) <= STANDARD_ERRORS * se), (mean, closed, se)

    def test_closed_form_depends_on_both_roughnesses(self, silver_layer, silver_texture):
        # Power of the test above: a closed form that forgot the flakes' own lobe width
        # (m = spread instead of sqrt(spread^2 + width^2), a 4 % lower peak) is rejected by
        # more than twice the tolerance.
        wi, wo = direction(20.0, 0.0), direction(20.0, 180.0)
        mean, se, _ = texture_average(silver_texture, wi, wo)
        wrong = replace(silver_layer, lobe_width=1e-6).mean_brdf(wi, wo)
        assert np.all(np.abs(mean - wrong) > 2 * STANDARD_ERRORS * se)

    def test_mean_independent_of_density(self, silver_layer, sparse_silver_texture, silver_texture):
        rng = np.random.default_rng(2)
        cap = np.deg2rad(80.0)
        wi = frame.uniform_cap_directions(rng, 200, max_theta_rad=cap)
        wo = frame.uniform_cap_directions(rng, 200, max_theta_rad=cap)
        for density in (0.5, 3.0, 1e5):
            other = replace(silver_layer, flakes_per_mm2=density)
            np.testing.assert_array_equal(other.mean_brdf(wi, wo), silver_layer.mean_brdf(wi, wo))
        # A sparse texture still averages to the same truth; only its sparkle (scatter) grows.
        for wi_deg, wo_deg in (NEAR_SPECULAR[0], OFF_SPECULAR[0]):
            w_i, w_o = direction(*wi_deg), direction(*wo_deg)
            mean, se, std_sparse = texture_average(sparse_silver_texture, w_i, w_o)
            assert np.all(np.abs(mean - silver_layer.mean_brdf(w_i, w_o)) <= STANDARD_ERRORS * se)
            _, _, std_dense = texture_average(silver_texture, w_i, w_o)
            assert np.all(std_sparse > 3 * std_dense)

    @pytest.mark.parametrize("name", FLAKY_PRESETS)
    def test_positive_and_finite_up_to_80_degrees(self, name):
        layer = PRESETS[name].flakes
        d = frame.fibonacci_hemisphere(150, max_theta_rad=np.deg2rad(80.0))
        wi, wo = np.broadcast_arrays(d[:, None, :], d[None, :, :])
        value = layer.mean_brdf(wi, wo)
        assert value.shape == (150, 150, 3)
        assert np.all(np.isfinite(value))
        assert np.all(value > 0)

    def test_broadcasting(self, silver_layer):
        rng = np.random.default_rng(3)
        wi = frame.uniform_cap_directions(rng, 4, max_theta_rad=1.2)[:, None, :]
        wo = frame.uniform_cap_directions(rng, 5, max_theta_rad=1.2)[None, :, :]
        value = silver_layer.mean_brdf(wi, wo)
        assert value.shape == (4, 5, 3)
        np.testing.assert_allclose(value[2, 3], silver_layer.mean_brdf(wi[2, 0], wo[0, 3]), rtol=RTOL)

    def test_reciprocity(self):
        rng = np.random.default_rng(4)
        wi = frame.uniform_cap_directions(rng, 300, max_theta_rad=np.deg2rad(80.0))
        wo = frame.uniform_cap_directions(rng, 300, max_theta_rad=np.deg2rad(80.0))
        for name in FLAKY_PRESETS:
            layer = PRESETS[name].flakes
            np.testing.assert_allclose(layer.mean_brdf(wi, wo), layer.mean_brdf(wo, wi), rtol=1e-9)


class TestFlakeColour:
    # Small difference angle: wi = wo (theta_d = 0). Large: the 80-degree mirror pair
    # (theta_d = 80 degrees outside, asin(sin 80 / 1.5) = 41 degrees inside the coat).
    SMALL = (direction(10.0, 0.0), direction(10.0, 0.0))
    LARGE = (direction(80.0, 0.0), direction(80.0, 180.0))

    def test_pearlescent_colour_changes_with_angle(self):
        layer = PRESETS["green-blue-pearl"].flakes
        small = chromaticity(layer.mean_brdf(*self.SMALL))
        large = chromaticity(layer.mean_brdf(*self.LARGE))
        np.testing.assert_allclose(small, chromaticity(layer.reflectance_rgb), rtol=1e-9)
        assert np.linalg.norm(small - large) > 0.1
        assert large[2] > small[2]  # towards the blue interference colour

    @pytest.mark.parametrize("name", METALLIC_PRESETS)
    def test_metallic_colour_is_constant(self, name):
        layer = PRESETS[name].flakes
        small = chromaticity(layer.mean_brdf(*self.SMALL))
        large = chromaticity(layer.mean_brdf(*self.LARGE))
        np.testing.assert_allclose(small, large, rtol=1e-12)
        np.testing.assert_allclose(small, chromaticity(layer.reflectance_rgb), rtol=1e-12)


# --------------------------------------------------------------------------- flake texture


class TestTexture:
    @pytest.mark.parametrize("name", FLAKY_PRESETS)
    def test_same_seed_identical_different_seed_differs(self, name):
        paint = PRESETS[name]
        a = paint.texture((16, 16), seed=5)
        b = paint.texture((16, 16), seed=5)
        c = paint.texture((16, 16), seed=6)
        np.testing.assert_array_equal(a.slopes, b.slopes)
        np.testing.assert_array_equal(a.weight_rgb, b.weight_rgb)
        assert a.slopes.shape != c.slopes.shape or not np.array_equal(a.slopes, c.slopes)
        wi = np.broadcast_to(direction(30.0, 0.0), (16, 16, 3))
        wo = np.broadcast_to(direction(25.0, 170.0), (16, 16, 3))
        np.testing.assert_array_equal(a.brdf(wi, wo), b.brdf(wi, wo))
        assert not np.allclose(a.brdf(wi, wo), c.brdf(wi, wo))

    def test_non_square_resolution(self, silver_layer):
        tex = silver_layer.texture((12, 5), np.random.default_rng(0))
        assert tex.resolution == (12, 5)
        assert tex.slopes.shape[:2] == (5, 12)
        wi = np.broadcast_to(direction(30.0, 0.0), (5, 12, 3))
        wo = np.broadcast_to(direction(30.0, 180.0), (5, 12, 3))
        value = tex.brdf(wi, wo)
        assert value.shape == (5, 12, 3)
        assert np.all(np.isfinite(value))
        assert np.all(value >= 0)

    def test_sparkles(self, silver_texture):
        # Texels differ from each other: the texture is not the homogeneous mean.
        width, height = silver_texture.resolution
        wi = np.broadcast_to(direction(20.0, 0.0), (height, width, 3))
        wo = np.broadcast_to(direction(20.0, 180.0), (height, width, 3))
        values = silver_texture.brdf(wi, wo)
        assert np.std(values[..., 0]) > 0.05 * np.mean(values[..., 0])


# --------------------------------------------------------------------------- out-of-family lobes


class TestGGXLobe:
    """The GGX lobe outside the model family: normalised as the family's Beckmann, reciprocal."""

    def test_distribution_is_normalised_as_the_familys(self):
        from carpaint.virtual_paint import GGXLobe

        # D cos(theta_h) integrates to pi over the hemisphere of h (AxF: Beckmann without 1/pi).
        theta = np.linspace(0, np.pi / 2, 200001)
        for alpha in (0.05, 0.2, 0.5):
            lobe = GGXLobe(1.0, alpha, 1.0)
            tan2 = np.tan(theta[:-1]) ** 2
            d = alpha**2 / (np.cos(theta[:-1]) ** 4 * (alpha**2 + tan2) ** 2)
            integral = np.trapezoid(np.append(d * np.cos(theta[:-1]) * np.sin(theta[:-1]), 0.0), theta) * 2 * np.pi
            assert integral == pytest.approx(np.pi, rel=1e-3)
            wi, wo = direction(30.0, 0.0), direction(30.0, 180.0)  # mirror pair: theta_h = 0
            geometry = 1.0 / (np.pi * np.cos(np.deg2rad(30.0)) ** 2)  # G = 1, F = 1
            assert lobe(wi, wo) == pytest.approx(geometry / alpha**2, rel=1e-9)

    @given(st.floats(0, 80), st.floats(0, 360), st.floats(0, 80), st.floats(0, 360))
    def test_reciprocal_and_zero_below_the_horizon(self, ti, pi_, to, po):
        from carpaint.virtual_paint import GGXLobe

        lobe = GGXLobe(0.7, 0.1, 0.05)
        wi, wo = direction(ti, pi_), direction(to, po)
        assert lobe(wi, wo) == pytest.approx(lobe(wo, wi), rel=1e-9, abs=1e-12)
        below = wo * np.array([1, 1, -1])
        assert lobe(wi, below) == 0.0

    def test_adds_to_the_homogeneous_part(self):
        from carpaint.brdf import CookTorrance
        from carpaint.virtual_paint import GGXLobe

        lobe = GGXLobe(0.5, 0.08, 0.04)
        paint = VirtualPaint("ggx", CookTorrance(0.03, ()), extra_lobes=(lobe,))
        wi, wo = direction(20.0, 0.0), direction(25.0, 170.0)
        assert paint.intensity_brdf(wi, wo) == pytest.approx(0.03 / np.pi + lobe(wi, wo), rel=1e-12)
        np.testing.assert_allclose(paint.mean_brdf(wi, wo).mean(), paint.intensity_brdf(wi, wo), rtol=1e-12)
