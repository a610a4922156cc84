"""Dome geometries of carpaint.synth: the Fibonacci spiral and the ring layout."""

from __future__ import annotations

import numpy as np
import pytest

from carpaint import synth


@pytest.mark.parametrize("layout", sorted(synth.DOME_LAYOUTS))
@pytest.mark.parametrize("count", [1, 2, 12, 36, 90, 151])
def test_every_layout_puts_count_cameras_on_the_cap(layout, count):
    dome = synth.dome(count, layout=layout)
    assert dome.cameras_m.shape == dome.lights_m.shape == (count, 3)
    assert len(set(dome.camera_ids)) == len(set(dome.light_ids)) == count
    np.testing.assert_allclose(np.linalg.norm(dome.cameras_m, axis=1), synth.DOME_RADIUS_M)
    np.testing.assert_allclose(np.linalg.norm(dome.lights_m, axis=1), synth.DOME_RADIUS_M)
    theta = np.rad2deg(np.arccos(dome.cameras_m[:, 2] / synth.DOME_RADIUS_M))
    assert theta.max() <= synth.DOME_MAX_THETA_DEG + 1e-9
    flash = np.linalg.norm(dome.lights_m - dome.cameras_m, axis=1)
    np.testing.assert_allclose(flash, synth.FLASH_OFFSET_M, rtol=0.01)


def test_rings_have_equal_elevation_and_spread_evenly():
    directions = synth.ring_hemisphere(151, max_theta_rad=np.deg2rad(75.0))
    theta = np.round(np.rad2deg(np.arccos(directions[:, 2])), 6)
    levels, counts = np.unique(theta, return_counts=True)
    assert levels[0] == 0.0 and counts[0] == 1 and levels[-1] == pytest.approx(75.0)
    np.testing.assert_allclose(np.diff(levels), levels[1])  # equal steps in elevation
    assert (np.diff(counts[1:]) >= 0).all()  # more positions on the longer rings
    # Nearest-neighbour spacing is even: within a factor 2 everywhere.
    cosine = directions @ directions.T
    np.fill_diagonal(cosine, -1)
    nearest = np.arccos(np.clip(cosine.max(axis=1), -1, 1))
    assert nearest.max() < 2 * nearest.min()


def test_an_unknown_layout_names_the_valid_ones():
    with pytest.raises(ValueError, match="valid layouts: fibonacci, rings"):
        synth.dome(12, layout="geodesic")
