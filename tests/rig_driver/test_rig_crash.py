"""kill -9 the rig daemon mid-run, start it again: it continues at the first incomplete
step, and no frame is lost, duplicated or mislabelled. Real processes, real sockets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from paintlab.net import free_port
from rig_driver.capture import CaptureStore
from rig_driver.plan import measurement

CAMERAS = 8


def paintlab(*args):
    return [sys.executable, "-m", "paintlab.cli", *args]


def step_records(capture):
    return [r for r in CaptureStore(capture).records() if r["type"] == "step"]


@pytest.mark.timeout(120)
def test_kill_9_mid_run_then_resume(tmp_path):
    port = free_port()
    spool, capture = tmp_path / "spool", tmp_path / "capture"
    sim = subprocess.Popen(paintlab("rig", "sim", "--tcp", f"127.0.0.1:{port}", "--spool", str(spool), "--cameras",
                                    str(CAMERAS), "--frame", "24x18", "--timing-scale", "0.2"),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "simulated dome" in sim.stdout.readline()
        run = paintlab("rig", "run", "--controller", f"tcp://127.0.0.1:{port}", "--spool", str(spool),
                       "--cameras", str(CAMERAS), "--capture", str(capture))
        first = subprocess.Popen(run, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(step_records(capture)) < 5:
            time.sleep(0.05)
        os.kill(first.pid, signal.SIGKILL)
        first.wait(timeout=10)
        done_before = len(step_records(capture))
        assert 5 <= done_before < 4 * CAMERAS, "the kill must land mid-run"

        second = subprocess.run(run, capture_output=True, text=True, timeout=90)
        assert second.returncode == 0, second.stderr
        assert f"{4 * CAMERAS - done_before} steps this run" in second.stdout
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait(timeout=10)

    plan = measurement(range(CAMERAS))
    records = step_records(capture)
    assert [r["step"]["index"] for r in records] == [s.index for s in plan.steps]  # once each, in order
    store = CaptureStore(capture)
    for r in records:
        frames = store.read_frames(r)  # verifies the checksum
        assert sorted(frames) == [f"c{n:03d}" for n in range(CAMERAS)]
        assert {f["light"] for f in r["frames"]} == {r["step"]["light"]}  # the trigger's light, per frame
        assert {f["flash_quantity"] for f in r["frames"]} == {r["step"]["flash_quantity"]}
    assert sorted(p.name for p in (capture / "frames").iterdir()) == sorted(f"{s.key}.npy" for s in plan.steps)
    kinds = [r["type"] for r in store.records()]
    assert kinds.count("run") == 1 and "resume" in kinds
    manifest = json.loads((capture / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["steps_completed"] == 4 * CAMERAS
