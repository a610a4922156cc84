"""``paintlab rig sim | run | daemon``: the simulated dome, one capture run, the daemon."""

from __future__ import annotations

import asyncio
import json
import logging
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from rig_driver import plan as plans
from rig_driver.cameras import SpoolCameraArray
from rig_driver.capture import CaptureStore
from rig_driver.controller import ControllerClient, ControllerError
from rig_driver.daemon import RigDaemon
from rig_driver.engine import Engine, EngineOptions
from rig_driver.modbus import LinkError, ModbusLink
from rig_driver.sim.cameras import RenderPool, VirtualCameraArray
from rig_driver.sim.control import ControlServer
from rig_driver.sim.control import request as control_request
from rig_driver.sim.controller import SimulatedController, TimingModel
from rig_driver.sim.dome import SimulatedDome
from rig_driver.sim.faultfile import fresh_plan, load_fault_file
from rig_driver.sim.server import rtu_server, tcp_server
from rig_driver.sim.session import simulate_session
from rig_driver.states import RigState

log = logging.getLogger("paintlab.rig")
USER_ERRORS = (ControllerError, LinkError)


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _frame_size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    if not (w.isdigit() and h.isdigit()):
        raise ValueError(f"expected WxH, got {text!r}")
    return int(w), int(h)


async def _sim(args) -> int:
    _log_levels(args)
    faults = load_fault_file(args.faults) if args.faults else None  # a FaultFileError: one line, exit status 2
    array_kwargs = dict(cameras=args.cameras, frame_size=_frame_size(args.frame), paint=args.paint, seed=args.seed,
                        spool=args.spool)
    cameras = VirtualCameraArray(**array_kwargs)
    if faults is not None:
        cameras.faults = faults.camera_faults()
    pool = None
    if args.render_workers > 0:
        pool = RenderPool(array_kwargs, workers=args.render_workers, niceness=args.render_nice)
        await asyncio.to_thread(pool.start)  # the workers build their arrays before the controller serves
        cameras.attach(pool)

    def controller() -> SimulatedController:  # each power-up: a new boot identity, the fault plan counted afresh
        return SimulatedController(light_count=args.cameras, timing=TimingModel(scale=args.timing_scale),
                                   faults=fresh_plan(faults), on_trigger=cameras.on_trigger, on_abort=cameras.discard)

    if args.rtu:
        dome = SimulatedDome(controller, lambda c: rtu_server(c, args.rtu, args.baudrate))
        where = f"rtu://{args.rtu}?baudrate={args.baudrate}"
    else:
        host, port = _host_port(args.tcp)
        dome = SimulatedDome(controller, lambda c: tcp_server(c, host, port))
        where = f"tcp://{host}:{port}"
    if args.truth:  # written now, after every trigger, and at exit: a killed simulator still has its truth
        Path(args.truth).mkdir(parents=True, exist_ok=True)
        cameras.truth_file = Path(args.truth) / "simulator-truth.json"
        cameras.write_truth()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await dome.power_on()  # returns once it listens: the line below means "ready"
    control = None
    if args.control:
        control = ControlServer(dome)
        await control.start(*_host_port(args.control))
    print(f"simulated dome: {args.cameras} cameras, controller at {where}, frames to {args.spool}"
          + (f", faults from {args.faults}" if args.faults else "")
          + (f", control port {args.control}" if args.control else ""), flush=True)
    await stop.wait()
    if args.truth:
        cameras.write_truth()
    if control is not None:
        await control.close()
    await dome.power_off()
    if pool is not None:
        pool.close()
    return 0


async def _sim_control(args) -> int:
    message: dict = {"cmd": args.verb}
    if args.verb in ("trip", "clear"):
        if not args.interlock:
            raise ValueError(f"sim-control {args.verb}: which interlock? door, temperature or capacitor")
        message["interlock"] = args.interlock
        if args.verb == "trip" and args.for_s is not None:
            message["for_s"] = args.for_s
    elif args.interlock:
        raise ValueError(f"sim-control {args.verb} takes no interlock")
    if args.verb == "power-cycle":
        message["off_s"] = args.off
    if args.verb == "outage":
        message["for_s"] = 2.0 if args.for_s is None else args.for_s
        message["mode"] = args.mode
    host, port = _host_port(args.control)
    try:
        reply = await control_request(host, port, message, timeout_s=10.0 + args.off + (args.for_s or 0.0))
    except (OSError, TimeoutError) as error:
        raise OSError(f"no simulator control port answers at {host}:{port} ({error})") from None
    print(json.dumps(reply))
    return 0 if reply.get("ok") else 1


