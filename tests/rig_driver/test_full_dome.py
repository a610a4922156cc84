"""The simulator at the real dome's size (issue 13's must-show): ``paintlab rig sim`` with 151 cameras,
rendering in its worker processes as in the demo, captured by ``paintlab rig run``, while a master of the
test's own (raw socket, no pymodbus) reads the input registers back to back: no reply takes as long as
the daemon's documented reply timeout (0.5 s, ``paintlab rig run --timeout``), and every step is captured
once from its own trigger. ``bench/rig.py`` measures the percentiles; this is the bound."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

from simdome import TcpMaster, read_pdu, registers

from paintlab.net import free_port
from rig_driver.capture import CaptureStore
from rig_driver.registers import INPUT_COUNT

CAMERAS = 151
LIGHTS = 3  # x 4 loops = 12 flash events of 151 frames each
REPLY_TIMEOUT_S = 0.5  # the daemon's default --timeout (docs/rig-daemon.md)


def paintlab(*args):
    return [sys.executable, "-m", "paintlab.cli", *args]


def poll(port: int, stop: threading.Event, times: list[float]) -> None:
    master = TcpMaster(port)
    try:
        while not stop.is_set():
            start = time.perf_counter()
            assert len(registers(master.request(read_pdu(4, 0, INPUT_COUNT)))) == INPUT_COUNT
            times.append(time.perf_counter() - start)
            time.sleep(0.005)
    finally:
        master.close()


def test_a_151_camera_capture_never_keeps_a_reply_waiting_past_the_timeout(tmp_path):
    port = free_port()
    spool, capture = tmp_path / "spool", tmp_path / "capture"
    sim = subprocess.Popen(paintlab("rig", "sim", "--tcp", f"127.0.0.1:{port}", "--spool", str(spool),
                                    "--cameras", str(CAMERAS), "--frame", "32x24", "--timing-scale", "0.25"),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    stop, times = threading.Event(), []
    try:
        assert "simulated dome" in sim.stdout.readline()
        poller = threading.Thread(target=poll, args=(port, stop, times), daemon=True)
        poller.start()
        run = subprocess.run(paintlab("rig", "run", "--controller", f"tcp://127.0.0.1:{port}", "--spool", str(spool),
                                      "--cameras", str(CAMERAS), "--capture", str(capture), "--lights", str(LIGHTS)),
                             capture_output=True, text=True, timeout=300)
        stop.set()
        poller.join(timeout=10)
    finally:
        stop.set()
        sim.terminate()
        sim.wait(timeout=30)
    assert run.returncode == 0, run.stderr
    assert "0 retries" in run.stdout
    steps = [r for r in CaptureStore(capture).records() if r["type"] == "step"]
    assert len(steps) == 4 * LIGHTS and len({r["step"]["index"] for r in steps}) == 4 * LIGHTS
    assert all(len(r["frames"]) == CAMERAS for r in steps)
    assert len(times) > 100, "the poller barely ran"
    assert max(times) < REPLY_TIMEOUT_S, f"slowest reply {1e3 * max(times):.0f} ms of {len(times)}"
