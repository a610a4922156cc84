"""Fixtures for the rig driver's wire tests: a free TCP port and a socat pty pair."""

from __future__ import annotations

import contextlib
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from paintlab import net

PTY_LINE = re.compile(r"PTY is (/dev/pts/\d+)")


@pytest.fixture(name="free_port")
def free_port_fixture() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    return net.free_port()


@contextlib.contextmanager
def socat_ptys(log_dir: Path):
    """Two connected pseudo-terminals, (a, b): bytes written to one are read from the other.

    socat logs to a file, not a pipe, so a long test can never block it on a full pipe.
    """
    if shutil.which("socat") is None:
        pytest.skip("socat is not installed (apt-get install socat)")
    log_path = log_dir / "socat.log"
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(["socat", "-d", "-d", "pty,raw,echo=0", "pty,raw,echo=0"],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log_file)
    try:
        deadline = time.monotonic() + 5.0
        paths: list[str] = []
        while time.monotonic() < deadline:
            text = log_path.read_text(errors="replace")
            paths = PTY_LINE.findall(text)
            if len(paths) >= 2 and "starting data transfer loop" in text:
                break
            if proc.poll() is not None:
                pytest.fail(f"socat exited with status {proc.returncode}: {text}")
            time.sleep(0.02)
        else:
            pytest.fail(f"socat did not report two ptys within 5 s: {log_path.read_text(errors='replace')}")
        yield paths[0], paths[1]
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


@pytest.fixture
def pty_pair(tmp_path):
    """A socat pty pair for one test."""
    with socat_ptys(tmp_path) as pair:
        yield pair


@pytest.fixture(scope="module")
def module_pty_pair(tmp_path_factory):
    """A socat pty pair shared by one module's tests."""
    with socat_ptys(tmp_path_factory.mktemp("ptys")) as pair:
        yield pair
