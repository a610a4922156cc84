"""Speed against accuracy of BRDF fitting: every optimiser, several start counts.

    .venv/bin/python bench/fit.py [--memory] [--out bench/results]

For each configuration (optimiser x starts per stage x lobes) and each of the three
flake presets (40 x 40 images at 32 x 32 px, 2% noise), it times extraction and the fit
on this machine and measures the fit's error against the virtual paint's truth at
20,000 held-out direction pairs. Writes ``fit.json`` and ``fit.png`` (held-out error
against wall time, one point per configuration, the Pareto front marked, the default
configuration circled). ``--memory`` also measures the peak memory of extraction on a
151 x 151-image bundle at 64 x 64 px (rendered first: a few minutes, ~0.5 GB on disk).

The full-dome row (issue 11; ``--full-dome-only`` runs it alone): a 151 x 151-image
bundle at 32 x 32 px read, extracted and fitted in one fresh process, with the time to
only read its images measured in the same process, and the 1-minute load average
around it (the machine is shared: the ratio to the read time is the robust figure).

Targets: extraction plus a K = 3 fit under 2 s (issue 2); the default configuration on
the Pareto front; extraction peak memory under 1 GB; the full dome extracted and fitted
in under 15 s and at most 3 x the time to read it (issue 11).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from carpaint import bundle, extract, frame, synth  # noqa: E402
from carpaint.fit import FIT_METHODS, FitOptions, fit_samples  # noqa: E402
from carpaint.virtual_paint import preset  # noqa: E402

PRESETS = ("silver-metallic", "dark-blue-metallic", "green-blue-pearl")
STARTS = (1, 2, 4, 8)
LOBES = (3, "auto")


def held_out_error(result, paint, wi, wo) -> float:
    if not result.success:
        return float("nan")
    truth = paint.mean_brdf(wi, wo)
    return float(np.sqrt(np.mean(((result.f_hom(wi, wo) - truth) / truth) ** 2)))


def pareto(points: list[tuple[float, float]]) -> list[bool]:
    """True for points no other point beats in both time and error."""
    return [not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for t2, e2 in points) for t, e in points]


def extraction_memory(root: Path, workdir: Path) -> dict:
    """Peak RSS of extracting a 151 x 151 x 64 x 64 bundle, in a fresh process."""
    bundle_dir = workdir / "dome151-64"
    if not (bundle_dir / "manifest.json").exists():
        start = time.perf_counter()
        synth.synthesize(preset("silver-metallic"), bundle_dir, geometry=synth.dome(151), resolution=(64, 64),
                         noise=0.02, seed=1)
        print(f"rendered 151 x 151 x 64 x 64 bundle in {time.perf_counter() - start:.0f} s", flush=True)
    code = (
        "import resource, time, sys\n"
        "from carpaint import bundle, extract\n"
        "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "t = time.perf_counter()\n"
        f"s = extract.extract(bundle.open_bundle({str(bundle_dir)!r}))\n"
        "print(base, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, time.perf_counter() - t, "
        "s.diffuse.size, s.gloss.size)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root)
    base_kb, peak_kb, seconds, n_d, n_s = out.stdout.split()
    images = 151 * 151
    return {"images": images, "resolution": [64, 64], "peak_rss_mb": int(peak_kb) / 1024,
            "rss_after_imports_mb": int(base_kb) / 1024, "seconds": float(seconds),
            "images_per_second": images / float(seconds), "samples": {"S_d": int(n_d), "S_s": int(n_s)},
            "all_images_as_float32_mb": images * 64 * 64 * 3 * 4 / 2**20}


FULL_DOME_CODE = """
import json, os, resource, sys, time
from carpaint import bundle, extract
from carpaint.fit import FitOptions, fit_samples
root = sys.argv[1]
load = os.getloadavg()[0]
b = bundle.open_bundle(root)
t = time.perf_counter()
for _ in b.iter_images():
    pass
read_s = time.perf_counter() - t
t = time.perf_counter()
for _ in b.iter_images(threads=extract.READ_THREADS):
    pass
