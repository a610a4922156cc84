"""Rate-distortion, encode and decode time of the flake BTF compression, on a full-size difference BTF.

    .venv/bin/python bench/compress.py [--btf PATH] [--out bench/results] [--groups 4]

The difference BTF is the virtual paint's (silver-metallic): 151 views x 151 lights x
128 x 128 texels (0.1 mm, a 12.8 mm patch), its flake texture minus its exact mean
(``carpaint.flake_btf.virtual_difference``; 2.2 GB as float16, written to ``--btf`` once,
about 16 minutes on two cores, reused afterwards).

Schemes (``carpaint.compress``): per-view PCA in both layouts ([Sattler2003]; the
paper: 25 components per view, texel-rgb) and view groups sharing one spatial basis
(``--groups``, light-rgb and texel-rgb). Each scheme's rate-distortion curve is exact
from its spectra (Eckart-Young); the curves are what the chart shows. Then:

* the baseline: LAPACK's full SVD per view, timed on 16 views (and scaled to 151), its
  error checked equal to the Gram method's on them;
* gram vs randomised SVD at equal k on the same 16 views, both layouts;
* at the paper's 500 MB (MIP levels included): every scheme's error, and the size each
  needs for the error of fixed 25 components per view;
* the winner at 500 MB encoded for real in a fresh process (its wall time and peak
  memory), and its decode times (one image; one view = all 151 lights).

Targets (issue 14): encode under 2 minutes at peak memory under 4 GB on this 2-core
machine; one view decoded under 5 ms; at 500 MB an RMS error lower than fixed 25 per
view, or the same error at a third of the size. The machine is shared: the load
average before and after is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from carpaint import compress, flake_btf, synth  # noqa: E402
from carpaint.virtual_paint import preset  # noqa: E402

PAPER_K = 25
PAPER_SIZE = 500e6
SUBSET = 16


def full_btf(path: Path) -> flake_btf.FlakeBTF:
    try:
        return flake_btf.open_flake_btf(path)
    except ValueError:
        print(f"generating the full-size difference BTF at {path} (about 16 minutes)", flush=True)
        return flake_btf.virtual_difference(preset("silver-metallic"), path, geometry=synth.dome(151), side=128,
                                            processes=2, progress=lambda d, n: print(f"  view {d}/{n}", flush=True)
                                            if d % 25 == 0 else None)


def scheme_curve(btf, layout_name: str, group_size: int) -> dict:
    lay = compress.layout(layout_name)
    views, lights, height, width, _ = btf.shape
    texels = height * width
    groups = compress.view_groups(btf.view_dirs, group_size)
    t0 = time.perf_counter()
    spectra = compress.spectra_of(btf, lay, groups)
    seconds = time.perf_counter() - t0
    values = int(np.prod(btf.shape))
    energy = sum(s.energy for s in spectra)
    costs = np.array([compress.component_bytes(lay, lights, texels, len(g), mip_factor=compress.MIP_FACTOR)
                      for g in groups])
    sigma2 = [s.sigma2 for s in spectra]
    size, rms = compress.rate_distortion(sigma2, costs=costs, energy=energy, values=values, points=300)
    signal = float(np.sqrt(energy / values))
    k500 = compress.allocate(sigma2, compress.Budget(size_bytes=PAPER_SIZE), values=values, costs=costs,
                             energy=energy)
    rms500 = float(np.sqrt(max(energy - sum(float(s[:k].sum()) for s, k in zip(sigma2, k500, strict=True)), 0)
                           / values))
    return {"layout": layout_name, "group_size": group_size, "groups": len(groups), "spectra_s": seconds,
            "size_bytes": size.tolist(), "relative_rms": (rms / signal).tolist(), "signal_rms": signal,
            "at_500MB": {"relative_rms": rms500 / signal, "rms": rms500, "components": k500.tolist()},
            "_spectra": sigma2, "_costs": costs, "_energy": energy, "_values": values}


def size_for(curve: dict, relative_rms: float) -> float:
    rel = np.asarray(curve["relative_rms"])
    ok = np.flatnonzero(rel <= relative_rms)
    return float(np.asarray(curve["size_bytes"])[ok[0]]) if ok.size else float("nan")


def baseline_and_methods(btf) -> dict:
    """Full SVD (the baseline), Gram and randomised SVD at k = 25 on SUBSET views, both layouts."""
    out = {}
    rng = np.random.default_rng(0)
    views = np.linspace(0, btf.shape[0] - 1, SUBSET).astype(int)
    for layout_name in compress.LAYOUTS:
        lay = compress.layout(layout_name)
        times = {"svd": 0.0, "gram": 0.0, "rsvd": 0.0}
        errors = {"svd": 0.0, "gram": 0.0, "rsvd": 0.0}
        total = 0.0
        for v in views:
            m = compress._view_matrix(btf, int(v), lay)
            total += float(np.sum(m.astype(np.float64) ** 2))
            for method, (spectrum_of, factors_of) in compress.METHODS.items():
                t0 = time.perf_counter()
                spectrum = spectrum_of(m) if method != "rsvd" else None
                if method == "rsvd":
                    left, right = compress.randomized_svd(m, PAPER_K, rng=rng)
                else:
                    left, right = factors_of(m, PAPER_K, spectrum, rng)
                times[method] += time.perf_counter() - t0
                errors[method] += float(np.sum((m - left @ right.T).astype(np.float64) ** 2))
        out[layout_name] = {"views": len(views), "k": PAPER_K,
                            "seconds_for_151_views": {k: v * btf.shape[0] / len(views) for k, v in times.items()},
                            "relative_rms": {k: float(np.sqrt(v / total)) for k, v in errors.items()}}
        print(f"  {layout_name}: " + ", ".join(f"{k} {out[layout_name]['seconds_for_151_views'][k]:.1f} s "
                                              f"(rel. RMS {out[layout_name]['relative_rms'][k]:.4f})"
                                              for k in times), flush=True)
    return out


ENCODE = """
import json, resource, sys, time
from carpaint import compress, flake_btf
btf = flake_btf.open_flake_btf(sys.argv[1])
t0 = time.perf_counter()
report = compress.compress(btf, sys.argv[2], budget=compress.Budget(size_bytes=float(sys.argv[3])),
                           layout_name=sys.argv[4], group_size=int(sys.argv[5]))
