"""Direction cells: samples that share a direction, and what their spread says about the data.

An isotropic, reciprocal BRDF is a function of the Rusinkiewicz angles (theta_h, theta_d,
phi_d). Samples that fall in one small cell of that space measure the same value of the
homogeneous BRDF from different texels (and images), so

* their weighted **mean** is what the homogeneous model must reproduce there (the
  spatial mean of the BTF; eq. 2), and
* their **spread** around that mean is the data's own floor: measurement noise plus the
  flakes' sparkle, which no homogeneous model can explain. The fit is judged against it
  (``docs/fitting.md``, section 7) instead of a fixed limit.

Cells are narrow in theta_h near the specular peak, where the BRDF changes fastest: the
theta_h edges are spaced as the square of a uniform grid (``THETA_H_CELLS`` cells over
[0, 90] degrees: 0.04 degrees wide at the peak, 3.7 degrees at 90), theta_d and phi_d
uniformly (``ANGLE_CELL_DEG``).

Domain: directions (N, 3) in the frame of :mod:`carpaint.frame`. Range: cell indices in
[0, number of cells), statistics per sample.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from carpaint.frame import rusinkiewicz, uniform_cap_directions

THETA_H_CELLS = 48
ANGLE_CELL_DEG = 3.0


def cell_keys(wi: np.ndarray, wo: np.ndarray, *, theta_h_cells: int = THETA_H_CELLS,
              angle_cell_deg: float = ANGLE_CELL_DEG) -> np.ndarray:
    """One integer key (N,) per direction pair naming its (theta_h, theta_d, phi_d) cell."""
    coords = rusinkiewicz(wi, wo).reshape(-1, 3)
    step = np.deg2rad(angle_cell_deg)
    h = np.minimum(np.floor(np.sqrt(np.clip(coords[:, 0], 0, np.pi / 2) / (np.pi / 2)) * theta_h_cells),
                   theta_h_cells - 1)
    d = np.floor(coords[:, 1] / step)
    p = np.floor(coords[:, 2] / step)
    span = int(np.ceil(np.pi / 2 / step)) + 1
    return (h.astype(np.int64) * span + d.astype(np.int64)) * span + p.astype(np.int64)


def direction_cells(wi: np.ndarray, wo: np.ndarray, *, theta_h_cells: int = THETA_H_CELLS,
                    angle_cell_deg: float = ANGLE_CELL_DEG) -> np.ndarray:
    """Cell index (N,) of each direction pair: equal index, same (theta_h, theta_d, phi_d) cell.

    Indices are dense (0 .. number of cells - 1) in order of first appearance of a key.
    """
    keys = cell_keys(wi, wo, theta_h_cells=theta_h_cells, angle_cell_deg=angle_cell_deg)
    if keys.size == 0:
        return np.zeros(0, dtype=np.int64)
    _, index = np.unique(keys, return_inverse=True)
    return index.ravel()


# Direction weights: the dome's sampling density compensated towards a target measure.
TARGET_CAP_DEG = 70.0  # the target: wi and wo independently uniform in solid angle over this cap
DENSITY_CELLS = {"theta_h_cells": 16, "angle_cell_deg": 10.0}
DENSITY_MAX_RATIO = 30.0  # a cell's weight moves by at most this factor (and beyond the cap: 1 / this)
DENSITY_TARGET_PAIRS = 400_000


@functools.lru_cache(maxsize=4)
def _target_measure(cap_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell keys and their share of the target measure (Monte Carlo, a fixed seed)."""
    rng = np.random.default_rng(20261222)
    cap = np.deg2rad(cap_deg)
    wi = uniform_cap_directions(rng, DENSITY_TARGET_PAIRS, max_theta_rad=cap)
    wo = uniform_cap_directions(rng, DENSITY_TARGET_PAIRS, max_theta_rad=cap)
    keys, counts = np.unique(cell_keys(wi, wo, **DENSITY_CELLS), return_counts=True)
    return keys, counts / DENSITY_TARGET_PAIRS


