"""Speed against accuracy of radiometric calibration: the three response methods.

    .venv/bin/python bench/response.py [--cameras 20] [--size 160x120] [--out bench/results]

Simulates the exposure series of a dome of ``--cameras`` cameras (rig_driver.sim: a
gamma response per camera and channel, gamma in [0.85, 1.15], shot, dark and read noise,
12 bits), recovers every camera's response with each method of
``carpaint.radiometric.RESPONSE_METHODS`` and compares it with the truth
(DN / 4095)^(1 / gamma), both normalised at the curve's saturation level, over 40..4000 DN:
RMS and max relative error across cameras, channels and DN. Times: the fit per camera
(``fit_response`` on frames already in memory) and a whole ``calibrate_responses`` run
(reading the capture included). Writes ``response.json`` and ``response.png`` (error of
the inverse against DN, log-x, median and max over cameras and channels per method; time
per camera as bars).

The simulator's response is a gamma curve, which is exactly the parametric method's
family: its accuracy here is the best case, not what a real camera with a toe or a
shoulder would give. The OpenCV methods work on 8-bit data (DN >> 4).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from carpaint.radiometric import RESPONSE_METHODS, calibrate_responses, fit_response  # noqa: E402
from carpaint.raw_capture import RawCapture  # noqa: E402
from rig_driver.sim.session import simulate_session  # noqa: E402

DN = np.arange(40, 4001)


def relative_errors(curves: dict, gammas: dict) -> np.ndarray:
    """(cameras, 3, len(DN)) signed relative error of the normalised inverse."""
    errors = []
    for camera, curve in curves.items():
        truth = (np.arange(4096) / 4095.0)[None, :] ** (1.0 / gammas[camera][:, None])
        truth = truth / truth[:, curve.saturation_dn][:, None]
        errors.append(curve.inverse[:, DN] / truth[:, DN] - 1.0)
    return np.array(errors)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=20)
    parser.add_argument("--size", default="160x120", help="frame size W x H")
    parser.add_argument("--out", default="bench/results")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    with tempfile.TemporaryDirectory() as workdir:
        root = Path(workdir)
        start = time.perf_counter()
        truth = simulate_session(root, cameras=args.cameras, frame_size=(width, height), lights=range(1), poses=1,
                                 skip=lambda step: step.kind != "exposure-series")
        print(f"simulated {args.cameras} cameras at {width} x {height} in {time.perf_counter() - start:.1f} s",
              flush=True)
        gammas = {c["id"]: np.array(c["response_gamma"]) for c in truth["cameras"]}
        capture = RawCapture(root / "exposure-series").require("exposure-series")
        stacks = [capture.frames(step) for step in capture.steps]  # (C, H, W, 3) per step, in memory
        results = {}
        for method in RESPONSE_METHODS:
            fit_s, curves = [], {}
            for n, camera in enumerate(capture.cameras):
                images = [stack[n] for stack in stacks]
                exposure_s = [capture.exposure_us(step, n) * 1e-6 for step in capture.steps]
                start = time.perf_counter()
                curves[camera] = fit_response(images, exposure_s, method=method, camera=camera)
                fit_s.append(time.perf_counter() - start)
            start = time.perf_counter()
            streamed = calibrate_responses(capture, method=method)
            calibrate_s = time.perf_counter() - start
            assert all(np.array_equal(streamed[c].inverse, curves[c].inverse) for c in curves)
            error = relative_errors(curves, gammas)
            magnitude = np.abs(error).reshape(-1, DN.size)
            results[method] = {
                "fit_s_per_camera_median": float(np.median(fit_s)),
                "calibrate_responses_s": calibrate_s,
                "rms_relative_error": float(np.sqrt(np.mean(error**2))),
                "max_relative_error": float(np.abs(error).max()),
                "max_relative_error_100_4000_dn": float(np.abs(error[..., DN >= 100]).max()),
                "noise_dn": [round(curves[c].noise_dn, 3) for c in curves],
                "error_vs_dn": {"median": np.median(magnitude, axis=0)[::20].round(5).tolist(),
                                "max": magnitude.max(axis=0)[::20].round(5).tolist()},
                "_magnitude": magnitude,
            }

    print(f"\n{'method':<11} {'fit s/camera':>12} {'calibrate s':>12} {'RMS rel err':>12} {'max rel err':>12} "
          f"{'max >=100 DN':>13}")
    for method, r in results.items():
        print(f"{method:<11} {r['fit_s_per_camera_median']:12.3f} {r['calibrate_responses_s']:12.2f} "
              f"{r['rms_relative_error']:12.4f} {r['max_relative_error']:12.4f} "
              f"{r['max_relative_error_100_4000_dn']:13.4f}")
    noise = np.array(results["parametric"]["noise_dn"])
    print(f"\ndark noise estimate: {noise.min():.2f} .. {noise.max():.2f} DN (median {np.median(noise):.2f}); "
          "the truth is 1.5 DN read noise plus 3 e- dark noise through the response, ~1.5-1.9 DN")

    fig, (ax, bars) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [2.2, 1]})
    for method, r in results.items():
        magnitude = r.pop("_magnitude")
        line, = ax.plot(DN, np.median(magnitude, axis=0), label=f"{method} (median)")
        ax.plot(DN, magnitude.max(axis=0), color=line.get_color(), alpha=0.45, lw=0.8, label=f"{method} (max)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("DN")
    ax.set_ylabel("|relative error| of the normalised inverse")
    ax.set_title(f"{args.cameras} cameras x 3 channels, {width} x {height} px, 8 exposures")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    names = list(results)
    bars.bar(names, [results[m]["fit_s_per_camera_median"] for m in names], color=["C0", "C1", "C2"])
    bars.set_ylabel("fit time per camera (s)")
    bars.set_title("time")
    fig.tight_layout()
    fig.savefig(out / "response.png", dpi=120)

    summary = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "session": {"cameras": args.cameras, "frame_size": [width, height], "exposures_us": [
            s.exposure_us for s in capture.steps]},
        "error_dn_range": [int(DN[0]), int(DN[-1])],
        "error_vs_dn_at": DN[::20].tolist(),
        "methods": results,
    }
    (out / "response.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {out / 'response.json'} and {out / 'response.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
