"""A controller power-cycled mid-capture, over a real Modbus TCP socket and over RTU on a serial pty
(docs/rig-protocol.md, sections 3.5 and 11.3): the host notices the new boot identity, journals it,
re-verifies and re-arms; the spool is keyed by (boot id, sequence), and what earlier boots left in it
is quarantined at run start and never matched."""

from __future__ import annotations

import asyncio

import pytest

from paintlab.net import free_port
from rig_driver import plan as plans
from rig_driver.cameras import QUARANTINE, SpoolCameraArray, spool_entry
from rig_driver.capture import CaptureStore
from rig_driver.controller import ControllerClient, ControllerRestarted
from rig_driver.engine import Engine, EngineOptions
from rig_driver.modbus import ModbusLink
from rig_driver.registers import HOLDING_COUNT, FlashQuantity, Holding, State
from rig_driver.sim.cameras import VirtualCameraArray
from rig_driver.sim.controller import SimulatedController, TimingModel
from rig_driver.sim.dome import SimulatedDome
from rig_driver.sim.server import rtu_server, tcp_server

CAMERAS = 6
OPTIONS = EngineOptions(frame_timeout_s=2.0, command_timeout_s=3.0, heartbeat_s=0.05, suspend_poll_s=0.01,
                        link_lost_timeout_s=5.0)
# The power goes off right after the n-th trigger's frames are complete in the spool (while the controller
# reads out: the host never sees it complete), for this long: shorter than the client's read retries, and
# longer, so that the run loses the link first.
CUTS = {7: 0.05, 16: 1.0}


@pytest.mark.parametrize("transport", ["tcp", "rtu"])
def test_power_cycles_mid_capture_every_step_captured_once_from_its_own_trigger(tmp_path, request, transport):
    spool, capture = tmp_path / "spool", tmp_path / "capture"
    plan = plans.measurement(range(CAMERAS))
    virtual = VirtualCameraArray(cameras=CAMERAS, frame_size=(24, 18), spool=spool, texture_resolution=64)
    port = free_port()
    triggers, cut, cycles = [], [], []

    async def on_trigger(event):
        await virtual.on_trigger(event)  # its spool entry is complete
        triggers.append(event)
        if len(triggers) in CUTS:
            cut.append(event)
            cycles.append(asyncio.ensure_future(dome.power_cycle(CUTS[len(triggers)])))

    if transport == "tcp":
        def server(controller):
            return tcp_server(controller, "127.0.0.1", port)
        url = f"tcp://127.0.0.1:{port}"
    else:  # the controller's end of a pty pair, opened again at each power-up; the host keeps the other end
        controller_end, host_end = request.getfixturevalue("pty_pair")

        def server(controller):
            return rtu_server(controller, controller_end, 115200)
        url = f"rtu://{host_end}?baudrate=115200"
    dome = SimulatedDome(lambda: SimulatedController(light_count=CAMERAS, timing=TimingModel(scale=0.1),
                                                     on_trigger=on_trigger, on_abort=virtual.discard), server)

    def client():
        return ControllerClient(ModbusLink.from_url(url, timeout_s=0.3))

    async def scenario():
        await dome.power_on()
        # A technician fires two flashes by hand and collects nothing: boot A's #2 (light 5) and #4 (light 4)
        # stay complete in the spool, under the numbers a fresh boot's first steps will get again.
        hand = client()
        await hand.connect()
        stale = []
        for light in (5, 4):
            await hand.heartbeat()
            await hand.arm(light=light, flash_quantity=FlashQuantity.FQ0, iso=50, exposure_us=5000)
            stale.append((dome.controller.boot_id, await hand.fire()))
        hand.close()
        await dome.power_cycle(0.05)  # boot B: sequences from 0 again
        host = client()  # a host started afresh: it numbers from 1
        report = await Engine(host, SpoolCameraArray(spool, virtual.camera_ids), CaptureStore(capture), plan,
                              options=OPTIONS).run()
        final = await host.status()
        host.close()
        await asyncio.gather(*cycles)
        await dome.power_off()
        return stale, report, final

    stale, report, final = asyncio.run(asyncio.wait_for(scenario(), 90))
    boot_a, boot_b, boot_c, boot_d = dome.boots
    assert len(set(dome.boots)) == 4
    assert report.status == "complete", report.message
    assert report.retries == 0 and report.suspensions == 2
    assert final.state == State.IDLE and final.boot_id == boot_d

    store = CaptureStore(capture)
    records = store.records()
    steps = [r for r in records if r["type"] == "step"]
    assert [r["step"]["index"] for r in steps] == [s.index for s in plan.steps]  # every step once, in order
    assert sorted(p.name for p in (capture / "frames").iterdir()) == sorted(r["file"][len("frames/"):]
                                                                           for r in steps)
    triggers_used = set()
    for r in steps:
        step, controller = r["step"], r["controller"]
        key = (controller["boot_id"], controller["sequence"])
        assert key not in triggers_used
        triggers_used.add(key)
        assert r["attempts"] == 1
        assert sorted(store.read_frames(r)) == list(virtual.camera_ids)
        for frame in r["frames"]:  # every frame is the one its own trigger made: no stale or foreign entry
            assert (frame["boot_id"], frame["sequence"]) == key
            assert (frame["light"], frame["flash_quantity"], frame["iso"], frame["exposure_us"]) == (
                step["light"], step["flash_quantity"], step["iso"], step["exposure_us"])
    # Boot B's first steps used #2 and #4 again: boot A's entries under those numbers were never handed over.
    assert {(boot_b, 2), (boot_b, 4)} <= triggers_used
    assert [r["controller"]["boot_id"] for r in steps].count(boot_a) == 0

    # At run start boot A's entries were moved aside and journaled.
    quarantined = [r["entries"] for r in records if r["type"] == "spool-quarantined"]
    assert len(quarantined) == 1
    assert sorted(entry.rsplit("/", 1)[1] for entry in quarantined[0]) == sorted(spool_entry(*s) for s in stale)
    for entry in quarantined[0]:
        assert entry.startswith(QUARANTINE + "/") and (spool / entry / "complete.json").exists()

    # Each power cut: suspended, the new boot journaled with the step it hit, resumed; that step was re-armed
    # and captured from a trigger of the new boot, and the cut trigger's complete entry was never collected.
    restarted = [r for r in records if r["type"] == "controller-restarted"]
    assert [(r["previous"], r["boot_id"]) for r in restarted] == [(boot_b, boot_c), (boot_c, boot_d)]
    kinds = [r["type"] for r in records if r["type"] in ("suspended", "controller-restarted", "resumed")]
    assert kinds == ["suspended", "controller-restarted", "resumed"] * 2
    by_key = {r["step"]["key"]: r for r in steps}
    for event, record in zip(cut, restarted, strict=True):
        assert (spool / spool_entry(event.boot_id, event.sequence) / "complete.json").exists()
        again = by_key[record["step"]]
        assert again["controller"]["boot_id"] == record["boot_id"]
        assert again["step"]["light"] == event.light


