"""Fitting the homogeneous model to extracted samples: the seed paper's staged algorithm.

1. J starts for X_d = (kd, lobes 1..K-1) on S_d, with the gloss lobe absent and the
   samples near the specular peak left out (the gloss lobe would explain them);
2. K starts for X_s = (ks, m, F0) of the last lobe on S_s, with the best X_d fixed;
3. alternating correction: X_d on all of S_d with X_s fixed, X_s on S_s with X_d fixed,
   until the error stops falling;
4. a final joint refinement of all parameters on (E_d + E_s) / 2, started from step 3.
   The paper stops at 3; alternating is coordinate descent and stalls where the lobes
   overlap (a broad gloss lobe whose tail the diffuse term absorbed in step 1), which the
   joint step, started this close to the optimum, repairs without the instability of a
   joint fit from scratch.

``strategy="joint"`` fits every parameter at once from J x K random starts on
(E_d + E_s) / 2: the baseline the paper reports as unstable (``docs/stability.md``).

The number of lobes is chosen with ``lobes="auto"``: every K in 1..3 is fitted and the
smallest whose held-out error is within one standard error of the best is kept (model
no more than the data need). The held-out error of K is
sqrt((E_d + E_s) / 2) over held-out samples of S_d and S_s, with E as in eq. 5 without
the penalty, so the gloss set weighs as much as the far larger diffuse set.

Every random choice draws from one generator seeded by ``FitOptions.seed``: a fit is
deterministic for a seed.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
from threadpoolctl import threadpool_limits

from carpaint import colour_table
from carpaint.brdf import CookTorrance
from carpaint.extract import Samples, SampleSet
from carpaint.fit.cells import cell_statistics, data_floor, direction_weights
from carpaint.fit.objective import (
    DEFAULT_ERROR,
    RelativeError,
    error_form,
    paper_residual,
    scale_vector,
    typical_intensity,
    unscale,
)
from carpaint.fit.optimisers import method as optimiser
from carpaint.fit.result import FitResult

log = logging.getLogger(__name__)

LOBE_CHOICES = (1, 2, 3)
# A lobe is worth its three parameters only if it cuts the held-out RMS error by more than
# this (relative, and absolute in relative-error units) as well as by more than its standard error.
LOBE_MATERIAL = {"relative": 0.02, "absolute": 0.001}
MIN_GLOSS_SAMPLES = 50  # interior highlight samples for a gloss lobe of confidence "high"
MIN_GLOSS_FIT_SAMPLES = 12  # below this the gloss set takes the next source (edge, near-specular)
NEAR_SPECULAR_RAD = np.deg2rad(10.0)  # S_d samples this close to the mirror direction stand in for S_s
GLOSS_PEAK_RAD = np.deg2rad(5.0)  # a gloss set reaching this close to the peak pins the gloss lobe
# Held-out error beyond the data's own floor (in quadrature): above WARN_EXCESS_ERROR the
# paint is outside the model family there (a warning; the family's best is still the
# answer), above MAX_EXCESS_ERROR the data contradict any smooth BRDF (refused: poor-fit).
WARN_EXCESS_ERROR = 0.3
MAX_EXCESS_ERROR = 1.0
# noise: the model explains less than this of the held-out spread about a constant... (pure noise:
# -0.3% and -0.2% in test_fit_degradation; zoo z14, a near-black paint with fine glitter on 20
# cameras at 8 px, whose samples at one direction spread by 100%: 21%. It was 0.5, which refused z14.)
NOISE_MAX_EXPLAINED = 0.05
NOISE_MIN_FLOOR = 0.05  # ...and samples at one direction spread by more than this
# The data-reference polish (``_polish``) only where samples at one direction spread by
# less than this: under heavy sparkle it made the fit worse against the truth (zoo:
# z00, floor 0.10: 0.148 -> 0.136; z04, floor 1.05: 0.228 -> 0.35, z05: 0.162 -> 0.21).
POLISH_MAX_FLOOR = 0.25
POLISH_ERROR = "pooled-reference"
POLISH_SAMPLES = 60_000  # training S_d samples the polish pools (the fit itself uses max_samples)
CAMERA_OUTLIER_FACTOR = 3.0
CAMERA_OUTLIER_MIN_ERROR = 0.05
CAMERA_NEIGHBOURS = 6
MAX_CLIPPED_FRACTION = 0.25
# S_s's share of the joint error (stage 4, joint starts), by gloss source. Half, as the
# paper's E_d + E_s, pulled the broad lobes towards the gloss region where the paint is
# outside the family and highlight patches are many (zoo, error against the truth at
# shares 0.5 / 0.25: z04 0.228 / 0.189, z07 0.118 / 0.107); where near-specular S_d
# samples are all the gloss lobe has (sparse domes), a quarter left it under-determined
# (z03 0.138 / 0.182, z00 0.136 / 0.137).
GLOSS_SHARE = {"highlights": 0.25, "edge-highlights": 0.25, "near-specular": 0.5}
STATISTICS_SAMPLES = 150_000  # S_d samples for the floor and the camera check (of ~700k on a full dome)
MIN_LIT_FRACTION = 0.01  # black: fewer S_d samples than this above 1e-9 1/sr
WEIGHTINGS = ("auto", "directions", "pixels")
AUTO_WEIGHTINGS = ("directions", "pixels")  # "auto" fits both and keeps the better held out (target-weighted)


@dataclass(frozen=True)
class FitOptions:
    """Options of :func:`fit_samples`; validated by :meth:`validate`."""

    lobes: str | int = "auto"
    method: str = "trf"
    strategy: str = "staged"
    starts_diffuse: int = 1  # J
    starts_gloss: int = 1  # K (starts)
    rounds: int = 4
    max_iterations: int = 400
    holdout_fraction: float = 0.1
    max_samples: int = 6000  # S_d is subsampled (stratified in theta_h) above this
    colour: str = "auto"
    error: str = DEFAULT_ERROR
    weighting: str = "auto"  # sample weights: "directions" (cells.direction_weights), "pixels", or the better
    seed: int = 0

    def validate(self) -> FitOptions:
        optimiser(self.method)
        error_form(self.error)
        if self.lobes != "auto" and self.lobes not in LOBE_CHOICES:
            raise ValueError(f"lobes must be 'auto' or one of {LOBE_CHOICES}, got {self.lobes!r}")
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"unknown weighting {self.weighting!r}; valid: {', '.join(WEIGHTINGS)}")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {self.strategy!r}; valid: {', '.join(STRATEGIES)}")
        for name in ("starts_diffuse", "starts_gloss", "rounds", "max_iterations", "max_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.colour not in ("auto", *colour_table.COLOUR_TABLES):
            raise ValueError(f"unknown colour table {self.colour!r}; valid: auto, "
                             f"{', '.join(colour_table.COLOUR_TABLES)}")
        if not 0 < self.holdout_fraction < 0.5:
            raise ValueError(f"holdout_fraction must be in (0, 0.5), got {self.holdout_fraction}")
        return self


@dataclass(frozen=True)
class IntensityFit:
    x: np.ndarray  # physical parameter vector
    train_error: dict[str, float]
    iterations: int
    success: bool
    message: str


def _log_uniform(rng, lo, hi, size=None):
    return np.exp(rng.uniform(np.log(lo), np.log(hi), size))


def _random_lobe(rng, *, peak: float, m_range: tuple[float, float]) -> np.ndarray:
    m = _log_uniform(rng, *m_range)
    f0 = rng.uniform(0.02, 0.5)
    ks = rng.uniform(0.3, 1.0) * peak * np.pi * m**2 / f0
    return np.array([ks, m, f0])


DIFFUSE_M_RANGE = (0.08, 0.6)
GLOSS_M_RANGE = (0.01, 0.15)


def _best_of(objective: RelativeError, starts: list[np.ndarray], method: str, max_iterations: int):
    run = optimiser(method)
    best, iterations = None, 0
    for x0 in starts:
        result = run(objective, x0, max_iterations=max_iterations)
        iterations += result.iterations
        value = objective.value(result.x)
        if best is None or value < best[1]:
            best = (result, value)
    return best[0], iterations


def _rms(objective: RelativeError, x_free: np.ndarray) -> float:
    return float(np.sqrt(np.mean(objective.residuals(x_free) ** 2))) if objective.size else 0.0


@dataclass(frozen=True)
class _Problem:
    """What :func:`fit_intensity` gives a strategy: the sample sets, the intensity scale, the parameter slots
    (``diffuse``: the base and every lobe but the last, ``gloss``: the last lobe) and random starts for them."""

    s_d: SampleSet
    s_s: SampleSet
    both: SampleSet  # S_d and S_s, balanced
    lobe_count: int
    scale: float
    rng: np.random.Generator
    p95: float  # of the scaled S_d intensities
    p10: float
    gloss_peak: float  # the largest scaled S_s intensity
    strata: np.ndarray  # edges of the diffuse lobes' disjoint strata of log m
    warm_start: np.ndarray | None  # the one-lobe-fewer fit plus a random lobe (scaled), if given

    @property
    def n(self) -> int:
        return 1 + 3 * self.lobe_count

    @property
    def gloss(self) -> np.ndarray:
        return np.arange(self.n - 3, self.n)

    @property
    def diffuse(self) -> np.ndarray:
        return np.arange(0, self.n - 3)

    def d_start(self) -> np.ndarray:
        """A random start of every parameter, the diffuse lobes each in its stratum; the gloss lobe a placeholder."""
        x = np.zeros(self.n)
        x[0] = np.pi * self.p10 * self.rng.uniform(0.3, 1.0)
        for k in range(self.lobe_count - 1):
            x[1 + 3 * k: 4 + 3 * k] = _random_lobe(self.rng, peak=self.p95 / (self.lobe_count - 1),
                                                   m_range=(self.strata[k], self.strata[k + 1]))
        x[self.gloss] = [0.0, 0.05, 0.04]
        return x

    def s_start(self) -> np.ndarray:
        """A random start of the gloss lobe."""
        return _random_lobe(self.rng, peak=self.gloss_peak, m_range=GLOSS_M_RANGE)


# A strategy: the problem and the options -> the scaled parameter vector, iterations, success, message.
Strategy = Callable[[_Problem, FitOptions], tuple[np.ndarray, int, bool, str]]


def _joint(problem: _Problem, options: FitOptions) -> tuple[np.ndarray, int, bool, str]:
    """Every parameter at once, from J x K random starts (and the warm start)."""
    starts = [] if problem.warm_start is None else [problem.warm_start]
    while len(starts) < options.starts_diffuse * options.starts_gloss:
        x = problem.d_start()
        x[problem.gloss] = problem.s_start()
        starts.append(x)
    objective = RelativeError.build(problem.both, scale=problem.scale, template=starts[0], error=options.error)
    starts = [objective.solve_linear(x0) for x0 in starts]
    best, iterations = _best_of(objective, starts, options.method, options.max_iterations)
    return best.x, iterations, best.success, best.message


def _staged(problem: _Problem, options: FitOptions) -> tuple[np.ndarray, int, bool, str]:
    """X_d on S_d away from the peak, X_s on S_s, both by turns, then jointly (module docstring)."""
    s_d, s_s, both, n, scale, rng = problem.s_d, problem.s_s, problem.both, problem.n, problem.scale, problem.rng
    diffuse, gloss, d_start, s_start = problem.diffuse, problem.gloss, problem.d_start, problem.s_start
    lobe_count, p95, strata, warm_start = problem.lobe_count, problem.p95, problem.strata, problem.warm_start
    iterations = 0
    theta_cut = np.deg2rad(10.0)
    if s_s.size:
        theta_cut = np.clip(np.percentile(s_s.theta_h, 90), np.deg2rad(5.0), np.deg2rad(25.0))
    far = s_d.theta_h > theta_cut
    far_set = s_d.subset(far) if far.sum() >= 10 * n else s_d
    # Stage 1: X_d on S_d away from the peak, gloss lobe absent.
    template = d_start()
    obj = RelativeError.build(far_set, scale=scale, template=template, free=diffuse, error=options.error)
    starts = [obj.solve_linear(d_start()[diffuse]) for _ in range(options.starts_diffuse)]
    if warm_start is not None:
        starts[0] = warm_start[diffuse]
    best, its = _best_of(obj, starts, options.method, options.max_iterations)
    iterations += its
    x = obj.full(best.x)
    # Stage 2: X_s on S_s with X_d fixed.
    obj_s = RelativeError.build(s_s, scale=scale, template=x, free=gloss, error=options.error)
    starts = [obj_s.solve_linear(s_start()) for _ in range(options.starts_gloss)]
    if warm_start is not None:
        starts[0] = warm_start[gloss]
    best, its = _best_of(obj_s, starts, options.method, options.max_iterations)
    iterations += its
    x = obj_s.full(best.x)
    # Stage 3: correct both by turns.
    previous = np.inf
    success, message = best.success, best.message
    for _ in range(options.rounds):
        obj_d = RelativeError.build(s_d, scale=scale, template=x, free=diffuse, error=options.error)
        res = optimiser(options.method)(obj_d, x[diffuse], max_iterations=options.max_iterations)
        iterations += res.iterations
        if obj_d.value(res.x) <= obj_d.value(x[diffuse]):
            x = obj_d.full(res.x)
        obj_s = RelativeError.build(s_s, scale=scale, template=x, free=gloss, error=options.error)
        res = optimiser(options.method)(obj_s, x[gloss], max_iterations=options.max_iterations)
        iterations += res.iterations
        if obj_s.value(res.x) <= obj_s.value(x[gloss]):
            x = obj_s.full(res.x)
        success, message = res.success, res.message
        total = replace(obj_d, template=x).value(x[diffuse]) + obj_s.value(x[gloss])  # current gloss
        if previous - total <= 1e-6 * previous:
            break
        previous = total
    # Stage 4: joint refinement from the staged solution.
    obj = RelativeError.build(both, scale=scale, template=x, error=options.error)
    res = optimiser(options.method)(obj, x, max_iterations=options.max_iterations)
    iterations += res.iterations
    if obj.value(res.x) <= obj.value(x):
        x, success, message = res.x, res.success, res.message
    if warm_start is not None:
        # The one-lobe-fewer fit plus a new lobe, refined jointly: stage 1 ranks its
        # starts on the far samples only, so the warm start can lose there and still be
        # the better fit overall. Keeping the better of the two makes adding a lobe
        # never raise the training error.
        res = optimiser(options.method)(obj, obj.solve_linear(warm_start), max_iterations=options.max_iterations)
        iterations += res.iterations
        if obj.value(res.x) < obj.value(x):
            x, success, message = res.x, res.success, res.message
    # A weak lobe sharper than the gloss lobe (the lobe of the highest peak, ks F0 / m^2)
    # is a sliver on the peak: a local minimum of the free stages (5 of 20 seeds of the
    # stability test). The gloss lobe goes back to the gloss slot, each sliver starts again
    # in its diffuse stratum, and the joint refinement is kept only if its error falls.
    lobes = x[1:].reshape(lobe_count, 3).copy()
    peak = int(np.argmax(lobes[:, 0] * lobes[:, 2] / lobes[:, 1] ** 2))
    lobes[[peak, -1]] = lobes[[-1, peak]]
    slivers = [k for k in range(lobe_count - 1) if lobes[k, 1] < lobes[-1, 1]]
    if slivers:
        for k in slivers:
            lobes[k] = _random_lobe(rng, peak=p95 / (lobe_count - 1), m_range=(strata[k], strata[k + 1]))
        restart = np.concatenate([x[:1], lobes.ravel()])
        res = optimiser(options.method)(obj, obj.solve_linear(restart), max_iterations=options.max_iterations)
        iterations += res.iterations
        if obj.value(res.x) < obj.value(x):
            x, success, message = res.x, res.success, res.message
    return x, iterations, success, message


STRATEGIES: dict[str, Strategy] = {"staged": _staged, "joint": _joint}


def fit_intensity(s_d: SampleSet, s_s: SampleSet, lobe_count: int, options: FitOptions,
                  rng: np.random.Generator, *, warm: np.ndarray | None = None,
                  gloss_share: float = GLOSS_SHARE["highlights"]) -> IntensityFit:
    """Fit f_CT with ``lobe_count`` lobes to the intensities of S_d and S_s, by ``options.strategy``
    (:data:`STRATEGIES`).

    ``warm`` is an optional fit with one lobe fewer (physical parameters): one start
    then is that fit plus a new random lobe, so adding a lobe never makes the fit worse.
    """
    scale = typical_intensity(s_d.intensity)
    i_d = s_d.intensity / scale
    i_s = s_s.intensity / scale
    # The diffuse lobes start in disjoint strata of log m, so no two start alike (two
    # alike lobes converge together and one of them dies).
    strata = np.exp(np.linspace(np.log(DIFFUSE_M_RANGE[0]), np.log(DIFFUSE_M_RANGE[1]), lobe_count))
    problem = _Problem(s_d, s_s, balanced(s_d, s_s, gloss_share), lobe_count, scale, rng,
                       float(np.percentile(i_d, 95)), float(np.percentile(i_d, 10)), float(np.max(i_s)), strata, None)
    if warm is not None:
        warm_scaled = scale_vector(warm, scale)
        warm_start = problem.d_start()
        warm_start[: warm.size - 3] = warm_scaled[:-3]
        warm_start[problem.gloss] = warm_scaled[-3:]
        problem = replace(problem, warm_start=warm_start)
    x, iterations, success, message = STRATEGIES[options.strategy](problem, options)
    physical = CookTorrance.from_vector(unscale(x, scale)).sorted().vector
    scaled = scale_vector(physical, scale)
    errors = {}
    for name, s in (("S_d", s_d), ("S_s", s_s)):
        if s.size:
            obj = RelativeError.build(s, scale=scale, template=scaled, error=options.error)
            errors[name] = _rms(obj, scaled)
    return IntensityFit(physical, errors, iterations, success, message)


def balanced(s_d: SampleSet, s_s: SampleSet, gloss_share: float = 0.5) -> SampleSet:
    """S_d and S_s as one set whose weights give S_s ``gloss_share`` of the total: (1 - share) E_d + share E_s."""
    parts = [replace(s, weight=share * s.weight / s.weight.sum())
             for s, share in ((s_d, 1.0 - gloss_share), (s_s, gloss_share)) if s.size]
    return SampleSet.concatenate(parts)


def held_out_error(x: np.ndarray, s_d: SampleSet, s_s: SampleSet, *, error: str = DEFAULT_ERROR) -> float:
    """sqrt((E_d + E_s) / 2) of the physical parameters x on held-out samples."""
    return float(np.sqrt(np.mean([t.mean() for t in _held_out_terms(x, s_d, s_s, error)])))


def _held_out_terms(x: np.ndarray, s_d: SampleSet, s_s: SampleSet, error: str) -> list[np.ndarray]:
    """Each held-out sample's share of E (its weighted squared residual), per non-empty set."""
    terms = []
    for s in (s_d, s_s):
        if s.size:
            scale = typical_intensity(s.intensity)
            obj = RelativeError.build(s, scale=scale, template=scale_vector(x, scale), error=error)
            terms.append(obj.residuals(obj.template) ** 2)
    return terms