wall = time.perf_counter() - t0
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"wall_s": wall, "peak_rss_bytes": peak, "report": report.to_json()}))
"""


def encode_for_real(btf_path: Path, out: Path, layout_name: str, group_size: int) -> dict:
    result = subprocess.run([sys.executable, "-c", ENCODE, str(btf_path), str(out), str(PAPER_SIZE), layout_name,
                             str(group_size)], capture_output=True, text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def decode_times(path: Path) -> dict:
    model = compress.open_compressed(path)
    views = model.shape[0]
    timings = {"image": [], "view": []}
    for n in range(30):
        v = (n * 37) % views
        t0 = time.perf_counter()
        model.decode_image(v, (n * 11) % model.shape[1])
        t1 = time.perf_counter()
        model.decode_view(v)
        t2 = time.perf_counter()
        timings["image"].append(t1 - t0)
        timings["view"].append(t2 - t1)
    return {k: {"median_ms": 1e3 * float(np.median(t)), "p90_ms": 1e3 * float(np.percentile(t, 90))}
            for k, t in timings.items()}


def chart(curves: list[dict], paper: dict, out: Path) -> None:
    fig, ax = plt.subplots(figsize=(7.5, 5))
    for c in curves:
        label = f"{c['layout']}, " + ("per view" if c["group_size"] == 1 else f"groups of {c['group_size']} views")
        ax.plot(np.asarray(c["size_bytes"]) / 1e6, c["relative_rms"], label=label)
    ax.plot([paper["size_bytes"] / 1e6], [paper["relative_rms"]], "ko", label="paper: 25 per view (texel-rgb)")
    ax.axvline(PAPER_SIZE / 1e6, color="grey", ls=":", lw=1)
    ax.set_xscale("log")
    ax.set_xlabel("size with MIP levels (MB, float16 factors)")
    ax.set_ylabel("RMS error / RMS of the difference BTF")
    ax.set_title("flake BTF compression, 151 x 151 x 128 x 128 (silver-metallic)")
    ax.set_xlim(10, 3000)
    ax.set_ylim(0, 1.0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--btf", default=os.environ.get("PAINTLAB_BENCH_BTF", "bench/.cache/flake-151x151x128.zarr"))
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--groups", type=int, default=4, help="views per group of the shared-basis schemes")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    btf = full_btf(Path(args.btf))
    print(f"difference BTF {btf.shape}, {btf.stored_bytes() / 1e9:.2f} GB stored", flush=True)
    print("baseline (full SVD) and methods at k = 25 on 16 views:", flush=True)
    methods = baseline_and_methods(btf)
    curves = []
    for layout_name, group_size in (("texel-rgb", 1), ("light-rgb", 1), ("texel-rgb", args.groups),
                                    ("light-rgb", args.groups)):
        c = scheme_curve(btf, layout_name, group_size)
        print(f"  {layout_name} groups of {group_size}: spectra {c['spectra_s']:.1f} s, at 500 MB "
              f"{c['at_500MB']['relative_rms']:.4f}", flush=True)
        curves.append(c)
    # The paper's point: 25 components per view, texel-rgb, from the per-view spectra.
    per_view = curves[0]
    sigma2 = per_view["_spectra"]
    kept = sum(float(s[:PAPER_K].sum()) for s in sigma2)
    paper_rms = float(np.sqrt(max(per_view["_energy"] - kept, 0) / per_view["_values"])) / per_view["signal_rms"]
    paper_size = float(sum(min(len(s), PAPER_K) * c for s, c in zip(sigma2, per_view["_costs"], strict=True)))
    paper = {"relative_rms": paper_rms, "size_bytes": paper_size}
    for c in curves:
        c["size_for_paper_error_bytes"] = size_for(c, paper_rms)
    best = min(curves, key=lambda c: c["at_500MB"]["relative_rms"])
    print(f"paper: 25 per view = {paper_size / 1e6:.0f} MB, relative RMS {paper_rms:.4f}; winner at 500 MB: "
          f"{best['layout']} groups of {best['group_size']} ({best['at_500MB']['relative_rms']:.4f})", flush=True)
    chart(curves, paper, out / "compress.png")
    with tempfile.TemporaryDirectory() as tmp:
        encoded = encode_for_real(Path(args.btf), Path(tmp) / "model.zarr", best["layout"], best["group_size"])
        print(f"encode of the winner: {encoded['wall_s']:.1f} s, peak RSS {encoded['peak_rss_bytes'] / 1e9:.2f} GB",
              flush=True)
        decode = decode_times(Path(tmp) / "model.zarr")
    print(f"decode: one image {decode['image']['median_ms']:.2f} ms, one view {decode['view']['median_ms']:.1f} ms",
          flush=True)
    result = {
        "machine": {"cores": os.cpu_count(), "platform": platform.platform(), "load_before": load_before,
                    "load_after": os.getloadavg()},
        "btf": {"path": str(args.btf), "shape": list(btf.shape), "stored_bytes": btf.stored_bytes(),
                "paint": btf.metadata.get("paint")},
        "methods_at_k25_on_16_views": methods,
        "paper_25_per_view": paper,
        "schemes": [{k: v for k, v in c.items() if not k.startswith("_")} for c in curves],
        "winner_at_500MB": {"layout": best["layout"], "group_size": best["group_size"],
                            "relative_rms": best["at_500MB"]["relative_rms"]},
        "encode_of_winner": encoded,
        "decode_ms": decode,
        "targets": {
            "encode_under_120_s": encoded["wall_s"] < 120,
            "peak_memory_under_4GB": encoded["peak_rss_bytes"] < 4e9,
            "one_view_decoded_under_5_ms": decode["view"]["median_ms"] < 5,
            "one_image_decoded_under_5_ms": decode["image"]["median_ms"] < 5,
            "lower_error_than_paper_at_500MB": best["at_500MB"]["relative_rms"] < paper_rms,
            "paper_error_at_a_third_of_the_size": best["size_for_paper_error_bytes"] <= paper_size / 3,
        },
        "self_rusage_max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }
    (out / "compress.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result["targets"], indent=1))


if __name__ == "__main__":
    main()
