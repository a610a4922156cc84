"""The angular colour table chi (DESIGN.md eqs. 2-4).

chi(wi, wo) = RGB / I with I = (R + G + B) / 3, so every entry has channel mean 1 and
f_hom = chi * f_CT. Two representations of the same thing, behind one interface
(``table(wi, wo) -> (..., 3)``, ``table.kind``, ``table.to_json()``):

* :class:`ScatteredTable` - the seed paper's table: chi at the measured direction pairs,
  evaluated anywhere by linear interpolation. The BRDF is isotropic and reciprocal, so
  a direction pair is a point in the 3D space (theta_h, theta_d, phi_d) of
  [Rusinkiewicz1998]; the "4D" table interpolates linearly over a Delaunay
  tetrahedralisation of the measured points (nearest measured point outside their hull).
  Measurements within the same 3-degree voxel are averaged first, which bounds the table's
  size (about 6,000 points for a 40 x 40-image bundle).
* :class:`HalfDiffTable` - the compact AxF-style table over (theta_h, theta_d): a grid
  (denser near the specular peak) fitted to the observations by regularised linear least
  squares and evaluated bilinearly.

:func:`choose` keeps the compact table when its held-out colour error is within
``COMPACT_TOLERANCE`` of the scattered one's (``docs/fitting.md``).

References
----------
[Rusinkiewicz1998] S. Rusinkiewicz, EGWR 1998.
[AxF] X-Rite AxF CarPaint2 (colour table over theta_h, theta_d).
[Rump2008] M. Rump et al., CGF 27(2), 2008.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol

import numpy as np
from scipy import interpolate, sparse, spatial

from carpaint.frame import half_diff, rusinkiewicz

HALF_PI = np.pi / 2
# Compact table kept when err_compact <= err_scattered * (1 + relative) + absolute.
COMPACT_TOLERANCE = {"relative": 0.05, "absolute": 0.005}
HELD_OUT_LIMIT = 3000


class ColourTable(Protocol):
    kind: str

    def __call__(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray: ...

    def to_json(self) -> dict: ...


def observed_chi(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """chi = RGB / I for samples (N, 3); returns (chi, mask of usable samples)."""
    intensity = rgb.mean(axis=-1)
    ok = np.isfinite(rgb).all(axis=-1) & (intensity > 0)
    chi = np.where(ok[:, None], rgb / np.where(ok, intensity, 1.0)[:, None], 1.0)
    return chi, ok


def _renormalise(chi: np.ndarray) -> np.ndarray:
    return chi / np.mean(chi, axis=-1, keepdims=True)


@dataclass(frozen=True)
class HalfDiffTable:
    """chi over (theta_h, theta_d): grid nodes (radians) and values (Nh, Nd, 3)."""

    theta_h_nodes: np.ndarray
    theta_d_nodes: np.ndarray
    values: np.ndarray
    kind: str = field(default="half-diff", init=False)

    @classmethod
    def fit(cls, wi: np.ndarray, wo: np.ndarray, chi: np.ndarray, *, shape: tuple[int, int] = (24, 12),
            smoothness: float = 1e-3) -> HalfDiffTable:
        """Regularised least-squares fit of the grid to observations chi (N, 3)."""
        nh, nd = shape
        h_nodes = HALF_PI * np.linspace(0.0, 1.0, nh) ** 2
        d_nodes = np.linspace(0.0, HALF_PI, nd)
        theta_h, theta_d = half_diff(wi, wo)
        ih, wh = _hat(h_nodes, theta_h)
        idd, wd = _hat(d_nodes, theta_d)
        n = theta_h.size
        rows = np.repeat(np.arange(n), 4)
        cols = np.stack([ih * nd + idd, ih * nd + idd + 1, (ih + 1) * nd + idd, (ih + 1) * nd + idd + 1], -1)
        vals = np.stack([(1 - wh) * (1 - wd), (1 - wh) * wd, wh * (1 - wd), wh * wd], -1)
        a = sparse.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(n, nh * nd))
        lap = sparse.vstack([sparse.kron(_second_difference(nh), sparse.eye(nd)),
                             sparse.kron(sparse.eye(nh), _second_difference(nd))])
        lam = smoothness * max(n, 1)
        normal = (a.T @ a + lam * (lap.T @ lap)).toarray() + 1e-6 * max(n, 1) * np.eye(nh * nd)
        rhs = a.T @ (chi - 1.0)  # ridge towards chi = 1 where there are no data
        values = 1.0 + np.linalg.solve(normal, rhs)
        return cls(h_nodes, d_nodes, _renormalise(values.reshape(nh, nd, 3)))

    @cached_property
    def _interpolator(self):
        return interpolate.RegularGridInterpolator((self.theta_h_nodes, self.theta_d_nodes), self.values,
                                                   method="linear", bounds_error=False, fill_value=None)

    def __call__(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        theta_h, theta_d = half_diff(wi, wo)
        shape = theta_h.shape
        points = np.stack([np.clip(theta_h, 0, HALF_PI), np.clip(theta_d, 0, HALF_PI)], -1).reshape(-1, 2)
        return _renormalise(self._interpolator(points).reshape(shape + (3,)))

    def to_json(self) -> dict:
        return {"kind": self.kind, "theta_h_nodes_rad": self.theta_h_nodes.tolist(),
                "theta_d_nodes_rad": self.theta_d_nodes.tolist(), "chi": self.values.tolist()}

    @classmethod
    def from_json(cls, data: dict) -> HalfDiffTable:
        return cls(np.array(data["theta_h_nodes_rad"]), np.array(data["theta_d_nodes_rad"]),
                   np.array(data["chi"]))


def _hat(nodes: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell index and fractional position of x on a sorted node grid (clamped)."""
    x = np.clip(x, nodes[0], nodes[-1])
    i = np.clip(np.searchsorted(nodes, x, side="right") - 1, 0, nodes.size - 2)
    w = (x - nodes[i]) / (nodes[i + 1] - nodes[i])
    return i, w


