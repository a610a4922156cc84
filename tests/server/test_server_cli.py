"""``paintlab apikey ...`` and ``paintlab serve``: keys printed once and usable; the server starts and stops."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from paintlab.cli import main
from server import db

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
    assert main(["apikey", "revoke", "ffffffff"]) == 2
    assert "no API key with prefix" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_starts_answers_and_stops_on_ctrl_c(tmp_path):
    url = f"sqlite:///{tmp_path / 'paintlab.db'}"
    db.upgrade(url)
    port = _free_port()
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
        assert process.wait(timeout=15) == 0
        assert "Traceback" not in process.stdout.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
