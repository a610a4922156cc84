"""``paintlab calibrate-points | calibrate-geometry | calibrate-response | process``.

A measurement session is a directory of captures (what ``paintlab rig
simulate-session`` writes, and what a lab's session looks like):

    SESSION/led-board-0/ .. led-board-N/   the LED board flat (0), then tilted
    SESSION/exposure-series/               the standards at 8 exposures
    SESSION/measurement/                   the BTF measurement

``paintlab process SESSION -o BUNDLE`` calibrates from the session's own calibration
captures; ``--geometry`` and ``--response`` use calibration files made earlier (the
rig's calibration in force), and then CAPTURE may be a measurement capture alone.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np

from carpaint import geometric, radiometric
from carpaint.process import process_capture
from carpaint.raw_capture import RawCapture
from paintlab.cli.common import resolution, stage_progress

USER_ERRORS: tuple[type[Exception], ...] = ()


def _board_captures(paths: list[str | Path]) -> list[RawCapture]:
    return [RawCapture(p).require("led-board") for p in paths]


def _session_parts(root: Path) -> dict:
    boards = sorted(root.glob("led-board-*"), key=lambda p: int(p.name.rsplit("-", 1)[1])
                    if p.name.rsplit("-", 1)[1].isdigit() else 1 << 30)
    return {"boards": boards, "series": root / "exposure-series", "measurement": root / "measurement"}


def cmd_calibrate_points(args) -> int:
    objects, images, size = geometric.load_points(args.points)
    result = geometric.calibrate_points(objects, images, size)
    Path(args.output).write_text(json.dumps(result.to_json(), indent=1))
    K = result.K
    print(f"fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}  k1 {result.dist[0]:.4f}  "
          f"k2 {result.dist[1]:.4f}  RMS {result.rms_px:.3f} px over {len(images)} views -> {args.output}")
    return 0


def _print_geometry(calibration: geometric.DomeCalibration, path) -> None:
    rms = np.array([m.rms_px for m in calibration.cameras.values()])
    print(f"geometry: {len(calibration.cameras)} cameras calibrated, reprojection RMS median {np.median(rms):.3f} px, "
          f"max {rms.max():.3f} px -> {path}")
    for cam, model in calibration.cameras.items():
        if model.status != "ok":
            print(f"  {cam}: {model.status}: {model.message}")
    for cam, why in calibration.failed.items():
        print(f"  {cam}: failed: {why}")


def cmd_calibrate_geometry(args) -> int:
    calibration = geometric.calibrate_from_captures(_board_captures(args.boards), progress=stage_progress("geometry"))
    calibration.save(args.output)
    _print_geometry(calibration, args.output)
    return 0


def _print_responses(curves: dict, path) -> None:
    noise = np.array([c.noise_dn for c in curves.values()])
    print(f"response: {len(curves)} cameras, dark noise median {np.median(noise):.2f} DN -> {path}")


def cmd_calibrate_response(args) -> int:
    capture = RawCapture(args.series).require("exposure-series")
    curves = radiometric.calibrate_responses(capture, method=args.method, progress=stage_progress("response"))
    radiometric.save_responses(args.output, curves)
    _print_responses(curves, args.output)
    return 0


def cmd_process(args) -> int:
    root = Path(args.capture)
    out = Path(args.output)
    if (out / "manifest.json").exists() and not args.force:
        raise ValueError(f"{out} already holds a bundle; use --force to overwrite it")
    session = _session_parts(root)
    measurement = RawCapture(session["measurement"] if session["measurement"].is_dir() else root)
    out.mkdir(parents=True, exist_ok=True)
    calibration_dir = out / "calibration"
    calibration_dir.mkdir(exist_ok=True)
    if args.geometry:
        geometry = geometric.DomeCalibration.load(args.geometry)
        shutil.copyfile(args.geometry, calibration_dir / "geometry.json")
    else:
        boards = args.board or session["boards"]
        if not boards:
            raise ValueError(f"{root}: no LED board captures (led-board-*/); give --geometry GEOMETRY.json or "
                             f"--board BOARD_CAPTURE")
        geometry = geometric.calibrate_from_captures(_board_captures(boards), progress=stage_progress("geometry"))
        geometry.save(calibration_dir / "geometry.json")
        _print_geometry(geometry, calibration_dir / "geometry.json")
    if args.response:
        curves = radiometric.load_responses(args.response)
        shutil.copyfile(args.response, calibration_dir / "response.json")
    else:
        series = Path(args.series) if args.series else session["series"]
        if not series.is_dir():
            raise ValueError(f"{root}: no exposure-series capture; give --response RESPONSE.json or --series DIR")
        curves = radiometric.calibrate_responses(RawCapture(series).require("exposure-series"),
                                                 method=args.method, progress=stage_progress("response"))
        radiometric.save_responses(calibration_dir / "response.json", curves)
        _print_responses(curves, calibration_dir / "response.json")
    report = process_capture(measurement, geometry, curves, out, resolution=args.resolution,
                             progress=stage_progress("measurement"),
                             metadata={"calibration": {"geometry": "calibration/geometry.json",
                                                       "response": "calibration/response.json"}})
    summary = report.to_json()
    (out / "calibration" / "process-report.json").write_text(json.dumps(summary, indent=1))
    print(f"bundle {out}: {report.images} images ({len(report.cameras)} cameras x {len(report.lights)} lights) "
          f"from {report.raw_images} raw images; dynamic range {report.dynamic_range_db:.0f} dB; standards "
          f"agree within {summary['standards_linearity_median']:.1%} (median)")
    for line in report.skipped[:20] + report.warnings[:20]:
        print(f"  {line}", file=sys.stderr)
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("calibrate-points", help="Zhang's method on point correspondences")
    p.add_argument("points", help="POINTS.json laid out as shared/data/zhang1998/zhang1998.json")
    p.add_argument("-o", "--output", required=True, help="CAMERA.json to write")
    p.set_defaults(run=cmd_calibrate_points)

    p = sub.add_parser("calibrate-geometry", help="calibrate the dome's cameras from LED board captures")
    p.add_argument("boards", nargs="+", help="led-board captures, the flat board first")
    p.add_argument("-o", "--output", required=True, help="GEOMETRY.json to write")
    p.set_defaults(run=cmd_calibrate_geometry)

    p = sub.add_parser("calibrate-response", help="camera response curves from an exposure-series capture")
    p.add_argument("series", help="exposure-series capture")
    p.add_argument("-o", "--output", required=True, help="RESPONSE.json to write")
    p.add_argument("--method", default="parametric", choices=list(radiometric.RESPONSE_METHODS))
    p.set_defaults(run=cmd_calibrate_response)

    p = sub.add_parser("process", help="raw capture (or session) to rectified BTF bundle")
    p.add_argument("capture", help="a session directory, or a measurement capture with --geometry/--response")
    p.add_argument("-o", "--output", required=True, help="bundle directory to write")
    p.add_argument("--geometry", help="GEOMETRY.json (default: calibrate from the session's led-board-*)")
    p.add_argument("--response", help="RESPONSE.json (default: calibrate from the session's exposure-series)")
    p.add_argument("--board", nargs="+", help="led-board captures to calibrate from, the flat board first")
    p.add_argument("--series", help="exposure-series capture to calibrate from")
    p.add_argument("--method", default="parametric", choices=list(radiometric.RESPONSE_METHODS),
                   help="response-curve method when calibrating")
    p.add_argument("--resolution", type=resolution, default=(64, 64), help="rectified N or WxH texels")
    p.add_argument("--force", action="store_true", help="overwrite an existing bundle")
    p.set_defaults(run=cmd_process)