read_threaded_s = time.perf_counter() - t
t = time.perf_counter()
samples = extract.extract(b)
extract_s = time.perf_counter() - t
t = time.perf_counter()
result = fit_samples(samples)
fit_s = time.perf_counter() - t
peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
load_after = os.getloadavg()[0]
# The default weighting "auto" fits two weightings (in two threads): the chosen one alone, for its cost.
t = time.perf_counter()
fit_samples(samples, FitOptions(weighting=result.details["weighting"]))
one_s = time.perf_counter() - t
print(json.dumps({"read_s": read_s, "read_threaded_s": read_threaded_s, "extract_s": extract_s, "fit_s": fit_s,
                  "total_s": extract_s + fit_s, "status": result.status, "K": result.lobe_count,
                  "weighting": result.details["weighting"], "fit_one_weighting_s": one_s,
                  "samples": {"S_d": samples.diffuse.size, "S_s": samples.gloss.size},
                  "peak_rss_mb": peak_rss_mb, "load_1min": [load, load_after]}))
"""


def full_dome(root: Path, workdir: Path, repeats: int) -> dict:
    """The full-dome row: 151 x 151 images at 32 x 32, read, extracted and fitted in one fresh process.

    Reading alone is timed first in the same process, both as the reader streams by
    default and as extraction reads (ahead on ``extract.READ_THREADS`` threads); the
    ratio is (extract + fit) / the faster of the two, so reading ahead cannot flatter it.
    """
    bundle_dir = workdir / "dome151-32"
    if not (bundle_dir / "manifest.json").exists():
        start = time.perf_counter()
        synth.synthesize(preset("silver-metallic"), bundle_dir, geometry=synth.dome(151), resolution=(32, 32),
                         noise=0.02, seed=1)
        print(f"rendered 151 x 151 x 32 x 32 bundle in {time.perf_counter() - start:.0f} s", flush=True)
    runs = []
    for _ in range(repeats):
        out = subprocess.run([sys.executable, "-c", FULL_DOME_CODE, str(bundle_dir)], capture_output=True, text=True,
                             check=True, cwd=root)
        run = json.loads(out.stdout.strip().splitlines()[-1])
        run["ratio_to_read"] = run["total_s"] / min(run["read_s"], run["read_threaded_s"])
        runs.append(run)
        print(f"full dome: read {run['read_s']:.2f} s (ahead: {run['read_threaded_s']:.2f} s), extract "
              f"{run['extract_s']:.2f} s, fit {run['fit_s']:.2f} s (one weighting, {run['weighting']}, alone: "
              f"{run['fit_one_weighting_s']:.2f} s), total {run['total_s']:.2f} s = "
              f"{run['ratio_to_read']:.2f} x read; peak RSS {run['peak_rss_mb']:.0f} MB; load {run['load_1min']}",
              flush=True)
    best = min(runs, key=lambda r: r["ratio_to_read"])
    median = sorted(runs, key=lambda r: r["total_s"])[len(runs) // 2]
    return {"images": 151 * 151, "resolution": [32, 32], "paint": "silver-metallic", "noise": 0.02, "runs": runs,
            "median_total_s": median["total_s"], "median_ratio_to_read": float(np.median([r["ratio_to_read"]
                                                                                          for r in runs])),
            "best_ratio_to_read": best["ratio_to_read"],
            "targets": {"total_s": 15.0, "ratio_to_read": 3.0}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--memory", action="store_true", help="also measure extraction memory at full scale")
    parser.add_argument("--workdir", default=None, help="where bundles are rendered (default: a temp dir)")
    parser.add_argument("--full-dome-only", action="store_true",
                        help="only the full-dome row (151 x 151 at 32 x 32), merged into an existing fit.json")
    parser.add_argument("--repeats", type=int, default=3, help="runs of the full-dome row")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="paintlab-bench-"))
    if args.full_dome_only:
        path = out / "fit.json"
        summary = json.loads(path.read_text()) if path.exists() else {}
        summary["full_dome_151x151_32px"] = full_dome(Path.cwd(), workdir, args.repeats)
        path.write_text(json.dumps(summary, indent=1))
        print(f"wrote the full-dome row into {path}")
        return 0
    rng = np.random.default_rng(12345)
    cap = np.deg2rad(70.0)
    wi = frame.uniform_cap_directions(rng, 20000, max_theta_rad=cap)
    wo = frame.uniform_cap_directions(rng, 20000, max_theta_rad=cap)

    samples, extraction_s = {}, {}
    for name in PRESETS:
        root = workdir / name
        if not (root / "manifest.json").exists():
            synth.synthesize(preset(name), root, geometry=synth.dome(40), resolution=(32, 32), noise=0.02, seed=1)
        b = bundle.open_bundle(root)
        times = []
        for _ in range(3):
            start = time.perf_counter()
            samples[name] = extract.extract(b)
            times.append(time.perf_counter() - start)
        extraction_s[name] = float(np.median(times))
        print(f"{name}: extraction {extraction_s[name]:.2f} s (median of 3)", flush=True)

    default = FitOptions()
    configs = []
    for method in FIT_METHODS:
        for starts in STARTS:
            for lobes in LOBES:
                configs.append(replace(default, method=method, starts_diffuse=starts, starts_gloss=starts, lobes=lobes))
    records = []
    for options in configs:
        per_preset = {}
        for name in PRESETS:
            start = time.perf_counter()
            result = fit_samples(samples[name], options)
            fit_s = time.perf_counter() - start
            per_preset[name] = {"fit_s": fit_s, "extract_s": extraction_s[name], "K": result.lobe_count,
                                "error": held_out_error(result, preset(name), wi, wo),
                                "gloss_m": result.brdf.gloss_lobe[1] if result.brdf else None,
                                "true_gloss_m": preset(name).base.gloss_lobe[1]}
        total = float(np.mean([p["fit_s"] + p["extract_s"] for p in per_preset.values()]))
        error = float(np.mean([p["error"] for p in per_preset.values()]))
        is_default = (options.method, options.starts_diffuse, options.lobes) == (
            default.method, default.starts_diffuse, default.lobes)
        label = f"{options.method} x{options.starts_diffuse} K={options.lobes}"
        records.append({"label": label, "options": asdict(options), "seconds": total, "error": error,
                        "default": is_default, "presets": per_preset})
        print(f"{label:22s} extract+fit {total:5.2f} s   held-out error {error:.4f}" + ("  (default)" * is_default),
              flush=True)

    front = pareto([(r["seconds"], r["error"]) for r in records])
    for r, on_front in zip(records, front, strict=True):
        r["pareto"] = on_front
    k3 = [r for r in records if r["options"]["lobes"] == 3 and r["options"]["method"] == default.method
          and r["options"]["starts_diffuse"] == default.starts_diffuse][0]
    summary = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "bundle": {"cameras": 40, "lights": 40, "resolution": [32, 32], "noise": 0.02},
        "extraction_s": extraction_s,
        "default": next(r["label"] for r in records if r["default"]),
        "default_on_pareto_front": next(r["pareto"] for r in records if r["default"]),
        "default_method_K3_extract_plus_fit_s": k3["seconds"],
        "configurations": records,
    }
    summary["full_dome_151x151_32px"] = full_dome(Path.cwd(), workdir, args.repeats)
    if args.memory:
        summary["extraction_memory_151x151_64px"] = extraction_memory(Path.cwd(), workdir)
        print(json.dumps(summary["extraction_memory_151x151_64px"], indent=1), flush=True)
    (out / "fit.json").write_text(json.dumps(summary, indent=1))

    fig, ax = plt.subplots(figsize=(8, 5.5))
    colours = {"sr1": "tab:blue", "trf": "tab:orange", "lbfgsb": "tab:green"}
    for r in records:
        o = r["options"]
        ax.scatter(r["seconds"], r["error"], color=colours[o["method"]], marker="o" if o["lobes"] == "auto" else "s",
                   s=25 + 12 * o["starts_diffuse"], alpha=0.8, edgecolor="black" if r["pareto"] else "none")
        if r["default"]:
            ax.scatter(r["seconds"], r["error"], s=320, facecolor="none", edgecolor="red", linewidth=1.5)
    fr = sorted((r["seconds"], r["error"]) for r in records if r["pareto"])
    ax.plot([p[0] for p in fr], [p[1] for p in fr], "k--", linewidth=1, label="Pareto front")
    for method, colour in colours.items():
        ax.scatter([], [], color=colour, label=method)
    ax.scatter([], [], color="grey", marker="s", label="K = 3")
    ax.scatter([], [], color="grey", marker="o", label="K auto")
    ax.scatter([], [], s=200, facecolor="none", edgecolor="red", label="default")
    ax.set_xlabel("extraction + fit wall time per bundle [s] (40 x 40 images, 32 x 32 px, 2 cores)")
    ax.set_ylabel("held-out relative RMS error of f_hom vs truth (mean of 3 presets)")
    ax.set_title("BRDF fitting: speed against accuracy (marker size = starts per stage)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fit.png", dpi=120)
    print(f"default {summary['default']}: on Pareto front: {summary['default_on_pareto_front']}; "
          f"extraction + K=3 fit {k3['seconds']:.2f} s; wrote {out / 'fit.json'} and {out / 'fit.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
