"""``paintlab demo`` as a new user runs it: it prints the URL and a login that works, sets up
the simulated rig with its calibration in force, and stops cleanly on Ctrl-C. (The whole
measurement, through the dashboard, is tests/web/test_dashboard_measurement.py.)"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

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
        read_until(demo, r"calibration: 40 cameras placed, response curves for 40 cameras", 300, seen)
        children = children_of(demo.pid)
        assert len(children) >= 4  # the simulated dome, the rig daemon, the workers, the scheduler
        with httpx.Client(base_url=url) as client:
            assert client.get("/api/v1/health").status_code == 200
            assert client.get("/api/v1/rigs").status_code == 401  # a credential is needed
            reply = client.post("/api/v1/login", json={"name": user, "password": password})
            assert reply.status_code == 200, reply.text
            rigs = client.get("/api/v1/rigs").json()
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
            assert client.get(f"/api/v1/rigs/{rig['id']}/status").json()["state"] == "idle"
            assert client.get("/").status_code == 200  # the dashboard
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
