"""The paint zoo: the fit on paints and domes it was not tuned on, against an oracle and a naive baseline.

    .venv/bin/python bench/zoo.py [--count 32] [--seed 11] [--workdir DIR] [--cases 0,5,9] [--quick]
    .venv/bin/python bench/zoo.py --render-only     # rewrite docs/zoo.md and the chart from zoo.json
    .venv/bin/python bench/zoo.py --workdir DIR --refit  # fit the cached cases again (oracle, naive kept)

Draws ``--count`` virtual paints from fixed seeds over wide ranges (1-3 Beckmann lobes,
some lobes GGX, outside the model family; kd 0-0.1; colour shift none to a strong flip;
flakes none to dense, fine to coarse glitter, low to high tilt; noise 0.5-5%) and a dome
for each (12-151 cameras, ring layout or Fibonacci spiral; 8-64 texels), renders the
bundle, and measures three fits against the paint's true *mean* BRDF (relative RMS of
f_hom over 20,000 direction pairs uniform over the 70-degree cap, as the tests):

* **fit**: ``paintlab fit``'s defaults (extract, then ``fit_samples``);
* **oracle**: the model family's best fit to the exact mean BRDF at dense directions
  (:func:`carpaint.fit.floor.model_floor`, then refined by TRF on the compared metric);
* **naive**: a deliberately naive pipeline written here: a 4 x 4 box filter over every
  whole image, TRF on log intensity, no gloss set, K by held-out error.

The bar (issue 11): fit <= 1.3 x oracle + 0.02 and fit <= naive on every case, and no
refusal unless the data are unusable. Unless ``--quick``, every candidate error of
``carpaint.fit.objective.ERRORS`` (and the paper's error on larger patches) is fitted on
the same samples too, to compare estimators. Results: ``bench/results/zoo.json``,
``zoo.png`` and ``docs/zoo.md``; each case is cached in the work directory, so a run
that stops resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from carpaint import bundle, colour_table, extract, frame, synth  # noqa: E402
from carpaint.brdf import CookTorrance  # noqa: E402
from carpaint.extract import PatchRule, SampleSet, _patch_means  # noqa: E402
from carpaint.fit import FitOptions, fit_samples  # noqa: E402
from carpaint.fit.floor import model_floor  # noqa: E402
from carpaint.fit.objective import RelativeError, scale_vector, unscale  # noqa: E402
from carpaint.fit.optimisers import trf  # noqa: E402
from carpaint.virtual_paint import ColourShift, FlakeLayer, GGXLobe, VirtualPaint  # noqa: E402

DOMES = (12, 20, 36, 60, 90, 151)
TEXELS = (8, 16, 24, 32, 48, 64)
PIXEL_BUDGET = 24e6  # cameras^2 x texels^2 of one bundle (151 x 151 at 32 x 32 is 23M)
LAYOUTS = ("rings", "fibonacci")
FLAKES = ("none", "fine", "medium", "coarse")
FLAKE_DENSITY_PER_MM2 = {"fine": (200.0, 2000.0), "medium": (5.0, 50.0), "coarse": (0.2, 2.0)}
COLOURS = ("none", "mild", "flip")
BAR = {"oracle_factor": 1.3, "oracle_offset": 0.02}
CANDIDATES = {  # label: (fit options, patch rule or None for the default)
    "gamma": (FitOptions(), None),
    "paper": (FitOptions(error="paper"), None),
    "paper, large patches": (FitOptions(error="paper"), PatchRule(blocks_per_side=2, halve_below_deg=(8.0,))),
    "sample-floor": (FitOptions(error="sample-floor"), None),
    "log-mean": (FitOptions(error="log-mean"), None),
    "cell-variance": (FitOptions(error="cell-variance"), None),
}


@dataclass(frozen=True)
class Case:
    index: int
    name: str
    paint: VirtualPaint
    cameras: int
    layout: str
    texels: int
    noise: float
    seed: int
    flakes: str
    colour: str
    ggx: str

    def describe(self) -> dict:
        p = self.paint
        return {"index": self.index, "name": self.name, "cameras": self.cameras, "layout": self.layout,
                "texels": self.texels, "noise": self.noise, "seed": self.seed, "flakes": self.flakes,
                "colour": self.colour, "ggx": self.ggx, "kd": p.base.kd,
                "lobes": [list(lobe) for lobe in p.base.lobes], "ggx_lobes": [asdict(g) for g in p.extra_lobes],
                "flake_layer": None if p.flakes is None else asdict(p.flakes),
                "colour_shift": asdict(p.colour)}


def _spread(rng, values, count):
    """``count`` draws of ``values``, each about equally often, in a random order."""
    return list(rng.permutation(np.resize(np.array(values, dtype=object), count)))


def _log_uniform(rng, lo, hi):
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def _colour(rng, kind: str) -> ColourShift:
    if kind == "none":
        return ColourShift()
    if kind == "mild":
        face = tuple(1 + rng.uniform(-0.1, 0.1, 3))
        flop = tuple(1 + rng.uniform(-0.35, 0.35, 3))
        return ColourShift(face, flop, rng.uniform(0.3, 0.7), tuple(1 + rng.uniform(-0.05, 0.05, 3)))
    hues = rng.permutation(3)  # a strong flip: the face's dominant channel is the flop's weakest
    face, flop = np.full(3, 0.35), np.full(3, 0.35)
    face[hues[0]], flop[hues[1]] = 2.0, 2.2
    face[hues[2]] = flop[hues[2]] = 0.8
    return ColourShift(tuple(face), tuple(flop), rng.uniform(0.2, 0.45), tuple(1 + rng.uniform(-0.15, 0.15, 3)))


def draw_cases(count: int = 32, seed: int = 11) -> list[Case]:
    """The zoo: ``count`` paints and domes, deterministic for (count, seed)."""
    rng = np.random.default_rng(seed)
    lobes = _spread(rng, (1, 2, 3), count)
    domes = _spread(rng, DOMES, count)
    layouts = _spread(rng, LAYOUTS, count)
    flakes = _spread(rng, FLAKES, count)
    colours = _spread(rng, COLOURS, count)
    ggx = _spread(rng, ("none", "none", "none", "gloss", "none", "broad"), count)
    cases = []
    for i in range(count):
        r = np.random.default_rng([seed, i])
        k = lobes[i]
        gloss = (r.uniform(0.5, 1.2), _log_uniform(r, 0.03, 0.1), r.uniform(0.02, 0.06))
        broad = [(r.uniform(0.03, 0.4), _log_uniform(r, 0.12, 0.5), r.uniform(0.05, 0.5)) for _ in range(k - 1)]
        kind_ggx = ggx[i] if (ggx[i] != "broad" or broad) else "gloss"
        extra = ()
        if kind_ggx == "gloss":
            extra, gloss = (GGXLobe(*gloss),), None
        elif kind_ggx == "broad":
            extra = (GGXLobe(*broad.pop()),)
        kd = 0.0 if r.random() < 0.15 else r.uniform(0.0, 0.1)
        if kd == 0.0:  # no diffuse term: the flop is a broad GGX lobe's tail (never 0, unlike Beckmann's)
            extra = extra + (GGXLobe(r.uniform(0.1, 0.3), r.uniform(0.3, 0.5), r.uniform(0.05, 0.3)),)
            kind_ggx = "flop" if kind_ggx == "none" else f"{kind_ggx}+flop"
        base = CookTorrance(kd, tuple(broad) + ((gloss,) if gloss else ())).sorted()
        layer = None
        if flakes[i] != "none":
            tint = np.clip(r.uniform(0.2, 0.9) * (1 + r.uniform(-0.4, 0.4, 3)), 0.05, 1.0)
            pearl = r.random() < 0.3
            layer = FlakeLayer(coverage=r.uniform(0.1, 0.6), reflectance_rgb=tuple(tint),
                               orientation_spread=r.uniform(0.1, 0.4), lobe_width=r.uniform(0.03, 0.1),
                               flakes_per_mm2=_log_uniform(r, *FLAKE_DENSITY_PER_MM2[flakes[i]]),
                               interference_rgb=tuple(np.clip(tint[::-1] * 1.2, 0.05, 1.0)) if pearl else None)
        cameras = domes[i]
        texels = [t for t in TEXELS if cameras**2 * t**2 <= PIXEL_BUDGET]
        name = f"z{i:02d}-{k}lobe-{flakes[i]}-{colours[i]}" + (f"-ggx-{kind_ggx}" if kind_ggx != "none" else "")
        paint = VirtualPaint(name, base, _colour(r, colours[i]), layer, extra)
        cases.append(Case(i, name, paint, cameras, layouts[i], int(r.choice(texels)),
                          _log_uniform(r, 0.005, 0.05), 1000 + i, flakes[i], colours[i], kind_ggx))
    return cases


def relative_rms(values, truth) -> float:
    return float(np.sqrt(np.mean(((values - truth) / truth) ** 2)))


def naive_fit(b: bundle.Bundle, *, seed: int = 0):
    """The naive baseline: 4 x 4 box filter over whole images, TRF on log intensity, no gloss set.

    Returns (f_hom callable, K) or (None, reason).
    """
    parts = []
    for ref, image in b.iter_images():
        means, ok = _patch_means(image, 4)
        rows, cols = np.nonzero(ok)
        if rows.size == 0:
            continue
        points = extract._pixel_to_plane(cols * 4 + 1.5, rows * 4 + 1.5, b.size_m, b.resolution)
        light_m, camera_m = b.image_positions(ref)
        wi, wo = frame.directions_from_points(light_m, camera_m, points)
        n = rows.size
        parts.append(SampleSet(wi, wo, means[rows, cols].astype(float), np.full(n, ref.camera_index),
                               np.zeros(n, int), np.ones(n)))
    samples = SampleSet.concatenate(parts)
    samples = samples.subset(samples.intensity > 0)
    if samples.size < 20:
        return None, "no positive samples"
    rng = np.random.default_rng(seed)
    pick = rng.permutation(samples.size)
    tenth = samples.size // 10
    test, train = samples.subset(np.sort(pick[:tenth])), samples.subset(np.sort(pick[tenth:]))
    train_fit = train.subset(np.sort(rng.permutation(train.size)[:6000]))
    scale = float(np.median(train_fit.intensity))
    best = None
    for k in (1, 2, 3):
        fits = []
        for start in range(3):
            m = np.exp(np.linspace(np.log(0.5), np.log(0.04), k)) * (1 + 0.3 * start)
            x0 = np.concatenate([[0.5], np.column_stack([np.ones(k), m, np.full(k, 0.1)]).ravel()])
            obj = RelativeError.build(train_fit, scale=scale, template=x0, error="log")
            result = trf(obj, obj.solve_linear(x0), max_iterations=400)
            fits.append((obj.value(result.x), result.x))
        x = unscale(min(fits, key=lambda f: f[0])[1], scale)
        obj_test = RelativeError.build(test, scale=scale, template=scale_vector(x, scale), error="log")
        error = float(np.sqrt(np.mean(obj_test.residuals(obj_test.template) ** 2)))
        if best is None or error < best[0] * (1 - 0.05) - 0.002:
            best = (error, x, k)
    model = CookTorrance.from_vector(best[1])
    table = colour_table.HalfDiffTable.fit(samples.wi, samples.wo, colour_table.observed_chi(samples.rgb)[0])
    return (lambda wi, wo: table(wi, wo) * model(wi, wo)[..., None]), best[2]


ORACLE_EXACT = 1e-3  # an oracle below this fits the truth exactly (an in-family paint)
ORACLE_VERSION = 2  # cached cases with another version get their oracle recomputed
ORACLE_ERRORS = ("sample-floor",)
ORACLE_STARTS = 4


def oracle(paint: VirtualPaint, wi, wo, truth) -> tuple[float, dict]:
    """The family's best fit to the exact mean BRDF, in the metric of the comparison.

    ``model_floor`` (ORACLE_STARTS starts, K by held-out error) gives a start and the
    colour table; each start is then refined by TRF on exactly what is compared, the
    relative error of f_CT against the true intensity at 20,000 other uniform pairs
    (``model_floor`` weighs its near-mirror pairs as much as the uniform ones, so alone
    it is not the family's best in this metric: it lost to the naive pipeline on z00).
    """
    from scipy.optimize import least_squares

    from carpaint import brdf
    from carpaint.fit.objective import lower_bounds, upper_bounds

    rng = np.random.default_rng(777)
    cap = np.deg2rad(70.0)
    fit_wi = frame.uniform_cap_directions(rng, 20000, max_theta_rad=cap)
    fit_wo = frame.uniform_cap_directions(rng, 20000, max_theta_rad=cap)
    target = paint.mean_brdf(fit_wi, fit_wo).mean(axis=-1)
    geometry = brdf.Geometry.of(fit_wi, fit_wo)
    best = None
    for error in ORACLE_ERRORS:
        result = model_floor(paint, starts=ORACLE_STARTS, error=error)
        if result.brdf is None:
            continue
        candidates = [("model_floor", result.brdf.vector)]
        x0 = result.brdf.vector
        lo, hi = lower_bounds(x0.size), upper_bounds(x0.size)
        refined = least_squares(lambda x: (brdf.evaluate(x, None, None, geometry=geometry) - target) / target,
                                np.clip(x0, lo, hi), bounds=(lo, hi), method="trf", x_scale="jac", max_nfev=400,
                                jac=lambda x: brdf.evaluate_with_jacobian(x, geometry=geometry)[1] / target[:, None])
        candidates.append(("refined", refined.x))
        for how, x in candidates:
            model = CookTorrance.from_vector(x)
            e = relative_rms(result.colour(wi, wo) * model(wi, wo)[..., None], truth)
            if best is None or e < best[0]:
                best = (e, {"error": error, "how": how, "brdf": model.to_json(), "version": ORACLE_VERSION})
    return best if best is not None else (float("inf"), {"version": ORACLE_VERSION})


def evaluation(case: Case):
    """The 20,000 direction pairs every error is measured at (uniform on the 70-degree cap), and the truth there."""
    rng = np.random.default_rng(12345)
    cap = np.deg2rad(70.0)
    wi = frame.uniform_cap_directions(rng, 20000, max_theta_rad=cap)
    wo = frame.uniform_cap_directions(rng, 20000, max_theta_rad=cap)
    return wi, wo, case.paint.mean_brdf(wi, wo)


def run_case(case: Case, workdir: Path, *, quick: bool, keep: bool, previous: dict | None = None) -> dict:
    """Render, extract, fit and judge one case; ``previous`` (a cached result) lends its oracle and naive fit."""
    wi, wo, truth = evaluation(case)
    root = workdir / case.name
    t0 = time.perf_counter()
    if not (root / "manifest.json").exists():
        synth.synthesize(case.paint, root, geometry=synth.dome(case.cameras, layout=case.layout),
                         resolution=(case.texels, case.texels), noise=case.noise, seed=case.seed)
    t1 = time.perf_counter()
    b = bundle.open_bundle(root)
    samples = extract.extract(b)
    t2 = time.perf_counter()
    result = fit_samples(samples)
    t3 = time.perf_counter()
    out = {**case.describe(), "render_s": t1 - t0, "extract_s": t2 - t1, "fit_s": t3 - t2,
           "load_1min": os.getloadavg()[0],
           "status": result.status, "success": result.success, "message": result.message,
           "K": result.lobe_count, "gloss_source": result.gloss_source, "gloss_samples": result.gloss_samples,
           "confidence": result.confidence, "quality": result.quality,
           "weighting": result.details.get("weighting"),
           "samples": {"S_d": samples.diffuse.size, "S_s": samples.gloss.size, "edge": samples.edge_gloss.size},
           "error": relative_rms(result.f_hom(wi, wo), truth) if result.brdf is not None else None}
    if previous is not None and previous.get("oracle_fit", {}).get("version") == ORACLE_VERSION:
        out.update({k: previous[k] for k in ("oracle", "oracle_fit", "naive", "naive_K", "oracle_s", "naive_s")})
    else:
        out["oracle"], out["oracle_fit"] = oracle(case.paint, wi, wo, truth)
        t4 = time.perf_counter()
        model, k_naive = naive_fit(b)
        out["naive"] = relative_rms(model(wi, wo), truth) if model is not None else None
        out["naive_K"] = k_naive
        out["oracle_s"], out["naive_s"] = t4 - t3, time.perf_counter() - t4
    if not quick:
        out["candidates"] = {}
        for label, (options, rule) in CANDIDATES.items():
            s = samples if rule is None else extract.extract(b, patch_rule=rule)
            r = fit_samples(s, options)
            out["candidates"][label] = relative_rms(r.f_hom(wi, wo), truth) if r.brdf is not None else None
    if not keep:
        shutil.rmtree(root, ignore_errors=True)
    return judge(out)


def judge(out: dict) -> dict:
    oracle_e, error, naive = out["oracle"], out["error"], out["naive"]
    # An in-family paint's oracle is exact (0): a ratio to it says nothing, the bar's offset judges.
    out["ratio"] = error / oracle_e if error is not None and oracle_e >= ORACLE_EXACT else None
    out["bar"] = BAR["oracle_factor"] * oracle_e + BAR["oracle_offset"]
    out["within_bar"] = error is not None and error <= out["bar"]
    out["loses_to_naive"] = error is None or (naive is not None and error > naive)
    return out


# --------------------------------------------------------------------------- reports
def summary(results: list[dict]) -> dict:
    ratios = [r["ratio"] for r in results if r["ratio"] is not None]
    rated = [r for r in results if r["ratio"] is not None] or results
    worst = max(rated, key=lambda r: r["ratio"] if r["ratio"] is not None else np.inf)
    return {
        "cases": len(results),
        "within_bar": sum(r["within_bar"] for r in results),
        "worst_ratio": max(ratios) if ratios else None, "worst_case": worst["name"],
        "median_ratio": float(np.median(ratios)) if ratios else None,
        "loses_to_naive": [r["name"] for r in results if r["loses_to_naive"]],
        "outside_bar": [r["name"] for r in results if not r["within_bar"]],
        "refused": {r["name"]: f"{r['status']}: {r['message']}" for r in results if not r["success"]},
        "candidates": _candidate_summary(results),
    }


def _candidate_summary(results: list[dict]) -> dict:
    with_candidates = [r for r in results if r.get("candidates")]
    out = {}
    for label in CANDIDATES:
        ratios = [r["candidates"][label] / r["oracle"] for r in with_candidates
                  if r["candidates"].get(label) is not None and r["oracle"] >= ORACLE_EXACT]
        bars = [r["candidates"][label] is not None and r["candidates"][label] <= r["bar"] for r in with_candidates]
        if ratios:
            out[label] = {"median_ratio": float(np.median(ratios)), "worst_ratio": float(max(ratios)),
                          "within_bar": int(sum(bars)), "cases": len(with_candidates)}
    return out


def chart(results: list[dict], path: Path) -> None:
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(12, 8.5), sharex=True)
    x = np.arange(len(results))
    scale = np.array([max(r["oracle"], ORACLE_EXACT) for r in results])  # in-family paints: against 0.001
    naive = np.array([r["naive"] if r["naive"] is not None else np.nan for r in results]) / scale
    bar = np.array([r["bar"] for r in results]) / scale
    ratio = np.array([r["error"] if r["error"] is not None else np.nan for r in results]) / scale
    top.bar(x, ratio, color=["tab:blue" if r["within_bar"] and not r["loses_to_naive"] else "tab:red"
                             for r in results], label="fit / oracle")
    top.scatter(x, naive, marker="_", s=160, color="black", label="naive baseline / oracle")
    top.scatter(x, bar, marker="v", s=30, color="tab:green", label="bar: (1.3 oracle + 0.02) / oracle")
    top.axhline(1.0, color="grey", linewidth=0.8)
    top.set_ylabel("relative RMS error / oracle's\n(in-family paints, oracle 0: / 0.001)")
    top.set_yscale("log")
    top.set_title("The paint zoo: fit against the model family's best (oracle) and a naive pipeline")
    top.legend(fontsize=8, loc="upper left")
    markers = dict(zip(CANDIDATES, "os^Dvx", strict=True))
    for label, marker in markers.items():
        values = [r.get("candidates", {}).get(label) for r in results]
        y = np.array([v if v is not None else np.nan for v in values]) / scale
        bottom.scatter(x, y, marker=marker, s=28, alpha=0.8, label=label)
    bottom.plot(x, bar, "g:", linewidth=1, label="bar")
    bottom.set_yscale("log")
    bottom.set_ylabel("error / oracle's, by fit error")
    bottom.set_title("Estimators compared on the same samples (gamma: the default; paper: the seed paper's)")
    bottom.legend(fontsize=7, ncol=4, loc="upper left")
    bottom.set_xticks(x)
    bottom.set_xticklabels([f"{r['index']:02d} {r['cameras']}{r['layout'][0]} {r['texels']}px" for r in results],
                           rotation=90, fontsize=7)
    for axis in (top, bottom):
        axis.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render_doc(data: dict) -> str:
    s = data["summary"]
    lines = [
        "# The paint zoo",
        "",
        f"`bench/zoo.py` draws {data['count']} virtual paints and domes from fixed seeds (seed {data['seed']}) and",
        "fits each as `paintlab fit` would; errors are relative RMS of f_hom against the paint's true mean",
        "BRDF over 20,000 direction pairs uniform on the 70-degree cap. The **oracle** is the model family's",
        "best fit to the exact mean BRDF at dense directions (refined on the compared metric); the **naive**",
        "baseline boxes every whole image 4 x 4, fits log intensity by TRF and has no gloss set. The bar: fit <=",
        "1.3 x oracle + 0.02 and fit <= naive. Regenerate with `.venv/bin/python bench/zoo.py` "
        f"({data['seconds'] / 60:.0f} min on this 2-core machine, load {data['load']}"
        + ("; this run refitted cached bundles, keeping their oracles and naive fits (`--refit`): a fresh run "
           "renders and computes everything, about 80 min" if data.get("mode") == "refit" else
           "; assembled from the cases cached in the work directory (`--cached-only`), the fits from `--refit`, "
           "their oracles and naive fits from the first full run" if data.get("mode") == "cached" else "") + ").",
        "",
        (f"**A partial run: {s['cases']} of the {data['count']} cases finished** (the rest were still running); "
         if data.get("partial") else "")
        + f"**{s['within_bar']} of {s['cases']} cases within the bar**; fit/oracle median {s['median_ratio']:.2f}, "
        f"worst {s['worst_ratio']:.2f} ({s['worst_case']}). Losing to the naive baseline: "
        f"{', '.join(s['loses_to_naive']) or 'none'}. Outside the bar: {', '.join(s['outside_bar']) or 'none'}. "
        f"Refused: {'; '.join(f'{k} ({v})' for k, v in s['refused'].items()) or 'none'}.",
        "",
        "![zoo](../bench/results/zoo.png)",
        "",
        "| case | dome | texels | noise | flakes | colour | GGX | status | gloss (confidence) | fit | oracle | naive "
        "| fit/oracle |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in data["results"]:
        flag = "" if r["within_bar"] and not r["loses_to_naive"] else " **!**"
        fit = f"{r['error']:.3f}" if r["error"] is not None else "-"
        ratio = f"{r['ratio']:.2f}" if r["ratio"] is not None else "-"
        naive = f"{r['naive']:.3f}" if r["naive"] is not None else "-"
        lines.append(f"| {r['name']} | {r['cameras']} {r['layout']} | {r['texels']} | {r['noise']:.1%} | "
                     f"{r['flakes']} | {r['colour']} | {r['ggx']} | {r['status']} | {r['gloss_source']} "
                     f"({r['confidence']}) | {fit} | {r['oracle']:.3f} | {naive} | {ratio}{flag} |")
    if s["candidates"]:
        lines += ["", "## Estimators", "",
                  "The same samples fitted with each error of `carpaint.fit.objective.ERRORS` (and the paper's on",
                  "larger patches, `PatchRule(blocks_per_side=2)`); error / oracle over the cases:", "",
                  "| error | median | worst | within the bar |", "|---|---|---|---|"]
        for label, c in s["candidates"].items():
            lines.append(f"| {label} | {c['median_ratio']:.2f} | {c['worst_ratio']:.2f} | "
                         f"{c['within_bar']} of {c['cases']} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=32)
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--cases", default=None, help="comma-separated case indices (default: all)")
    parser.add_argument("--quick", action="store_true", help="skip the estimator candidates")
    parser.add_argument("--keep", action="store_true", help="keep the rendered bundles")
    parser.add_argument("--workdir", default=None, help="bundles and per-case results (default: a temp dir)")
    parser.add_argument("--fresh", action="store_true", help="ignore cached per-case results")
    parser.add_argument("--refit", action="store_true",
                        help="fit cached cases again, keeping their oracle and naive baseline (independent of the fit)")
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--doc", default="docs/zoo.md")
    parser.add_argument("--render-only", action="store_true", help="rewrite the doc and chart from zoo.json")
    parser.add_argument("--cached-only", action="store_true",
                        help="report the cases cached in the work directory, run none (a partial zoo says so)")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.render_only:
        data = json.loads((out / "zoo.json").read_text())
        data["results"] = [judge(r) for r in data["results"]]
        data["summary"] = summary(data["results"])
        (out / "zoo.json").write_text(json.dumps(data, indent=1, default=float))
        chart(data["results"], out / "zoo.png")
        Path(args.doc).write_text(render_doc(data))
        print(f"wrote {out / 'zoo.png'} and {args.doc}")
        return 0
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="paintlab-zoo-"))
    (workdir / "results").mkdir(parents=True, exist_ok=True)
    cases = draw_cases(args.count, args.seed)
    wanted = set(range(len(cases))) if args.cases is None else {int(c) for c in args.cases.split(",")}
    start = time.perf_counter()
    loads = []
    results = []
    for case in cases:
        if case.index not in wanted:
            continue
        cached = workdir / "results" / f"{case.name}.json"
        if args.cached_only and not cached.exists():
            continue
        if cached.exists() and args.refit:
            loads.append(os.getloadavg()[0])
            result = run_case(case, workdir, quick=args.quick, keep=args.keep,
                              previous=json.loads(cached.read_text()))
            cached.write_text(json.dumps(result, indent=1, default=float))
        elif cached.exists() and not args.fresh:
            result = json.loads(cached.read_text())
            if result.get("oracle_fit", {}).get("version") != ORACLE_VERSION:
                result["oracle"], result["oracle_fit"] = oracle(case.paint, *evaluation(case))
                cached.write_text(json.dumps(judge(result), indent=1, default=float))
            result = judge(result)  # the bar as this version of the bench judges it
        else:
            loads.append(os.getloadavg()[0])
            result = run_case(case, workdir, quick=args.quick, keep=args.keep)
            cached.write_text(json.dumps(result, indent=1, default=float))
        results.append(result)
        nan = float("nan")
        print(f"{case.name:40s} {case.cameras:3d} {case.layout:9s} {case.texels:2d}px {result['status']:8s} "
              f"fit {result['error'] if result['error'] is not None else nan:.3f} oracle {result['oracle']:.3f} "
              f"naive {result['naive'] if result['naive'] is not None else nan:.3f} "
              f"ratio {result['ratio'] if result['ratio'] is not None else nan:.2f}"
              + ("" if result["within_bar"] else "  OUTSIDE BAR") + ("  LOSES TO NAIVE" * result["loses_to_naive"]),
              flush=True)
    data = {"seed": args.seed, "count": args.count, "seconds": time.perf_counter() - start,
            "load": f"{np.mean(loads):.1f} (1-min average, mean over cases)" if loads else "n/a",
            "machine": {"cpus": os.cpu_count()}, "bar": BAR, "results": results,
            "mode": "refit" if args.refit else "cached" if args.cached_only else "fresh"}
    data["summary"] = summary(results)
    data["partial"] = len(results) < len(cases)
    if args.cached_only:  # the time the cases took when they ran (candidate fits not included)
        data["seconds"] = sum(r.get(k, 0.0) for r in results
                              for k in ("render_s", "extract_s", "fit_s", "oracle_s", "naive_s"))
        case_loads = [r["load_1min"] for r in results if "load_1min" in r]
        data["load"] = (f"{np.mean(case_loads):.1f} (1-min average, mean over cases; other engineers share "
                        f"the machine)") if case_loads else "n/a"
    if args.cases is None:
        (out / "zoo.json").write_text(json.dumps(data, indent=1, default=float))
        chart(results, out / "zoo.png")
        Path(args.doc).write_text(render_doc(data))
        print(f"wrote {out / 'zoo.json'}, {out / 'zoo.png'} and {args.doc}")
    print(json.dumps(data["summary"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
