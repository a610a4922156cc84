"""Flake terms for rendering: the compressed difference BTF, and the virtual paint's truth.

A flake term is called as ``term(wi, wo, where)`` with local directions (N, 3) and a
:class:`FlakeQuery` (surface texel, MIP level, a uniform number for the level choice),
and returns dB in 1/sr, (N, 3).

:class:`CompressedFlakes` evaluates the compressed model (:mod:`carpaint.compress`) at
any direction pair. The BTF is measured at a few hundred views and lights; in between it
interpolates linearly: the three measured views around wo and the three measured lights
around wi, with barycentric weights on the directions' projection onto the disc
(a Delaunay triangulation of the dome's positions, nearest outside it), looked up in a
precomputed grid (:class:`DirectionTable`). The spatial factor is read at the tiled
source texel (:class:`carpaint.tiling.RandomTiling`) of the MIP level chosen by the
footprint; a fractional level picks one of its two neighbours at random with the
fraction's probability (stochastic trilinear filtering: unbiased over samples). Where the
footprint reaches ``average_from_level`` the term is its spatial average: 0, since
f_hom is the fitted average (``docs/rendering.md``, "model no more than the scene needs"),
and nothing is evaluated there.

:class:`VirtualFlakes` is the virtual paint's own flake reflection at the tiled texel,
unfiltered (its ground truth; the pixel's samples average over the footprint).

References
----------
[Rump2008] M. Rump et al., CGF 27(2), 2008 (interpolation of the measured directions).
[Williams1983] L. Williams, SIGGRAPH 1983 (MIP-mapping).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import spatial

from carpaint import tiling
from carpaint.compress import CompressedBTF

GRID = 256


@dataclass(frozen=True)
class FlakeQuery:
    """Per shading point: surface texel (row, col) at level 0, MIP level (float), a uniform number."""

    row: np.ndarray
    col: np.ndarray
    level: np.ndarray
    u: np.ndarray

    def subset(self, mask: np.ndarray) -> FlakeQuery:
        return FlakeQuery(self.row[mask], self.col[mask], self.level[mask], self.u[mask])


class DirectionTable:
    """Barycentric interpolation over measured directions (K, 3), tabulated on the unit disc.

    ``lookup(w)`` returns (indices (N, 3), weights (N, 3)) of the three measured directions
    around w, by the projection (x, y) of the unit vector; outside their hull the nearest
    measured direction gets weight 1.
    """

    def __init__(self, directions: np.ndarray, *, grid: int = GRID):
        directions = np.asarray(directions, float)
        self.grid = grid
        centres = (np.arange(grid) + 0.5) / grid * 2 - 1
        gx, gy = np.meshgrid(centres, centres, indexing="ij")
        points = np.stack([gx.ravel(), gy.ravel()], -1)
        index = np.zeros((len(points), 3), np.int32)
        weight = np.zeros((len(points), 3), np.float32)
        xy = directions[:, :2]
        nearest = spatial.cKDTree(xy).query(points)[1]
        index[:] = nearest[:, None]
        weight[:, 0] = 1.0
        if len(directions) >= 3:
            try:
                tri = spatial.Delaunay(xy)
            except spatial.QhullError:
                tri = None
            if tri is not None:
                simplex = tri.find_simplex(points)
                inside = simplex >= 0
                transform = tri.transform[simplex[inside]]
                b = np.einsum("nij,nj->ni", transform[:, :2], points[inside] - transform[:, 2])
                index[inside] = tri.simplices[simplex[inside]]
                weight[inside] = np.concatenate([b, 1 - b.sum(axis=1, keepdims=True)], axis=1)
        self.index = index.reshape(grid, grid, 3)
        self.weight = np.clip(weight, 0, 1).reshape(grid, grid, 3)

    def lookup(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cell = np.clip(((np.asarray(w)[..., :2] + 1) / 2 * self.grid).astype(int), 0, self.grid - 1)
        return self.index[cell[..., 0], cell[..., 1]], self.weight[cell[..., 0], cell[..., 1]]


class CompressedFlakes:
    """dB from a compressed model, tiled and MIP-mapped (module docstring).

    Parameters
    ----------
    model : the compressed BTF.
    view_dirs, light_dirs : the measured views' and lights' directions (the flake BTF's).
    texel_m : the flake patch's texel size in metres (surface coordinates to texels).
    tile : tiling tile side in texels; ``seed`` its random offsets.
    average_from_level : MIP level from which the term is its average (None: the top level).
    """

    def __init__(self, model: CompressedBTF, view_dirs: np.ndarray, light_dirs: np.ndarray, *, texel_m: float,
                 tile: int = tiling.DEFAULT_TILE, seed: int = 0, average_from_level: float | None = None):
        views, lights, height, width, _ = model.shape
        if height != width:
            raise ValueError(f"the flake patch must be square, got {height}x{width}")
        self.texel_m = float(texel_m)
        self.tiling = tiling.RandomTiling(height, min(tile, height), seed)
        self.views = DirectionTable(view_dirs)
        self.lights = DirectionTable(light_dirs)
        self.group_of = model.group_of
        k_max = max(s.shape[-1] for s in model.spatial)
        self.k = k_max
        # Zero-padded to a common k: the spatial factors of every group and level in one
        # array per level, the angular ones in one array (float16 halves the memory).
        per_group = [tiling.mip_levels(np.pad(s, ((0, 0), (0, 0), (0, 0), (0, k_max - s.shape[-1]))))
                     for s in model.spatial]
        self.levels = [np.stack([g[level] for g in per_group]).astype(np.float16)
                       for level in range(len(per_group[0]))]
        self.angular = np.stack([np.pad(a, ((0, 0), (0, 0), (0, k_max - a.shape[-1]))) for a in model.angular]
                                ).astype(np.float16)
        top = len(self.levels) - 1
        self.average_from_level = top if average_from_level is None else min(float(average_from_level), top)

    @property
    def level_count(self) -> int:
        return len(self.levels)

    def __call__(self, wi: np.ndarray, wo: np.ndarray, where: FlakeQuery) -> np.ndarray:
        out = np.zeros(wi.shape[:-1] + (3,))
        active = where.level < self.average_from_level
        if not active.any():
            return out
        q = where.subset(active)
        level = np.floor(q.level).astype(int)
        level = np.minimum(level + (q.u < q.level - level), self.level_count - 1)
        view_idx, view_w = self.views.lookup(wo[active])
        light_idx, light_w = self.lights.lookup(wi[active])
        # Angular factor per view, interpolated over the three lights: (N, 3 views, c_a, k).
        angular = np.einsum("nvlck,nl->nvck", self.angular[view_idx[:, :, None], light_idx[:, None, :]],
                            light_w, dtype=np.float32)
        value = np.zeros((len(level), 3), np.float32)
        for lv in np.unique(level):
            pick = level == lv
            src_row, src_col = self.tiling.source(q.row[pick] >> lv, q.col[pick] >> lv, lv)
            groups = self.group_of[view_idx[pick]]  # (n, 3)
            spatial_f = self.levels[lv][groups, src_row[:, None], src_col[:, None]].astype(np.float32)  # n,3,cs,k
            per_view = np.einsum("nvsk,nvak->nvsa", spatial_f, angular[pick])
            rgb = per_view.reshape(per_view.shape[0], 3, -1)  # (n, 3 views, 3): c_s x c_a is 3x1 or 1x3
            value[pick] = np.einsum("nvc,nv->nc", rgb, view_w[pick])
        out[active] = value
        return out


@dataclass(frozen=True, eq=False)
class VirtualFlakes:
    """The virtual paint's flake reflection (not the difference) at the tiled texel."""

    texture: object  # carpaint.virtual_paint.FlakeTexture
    tile: int = tiling.DEFAULT_TILE
    seed: int = 0

    def __call__(self, wi: np.ndarray, wo: np.ndarray, where: FlakeQuery) -> np.ndarray:
        side = self.texture.resolution[0]
        tiles = tiling.RandomTiling(side, min(self.tile, side), self.seed)
        src_row, src_col = tiles.source(where.row, where.col, 0)
        return self.texture.brdf_at(src_row, src_col, wi, wo)
