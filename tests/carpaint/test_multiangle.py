"""Multi-angle colour (carpaint.multiangle): the aspecular geometry of ASTM E2194, radiance factors, display colours.

Reference values: the geometry's own definition (a 45-degree light; the camera at 15 degrees from the mirror
direction is 30 degrees from the normal on the mirror side, at 45 on the normal, at 110 degrees 65 degrees on the
light's side) and a Lambertian white diffuser, whose radiance factor is 1 at every angle.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpaint.brdf import CookTorrance
from carpaint.multiangle import aspecular_directions, display_colours, hex_colours, radiance_factors
from carpaint.render.tonemap import srgb_encode

ATOL = 1e-12


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def test_the_instrument_angles_are_where_the_standard_puts_them():
    wi, wo = aspecular_directions()
    normal = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(angle_deg(wi, normal), 45.0, atol=1e-9)
    np.testing.assert_allclose(angle_deg(wo, normal), [30.0, 0.0, 65.0], atol=1e-9)
    assert wo[0, 0] > 0 and wo[2, 0] < 0  # 15 on the mirror side, 110 on the light's side (wi[x] < 0)
    mirror = wi * [-1, -1, 1]
    np.testing.assert_allclose(angle_deg(wo, mirror), [15.0, 45.0, 110.0], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(wo, axis=-1), 1.0, atol=ATOL)


@given(st.floats(0.5, 134.5), st.floats(0.0, 89.0))
def test_the_aspecular_angle_is_measured_from_the_mirror_direction(gamma, incidence):
    if gamma >= incidence + 90:
        return
    wi, wo = aspecular_directions([gamma], incidence_deg=incidence)
    assert wo[0, 2] > 0  # above the horizon
    np.testing.assert_allclose(angle_deg(wo, wi * [-1, -1, 1]), [gamma], atol=1e-6)


def test_directions_broadcast_over_any_shape():
    wi, wo = aspecular_directions(np.full((2, 4), 30.0))
    assert wi.shape == wo.shape == (2, 4, 3)


@pytest.mark.parametrize("bad", [[0.0], [-5.0], [135.0], [np.nan], [np.inf]])
def test_angles_outside_the_domain_are_refused(bad):
    with pytest.raises(ValueError, match="aspecular_deg"):
        aspecular_directions(bad)
    with pytest.raises(ValueError, match="incidence_deg"):
        aspecular_directions(incidence_deg=90.0)


def test_a_white_diffuser_has_radiance_factor_one_and_a_gloss_lobe_brightens_the_face():
    white = CookTorrance(kd=1.0, lobes=())
    np.testing.assert_allclose(radiance_factors(lambda wi, wo: np.repeat(white(wi, wo)[..., None], 3, -1)), 1.0,
                               atol=ATOL)
    glossy = CookTorrance(kd=0.1, lobes=((0.5, 0.3, 0.04),))
    factors = radiance_factors(lambda wi, wo: np.repeat(glossy(wi, wo)[..., None], 3, -1))
    assert factors[0, 0] > factors[1, 0] > factors[2, 0] > 0  # bright face, dark flop


def test_display_colours_keep_the_hue_of_a_highlight_and_clean_bad_values():
    colours = display_colours(np.array([[4.0, 2.0, 1.0], [0.5, 0.25, 0.125], [np.nan, -1.0, np.inf]]))
    np.testing.assert_allclose(colours[0], srgb_encode(np.array([1.0, 0.5, 0.25])), atol=ATOL)
    np.testing.assert_allclose(colours[1], srgb_encode(np.array([0.5, 0.25, 0.125])), atol=ATOL)
    np.testing.assert_array_equal(colours[2], 0.0)
    assert hex_colours(np.array([[1.0, 0.5, 0.0], [0.0, 0.0, 0.0]])) == ["#ff8000", "#000000"]
