"""The colour table chi (carpaint.colour_table): accuracy on a known chi, normalisation, shapes, JSON, choice.

Both representations run through the same suite (the ``table`` fixture is parametrised
over them); what differs between them (the hull of the scattered table, the
(theta_h, theta_d)-only domain of the compact one) is tested on its own.

Reference chi: ``carpaint.virtual_paint.ColourShift``, the smooth angular colour the
virtual paints are rendered with, and a chi built here that depends on phi_d, the third
Rusinkiewicz coordinate, which no (theta_h, theta_d) table can hold.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from accuracy import held_out_pairs
from hypothesis import given
from hypothesis import strategies as st

from carpaint import colour_table
from carpaint.colour_table import HalfDiffTable, ScatteredTable, choose, observed_chi
from carpaint.frame import half_diff, rusinkiewicz, uniform_cap_directions
from carpaint.virtual_paint import PRESETS

CAP = np.deg2rad(70.0)  # the dome's cap, as held_out_pairs
MEAN_ATOL = 1e-12  # channel mean 1 is a division: exact to rounding

# Held-out accuracy on a smooth chi from dense samples. Linear interpolation is off by
# at most h^2 / 8 * |chi''| over a cell of size h. ColourShift's smoothstep has
# |s''| <= 6 / T^2 for a shift over T radians; with colour amplitude A (largest
# face-to-flop channel change) |chi''| <= 6 A / T^2: 6.7 / rad^2 for solid-1-lobe
# (A = 0.4, T = 0.6), 22 / rad^2 for solid-3-lobe (A = 0.8 after normalisation,
# T = 0.4, the grazing tint adds little). The half-diff grid is 0.05 - 0.08 rad wide where
# the shift happens and 20000 random pairs leave ~0.06 rad between scattered points,
# so the worst case is 0.002 - 0.007; the RMS is below that. 0.01 leaves room for the
# regularisation of the compact fit and for the nearest-point fringe of the hull.
SMOOTH_RMS = 0.01
SMOOTH_COLOURS = ("solid-1-lobe", "solid-3-lobe")

BUILDERS = {"half-diff": HalfDiffTable.fit, "scattered": ScatteredTable.build}


def dense_pairs(count: int = 20000, seed: int = 0):
    rng = np.random.default_rng(seed)
    return uniform_cap_directions(rng, count, max_theta_rad=CAP), uniform_cap_directions(rng, count, max_theta_rad=CAP)


def shift_chi(name: str, wi, wo) -> np.ndarray:
    return PRESETS[name].colour(*half_diff(wi, wo))


def phi_d_chi(wi, wo, amplitude: float = 1.0) -> np.ndarray:
    """solid-1-lobe's colour shift, redder towards phi_d = 0 and bluer towards 90 degrees; channel mean 1.

    phi_d is undefined where theta_h = 0 or theta_d = 0, so the phi_d term fades there
    (sin^2 theta_h sin^2 theta_d): a smooth chi that no (theta_h, theta_d) table holds.
    """
    theta_h, theta_d, phi_d = np.moveaxis(rusinkiewicz(wi, wo), -1, 0)
    weight = amplitude * np.sin(theta_h) ** 2 * np.sin(theta_d) ** 2 * np.cos(2 * phi_d)
    chi = shift_chi("solid-1-lobe", wi, wo) * (1.0 + weight[..., None] * np.array([1.0, 0.0, -1.0]))
    return chi / chi.mean(axis=-1, keepdims=True)


def rms(a, b) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


@pytest.mark.parametrize("kind", sorted(BUILDERS))
class TestBothTables:
    """Behaviour every colour table shares (one suite, run for each ``kind``)."""

    @pytest.mark.parametrize("name", SMOOTH_COLOURS)
    def test_reproduces_a_smooth_chi_at_held_out_pairs(self, kind, name):
        wi, wo = dense_pairs()
        table = BUILDERS[kind](wi, wo, shift_chi(name, wi, wo))
        hwi, hwo = held_out_pairs(5000)
        assert rms(table(hwi, hwo), shift_chi(name, hwi, hwo)) < SMOOTH_RMS

    def test_constant_chi(self, kind):
        wi, wo = dense_pairs(3000)
        chi = np.broadcast_to([0.8, 1.0, 1.2], (3000, 3))
        hwi, hwo = held_out_pairs(2000)
        error = BUILDERS[kind](wi, wo, chi)(hwi, hwo) - chi[0]
        if kind == "scattered":  # averages and interpolates the measured values: exact
            assert np.abs(error).max() < 1e-12
        else:
            # The compact fit's ridge pulls nodes with almost no samples towards chi = 1:
            # the grid is finest at theta_h = 0 (nodes 0.17 and 0.68 degrees), where one
            # random pair in 3000 falls, so chi is 2% greyer there; elsewhere exact.
            assert np.sqrt(np.mean(error**2)) < 1e-3
            assert np.abs(error).max() < 0.03

    @given(seed=st.integers(0, 2**32 - 1), count=st.integers(1, 80), spread=st.floats(0.0, 0.9))
    def test_channel_mean_is_one(self, kind, seed, count, spread):
        rng = np.random.default_rng(seed)
        wi, wo = (uniform_cap_directions(rng, count, max_theta_rad=1.4) for _ in range(2))
        chi = rng.uniform(1 - spread, 1 + spread, (count, 3)) + 1e-3
        chi = chi / chi.mean(axis=-1, keepdims=True)
        table = BUILDERS[kind](wi, wo, chi)
        np.testing.assert_allclose(table.values.mean(axis=-1), 1.0, atol=MEAN_ATOL)
        qi, qo = (uniform_cap_directions(rng, 64, max_theta_rad=1.5) for _ in range(2))
        out = table(qi, qo)
        assert out.shape == (64, 3) and np.isfinite(out).all()
        np.testing.assert_allclose(out.mean(axis=-1), 1.0, atol=MEAN_ATOL)

    def test_broadcasts_over_leading_axes(self, kind):
        wi, wo = dense_pairs(2000, seed=1)
        table = BUILDERS[kind](wi, wo, shift_chi("solid-3-lobe", wi, wo))
        qi, qo = held_out_pairs(60, seed=7)
        flat = table(qi, qo)
        np.testing.assert_array_equal(table(qi.reshape(3, 4, 5, 3), qo.reshape(3, 4, 5, 3)), flat.reshape(3, 4, 5, 3))
        np.testing.assert_array_equal(table(qi[0], qo[0]), flat[0])  # a single pair: (3,)
        # Different shapes broadcast against each other: 6 lights x 10 cameras.
        grid = table(qi[:6, None, :], qo[None, :10, :])
        assert grid.shape == (6, 10, 3)
        full_i, full_o = np.broadcast_arrays(qi[:6, None, :], qo[None, :10, :])
        np.testing.assert_allclose(grid, table(full_i.reshape(-1, 3), full_o.reshape(-1, 3)).reshape(6, 10, 3),
                                   rtol=1e-12)

    def test_non_finite_directions_give_nan_for_that_pair_only(self, kind):
        wi, wo = dense_pairs(2000, seed=2)
        table = BUILDERS[kind](wi, wo, shift_chi("solid-1-lobe", wi, wo))
        qi, qo = held_out_pairs(5, seed=3)
        good = table(qi, qo)
        qi[1] = np.nan
        qo[3, 0] = np.inf
        with np.errstate(invalid="ignore"):
            out = table(qi, qo)
        assert np.isnan(out[[1, 3]]).all()
        np.testing.assert_array_equal(out[[0, 2, 4]], good[[0, 2, 4]])

    def test_json_round_trip_is_exact(self, kind):
        wi, wo = dense_pairs(3000, seed=4)
        table = BUILDERS[kind](wi, wo, shift_chi("solid-3-lobe", wi, wo))
        data = json.loads(json.dumps(table.to_json()))
        assert data["kind"] == table.kind
        for again in (type(table).from_json(data), colour_table.from_json(data)):
            assert type(again) is type(table) and again.kind == table.kind
            np.testing.assert_array_equal(again.values, table.values)
            qi, qo = held_out_pairs(500, seed=5)
            np.testing.assert_array_equal(again(qi, qo), table(qi, qo))


def test_from_json_refuses_an_unknown_kind():
    with pytest.raises(ValueError, match="valid kinds: half-diff, scattered"):
        colour_table.from_json({"kind": "spline"})


class TestScatteredTable:
    def test_outside_the_hull_is_the_nearest_measured_point(self):
        # Measured up to 40 degrees from the normal; asked at up to 85.
        rng = np.random.default_rng(6)
        wi, wo = (uniform_cap_directions(rng, 3000, max_theta_rad=np.deg2rad(40)) for _ in range(2))
        table = ScatteredTable.build(wi, wo, shift_chi("solid-3-lobe", wi, wo))
        qi, qo = (uniform_cap_directions(rng, 500, max_theta_rad=np.deg2rad(85)) for _ in range(2))
        coords = rusinkiewicz(qi, qo)
        outside = table._triangulation.find_simplex(coords) < 0
        assert outside.sum() > 50
        out = table(qi, qo)
        assert np.isfinite(out).all()
        nearest = np.argmin(np.linalg.norm(coords[outside][:, None] - table.points[None], axis=-1), axis=1)
        np.testing.assert_allclose(out[outside], table.values[nearest], rtol=1e-12)

    def test_voxels_average_close_measurements(self):
        wi, wo = dense_pairs(5000, seed=8)
        chi = shift_chi("solid-1-lobe", wi, wo)
        coarse = ScatteredTable.build(wi, wo, chi, voxel_deg=8.0)
        fine = ScatteredTable.build(wi, wo, chi, voxel_deg=0.5)
        assert len(coarse.points) < len(fine.points) <= 5000
        keys = np.floor(rusinkiewicz(wi, wo) / np.deg2rad(8.0))
        assert len(coarse.points) == len(np.unique(keys, axis=0))

    def test_points_on_a_plane_are_evaluated(self):
        """Regression: a table whose points have no 3D hull evaluates (nearest point) instead of raising.

        In-plane measurements (a gonioreflectometer's plane of incidence) all have
        phi_d = 0. Delaunay raised QhullError on such points, so the table, and
        ``choose``, which builds one, failed for such data.
        """
        rng = np.random.default_rng(9)
        points = np.column_stack([rng.uniform(0, 1.2, (40, 2)), np.zeros(40)])  # exactly planar
        values = rng.uniform(0.5, 1.5, (40, 3))
        table = ScatteredTable(points, values / values.mean(axis=-1, keepdims=True))
        qi, qo = held_out_pairs(500, seed=12)
        out = table(qi, qo)
        nearest = np.argmin(np.linalg.norm(rusinkiewicz(qi, qo)[:, None] - points[None], axis=-1), axis=1)
        np.testing.assert_allclose(out, table.values[nearest], rtol=1e-12)

    @pytest.mark.parametrize("geometry", ["in-plane", "retro-reflection"])
    def test_degenerate_measurements_can_be_chosen_from(self, geometry):
        """In-plane (phi_d = 0) or retro-reflection (theta_d = 0) pairs only: both tables build and evaluate."""
        rng = np.random.default_rng(9)
        theta_i, theta_o = rng.uniform(0, 1.2, (2, 300))
        phi = rng.uniform(0, 2 * np.pi, 300)

        def direction(theta, azimuth):
            return np.stack([np.sin(theta) * np.cos(azimuth), np.sin(theta) * np.sin(azimuth), np.cos(theta)], -1)

        if geometry == "in-plane":
            wi, wo = direction(theta_i, phi), direction(theta_o, phi + np.pi)
        else:
            wi = wo = direction(theta_i, phi)
        chi = shift_chi("solid-3-lobe", wi, wo)
        choice = choose(wi, wo, chi * 0.3, holdout=np.arange(300) % 5 == 0)
        assert np.isfinite(list(choice.errors.values())).all()
        assert choice.errors["half-diff"] < SMOOTH_RMS  # chi depends on (theta_h, theta_d) only
        out = choice.table(wi, wo)
        assert np.isfinite(out).all()
        np.testing.assert_allclose(out.mean(axis=-1), 1.0, atol=MEAN_ATOL)


@pytest.fixture(scope="module")
def pairs():
    """Training pairs for ``choose``: directions, intensities (chi does not depend on I), a holdout mask."""
    wi, wo = dense_pairs(15000, seed=10)
    rng = np.random.default_rng(11)
    intensity = rng.uniform(0.05, 3.0, 15000)[:, None]
    holdout = rng.random(15000) < 0.2
    return wi, wo, intensity, holdout


class TestChoose:
    def test_keeps_the_compact_table_when_chi_depends_on_theta_h_theta_d_only(self, pairs):
        wi, wo, intensity, holdout = pairs
        choice = choose(wi, wo, shift_chi("solid-1-lobe", wi, wo) * intensity, holdout=holdout)
        assert choice.table.kind == "half-diff"
        assert set(choice.errors) == {"half-diff", "scattered"}
        assert choice.errors["half-diff"] < SMOOTH_RMS and choice.errors["scattered"] < SMOOTH_RMS
        assert "within tolerance" in choice.reason

    def test_picks_the_scattered_table_when_chi_depends_on_phi_d(self, pairs):
        wi, wo, intensity, holdout = pairs
        choice = choose(wi, wo, phi_d_chi(wi, wo) * intensity, holdout=holdout)
        assert choice.table.kind == "scattered"
        assert "off by more than the tolerance" in choice.reason
        # The phi_d term's RMS over the cap is ~0.03 per channel: the compact table,
        # blind to phi_d, keeps all of it; the scattered one interpolates it (as in the
        # smooth case, to a few thousandths).
        assert choice.errors["half-diff"] > 0.02
        assert choice.errors["scattered"] < 0.005
        hwi, hwo = held_out_pairs(3000)
        assert rms(choice.table(hwi, hwo), phi_d_chi(hwi, hwo)) < SMOOTH_RMS

    @pytest.mark.parametrize("kind", sorted(colour_table.COLOUR_TABLES))
    def test_an_explicit_preference_is_obeyed(self, pairs, kind):
        wi, wo, intensity, holdout = pairs
        n = 3000
        choice = choose(wi[:n], wo[:n], (phi_d_chi(wi, wo) * intensity)[:n], holdout=holdout[:n], prefer=kind)
        assert choice.table.kind == kind
        assert choice.reason == f"{kind} requested"

    def test_held_out_samples_stay_out_of_the_tables(self, pairs):
        wi, wo, intensity, holdout = pairs
        n = 2000
        rgb = shift_chi("solid-1-lobe", wi, wo)[:n] * intensity[:n]
        poisoned = rgb.copy()
        poisoned[holdout[:n]] = poisoned[holdout[:n]][:, ::-1]  # garbage colours, held out only
        a = choose(wi[:n], wo[:n], rgb, holdout=holdout[:n], prefer="half-diff").table
        b = choose(wi[:n], wo[:n], poisoned, holdout=holdout[:n], prefer="half-diff").table
        np.testing.assert_array_equal(a.values, b.values)

    def test_unknown_preference_lists_the_valid_ones(self, pairs):
        wi, wo, intensity, holdout = pairs
        with pytest.raises(ValueError, match="nope") as error:
            choose(wi[:10], wo[:10], intensity[:10] * np.ones(3), holdout=holdout[:10], prefer="nope")
        for valid in ("auto", "half-diff", "scattered"):
            assert valid in str(error.value)


class TestObservedChi:
    def test_chi_is_rgb_over_intensity(self):
        rgb = np.array([[0.2, 0.4, 0.6], [3.0, 3.0, 3.0], [1e-6, 2e-6, 3e-6]])
        chi, ok = observed_chi(rgb)
        assert ok.all()
        np.testing.assert_allclose(chi, rgb / rgb.mean(axis=-1, keepdims=True), rtol=1e-15)
        np.testing.assert_allclose(chi.mean(axis=-1), 1.0, atol=MEAN_ATOL)

    def test_drops_non_positive_and_non_finite_samples(self):
        rgb = np.array([
            [0.2, 0.4, 0.6],  # kept
            [0.0, 0.0, 0.0],  # I = 0
            [-0.1, -0.2, 0.1],  # I < 0
            [np.nan, 0.4, 0.6],
            [0.2, np.inf, 0.6],
            [-np.inf, 0.4, 0.6],
            [1.0, 1.0, 1.0],  # kept
        ])
        with np.errstate(invalid="ignore"):
            chi, ok = observed_chi(rgb)
        np.testing.assert_array_equal(ok, [True, False, False, False, False, False, True])
        assert np.isfinite(chi).all()  # dropped rows hold a harmless placeholder
        np.testing.assert_allclose(chi[ok].mean(axis=-1), 1.0, atol=MEAN_ATOL)

    @given(st.lists(st.tuples(*[st.floats(-10, 10) | st.sampled_from([np.nan, np.inf, -np.inf, 0.0])] * 3),
                    min_size=1, max_size=30))
    def test_kept_samples_always_have_mean_one(self, rows):
        rgb = np.array(rows, float)
        with np.errstate(invalid="ignore", over="ignore"):
            chi, ok = observed_chi(rgb)
            intensity = rgb.mean(axis=-1)
        np.testing.assert_array_equal(ok, np.isfinite(rgb).all(axis=-1) & (intensity > 0))
        assert np.isfinite(chi).all()
        np.testing.assert_allclose(chi[ok].mean(axis=-1), 1.0, rtol=1e-12)
