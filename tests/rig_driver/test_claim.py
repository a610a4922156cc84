"""One master holds control (docs/rig-protocol.md, section 2.4): two TCP masters on the simulated controller over
real sockets. The host claims control at connect (CLAIM = its master id) and again on every connection it
opens; while it holds it, another master's claim and every write of another connection (a command, ABORT, a
heartbeat, a release) are refused with exception 4 and change nothing; reads stay open. A claim whose master
has written nothing for the claim timeout lapses, and then another master may take it."""

from __future__ import annotations

import asyncio
import time

import pytest
from simdome import TcpMaster, exception, read_pdu, registers, write_pdu

from paintlab.net import free_port
from rig_driver import plan as plans
from rig_driver.cameras import SpoolCameraArray
from rig_driver.capture import CaptureStore
from rig_driver.controller import ControllerClient, NotInControl
from rig_driver.engine import Engine, EngineOptions
from rig_driver.modbus import ModbusLink
from rig_driver.registers import Command, FlashQuantity, Holding, Input, State
from rig_driver.sim.cameras import VirtualCameraArray
from rig_driver.sim.controller import SimulatedController, TimingModel
from rig_driver.sim.server import tcp_server

pytestmark = pytest.mark.timeout(60)

CAMERAS = 4
CLAIM_TIMEOUT_S = 1.0  # (10 s in the protocol; short here so that a lapse is seen quickly)
HOST, OTHER, THIRD = 101, 202, 303


def block(command, sequence, light=0):
    return [int(command), sequence, light, 0, 50, 0, 5000]


def test_one_master_holds_control_and_another_is_refused_until_its_claim_lapses(tmp_path):
    port = free_port()
    virtual = VirtualCameraArray(cameras=CAMERAS, frame_size=(12, 9), spool=tmp_path / "spool", texture_resolution=32)
    controller = SimulatedController(light_count=CAMERAS, timing=TimingModel(scale=0), on_trigger=virtual.on_trigger,
                                     on_abort=virtual.discard)
    controller.claim_timeout_s = CLAIM_TIMEOUT_S
    url = f"tcp://127.0.0.1:{port}"

    def client(master_id):
        return ControllerClient(ModbusLink.from_url(url, timeout_s=0.3), master_id=master_id)

    async def scenario():
        server = tcp_server(controller, "127.0.0.1", port)
        await server.serve_forever(background=True)
        seen = {}
        host, other = client(HOST), client(OTHER)
        await host.connect()
        seen["claim"] = controller.holding[Holding.CLAIM]
        with pytest.raises(NotInControl, match=f"another master \\({HOST}\\) holds control"):
            await other.connect()

        # A master that never claims: it reads; every write is refused and changes nothing
        raw = await asyncio.to_thread(TcpMaster, port)
        await host.heartbeat()
        before = controller.holding[:], controller.state, controller.input_registers()[Input.WATCHDOG_ECHO]
        replies = [await asyncio.to_thread(raw.request, pdu) for pdu in (
            write_pdu(Holding.WATCHDOG, [4242]), write_pdu(0, block(Command.ARM, 900, light=1)),
            write_pdu(0, block(Command.ABORT, 901)), write_pdu(0, block(Command.RESET, 902)),
            write_pdu(Holding.CLAIM, [THIRD]), write_pdu(Holding.CLAIM, [0]))]
        seen["raw"] = replies
        seen["read"] = registers(await asyncio.to_thread(raw.request, read_pdu(4, 0, 16)))[Input.STATE]
        seen["unchanged"] = before == (controller.holding[:], controller.state,
                                       controller.input_registers()[Input.WATCHDOG_ECHO])
        raw.close()

        # The holder commands; a connection it opens again presents its claim before the request
        await host.arm(light=2, flash_quantity=FlashQuantity.FQ0, iso=50, exposure_us=5000)
        host.link.close()
        await host.heartbeat()
        await host.fire()
        seen["fired"] = controller.completed_sequence == host.sequence and controller.fires == 1

        # A run by the other master while the host holds control fails at once, naming the reason
        report = await Engine(other, SpoolCameraArray(tmp_path / "spool", virtual.camera_ids),
                              CaptureStore(tmp_path / "capture"), plans.measurement(range(CAMERAS)),
                              options=EngineOptions(heartbeat_s=0.05, suspend_poll_s=0.01)).run()
        seen["report"] = report

        # The host stops writing: its claim lapses, the other master takes control, the host is refused
        await asyncio.sleep(CLAIM_TIMEOUT_S + 0.3)
        await other.connect()
        seen["taken"] = controller.holding[Holding.CLAIM]
        with pytest.raises(NotInControl, match=f"another master holds control of the controller \\({OTHER};"):
            await host.arm(light=1, flash_quantity=FlashQuantity.FQ0, iso=50, exposure_us=5000)
        seen["state"] = controller.state
        await other.heartbeat()
        await other.arm(light=1, flash_quantity=FlashQuantity.FQ0, iso=50, exposure_us=5000)
        seen["other_armed"] = controller.state
        await other.abort()
        await other.release()  # control given up: CLAIM 0, anybody may write again
        seen["released"] = controller.holding[Holding.CLAIM]
        raw = await asyncio.to_thread(TcpMaster, port)
        seen["after_release"] = await asyncio.to_thread(raw.request, write_pdu(Holding.WATCHDOG, [77]))
        raw.close()
        host.close()
        other.close()
        await server.shutdown()
        return seen

    started = time.monotonic()
    seen = asyncio.run(asyncio.wait_for(scenario(), 45))
    assert seen["claim"] == HOST
    assert seen["raw"] == [exception(16, 4)] * 6
    assert seen["read"] == State.IDLE and seen["unchanged"]
    assert controller.refused_unclaimed >= 4
    assert seen["fired"]
    report = seen["report"]
    assert report.status == "failed" and "another master" in report.message and report.steps_done == 0
    records = CaptureStore(tmp_path / "capture").records()
    assert [r["type"] for r in records if r["type"] == "step"] == []
    assert "unsafe" not in [r["type"] for r in records]  # not its rig to make safe: it never had control
    assert seen["taken"] == OTHER and seen["state"] == State.IDLE
    assert seen["other_armed"] == State.ARMED
    assert seen["released"] == 0 and seen["after_release"] == write_pdu(Holding.WATCHDOG, [77])[:5]
    assert time.monotonic() - started < 30


