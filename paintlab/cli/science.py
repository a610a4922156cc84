"""The ``paintlab`` command line (DESIGN.md "Command line").

Errors are one line on stderr and a non-zero exit; long commands show progress on
stderr.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

from carpaint import bundle as bundle_io
from carpaint import extract, frame, synth
from carpaint.fit import FIT_METHODS, FitOptions, FitResult, fit_samples
from carpaint.virtual_paint import PRESETS, preset

log = logging.getLogger("paintlab")


class CommandError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


class Progress:
    """A one-line progress counter on stderr (rewritten in place on a terminal)."""

    def __init__(self, label: str):
        self.label = label
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def __call__(self, done: int, total: int) -> None:
        now = time.monotonic()
        if done != total and now - self.last < (0.2 if self.tty else 5.0):
            return
        self.last = now
        line = f"{self.label}: {done}/{total} ({100 * done / total:.0f}%)"
        if self.tty:
            sys.stderr.write("\r" + line + ("\n" if done == total else ""))
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


def _resolution(text: str) -> tuple[int, int]:
    try:
        parts = [int(v) for v in text.lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or WxH, got {text!r}") from None
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 2:
        raise argparse.ArgumentTypeError(f"expected N or WxH with sides >= 2, got {text!r}")
    return parts[0], parts[1]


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
        colour = ", ".join(f"{k} {v:.4f}" for k, v in result.colour_errors.items())
        lines.append(f"colour table: {result.colour.kind} (held-out colour error {colour})")
    lines.append("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in seconds.items()))
    lines.extend(f"warning: {w}" for w in result.warnings)
    return lines


def cmd_fit(args) -> int:
    lobes = args.lobes if args.lobes == "auto" else int(args.lobes)
    options = FitOptions(lobes=lobes, method=args.method, strategy=args.strategy,
                         starts_diffuse=args.starts, starts_gloss=args.starts, seed=args.seed,
                         colour=args.colour).validate()
    t0 = time.perf_counter()
    bundle = bundle_io.open_bundle(args.bundle)
    samples = extract.extract(bundle, progress=Progress("extract"))
    t1 = time.perf_counter()
    result = fit_samples(samples, options,
                         progress=lambda text: log.info("%s", text))
    t2 = time.perf_counter()
    result.save(args.output)
    lines = report(result, {"extract": t1 - t0, "fit": t2 - t1})
    lines.extend(_truth_report(bundle, result))
    lines.append(f"wrote {args.output}")
    print("\n".join(lines))
    return 0 if result.success else 1


def cmd_eval(args) -> int:
    result = FitResult.load(args.fit)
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


def build_parser(extensions=()) -> argparse.ArgumentParser:
    """The parser of the carpaint commands, plus those that ``extensions`` add to the subparsers."""
    parser = argparse.ArgumentParser(prog="paintlab", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("synth", help="write a bundle of a virtual paint")
    p.add_argument("preset", help=f"one of: {', '.join(PRESETS)}")
    p.add_argument("-o", "--output", required=True, help="bundle directory to write")
    p.add_argument("--cameras", type=int, default=151, help="dome positions, each a camera and a flash")
    p.add_argument("--resolution", type=_resolution, default=(32, 32), help="N or WxH pixels")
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
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run=cmd_fit)

    p = sub.add_parser("eval", help="evaluate a fitted f_hom at direction pairs")
    p.add_argument("fit", help="FIT.json")
    p.add_argument("dirs", help="DIRS.npy, float (N, 2, 3): [:, 0] = wi, [:, 1] = wo")
    p.add_argument("-o", "--output", required=True, help="VALUES.npy, float (N, 3) RGB in 1/sr")
    p.set_defaults(run=cmd_eval)

    from carpaint import process_commands  # imports OpenCV-heavy modules; they need this module's Progress

    process_commands.add_commands(sub, _resolution)
    from carpaint import render_commands  # compress, render

    render_commands.add_commands(sub, _resolution)
    for extend in extensions:
        extend(sub)
    return parser


def main(argv: list[str] | None = None, *, extensions=(), errors: tuple[type[Exception], ...] = ()) -> int:
    """Run a command; ``extensions`` add subcommands, ``errors`` are more user-facing exceptions."""
    parser = build_parser(extensions)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.ERROR,
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    try:
        return args.run(args)
    except (CommandError, bundle_io.BundleError, ValueError, OSError, *errors) as error:
        print(f"paintlab {args.command}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"paintlab {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