def _plan(args) -> plans.Plan:
    if args.plan == "measurement":
        lights = range(args.lights if args.lights is not None else args.cameras)
        return plans.measurement(lights)
    return plans.PLANS[args.plan]()


def _controller(args) -> ControllerClient:
    return ControllerClient(ModbusLink.from_url(args.controller, timeout_s=args.timeout))


def _cameras(args) -> SpoolCameraArray:
    return SpoolCameraArray(args.spool, tuple(f"c{n:03d}" for n in range(args.cameras)))


def _options(args) -> EngineOptions:
    return EngineOptions(link_lost_timeout_s=args.link_lost_timeout)


def _log_levels(args) -> None:
    """The host's own log (faults, retries, suspensions) at INFO; pymodbus's frame dumps only when asked."""
    logging.getLogger("rig_driver").setLevel(logging.INFO)
    logging.getLogger("pymodbus").setLevel(logging.DEBUG if args.trace_modbus else logging.CRITICAL)


async def _run(args) -> int:
    _log_levels(args)
    engine = Engine(_controller(args), _cameras(args), CaptureStore(args.capture), _plan(args),
                    rig={"controller": args.controller}, options=_options(args),
                    emit=lambda event: print(json.dumps(event), file=sys.stderr, flush=True) if args.events else None)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, engine.abort)
    try:
        report = await engine.run()
    finally:
        engine.controller.close()
    print(f"capture {args.capture}: {report.status} - {report.message} ({report.steps_this_run} steps this run, "
          f"{report.retries} retries, {report.suspensions} suspensions, {report.seconds:.1f} s)")
    return 0 if report.status == RigState.complete else 1


async def _daemon(args) -> int:
    _log_levels(args)
    daemon = RigDaemon(_controller(args), _cameras(args), Path(args.captures), rig={"controller": args.controller},
                       options=_options(args))
    host, port = _host_port(args.listen)
    server = await daemon.serve(host, port)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    print(f"rig daemon listening on {host}:{port} (JSON lines), controller {args.controller}", flush=True)
    await stop.wait()
    if daemon.engine is not None:
        daemon.engine.abort()
        if daemon.run_task:
            await daemon.run_task
    server.close()
    daemon.close_clients()
    await server.wait_closed()
    return 0


def _simulate_session(args) -> int:
    bars: dict[str, Callable[[int, int], None]] = {}  # args.progress: the command line's progress factory
    simulate_session(args.session, cameras=args.cameras, frame_size=_frame_size(args.frame), paint=args.paint,
                     poses=args.poses, seed=args.seed, measurement=not args.calibration_only,
                     progress=lambda plan, done, total: bars.setdefault(plan, args.progress(plan))(done, total))
    measured = "" if args.calibration_only else f", measurement of {args.cameras} lights"
    print(f"session {args.session}: {args.poses} board poses, exposure series{measured}; truth in "
          f"{args.session}/simulator-truth.json")
    return 0


