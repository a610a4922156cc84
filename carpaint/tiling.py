"""MIP levels and random-patch tiling of the flake BTF's spatial domain (DESIGN.md eq. 8).

The measured flake patch is small (128 x 128 texels, about 13 mm); a car body is large.
Two operations make the patch cover any surface at any distance:

* :func:`mip_levels` - box-prefiltered MIP levels [Williams1983]: level l+1 is the mean
  of 2 x 2 texels of level l, down to one texel (the patch's mean). The difference BTF
  and its compressed spatial factors are linear in the texels, so the levels of the
  factors are the factors of the levels: MIP-mapping the compressed model is exact.
* :class:`RandomTiling` - the surface is cut into tiles of ``tile`` x ``tile`` texels
  (about 16), and each tile copies a patch of the measurement at a random offset drawn
  from a hash of the tile's index, so no two neighbouring tiles repeat and the surface
  has no period [Efros2001] (without their seam optimisation: flakes are uncorrelated
  beyond a texel, so a seam between two random patches is invisible). At level l a tile
  is ``tile / 2^l`` texels; from the level where a tile is one texel, every level-l texel
  takes the level-l texel of its own tile's source, a statistically equal sample.

:func:`level_for_footprint` picks the level whose texel matches a pixel's footprint
on the surface, and says when the footprint covers the whole patch or more: then the
flake term is replaced by its average (``docs/rendering.md``).

Domain: texel coordinates are integers (surface texels, unbounded, may be negative).

References
----------
[Williams1983] L. Williams, "Pyramidal Parametrics", SIGGRAPH 1983.
[Efros2001] A. Efros, W. Freeman, "Image Quilting for Texture Synthesis and Transfer",
    SIGGRAPH 2001.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_TILE = 16
_HASH_PRIMES = (np.uint64(0x9E3779B185EBCA87), np.uint64(0xC2B2AE3D27D4EB4F), np.uint64(0x165667B19E3779F9))


def mip_levels(texture: np.ndarray) -> list[np.ndarray]:
    """Box-filtered MIP levels of ``texture`` (H, W, ...): [level 0 = texture, ..., 1 x 1].

    An odd side drops its last row or column before averaging (a square power-of-two
    patch, the default, loses nothing).
    """
    texture = np.asarray(texture)
    if texture.ndim < 2 or min(texture.shape[:2]) < 1:
        raise ValueError(f"texture must be (H, W, ...) with H, W >= 1, got shape {texture.shape}")
    levels = [texture]
    while max(levels[-1].shape[:2]) > 1:
        t = levels[-1]
        h, w = max(t.shape[0] // 2, 1), max(t.shape[1] // 2, 1)
        fy, fx = (2 if t.shape[0] > 1 else 1), (2 if t.shape[1] > 1 else 1)
        t = t[:h * fy, :w * fx]
        levels.append(t.reshape((h, fy, w, fx) + t.shape[2:]).mean(axis=(1, 3), dtype=np.float64)
                      .astype(texture.dtype))
    return levels


def level_for_footprint(footprint_texels: np.ndarray, levels: int) -> tuple[np.ndarray, np.ndarray]:
    """MIP level (float, for blending) of a footprint of ``footprint_texels`` level-0 texels across.

    Returns (level, beyond): level = log2(footprint) clipped to [0, levels - 1]; ``beyond``
    marks footprints at least as wide as the whole patch (the top level), where the
    flake term is replaced by its average.
    """
    footprint = np.maximum(np.asarray(footprint_texels, float), 1.0)
    level = np.log2(footprint)
    return np.clip(level, 0.0, levels - 1), level >= levels - 1


def _hash(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """A 64-bit integer hash of (a, b, seed), vectorised (splitmix-style mixing)."""
    with np.errstate(over="ignore"):
        x = (a.astype(np.int64).astype(np.uint64) * _HASH_PRIMES[0]) ^ (
            b.astype(np.int64).astype(np.uint64) * _HASH_PRIMES[1]) ^ (np.uint64(seed) * _HASH_PRIMES[2])
        x ^= x >> np.uint64(31)
        x *= np.uint64(0xBF58476D1CE4E5B9)
        x ^= x >> np.uint64(27)
        x *= np.uint64(0x94D049BB133111EB)
        x ^= x >> np.uint64(31)
    return x


@dataclass(frozen=True)
class RandomTiling:
    """Surface texels to source texels of a ``side`` x ``side`` patch by random ``tile`` patches.

    Parameters
    ----------
    side : the measured patch's side in texels.
    tile : a tile's side in texels (about 16; at most ``side``).
    seed : selects the random offsets; equal seeds give equal surfaces.
    """

    side: int
    tile: int = DEFAULT_TILE
    seed: int = 0

    def __post_init__(self):
        if not 1 <= self.tile <= self.side:
            raise ValueError(f"tile must be in 1..side ({self.side}), got {self.tile}")

    def offsets(self, tile_row: np.ndarray, tile_col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Source offset (row, col) of each tile, uniform over the patch positions that fit."""
        span = np.uint64(self.side - self.tile + 1)
        h = _hash(np.asarray(tile_row), np.asarray(tile_col), self.seed)
        return (h % span).astype(np.int64), ((h >> np.uint64(32)) % span).astype(np.int64)

    def source(self, row: np.ndarray, col: np.ndarray, level: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Source texel (row, col) at MIP ``level`` (an int or an array) for surface texels (row, col) of that level."""
        level = np.asarray(level, np.int64)
        scale = np.left_shift(np.int64(1), level)
        row0 = np.asarray(row, np.int64) * scale  # the first level-0 texel of the level-l texel
        col0 = np.asarray(col, np.int64) * scale
        tile_row, tile_col = np.floor_divide(row0, self.tile), np.floor_divide(col0, self.tile)
        off_row, off_col = self.offsets(tile_row, tile_col)
        src_row = off_row + (row0 - tile_row * self.tile)
        src_col = off_col + (col0 - tile_col * self.tile)
        limit = np.maximum(np.right_shift(self.side, level), 1) - 1
        return np.minimum(src_row >> level, limit), np.minimum(src_col >> level, limit)

    def tile_surface(self, texture: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """A surface of ``shape`` (rows, cols) texels tiled from ``texture`` (side, side, ...)."""
        rows, cols = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        src_row, src_col = self.source(rows, cols)
        return np.asarray(texture)[src_row, src_col]


def periodic_surface(texture: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """The naive alternative: the patch repeated with its own period (for comparison)."""
    texture = np.asarray(texture)
    rows = np.arange(shape[0]) % texture.shape[0]
    cols = np.arange(shape[1]) % texture.shape[1]
    return texture[rows[:, None], cols[None, :]]


def autocorrelation(surface: np.ndarray) -> np.ndarray:
    """Normalised circular autocorrelation of a 2D surface (1 at lag 0), by FFT.

    Multichannel surfaces (H, W, C) are averaged over channels after normalising each.
    """
    s = np.asarray(surface, float)
    if s.ndim == 2:
        s = s[..., None]
    s = s - s.mean(axis=(0, 1))
    spectrum = np.fft.rfft2(s, axes=(0, 1))
    corr = np.fft.irfft2(np.abs(spectrum) ** 2, s=s.shape[:2], axes=(0, 1))
    corr = corr / np.where(corr[0, 0] > 0, corr[0, 0], 1.0)
    return corr.mean(axis=-1)
