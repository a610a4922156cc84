"""``paintlab rig sim`` as a test instrument (docs/rig-protocol.md, section 12): a fault plan from a file,
checked before it starts, and a control port that trips and clears the interlocks and power-cycles the
controller from outside the process (``paintlab rig sim-control``). Real processes, real sockets."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from simdome import TcpMaster, exception, read_pdu, registers, wait_for_port, write_pdu

from paintlab.net import free_port
from rig_driver.capture import CaptureStore
from rig_driver.registers import Command, Fault, Input, Interlock, State, join_u32
from rig_driver.sim.control import request as control_request
from rig_driver.sim.controller import FaultPlan
from rig_driver.sim.faultfile import FaultFileError, load_fault_file

CAMERAS = 3
INTERLOCKS = [("door", Interlock.DOOR_OPEN, Fault.DOOR_OPEN),
              ("temperature", Interlock.OVER_TEMPERATURE, Fault.OVER_TEMPERATURE),
              ("capacitor", Interlock.CAPACITOR_FAULT, Fault.CAPACITOR_FAULT)]


def paintlab(*args):
    return [sys.executable, "-m", "paintlab.cli", *args]


def start_sim(tmp_path, port, control, *extra):
    sim = subprocess.Popen(paintlab("rig", "sim", "--tcp", f"127.0.0.1:{port}", "--spool", str(tmp_path / "spool"),
                                    "--cameras", str(CAMERAS), "--frame", "12x9", "--render-workers", "0",
                                    "--control", f"127.0.0.1:{control}", *extra),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    line = sim.stdout.readline()
    if "simulated dome" not in line:
        sim.kill()
        pytest.fail(f"the simulator did not start: {line}{sim.communicate(timeout=10)[0]}")
    return sim


def stop_sim(sim):
    sim.send_signal(signal.SIGINT)
    try:
        sim.wait(timeout=10)
    except subprocess.TimeoutExpired:
        sim.kill()
        sim.wait(timeout=10)


def control(port, message):
    return asyncio.run(control_request("127.0.0.1", port, message))


def sim_control(port, *args):
    return subprocess.run(paintlab("rig", "sim-control", *args, "--control", f"127.0.0.1:{port}"),
                          capture_output=True, text=True, timeout=60)


def block(command, sequence):
    return [int(command), sequence, 0, 0, 50, 0, 5000]


@pytest.mark.timeout(60)
def test_a_bad_fault_file_is_refused_with_every_problem_before_the_simulator_starts(tmp_path):
    port = free_port()
    faults = tmp_path / "faults.json"
    faults.write_text(json.dumps({"busy_writes": [0], "interlock_after_fires": {"2": "window"},
                                  "reply_delay_s": "slow", "bogus": 1}))
    result = subprocess.run(paintlab("rig", "sim", "--tcp", f"127.0.0.1:{port}", "--spool", str(tmp_path / "spool"),
                                     "--faults", str(faults)), capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    for expected in (str(faults), "busy_writes.0", "unknown interlock 'window'", "reply_delay_s", "bogus: unknown key"):
        assert expected in lines[0]
    assert "simulated dome" not in result.stdout
    with pytest.raises(TimeoutError):
        wait_for_port(port, timeout_s=0.2)  # it never listened


@pytest.mark.timeout(120)
def test_the_fault_plan_applies_and_the_control_port_trips_clears_and_power_cycles(tmp_path):
    port, control_port = free_port(), free_port()
    faults = tmp_path / "faults.json"
    faults.write_text(json.dumps({"busy_writes": [1]}))  # the first command write after each power-up: busy
    sim = start_sim(tmp_path, port, control_port, "--timing-scale", "0", "--faults", str(faults))
    master = TcpMaster(port)
    try:
        def inputs():
            return registers(master.request(read_pdu(4, 0, 16)))

        def boot_id():
            regs = inputs()
            return join_u32(regs[Input.BOOT_ID_HI], regs[Input.BOOT_ID_LO])

        first_boot = boot_id()
        assert master.request(write_pdu(0, block(Command.RESET, 1))) == exception(16, 6)  # from the file
        assert master.request(write_pdu(0, block(Command.RESET, 1))) == write_pdu(0, block(Command.RESET, 1))[:5]
        sequence = 1
        for n, (name, interlock, fault) in enumerate(INTERLOCKS):
            if n == 0:  # the CLI verb itself
                result = sim_control(control_port, "trip", name)
                assert result.returncode == 0, result.stderr
                reply = json.loads(result.stdout)
            else:
                reply = control(control_port, {"cmd": "trip", "interlock": name})
            assert reply["ok"] and reply["interlocks"] == [interlock.name] and reply["fault"] == fault.name
            regs = inputs()  # what a host sees on the wire
            assert (regs[Input.STATE], regs[Input.FAULT], regs[Input.INTERLOCKS]) == (State.FAULT, fault, interlock)
            sequence += 1
            assert master.request(write_pdu(0, block(Command.RESET, sequence))) == exception(16, 4)  # still open
            if n == 0:
                result = sim_control(control_port, "clear", name)
                assert result.returncode == 0, result.stderr
                reply = json.loads(result.stdout)
            else:
                reply = control(control_port, {"cmd": "clear", "interlock": name})
            assert reply["ok"] and reply["interlocks"] == [] and reply["state"] == "FAULT"  # latched until RESET
            regs = inputs()
            assert (regs[Input.STATE], regs[Input.FAULT], regs[Input.INTERLOCKS]) == (State.FAULT, fault, 0)
            assert master.request(write_pdu(0, block(Command.RESET, sequence))) == write_pdu(
                0, block(Command.RESET, sequence))[:5]
            assert inputs()[Input.STATE] == State.IDLE
        trips = control(control_port, {"cmd": "status"})["trips"]
        assert [(t["interlock"], t["first_out"]) for t in trips] == [(i.name, True) for _, i, _ in INTERLOCKS]

        # A trip that clears by itself, and the first-out rule through the port
        control(control_port, {"cmd": "trip", "interlock": "door", "for_s": 0.3})
        reply = control(control_port, {"cmd": "trip", "interlock": "temperature"})
        assert reply["fault"] == "DOOR_OPEN" and reply["interlocks"] == ["DOOR_OPEN", "OVER_TEMPERATURE"]
        time.sleep(0.6)
        reply = control(control_port, {"cmd": "clear", "interlock": "temperature"})
        assert reply["interlocks"] == [] and reply["fault"] == "DOOR_OPEN"

        # Refusals: one sentence, exit status 1 from the verb
        result = sim_control(control_port, "trip", "window")
        assert result.returncode == 1 and "unknown interlock 'window'" in json.loads(result.stdout)["error"]
        assert control(control_port, {"cmd": "explode"}) == {
            "ok": False, "error": "unknown command 'explode'; valid: status, trip, clear, power-cycle, outage"}
        assert control(control_port, {"cmd": "outage", "mode": "cable"}) == {
            "ok": False, "error": "outage: mode 'cable'; valid: refused, silent"}

        # An outage: the controller keeps running (the same boot, what it holds) but cannot be reached
        held = inputs()
        for mode in ("refused", "silent"):
            verb = subprocess.Popen(paintlab("rig", "sim-control", "outage", "--for", "2", "--mode", mode,
                                             "--control", f"127.0.0.1:{control_port}"),
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            deadline = time.monotonic() + 20
            while control(control_port, {"cmd": "status"})["outage"] != mode:
                assert time.monotonic() < deadline and verb.poll() is None
                time.sleep(0.02)
            if mode == "refused":
                with pytest.raises(AssertionError, match="closed the connection"):  # dropped; a new one is refused
                    master.request(read_pdu(4, 0, 16))
                with pytest.raises(ConnectionRefusedError):
                    TcpMaster(port)
            else:  # connections stay open, requests go unanswered
                with pytest.raises(TimeoutError):
                    master.request(read_pdu(4, 0, 16))
            out, err = verb.communicate(timeout=10)
            assert verb.returncode == 0, err
            reply = json.loads(out)
            assert reply["ok"] and reply["boot_id"] == first_boot and reply["boots"] == 1
            master.close()
            master = TcpMaster(port)
            assert boot_id() == first_boot and inputs()[Input.ACCEPTED_SEQUENCE] == held[Input.ACCEPTED_SEQUENCE]

        # A power cycle: the connection drops, a new boot identity, the fault plan counted afresh
        master.close()
        reply = control(control_port, {"cmd": "power-cycle", "off_s": 0.2})
        assert reply["ok"] and reply["boots"] == 2 and reply["state"] == "IDLE" and reply["fault"] == "NONE"
        master = TcpMaster(port)
        assert boot_id() == reply["boot_id"] != first_boot
        assert inputs()[Input.ACCEPTED_SEQUENCE] == 0
        assert master.request(write_pdu(0, block(Command.RESET, 1))) == exception(16, 6)
    finally:
        master.close()
        stop_sim(sim)


@pytest.mark.timeout(120)
def test_a_door_opened_and_a_power_cycle_through_the_control_port_suspend_a_capture_that_then_completes(tmp_path):
    """The demo's scenario: `paintlab rig run` suspends while the door is open and goes on once it is closed;
    a 2.5 s network outage is waited for and the run goes on by itself; a power cycle mid-capture is journaled,
    and the run re-arms and completes, every step from its own trigger."""
    port, control_port = free_port(), free_port()
    capture = tmp_path / "capture"
    sim = start_sim(tmp_path, port, control_port, "--timing-scale", "0.2")
    try:
        first_boot = control(control_port, {"cmd": "status"})["boot_id"]
        run = subprocess.Popen(paintlab("rig", "run", "--controller", f"tcp://127.0.0.1:{port}", "--spool",
                                        str(tmp_path / "spool"), "--cameras", str(CAMERAS), "--capture", str(capture)),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

        def records(kind):
            return [r for r in CaptureStore(capture).records() if r["type"] == kind]

        deadline = time.monotonic() + 60
        while len(records("step")) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        control(control_port, {"cmd": "trip", "interlock": "door"})
        while not records("suspended") and time.monotonic() < deadline:
            time.sleep(0.02)
        assert records("suspended")[0]["reason"] == "DOOR_OPEN"
        time.sleep(0.3)  # the steps captured before the trip are written
        held = len(records("step"))
        time.sleep(1.0)
        assert len(records("step")) == held and not records("resumed")  # nothing moves while the door is open
        control(control_port, {"cmd": "clear", "interlock": "door"})
        while len(records("step")) < held + 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert control(control_port, {"cmd": "outage", "for_s": 2.5})["boot_id"] == first_boot
        while not records("resumed")[1:] and time.monotonic() < deadline:
            time.sleep(0.02)
        back = len(records("step"))
        while len(records("step")) < back + 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        second_boot = control(control_port, {"cmd": "power-cycle", "off_s": 0.3})["boot_id"]
        out, err = run.communicate(timeout=60)
        assert run.returncode == 0, err
        assert "3 suspensions" in out and "0 retries" in out
    finally:
        stop_sim(sim)
    steps = records("step")
    assert [r["step"]["index"] for r in steps] == list(range(4 * CAMERAS))  # once each, in order
    # (the power cut is a lost link first, or a new boot at once, depending on when the host next asks)
    assert [r["reason"] for r in records("resumed")][:2] == ["DOOR_OPEN", "link"]
    assert records("resumed")[2]["reason"] in ("link", "controller restarted")
    assert records("resumed")[2]["boot_id"] == second_boot
    outage = records("resumed")[1]  # the network cut: the same boot (found IDLE or ARMED), gone on by itself
    assert outage["boot_id"] == first_boot and outage["found"]["interlocks"] == [] and outage["outage_s"] > 2.0
    assert "unsafe" not in [r["type"] for r in CaptureStore(capture).records()]
    assert [(r["previous"], r["boot_id"]) for r in records("controller-restarted")] == [(first_boot, second_boot)]
    assert {r["controller"]["boot_id"] for r in steps} == {first_boot, second_boot}
    for r in steps:  # every frame from its own trigger
        trigger = (r["controller"]["boot_id"], r["controller"]["sequence"], r["step"]["light"])
        assert all((f["boot_id"], f["sequence"], f["light"]) == trigger for f in r["frames"])


def test_the_fault_file_example_of_the_doc_loads_into_the_plan_it_describes(tmp_path):
    doc = (Path(__file__).parents[2] / "docs" / "rig-protocol.md").read_text()
    section = doc[doc.index("## 12. For test doubles"):]
    example = section[section.index("```json") + len("```json"): section.index("```", section.index("```json") + 7)]
    path = tmp_path / "faults.json"
    path.write_text(example)
    faults = load_fault_file(path)
    plan = faults.plan()
    assert plan == FaultPlan(busy_writes={3}, misfire_sequences={8}, interlock_after_fires={5: Interlock.DOOR_OPEN},
                             interlock_clear_after_s=0.5, reply_delay_s=0.01, drop_replies={40})
    assert faults.camera_faults() == {"missing": {(12, "c003")}, "truncated": {(14, "c000")}}
    assert plan is not faults.plan()  # each power-up gets its own copy to count down
    assert load_fault_file(_write(tmp_path, {})).plan() == FaultPlan()
    for bad, message in (({"interlock_after_fires": {"0": "door"}}, "not a flash count"),
                         ({"interlock_after_fires": {"1": "window"}}, "unknown interlock 'window'"),
                         ({"misfire_sequences": [65536]}, "misfire_sequences.0"),
                         ({"drop_replies": [True]}, "drop_replies.0"),
                         ({"interlock_clear_after_s": -1}, "interlock_clear_after_s"),
                         ([1], "a fault file is a JSON object")):
        with pytest.raises(FaultFileError, match=message):
            load_fault_file(_write(tmp_path, bad))


def _write(tmp_path, data) -> Path:
    path = tmp_path / "f.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.timeout(60)
def test_the_led_board_goes_off_once_a_killed_host_stops_its_heartbeat(tmp_path):
    """`paintlab rig run --plan exposure-series` (the LED board lit for every step) is killed with SIGKILL while the
    board is on; nobody talks to the controller after that. Its own watchdog timer switches the board off and
    faults WATCHDOG 3 s after the last heartbeat (the run sent one every 0.5 s): seen on the control port, which
    reads the controller without a Modbus request. Without the timer the board stays lit."""
    port, control_port = free_port(), free_port()
    capture = tmp_path / "capture"
    sim = start_sim(tmp_path, port, control_port, "--timing-scale", "1")
    try:
        run = subprocess.Popen(paintlab("rig", "run", "--controller", f"tcp://127.0.0.1:{port}", "--spool",
                                        str(tmp_path / "spool"), "--cameras", str(CAMERAS), "--capture", str(capture),
                                        "--plan", "exposure-series"),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            steps = [r for r in CaptureStore(capture).records() if r["type"] == "step"] if capture.exists() else []
            if steps and control(control_port, {"cmd": "status"})["led_board"]:
                break
            time.sleep(0.02)
        run.kill()
        killed_at = time.monotonic()
        run.wait(timeout=10)
        assert steps and control(control_port, {"cmd": "status"})["led_board"], "the board must be lit at the kill"
        while (status := control(control_port, {"cmd": "status"}))["led_board"] and time.monotonic() < killed_at + 8:
            time.sleep(0.05)
        off_after_s = time.monotonic() - killed_at
    finally:
        stop_sim(sim)
    assert not status["led_board"], "the LED board stayed lit 8 s after its host was killed"
    assert (status["state"], status["fault"]) == ("FAULT", "WATCHDOG")
    assert 1.5 < off_after_s < 4.0, off_after_s  # 3 s (+ a 0.05 s scan) after the last heartbeat (0..0.5 s before)