def add_commands(sub) -> None:
    rig = sub.add_parser("rig", help="drive the dome, or simulate it").add_subparsers(dest="rig_command",
                                                                                      metavar="RIG_COMMAND")

    def common(p):
        p.add_argument("--controller", required=True, help="tcp://host:port or rtu:///dev/ttyX?baudrate=115200")
        p.add_argument("--spool", required=True, help="where the cameras deliver frames")
        p.add_argument("--cameras", type=int, default=151)
        p.add_argument("--timeout", type=float, default=0.5, help="Modbus reply timeout [s] (default 0.5)")
        p.add_argument("--link-lost-timeout", type=float, default=60.0,
                       help="how long a capture waits, suspended, for a controller that stopped answering before "
                            "it fails (resumable from its journal) [s] (default 60)")
        p.add_argument("--trace-modbus", action="store_true", help="log pymodbus's frame dumps and errors")

    p = rig.add_parser("sim", help="the simulated dome: controller over Modbus, virtual camera array")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--tcp", help="HOST:PORT to serve Modbus TCP on")
    where.add_argument("--rtu", help="serial device (a pty) to serve Modbus RTU on")
    p.add_argument("--baudrate", type=int, default=115200)
    p.add_argument("--spool", required=True, help="directory the virtual cameras deliver frames into")
    p.add_argument("--cameras", type=int, default=151)
    p.add_argument("--frame", default="48x36", help="sensor size WxH")
    p.add_argument("--paint", default="silver-metallic")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timing-scale", type=float, default=1.0, help="0 for no hardware delays")
    p.add_argument("--render-workers", type=int, default=2,
                   help="processes that render the frames, away from the controller's Modbus loop (default 2; "
                        "0: a thread of the controller's process)")
    p.add_argument("--trace-modbus", action="store_true", help="log pymodbus's frame dumps and errors")
    p.add_argument("--render-nice", type=int, default=2,
                   help="OS niceness added to the render processes, so the controller wins the CPU (default 2; "
                        "more starves them behind other work)")
    p.add_argument("--truth", help="directory to write the simulator's ground truth into (simulator-truth.json: "
                                   "at start, after every trigger, at exit; atomically)")
    p.add_argument("--faults", metavar="FILE",
                   help="a JSON fault plan to inject (docs/rig-protocol.md, section 12); checked before it starts")
    p.add_argument("--control", metavar="HOST:PORT",
                   help="listen here for `paintlab rig sim-control` (trip and clear interlocks, power-cycle, "
                        "network outages)")
    p.set_defaults(run=lambda args: asyncio.run(_sim(args)))

    p = rig.add_parser("sim-control", help="trip or clear a simulated interlock, power-cycle the simulated "
                                           "controller, cut its network for a while, or show its state "
                                           "(through `rig sim --control`)")
    p.add_argument("verb", choices=["status", "trip", "clear", "power-cycle", "outage"])
    p.add_argument("interlock", nargs="?", help="door, temperature or capacitor (trip, clear)")
    p.add_argument("--control", required=True, metavar="HOST:PORT", help="the simulator's --control address")
    p.add_argument("--for", dest="for_s", type=float, metavar="S",
                   help="trip: the interlock closes again by itself after S seconds (default: until clear); "
                        "outage: how long the controller cannot be reached (default 2)")
    p.add_argument("--mode", choices=["refused", "silent"], default="refused",
                   help="outage: connections refused (default), or requests never answered")
    p.add_argument("--off", type=float, default=0.5, metavar="S", help="power-cycle: seconds off (default 0.5)")
    p.set_defaults(run=lambda args: asyncio.run(_sim_control(args)))

    p = rig.add_parser("simulate-session", help="write a whole simulated session's captures (boards, series, "
                                                "measurement) for processing, without Modbus")
    p.add_argument("session", help="directory to write led-board-*/, exposure-series/, measurement/ into")
    p.add_argument("--cameras", type=int, default=40)
    p.add_argument("--frame", default="160x120", help="sensor size WxH (the board needs >= 160x120)")
    p.add_argument("--paint", default="silver-metallic")
    p.add_argument("--poses", type=int, default=8, help="LED board poses (1 to 8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--calibration-only", action="store_true",
                   help="only the board poses and the exposure series (the measurement then goes through the rig)")
    p.set_defaults(run=_simulate_session)

    p = rig.add_parser("run", help="run one capture plan (resumes a capture that has a journal)")
    common(p)
    p.add_argument("--capture", required=True, help="capture directory")
    p.add_argument("--plan", default="measurement", choices=list(plans.PLANS))
    p.add_argument("--lights", type=int, help="measure lights 0..N-1 (default: all)")
    p.add_argument("--events", action="store_true", help="print engine events as JSON lines on stderr")
    p.set_defaults(run=lambda args: asyncio.run(_run(args)))

    p = rig.add_parser("daemon", help="the engine as a service (JSON lines over TCP)")
    common(p)
    p.add_argument("--captures", required=True, help="directory for capture directories")
    p.add_argument("--listen", default="127.0.0.1:7020", help="HOST:PORT for commands and events")
    p.set_defaults(run=lambda args: asyncio.run(_daemon(args)))
