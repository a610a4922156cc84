"""``paintlab apikey ...`` and ``paintlab serve``: keys printed once and usable; the server starts and stops."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from polling import wait_until

from paintlab.cli import main
from paintlab.net import free_port
from store import db

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def env(api, monkeypatch):
    monkeypatch.setenv("PAINTLAB_DATABASE_URL", api.settings.database_url)
    monkeypatch.setenv("PAINTLAB_DATA_DIR", str(api.settings.data_dir))
    return api


def test_apikey_create_prints_a_working_key_once(env, capsys):
    assert main(["apikey", "create", "--name", "carol", "--role", "designer", "--label", "laptop"]) == 0
    out, err = capsys.readouterr()
    key = out.strip()
    assert key.startswith("pl_") and key not in err and "designer" in err and "shown only now" in err
    me = env.client.get("/api/v1/me", headers={"Authorization": f"Bearer {key}"}).json()
    assert me == {"user": "carol", "role": "designer", "scopes": ["materials:read", "variants:write"]}

    assert main(["apikey", "list"]) == 0
    listing = capsys.readouterr().out
    prefix = key.split("_")[1]
    assert prefix in listing and key.split("_", 2)[2] not in listing
    assert main(["apikey", "revoke", prefix]) == 0
    assert env.client.get("/api/v1/me", headers={"Authorization": f"Bearer {key}"}).status_code == 401


def test_apikey_errors_are_one_line(env, capsys):
    assert main(["apikey", "create", "--name", "viewer-user", "--role", "admin"]) == 2
    assert "exists with role 'viewer'" in capsys.readouterr().err
    assert main(["apikey", "create", "--name", "dan", "--role", "viewer", "--scope", "admin"]) == 2
    assert "does not have scope(s) admin" in capsys.readouterr().err
    for days in ("0", "-1", "nan"):  # 0 used to make a key that never expires
        with pytest.raises(SystemExit):
            main(["apikey", "create", "--name", "erin", "--role", "viewer", "--expires-days", days])
        assert "must be a number of days above 0" in capsys.readouterr().err
    assert main(["apikey", "revoke", "ffffffff"]) == 2
    assert "no API key with prefix" in capsys.readouterr().err


@pytest.mark.parametrize("twice", [False, True], ids=["ctrl-c", "ctrl-c-twice"])
def test_serve_starts_answers_and_stops_on_ctrl_c(tmp_path, twice):
    url = f"sqlite:///{tmp_path / 'paintlab.db'}"
    db.upgrade(url)
    port = free_port()
    environment = {**os.environ, "PAINTLAB_DATABASE_URL": url, "PAINTLAB_DATA_DIR": str(tmp_path)}
    process = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "serve", "--port", str(port)], cwd=REPO,
                               env=environment, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert f"http://127.0.0.1:{port}/" in process.stdout.readline()
        deadline = time.monotonic() + 20
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/health", timeout=2) as response:
                    health = json.load(response)
                break
            except OSError:
                assert time.monotonic() < deadline, "server did not answer"
                time.sleep(0.2)
        assert health["status"] == "ok"
        process.send_signal(signal.SIGINT)
        if twice:  # the impatient user: the second forces the exit, still without a traceback
            time.sleep(0.05)
            process.send_signal(signal.SIGINT)
        assert process.wait(timeout=15) == 0
        assert "Traceback" not in process.stdout.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def _children(pid: int) -> set[int]:
    """The server processes started by ``pid`` (not multiprocessing's resource tracker)."""
    found = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            try:
                if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                    found.add(int(child))
            except FileNotFoundError:
                pass
    return found


def _flock_holders(path: Path) -> set[int]:
    """The processes holding a flock on ``path``, from /proc/locks."""
    st = path.stat()
    holders = set()
    for line in Path("/proc/locks").read_text().splitlines():
        fields = line.split()
        if fields[1] == "FLOCK":
            major, minor, inode = fields[5].split(":")
            if int(inode) == st.st_ino and int(minor, 16) == os.minor(st.st_dev) and \
                    int(major, 16) == os.major(st.st_dev):
                holders.add(int(fields[4]))
    return holders


def test_serve_with_several_processes_shares_port_and_sessions_and_runs_one_rig_monitor(tmp_path):
    url = f"sqlite:///{tmp_path / 'paintlab.db'}"
    db.upgrade(url)
    environment = {**os.environ, "PAINTLAB_DATABASE_URL": url, "PAINTLAB_DATA_DIR": str(tmp_path),
                   "PAINTLAB_RIG_MONITOR": "1", "PAINTLAB_RIG_TIMEOUT_S": "0.5"}
    environment.pop("PAINTLAB_SECRET_KEY", None)  # development: the parent's random secret is handed down
    subprocess.run([sys.executable, "-m", "paintlab.cli", "user", "create", "erin", "--role", "viewer",
                    "--password-stdin"], input="correct horse\n", env=environment, check=True, cwd=REPO,
                   capture_output=True, text=True)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    process = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "serve", "--port", str(port), "--processes",
                                "2"], cwd=REPO, env=environment, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True)
    try:
        assert "2 processes" in process.stdout.readline()
        children = wait_until(lambda: len(_children(process.pid)) == 2 and _children(process.pid), 20, "no 2 children")

        def health() -> bool:
            try:
                with urllib.request.urlopen(f"{base}/api/v1/health", timeout=2) as response:
                    return response.status == 200
            except OSError:
                return False

        wait_until(health, 30, "the server did not answer")
        login = urllib.request.Request(f"{base}/api/v1/login", data=json.dumps(
            {"name": "erin", "password": "correct horse"}).encode(), headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(login, timeout=10) as response:
            cookie = response.headers["Set-Cookie"].split(";")[0]
        for _ in range(20):  # each on a new connection, spread over both processes by the kernel
            with urllib.request.urlopen(urllib.request.Request(f"{base}/api/v1/me", headers={"Cookie": cookie}),
                                        timeout=10) as response:
                assert json.load(response)["user"] == "erin"

        lock = tmp_path / "paintlab.db.rig-monitor.lock"
        monitor = wait_until(lambda: lock.exists() and _flock_holders(lock), 20, "no rig monitor took the lock")
        assert len(monitor) == 1 and monitor <= children  # one of the two, not both
        os.kill(monitor.pop(), signal.SIGKILL)  # it dies: the other process takes over; a new one is started
        wait_until(lambda: _flock_holders(lock) and _flock_holders(lock) <= _children(process.pid), 20,
               "no other process took over the rig monitor")
        wait_until(lambda: len(_children(process.pid)) == 2, 20, "the killed process was not replaced")
        assert len(_flock_holders(lock)) == 1
        assert health()

        children = _children(process.pid)
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=40) == 0
        output = process.stdout.read()
        assert "Traceback" not in output, output
        assert not [pid for pid in children if Path(f"/proc/{pid}").exists()
                    and "zombie" not in Path(f"/proc/{pid}/status").read_text()]
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_server_processes_stop_when_their_parent_is_killed(tmp_path):
    url = f"sqlite:///{tmp_path / 'paintlab.db'}"
    db.upgrade(url)
    environment = {**os.environ, "PAINTLAB_DATABASE_URL": url, "PAINTLAB_DATA_DIR": str(tmp_path)}
    process = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "serve", "--port", str(free_port()),
                                "--processes", "2"], cwd=REPO, env=environment, stdout=subprocess.DEVNULL)
    children = wait_until(lambda: len(_children(process.pid)) == 2 and _children(process.pid), 20, "no 2 children")
    process.kill()
    process.wait()
    wait_until(lambda: not [pid for pid in children if Path(f"/proc/{pid}").exists()], 20,
           "server processes outlived their killed parent")
