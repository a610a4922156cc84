"""What ``paintlab demo`` runs (:mod:`paintlab.demo` has the command's parser and options): the child
processes of the lab, the dome's calibration, the demo's login, the driver that measures one material
through the API, and the server in this process."""

from __future__ import annotations

import argparse
import contextlib
import os
import secrets
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from carpaint import geometric, radiometric
from paintlab.demo import DemoError, DemoOptions, check_options, options_of
from paintlab.net import free_port
from server.app import create_app
from server.auth import create_api_key, get_or_create_user, hash_password
from server.serving import serve
from store import db
from store.db import session_scope
from store.settings import default_data_dir, get_settings

DEMO_MARKER = ".paintlab-demo"  # only a directory holding this is ever emptied
DEMO_USER = "demo"
SEED = 7
# The demo tells the server its calibration is under way (a calibration run, docs/api.md): it is timed out
# after CALIBRATION_TIMEOUT_S without word, and the demo gives word at least every CALIBRATION_HEARTBEAT_S.
CALIBRATION_TIMEOUT_S = 300
CALIBRATION_HEARTBEAT_S = 30


@dataclass
class Children:
    """The demo's child processes, stopped together."""

    processes: dict[str, subprocess.Popen] = field(default_factory=dict)

    def start(self, name: str, args: list[str], *, env: dict, log: Path) -> subprocess.Popen:
        out = open(log, "ab")  # noqa: SIM115 - the child keeps it for its life
        process = subprocess.Popen([sys.executable, "-m", "paintlab", *args], env=env, stdout=out,
                                   stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        out.close()
        self.processes[name] = process
        return process

    def dead(self) -> list[str]:
        return [name for name, p in list(self.processes.items()) if p.poll() is not None]

    def stop(self, grace_s: float = 15.0) -> None:
        processes = list(self.processes.values())  # the driver thread may add or drop one meanwhile
        for process in processes:
            if process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for process in processes:
            try:
                process.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def wait_for_port(host: str, port: int, *, timeout_s: float, process: subprocess.Popen, name: str, log: Path):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise DemoError(f"{name} exited with status {process.returncode}; its log: {log}")
        with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.5):
            return
        time.sleep(0.1)
    raise DemoError(f"{name} did not open {host}:{port} within {timeout_s:.0f} s; its log: {log}")


def prepare_data_dir(path: Path) -> Path:
    """Empty the demo's directory (only if it is one of ours), then lay it out."""
    path = path.expanduser().resolve()
    if path.exists() and any(path.iterdir()):
        if not (path / DEMO_MARKER).exists():
            raise DemoError(f"{path} is not empty and is not a demo directory (no {DEMO_MARKER}); choose another "
                            "--data-dir")
        shutil.rmtree(path)
    for sub in ("spool", "captures", "logs", "calibration-session"):
        (path / sub).mkdir(parents=True, exist_ok=True)
    (path / DEMO_MARKER).write_text("made by `paintlab demo`; emptied at the start of each run\n")
    return path


