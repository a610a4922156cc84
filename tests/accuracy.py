"""Accuracy helpers the fitting tests share: held-out directions and relative error."""

from __future__ import annotations

import numpy as np


def held_out_pairs(count: int = 20000, *, seed: int = 12345, max_theta_deg: float = 70.0):
    """Direction pairs that are not in any bundle: uniform over the dome's cap."""
    rng = np.random.default_rng(seed)
    from carpaint.frame import uniform_cap_directions

    cap = np.deg2rad(max_theta_deg)
    return uniform_cap_directions(rng, count, max_theta_rad=cap), uniform_cap_directions(rng, count, max_theta_rad=cap)


def relative_rms(values: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(((values - truth) / truth) ** 2)))
