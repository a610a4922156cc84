"""``paintlab demo`` as a new user runs it: it prints the URL and a login that works, sets up
the simulated rig with its calibration in force, and stops cleanly on Ctrl-C; and the main
job itself, a measurement on the simulated dome to a fitted material, on an idle machine
and with both cores kept busy by other processes (reduced: 12 cameras). (The whole
measurement, through the dashboard, is tests/web/test_dashboard_measurement.py.)"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from paintlab import demo as demo_command
from paintlab.cli import load_handler
from paintlab.net import free_port

ROOT = Path(__file__).resolve().parents[1]


def start_demo(*args: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PAINTLAB_")}
    return subprocess.Popen([sys.executable, "-m", "paintlab", "demo", *args], cwd=ROOT, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def read_until(process: subprocess.Popen, pattern: str, timeout_s: float, seen: list[str]) -> re.Match:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if not line:
            break
        seen.append(line)
        if match := re.search(pattern, line):
            return match
    raise AssertionError(f"no line matching {pattern!r} in:\n{''.join(seen)}")


def children_of(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def test_the_demo_serves_logs_in_calibrates_the_rig_and_stops_on_ctrl_c(tmp_path):
    port = free_port()
    demo = start_demo("--port", str(port), "--data-dir", str(tmp_path / "demo"), "--no-measurement")
    seen: list[str] = []
    try:
        login = read_until(demo, r"paintlab demo: (http://\S+)\s+log in as '(\w+)' with password '([^']+)'", 60, seen)
        url, user, password = login.groups()
        assert url == f"http://127.0.0.1:{port}/"
        command = read_until(demo, r"an API key for scripts \(this demo's database\): (.+)$", 10, seen).group(1)
        control = read_until(demo, r"the simulated dome's control port is 127\.0\.0\.1:(\d+): open its door .* "
                                   r"with: (.+ rig sim-control trip door --control 127\.0\.0\.1:(\d+))  \(then", 10,
                             seen)
        assert control.group(1) == control.group(3)
        trip_door = control.group(2)
        with httpx.Client(base_url=url) as client:  # while it calibrates, the server knows (a calibration run)
            deadline, running, signed_in = time.monotonic() + 60, [], False
            while time.monotonic() < deadline and not running:
                time.sleep(0.2)
                with contextlib.suppress(httpx.TransportError):  # the server comes up after the banner
                    signed_in = signed_in or client.post("/api/v1/login", json={
                        "name": user, "password": password}).status_code == 200
                    rigs = client.get("/api/v1/rigs").json()["items"] if signed_in else []
                    running = rigs and client.get(f"/api/v1/rigs/{rigs[0]['id']}/calibration-runs",
                                                  params={"state": "running"}).json()["items"]
            assert running, "no calibration run while the demo calibrates"
            assert running[0]["kinds"] == ["geometric", "radiometric"] and running[0]["operator"] == "demo"
        read_until(demo, r"calibration: 40 cameras placed, response curves for 40 cameras", 300, seen)
        children = children_of(demo.pid)
        assert len(children) >= 4  # the simulated dome, the rig daemon, the workers, the scheduler
        with httpx.Client(base_url=url) as client:
            assert client.get("/api/v1/health").status_code == 200
            assert client.get("/api/v1/rigs").status_code == 401  # a credential is needed
            reply = client.post("/api/v1/login", json={"name": user, "password": password})
            assert reply.status_code == 200, reply.text
            rigs = client.get("/api/v1/rigs").json()["items"]
            assert len(rigs) == 1
            rig = rigs[0]
            assert rig["simulated"]
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:  # the upload follows the "placed" line
                forced = [client.get(f"/api/v1/rigs/{rig['id']}/calibrations/in-force", params={"kind": kind})
                          for kind in ("geometric", "radiometric")]
                if all(r.status_code == 200 for r in forced):
                    break
                time.sleep(0.5)
            assert [r.status_code for r in forced] == [200, 200], [r.text for r in forced]
            run = client.get(f"/api/v1/calibration-runs/{running[0]['id']}").json()  # the uploads completed it
            assert run["state"] == "completed" and run["progress"] == 1.0, run
            assert run["calibrations"] == {kind: r.json()["id"] for kind, r in zip(("geometric", "radiometric"),
                                                                                  forced, strict=True)}
            assert client.get(f"/api/v1/rigs/{rig['id']}/status").json()["state"] == "idle"
            env = {k: v for k, v in os.environ.items() if not k.startswith("PAINTLAB_")}
            tripped = subprocess.run(trip_door, shell=True, capture_output=True, text=True, timeout=60, env=env)
            assert tripped.returncode == 0, tripped.stderr  # the banner's command, as printed: the door opens
            assert json.loads(tripped.stdout)["interlocks"] == ["DOOR_OPEN"]  # (a capture would suspend now)
            cleared = subprocess.run(trip_door.replace(" trip door ", " clear door "), shell=True, capture_output=True,
                                     text=True, timeout=60, env=env)
            assert cleared.returncode == 0 and json.loads(cleared.stdout)["interlocks"] == [], cleared.stderr
            assert client.get("/").status_code == 200  # the dashboard
        env = {k: v for k, v in os.environ.items() if not k.startswith("PAINTLAB_")}
        made = subprocess.run(command, shell=True, capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path)
        assert made.returncode == 0, made.stderr  # the banner's command, as printed, in a shell
        key = made.stdout.strip()
        with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {key}"}) as client:
            assert client.get("/api/v1/materials").status_code == 200  # a key of the demo's database
    finally:
        demo.send_signal(signal.SIGINT)
        out, _ = demo.communicate(timeout=60)
        seen.append(out)
    text = "".join(seen)
    assert demo.returncode == 0, text
    assert "Traceback" not in text
    assert "paintlab demo: stopping" in text
    for pid in children:  # every child process is gone
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()


def test_the_demo_refuses_a_directory_that_is_not_its_own(tmp_path):
    (tmp_path / "precious.txt").write_text("lab data")
    demo = start_demo("--port", str(free_port()), "--data-dir", str(tmp_path))
    out, _ = demo.communicate(timeout=60)
    assert demo.returncode == 2
    assert "is not empty and is not a demo directory" in out and "Traceback" not in out
    assert (tmp_path / "precious.txt").read_text() == "lab data"


def test_the_demo_says_when_its_port_is_taken(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        demo = start_demo("--port", str(taken.getsockname()[1]), "--data-dir", str(tmp_path / "demo"))
        out, _ = demo.communicate(timeout=60)
    assert demo.returncode == 2
    assert "is in use; choose another with --port" in out and "Traceback" not in out


def run_demo_to_a_material(tmp_path: Path, cameras: int, timeout_s: float) -> str:
    """The demo's real path on a reduced dome: calibration, capture, processing, the fit."""
    data = tmp_path / "demo"
    demo = start_demo("--port", str(free_port()), "--data-dir", str(data), "--cameras", str(cameras),
                      "--exit-after")
    try:
        out, _ = demo.communicate(timeout=timeout_s)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.communicate()
    assert demo.returncode == 0, out
    assert "Traceback" not in out
    material = re.search(r"measurement 1: done in (\d+) s; the material: (http://\S+/materials/(\d+))", out)
    assert material, out
    assert re.search(r"fitted model v1: relative RMS [\d.]+%, fit error [\d.]+", out), out
    assert f"logs in {data.resolve() / 'logs'}" in out
    with contextlib.closing(sqlite3.connect(data / "paintlab.db")) as db:  # the material has its fitted model
        (count,) = db.execute("SELECT count(*) FROM fitted_models WHERE material_id = ?",
                              (int(material.group(3)),)).fetchone()
        (state,) = db.execute("SELECT state FROM measurements WHERE id = 1").fetchone()
    assert count == 1 and state == "completed"
    return out