def test_no_write_reaches_a_power_cycled_controller_before_the_host_accepts_its_boot(tmp_path):
    """The link reads the input registers first on every connection it opens again (ModbusLink.on_reconnect):
    neither a heartbeat nor an ARM written after a power cycle reaches the new controller, and status reads
    raise ControllerRestarted until the host accepts the new boot identity; then the ARM goes through."""
    port = free_port()
    dome = SimulatedDome(lambda: SimulatedController(light_count=CAMERAS, timing=TimingModel(scale=0)),
                         lambda controller: tcp_server(controller, "127.0.0.1", port))

    async def scenario():
        await dome.power_on()
        host = ControllerClient(ModbusLink.from_url(f"tcp://127.0.0.1:{port}", timeout_s=0.3))
        first = await host.connect()
        await host.heartbeat()
        await dome.power_cycle(0.05)
        await host.heartbeat()  # its connection is gone: it opens one, reads the boot id, and does not write
        refusals = []
        for attempt in ("arm", "status", "arm"):
            try:
                if attempt == "arm":
                    await host.arm(light=1, flash_quantity=FlashQuantity.FQ0, iso=50, exposure_us=5000)
                else:
                    await host.status()
            except ControllerRestarted as error:
                refusals.append((error.previous, error.status.boot_id))
        untouched = dome.controller.command_writes, dome.controller.holding[:], dome.controller.state
        host.accept_boot(dome.controller.boot_id)
        await host.heartbeat()
        await host.arm(light=1, flash_quantity=FlashQuantity.FQ0, iso=50, exposure_us=5000)
        armed, claim = dome.controller.state, dome.controller.holding[Holding.CLAIM]
        host.close()
        await dome.power_off()
        return first.boot_id, refusals, untouched, armed, claim, host.master_id

    first_boot, refusals, (writes, holding, state), armed, claim, master = asyncio.run(
        asyncio.wait_for(scenario(), 30))
    second_boot = dome.boots[1]
    assert refusals == [(first_boot, second_boot)] * 3
    assert writes == 0 and holding == [0] * HOLDING_COUNT and state == State.IDLE  # nothing reached it (no CLAIM)
    assert armed == State.ARMED
    assert claim == master  # once it accepted the new boot, the host claimed control of it before writing
