"""The renderer against Mitsuba 3 (noise against time), the flake term's model selection, accuracy, previews.

    .venv/bin/python bench/render.py [--out bench/results] [--docs docs/images] [--only noise,lod,accuracy,previews]

* ``noise``: the sphere (64 x 64) with silver-metallic's f_hom under both maps, rendered by
  ours (Sobol', balance heuristic, 2 processes) and Mitsuba 3 (LLVM, its ``direct``
  integrator, independent sampler and power heuristic, all cores) at 4 ... 256 spp; RMSE
  against a long reference (the mean of both renderers at 2048 spp, other seeds), and wall
  times (Mitsuba's first, compiling render excluded). Does ours reach Mitsuba's noise at
  no more than Mitsuba's time, or by what factor does it miss? Chart ``render.png``.
* ``lod``: "model no more than the scene needs": the distant view (``sphere-far``) with the
  flake term evaluated at every level against replaced by its average where the footprint
  covers a 16-texel square or more; time and the error of the cheaper image.
* ``accuracy``: every flake preset, both maps, the fitted + compressed model against the
  virtual paint in a close-up (``carpaint.render.accuracy``), and the fitted f_hom at a
  distance against the exact mean; difference images into ``--docs``.
* ``previews``: each preset on the sphere and the panel under both maps, tone-mapped
  through a response curve measured (``carpaint.radiometric.fit_response``) from a simulated
  exposure series, into ``--docs``.

The machine is shared: the load average before and after is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from carpaint import bundle as bundle_io  # noqa: E402
from carpaint import extract, radiometric, synth  # noqa: E402
from carpaint.fit import FitOptions, FitResult, fit_samples  # noqa: E402
from carpaint.render import accuracy, envmap, integrator, tonemap  # noqa: E402
from carpaint.render import mitsuba_check as mc  # noqa: E402
from carpaint.render.bsdf import CarPaintBSDF  # noqa: E402
from carpaint.render.scene import scene  # noqa: E402
from carpaint.virtual_paint import PRESETS, preset  # noqa: E402

FLAKE_PRESETS = ("silver-metallic", "dark-blue-metallic", "green-blue-pearl")
SPPS = (4, 16, 64, 256)
REFERENCE_SPP = 2048


def _rmse(a, b) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def noise_against_time(out: Path) -> dict:
    paint = preset("silver-metallic")
    colour = mc.GridColour.from_half_diff(paint.colour)
    ours_bsdf = CarPaintBSDF(paint.base, colour)
    sc = scene("sphere").with_resolution((64, 64))
    results = {}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, env_name in zip(axes, envmap.ENVIRONMENTS, strict=True):
        env = envmap.environment(env_name)
        mc.render_mitsuba(sc, env, mc.bsdf_dict(paint.base, colour), spp=4, seed=99)  # compile the kernels
        reference = 0.5 * (integrator.render(sc, ours_bsdf, env, spp=REFERENCE_SPP, seed=1000, processes=2).image
                           + mc.render_mitsuba(sc, env, mc.bsdf_dict(paint.base, colour), spp=REFERENCE_SPP,
                                               seed=1001))
        rows = {"ours": [], "mitsuba": []}
        for spp in SPPS:
            r = integrator.render(sc, ours_bsdf, env, spp=spp, seed=spp, processes=2)
            rows["ours"].append({"spp": spp, "seconds": r.seconds, "rmse": _rmse(r.image, reference)})
            t0 = time.perf_counter()
            image = mc.render_mitsuba(sc, env, mc.bsdf_dict(paint.base, colour), spp=spp, seed=spp + 1)
            rows["mitsuba"].append({"spp": spp, "seconds": time.perf_counter() - t0, "rmse": _rmse(image, reference)})
            print(f"  {env_name} {spp:4d} spp: ours {rows['ours'][-1]['seconds']:.2f} s RMSE "
                  f"{rows['ours'][-1]['rmse']:.4f}; Mitsuba {rows['mitsuba'][-1]['seconds']:.2f} s RMSE "
                  f"{rows['mitsuba'][-1]['rmse']:.4f}", flush=True)
        # Time ours needs for each Mitsuba noise level (log-log interpolation of our curve).
        t_ours = np.log([r["seconds"] for r in rows["ours"]])
        e_ours = np.log([r["rmse"] for r in rows["ours"]])
        verdicts = []
        for m in rows["mitsuba"]:
            needed = float(np.exp(np.interp(-np.log(m["rmse"]), -e_ours, t_ours)))
            verdicts.append({"spp": m["spp"], "mitsuba_s": m["seconds"], "mitsuba_rmse": m["rmse"],
                             "ours_s_for_that_rmse": needed, "time_ratio": needed / m["seconds"]})
        results[env_name] = {"rows": rows, "at_mitsuba_noise": verdicts}
        for name, style in (("ours", "o-"), ("mitsuba", "s--")):
            ax.loglog([r["seconds"] for r in rows[name]], [r["rmse"] for r in rows[name]], style, label=name)
        ax.set_title(f"sphere 64x64, silver f_hom, {env_name}")
        ax.set_xlabel("wall time (s)")
        ax.set_ylabel("RMSE against the reference")
        ax.grid(alpha=0.3, which="both")
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "render.png", dpi=120)
    return results


def _fit(paint_name: str, workdir: Path) -> FitResult:
    root = workdir / f"{paint_name}-bundle"
    synth.synthesize(preset(paint_name), root, geometry=synth.dome(40), resolution=(32, 32), seed=1)
    return fit_samples(extract.extract(bundle_io.open_bundle(root)), FitOptions())


def level_of_detail(workdir: Path, fits: dict) -> dict:
    paint = preset("silver-metallic")
    full, _, _ = accuracy.model_and_truth(paint, fits["silver-metallic"], workdir / "lod", views=60, side=64,
                                          texel_m=1e-4)
    flakes = full.flakes
    sc = scene("sphere-far").with_resolution((96, 96))
    env = envmap.environment("sunny")
    out = {}
    for label, cutoff in (("every level", float("inf")), ("average from a 16-texel footprint", 4.0)):
        flakes.average_from_level = cutoff
        r = integrator.render(sc, full, env, spp=64, seed=5, processes=2)
        out[label] = r
    flakes.average_from_level = flakes.level_count - 1
    a, b = out["every level"].image, out["average from a 16-texel footprint"].image
    mask = accuracy.visible_within_cap(sc, max_theta_deg=90.0)
    la, lb = a @ envmap.LUMINANCE, b @ envmap.LUMINANCE
    return {"scene": "sphere-far", "resolution": [96, 96], "spp": 64,
            "seconds": {k: v.seconds for k, v in out.items()},
            "speed_up": out["every level"].seconds / out["average from a 16-texel footprint"].seconds,
            "mean_relative_difference": float(np.mean(np.abs(lb - la)[mask] / la[mask])),
            "signed_relative_difference": float(np.mean((lb - la)[mask] / la[mask]))}


def accuracy_study(workdir: Path, fits: dict, docs: Path) -> dict:
    out = {}
    for name in FLAKE_PRESETS:
        paint = preset(name)
        model, truth, info = accuracy.model_and_truth(paint, fits[name], workdir / f"acc-{name}", views=60, side=32)
        hom = CarPaintBSDF.from_fit(fits[name])
        mean_truth = CarPaintBSDF.from_virtual_paint(paint, lambda wi, wo, where, layer=paint.flakes:
                                                     layer.mean_brdf(wi, wo))
        for env_name in envmap.ENVIRONMENTS:
            env = envmap.environment(env_name)
            close = accuracy.compare(scene("sphere").with_resolution((48, 48)), model, truth, env, spp=256,
                                     texel_m=1e-3, processes=2)
            far = accuracy.compare(scene("sphere").with_resolution((48, 48)), hom, mean_truth, env, spp=128,
                                   processes=2)
            out[f"{name}/{env_name}"] = {
                "close_up_whole_model": {"mean_relative_error": close.mean_relative_error,
                                         "signed": close.signed_relative_error,
                                         "error_of_mean": close.error_of_mean, "structure": close.structure},
                "distant_f_hom_vs_exact_mean": {"mean_relative_error": far.mean_relative_error,
                                                "signed": far.signed_relative_error,
                                                "error_of_mean": far.error_of_mean, "structure": far.structure}}
            print(f"  {name} {env_name}: close-up {close.mean_relative_error:.3f} (signed "
                  f"{close.signed_relative_error:+.3f}, of the mean {close.error_of_mean:+.3f}, structure "
                  f"{close.structure:.2f}); distant f_hom "
                  f"{far.mean_relative_error:.3f} (structure {far.structure:.2f})", flush=True)
            if env_name == "overcast":
                ex = tonemap.auto_exposure(close.truth)
                fig, ax = plt.subplots(1, 3, figsize=(9, 3.2))
                ax[0].imshow(tonemap.filmic(close.truth, exposure=ex))
                ax[0].set_title("virtual paint (truth)")
                ax[1].imshow(tonemap.filmic(close.model, exposure=ex))
                ax[1].set_title("fitted + compressed")
                im = ax[2].imshow(close.difference, cmap="RdBu_r", vmin=-0.3, vmax=0.3)
                ax[2].set_title("relative difference")
                fig.colorbar(im, ax=ax[2], fraction=0.046)
                for a in ax:
                    a.axis("off")
                fig.tight_layout()
                fig.savefig(docs / f"accuracy-{name}.png", dpi=100)
                plt.close(fig)
    return out


def measured_response() -> radiometric.ResponseCurve:
    """A response curve calibrated by our own code from a simulated exposure series (gamma 0.9 sensor)."""
    rng = np.random.default_rng(0)
    radiance = np.geomspace(1e-3, 1.0, 64 * 64 * 3).reshape(64, 64, 3)
    rng.shuffle(radiance.reshape(-1))
    exposures = [1 / 1000, 1 / 250, 1 / 60, 1 / 15, 1 / 4, 1.0]
    frames = []
    for t in exposures:
        signal = np.clip(radiance * t * 4 + rng.normal(0, 2e-4, radiance.shape), 0, 1)
        frames.append(np.round(4095 * signal ** 0.9).astype(np.uint16))
    return radiometric.fit_response(frames, exposures, camera="preview")


def previews(docs: Path, fits: dict, workdir: Path) -> list[str]:
    """Each preset's fitted model (with its compressed flakes) on the sphere and the panel, both maps."""
    curve = measured_response()
    written = []
    for name in PRESETS:
        paint = preset(name)
        if name not in fits:
            fits[name] = _fit(name, workdir)
        if paint.flakes is not None:
            bsdf, _, _ = accuracy.model_and_truth(paint, fits[name], workdir / f"preview-{name}", views=60, side=64,
                                                  texel_m=1e-4)
        else:
            bsdf = CarPaintBSDF.from_fit(fits[name])
        tiles = []
        for scene_name in ("sphere", "panel"):
            for env_name in envmap.ENVIRONMENTS:
                sc = scene(scene_name).with_resolution((160, 120) if scene_name == "panel" else (120, 120))
                image = integrator.render(sc, bsdf, envmap.environment(env_name), spp=32, seed=1, processes=2).image
                tiles.append((f"{scene_name}, {env_name}", tonemap.through_response(
                    image, curve, exposure=0.8 * tonemap.auto_exposure(image))))
        fig, axes = plt.subplots(1, 4, figsize=(13, 3.1), gridspec_kw={"width_ratios": [1, 1, 4 / 3, 4 / 3]})
        for ax, (title, tile) in zip(axes, tiles, strict=True):
            ax.imshow(tile)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
        fig.suptitle(f"{name}: fitted model" + (" + compressed flakes" if paint.flakes is not None else ""))
        fig.tight_layout()
        path = docs / f"preview-{name}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))
        print(f"  preview {path}", flush=True)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="bench/results")
    parser.add_argument("--docs", default="docs/images")
    parser.add_argument("--only", default="noise,lod,accuracy,previews")
    args = parser.parse_args()
    out, docs = Path(args.out), Path(args.docs)
    out.mkdir(parents=True, exist_ok=True)
    docs.mkdir(parents=True, exist_ok=True)
    parts = set(args.only.split(","))
    path = out / "render.json"
    result = json.loads(path.read_text()) if path.exists() else {}
    result["machine"] = {"cores": os.cpu_count(), "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        fits = {}
        if parts & {"lod", "accuracy", "previews"}:
            for name in FLAKE_PRESETS:
                fits[name] = _fit(name, work)
        if "noise" in parts:
            print("noise against time:", flush=True)
            result["noise_against_time"] = noise_against_time(out)
        if "lod" in parts:
            result["flake_term_average"] = level_of_detail(work, fits)
            print(f"  distant view: {result['flake_term_average']}", flush=True)
        if "accuracy" in parts:
            print("accuracy:", flush=True)
            result["accuracy"] = accuracy_study(work, fits, docs)
        if "previews" in parts:
            print("previews:", flush=True)
            result["previews"] = previews(docs, fits, work)
    result["machine"]["load_after"] = os.getloadavg()
    path.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
