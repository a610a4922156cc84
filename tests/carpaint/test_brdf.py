"""Tests of carpaint.brdf: the multi-lobe Cook-Torrance BRDF of DESIGN.md eq. 1.

The reference values are computed here by hand, in plain ``math``, from eq. 1 as written
in DESIGN.md (the AxF CarPaint2 convention: Beckmann without its 1/pi, Schlick Fresnel on
wo.h, the Cook-Torrance [CookTorrance1982] shadowing term), independently of the module.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpaint import brdf

RTOL = 1e-12  # shared tolerance for the hand-computed reference values



def direction(theta, phi):
    """Unit vector(s) at polar angle theta and azimuth phi (radians), broadcasting."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)


def reference_ct(kd, lobes, wi, wo):
    """Eq. 1 for one direction pair in plain math; returns (f, [(D, F, G) per lobe])."""
    wi = [float(v) for v in wi]
    wo = [float(v) for v in wo]
    s = [a + b for a, b in zip(wi, wo, strict=True)]
    norm = math.sqrt(sum(v * v for v in s))
    h = [v / norm for v in s]
    n_wi, n_wo, n_h = wi[2], wo[2], h[2]
    wo_h = sum(a * b for a, b in zip(wo, h, strict=True))
    tan2 = (1 - n_h**2) / n_h**2
    g = min(1.0, 2 * n_h * n_wo / wo_h, 2 * n_h * n_wi / wo_h)
    f = kd / math.pi
    parts = []
    for ks, m, f0 in lobes:
        d = math.exp(-tan2 / m**2) / (m**2 * n_h**4)
        fr = f0 + (1 - f0) * (1 - wo_h) ** 5
        f += ks * d * fr * g / (math.pi * n_wi * n_wo)
        parts.append((d, fr, g))
    return f, parts


TWO_LOBES = brdf.CookTorrance(0.1, ((0.6, 0.3, 0.06), (1.0, 0.08, 0.04)))


# --------------------------------------------------------------------------- reference values


class TestReferenceValues:
    @pytest.mark.parametrize(
        ("wi_deg", "wo_deg"),
        [
            ((30.0, 0.0), (34.0, 176.0)),  # near the mirror direction: both lobes matter
            ((45.0, 20.0), (10.0, 250.0)),  # off specular
            ((82.0, 0.0), (84.0, 140.0)),  # grazing: the shadowing term G < 1 is active
        ],
    )
    def test_two_lobe_value(self, wi_deg, wo_deg):
        wi = direction(*np.deg2rad(wi_deg))
        wo = direction(*np.deg2rad(wo_deg))
        expected, _ = reference_ct(TWO_LOBES.kd, TWO_LOBES.lobes, wi, wo)
        np.testing.assert_allclose(TWO_LOBES(wi, wo), expected, rtol=RTOL)
        np.testing.assert_allclose(brdf.evaluate(TWO_LOBES.vector, wi, wo), expected, rtol=RTOL)

    def test_reference_cases_exercise_every_factor(self):
        # Guard on the parametrisation above: the near-specular case has both lobes
        # contributing, and the grazing case has G < 1.
        wi, wo = direction(*np.deg2rad((30.0, 0.0))), direction(*np.deg2rad((34.0, 176.0)))
        f, parts = reference_ct(TWO_LOBES.kd, TWO_LOBES.lobes, wi, wo)
        for (d, fr, g), (ks, _, _) in zip(parts, TWO_LOBES.lobes, strict=True):
            assert ks * d * fr * g / (math.pi * wi[2] * wo[2]) > 0.05 * f
        wi, wo = direction(*np.deg2rad((82.0, 0.0))), direction(*np.deg2rad((84.0, 140.0)))
        _, parts = reference_ct(TWO_LOBES.kd, TWO_LOBES.lobes, wi, wo)
        assert parts[0][2] < 0.9

    def test_specular_peak_by_hand(self):
        # At the mirror configuration theta_h = 0, so D = 1/m^2; with wi = wo = n, wo.h = 1,
        # F = F0 and G = 1: f = kd/pi + ks F0 / (pi m^2).
        n = np.array([0.0, 0.0, 1.0])
        ct = brdf.CookTorrance(0.2, ((0.5, 0.1, 0.05),))
        np.testing.assert_allclose(ct(n, n), 0.2 / np.pi + 0.5 * 0.05 / (np.pi * 0.01), rtol=RTOL)

    def test_diffuse_only(self):
        rng = np.random.default_rng(0)
        wi = direction(rng.uniform(0, 1.5, 20), rng.uniform(-np.pi, np.pi, 20))
        wo = direction(rng.uniform(0, 1.5, 20), rng.uniform(-np.pi, np.pi, 20))
        np.testing.assert_allclose(brdf.evaluate(np.array([0.3]), wi, wo), 0.3 / np.pi, rtol=RTOL)


# --------------------------------------------------------------------------- broadcasting, domain