def _fewest_lobes(fits: dict, test_d: SampleSet, test_s: SampleSet, error: str) -> tuple[int, dict]:
    """The smallest K whose held-out error is within one standard error of the best K's, or immaterially above it.

    The one-standard-error rule (Breiman et al. 1984; Hastie, Tibshirani, Friedman,
    section 7.10): a lobe is kept only if it buys more than the held-out estimate's own
    uncertainty, which is that of the paired per-sample differences (the same held-out
    samples judge both K), so it adapts to the data: on clean data a lobe that cuts a
    0.8% error to 0.7% is real (zoo z29, a 2-lobe paint on 12 cameras: the gloss lobe);
    under heavy sparkle a smaller gain is noise. It must also be material
    (``LOBE_MATERIAL``): on noise-free data a spare lobe that takes 0.0175% to 0.0157%
    is beyond its standard error but buys nothing. The held-out E is (E_d + E_s) / 2,
    as :func:`held_out_error`. Returns (K, {K: standard error of E_K - E_best}).
    """
    terms = {k: _held_out_terms(f.x, test_d, test_s, error) for k, f in fits.items()}
    total = {k: float(np.mean([t.mean() for t in ts])) for k, ts in terms.items()}
    best = min(total, key=total.get)
    spread = {}
    for k in sorted(fits):
        pairs = [a - b for a, b in zip(terms[k], terms[best], strict=True)]
        spread[k] = float(np.sqrt(sum(d.var(ddof=1) / d.size for d in pairs if d.size > 1)) / len(pairs))
    tolerance = np.sqrt(total[best]) * (1 + LOBE_MATERIAL["relative"]) + LOBE_MATERIAL["absolute"]
    chosen = min(k for k in fits if total[k] - total[best] <= spread[k] or np.sqrt(total[k]) <= tolerance)
    return chosen, spread