def test_a_run_goes_on_undisturbed_while_another_master_keeps_writing(tmp_path):
    """While the host's run holds control, a second master fires ARM, FIRE, ABORT and heartbeats at the controller
    every 20 ms over its own connection: every one is refused with 4, and the run completes, every step once at its
    first attempt. (Without the claim its ABORTs cancel the run's triggers: the run does not complete in 45 s.)"""
    port = free_port()
    spool = tmp_path / "spool"
    virtual = VirtualCameraArray(cameras=CAMERAS, frame_size=(12, 9), spool=spool, texture_resolution=32)
    controller = SimulatedController(light_count=CAMERAS, timing=TimingModel(scale=0.05), on_trigger=virtual.on_trigger,
                                     on_abort=virtual.discard)
    plan = plans.measurement(range(CAMERAS))

    async def scenario():
        server = tcp_server(controller, "127.0.0.1", port)
        await server.serve_forever(background=True)
        host = ControllerClient(ModbusLink.from_url(f"tcp://127.0.0.1:{port}", timeout_s=0.3), master_id=HOST)
        engine = Engine(host, SpoolCameraArray(spool, virtual.camera_ids), CaptureStore(tmp_path / "capture"), plan,
                        options=EngineOptions(frame_timeout_s=2.0, heartbeat_s=0.05, suspend_poll_s=0.01))
        run = asyncio.ensure_future(engine.run())
        while controller.holding[Holding.CLAIM] != HOST:
            await asyncio.sleep(0.005)
        raw = await asyncio.to_thread(TcpMaster, port)
        replies, sequence = [], 60000
        while not run.done():
            sequence += 1
            for pdu in (write_pdu(0, block(Command.ARM, sequence, light=1)),
                        write_pdu(0, block(Command.FIRE, sequence)), write_pdu(0, block(Command.ABORT, sequence)),
                        write_pdu(Holding.WATCHDOG, [sequence])):
                replies.append(await asyncio.to_thread(raw.request, pdu))
            await asyncio.sleep(0.02)
        raw.close()
        host.close()
        await server.shutdown()
        return run.result(), replies

    report, replies = asyncio.run(asyncio.wait_for(scenario(), 45))
    assert report.status == "complete", report.message
    assert report.retries == 0 and report.steps_this_run == len(plan.steps)
    assert len(replies) >= 40 and set(replies) == {exception(16, 4)}
    steps = [r for r in CaptureStore(tmp_path / "capture").records() if r["type"] == "step"]
    assert [r["step"]["index"] for r in steps] == [s.index for s in plan.steps]
    assert all(r["attempts"] == 1 for r in steps)