def random_pairs(rng, shape, max_theta=1.3962634015954636):  # 80 degrees
    wi = direction(rng.uniform(0, max_theta, shape), rng.uniform(-np.pi, np.pi, shape))
    wo = direction(rng.uniform(0, max_theta, shape), rng.uniform(-np.pi, np.pi, shape))
    return wi, wo


class TestBroadcasting:
    def test_nd_equals_flat(self):
        wi, wo = random_pairs(np.random.default_rng(1), (4, 5))
        x = TWO_LOBES.vector
        value = brdf.evaluate(x, wi, wo)
        assert value.shape == (4, 5)
        flat = brdf.evaluate(x, wi.reshape(-1, 3), wo.reshape(-1, 3))
        np.testing.assert_array_equal(value.reshape(-1), flat)
        one = brdf.evaluate(x, wi[2, 3], wo[2, 3])
        np.testing.assert_allclose(value[2, 3], one, rtol=RTOL)
        v2, jac = brdf.evaluate_with_jacobian(x, wi, wo)
        assert jac.shape == (4, 5, 7)
        np.testing.assert_allclose(v2, value, rtol=1e-14)  # same sum, other rounding
        _, jac_flat = brdf.evaluate_with_jacobian(x, wi.reshape(-1, 3), wo.reshape(-1, 3))
        np.testing.assert_array_equal(jac.reshape(-1, 7), jac_flat)

    def test_wi_and_wo_broadcast_against_each_other(self):
        rng = np.random.default_rng(2)
        wi = direction(rng.uniform(0, 1.3, (4, 1)), rng.uniform(-np.pi, np.pi, (4, 1)))
        wo = direction(rng.uniform(0, 1.3, (1, 5)), rng.uniform(-np.pi, np.pi, (1, 5)))
        x = TWO_LOBES.vector
        full_wi, full_wo = np.broadcast_arrays(wi, wo)
        expected_value, expected_jac = brdf.evaluate_with_jacobian(x, full_wi, full_wo)
        value, jac = brdf.evaluate_with_jacobian(x, wi, wo)
        assert value.shape == (4, 5)
        assert jac.shape == (4, 5, 7)
        np.testing.assert_array_equal(value, expected_value)
        np.testing.assert_array_equal(jac, expected_jac)
        np.testing.assert_allclose(brdf.evaluate(x, wi, wo), expected_value, rtol=1e-14)
        # One light, many cameras.
        value, jac = brdf.evaluate_with_jacobian(x, wi[0, 0], wo[0])
        assert value.shape == (5,)
        assert jac.shape == (5, 7)

    def test_precomputed_geometry(self):
        wi, wo = random_pairs(np.random.default_rng(3), (6, 7))
        geo = brdf.Geometry.of(wi, wo)
        for x in (TWO_LOBES.vector, np.array([0.2, 0.5, 0.2, 0.1])):
            np.testing.assert_array_equal(brdf.evaluate(x, None, None, geometry=geo), brdf.evaluate(x, wi, wo))
            v, j = brdf.evaluate_with_jacobian(x, geometry=geo)
            v2, j2 = brdf.evaluate_with_jacobian(x, wi, wo)
            np.testing.assert_array_equal(v, v2)
            np.testing.assert_array_equal(j, j2)


class TestDomain:
    def test_below_horizon_is_zero(self):
        up = direction(0.5, 0.3)
        down = direction(np.deg2rad(120.0), 1.0)
        horizon = np.array([np.cos(2.0), np.sin(2.0), 0.0])  # exactly n.w = 0
        wi = np.stack([down, up, down, horizon, up])
        wo = np.stack([up, down, down, up, horizon])
        value, jac = brdf.evaluate_with_jacobian(TWO_LOBES.vector, wi, wo)
        np.testing.assert_array_equal(value, 0.0)
        np.testing.assert_array_equal(jac, 0.0)
        np.testing.assert_array_equal(TWO_LOBES(wi, wo), 0.0)

    def test_non_negative_and_finite_on_hemisphere(self):
        wi, wo = random_pairs(np.random.default_rng(4), 5000, max_theta=np.deg2rad(89.9))
        value = TWO_LOBES(wi, wo)
        assert np.all(np.isfinite(value))
        assert np.all(value >= TWO_LOBES.kd / np.pi)

    def test_bad_entry_does_not_contaminate_others(self):
        wi, wo = random_pairs(np.random.default_rng(5), 4)
        clean = TWO_LOBES(wi, wo)
        wi_bad = wi.copy()
        wi_bad[1] = np.nan
        with np.errstate(invalid="ignore"):
            dirty = TWO_LOBES(wi_bad, wo)
        np.testing.assert_array_equal(dirty[[0, 2, 3]], clean[[0, 2, 3]])

    @given(
        st.floats(0.0, np.deg2rad(89.0)), st.floats(-np.pi, np.pi),
        st.floats(0.0, np.deg2rad(89.0)), st.floats(-np.pi, np.pi),
    )
    def test_reciprocity(self, ti, pi_, to, po):
        wi, wo = direction(ti, pi_), direction(to, po)
        for ct in (TWO_LOBES, brdf.CookTorrance(0.05, ((0.06, 0.5, 0.3), (0.25, 0.18, 0.1), (1.0, 0.05, 0.04)))):
            np.testing.assert_allclose(ct(wi, wo), ct(wo, wi), rtol=1e-12)


