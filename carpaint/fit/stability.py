"""How often a fitting configuration recovers the gloss lobe: the stability study.

The seed paper reports that fitting all lobes at once is numerically unstable and
fits in stages instead. :func:`gloss_recovery` measures it: for every optimiser and
strategy it fits the same samples from many seeds (different random starts and
hold-out splits) and records whether the gloss lobe came back (the lobe of the
highest peak, ``CookTorrance.gloss_lobe``; its m within ``tolerance`` of the truth).
``bench/stability.py`` runs the full study and writes ``docs/stability.md``; a lighter
run is a test.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

from carpaint.extract import Samples
from carpaint.fit.staged import FitOptions, fit_samples


@dataclass(frozen=True)
class RecoveryRecord:
    method: str
    strategy: str
    seed: int
    success: bool
    gloss_m: float | None
    recovered: bool
    held_out_error: float | None
    seconds: float


def gloss_recovery(samples: Samples, true_gloss_m: float, *, seeds: range, methods: tuple[str, ...],
                   strategies: tuple[str, ...] = ("staged", "joint"), options: FitOptions | None = None,
                   tolerance: float = 0.10) -> list[RecoveryRecord]:
    """Fit ``samples`` for every (method, strategy, seed) and record gloss-lobe recovery (K = 3 by default)."""
    options = options or FitOptions(lobes=3)
    records = []
    for method in methods:
        for strategy in strategies:
            for seed in seeds:
                start = time.perf_counter()
                result = fit_samples(samples, replace(options, method=method, strategy=strategy, seed=seed))
                seconds = time.perf_counter() - start
                m = result.brdf.gloss_lobe[1] if result.brdf is not None else None
                recovered = bool(result.success and m is not None and abs(m - true_gloss_m) <= tolerance * true_gloss_m)
                error = result.lobe_errors.get(result.lobe_count) if result.brdf is not None else None
                records.append(RecoveryRecord(method, strategy, seed, result.success, m, recovered, error, seconds))
    return records


def recovery_rates(records: list[RecoveryRecord]) -> dict[tuple[str, str], float]:
    """Fraction of seeds that recovered the gloss lobe, per (method, strategy)."""
    groups: dict[tuple[str, str], list[bool]] = {}
    for r in records:
        groups.setdefault((r.method, r.strategy), []).append(r.recovered)
    return {key: sum(v) / len(v) for key, v in groups.items()}
