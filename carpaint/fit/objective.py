"""The fit error (DESIGN.md eq. 5, after the seed paper's eq. 7) and plausibility penalty (eq. 8).

For a sample set S with intensities s_i, weights w_i and a model M(X) (f_CT, eq. 1):

    E(X) = (1 / sum_i w_i) sum_i w_i r_i(X)^2  +  P(X)
    P(X) = 0 if X is plausible (kd, ks >= 0, m >= M_MIN, 0 <= F0 <= 1), else PENALTY

and the residual r_i is one of the errors in ``ERRORS`` (``FitOptions.error``):

* ``gamma`` (the default): the deviance residual of a relative (variance ~ mean^2)
  error, r = sign(M - s) sqrt(2 (t/u - 1 - log(t/u))) with u = M + eps, t = s + eps.
  Its minimiser over a set of samples that share one model value is their **mean**,
  whatever their distribution: the homogeneous BRDF is the spatial mean of the BTF,
  also where a few flake glints dominate a patch. For t near u it is the relative
  error (M - s) / M; it grows only linearly in s / M for a glint far above the model
  and logarithmically for a dark sample far below it, so neither dominates.
* ``paper``: r = (M - s) / (M + eps), the seed paper's form (after Günther). Its
  minimiser is E[s^2] / E[s] = mean (1 + CV^2): about 2x too bright where glints
  dominate (CV near 1). Kept as an option and compared in ``bench/zoo.py``.
* ``sample-floor``: r = (M - s) / (max(s, floor) + eps), the sample in the denominator
  with a floor of ``SAMPLE_FLOOR_RELATIVE`` x the median; biased low for heavy tails.
* ``log``: r = log(M + eps) - log(s + eps); minimised by the geometric mean (low).
* ``log-mean``: samples are pooled by direction cell (:mod:`carpaint.fit.cells`) and
  the log error is taken between the cell means of model and data: the mean before
  the log.
* ``cell-variance``: r = (M - s) / sigma_i with sigma_i from the spatial statistics of
  the sample's direction cell, sigma_i = (mean_c + eps) sqrt(1 + var_c / CELL_VARIANCE_FLOOR),
  a per-sample variance that the data themselves give (sparkly cells weigh less).
* ``data-reference``: r = (M - s) / R_i with R_i the mean of the sample's coarse
  direction cell (``REFERENCE_CELL``) where it holds ``REFERENCE_MIN_COUNT`` samples, a
  given model's value elsewhere. R is common to a cell's samples, so the minimiser over
  a cell is its mean; across cells it weighs misfit relative to the data, as the
  comparison with the truth does, where gamma's weights are relative to the model
  (which lets an overestimate stand). The staged algorithm polishes with it.

``epsilon`` is relative to the data: ``EPSILON_RELATIVE`` times the median positive
sample intensity; w_i is the number of pixels sample i averages (see ``SampleSet.weight``).
``docs/fitting.md`` explains the choice and ``docs/stability.md`` the comparison.

The objective works on a *scaled* problem: intensities are divided by the median of S
so that kd and ks are O(1) whatever the paint's brightness; :func:`unscale` undoes it.
It also supports fixing part of the parameter vector (the staged algorithm fits X_d with
X_s fixed and the other way round): ``free`` lists the entries the optimiser moves.

References
----------
[Guenther2005] J. Günther et al., VMV 2005 (relative error with epsilon).
[Rump2008] M. Rump et al., CGF 27(2), 2008.
[McCullaghNelder1989] P. McCullagh, J. Nelder, "Generalized Linear Models", 2nd ed.,
    Chapman & Hall 1989 (quasi-likelihood, the gamma deviance).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import optimize, sparse

from carpaint import brdf
from carpaint.fit.cells import cell_statistics, direction_cells, pooling_matrix

EPSILON_RELATIVE = 1e-2
SAMPLE_FLOOR_RELATIVE = 0.05
CELL_VARIANCE_FLOOR = 0.05**2
PENALTY = 1e6
M_MIN = 1e-3
M_MAX = 2.0
DEFAULT_ERROR = "gamma"


def typical_intensity(values: np.ndarray) -> float:
    """The median of the positive values: the scale of a sample set (1 when none is positive).

    Not the plain median: a paint that is black in most directions (kd = 0, narrow
    lobes) has a median of 0 in half-float bundles, and still a BRDF to fit.
    """
    values = np.asarray(values, float)
    positive = values[values > 0]
    return float(np.median(positive)) if positive.size else 1.0


def _deviance_ratio(y: np.ndarray) -> np.ndarray:
    """q(y) = 2 (y - log(1 + y)) / y^2 for y > -1, with q(0) = 1 (series near 0)."""
    small = np.abs(y) < 1e-3
    ys = np.where(small, 1.0, y)
    exact = 2.0 * (ys - np.log1p(ys)) / ys**2
    return np.where(small, 1.0 - 2.0 * y / 3.0 + y**2 / 2.0, exact)


def gamma_residual(model: np.ndarray, target: np.ndarray, epsilon: float, reference=None):
    """Deviance residual of the relative (gamma) error and its derivative by the model.

    With u = M + eps, t = max(s, 0) + eps and y = t / u - 1: r = -y sqrt(q(y)), so that
    r^2 = 2 (t/u - 1 - log(t/u)) (the gamma deviance) and dr/dM = 1 / (u sqrt(q(y))).
    """
    u = np.maximum(model, 0.0) + epsilon
    t = np.maximum(target, 0.0) + epsilon
    y = t / u - 1.0
    root = np.sqrt(_deviance_ratio(y))
    return -y * root, 1.0 / (u * root)


def paper_residual(model, target, epsilon, reference=None):
    """(M - s) / (M + eps) and its derivative (s + eps) / (M + eps)^2."""
    denominator = model + epsilon
    return (model - target) / denominator, (target + epsilon) / denominator**2


def sample_floor_residual(model, target, epsilon, reference=None):
    """(M - s) / (max(s, floor) + eps), the floor SAMPLE_FLOOR_RELATIVE x the median."""
    denominator = np.maximum(target, SAMPLE_FLOOR_RELATIVE * epsilon / EPSILON_RELATIVE) + epsilon
    return (model - target) / denominator, 1.0 / denominator


def log_residual(model, target, epsilon, reference=None):
    """log(M + eps) - log(s + eps) and its derivative 1 / (M + eps)."""
    u = np.maximum(model, 0.0) + epsilon
    return np.log(u) - np.log(np.maximum(target, 0.0) + epsilon), 1.0 / u


def reference_residual(model, target, epsilon, reference):
    """(M - s) / reference: a fixed, data-given scale per sample."""
    return (model - target) / reference, 1.0 / reference


@dataclass(frozen=True)
class ErrorForm:
    """One residual form: ``residual(model, target, eps, reference) -> (r, dr/dM)``; ``pooled``: by cell first."""

    residual: Callable
    pooled: bool = False
    cell_reference: bool = False
    data_reference: bool = False


ERRORS: dict[str, ErrorForm] = {
    "gamma": ErrorForm(gamma_residual),
    "paper": ErrorForm(paper_residual),
    "sample-floor": ErrorForm(sample_floor_residual),
    "log": ErrorForm(log_residual),
    "log-mean": ErrorForm(log_residual, pooled=True),
    "cell-variance": ErrorForm(reference_residual, cell_reference=True),
    "data-reference": ErrorForm(reference_residual, data_reference=True),
    "pooled-reference": ErrorForm(reference_residual, pooled=True, data_reference=True),
}
REFERENCE_CELL = {"theta_h_cells": 24, "angle_cell_deg": 6.0}  # coarse cells of the data reference
REFERENCE_MIN_COUNT = 8  # samples a coarse cell needs before its mean is the reference


def error_form(name: str) -> ErrorForm:
    try:
        return ERRORS[name]
    except KeyError:
        raise ValueError(f"unknown fit error {name!r}; valid errors: {', '.join(ERRORS)}") from None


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
    """Eq. 5 on one sample set, over the free entries of a full parameter vector.

    ``error`` names the residual form (``ERRORS``). ``pool`` maps the model at the
    geometry's points to the residuals' rows: it averages each sample's quadrature points
    (its patch), and for a pooled form then each direction cell, whose means ``target``
    then holds; for
    ``cell-variance`` ``reference`` holds each sample's scale.
    """

    geometry: brdf.Geometry
    target: np.ndarray  # scaled intensities (N,), or cell means (cells,) when pooled
    epsilon: float
    template: np.ndarray  # full scaled parameter vector; entries not in ``free`` are fixed
    free: np.ndarray  # indices into the full vector
    sqrt_weight: np.ndarray  # sqrt(w_i), w normalised to mean 1 (per cell when pooled)
    error: str = DEFAULT_ERROR
    pool: sparse.csr_matrix | None = None
    reference: np.ndarray | None = None

    @classmethod
    def build(cls, samples, *, scale: float, template: np.ndarray,
              free: np.ndarray | None = None, error: str = DEFAULT_ERROR,
              reference_x: np.ndarray | None = None, footprint: bool = True) -> RelativeError:
        """The error of ``samples`` (a SampleSet) for intensities divided by ``scale``.

        ``reference_x`` (scaled parameters; default ``template``) is the model that stands
        in for the data reference of ``data-reference`` where a coarse cell has too few samples.
        ``footprint``: average the model over each sample's patch (``SampleSet.quadrature``)
        rather than take it at the patch centre.
        """
        form = error_form(error)
        target = samples.intensity / scale
        free = np.arange(template.size) if free is None else np.asarray(free)
        epsilon = max(EPSILON_RELATIVE * typical_intensity(target) if target.size else EPSILON_RELATIVE, 1e-12)
        weight = np.asarray(samples.weight, float)
        pool = reference = None
        if form.data_reference and target.size:
            cell = direction_cells(samples.wi, samples.wo, **REFERENCE_CELL)
            count = np.bincount(cell)[cell]
            mean = (pooling_matrix(cell, weight) @ target)[cell]
            model = brdf.evaluate(template if reference_x is None else reference_x, samples.wi, samples.wo)
            reference = np.where(count >= REFERENCE_MIN_COUNT, mean, model) + epsilon
        if form.pooled and target.size:
            cell = direction_cells(samples.wi, samples.wo)
            pool = pooling_matrix(cell, weight)
            target = pool @ target
            reference = None if reference is None else pool @ reference
            weight = np.bincount(cell, weight)
        elif form.cell_reference and target.size:
            stats = cell_statistics(samples.wi, samples.wo, target, weight)
            reference = (stats.mean + epsilon) * np.sqrt(1.0 + stats.relative_variance / CELL_VARIANCE_FLOOR)
        weight = weight / weight.mean() if weight.size else weight
        # The model of a patch is its mean over the patch (SampleSet.quadrature): the
        # geometry holds the quadrature points, and ``pool`` averages them first.
        wi, wo, average = samples.quadrature() if footprint else (samples.wi, samples.wo, None)
        if average is not None:
            pool = average if pool is None else (pool @ average).tocsr()
        return cls(brdf.Geometry.of(wi, wo), target, epsilon,
                   np.array(template, float), free, np.sqrt(weight), error, pool, reference)

    @property
    def size(self) -> int:
        return self.target.size

    def full(self, x_free: np.ndarray) -> np.ndarray:
        x = self.template.copy()
        x[self.free] = x_free
        return x

    def residuals_and_jacobian(self, x_free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """sqrt(w_i) r_i (N,) and its derivative by x_free (N, P)."""
        model, jac = brdf.evaluate_with_jacobian(self.full(x_free), geometry=self.geometry)
        jac = jac[:, self.free]
        if self.pool is not None:
            model, jac = self.pool @ model, self.pool @ jac
        r, drdm = ERRORS[self.error].residual(model, self.target, self.epsilon, self.reference)
        return self.sqrt_weight * r, jac * (self.sqrt_weight * drdm)[:, None]

    def residuals(self, x_free: np.ndarray) -> np.ndarray:
        """sqrt(w_i) r_i (N,): E without the penalty is their mean square."""
        model = brdf.evaluate(self.full(x_free), None, None, geometry=self.geometry)
        if self.pool is not None:
            model = self.pool @ model
        return self.sqrt_weight * ERRORS[self.error].residual(model, self.target, self.epsilon, self.reference)[0]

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
        if self.pool is not None:
            basis, rest = self.pool @ basis, self.pool @ rest
        w = self.sqrt_weight / (np.maximum(self.target, 0.0) + self.epsilon)
        coefficients, _ = optimize.nnls(basis * w[:, None], (self.target - rest) * w)
        x[linear] = coefficients
        return x[self.free]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        n = self.template.size
        return lower_bounds(n)[self.free], upper_bounds(n)[self.free]