def _split(size: int, fraction: float, rng) -> np.ndarray:
    holdout = np.zeros(size, bool)
    holdout[rng.permutation(size)[: int(round(fraction * size))]] = True
    return holdout


def _subsample(s: SampleSet, limit: int, rng) -> SampleSet:
    """At most ``limit`` samples, stratified in theta_h so the peak keeps its samples."""
    if s.size <= limit:
        return s
    order = np.argsort(s.theta_h)
    edges = np.linspace(0, s.size, limit + 1).astype(int)  # the strata of np.array_split
    picks = edges[:-1] + (rng.random(limit) * np.diff(edges)).astype(int)
    return s.subset(np.sort(order[picks]))


def _polish(fit: IntensityFit, train_d: SampleSet, train_s: SampleSet, test_d: SampleSet, test_s: SampleSet,
            options: FitOptions, share: float) -> tuple[IntensityFit, dict]:
    """One joint refinement of the chosen fit with the ``data-reference`` error, kept if it is better held out.

    The gamma fit's minimiser is the mean wherever the model can reach it; where it cannot
    (a paint outside the family), its compromise weighs each direction by the model's own
    value, which lets an overestimate stand. The polish weighs by the data (coarse cell
    means, the gamma fit where a cell is thin), as the comparison with the truth does, and
    is kept only if the held-out error in that same weighting, with the reference taken
    from the held-out data and the gamma fit, falls.
    """
    scale = typical_intensity(train_d.intensity)
    x0 = scale_vector(fit.x, scale)
    both = balanced(train_d, train_s, share)
    objective = RelativeError.build(both, scale=scale, template=x0, error=POLISH_ERROR)
    result = optimiser(options.method)(objective, x0, max_iterations=options.max_iterations)
    candidate = CookTorrance.from_vector(unscale(result.x, scale)).sorted().vector
    judge = RelativeError.build(balanced(test_d, test_s, share), scale=scale, template=x0, error=POLISH_ERROR)
    before, after = np.sqrt(judge.value(x0)), np.sqrt(judge.value(scale_vector(candidate, scale)))
    report = {"held_out_before": float(before), "held_out_after": float(after), "kept": bool(after < before)}
    if not after < before:
        return fit, report
    return replace(fit, x=candidate, iterations=fit.iterations + result.iterations), report