# --------------------------------------------------------------------------- Jacobian


def _pairs_for_jacobian():
    """Directions up to 70 degrees, half of them near the mirror direction (lobes active)."""
    rng = np.random.default_rng(6)
    wi, wo = random_pairs(rng, 40, max_theta=np.deg2rad(70.0))
    ti = rng.uniform(0, np.deg2rad(65.0), 40)
    pi_ = rng.uniform(-np.pi, np.pi, 40)
    mirror_wi = direction(ti, pi_)
    to = np.clip(ti + rng.normal(0, 0.1, 40), 0, np.deg2rad(70.0))
    mirror_wo = direction(to, pi_ + np.pi + rng.normal(0, 0.2, 40))
    return np.concatenate([wi, mirror_wi]), np.concatenate([wo, mirror_wo])


JAC_WI, JAC_WO = _pairs_for_jacobian()

lobe = st.tuples(st.floats(0.05, 1.5), st.floats(0.03, 0.6), st.floats(0.0, 0.9))


class TestJacobian:
    @pytest.mark.parametrize("k", [1, 2, 3])
    @given(data=st.data())
    def test_matches_central_differences(self, k, data):
        kd = data.draw(st.floats(0.0, 0.3))
        lobes = data.draw(st.lists(lobe, min_size=k, max_size=k))
        x = brdf.pack(kd, np.array(lobes))
        value, jac = brdf.evaluate_with_jacobian(x, JAC_WI, JAC_WO)
        np.testing.assert_allclose(value, brdf.evaluate(x, JAC_WI, JAC_WO), rtol=1e-14, atol=1e-300)
        assert jac.shape == (len(JAC_WI), 1 + 3 * k)
        for j in range(x.size):
            step = 1e-6 * max(abs(x[j]), 1e-2)
            up, down = x.copy(), x.copy()
            up[j] += step
            down[j] -= step
            fd = (brdf.evaluate(up, JAC_WI, JAC_WO) - brdf.evaluate(down, JAC_WI, JAC_WO)) / (2 * step)
            # Absolute slack: a tiny fraction of the column's scale, plus the round-off of the
            # difference quotient itself (a few ulps of f divided by the step).
            roundoff = 16 * np.finfo(float).eps * np.abs(value) / step
            atol = 1e-8 * np.max(np.abs(jac[:, j])) + roundoff + 1e-300
            assert np.all(np.abs(jac[:, j] - fd) <= atol + 1e-5 * np.abs(fd)), f"param {j}"

    def test_diffuse_column(self):
        _, jac = brdf.evaluate_with_jacobian(TWO_LOBES.vector, JAC_WI, JAC_WO)
        np.testing.assert_allclose(jac[:, 0], 1 / np.pi, rtol=RTOL)


# --------------------------------------------------------------------------- parameters


class TestParameters:
    def test_pack_unpack_round_trip(self):
        lobes = np.array([[0.6, 0.3, 0.06], [1.0, 0.08, 0.04]])
        x = brdf.pack(0.1, lobes)
        np.testing.assert_array_equal(x, [0.1, 0.6, 0.3, 0.06, 1.0, 0.08, 0.04])
        kd, back = brdf.unpack(x)
        assert kd == 0.1
        np.testing.assert_array_equal(back, lobes)
        kd, back = brdf.unpack(np.array([0.3]))
        assert kd == 0.3
        assert back.shape == (0, 3)

    @pytest.mark.parametrize("size", [0, 2, 3, 5, 6, 8])
    def test_unpack_wrong_length(self, size):
        with pytest.raises(ValueError, match="1 \\+ 3K"):
            brdf.unpack(np.ones(size))

    def test_vector_round_trip(self):
        assert brdf.CookTorrance.from_vector(TWO_LOBES.vector) == TWO_LOBES

    def test_json_round_trip(self):
        data = json.loads(json.dumps(TWO_LOBES.to_json()))
        assert data["lobes"][0] == {"ks": 0.6, "m": 0.3, "F0": 0.06}
        assert brdf.CookTorrance.from_json(data) == TWO_LOBES

    @given(st.floats(0.0, 0.3), st.lists(lobe, min_size=1, max_size=3, unique_by=lambda lb: lb[1]))
    def test_sorted_puts_smallest_m_last(self, kd, lobes):
        ct = brdf.CookTorrance(kd, tuple(lobes))
        s = ct.sorted()
        ms = [lb[1] for lb in s.lobes]
        assert ms[-1] == min(m for _, m, _ in lobes)
        assert ms == sorted(ms, reverse=True)
        assert sorted(s.lobes) == sorted(ct.lobes)
        assert s.kd == ct.kd
        np.testing.assert_allclose(s(JAC_WI, JAC_WO), ct(JAC_WI, JAC_WO), rtol=1e-12)
        assert s.sorted() == s
        assert s.lobe_count == len(lobes)
