"""MIP levels and random-patch tiling: box averages, no period at the tile or patch period, footprints."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from carpaint import flake_btf, synth, tiling
from carpaint.virtual_paint import preset


@pytest.fixture(scope="module")
def sparkle(tmp_path_factory):
    """One image of a virtual paint's difference BTF: 64 x 64 texels of sparkle."""
    btf = flake_btf.virtual_difference(preset("silver-metallic"), tmp_path_factory.mktemp("t") / "b.zarr",
                                       geometry=synth.dome(5), side=64, seed=2)
    return btf.read_view(0)[2]


def test_mip_levels_are_box_averages():
    rng = np.random.default_rng(0)
    texture = rng.normal(size=(16, 16, 3))
    levels = tiling.mip_levels(texture)
    assert [lv.shape[0] for lv in levels] == [16, 8, 4, 2, 1]
    np.testing.assert_allclose(levels[1][2, 3], texture[4:6, 6:8].mean(axis=(0, 1)))
    np.testing.assert_allclose(levels[-1][0, 0], texture.mean(axis=(0, 1)))


def test_mip_levels_of_odd_and_flat_textures():
    levels = tiling.mip_levels(np.arange(5 * 3, dtype=float).reshape(5, 3))
    assert [lv.shape for lv in levels] == [(5, 3), (2, 1), (1, 1)]
    with pytest.raises(ValueError, match="texture must be"):
        tiling.mip_levels(np.zeros(4))


def test_the_tiled_surface_has_no_peak_at_the_patch_or_tile_period(sparkle):
    shape = (512, 512)
    tiled = tiling.RandomTiling(64, 16, seed=1).tile_surface(sparkle, shape)
    periodic = tiling.periodic_surface(sparkle, shape)
    corr_tiled = tiling.autocorrelation(tiled)
    corr_periodic = tiling.autocorrelation(periodic)
    for lag in [(64, 0), (0, 64), (64, 64), (128, 0)]:
        assert corr_periodic[lag] > 0.99  # the naive repetition: a peak at every period
    # Random patches: every lag away from 0 is at the noise level of a 512 x 512 estimate.
    off_zero = np.abs(corr_tiled).copy()
    off_zero[0, 0] = 0
    noise = 5.0 / 512
    assert off_zero.max() < max(noise, 3 * np.abs(tiling.autocorrelation(sparkle))[1:, 1:].max()), off_zero.max()
    for lag in [(64, 0), (0, 64), (16, 0), (0, 16), (32, 32)]:
        assert abs(corr_tiled[lag]) < noise


def test_tiles_copy_whole_patches():
    tiles = tiling.RandomTiling(32, 8, seed=4)
    rows, cols = np.meshgrid(np.arange(8, 16), np.arange(-8, 0), indexing="ij")  # one tile, negative columns too
    src_row, src_col = tiles.source(rows, cols)
    assert np.ptp(src_row - rows) == 0 and np.ptp(src_col - cols) == 0  # one rigid copy
    assert src_row.min() >= 0 and src_row.max() < 32 and src_col.min() >= 0 and src_col.max() < 32


@given(st.integers(-10_000, 10_000), st.integers(-10_000, 10_000), st.integers(0, 5))
def test_sources_lie_in_the_level(row, col, level):
    tiles = tiling.RandomTiling(128, 16, seed=7)
    src_row, src_col = tiles.source(np.array([row]), np.array([col]), level)
    assert 0 <= src_row[0] < 128 >> level and 0 <= src_col[0] < 128 >> level


def test_coarse_levels_of_the_tiling_follow_the_fine_ones():
    """Level l of a tiled surface is (within the tile) the box average of level 0 of the same tiles."""
    rng = np.random.default_rng(3)
    texture = rng.normal(size=(64, 64))
    tiles = tiling.RandomTiling(64, 16, seed=2)
    fine = tiles.tile_surface(texture, (64, 64))
    levels = tiling.mip_levels(texture)
    rows, cols = np.meshgrid(np.arange(32), np.arange(32), indexing="ij")
    src = tiles.source(rows, cols, 1)
    # Tile offsets are arbitrary integers, so a level-1 texel is the MIP texel containing
    # its level-0 source: aligned offsets give the exact box average, others a neighbour.
    assert np.corrcoef(levels[1][src].ravel(), tiling.mip_levels(fine)[1].ravel())[0, 1] > 0.4


def test_footprint_levels():
    level, beyond = tiling.level_for_footprint(np.array([0.5, 1.0, 4.0, 100.0, 128.0, 1e4]), 8)
    np.testing.assert_allclose(level[:3], [0.0, 0.0, 2.0])
    assert beyond.tolist() == [False, False, False, False, True, True]


def test_bad_tile_is_refused():
    with pytest.raises(ValueError, match="tile must be in 1..side"):
        tiling.RandomTiling(16, 32)
