"""Local optimisers for the fit error, behind one registry.

``FIT_METHODS`` maps a name to a function ``(objective, x0, *, max_iterations)`` that
returns an :class:`OptimiserResult`. All start from a plausible ``x0``.

* ``sr1`` - the seed paper's quasi-Newton method: a trust-region method whose Hessian
  model is updated with the symmetric rank-one (SR1) formula [NocedalWright2006,
  Alg. 6.2]. It minimises eq. 5 *with* the plausibility penalty of eq. 8: a step into an
  implausible region costs PENALTY, is rejected and shrinks the trust region, which is
  how a penalty (rather than bounds) keeps the paper's optimiser plausible. The first
  Hessian model is the Gauss-Newton matrix 2 J^T J / N at x0 (the analytic Jacobian
  is at hand), and the trust region is scaled by its diagonal. The subproblem is
  solved exactly (eigen-decomposition and the secular equation; P <= 10 here).
* ``trf`` - SciPy's bounded trust-region reflective least squares on the residuals r_i.
* ``lbfgsb`` - SciPy's L-BFGS-B on E with bounds.

For the SciPy methods the penalty is replaced by the equivalent box bounds: eq. 8's
plausible set is exactly that box, and both handle bounds natively.

References
----------
[NocedalWright2006] J. Nocedal, S. Wright, "Numerical Optimization", 2nd ed., Springer 2006.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import optimize

from carpaint.fit.objective import PENALTY, RelativeError


@dataclass(frozen=True)
class OptimiserResult:
    x: np.ndarray
    value: float
    iterations: int
    success: bool
    message: str


def _trust_region_step(hessian: np.ndarray, gradient: np.ndarray, radius: float) -> np.ndarray:
    """argmin g.p + p.B.p/2 subject to |p| <= radius, exactly (Moré-Sorensen by eigen)."""
    eigenvalues, vectors = np.linalg.eigh(hessian)
    g = vectors.T @ gradient
    lam_min = eigenvalues[0]
    if lam_min > 0:
        p = -g / eigenvalues
        if np.linalg.norm(p) <= radius:
            return vectors @ p

    def step(lam):
        with np.errstate(divide="ignore", invalid="ignore"):
            return -g / (eigenvalues + lam)

    lo = max(0.0, -lam_min) + 1e-12 * max(1.0, abs(eigenvalues[-1]))
    if np.linalg.norm(step(lo)) <= radius:
        # Hard case: reach the boundary along the eigenvector of the smallest eigenvalue.
        p = step(lo)
        p[0] = 0.0
        tau = np.sqrt(max(radius**2 - np.dot(p, p), 0.0))
        p[0] += tau
        return vectors @ p
    hi = lo + np.linalg.norm(gradient) / radius + abs(lam_min) + 1.0
    while np.linalg.norm(step(hi)) > radius:
        hi *= 2.0
    # |p(lambda)| falls monotonically on [lo, hi]: bracket the root of |p| = radius on a
    # grid of 64 values at once, four times over (a relative width of 64^-4).
    g2 = g**2
    lo = max(lo, -lam_min * (1 + 1e-12) + 1e-300)
    for _ in range(4):
        lams = np.linspace(lo, hi, 65)
        with np.errstate(divide="ignore"):
            norms = np.sqrt(np.sum(g2[None, :] / (eigenvalues[None, :] + lams[:, None]) ** 2, axis=1))
        inside = np.nonzero(norms <= radius)[0]
        k = inside[0] if inside.size else 64
        lo, hi = lams[max(k - 1, 0)], lams[k]
    return vectors @ step(hi)


def sr1(objective: RelativeError, x0: np.ndarray, *, max_iterations: int = 200,
        gradient_tolerance: float = 1e-9, value_tolerance: float = 1e-10,
        restarts: int = 3) -> OptimiserResult:
    """Trust-region SR1 quasi-Newton minimisation of E(X) + P(X).

    When the trust region collapses the SR1 model has gone stale (it is updated from
    ever smaller steps along a narrow valley, such as the ks-F0 one); the model is then
    reset to Gauss-Newton at the current point, at most ``restarts`` times.
    """
    x = np.array(x0, float)

    def gauss_newton(x):
        r, jac = objective.residuals_and_jacobian(x)
        hessian = 2.0 * (jac.T @ jac) / r.size
        diag = np.sqrt(np.maximum(np.diag(hessian), 1e-12 * max(np.max(np.diag(hessian)), 1e-30)))
        d_inv = 1.0 / diag
        return float(np.mean(r**2)), 2.0 * (jac.T @ r) / r.size, hessian * np.outer(d_inv, d_inv), d_inv

    value, gradient, b, d_inv = gauss_newton(x)  # b: the model in scaled variables q = D p
    radius = 1.0
    quiet_steps = 0
    message = "maximum number of iterations reached"
    success = False
    iteration = 0
    for iteration in range(1, max_iterations + 1):  # noqa: B007 (reported after the loop)
        g = gradient * d_inv
        if np.linalg.norm(g) < gradient_tolerance:
            message, success = "gradient below tolerance", True
            break
        q = _trust_region_step(b, g, radius)
        predicted = -(g @ q + 0.5 * q @ b @ q)
        x_new = x + q * d_inv
        new_value, new_gradient = objective.value_and_gradient(x_new)
        actual = value - new_value
        rho = actual / predicted if predicted > 0 else -1.0
        if new_value < PENALTY:
            y = (new_gradient - gradient) * d_inv
            v = y - b @ q
            vq = v @ q
            if abs(vq) >= 1e-8 * np.linalg.norm(q) * np.linalg.norm(v):
                b = b + np.outer(v, v) / vq
        if rho > 1e-4:
            x, value, gradient = x_new, new_value, new_gradient
            quiet_steps = quiet_steps + 1 if actual < value_tolerance * max(value, 1e-30) else 0
            if quiet_steps >= 3:
                message, success = "change in error below tolerance", True
                break
        if rho > 0.75 and np.linalg.norm(q) > 0.8 * radius:
            radius *= 2.0
        elif rho < 0.1:
            radius *= 0.25
        if radius < 1e-10:
            if restarts == 0:
                message, success = "trust region collapsed (no further descent)", True
                break
            restarts -= 1
            value, gradient, b, d_inv = gauss_newton(x)
            radius = 1.0
    return OptimiserResult(x, value, iteration, success, message)


def trf(objective: RelativeError, x0: np.ndarray, *, max_iterations: int = 200) -> OptimiserResult:
    """SciPy trust-region reflective least squares with the plausible box as bounds."""
    scale = 1.0 / np.sqrt(objective.size)

    def fun(x):
        return objective.residuals(x) * scale

    def jac(x):
        return objective.residuals_and_jacobian(x)[1] * scale

    lo, hi = objective.bounds()
    x0 = np.clip(x0, lo, hi)
    res = optimize.least_squares(fun, x0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                                 max_nfev=max_iterations, ftol=1e-10, xtol=1e-10, gtol=1e-10)
    return OptimiserResult(res.x, 2.0 * float(res.cost), int(res.nfev), bool(res.status > 0),
                           str(res.message))


def lbfgsb(objective: RelativeError, x0: np.ndarray, *, max_iterations: int = 200) -> OptimiserResult:
    """SciPy L-BFGS-B on E(X) with the plausible box as bounds."""
    lo, hi = objective.bounds()
    x0 = np.clip(x0, lo, hi)
    res = optimize.minimize(objective.value_and_gradient, x0, jac=True, method="L-BFGS-B",
                            bounds=list(zip(lo, hi, strict=True)),
                            options={"maxiter": max_iterations, "ftol": 1e-12, "gtol": 1e-10})
    return OptimiserResult(res.x, float(res.fun), int(res.nit), bool(res.success), str(res.message))


FIT_METHODS: dict[str, Callable[..., OptimiserResult]] = {"sr1": sr1, "trf": trf, "lbfgsb": lbfgsb}


def method(name: str) -> Callable[..., OptimiserResult]:
    try:
        return FIT_METHODS[name]
    except KeyError:
        raise ValueError(f"unknown fit method {name!r}; valid methods: {', '.join(FIT_METHODS)}") from None
