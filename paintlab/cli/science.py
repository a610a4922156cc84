"""``paintlab synth | fit | eval``: a virtual paint's bundle, the fit of f_hom to a bundle, and its values."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from carpaint import bundle as bundle_io
from carpaint import difference, extract, frame, synth
from carpaint.fit import FIT_METHODS, FitOptions, FitResult, fit_samples
from carpaint.fit.objective import ERRORS
from carpaint.fit.staged import WEIGHTINGS
from carpaint.virtual_paint import PRESETS, preset
from paintlab.cli.common import CommandError, Progress, resolution
from store.fit_file import load_fit, save_fit

log = logging.getLogger("paintlab")


def cmd_synth(args) -> int:
    paint = preset(args.preset)
    out = Path(args.output)
    if (out / "manifest.json").exists() and not args.force:
        raise CommandError(f"{out} already holds a bundle; pass --force to overwrite it")
    geometry = synth.dome(args.cameras)
    start = time.perf_counter()
    synth.synthesize(paint, out, geometry=geometry, resolution=args.resolution, noise=args.noise,
                     flakes=not args.no_flakes, seed=args.seed, progress=Progress("synth"))
    n = args.cameras**2
    print(f"wrote {out}: {paint.name}, {args.cameras} cameras x {args.cameras} lights = {n} images at "
          f"{args.resolution[0]}x{args.resolution[1]}, noise {args.noise:.1%}, seed {args.seed} "
          f"({time.perf_counter() - start:.1f} s)")
    return 0


def _truth_report(bundle: bundle_io.Bundle, result: FitResult) -> list[str]:
    """For a bundle written by ``paintlab synth``, the fit's error against the truth."""
    meta = bundle.metadata
    if meta.get("source") != "paintlab synth" or meta.get("paint") not in PRESETS or not result.success:
        return []
    paint = preset(meta["paint"])
    if not meta.get("flakes"):
        paint = paint.without_flakes()
    rng = np.random.default_rng(12345)
    cap = np.deg2rad(70.0)
    wi = frame.uniform_cap_directions(rng, 20000, max_theta_rad=cap)
    wo = frame.uniform_cap_directions(rng, 20000, max_theta_rad=cap)
    truth = paint.mean_brdf(wi, wo)
    error = np.sqrt(np.mean(((result.f_hom(wi, wo) - truth) / truth) ** 2))
    lines = [f"against the virtual paint's truth ({paint.name}, 20000 held-out direction pairs): "
             f"relative RMS error of f_hom {error:.2%}"]
    true_gloss = paint.base.lobes[-1][1]
    fit_gloss = result.brdf.lobes[-1][1]
    lines.append(f"gloss lobe m: fitted {fit_gloss:.4f}, true {true_gloss:.4f} "
                 f"({(fit_gloss - true_gloss) / true_gloss:+.1%})")
    return lines