def _failed(status: str, message: str, options: FitOptions, samples: Samples, warnings=(), **extra) -> FitResult:
    return FitResult(
        success=False, status=status, message=message, brdf=None, lobe_count=0, lobe_errors={},
        colour=None, colour_errors={}, residuals={},
        sample_counts={"S_d": samples.diffuse.size, "S_s": samples.gloss.size}, iterations=0,
        method=options.method, seed=options.seed, warnings=tuple(samples.warnings) + tuple(warnings), **extra,
    )


@dataclass(frozen=True)
class GlossSet:
    """Where the gloss lobe's samples came from (``docs/fitting.md``, section 7)."""

    diffuse: SampleSet  # S_d, less the samples moved to the gloss set
    gloss: SampleSet
    source: str  # "highlights", "edge-highlights" or "near-specular": the last source drawn on
    counts: dict[str, int]  # samples from each source
    confidence: str  # "high", "medium" or "low"
    warning: str | None


def gloss_set(samples: Samples) -> GlossSet:
    """The gloss set, by source in turn until it is large enough.

    1. patches of interior highlights (found and checked against the geometry): enough
       when there are MIN_GLOSS_SAMPLES;
    2. plus the patches near edge highlights (the mirror point within the margin or just
       beyond the sample, cut to the part inside);
    3. plus the S_d samples within NEAR_SPECULAR_RAD of the mirror direction (at least
       the MIN_GLOSS_SAMPLES closest), moved out of S_d, when 1 and 2 hold fewer than
       MIN_GLOSS_FIT_SAMPLES.

    The confidence is "high" for 1 alone; "medium" when at least MIN_GLOSS_FIT_SAMPLES
    gloss samples lie within GLOSS_PEAK_RAD of the peak; "low" otherwise (the gloss lobe
    is then extrapolated from its flanks, and the result says so).
    """
    s_d, interior, edge = samples.diffuse, samples.gloss, samples.edge_gloss
    counts = {"highlights": interior.size, "edge-highlights": 0, "near-specular": 0}
    if interior.size >= MIN_GLOSS_SAMPLES:
        return GlossSet(s_d, interior, "highlights", counts, "high", None)
    gloss, source = interior, "highlights"
    if edge.size:
        gloss, source = SampleSet.concatenate([interior, edge]), "edge-highlights"
        counts["edge-highlights"] = edge.size
    if gloss.size < MIN_GLOSS_FIT_SAMPLES and s_d.size:
        theta = s_d.theta_h
        near = theta < NEAR_SPECULAR_RAD
        if near.sum() < MIN_GLOSS_SAMPLES:
            near = np.zeros(s_d.size, bool)
            near[np.argsort(theta)[: min(MIN_GLOSS_SAMPLES, s_d.size // 10)]] = True
        gloss, source = SampleSet.concatenate([gloss, s_d.subset(near)]), "near-specular"
        counts["near-specular"] = int(near.sum())
        s_d = s_d.subset(~near)
    at_peak = int((gloss.theta_h <= GLOSS_PEAK_RAD).sum()) if gloss.size else 0
    if at_peak >= MIN_GLOSS_FIT_SAMPLES:
        confidence, warning = "medium", None
    else:
        closest = np.rad2deg(gloss.theta_h.min()) if gloss.size else float("nan")
        confidence = "low"
        warning = (f"gloss lobe extrapolated: {at_peak} gloss samples within {np.rad2deg(GLOSS_PEAK_RAD):.0f} "
                   f"degrees of the mirror direction (closest {closest:.1f} degrees); its width and peak are "
                   f"uncertain")
    if source != "highlights" or interior.size < MIN_GLOSS_SAMPLES:
        note = (f"few interior highlights ({interior.size} samples): gloss lobe fitted from {source} "
                f"({', '.join(f'{k} {v}' for k, v in counts.items() if v)})")
        warning = note if warning is None else f"{note}; {warning}"
    return GlossSet(s_d, gloss, source, counts, confidence, warning)


def _every_kth(s: SampleSet, limit: int) -> SampleSet:
    """At most ``limit`` samples, evenly spaced (S_d is in image order: every image keeps some)."""
    return s if s.size <= limit else s.subset(np.linspace(0, s.size - 1, limit).astype(int))


def _towards_target(s: SampleSet) -> SampleSet:
    """``s`` weighted as the target measure weighs directions (:func:`carpaint.fit.cells.direction_weights`)."""
    return replace(s, weight=direction_weights(s.wi, s.wo, s.weight)) if s.size else s


def patch_model(x: np.ndarray, s: SampleSet) -> np.ndarray:
    """f_CT of physical parameters x for each sample, averaged over its patch as the sample is (N,)."""
    wi, wo, average = s.quadrature()
    model = CookTorrance.from_vector(x)(wi, wo)
    return model if average is None else average @ model


def _relative_rms(model: np.ndarray, s: SampleSet) -> float:
    """Weighted RMS of (M - s) / M: the spread of the data about the model."""
    if s.size == 0:
        return float("nan")
    r = paper_residual(model, s.intensity, 1e-3 * typical_intensity(s.intensity))[0]
    return float(np.sqrt(np.sum(s.weight * r**2) / np.sum(s.weight)))


def fit_quality(x: np.ndarray, train: SampleSet, test: SampleSet, everything: SampleSet) -> dict[str, float]:
    """Held-out error of x against the data's own floor, and how much of the spread x explains.

    ``held_out``: weighted relative RMS of S_d test samples about the model; ``floor``:
    the same about the mean of each sample's direction cell over all of S_d (noise plus
    sparkle, :func:`carpaint.fit.cells.data_floor`); ``excess``: sqrt(held_out^2 -
    floor^2), what the model misses beyond the floor; ``explained``: 1 - held_out^2 /
    constant^2, with ``constant`` the held-out error of the best constant BRDF.
    """
    held = _relative_rms(patch_model(x, test), test)
    everything = _every_kth(everything, STATISTICS_SAMPLES)
    stats = cell_statistics(everything.wi, everything.wo, everything.intensity, everything.weight)
    floor = data_floor(stats, everything.weight)
    constant = _relative_rms(np.full(test.size, np.average(train.intensity, weights=train.weight)), test)
    excess = float(np.sqrt(max(held**2 - (floor if np.isfinite(floor) else 0.0) ** 2, 0.0)))
    return {"held_out": held, "floor": floor, "excess": excess, "constant": constant,
            "explained": float(1.0 - held**2 / constant**2) if constant > 0 else float("nan")}


def _camera_outliers(x: np.ndarray, samples: Samples, error: str) -> list[tuple[str, float, float]]:
    """Cameras whose S_d error is far above their neighbours': likely mispositioned.

    A camera is compared with the median of its nearest cameras on the dome, not with all
    of them: where the model fits a region of directions less well (grazing views, say)
    all cameras there share the larger error.
    """
    s_d = _every_kth(samples.diffuse, STATISTICS_SAMPLES)
    scale = typical_intensity(s_d.intensity)
    obj = RelativeError.build(s_d, scale=scale, template=scale_vector(x, scale),
                              error="paper" if error_form(error).pooled else error)
    r2 = obj.residuals(obj.template) ** 2
    cams = np.unique(s_d.camera)
    if cams.size < CAMERA_NEIGHBOURS + 1:
        return []
    rms = np.array([np.sqrt(np.mean(r2[s_d.camera == c])) for c in cams])
    positions = samples.cameras_m[cams]
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    neighbours = np.argsort(distance, axis=1)[:, 1: CAMERA_NEIGHBOURS + 1]
    # A mispositioned camera stands alone; a patch of neighbouring cameras that all fit
    # badly is the model missing part of the BRDF there, not a calibration fault. So the
    # reference is the second-worst neighbour: one other bad camera nearby is tolerated.
    reference = np.sort(rms[neighbours], axis=1)[:, -2]
    flagged = rms > np.maximum(CAMERA_OUTLIER_FACTOR * reference, CAMERA_OUTLIER_MIN_ERROR)
    return [(samples.camera_ids[cams[n]], float(rms[n]), float(reference[n])) for n in np.nonzero(flagged)[0]]


def fit_samples(samples: Samples, options: FitOptions = FitOptions(), *,
                progress: Callable[[str], None] | None = None) -> FitResult:
    """Fit f_hom (f_CT and chi) to extracted samples. Expected failures return a failed result.

    The fit's small dense matrices (P <= 10 columns) run on one BLAS thread: on a shared
    machine OpenBLAS's thread pool made each SVD ten times slower (``docs/fitting.md``).
    """
    options = options.validate()
    with threadpool_limits(limits=1, user_api="blas"):
        if options.weighting != "auto":
            return _fit_samples(samples, options, progress)
        # Both weightings on the same split; the one that predicts the held-out samples
        # better in the measure the model is judged by (the target directions) is kept.
        colours = {}  # the colour table does not depend on the weights: chosen once for both
        # Two threads: the fits' array work releases the GIL (full dome: the pair 1.1-1.2 x one
        # fit's time, not 2 x; bench/fit.py --full-dome-only, docs/fitting.md).
        with ThreadPoolExecutor(max_workers=len(AUTO_WEIGHTINGS)) as pool:
            futures = {w: pool.submit(_fit_samples, samples, replace(options, weighting=w), progress, colours)
                       for w in AUTO_WEIGHTINGS}
            results = {w: f.result() for w, f in futures.items()}
    scores = {w: r.details.get("target_held_out") for w, r in results.items()}
    fitted = [w for w, r in results.items() if r.success and scores[w] is not None]
    chosen = min(fitted, key=scores.get) if fitted else AUTO_WEIGHTINGS[0]
    result = results[chosen]
    return replace(result, iterations=sum(r.iterations for r in results.values()),
                   details={**result.details, "weighting": chosen, "weighting_held_out": scores})


def _fit_samples(samples: Samples, options: FitOptions, progress, colours: dict | None = None) -> FitResult:
    """One fit; ``colours`` keeps colour tables across calls on the same samples and split."""
    s_d_all = samples.diffuse
    if s_d_all.size == 0:
        return _failed("no-data", "no usable S_d samples: every image is empty or invalid", options, samples)
    peak = float(np.nanmax(s_d_all.rgb))
    lit = float(np.mean(s_d_all.intensity > 1e-9))
    if not np.isfinite(peak) or peak <= 1e-9 or lit < MIN_LIT_FRACTION:
        return _failed("black", f"input is black: brightest sample {peak:.3g} 1/sr, {lit:.1%} of the samples "
                                f"above 1e-9 1/sr; check exposure and calibration", options, samples)
    details = samples.details
    clipped = max(details.get("clipped_images", 0), details.get("saturated_images", 0))
    images = details.get("images", 1)
    if clipped > MAX_CLIPPED_FRACTION * images:
        level = details.get("saturation_level")
        at = f" at {level:.6g}" if level is not None else ""
        return _failed("saturated", f"input is saturated: {clipped} of {images} images are clipped{at}; "
                                    f"re-measure with shorter exposures or merge HDR first", options, samples)
    chosen_gloss = gloss_set(samples)
    s_d_all, s_s_all = chosen_gloss.diffuse, chosen_gloss.gloss
    if options.weighting == "directions":
        s_d_all, s_s_all = (_towards_target(s) for s in (s_d_all, s_s_all))
    warnings = [chosen_gloss.warning] if chosen_gloss.warning else []
    gloss_fields = {"gloss_source": chosen_gloss.source, "gloss_samples": chosen_gloss.counts,
                    "confidence": chosen_gloss.confidence}
    rng = np.random.default_rng(options.seed)
    hold_d = _split(s_d_all.size, options.holdout_fraction, rng)
    hold_s = _split(s_s_all.size, options.holdout_fraction, rng) if s_s_all.size >= 20 else np.zeros(
        s_s_all.size, bool)
    train_d = _subsample(s_d_all.subset(~hold_d), options.max_samples, rng)
    train_s = s_s_all.subset(~hold_s)
    test_d, test_s = s_d_all.subset(hold_d), s_s_all.subset(hold_s) if hold_s.any() else s_s_all
    choices = LOBE_CHOICES if options.lobes == "auto" else (int(options.lobes),)
    fits, errors = {}, {}
    for k in choices:
        if progress:
            progress(f"fitting K = {k}")
        fits[k] = fit_intensity(train_d, train_s, k, options, rng, warm=fits[k - 1].x if k - 1 in fits else None,
                                gloss_share=GLOSS_SHARE[chosen_gloss.source])
        errors[k] = held_out_error(fits[k].x, test_d, test_s, error=options.error)
        log.info("K=%d held-out error %.4f", k, errors[k])
    chosen, spread = _fewest_lobes(fits, test_d, test_s, options.error)
    fit = fits[chosen]
    if samples.cameras_m is not None and not samples.details.get("outliers_removed"):
        outliers = _camera_outliers(fit.x, replace(samples, diffuse=s_d_all), options.error)
        if outliers:
            bad = [samples.camera_ids.index(c) for c, _, _ in outliers]
            notes = [f"camera {c}: S_d error {e:.0%} against at most {t:.0%} for its neighbours on the dome; its "
                     f"position is likely wrong, camera excluded" for c, e, t in outliers]
            for note in notes:
                log.warning(note)

            def keep(s: SampleSet) -> SampleSet:
                return s.subset(~np.isin(s.camera, bad))

            cleaned = replace(samples, diffuse=keep(samples.diffuse), gloss=keep(samples.gloss),
                              edge_gloss=keep(samples.edge_gloss),
                              warnings=tuple(samples.warnings) + tuple(notes),
                              excluded_cameras=tuple(samples.excluded_cameras) + tuple(c for c, _, _ in outliers),
                              details={**samples.details, "outliers_removed": True})
            return _fit_samples(cleaned, options, progress, colours)
    polish = None
    data_spread = fit_quality(fit.x, train_d, test_d, s_d_all)["floor"]
    if options.error == DEFAULT_ERROR and data_spread <= POLISH_MAX_FLOOR:
        polish_d = _subsample(s_d_all.subset(~hold_d), POLISH_SAMPLES, rng)
        fit, polish = _polish(fit, polish_d, train_s, test_d, test_s, options, GLOSS_SHARE[chosen_gloss.source])
        if polish["kept"]:
            errors[chosen] = held_out_error(fit.x, test_d, test_s, error=options.error)
    quality = fit_quality(fit.x, train_d, test_d, s_d_all)
    counts = {"S_d": s_d_all.size, "S_s": s_s_all.size}
    if quality["explained"] < NOISE_MAX_EXPLAINED and quality["floor"] > NOISE_MIN_FLOOR:
        return _failed("noise", f"the data do not depend on direction: the model explains "
                                f"{max(quality['explained'], 0.0):.0%} of their spread about a constant while "
                                f"samples at one direction spread by {quality['floor']:.0%}; this is noise or "
                                f"inconsistent geometry, not a paint", options, samples, warnings,
                       quality=quality, **gloss_fields)
    both = SampleSet.concatenate([s_d_all, s_s_all])
    holdout = np.concatenate([hold_d, hold_s])
    key = (both.size, int(holdout.sum()), float(both.rgb.sum()), options.colour, options.seed)
    colours = {} if colours is None else colours
    if key not in colours:
        colours[key] = colour_table.choose(both.wi, both.wo, both.rgb, holdout=holdout, prefer=options.colour)
    colour = colours[key]
    success, status, message = True, "ok", f"fitted K = {chosen}: {fit.message}"
    missed = (f"held-out error {quality['held_out']:.0%} against a floor of {quality['floor']:.0%} from noise "
              f"and sparkle ({quality['excess']:.0%} beyond it")
    if quality["excess"] > MAX_EXCESS_ERROR:
        success, status = False, "poor-fit"
        message = (f"model does not explain the data: {missed}, limit {MAX_EXCESS_ERROR:.0%}); check for "
                   f"saturation, noise or calibration")
    elif quality["excess"] > WARN_EXCESS_ERROR:
        warnings.append(f"the model misses the data: {missed}): the paint is outside the model family there")
    if options.weighting == "directions":
        target_held_out = held_out_error(fit.x, test_d, test_s, error=options.error)
    else:
        target_held_out = held_out_error(fit.x, _towards_target(test_d), _towards_target(test_s), error=options.error)
    return FitResult(
        success=success, status=status, message=message,
        brdf=CookTorrance.from_vector(fit.x), lobe_count=chosen, lobe_errors=errors,
        colour=colour.table, colour_errors=colour.errors, residuals=fit.train_error,
        sample_counts=counts, iterations=sum(f.iterations for f in fits.values()),
        method=options.method, seed=options.seed,
        warnings=tuple(samples.warnings) + tuple(warnings),
        details={"strategy": options.strategy, "error": options.error, "colour_choice": colour.reason,
                 "lobe_standard_errors": spread, "polish": polish,
                 "weighting": options.weighting, "target_held_out": target_held_out,
                 "excluded_cameras": list(samples.excluded_cameras)},
        quality=quality, **gloss_fields,
    )