def _second_difference(n: int) -> sparse.spmatrix:
    if n < 3:
        return sparse.csr_matrix((0, n))
    return sparse.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(n - 2, n))


@dataclass(frozen=True)
class ScatteredTable:
    """chi at measured direction pairs, (N, 3) points in (theta_h, theta_d, phi_d) radians."""

    points: np.ndarray
    values: np.ndarray
    kind: str = field(default="scattered", init=False)

    @classmethod
    def build(cls, wi: np.ndarray, wo: np.ndarray, chi: np.ndarray, *, voxel_deg: float = 3.0) -> ScatteredTable:
        """Average observations within voxels of ``voxel_deg`` and keep one point per voxel."""
        coords = rusinkiewicz(wi, wo).reshape(-1, 3)
        cells = np.floor(coords / np.deg2rad(voxel_deg)).astype(np.int64)
        # One integer key per voxel (angles lie in [0, pi/2], so a cell index is below
        # ``span``): a 1D unique sorts 20 times faster than np.unique over rows.
        span = int(np.ceil(HALF_PI / np.deg2rad(voxel_deg))) + 2
        keys = (cells[:, 0] * span + cells[:, 1]) * span + cells[:, 2]
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        points = np.stack([np.bincount(inverse, coords[:, k], counts.size) for k in range(3)], -1)
        flat = chi.reshape(-1, 3)
        values = np.stack([np.bincount(inverse, flat[:, k], counts.size) for k in range(3)], -1)
        return cls(points / counts[:, None], _renormalise(values / counts[:, None]))

    @cached_property
    def _triangulation(self):
        # scipy's LinearNDInterpolator falls back to a brute-force search over every
        # simplex for points outside the hull (seconds per thousand points here), so
        # the barycentric interpolation is done on the Delaunay object directly.
        # Points on a plane or a line (in-plane or retro-reflection-only measurements:
        # phi_d or theta_d constant) have no 3D triangulation: None, and the nearest
        # measured point is used everywhere.
        try:
            return spatial.Delaunay(self.points)
        except spatial.QhullError:
            return None

    @cached_property
    def _nearest(self):
        return spatial.cKDTree(self.points)

    def __call__(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        coords = rusinkiewicz(wi, wo)
        shape = coords.shape[:-1]
        flat = coords.reshape(-1, 3)
        out = np.full((len(flat), 3), np.nan)
        tri = self._triangulation if len(self.points) > 4 else None
        if tri is not None:
            simplex = tri.find_simplex(flat)
            inside = simplex >= 0
            transform = tri.transform[simplex[inside]]
            b = np.einsum("nij,nj->ni", transform[:, :3], flat[inside] - transform[:, 3])
            weights = np.concatenate([b, 1.0 - b.sum(axis=1, keepdims=True)], axis=1)
            out[inside] = np.einsum("ni,nic->nc", weights, self.values[tri.simplices[simplex[inside]]])
        # A non-finite direction pair gives NaN, as in HalfDiffTable, not an error for all.
        outside = np.isnan(out).any(axis=-1) & np.isfinite(flat).all(axis=-1)
        if outside.any():
            _, nearest = self._nearest.query(flat[outside])
            out[outside] = self.values[nearest]
        return _renormalise(out.reshape(shape + (3,)))

    def to_json(self) -> dict:
        return {"kind": self.kind, "points_rad": self.points.tolist(), "chi": self.values.tolist()}

    @classmethod
    def from_json(cls, data: dict) -> ScatteredTable:
        return cls(np.array(data["points_rad"]), np.array(data["chi"]))


COLOUR_TABLES = {"half-diff": HalfDiffTable, "scattered": ScatteredTable}


def from_json(data: dict) -> ColourTable:
    kind = data.get("kind")
    if kind not in COLOUR_TABLES:
        raise ValueError(f"unknown colour table kind {kind!r}; valid kinds: {', '.join(COLOUR_TABLES)}")
    return COLOUR_TABLES[kind].from_json(data)


def colour_error(table: ColourTable, wi: np.ndarray, wo: np.ndarray, chi: np.ndarray) -> float:
    """RMS over samples and channels of chi_table - chi_observed."""
    if len(chi) == 0:
        return float("nan")
    return float(np.sqrt(np.mean((table(wi, wo) - chi) ** 2)))


@dataclass(frozen=True)
class ColourChoice:
    table: ColourTable
    errors: dict[str, float]  # held-out colour error of each representation
    reason: str


def choose(wi: np.ndarray, wo: np.ndarray, rgb: np.ndarray, *, holdout: np.ndarray,
           prefer: str = "auto") -> ColourChoice:
    """Build both tables on the training samples and choose one (``prefer``: auto or a kind).

    ``holdout`` is a boolean mask of samples kept out of the tables to measure their
    colour error.
    """
    if prefer not in ("auto", *COLOUR_TABLES):
        raise ValueError(f"unknown colour table {prefer!r}; valid: auto, {', '.join(COLOUR_TABLES)}")
    chi, ok = observed_chi(rgb)
    train, test = ok & ~holdout, ok & holdout
    tables = {
        "half-diff": HalfDiffTable.fit(wi[train], wo[train], chi[train]),
        "scattered": ScatteredTable.build(wi[train], wo[train], chi[train]),
    }
    # The held-out error is measured on at most HELD_OUT_LIMIT samples (evenly spaced):
    # locating points in the tetrahedralisation dominates the cost of a fit otherwise.
    test = np.flatnonzero(test)
    test = test[np.linspace(0, test.size - 1, min(test.size, HELD_OUT_LIMIT)).astype(int)] if test.size else test
    errors = {k: colour_error(t, wi[test], wo[test], chi[test]) for k, t in tables.items()}
    if prefer != "auto":
        return ColourChoice(tables[prefer], errors, f"{prefer} requested")
    limit = errors["scattered"] * (1 + COMPACT_TOLERANCE["relative"]) + COMPACT_TOLERANCE["absolute"]
    if not np.isfinite(errors["half-diff"]) or errors["half-diff"] <= limit or not np.isfinite(limit):
        return ColourChoice(tables["half-diff"], errors,
                            f"compact table within tolerance ({errors['half-diff']:.4f} <= {limit:.4f})")
    return ColourChoice(tables["scattered"], errors,
                        f"compact table off by more than the tolerance ({errors['half-diff']:.4f} > {limit:.4f})")
