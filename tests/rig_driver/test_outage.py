"""A controller that cannot be reached for 2-3 s mid-capture, and keeps running meanwhile (a switch, a cable,
the serial line: docs/rig-protocol.md, section 5.4), over a real Modbus TCP socket and over RTU on a serial
pty: the host waits for it within its bounded window, re-verifies it (the same boot identity, disarmed, no
fault: a watchdog that ran out meanwhile is RESET), journals the outage and resumes by itself. The run
completes; nothing asks for an operator and nothing is journaled ``unsafe``."""

from __future__ import annotations

import asyncio
import time

import pytest

from paintlab.net import free_port
from rig_driver import plan as plans
from rig_driver.cameras import SpoolCameraArray
from rig_driver.capture import CaptureStore
from rig_driver.controller import ControllerClient
from rig_driver.engine import Engine, EngineOptions
from rig_driver.modbus import ModbusLink
from rig_driver.registers import Command, Fault, FlashQuantity, Interlock, State
from rig_driver.sim.cameras import VirtualCameraArray
from rig_driver.sim.controller import SimulatedController, TimingModel
from rig_driver.sim.dome import SimulatedDome
from rig_driver.sim.server import rtu_server, tcp_server

pytestmark = pytest.mark.timeout(120)

CAMERAS = 6
WINDOW_S = 10.0  # the host's window for a silent controller (EngineOptions.link_lost_timeout_s; 60 s by default)
OPTIONS = EngineOptions(frame_timeout_s=2.0, command_timeout_s=3.0, heartbeat_s=0.05, suspend_poll_s=0.01,
                        link_lost_timeout_s=WINDOW_S)
# (when, mode, seconds): after the n-th trigger reached the cameras (the controller reads out, completes and
# goes IDLE while nobody can reach it), or right after the n-th ARM was accepted (it sits ARMED: its watchdog,
# last fed before the outage, runs out after 3 s, and the host finds it in FAULT WATCHDOG). "door": the n-th
# trigger's door opens (for 3.5 s) and 0.3 s later, while the run is suspended for it, the controller cannot
# be reached for that long (connections refused).
OUTAGES = {("trigger", 4): ("refused", 2.5), ("trigger", 8): ("door", 2.5), ("trigger", 13): ("silent", 2.5),
           ("arm", 19): ("refused", 3.2)}
