"""Tests of carpaint.frame: the one frame convention and the direction arithmetic.

Reference values are hand derivations, written out next to each test:
Snell's law and the Fresnel equations (Hecht, "Optics", 5th ed., sec. 4.6), the
Rusinkiewicz half/difference angles [Rusinkiewicz1998] and the bundle v1 pixel-centre
contract quoted in ``pixel_centres_m``'s docstring.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpaint import frame

RTOL = 1e-12  # shared tolerance for closed-form reference values
ATOL = 1e-12



def direction(theta, phi):
    """Unit vector(s) at polar angle theta and azimuth phi (radians), broadcasting."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)


# Upper-hemisphere directions away from the horizon, as (theta, phi).
thetas = st.floats(0.0, np.deg2rad(85.0))
phis = st.floats(-np.pi, np.pi)


# --------------------------------------------------------------------------- normalize


class TestNormalize:
    def test_unit_length_and_direction(self):
        v = np.array([3.0, 0.0, 4.0])
        np.testing.assert_allclose(frame.normalize(v), [0.6, 0.0, 0.8], rtol=RTOL)

    def test_zero_vector_stays_zero(self):
        out = frame.normalize(np.zeros(3))
        np.testing.assert_array_equal(out, np.zeros(3))
        assert np.all(np.isfinite(out))

    def test_broadcasting_nd(self):
        rng = np.random.default_rng(0)
        v = rng.normal(size=(4, 5, 6, 3))
        v[1, 2, 3] = 0.0
        out = frame.normalize(v)
        assert out.shape == v.shape
        flat = np.array([frame.normalize(row) for row in v.reshape(-1, 3)]).reshape(v.shape)
        np.testing.assert_allclose(out, flat, rtol=RTOL, atol=ATOL)
        lengths = np.linalg.norm(out, axis=-1)
        expected = np.ones(lengths.shape)
        expected[1, 2, 3] = 0.0
        np.testing.assert_allclose(lengths, expected, rtol=RTOL, atol=ATOL)

    def test_bad_row_does_not_contaminate_others(self):
        v = np.array([[np.nan, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
        out = frame.normalize(v)
        np.testing.assert_array_equal(out[2], [0.0, 1.0, 0.0])
        np.testing.assert_array_equal(out[1], [0.0, 0.0, 0.0])

    @given(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-6))
    def test_idempotent(self, v):
        once = frame.normalize(np.array(v))
        np.testing.assert_allclose(np.linalg.norm(once), 1.0, rtol=1e-12)
        np.testing.assert_allclose(frame.normalize(once), once, rtol=1e-12, atol=1e-15)


# --------------------------------------------------------------------------- half_vector


class TestHalfVector:
    def test_known_value(self):
        # wi = +z, wo = +x: h bisects them, (1, 0, 1)/sqrt(2).
        h = frame.half_vector(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
        np.testing.assert_allclose(h, [np.sqrt(0.5), 0.0, np.sqrt(0.5)], rtol=RTOL)

    def test_equal_directions(self):
        w = direction(0.7, 1.2)
        np.testing.assert_allclose(frame.half_vector(w, w), w, rtol=RTOL, atol=ATOL)

    def test_opposite_directions_give_zero_not_nan(self):
        w = direction(np.pi / 2, 0.3)
        h = frame.half_vector(w, -w)
        assert np.all(np.isfinite(h))
        np.testing.assert_allclose(h, 0.0, atol=1e-15)

    def test_broadcasting(self):
        rng = np.random.default_rng(1)
        wi = frame.normalize(rng.normal(size=(4, 1, 3)))
        wo = frame.normalize(rng.normal(size=(1, 5, 3)))
        h = frame.half_vector(wi, wo)
        assert h.shape == (4, 5, 3)
        np.testing.assert_allclose(h[2, 3], frame.half_vector(wi[2, 0], wo[0, 3]), rtol=RTOL)

    @given(thetas, phis, thetas, phis)
    def test_symmetric_and_bisecting(self, ti, pi_, to, po):
        wi, wo = direction(ti, pi_), direction(to, po)
        h = frame.half_vector(wi, wo)
        np.testing.assert_array_equal(h, frame.half_vector(wo, wi))
        np.testing.assert_allclose(np.dot(wi, h), np.dot(wo, h), rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- pixel_centres_m


def contract_centres(size_m, resolution):
    """The bundle v1 formula, written out pixel by pixel."""
    sx, sy = size_m
    width, height = resolution
    out = np.zeros((height, width, 3))
    for j in range(height):
        for i in range(width):
            out[j, i] = [(i + 0.5) * sx / width - sx / 2, sy / 2 - (j + 0.5) * sy / height, 0.0]
    return out


class TestPixelCentres:
    @pytest.mark.parametrize(
        ("size_m", "resolution"),
        [((0.1, 0.1), (4, 4)), ((0.12, 0.05), (6, 3)), ((0.02, 0.08), (2, 7)), ((0.1, 0.1), (1, 1))],
    )
    def test_contract_formula(self, size_m, resolution):
        centres = frame.pixel_centres_m(size_m, resolution)
        assert centres.shape == (resolution[1], resolution[0], 3)
        np.testing.assert_allclose(centres, contract_centres(size_m, resolution), rtol=RTOL, atol=1e-15)

    def test_non_square_orientation(self):
        # W = 3 columns, H = 2 rows over 0.3 m x 0.1 m: x grows along columns, y falls along rows.
        c = frame.pixel_centres_m((0.3, 0.1), (3, 2))
        np.testing.assert_allclose(c[0, :, 0], [-0.1, 0.0, 0.1], atol=1e-15)
        np.testing.assert_allclose(c[:, 0, 1], [0.025, -0.025], atol=1e-15)
        np.testing.assert_array_equal(c[..., 2], 0.0)

    def test_centred_on_origin(self):
        c = frame.pixel_centres_m((0.07, 0.03), (9, 5))
        np.testing.assert_allclose(c.reshape(-1, 3).mean(axis=0), 0.0, atol=1e-15)


# --------------------------------------------------------------------------- rusinkiewicz


class TestRusinkiewicz:
    def test_equal_directions_have_zero_difference_angle(self):
        w = direction(np.deg2rad([0.0, 10.0, 40.0, 80.0]), np.deg2rad([0.0, 30.0, -100.0, 170.0]))
        angles = frame.rusinkiewicz(w, w)
        np.testing.assert_allclose(angles[..., 1], 0.0, atol=1e-7)  # arccos near 1 loses half the digits
        np.testing.assert_allclose(angles[..., 0], np.deg2rad([0.0, 10.0, 40.0, 80.0]), atol=1e-12)

    def test_mirror_pair_has_zero_half_angle(self):
        theta = np.deg2rad([5.0, 30.0, 60.0, 85.0])
        phi = np.deg2rad([0.0, 45.0, 135.0, -60.0])
        wi = direction(theta, phi)
        wo = wi * np.array([-1.0, -1.0, 1.0])  # wi reflected about n
        angles = frame.rusinkiewicz(wi, wo)
        np.testing.assert_allclose(angles[..., 0], 0.0, atol=1e-7)
        np.testing.assert_allclose(angles[..., 1], theta, rtol=1e-12)

    def test_known_values(self):
        # Light at the zenith, camera at theta = a in the xz-plane: h lies at a / 2 between them,
        # so theta_h = theta_d = a / 2; wi sits in the plane of h and n, phi_d = pi -> folded 0.
        a = np.deg2rad(50.0)
        angles = frame.rusinkiewicz(np.array([0.0, 0.0, 1.0]), direction(a, 0.0))
        np.testing.assert_allclose(angles, [a / 2, a / 2, 0.0], rtol=RTOL, atol=1e-12)
        # Mirror pair in the yz-plane: h = n, and wi lies at azimuth 90 degrees about h.
        b = np.deg2rad(35.0)
        angles = frame.rusinkiewicz(direction(b, np.pi / 2), direction(b, -np.pi / 2))
        np.testing.assert_allclose(angles, [0.0, b, np.pi / 2], rtol=RTOL, atol=1e-7)

    def test_broadcasting(self):
        rng = np.random.default_rng(2)
        wi = direction(rng.uniform(0, 1.4, (4, 5, 6)), rng.uniform(-np.pi, np.pi, (4, 5, 6)))
        wo = direction(rng.uniform(0, 1.4, (4, 5, 6)), rng.uniform(-np.pi, np.pi, (4, 5, 6)))
        angles = frame.rusinkiewicz(wi, wo)
        assert angles.shape == (4, 5, 6, 3)
        flat = frame.rusinkiewicz(wi.reshape(-1, 3), wo.reshape(-1, 3))
        np.testing.assert_allclose(angles.reshape(-1, 3), flat, rtol=RTOL, atol=ATOL)
        one = frame.rusinkiewicz(wi[1, 2, 3], wo[1, 2, 3])
        np.testing.assert_allclose(angles[1, 2, 3], one, rtol=RTOL, atol=ATOL)

    def test_half_diff_agrees(self):
        rng = np.random.default_rng(3)
        wi = direction(rng.uniform(0, 1.4, 50), rng.uniform(-np.pi, np.pi, 50))
        wo = direction(rng.uniform(0, 1.4, 50), rng.uniform(-np.pi, np.pi, 50))
        theta_h, theta_d = frame.half_diff(wi, wo)
        angles = frame.rusinkiewicz(wi, wo)
        np.testing.assert_allclose(theta_h, angles[..., 0], rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(theta_d, angles[..., 1], rtol=RTOL, atol=ATOL)

    @given(thetas, phis, thetas, phis)
    def test_ranges(self, ti, pi_, to, po):
        theta_h, theta_d, phi_d = frame.rusinkiewicz(direction(ti, pi_), direction(to, po))
        for value in (theta_h, theta_d, phi_d):
            assert np.isfinite(value)
            assert 0.0 <= value <= np.pi / 2

    @given(thetas, phis, thetas, phis)
    def test_reciprocity(self, ti, pi_, to, po):
        wi, wo = direction(ti, pi_), direction(to, po)
        assert_same_angles(frame.rusinkiewicz(wi, wo), frame.rusinkiewicz(wo, wi))

    @given(thetas, phis, thetas, phis, st.floats(-np.pi, np.pi))
    def test_isotropy(self, ti, pi_, to, po, rotation):
        wi, wo = direction(ti, pi_), direction(to, po)
        wi_r, wo_r = direction(ti, pi_ + rotation), direction(to, po + rotation)
        assert_same_angles(frame.rusinkiewicz(wi, wo), frame.rusinkiewicz(wi_r, wo_r))


def assert_same_angles(a, b):
    """theta_h and theta_d always agree; phi_d only where it is defined.

    At theta_h = 0 (h on the pole) or theta_d = 0 (wi = wo) the azimuth phi_d has no
    meaning, and within about 1e-4 rad of those poles it is set by rounding.
    """
    np.testing.assert_allclose(a[:2], b[:2], rtol=1e-9, atol=1e-6)
    if min(a[0], a[1], b[0], b[1]) > 1e-4:
        np.testing.assert_allclose(a[2], b[2], rtol=1e-6, atol=1e-5)


# --------------------------------------------------------------------------- refract_into


class TestRefractInto:
    def test_known_value(self):
        # 45 degrees into n = 1.5: sin_t = sin(45)/1.5 = sqrt(2)/3, cos_t = sqrt(7)/3.
        w = direction(np.pi / 4, 0.0)
        np.testing.assert_allclose(frame.refract_into(w, 1.5), [np.sqrt(2) / 3, 0.0, np.sqrt(7) / 3], rtol=RTOL)

    def test_normal_incidence_unchanged(self):
        np.testing.assert_allclose(frame.refract_into(np.array([0.0, 0.0, 1.0]), 1.5), [0, 0, 1], atol=ATOL)

    def test_grazing_reaches_critical_angle(self):
        w = np.array([1.0, 0.0, 0.0])
        t = frame.refract_into(w, 1.5)
        np.testing.assert_allclose(np.arcsin(t[0]), np.arcsin(1 / 1.5), rtol=RTOL)

    def test_broadcasting(self):
        rng = np.random.default_rng(4)
        w = direction(rng.uniform(0, 1.5, (3, 4, 5)), rng.uniform(-np.pi, np.pi, (3, 4, 5)))
        out = frame.refract_into(w, 1.5)
        assert out.shape == (3, 4, 5, 3)
        np.testing.assert_allclose(out.reshape(-1, 3), frame.refract_into(w.reshape(-1, 3), 1.5), rtol=RTOL)

    @given(st.floats(0.0, np.pi / 2), phis, st.floats(1.0, 2.5))
    def test_snell_and_azimuth(self, theta, phi, ior):
        w = direction(theta, phi)
        t = frame.refract_into(w, ior)
        np.testing.assert_allclose(np.linalg.norm(t), 1.0, rtol=1e-12)
        assert t[2] > 0
        sin_in = np.hypot(t[0], t[1])
        np.testing.assert_allclose(sin_in, np.sin(theta) / ior, rtol=1e-12, atol=1e-15)  # Snell
        # Same azimuth: the tangential parts are parallel and point the same way.
        np.testing.assert_allclose(t[:2] * ior, w[:2], rtol=1e-12, atol=1e-15)


# --------------------------------------------------------------------------- fresnel_dielectric


class TestFresnel:
    def test_normal_incidence(self):
        # ((n - 1)/(n + 1))^2 = (0.5/2.5)^2 = 0.04 for n = 1.5.
        np.testing.assert_allclose(frame.fresnel_dielectric(1.0, 1.5), 0.04, rtol=RTOL)

    def test_grazing_is_total(self):
        np.testing.assert_allclose(frame.fresnel_dielectric(0.0, 1.5), 1.0, rtol=RTOL)

    def test_brewster_angle(self):
        # tan(theta_B) = n = 1.5: cos_i = 1/sqrt(3.25), sin_t = sin_i / n = 1/sqrt(3.25), so
        # cos_t = 1.5/sqrt(3.25). r_p = 0 and r_s = (cos_i - n cos_t)/(cos_i + n cos_t)
        # = (1 - 2.25)/(1 + 2.25) = -5/13, so R = r_s^2 / 2 = 25/338.
        cos_b = np.cos(np.arctan(1.5))
        np.testing.assert_allclose(frame.fresnel_dielectric(cos_b, 1.5), 25.0 / 338.0, rtol=RTOL)

    def test_no_ior_no_reflection(self):
        np.testing.assert_allclose(frame.fresnel_dielectric(np.linspace(0.01, 1, 7), 1.0), 0.0, atol=1e-15)

    def test_monotone_in_angle(self):
        theta = np.linspace(0.0, np.pi / 2, 2001)
        r = frame.fresnel_dielectric(np.cos(theta), 1.5)
        assert np.all(np.diff(r) >= -1e-15)
        assert np.all((r >= 0) & (r <= 1))

    def test_broadcasting_and_nan(self):
        cos = np.linspace(0, 1, 24).reshape(2, 3, 4)
        r = frame.fresnel_dielectric(cos, 1.5)
        assert r.shape == (2, 3, 4)
        np.testing.assert_allclose(r.ravel(), [frame.fresnel_dielectric(c, 1.5) for c in cos.ravel()], rtol=RTOL)
        with_nan = frame.fresnel_dielectric(np.array([np.nan, 1.0]), 1.5)
        assert np.isnan(with_nan[0])
        np.testing.assert_allclose(with_nan[1], 0.04, rtol=RTOL)

    @given(st.floats(0.0, 1.0), st.floats(1.05, 3.0))
    def test_range(self, cos, ior):
        # ior = 1 exactly is excluded: at cos = 0 the formula is 0/0 (no interface, grazing).
        r = frame.fresnel_dielectric(cos, ior)
        assert 0.0 <= r <= 1.0 + 1e-15
        assert r >= ((ior - 1) / (ior + 1)) ** 2 - 1e-12  # the minimum is at normal incidence


# --------------------------------------------------------------------------- direction sets


def cap_mean_z(max_theta):
    """Mean of z = cos(theta) for directions uniform in solid angle on the cap: z ~ U(cos max, 1)."""
    return (1.0 + np.cos(max_theta)) / 2


class TestFibonacciHemisphere:
    @pytest.mark.parametrize("max_theta_deg", [30.0, 70.0, 90.0])
    def test_count_unit_and_cap(self, max_theta_deg):
        cap = np.deg2rad(max_theta_deg)
        d = frame.fibonacci_hemisphere(500, max_theta_rad=cap)
        assert d.shape == (500, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, rtol=1e-12)
        assert np.all(d[:, 2] >= np.cos(cap) - 1e-12)
        assert np.all(np.diff(d[:, 2]) < 0)  # ordered from the zenith outwards

    @pytest.mark.parametrize("max_theta_deg", [30.0, 70.0, 90.0])
    def test_roughly_uniform(self, max_theta_deg):
        cap = np.deg2rad(max_theta_deg)
        d = frame.fibonacci_hemisphere(2000, max_theta_rad=cap)
        np.testing.assert_allclose(d[:, 2].mean(), cap_mean_z(cap), rtol=0.02)
        np.testing.assert_allclose(d[:, :2].mean(axis=0), 0.0, atol=0.02)
        # Solid-angle fraction of the inner half-area cap, and of each azimuthal quadrant.
        z_half = 1 - (1 - np.cos(cap)) / 2
        assert abs(np.mean(d[:, 2] >= z_half) - 0.5) < 0.02
        quadrant = np.floor((np.arctan2(d[:, 1], d[:, 0]) + np.pi) / (np.pi / 2)).astype(int) % 4
        np.testing.assert_allclose(np.bincount(quadrant, minlength=4) / len(d), 0.25, atol=0.02)

    def test_single_and_invalid_count(self):
        assert frame.fibonacci_hemisphere(1, max_theta_rad=1.0).shape == (1, 3)
        with pytest.raises(ValueError, match="count"):
            frame.fibonacci_hemisphere(0, max_theta_rad=1.0)


class TestUniformCapDirections:
    @pytest.mark.parametrize("max_theta_deg", [20.0, 70.0, 90.0])
    def test_count_unit_cap_and_uniform(self, max_theta_deg):
        cap = np.deg2rad(max_theta_deg)
        d = frame.uniform_cap_directions(np.random.default_rng(7), 20000, max_theta_rad=cap)
        assert d.shape == (20000, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, rtol=1e-12)
        assert np.all(d[:, 2] >= np.cos(cap) - 1e-12)
        np.testing.assert_allclose(d[:, 2].mean(), cap_mean_z(cap), rtol=0.02)
        np.testing.assert_allclose(d[:, :2].mean(axis=0), 0.0, atol=0.02)

    def test_seeded_reproducible(self):
        a = frame.uniform_cap_directions(np.random.default_rng(11), 100, max_theta_rad=1.0)
        b = frame.uniform_cap_directions(np.random.default_rng(11), 100, max_theta_rad=1.0)
        c = frame.uniform_cap_directions(np.random.default_rng(12), 100, max_theta_rad=1.0)
        np.testing.assert_array_equal(a, b)
        assert not np.allclose(a, c)