def calibrate_simulated_dome(options: DemoOptions, root: Path, children: Children, env: dict, say,
                             stop: threading.Event, *, report: Callable[[str, float], None] | None = None
                             ) -> tuple[Path, Path]:
    """What a technician does before measuring, with the lab's own commands, each a process of
    its own (a minute of CPU, away from the server's event loop): the LED board in eight poses
    and an exposure series on the same (simulated) dome (``paintlab rig simulate-session
    --calibration-only``), calibrated into geometry.json (``paintlab calibrate-geometry``) and
    response.json (``paintlab calibrate-response``).

    ``report(stage, progress)`` is told each step as it starts, and again every
    ``CALIBRATION_HEARTBEAT_S`` while it runs (the server's calibration run would time out without word)."""
    session = root / "calibration-session"
    log = root / "logs" / "calibration.log"
    geometry_path, response_path = session / "geometry.json", session / "response.json"
    say(f"calibration: rendering the LED board in 8 poses and an exposure series ({options.cameras} cameras)")
    steps = [
        ("rendering the calibration captures", ["rig", "simulate-session", str(session), "--cameras",
                                                str(options.cameras), "--frame", options.frame, "--seed", str(SEED),
                                                "--calibration-only"]),
        ("the geometric calibration", ["calibrate-geometry", "-o", str(geometry_path),
                                       *(str(session / f"led-board-{pose}") for pose in range(8))]),
        ("the radiometric calibration", ["calibrate-response", "-o", str(response_path),
                                         str(session / "exposure-series")]),
    ]
    for n, (what, args) in enumerate(steps):
        if stop.is_set():  # the demo is stopping (the caller checks): no further step
            return geometry_path, response_path
        stage, progress = f"{what} (step {n + 1} of {len(steps)})", n / len(steps)
        if report:
            report(stage, progress)
        process = children.start("calibration", args, env=env, log=log)
        heard = time.monotonic()
        while process.poll() is None:
            if stop.wait(0.2):
                return geometry_path, response_path  # children.stop() ends this one
            if report and time.monotonic() - heard > CALIBRATION_HEARTBEAT_S:
                report(stage, progress)
                heard = time.monotonic()
        children.processes.pop("calibration", None)  # done: not one of the demo's services that must live
        if process.returncode != 0:
            raise DemoError(f"{what} failed (exit {process.returncode}); see {log}")
    geometry = geometric.DomeCalibration.load(geometry_path)
    if geometry.failed:
        raise DemoError(f"geometric calibration failed for cameras {', '.join(sorted(geometry.failed))}; see {log}")
    curves = radiometric.load_responses(response_path)
    say(f"calibration: {len(geometry.cameras)} cameras placed, response curves for {len(curves)} cameras")
    return geometry_path, response_path


def create_demo_login(engine) -> tuple[str, str]:
    """The demo's login (an admin, so every page works) and an API key for the demo's own driver."""
    password = secrets.token_urlsafe(9)
    with session_scope(engine) as session:
        user = get_or_create_user(session, name=DEMO_USER, role="admin")
        user.password_hash = hash_password(password)
        _, key = create_api_key(session, owner=user, name="paintlab demo driver")
    return password, key