def test_the_demo_measures_a_material_to_a_fitted_model(tmp_path):
    run_demo_to_a_material(tmp_path, cameras=6, timeout_s=600)


def test_the_demo_reaches_a_fitted_material_with_both_cores_busy(tmp_path):
    """Two processes that burn a core each run for the whole demo (the issue-10 machine: a capture
    crashed at 4-51% there, the simulator's renders blocking its Modbus replies)."""
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        run_demo_to_a_material(tmp_path, cameras=12, timeout_s=900)
        assert all(b.poll() is None for b in burners)  # they burned all along
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()


REFUSED = ((["--cameras", "0"], "--cameras 0: the demo needs at least 1 camera"),
           (["--cameras", "152"], "--cameras 152: the dome has 151 camera positions"),
           (["--cameras", "6", "--lights", "7"], "--lights 7: the simulated dome has 6 lights"),
           (["--lights", "0"], "--lights 0: the simulated dome has 40 lights"),
           (["--reply-timeout", "0"], "--reply-timeout 0.0: a positive number of seconds"),
           (["--link-lost-timeout", "nan"], "--link-lost-timeout nan: a positive number"),
           (["--timing-scale", "-1"], "--timing-scale -1.0: a factor of 0"),
           (["--workers", "0"], "--workers 0: at least 1"),
           (["--render-workers", "-1"], "--render-workers -1: at least 0"))


@pytest.mark.parametrize(("options", "reason"), REFUSED, ids=[" ".join(o) for o, _ in REFUSED])
def test_the_demo_refuses_options_it_cannot_take_to_a_material_with_the_reason(options, reason):
    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers()
    demo_command.add_commands(commands)
    args = parser.parse_args(["demo", *options])
    with pytest.raises(demo_command.DemoError, match=re.escape(reason)):
        load_handler(args.run)(args)


def test_the_demo_command_refuses_at_start_with_the_reason_and_exit_status_2(tmp_path):
    for options, reason in (REFUSED[0], REFUSED[2]):
        process = start_demo("--port", str(free_port()), "--data-dir", str(tmp_path / "demo"), *options)
        out, _ = process.communicate(timeout=60)
        assert process.returncode == 2, options
        assert reason in out and "Traceback" not in out, out