DOOR_OPEN_S = 3.5


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_a_controller_unreachable_for_seconds_is_waited_for_re_verified_and_the_run_goes_on(tmp_path, request,
                                                                                           transport):
    spool, capture = tmp_path / "spool", tmp_path / "capture"
    plan = plans.measurement(range(CAMERAS))
    virtual = VirtualCameraArray(cameras=CAMERAS, frame_size=(24, 18), spool=spool, texture_resolution=64)
    port = free_port()
    counts = {"trigger": 0, "arm": 0}
    outages: list[tuple[str, float, float, float]] = []  # (mode, seconds, start, end): unix time
    tasks = []

    def maybe_cut(what):
        counts[what] += 1
        planned = OUTAGES.get((what, counts[what]))
        if planned:
            async def cut(mode, seconds):
                if mode == "door":
                    dome.controller.trip(Interlock.DOOR_OPEN, clear_after_s=DOOR_OPEN_S)
                    await asyncio.sleep(0.3)
                start = time.time()
                await dome.outage(seconds, "refused" if mode == "door" else mode)
                outages.append((mode, seconds, start, time.time()))
            tasks.append(asyncio.ensure_future(cut(*planned)))

    async def on_trigger(event):
        await virtual.on_trigger(event)
        maybe_cut("trigger")

    class Controller(SimulatedController):
        def _accept(self, command, regs):
            error = super()._accept(command, regs)
            if command == Command.ARM and error is None:
                maybe_cut("arm")
            return error

    if transport == "tcp":
        def server(controller):
            return tcp_server(controller, "127.0.0.1", port)
        url = f"tcp://127.0.0.1:{port}"
    else:
        controller_end, host_end = request.getfixturevalue("pty_pair")

        def server(controller):
            return rtu_server(controller, controller_end, 115200)
        url = f"rtu://{host_end}?baudrate=115200"
    dome = SimulatedDome(lambda: Controller(light_count=CAMERAS, timing=TimingModel(scale=0.1),
                                            on_trigger=on_trigger, on_abort=virtual.discard), server)

    async def scenario():
        await dome.power_on()
        host = ControllerClient(ModbusLink.from_url(url, timeout_s=0.3))
        engine = Engine(host, SpoolCameraArray(spool, virtual.camera_ids), CaptureStore(capture), plan,
                        options=OPTIONS)
        report = await engine.run()
        await asyncio.gather(*tasks)
        final = await host.status()
        host.close()
        await dome.power_off()
        return report, final

    report, final = asyncio.run(asyncio.wait_for(scenario(), 100))
    assert report.status == "complete", report.message
    assert len(outages) == len(OUTAGES)
    assert len(dome.boots) == 1 and final.boot_id == dome.boots[0]  # one boot throughout: never power-cycled
    assert final.state == State.IDLE and final.fault == Fault.NONE
    assert report.retries == 0  # an outage is not the step's fault

    records = CaptureStore(capture).records()
    steps = [r for r in records if r["type"] == "step"]
    assert [r["step"]["index"] for r in steps] == [s.index for s in plan.steps]  # every step once, in order
    assert all(r["attempts"] == 1 for r in steps)
    types = [r["type"] for r in records]
    assert "unsafe" not in types and "controller-restarted" not in types and "retry" not in types

    # Each outage is journaled. One that outlasts the client's retries (connections refused: at once) suspends
    # the run as a lost link, and once the controller answers again the run resumes by itself, journaling what
    # the host verified: the same boot identity, and the state it found, within the window. One that the
    # retries rode out (silence, while they wait on reply timeouts) is journaled with its step: the link
    # reopened, and every new connection's greeting found the same boot identity.
    lost = [r for r in records if r["type"] == "suspended" and r["reason"].startswith("link lost")]
    back = [r for r in records if r["type"] == "resumed" and r["reason"] == "link"]
    reconnected = [r for r in records if r["type"] == "reconnected"]
    assert len(lost) == len(back)
    for suspended, resumed in zip(lost, back, strict=True):
        assert suspended["time"] < resumed["time"] < suspended["time"] + WINDOW_S
        assert resumed["boot_id"] == dome.boots[0] and 0 < resumed["outage_s"] < WINDOW_S
    assert all(r["boot_id"] == dome.boots[0] and r["reconnects"] >= 1 for r in reconnected)
    for mode, seconds, start, end in outages:
        if mode == "silent" or transport == "rtu":  # (over RTU "refused" closes the serial port: silence)
            assert any(start <= r["time"] <= end + WINDOW_S for r in lost + reconnected), (mode, start)
            continue
        during = [(s, r) for s, r in zip(lost, back, strict=True) if start <= s["time"] <= end]
        assert len(during) == 1, (mode, start, lost)
        assert during[0][1]["time"] >= end
        assert seconds - 0.5 < during[0][1]["outage_s"] < seconds + 2.0  # from the last answer before it
    # The door: suspended for it, the link lost while suspended, resumed once the controller answered (found in
    # FAULT with the door still open), then RESET once the door closed: suspended and resumed, each DOOR_OPEN.
    door = [r for r in records if r.get("reason") == "DOOR_OPEN"]
    assert [r["type"] for r in door] == ["suspended", "resumed"]
    if transport == "tcp":
        inside = [r for r in back if door[0]["time"] < r["time"] < door[1]["time"]]
        assert [r["found"] for r in inside] == [{"state": "FAULT", "fault": "DOOR_OPEN", "interlocks": ["DOOR_OPEN"]}]
    # The ARM outage outlived the watchdog: the host found FAULT WATCHDOG, RESET it, and went on.
    watchdog = [r for r in records if r["type"] == "suspended" and r["reason"] == "WATCHDOG"]
    assert len(watchdog) == 1


def test_a_controller_unreachable_when_the_run_starts_is_waited_for_too(tmp_path):
    """Connections refused for 2 s as the run starts: it waits (suspended, journaled), then connects, reads the
    boot identity and captures; it does not fail before it began."""
    spool, capture = tmp_path / "spool", tmp_path / "capture"
    plan = plans.measurement(range(CAMERAS), loops=[(FlashQuantity.FQ0, 50)])
    virtual = VirtualCameraArray(cameras=CAMERAS, frame_size=(24, 18), spool=spool, texture_resolution=64)
    port = free_port()
    dome = SimulatedDome(lambda: SimulatedController(light_count=CAMERAS, timing=TimingModel(scale=0.1),
                                                     on_trigger=virtual.on_trigger, on_abort=virtual.discard),
                         lambda controller: tcp_server(controller, "127.0.0.1", port))

    async def scenario():
        await dome.power_on()
        outage = asyncio.ensure_future(dome.outage(2.0, "refused"))
        await asyncio.sleep(0.05)
        host = ControllerClient(ModbusLink.from_url(f"tcp://127.0.0.1:{port}", timeout_s=0.3))
        report = await Engine(host, SpoolCameraArray(spool, virtual.camera_ids), CaptureStore(capture), plan,
                              options=OPTIONS).run()
        await outage
        host.close()
        await dome.power_off()
        return report

    report = asyncio.run(asyncio.wait_for(scenario(), 60))
    assert report.status == "complete", report.message
    records = CaptureStore(capture).records()
    types = [r["type"] for r in records]
    assert types[:4] == ["run", "suspended", "resumed", "controller"]
    assert records[1]["reason"].startswith("link lost: ")
    assert records[2]["boot_id"] == records[3]["boot_id"] == dome.boots[0]
    assert 1.5 < records[2]["outage_s"] < 3.0
    assert types.count("step") == len(plan.steps) and "unsafe" not in types