class Driver(threading.Thread):
    """Does through the API what a technician does on the dashboard: registers the dome,
    uploads its calibration, starts a measurement, and follows it to the material."""

    def __init__(self, options: DemoOptions, data: Path, key: str, rig_port: int, children: Children, env: dict,
                 say):
        super().__init__(name="demo-driver", daemon=True)
        self.options, self.data, self.key, self.rig_port, self.children, self.say = (options, data, key, rig_port,
                                                                                     children, say)
        self.env = env  # the children's environment
        self.base = f"http://{options.host}:{options.port}"
        self.failed: str | None = None
        self.succeeded = False
        self.material_seconds: float | None = None
        self.finished = threading.Event()
        self.stop = threading.Event()

    def run(self) -> None:
        try:
            self._run()
        except DemoError as error:
            self.failed = str(error)
            self.say(f"demo: {error}")
        except Exception as error:  # a bug: say it, keep serving what there is
            self.failed = f"{type(error).__name__}: {error}"
            self.say(f"demo: the demo's measurement stopped: {self.failed}")
        finally:
            self.finished.set()
            if self.options.exit_after and not self.stop.is_set():
                os.kill(os.getpid(), signal.SIGTERM)  # the server shuts down gracefully, run_demo returns

    def _client(self):
        return httpx.Client(base_url=self.base + "/api/v1", headers={"X-API-Key": self.key}, timeout=30.0)

    def _check(self, response, what: str):
        if response.status_code >= 400:
            try:
                message = response.json()["error"]["message"]
            except (ValueError, KeyError, TypeError):
                message = response.text[:200]
            raise DemoError(f"{what}: HTTP {response.status_code}: {message}")
        return response.json()

    def _run(self) -> None:
        started = time.monotonic()
        with self._client() as api:
            self._wait_healthy(api)
            if self.stop.is_set():
                return
            rig = self._check(api.post("/rigs", json={
                "name": "simulated dome", "daemon_host": "127.0.0.1", "daemon_port": self.rig_port,
                "simulated": True, "notes": f"paintlab demo: {self.options.cameras} cameras at {self.options.frame}"}),
                "registering the rig")
            self._calibrate(api, rig["id"])
            if self.stop.is_set() or not self.options.measure:
                return
            material = self._check(api.post("/materials", json={
                "name": "Demo silver metallic", "paint_code": "DEMO-SILVER", "manufacturer": "paintlab virtual paint",
                "tags": ["demo", "metallic"], "notes": "measured on the simulated dome by `paintlab demo`"}),
                "creating the material")
            plan = {"name": "measurement"}
            if self.options.lights is not None:
                plan["lights"] = list(range(self.options.lights))
            measurement = self._check(api.post("/measurements", json={
                "material_id": material["id"], "rig_id": rig["id"], "plan": plan}), "starting the measurement")
            self.say(f"measurement {measurement['id']}: started on the simulated dome "
                     f"(watch it at {self.base}/measurements/{measurement['id']})")
            self._follow(api, measurement["id"], material["id"], started)

    def _calibrate(self, api, rig_id: int) -> None:
        """Calibrate the dome and upload both files, with the server told all along (a calibration run: the
        rig's page shows it in progress; the uploads complete it; an error fails it, a stop cancels it)."""
        run = self._check(api.post(f"/rigs/{rig_id}/calibration-runs", json={
            "kinds": ["geometric", "radiometric"], "stage": "starting", "timeout_s": CALIBRATION_TIMEOUT_S}),
            "announcing the calibration")
        path = f"/calibration-runs/{run['id']}"

        unheard: list[str] = []

        def report(stage: str, progress: float) -> None:
            try:
                self._check(api.patch(path, json={"stage": stage, "progress": progress}), "reporting the calibration")
            except (DemoError, httpx.HTTPError) as error:  # the calibration goes on; its upload still counts
                if not unheard:
                    self.say(f"calibration: the server was not told of its stage ({error})")
                unheard.append(stage)

        def end(state: str, message: str) -> None:
            with contextlib.suppress(httpx.HTTPError):  # the server may be stopping too: then it times out
                api.patch(path, json={"state": state, "message": message[:20000]})

        try:
            geometry, response = calibrate_simulated_dome(self.options, self.data, self.children, self.env,
                                                          self.say, self.stop, report=report)
            if self.stop.is_set():
                end("cancelled", "paintlab demo stopped")
                return
            report("uploading the calibration files", 0.95)
            for kind, file in (("geometric", geometry), ("radiometric", response)):
                self._check(api.post(f"/rigs/{rig_id}/calibrations", params={"kind": kind},
                                     content=file.read_bytes(), headers={"Content-Type": "application/json"}),
                            f"uploading the {kind} calibration")
        except Exception as error:
            end("failed", str(error))
            raise

    def _wait_healthy(self, api) -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not self.stop.is_set():
            with contextlib.suppress(httpx.HTTPError):
                if api.get("/health").status_code == 200:
                    return
            time.sleep(0.2)
        if not self.stop.is_set():  # stopped before the server came up: nothing to say
            raise DemoError("the server did not answer /api/v1/health within 60 s")

    def _follow(self, api, measurement_id: int, material_id: int, started: float) -> None:
        last = None
        logs = self.data / "logs"
        while not self.stop.is_set():
            dead = self.children.dead()
            if dead:
                raise DemoError(f"{', '.join(dead)} stopped unexpectedly; logs in {logs}")
            m = self._check(api.get(f"/measurements/{measurement_id}"), "reading the measurement")
            line = f"measurement {measurement_id}: {m['state']}"
            if m["state"] in ("capturing", "paused"):
                line += f" {int(m['progress'] * 10) * 10}%"  # a line per tenth, not per step
            elif m["state"] == "processing":
                jobs = m.get("jobs") or []
                done = sum(j["state"] == "succeeded" for j in jobs)
                line += f" ({done}/{len(jobs)} jobs done)" if jobs else ""
            if line != last:
                self.say(line)
                last = line
            if m["state"] == "completed":
                material = self._check(api.get(f"/materials/{material_id}"), "reading the material")
                diagnostics = (material.get("latest_model") or {}).get("diagnostics") or {}
                self.material_seconds = time.monotonic() - started
                self.say(f"measurement {measurement_id}: done in {self.material_seconds:.0f} s; the material: "
                         f"{self.base}/materials/{material_id}")
                self.say(f"  fitted model v{material.get('latest_version')}: {fit_summary(diagnostics)}")
                self.say(f"  logs in {logs} (rig-daemon.log, dome-sim.log, workers.log)")
                self.succeeded = True
                return
            if m["state"] in ("failed", "aborted"):
                raise DemoError(failure_report(measurement_id, m, self.data, self.base))
            self.stop.wait(1.0)