def direction_weights(wi: np.ndarray, wo: np.ndarray, weight: np.ndarray, *,
                      cap_deg: float = TARGET_CAP_DEG, max_ratio: float = DENSITY_MAX_RATIO) -> np.ndarray:
    """Sample weights that make the data weigh directions as the target measure does, not as the dome samples them.

    A dome samples directions unevenly: a ring dome with many cameras near the horizon
    puts half of its samples at 70-80 degrees, and a fit that weighs every pixel alike
    then trades the whole cap for the grazing ring. Each coarse direction cell's total
    weight is moved towards its share of the target (wi and wo uniform in solid angle
    over the ``cap_deg`` cap, the measure the model is judged by), by at most
    ``max_ratio`` either way (the target is a Monte Carlo estimate, and cells beyond the
    cap still inform the model, at 1 / ``max_ratio``). Within a cell samples keep their
    relative (pixel) weights. The result has the same total as ``weight``.
    """
    w = np.asarray(weight, float)
    if w.size == 0 or w.sum() <= 0:
        return w
    keys = cell_keys(wi, wo, **DENSITY_CELLS)
    cells, index = np.unique(keys, return_inverse=True)
    have = np.bincount(index, w) / w.sum()
    target_keys, target_share = _target_measure(cap_deg)
    at = np.searchsorted(target_keys, cells)
    found = (at < target_keys.size) & (target_keys[np.minimum(at, target_keys.size - 1)] == cells)
    want = np.where(found, target_share[np.minimum(at, target_keys.size - 1)], 0.0)
    # The target restricted to the cells the data cover, renormalised: the data cannot
    # stand for directions they never saw.
    want = want / want.sum() if want.sum() > 0 else have
    ratio = np.clip(want / np.maximum(have, 1e-300), 1.0 / max_ratio, max_ratio)
    out = w * ratio[index]
    return out * (w.sum() / out.sum())


@dataclass(frozen=True)
class CellStatistics:
    """Per-sample statistics of the sample's direction cell.

    mean : weighted mean intensity of the cell (N,).
    count : number of samples in the cell (N,).
    relative_variance : unbiased weighted variance of the cell's intensities divided by
        its mean squared (N,); 0 for cells of one sample.
    """

    cell: np.ndarray
    mean: np.ndarray
    count: np.ndarray
    relative_variance: np.ndarray

    @property
    def cells(self) -> int:
        return int(self.cell.max()) + 1 if self.cell.size else 0


def cell_statistics(wi: np.ndarray, wo: np.ndarray, intensity: np.ndarray, weight: np.ndarray) -> CellStatistics:
    """The mean, size and relative spread of each sample's direction cell."""
    cell = direction_cells(wi, wo)
    n = int(cell.max()) + 1 if cell.size else 0
    w = np.asarray(weight, float)
    s = np.asarray(intensity, float)
    total_w = np.bincount(cell, w, n)
    mean = np.bincount(cell, w * s, n) / np.maximum(total_w, 1e-300)
    count = np.bincount(cell, minlength=n)
    # Weighted variance with the reliability-weights correction: V1 / (V1^2 - V2).
    w2 = np.bincount(cell, w * w, n)
    squares = np.bincount(cell, w * (s - mean[cell]) ** 2, n)
    denominator = total_w - w2 / np.maximum(total_w, 1e-300)
    variance = np.where((count > 1) & (denominator > 0), squares / np.maximum(denominator, 1e-300), 0.0)
    relative = variance / np.maximum(mean, 1e-300) ** 2
    return CellStatistics(cell, mean[cell], count[cell], relative[cell])


def pooling_matrix(cell: np.ndarray, weight: np.ndarray) -> sparse.csr_matrix:
    """Sparse (cells, N) matrix whose rows average a per-sample quantity over each cell, weighted."""
    n = int(cell.max()) + 1 if cell.size else 0
    w = np.asarray(weight, float)
    total = np.bincount(cell, w, n)
    return sparse.csr_matrix((w / total[cell], (cell, np.arange(cell.size))), shape=(n, cell.size))


def data_floor(stats: CellStatistics, weight: np.ndarray, *, min_count: int = 2) -> float:
    """The relative RMS spread of samples about their cell's mean: noise plus sparkle.

    The expected held-out error of a model that reproduces every cell's mean exactly,
    weighted as the fit weights samples (by pixels). Cells of fewer than ``min_count``
    samples say nothing about the spread and are left out; NaN when none is left.
    """
    keep = stats.count >= min_count
    if not keep.any():
        return float("nan")
    w = np.asarray(weight, float)[keep]
    return float(np.sqrt(np.sum(w * stats.relative_variance[keep]) / np.sum(w)))
