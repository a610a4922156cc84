"""The stability study: joint against staged fitting, for every optimiser, over 20 seeds.

    .venv/bin/python bench/stability.py [--seeds 20]

Fits two flake presets (40 x 40 images, 32 x 32 px, 2% noise) with K = 3 from every
seed, for each optimiser, fitting all lobes at once ("joint") and with the paper's
staged algorithm, and counts how often the gloss lobe comes back (m within 10% of the
truth). Writes ``bench/results/stability.json`` and regenerates ``docs/stability.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from carpaint import bundle, extract, synth
from carpaint.fit import FIT_METHODS, FitOptions
from carpaint.fit.stability import RecoveryRecord, gloss_recovery, recovery_rates
from carpaint.virtual_paint import preset

PAINTS = ("dark-blue-metallic", "silver-metallic")

STRESS_CASES = """\
## Stress cases

Each case either succeeds within tolerance or fails with a message that names the
cause (`tests/carpaint/test_fit_stability.py`, `tests/carpaint/test_fit_degradation.py`;
in-family 3-lobe paint, 40 x 40 images, tolerance 2% relative RMS of f_hom against truth
and gloss m within 10%). Since issue 11 only unusable data are refused.

| case | what happens | test |
|---|---|---|
| no gloss samples | succeeds within tolerance: the gloss lobe from near-specular S_d samples (`gloss_source: near-specular`, confidence below high, a warning says so) | `test_very_few_gloss_samples[0]` |
| 5 gloss samples | the same | `test_very_few_gloss_samples[5]` |
| 30 gloss samples | succeeds within tolerance, warning "few interior highlights" | `test_very_few_gloss_samples[30]` |
| a 36-camera dome (no mirror point inside the margin) | succeeds: gloss from edge highlights or near-specular samples, reported with counts and a confidence; within 5% | `test_a_36_camera_dome_fits_with_its_gloss_source_reported` |
| 20% noise per pixel | succeeds within 3% (patch averaging) | `test_strong_noise` |
| a bundle of pure noise (uniform or exponential pixels) | fails: `noise`, "the data do not depend on direction" | `test_a_bundle_of_pure_noise_is_refused` |
| a matte paint (flat in direction, like noise, but consistent) | succeeds within 2% | `test_a_matte_paint_is_not_mistaken_for_noise` |
| all-black images | fails: `black`, "input is black: brightest sample 0 1/sr" | `test_all_black_input` |
| nine images in ten clipped | fails: `saturated`, "input is saturated: N of M images are clipped" | `test_saturated_input_is_refused` |
| every highlight image clipped | clipped pixels excluded; each highlight dropped ("touches clipped or invalid pixels"); the gloss set falls back; succeeds within tolerance or names the gloss | `test_clipped_highlights_are_masked_not_fitted` |
| a camera 5 cm off, highlight in view | its highlight lands 8 px from the prediction: camera excluded by name; succeeds | `test_camera_position_far_off[with-highlight]` |
| a camera 5 cm off, no highlight | its S_d error stands out from its dome neighbours': camera excluded by name; succeeds | `test_camera_position_far_off[without-highlight]` |
"""

ZOO = Path("bench/results/zoo.json")


def zoo_section() -> list[str]:
    """The zoo's hard cases and the estimators, from bench/results/zoo.json (bench/zoo.py)."""
    if not ZOO.exists():
        return []
    data = json.loads(ZOO.read_text())
    hard = [r for r in data["results"]
            if r["cameras"] <= 36 or r["flakes"] == "coarse" or r["ggx"] != "none"]
    lines = [
        "## The zoo's hard cases",
        "",
        "From `bench/zoo.py` (all cases and the chart: `docs/zoo.md`): sparse domes (36 cameras or",
        "fewer), coarse glitter (a few large flakes per texel: the sparkle that biased the paper's",
        "error) and gloss or flop lobes outside the family (GGX). Errors are relative RMS of f_hom",
        "against the true mean BRDF; the bar is 1.3 x oracle + 0.02 and no worse than the naive",
        "baseline.",
        "",
        "| case | dome | texels | flakes | GGX | status | gloss (confidence) | fit | oracle | naive | within the bar |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in hard:
        fit = f"{r['error']:.3f}" if r["error"] is not None else "-"
        naive = f"{r['naive']:.3f}" if r["naive"] is not None else "-"
        ok = "yes" if r["within_bar"] and not r["loses_to_naive"] else "**no**"
        lines.append(f"| {r['name']} | {r['cameras']} {r['layout']} | {r['texels']} | {r['flakes']} | {r['ggx']} | "
                     f"{r['status']} | {r['gloss_source']} ({r['confidence']}) | {fit} | {r['oracle']:.3f} | "
                     f"{naive} | {ok} |")
    candidates = data["summary"].get("candidates") or {}
    lines += [
        "",
        "## The estimator",
        "",
        "The paper's error (M - s) / (M + eps) is minimised at E[s^2] / E[s] = mean (1 + CV^2): on a",
        "glinting patch (CV > 1) 1.9 x the mean (`test_the_papers_error_is_biased_by_one_plus_cv_squared`).",
        "The default is now the gamma deviance, whose minimiser is the mean for any distribution",
        "(`test_minimiser_on_a_heavy_tailed_patch_is_its_mean`: within 2%; `docs/fitting.md`, section 2).",
        "The candidates of issue 11 on the same samples of every zoo case (error / oracle):",
        "",
        "| error | median | worst | within the bar |",
        "|---|---|---|---|",
    ]
    for label, c in candidates.items():
        lines.append(f"| {label} | {c['median_ratio']:.2f} | {c['worst_ratio']:.2f} | "
                     f"{c['within_bar']} of {c['cases']} |")
    return lines + [""]


def reading(rates) -> list[str]:
    lines = []
    for method in FIT_METHODS:
        joint = np.mean([rates[p][(method, "joint")] for p in PAINTS])
        staged = np.mean([rates[p][(method, "staged")] for p in PAINTS])
        verdict = ("staged is more stable" if staged > joint + 0.05 else
                   "joint is more stable" if joint > staged + 0.05 else "no clear difference")
        lines.append(f"- `{method}`: staged {staged:.0%}, joint {joint:.0%}: {verdict}.")
    return lines


def render(records, rates, seeds: int, seconds: float, error: str) -> str:
    lines = [
        "# Stability of the fit",
        "",
        "The seed paper reports that fitting all Cook-Torrance lobes at once is numerically",
        "unstable, and fits in stages (`docs/fitting.md`, section 4). Measured here: "
        f"{seeds} seeds (random starts and hold-out split) per configuration, K = 3, default options",
        "otherwise, 40 x 40 images at 32 x 32 px with 2% noise. *Recovered* means the gloss lobe's",
        "m came within 10% of the truth. Regenerate with `.venv/bin/python bench/stability.py`",
        f"({seconds / 60:.0f} min on this 2-core machine). Fit error: `{error}`.",
        "",
        "## Gloss-lobe recovery, joint against staged",
        "",
        "| paint | optimiser | joint | staged | joint: median held-out error | staged: median held-out error |",
        "|---|---|---|---|---|---|",
    ]
    for paint in PAINTS:
        for method in FIT_METHODS:
            cells = []
            errors = []
            for strategy in ("joint", "staged"):
                rate = rates[paint][(method, strategy)]
                cells.append(f"{rate:.0%}")
                e = [r.held_out_error for r in records[paint]
                     if r.method == method and r.strategy == strategy and r.held_out_error is not None]
                errors.append(f"{np.median(e):.3f}" if e else "-")
            lines.append(f"| {paint} | {method} | {cells[0]} | {cells[1]} | {errors[0]} | {errors[1]} |")
    lines += [
        "",
        "Reading it (numbers from the table, averaged over the paints):",
        "",
        *reading(rates),
        "",
        "The staged algorithm is what `paintlab fit` runs; `--strategy joint` runs the baseline.",
        "Every start, joint ones included, solves kd and ks linearly first (`docs/fitting.md`),",
        "which is why the joint fits here fail less often than the paper reports.",
        "",
        STRESS_CASES,
        *zoo_section(),
    ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--error", default=FitOptions.error, help="the fit error (carpaint.fit.objective.ERRORS)")
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--doc", default="docs/stability.md")
    parser.add_argument("--render-only", action="store_true",
                        help="rewrite the doc from an existing stability.json, without fitting")
    args = parser.parse_args()
    if args.render_only:
        data = json.loads((Path(args.out) / "stability.json").read_text())
        records = {p: [RecoveryRecord(**r) for r in rs] for p, rs in data["records"].items()}
        rates = {p: recovery_rates(rs) for p, rs in records.items()}
        error = data.get("error", "paper (measured before issue 11)")
        Path(args.doc).write_text(render(records, rates, data["seeds"], data["seconds"], error))
        print(f"wrote {args.doc}")
        return 0
    workdir = Path(tempfile.mkdtemp(prefix="paintlab-stability-"))
    start = time.perf_counter()
    records, rates = {}, {}
    for paint_name in PAINTS:
        paint = preset(paint_name)
        root = workdir / paint_name
        synth.synthesize(paint, root, geometry=synth.dome(40), resolution=(32, 32), noise=0.02, seed=1)
        samples = extract.extract(bundle.open_bundle(root))
        records[paint_name] = gloss_recovery(samples, paint.base.gloss_lobe[1], seeds=range(args.seeds),
                                             methods=tuple(FIT_METHODS), options=FitOptions(lobes=3, error=args.error))
        rates[paint_name] = recovery_rates(records[paint_name])
        for key, rate in rates[paint_name].items():
            print(f"{paint_name} {key[0]:7s} {key[1]:7s} recovered {rate:.0%}", flush=True)
    seconds = time.perf_counter() - start
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "stability.json").write_text(json.dumps({
        "seeds": args.seeds, "seconds": seconds, "error": args.error,
        "rates": {p: {f"{m}/{s}": v for (m, s), v in r.items()} for p, r in rates.items()},
        "records": {p: [asdict(r) for r in rs] for p, rs in records.items()},
    }, indent=1))
    Path(args.doc).write_text(render(records, rates, args.seeds, seconds, args.error))
    print(f"wrote {out / 'stability.json'} and {args.doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