def fit_summary(diagnostics: dict) -> str:
    """The fit's error in one line: relative RMS of the homogeneous part, the fit's own error, its status."""
    parts = []
    if isinstance(diagnostics.get("relative_rms"), (int, float)):
        parts.append(f"relative RMS {100 * diagnostics['relative_rms']:.1f}%")
    if isinstance(diagnostics.get("fit_error"), (int, float)):
        parts.append(f"fit error {diagnostics['fit_error']:.4g}")
    if diagnostics.get("lobes") is not None:
        parts.append(f"{diagnostics['lobes']} lobes")
    if diagnostics.get("fit_status"):
        parts.append(f"status {diagnostics['fit_status']}")
    return ", ".join(parts) or "no diagnostics recorded"


def _last_problem(log: Path) -> str | None:
    """The last warning or error line of a log, if any."""
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if any(word in line for word in ("ERROR", "WARNING", "Error", "error:", "failed")):
            return line.strip()[:400]
    return None


def failure_report(measurement_id: int, m: dict, data: Path, base: str) -> str:
    """Why a measurement failed, which log says more, and what to do next."""
    logs = data / "logs"
    cause = m.get("error") or "no reason given"
    failed_jobs = [j for j in m.get("jobs") or [] if j.get("state") == "failed"]
    if failed_jobs:
        job = failed_jobs[0]
        cause = f"the {job['kind']} job failed: {job.get('error') or 'no reason given'}"
        log, next_step = logs / "workers.log", (f"the job can be retried from {base}/jobs/{job['id']}; or run the "
                                                f"demo again")
    else:
        log = logs / "rig-daemon.log"
        next_step = (f"resume it from its journal: the Resume button at {base}/measurements/{measurement_id}, or "
                     f"POST /api/v1/measurements/{measurement_id}/resume; or run the demo again")
    detail = _last_problem(log)
    return (f"measurement {measurement_id} {m['state']}: {cause}\n"
            + (f"  last problem in {log.name}: {detail}\n" if detail and detail not in cause else "")
            + f"  log: {log}\n  next: {next_step}")


def _paintlab_program() -> str:
    """This installation's paintlab, as a shell word."""
    program = Path(sys.executable).parent / "paintlab"
    return shlex.quote(str(program)) if program.is_file() else f"{shlex.quote(sys.executable)} -m paintlab"


def sim_control_command(control_port: int, *args: str) -> str:
    """The shell command that drives the demo's simulated dome through its control port (docs/rig-protocol.md
    section 12.1): trip and clear interlocks, power-cycle it, cut its network."""
    return f"{_paintlab_program()} rig sim-control {' '.join(args)} --control 127.0.0.1:{control_port}"