def report(result: FitResult, seconds: dict[str, float]) -> list[str]:
    lines = [f"fit: {'OK' if result.success else 'FAILED'} ({result.status}) - {result.message}"]
    counts = result.sample_counts
    lines.append(f"samples: S_d {counts.get('S_d', 0)}, S_s {counts.get('S_s', 0)}")
    if result.brdf is not None:
        errors = ", ".join(f"K={k}: {e:.2%}" for k, e in sorted(result.lobe_errors.items()))
        lines.append(f"lobes: K = {result.lobe_count} (held-out error {errors})")
        lines.append(f"  kd = {result.brdf.kd:.4g}")
        for n, (ks, m, f0) in enumerate(result.brdf.lobes, 1):
            name = " (gloss)" if n == result.lobe_count else ""
            lines.append(f"  lobe {n}{name}: ks = {ks:.4g}, m = {m:.4f}, F0 = {f0:.4f}")
        lines.append("training error: " + ", ".join(f"{k} {v:.2%}" for k, v in result.residuals.items()))
        counts = ", ".join(f"{k} {v}" for k, v in result.gloss_samples.items() if v)
        lines.append(f"gloss: from {result.gloss_source} ({counts}), confidence {result.confidence}; held-out "
                     f"error {result.quality['held_out']:.2%} against the data's floor {result.quality['floor']:.2%}")
        if "weighting_held_out" in result.details:
            scores = ", ".join(f"{k} {v:.2%}" for k, v in result.details["weighting_held_out"].items() if v is not None)
            lines.append(f"weighting: {result.details['weighting']} (held-out error weighted by directions: {scores})")
        colour = ", ".join(f"{k} {v:.4f}" for k, v in result.colour_errors.items())
        lines.append(f"colour table: {result.colour.kind} (held-out colour error {colour})")
    lines.append("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in seconds.items()))
    lines.extend(f"warning: {w}" for w in result.warnings)
    return lines


def cmd_fit(args) -> int:
    lobes = args.lobes if args.lobes == "auto" else int(args.lobes)
    options = FitOptions(lobes=lobes, method=args.method, strategy=args.strategy,
                         starts_diffuse=args.starts, starts_gloss=args.starts, seed=args.seed,
                         colour=args.colour, error=args.error, weighting=args.weighting).validate()
    t0 = time.perf_counter()
    bundle = bundle_io.open_bundle(args.bundle)
    samples = extract.extract(bundle, progress=Progress("extract"))
    t1 = time.perf_counter()
    result = fit_samples(samples, options,
                         progress=lambda text: log.info("%s", text))
    t2 = time.perf_counter()
    save_fit(result, args.output)
    lines = report(result, {"extract": t1 - t0, "fit": t2 - t1})
    lines.extend(_truth_report(bundle, result))
    lines.append(f"wrote {args.output}")
    print("\n".join(lines))
    return 0 if result.success else 1


def cmd_eval(args) -> int:
    result = load_fit(args.fit)
    try:
        dirs = np.load(args.dirs, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise CommandError(f"{args.dirs}: cannot read directions ({error})") from None
    if dirs.ndim != 3 or dirs.shape[1:] != (2, 3) or not np.issubdtype(dirs.dtype, np.floating):
        raise CommandError(f"{args.dirs}: expected a float array of shape (N, 2, 3), got {dirs.dtype} "
                           f"{dirs.shape}")
    if not np.isfinite(dirs).all():
        raise CommandError(f"{args.dirs}: directions contain NaN or inf")
    norms = np.linalg.norm(dirs, axis=-1)
    if np.abs(norms - 1).max() > 1e-3:
        raise CommandError(f"{args.dirs}: directions must be unit vectors (norms from {norms.min():.4f} "
                           f"to {norms.max():.4f})")
    values = result.f_hom(frame.normalize(dirs[:, 0]), frame.normalize(dirs[:, 1]))
    np.save(args.output, values.astype(np.float64))
    print(f"wrote {args.output}: {len(values)} RGB values in 1/sr")
    return 0


def cmd_difference(args) -> int:
    out = Path(args.output)
    if (out / "manifest.json").exists() and not args.force:
        raise CommandError(f"{out} already holds a bundle; pass --force to overwrite it")
    source = bundle_io.open_bundle(args.bundle)
    fitted = load_fit(args.fit)
    start = time.perf_counter()
    summary = difference.difference_bundle(source, fitted.f_hom, out, progress=Progress("difference"))
    print(f"wrote {out}: {summary.images} images of the BTF minus f_hom, RMS {summary.rms:.4g} 1/sr "
          f"({summary.relative_rms:.1%} of the BTF's) ({time.perf_counter() - start:.1f} s)")
    return 0


USER_ERRORS: tuple[type[Exception], ...] = ()


def add_commands(sub) -> None:
    p = sub.add_parser("synth", help="write a bundle of a virtual paint")
    p.add_argument("preset", help=f"one of: {', '.join(PRESETS)}")
    p.add_argument("-o", "--output", required=True, help="bundle directory to write")
    p.add_argument("--cameras", type=int, default=151, help="dome positions, each a camera and a flash")
    p.add_argument("--resolution", type=resolution, default=(32, 32), help="N or WxH pixels")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", type=float, default=0.0, help="relative noise per pixel, e.g. 0.02")
    p.add_argument("--no-flakes", action="store_true", help="render the homogeneous part only")
    p.add_argument("--force", action="store_true", help="overwrite an existing bundle")
    p.set_defaults(run=cmd_synth)

    p = sub.add_parser("fit", help="fit the homogeneous model to a bundle")
    p.add_argument("bundle")
    p.add_argument("-o", "--output", required=True, help="FIT.json to write")
    p.add_argument("--lobes", default="auto", choices=["auto", "1", "2", "3"])
    p.add_argument("--method", default=FitOptions.method, choices=list(FIT_METHODS))
    p.add_argument("--strategy", default="staged", choices=["staged", "joint"])
    p.add_argument("--starts", type=int, default=FitOptions.starts_diffuse, help="starts per stage")
    p.add_argument("--colour", default="auto", choices=["auto", "half-diff", "scattered"])
    p.add_argument("--error", default=FitOptions.error, choices=list(ERRORS),
                   help="the fit error (docs/fitting.md, section 2; gamma: unbiased under sparkle)")
    p.add_argument("--weighting", default=FitOptions.weighting, choices=list(WEIGHTINGS),
                   help="sample weights: by pixels, by directions (the dome's density compensated), or auto: "
                        "both, the better held out")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run=cmd_fit)

    p = sub.add_parser("eval", help="evaluate a fitted f_hom at direction pairs")
    p.add_argument("fit", help="FIT.json")
    p.add_argument("dirs", help="DIRS.npy, float (N, 2, 3): [:, 0] = wi, [:, 1] = wo")
    p.add_argument("-o", "--output", required=True, help="VALUES.npy, float (N, 3) RGB in 1/sr")
    p.set_defaults(run=cmd_eval)

    p = sub.add_parser("difference", help="the difference (flake) BTF: a bundle minus a fit's f_hom, as a bundle")
    p.add_argument("bundle")
    p.add_argument("fit", help="FIT.json of the bundle (paintlab fit)")
    p.add_argument("-o", "--output", required=True, help="bundle directory to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing bundle")
    p.set_defaults(run=cmd_difference)
