"""Benchmark: the whole processing chain, raw captures to bundle, and where the time goes.

Simulates a session (LED board in 8 poses, exposure series, measurement) of a dome at a
chosen scale, then runs geometric calibration, response curves and ``process_capture``,
timing every stage. Prints raw images per second and the ratio to the simulated
dome's capture rate (its timing model: the time the real dome takes per flash event),
and peak memory, and writes ``bench/results/process.json``.

    .venv/bin/python bench/process.py                      # 40 cameras at 160x120
    .venv/bin/python bench/process.py --cameras 151 --frame 320x240

The capture rate does not depend on frame size, processing does: the ratio is for the
frame size given, and the per-megapixel rate extrapolates it.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from carpaint import geometric, radiometric  # noqa: E402
from carpaint.process import process_capture  # noqa: E402
from carpaint.raw_capture import RawCapture  # noqa: E402
from rig_driver import plan as plans  # noqa: E402
from rig_driver.sim.controller import TimingModel  # noqa: E402
from rig_driver.sim.session import simulate_session  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=40)
    parser.add_argument("--frame", default="160x120")
    parser.add_argument("--resolution", type=int, default=64, help="rectified texels per side")
    parser.add_argument("--output", default=str(ROOT / "bench" / "results" / "process.json"))
    args = parser.parse_args()
    width, height = (int(v) for v in args.frame.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        simulate_session(root, cameras=args.cameras, frame_size=(width, height), texture_resolution=32)
        simulate_s = time.perf_counter() - t0
        stages = {}
        t0 = time.perf_counter()
        boards = [RawCapture(p) for p in sorted(root.glob("led-board-*"))]
        detections, reasons, size = geometric.detect_captures(boards)
        stages["board detection"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        calibration = geometric.calibrate_dome(detections, size)
        stages["geometric calibration"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        curves = radiometric.calibrate_responses(RawCapture(root / "exposure-series"))
        stages["response curves"] = time.perf_counter() - t0
        measurement = RawCapture(root / "measurement")
        t0 = time.perf_counter()
        report = process_capture(measurement, calibration, curves, root / "bundle",
                                 resolution=(args.resolution, args.resolution))
        process_s = time.perf_counter() - t0
    raw = report.raw_images
    rate = raw / process_s
    timing = TimingModel()
    steps = plans.measurement(range(args.cameras)).steps
    capture_s = sum(timing.event_seconds(int(s.flash_quantity), s.exposure_us) for s in steps)
    capture_rate = len(steps) * args.cameras / capture_s
    megapixels = width * height / 1e6
    result = {
        "cameras": args.cameras, "frame": [width, height], "rectified": args.resolution,
        "raw_images": raw, "simulate_seconds": simulate_s,
        "calibration_seconds": stages,
        "process_seconds": process_s, "process_stages_seconds": dict(report.seconds),
        "raw_images_per_second": rate, "raw_megapixels_per_second": rate * megapixels,
        "capture_raw_images_per_second": capture_rate,
        "ratio_to_capture": rate / capture_rate,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "dynamic_range_db": report.dynamic_range_db,
        "images_written": report.images,
    }
    print(f"{args.cameras} cameras at {width}x{height}, rectified {args.resolution}^2: {raw} raw images processed in "
          f"{process_s:.1f} s = {rate:.0f} raw images/s ({rate * megapixels:.1f} Mpx/s)")
    print(f"simulated dome captures {capture_rate:.0f} raw images/s (timing model): processing runs at "
          f"{rate / capture_rate:.2f}x the capture rate at this frame size")
    print("calibration: " + ", ".join(f"{k} {v:.1f} s" for k, v in stages.items()))
    total = sum(report.seconds.values())
    print("process stages: " + ", ".join(f"{k} {v:.2f} s ({v / total:.0%})" for k, v in
                                         sorted(report.seconds.items(), key=lambda kv: -kv[1])))
    print(f"peak RSS {result['peak_rss_mb']:.0f} MB (simulation included)")
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