def apikey_command(data: Path, database_url: str) -> str:
    """The shell command that creates an API key in the demo's database (while the demo runs or after),
    run by this installation's paintlab."""
    paintlab = _paintlab_program()
    return (f"PAINTLAB_DATA_DIR={shlex.quote(str(data))} PAINTLAB_DATABASE_URL={shlex.quote(database_url)} "
            f"{paintlab} apikey create --name {shlex.quote(os.environ.get('USER') or 'me')} --role technician")


def run_demo(options: DemoOptions, say=print) -> int:
    check_options(options)
    with contextlib.suppress(OSError), socket.create_connection((options.host, options.port), timeout=0.5):
        raise DemoError(f"port {options.port} on {options.host} is in use; choose another with --port")
    data = prepare_data_dir(options.data_dir or default_data_dir() / "demo")
    database_url = f"sqlite:///{data / 'paintlab.db'}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PAINTLAB_")}
    env.update(PAINTLAB_DATA_DIR=str(data), PAINTLAB_DATABASE_URL=database_url, PAINTLAB_ENVIRONMENT="development")
    settings = get_settings(environment="development", data_dir=data, database_url=database_url, host=options.host,
                            port=options.port, rig_monitor=True)
    db.upgrade(database_url)
    engine = db.make_engine(database_url)
    password, key = create_demo_login(engine)

    children = Children()
    logs = data / "logs"
    modbus_port, rig_port, control_port = free_port(), free_port(), free_port()
    try:
        sim = children.start("simulated dome", [
            "rig", "sim", "--tcp", f"127.0.0.1:{modbus_port}", "--spool", str(data / "spool"),
            "--cameras", str(options.cameras), "--frame", options.frame, "--seed", str(SEED),
            "--timing-scale", str(options.timing_scale), "--render-workers", str(options.render_workers),
            "--control", f"127.0.0.1:{control_port}"], env=env, log=logs / "dome-sim.log")
        wait_for_port("127.0.0.1", modbus_port, timeout_s=60, process=sim, name="the simulated dome",
                      log=logs / "dome-sim.log")
        daemon = children.start("rig daemon", [
            "rig", "daemon", "--controller", f"tcp://127.0.0.1:{modbus_port}", "--spool", str(data / "spool"),
            "--captures", str(data / "captures"), "--cameras", str(options.cameras),
            "--listen", f"127.0.0.1:{rig_port}", "--timeout", str(options.reply_timeout_s),
            "--link-lost-timeout", str(options.link_lost_timeout_s)], env=env, log=logs / "rig-daemon.log")
        wait_for_port("127.0.0.1", rig_port, timeout_s=60, process=daemon, name="the rig daemon",
                      log=logs / "rig-daemon.log")
        children.start("workers", ["worker", "--processes", str(options.workers)], env=env, log=logs / "workers.log")
        children.start("scheduler", ["scheduler"], env=env, log=logs / "scheduler.log")

        app = create_app(settings, engine=engine)
        driver = Driver(options, data, key, rig_port, children, env, say)
        say(f"paintlab demo: http://{options.host}:{options.port}/  log in as {DEMO_USER!r} with password "
            f"{password!r}")
        say(f"  data and logs in {data}; API under /api/v1, docs at /docs; Ctrl-C stops")
        say(f"  an API key for scripts (this demo's database): {apikey_command(data, database_url)}")
        say(f"  the simulated dome's control port is 127.0.0.1:{control_port}: open its door (the dashboard shows the "
            f"interlock, a capture suspends) with: {sim_control_command(control_port, 'trip', 'door')}  (then "
            f"'clear door'; also power-cycle, outage --for 2.5: docs/rig-protocol.md section 12.1)")
        driver.start()
        serve(app, host=options.host, port=options.port)  # until Ctrl-C or SIGTERM, then a graceful shutdown
        driver.stop.set()
    finally:
        say("paintlab demo: stopping")
        children.stop()
        engine.dispose()
    if options.exit_after and options.measure:
        driver.finished.wait(5)
        return 0 if driver.succeeded else 1
    return 0


def run(args: argparse.Namespace) -> int:
    """``paintlab demo``."""
    return run_demo(options_of(args))
