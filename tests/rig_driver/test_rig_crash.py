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

from carpaint.raw_capture import RawCapture
from paintlab.net import free_port
from rig_driver.capture import CaptureStore
from rig_driver.plan import measurement

CAMERAS = 8


def paintlab(*args):
    return [sys.executable, "-m", "paintlab.cli", *args]


def step_records(capture):
    return [r for r in CaptureStore(capture).records() if r["type"] == "step"]


@pytest.mark.timeout(120)
def kill_9_after(run, capture, steps: int) -> int:
    """Start ``paintlab rig run``, kill -9 it once ``steps`` steps are journaled; the steps journaled then."""
    first = subprocess.Popen(run, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(step_records(capture)) < steps:
        time.sleep(0.05)
    os.kill(first.pid, signal.SIGKILL)
    first.wait(timeout=10)
    return len(step_records(capture))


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
        done_before = kill_9_after(run, capture, 5)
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


def flip_byte(path, offset=-7):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.mark.timeout(150)
def test_a_committed_frame_damaged_on_disk_is_caught_and_its_step_captured_again(tmp_path):
    """kill -9 mid-run; then one committed frame file gets a flipped byte and another is deleted. The resumed
    run checks every committed file against the journal's checksum first: both steps are journaled
    frame-damaged and captured again. While it runs, a file it checked at its start is damaged too: the check
    before the manifest catches it and captures that step again. The manifest lists every step once, with files
    that match."""
    port = free_port()
    spool, capture = tmp_path / "spool", tmp_path / "capture"
    sim = subprocess.Popen(paintlab("rig", "sim", "--tcp", f"127.0.0.1:{port}", "--spool", str(spool), "--cameras",
                                    str(CAMERAS), "--frame", "24x18", "--timing-scale", "0.2"),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    plan = measurement(range(CAMERAS))
    keys = [s.key for s in plan.steps]
    try:
        assert "simulated dome" in sim.stdout.readline()
        run = paintlab("rig", "run", "--controller", f"tcp://127.0.0.1:{port}", "--spool", str(spool),
                       "--cameras", str(CAMERAS), "--capture", str(capture))
        done_before = kill_9_after(run, capture, 6)
        assert 6 <= done_before < 4 * CAMERAS - 8, "the kill must land mid-run"
        flip_byte(capture / "frames" / f"{keys[1]}.npy")  # a pixel changed: same size, another checksum
        (capture / "frames" / f"{keys[3]}.npy").unlink()  # gone

        second = subprocess.Popen(run, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(step_records(capture)) < done_before + 4:
            time.sleep(0.02)
        flip_byte(capture / "frames" / f"{keys[0]}.npy", offset=200)  # checked at the start, damaged since
        out, err = second.communicate(timeout=90)
        assert second.returncode == 0, err
        assert "complete" in out
    finally:
        sim.send_signal(signal.SIGINT)
        sim.wait(timeout=10)

    store = CaptureStore(capture)
    records = store.records()
    damaged = [r for r in records if r["type"] == "frame-damaged"]
    assert [(r["when"], r["step"], r["file"]) for r in damaged] == [
        ("start", keys[1], f"frames/{keys[1]}.npy"), ("start", keys[3], f"frames/{keys[3]}.npy"),
        ("end", keys[0], f"frames/{keys[0]}.npy")]
    assert damaged[1]["found"] is None and damaged[0]["found"] not in (None, damaged[0]["sha256"])
    for record in damaged:  # each damaged step was captured again after it was found, from a new trigger
        position = records.index(record)
        again = [r for r in records[position:] if r["type"] == "step" and r["step"]["key"] == record["step"]]
        assert len(again) == 1 and again[0]["sha256"] != record["sha256"]
    done = store.completed_steps()
    assert sorted(done) == [s.index for s in plan.steps]
    for r in done.values():
        frames = store.read_frames(r)  # verifies the checksum
        assert sorted(frames) == [f"c{n:03d}" for n in range(CAMERAS)]
        assert {f["light"] for f in r["frames"]} == {r["step"]["light"]}
    assert store.verify() == []
    manifest = json.loads((capture / "manifest.json").read_text())
    assert manifest["status"] == "complete" and manifest["steps_completed"] == 4 * CAMERAS
    assert [s["key"] for s in manifest["steps"]] == keys  # each once, the record that matches its file
    assert all(s["sha256"] == done[s["index"]]["sha256"] for s in manifest["steps"])
    assert [e["type"] for e in manifest["events"]].count("frame-damaged") == 3
    raw = RawCapture(capture)  # what processing reads: the step records captured again, each step once
    assert raw.complete and [s.key for s in raw.steps] == keys
    assert [s.sha256 for s in raw.steps] == [done[i]["sha256"] for i in range(len(keys))]
