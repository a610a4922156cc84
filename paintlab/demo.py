"""``paintlab demo``: the whole lab on one machine, on embedded defaults, with a measurement run end to end.

What runs (each a real process, as in production, on loopback):

- the simulated dome: ``paintlab rig sim`` (a Modbus TCP controller and virtual cameras
  that spool frames) and ``paintlab rig daemon`` driving it;
- local workers: ``paintlab worker`` on the jobs table (no Redis), and ``paintlab scheduler``
  for scheduled reprocessing;
- the server, in this process: the REST API, live events, the dashboard, and the rig
  monitor that follows the daemon and hands a finished capture to the pipeline.

Then, as a technician would, it calibrates the dome (the LED board in eight poses and an
exposure series, rendered by the same simulator, calibrated and uploaded as the rig's
calibration in force; the server is told all along through a calibration run, so the rig's
page shows it in progress) and starts one measurement through the API; progress is printed
here and shown live on the dashboard. At the end it prints the material's URL, the fit's
error and where the logs are; a failure prints its cause, the log to read and what to do
next. Ctrl-C stops everything; ``--exit-after`` stops once the measurement has ended
(exit status 0 with a fitted material, 1 without).

The simulated dome renders its frames in worker processes (``--render-workers``, niced),
so its controller answers Modbus within milliseconds even while both cores are busy; the
daemon's Modbus reply timeout (``--reply-timeout``) still allows for a loaded machine, and
a link that stops answering suspends the capture for up to ``--link-lost-timeout``
before it fails (a failed capture resumes from its journal: the Resume button, or
``POST /api/v1/measurements/{id}/resume``).

Everything lives under one data directory (``--data-dir``; by default ``demo/`` in the
paintlab data directory), which is emptied at the start of each run.

The command's parser, its options and their checks are here, so that ``paintlab --help`` and
``paintlab demo --help`` load neither the server nor the database; what runs is
:mod:`paintlab.demo_lab`, imported when the command runs (named ``"module:function"``, as the
server's and the workers' commands are).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path


class DemoError(RuntimeError):
    """The demo could not start or run; the message says why."""


MIN_CAMERAS, MAX_CAMERAS = 1, 151  # see check_options


@dataclass
class DemoOptions:
    host: str = "127.0.0.1"
    port: int = 8000
    data_dir: Path | None = None
    cameras: int = 40  # a sparse dome that fits fast; every count from 1 to 151 reaches a fitted material
    frame: str = "160x120"  # the smallest frame the board detection calibrates from
    workers: int = 2
    timing_scale: float = 0.25  # the controller's delays, against a real dome's
    measure: bool = True
    reply_timeout_s: float = 2.0  # the daemon's Modbus reply timeout
    link_lost_timeout_s: float = 60.0  # how long a capture waits, suspended, for a silent controller
    render_workers: int = 2  # the simulated cameras' render processes
    exit_after: bool = False  # stop once the measurement has ended
    lights: int | None = None  # measure lights 0..N-1 only (tests: a reduced measurement); default all


def check_options(options: DemoOptions) -> None:
    """Refuse what the demo cannot take to a fitted material, with the reason. Every camera count
    from 1 to 151 does (tried: 1, 2, 4, 6, 12 and 40 reach a fitted model; the fit falls back to
    edge highlights for its gloss lobe on sparse domes, docs/fitting.md)."""
    cameras = options.cameras
    if cameras < MIN_CAMERAS:
        raise DemoError(f"--cameras {cameras}: the demo needs at least {MIN_CAMERAS} camera (with its flash) to "
                        f"measure anything")
    if cameras > MAX_CAMERAS:
        raise DemoError(f"--cameras {cameras}: the dome has {MAX_CAMERAS} camera positions; the demo measures "
                        f"{MIN_CAMERAS} to {MAX_CAMERAS}")
    if options.lights is not None and not 1 <= options.lights <= cameras:
        raise DemoError(f"--lights {options.lights}: the simulated dome has {cameras} lights (one flash per "
                        f"camera); measure 1 to {cameras} of them, or raise --cameras")
    for flag, value, low in (("--workers", options.workers, 1), ("--render-workers", options.render_workers, 0)):
        if value < low:
            raise DemoError(f"{flag} {value}: at least {low}")
    for flag, value in (("--reply-timeout", options.reply_timeout_s),
                        ("--link-lost-timeout", options.link_lost_timeout_s)):
        if not (value > 0 and math.isfinite(value)):
            raise DemoError(f"{flag} {value}: a positive number of seconds")
    if not (options.timing_scale >= 0 and math.isfinite(options.timing_scale)):
        raise DemoError(f"--timing-scale {options.timing_scale}: a factor of 0 (no hardware delays) or more on "
                        f"the real dome's delays")


def options_of(args: argparse.Namespace) -> DemoOptions:
    return DemoOptions(host=args.host, port=args.port, data_dir=args.data_dir, cameras=args.cameras,
                       workers=args.workers, measure=not args.no_measurement, exit_after=args.exit_after,
                       lights=args.lights, reply_timeout_s=args.reply_timeout,
                       link_lost_timeout_s=args.link_lost_timeout, timing_scale=args.timing_scale,
                       render_workers=args.render_workers)


def add_commands(sub) -> None:
    p = sub.add_parser("demo", help="the whole lab on embedded defaults: server, dashboard, local workers, the "
                                    "simulated dome, and one measurement end to end",
                       description="The whole lab on one machine: the server and dashboard, local workers, the "
                                   "simulated dome and its rig daemon; it calibrates the dome and measures one "
                                   "material to a fitted model. The knobs below tune the simulated dome and the "
                                   "daemon's link to it; the defaults reach a fitted material on a busy 2-core "
                                   "machine.")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="port to serve on (default 8000)")
    p.add_argument("--data-dir", type=Path, help="where the demo keeps everything (emptied at start; default "
                                                  "demo/ in the paintlab data directory)")
    p.add_argument("--cameras", type=int, default=40,
                   help=f"cameras (and flashes) of the simulated dome, {MIN_CAMERAS} to {MAX_CAMERAS} (default 40; "
                        f"fewer is faster, with a less accurate fit)")
    p.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    p.add_argument("--no-measurement", action="store_true", help="calibrate and serve, but start no measurement")
    p.add_argument("--exit-after", action="store_true",
                   help="stop once the measurement has ended: exit status 0 with a fitted material, 1 without")
    p.add_argument("--lights", type=int, help="measure with lights 0..N-1 only (default: every light)")
    p.add_argument("--reply-timeout", type=float, default=2.0,
                   help="the rig daemon's Modbus reply timeout [s] (default 2.0: the simulated controller answers "
                        "in milliseconds, this leaves room for a loaded machine)")
    p.add_argument("--link-lost-timeout", type=float, default=60.0,
                   help="how long a capture waits, suspended, for a controller that stopped answering before it "
                        "fails (then Resume continues it from its journal) [s] (default 60)")
    p.add_argument("--timing-scale", type=float, default=0.25,
                   help="the simulated controller's hardware delays against a real dome's (default 0.25)")
    p.add_argument("--render-workers", type=int, default=2,
                   help="processes rendering the simulated cameras' frames, at a lower priority than the "
                        "controller (default 2)")
    p.set_defaults(run="paintlab.demo_lab:run")


USER_ERRORS = (DemoError,)
