"""Recolouring on the colour triangle (carpaint.recolour): the affine map, its solve from control points, the way
into the gamut, tables of both kinds, and CIE Delta E 2000.

Reference values: Sharma, Wu and Dalal's (2005) 34 CIEDE2000 pairs (tests/data/sharma2005.json, four decimals
as published, pair 14 excluded with its reason); the map's own definition (three pairs recover a known matrix;
more pairs give the ordinary least-squares solution); the D65 white of linear sRGB at L* = 100.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from carpaint import colour_table, recolour
from carpaint.brdf import CookTorrance

DATA = Path(__file__).parents[1] / "data" / "sharma2005.json"
SHARMA_ATOL = 5e-5  # the published values are rounded to four decimals
ATOL = 1e-12
WARMER = np.array([[1.1, 0.05, -0.03], [-0.02, 0.95, 0.02]])


def _sharma() -> list[dict]:
    return json.loads(DATA.read_text())["pairs"]


def test_delta_e_2000_reproduces_sharmas_published_pairs():
    pairs = [p for p in _sharma() if "excluded" not in p]
    assert len(pairs) == 33
    got = recolour.delta_e_2000(np.array([p["lab1"] for p in pairs]), np.array([p["lab2"] for p in pairs]))
    np.testing.assert_allclose(got, [p["delta_e_2000"] for p in pairs], atol=SHARMA_ATOL)
    # symmetric, and zero for equal colours
    back = recolour.delta_e_2000(np.array([p["lab2"] for p in pairs]), np.array([p["lab1"] for p in pairs]))
    np.testing.assert_allclose(back, got, atol=1e-9)
    assert np.all(recolour.delta_e_2000(np.array([p["lab1"] for p in pairs]),
                                        np.array([p["lab1"] for p in pairs])) == 0)


def test_white_is_l_100_and_black_is_l_0():
    lab = recolour.linear_srgb_to_lab(np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [0.5, 0.5, 0.5]]))
    # within 0.01: sRGB's matrix is rounded from its primaries, its white point (x, y) to four decimals
    np.testing.assert_allclose(lab[:2], [[100, 0, 0], [0, 0, 0]], atol=0.01)
    np.testing.assert_allclose(lab[2, 1:], 0, atol=0.01)  # grey is neutral
    assert 75 < lab[2, 0] < 77  # L* of Y = 0.5 is 76.07


def test_chromaticity_round_trips_with_the_intensity():
    chi = np.array([[1.2, 1.0, 0.8], [0.3, 2.0, 0.7]])
    rg = recolour.chromaticity(chi)
    np.testing.assert_allclose(rg, [[0.4, 1 / 3], [0.1, 2 / 3]], atol=ATOL)
    np.testing.assert_allclose(recolour.from_chromaticity(rg, chi.mean(-1)), chi, atol=ATOL)


def test_three_pairs_recover_the_map_exactly():
    source = np.array([[0.3, 0.3], [0.5, 0.2], [0.2, 0.6]])
    target = recolour.apply_affine(WARMER, source)
    fit = recolour.solve_affine(source, target)
    assert fit.success and fit.pairs == 3 and fit.residual_rms < 1e-12
    np.testing.assert_allclose(fit.matrix, WARMER, atol=1e-12)


def test_more_pairs_are_the_least_squares_solution():
    rng = np.random.default_rng(5)
    source = rng.uniform(0.1, 0.5, size=(12, 2))
    target = recolour.apply_affine(WARMER, source) + rng.normal(scale=0.01, size=(12, 2))
    fit = recolour.solve_affine(source, target)
    design = np.column_stack([source, np.ones(12)])
    reference = np.linalg.lstsq(design, target, rcond=None)[0].T  # the unnormalised normal equations' answer
    assert fit.success and fit.pairs == 12
    np.testing.assert_allclose(fit.matrix, reference, atol=1e-10)
    assert 0.003 < fit.residual_rms < 0.02


@pytest.mark.parametrize(("source", "says"), [([[0.3, 0.3], [0.4, 0.4], [0.5, 0.5]], "one line"),
                                              ([[0.3, 0.3], [0.3, 0.3], [0.3, 0.3], [0.3, 0.3]], "one line"),
                                              ([[0.3, 0.3], [0.4, 0.2]], "at least 3")])
def test_too_few_or_collinear_points_are_a_failed_solve(source, says):
    fit = recolour.solve_affine(source, source)
    assert not fit.success and says in fit.message
    np.testing.assert_array_equal(fit.matrix, recolour.IDENTITY)


def test_bad_input_is_a_value_error_naming_it():
    with pytest.raises(ValueError, match="both be"):
        recolour.solve_affine(np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        recolour.solve_affine([[np.nan, 0], [0, 1], [1, 0]], [[0, 0], [0, 1], [1, 0]])
    with pytest.raises(ValueError, match="2 x 3"):
        recolour.apply_affine(np.eye(3), [0.3, 0.3])
    with pytest.raises(ValueError, match="finite"):
        recolour.apply_affine([[1, 0, np.inf], [0, 1, 0]], [0.3, 0.3])
    with pytest.raises(ValueError, match="chi"):
        recolour.recolour_chi([[1.0, np.nan, 1.0]], WARMER)
    with pytest.raises(ValueError, match="chi"):
        recolour.recolour_chi([[0.0, 0.0, 0.0]], WARMER)


def test_into_gamut_keeps_inside_points_and_moves_outside_ones_to_the_edge_towards_white():
    rg = np.array([[0.2, 0.2], [0.9, 0.3], [-0.2, 0.5], [0.5, -0.5], [1 / 3, 1 / 3], [0.0, 1.0]])
    moved, outside = recolour.into_gamut(rg)
    np.testing.assert_array_equal(outside, [False, True, True, True, False, False])
    np.testing.assert_array_equal(moved[~outside], rg[~outside])
    rgb = np.concatenate([moved, 1 - moved.sum(-1, keepdims=True)], -1)
    np.testing.assert_allclose(rgb[outside].min(-1), 0.0, atol=1e-15)  # on the triangle's edge
    # on the segment from white to the original point: the same direction, a shorter length
    before, after = rg[outside] - recolour.WHITE_RG, moved[outside] - recolour.WHITE_RG
    np.testing.assert_allclose(before[:, 0] * after[:, 1] - before[:, 1] * after[:, 0], 0, atol=1e-15)
    assert np.all(np.sum(before * after, -1) > 0) and np.all(np.linalg.norm(after, axis=-1)
                                                              < np.linalg.norm(before, axis=-1))
    nan, flagged = recolour.into_gamut(np.array([np.nan, 0.2]))
    assert np.isnan(nan[0]) and nan[1] == 0.2 and not flagged  # left as it is, not moved


def test_recolouring_keeps_the_intensity_and_counts_entries_brought_into_gamut():
    chi = np.array([[1.2, 1.0, 0.8], [1.0, 1.0, 1.0], [2.4, 0.3, 0.3], [0.6, 0.6, 0.6]])
    same = recolour.recolour_chi(chi, recolour.IDENTITY)
    assert same.out_of_gamut == 0
    np.testing.assert_allclose(same.chi, chi, atol=ATOL)
    pushed = recolour.recolour_chi(chi, [[1.0, 0.0, 0.25], [0.0, 1.0, 0.0]])  # r + 0.25: the red entry leaves
    assert pushed.out_of_gamut == 1
    np.testing.assert_allclose(pushed.chi.mean(-1), chi.mean(-1), atol=ATOL)
    assert np.all(pushed.chi >= 0)
    np.testing.assert_allclose(recolour.chromaticity(pushed.chi[:2]), recolour.chromaticity(chi[:2]) + [0.25, 0],
                               atol=ATOL)


def test_any_shape_broadcasts():
    rng = np.random.default_rng(2)
    chi = rng.uniform(0.2, 2.0, size=(4, 5, 3))
    done = recolour.recolour_chi(chi, WARMER)
    assert done.chi.shape == (4, 5, 3)
    flat = recolour.recolour_chi(chi.reshape(-1, 3), WARMER)
    np.testing.assert_array_equal(done.chi.reshape(-1, 3), flat.chi)
    assert done.out_of_gamut == flat.out_of_gamut


def _directions(n: int = 300, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(2, n, 3))
    v[..., 2] = np.abs(v[..., 2]) + 0.05
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    return v[0], v[1]


@pytest.mark.parametrize("kind", ["half-diff", "scattered"])
def test_a_table_of_either_kind_is_recoloured_entry_by_entry(kind):
    wi, wo = _directions()
    theta = np.arccos(((wi + wo) / np.linalg.norm(wi + wo, axis=-1, keepdims=True))[:, 2])
    chi = colour_table.observed_chi(np.stack([1.3 - 0.4 * theta, np.ones_like(theta), 0.7 + 0.4 * theta], 1))[0]
    table = (colour_table.HalfDiffTable.fit(wi, wo, chi, shape=(6, 4)) if kind == "half-diff"
             else colour_table.ScatteredTable.build(wi, wo, chi, voxel_deg=10.0))
    done = recolour.recolour_table(table, WARMER)
    assert done.table.kind == kind and done.out_of_gamut == 0
    np.testing.assert_allclose(done.table.values, recolour.recolour_chi(table.values, WARMER).chi)
    loaded = colour_table.from_json(done.table.to_json())
    np.testing.assert_allclose(loaded(wi[:20], wo[:20]), done.table(wi[:20], wo[:20]))
    np.testing.assert_array_equal(table.values, colour_table.from_json(table.to_json()).values)  # not changed
    with pytest.raises(TypeError):
        recolour.recolour_table({"kind": kind}, WARMER)


def test_delta_e_at_the_instrument_angles():
    brdf = CookTorrance(kd=0.08, lobes=((0.3, 0.25, 0.05), (0.6, 0.05, 0.04)))
    base = colour_table.HalfDiffTable(np.array([0.0, 0.5, np.pi / 2]), np.array([0.0, np.pi / 2]),
                                      np.array([[[1.3, 1.0, 0.7]] * 2, [[1.1, 1.0, 0.9]] * 2, [[0.9, 1.0, 1.1]] * 2]))
    edited = recolour.recolour_table(base, WARMER).table

    def model(table):
        return lambda wi, wo: table(wi, wo) * brdf(wi, wo)[..., None]

    assert np.all(recolour.delta_e_at_angles(model(base), model(base)) == 0)
    delta = recolour.delta_e_at_angles(model(base), model(edited))
    assert delta.shape == (3,) and np.all(delta > 0.5) and np.all(delta < 30)


unit_chi = hnp.arrays(float, (6, 3), elements=st.floats(0.0, 3.0)).filter(lambda c: np.all(c.sum(-1) > 0.01))
matrices = hnp.arrays(float, (2, 3), elements=st.floats(-3.0, 3.0))


@given(unit_chi, matrices)
def test_every_recoloured_entry_is_in_the_triangle_with_its_intensity(chi, matrix):
    done = recolour.recolour_chi(chi, matrix)
    assert np.all(done.chi >= 0)
    np.testing.assert_allclose(done.chi.mean(-1), chi.mean(-1), rtol=1e-12, atol=1e-12)
    assert 0 <= done.out_of_gamut <= len(chi)


@given(hnp.arrays(float, (3, 2), elements=st.floats(0.0, 1.0)), matrices)
def test_three_points_not_on_a_line_give_back_any_map(source, matrix):
    (ax, ay), (bx, by) = source[1] - source[0], source[2] - source[0]
    area = abs(ax * by - ay * bx)
    if area < 1e-3:  # near a line: the solve is ill-conditioned (or refused), not the property under test
        return
    fit = recolour.solve_affine(source, recolour.apply_affine(matrix, source))
    assert fit.success
    np.testing.assert_allclose(fit.matrix, matrix, atol=1e-8)
