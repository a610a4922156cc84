"""The fit error (DESIGN.md eq. 5, the seed paper's eq. 7) and plausibility penalty (eq. 8).

For a sample set S with intensities s_i and a model M(X) (f_CT, eq. 1):

    r_i(X) = (M_i(X) - s_i) / (M_i(X) + epsilon)
    E(X)   = (1 / sum_i w_i) sum_i w_i r_i(X)^2  +  P(X)
    P(X)   = 0 if X is plausible (kd, ks >= 0, m >= M_MIN, 0 <= F0 <= 1), else PENALTY

``epsilon`` is relative to the data: ``EPSILON_RELATIVE`` times the median sample
intensity; w_i is the number of pixels sample i averages (see ``SampleSet.weight``).
``docs/fitting.md`` explains why this form was chosen.

The objective works on a *scaled* problem: intensities are divided by the median of S
so that kd and ks are O(1) whatever the paint's brightness; :func:`unscale` undoes it.
It also supports fixing part of the parameter vector (the staged algorithm fits X_d with
X_s fixed and the other way round): ``free`` lists the entries the optimiser moves.

References
----------
[Guenther2005] J. Günther et al., VMV 2005 (relative error with epsilon).
[Rump2008] M. Rump et al., CGF 27(2), 2008.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize

from carpaint import brdf

EPSILON_RELATIVE = 1e-2
PENALTY = 1e6
M_MIN = 1e-3
M_MAX = 2.0


def lower_bounds(n: int) -> np.ndarray:
    lo = np.zeros(n)
    lo[2::3] = M_MIN
    return lo


def upper_bounds(n: int) -> np.ndarray:
    hi = np.full(n, np.inf)
    hi[2::3] = M_MAX
    hi[3::3] = 1.0
    return hi


def plausible(x: np.ndarray) -> bool:
    """True where eq. 8's penalty is 0: kd, ks >= 0, M_MIN <= m <= M_MAX, 0 <= F0 <= 1."""
    x = np.asarray(x)
    return bool(np.all(x >= lower_bounds(x.size)) and np.all(x <= upper_bounds(x.size))
                and np.all(np.isfinite(x)))


def scale_vector(x: np.ndarray, intensity_scale: float) -> np.ndarray:
    """Parameters of the physical problem -> the scaled one (kd, ks divided by the scale)."""
    out = np.array(x, float)
    out[0] /= intensity_scale
    out[1::3] /= intensity_scale
    return out


def unscale(x: np.ndarray, intensity_scale: float) -> np.ndarray:
    out = np.array(x, float)
    out[0] *= intensity_scale
    out[1::3] *= intensity_scale
    return out


@dataclass(frozen=True)
class RelativeError:
    """Eq. 5 on one sample set, over the free entries of a full parameter vector."""

    geometry: brdf.Geometry
    target: np.ndarray  # scaled intensities (N,)
    epsilon: float
    template: np.ndarray  # full scaled parameter vector; entries not in ``free`` are fixed
    free: np.ndarray  # indices into the full vector
    sqrt_weight: np.ndarray  # sqrt(w_i), w normalised to mean 1

    @classmethod
    def build(cls, samples, *, scale: float, template: np.ndarray,
              free: np.ndarray | None = None) -> RelativeError:
        """The error of ``samples`` (a SampleSet) for intensities divided by ``scale``."""
        target = samples.intensity / scale
        free = np.arange(template.size) if free is None else np.asarray(free)
        epsilon = EPSILON_RELATIVE * float(np.median(target)) if target.size else EPSILON_RELATIVE
        weight = np.asarray(samples.weight, float)
        weight = weight / weight.mean() if weight.size else weight
        return cls(brdf.Geometry.of(samples.wi, samples.wo), target, max(epsilon, 1e-12),
                   np.array(template, float), free, np.sqrt(weight))

    @property
    def size(self) -> int:
        return self.target.size

    def full(self, x_free: np.ndarray) -> np.ndarray:
        x = self.template.copy()
        x[self.free] = x_free
        return x

    def residuals_and_jacobian(self, x_free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """r_i (N,) and dr_i/dx_free (N, P), with dr/dM = (s + eps) / (M + eps)^2."""
        model, jac = brdf.evaluate_with_jacobian(self.full(x_free), geometry=self.geometry)
        denom = model + self.epsilon
        r = self.sqrt_weight * (model - self.target) / denom
        drdm = self.sqrt_weight * (self.target + self.epsilon) / denom**2
        return r, jac[:, self.free] * drdm[:, None]

    def residuals(self, x_free: np.ndarray) -> np.ndarray:
        """sqrt(w_i) r_i (N,): E without the penalty is their mean square."""
        model = brdf.evaluate(self.full(x_free), None, None, geometry=self.geometry)
        return self.sqrt_weight * (model - self.target) / (model + self.epsilon)

    def value(self, x_free: np.ndarray) -> float:
        """E(X), with the plausibility penalty (an implausible X is not evaluated: m = 0 has no D)."""
        if not plausible(self.full(x_free)):
            return PENALTY
        r = self.residuals(x_free)
        return float(np.mean(r**2))

    def value_and_gradient(self, x_free: np.ndarray) -> tuple[float, np.ndarray]:
        """E(X) and its gradient (the penalty is flat, so it adds nothing to the gradient)."""
        if not plausible(self.full(x_free)):
            return PENALTY, np.zeros(len(self.free))
        r, jac = self.residuals_and_jacobian(x_free)
        return float(np.mean(r**2)), 2.0 * (jac.T @ r) / r.size

    def solve_linear(self, x_free: np.ndarray) -> np.ndarray:
        """x_free with its linear entries (kd, ks) re-solved for the current m and F0.

        f_CT is linear in kd and ks, so for fixed m and F0 the best non-negative kd, ks
        follow from one weighted NNLS (with the sample, not the model, in the relative
        error's denominator, which makes it linear). Used to turn random m, F0 into
        good starting points.
        """
        x = self.full(x_free)
        linear = np.array([i for i in self.free if i == 0 or (i - 1) % 3 == 0], dtype=int)
        if linear.size == 0 or self.size == 0:
            return np.asarray(x_free, float)
        model, jac = brdf.evaluate_with_jacobian(x, geometry=self.geometry)
        basis = jac[:, linear]  # dM/dkd = 1/pi and dM/dks = the lobe's shape
        rest = model - basis @ x[linear]
        w = self.sqrt_weight / (self.target + self.epsilon)
        coefficients, _ = optimize.nnls(basis * w[:, None], (self.target - rest) * w)
        x[linear] = coefficients
        return x[self.free]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.template.size
        return lower_bounds(n)[self.free], upper_bounds(n)[self.free]
