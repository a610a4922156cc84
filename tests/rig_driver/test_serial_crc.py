"""CRC errors on the serial line: replies corrupted in flight are dropped and the
request retried safely (reads repeat; commands are confirmed by ACCEPTED_SEQUENCE)."""

from __future__ import annotations

import asyncio
import os
import select
import threading
import tty

from rig_driver import plan as plans
from rig_driver.cameras import SpoolCameraArray
from rig_driver.capture import CaptureStore
from rig_driver.controller import ControllerClient
from rig_driver.engine import Engine, EngineOptions
from rig_driver.modbus import ModbusLink
from rig_driver.sim.cameras import VirtualCameraArray
from rig_driver.sim.controller import SimulatedController, TimingModel
from rig_driver.sim.server import rtu_server


class CorruptingLine:
    """A serial line between the controller's pty and a new pty for the host, flipping one
    bit in chosen replies (every ``every``-th chunk from the controller)."""

    def __init__(self, controller_side: str, *, every: int):
        self.controller_fd = os.open(controller_side, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.controller_fd)
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.host_path = os.ttyname(slave)
        self._slave = slave
        self.every = every
        self.corrupted = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    def _relay(self) -> None:
        chunks = 0
        while not self._stop.is_set():
            ready, _, _ = select.select([self.controller_fd, self.master], [], [], 0.05)
            for fd in ready:
                try:
                    data = bytearray(os.read(fd, 4096))
                except OSError:
                    return
                if fd == self.controller_fd:
                    chunks += 1
                    if chunks % self.every == 0 and len(data) > 3:
                        data[len(data) // 2] ^= 0x10  # one bit: the CRC no longer matches
                        self.corrupted += 1
                    os.write(self.master, data)
                else:
                    os.write(self.controller_fd, data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self.controller_fd, self.master, self._slave):
            os.close(fd)


def test_crc_errors_are_absorbed_without_double_firing(tmp_path, pty_pair):
    controller_end, relay_end = pty_pair
    line = CorruptingLine(relay_end, every=7)

    async def scenario():
        virtual = VirtualCameraArray(cameras=3, frame_size=(16, 12), spool=tmp_path / "spool", texture_resolution=32)
        controller = SimulatedController(light_count=3, timing=TimingModel(scale=0), on_trigger=virtual.on_trigger)
        server = rtu_server(controller, controller_end, 115200)
        task = asyncio.create_task(server.serve_forever())
        await asyncio.sleep(0.2)
        client = ControllerClient(ModbusLink.from_url(f"rtu://{line.host_path}?baudrate=115200", timeout_s=0.2))
        plan = plans.measurement(range(3))
        try:
            report = await Engine(client, SpoolCameraArray(tmp_path / "spool", virtual.camera_ids),
                                  CaptureStore(tmp_path / "cap"), plan,
                                  options=EngineOptions(frame_timeout_s=2, command_timeout_s=5, heartbeat_s=0.5)).run()
        finally:
            client.close()
            await server.shutdown()
            task.cancel()
        return report, controller.flash_count, len(plan.steps)

    try:
        report, flashes, steps = asyncio.run(asyncio.wait_for(scenario(), 90))
    finally:
        line.close()
    assert line.corrupted >= 5  # the line really was bad
    assert report.status == "complete", report.message
    assert flashes == steps  # no flash fired twice, none missing
    records = [r for r in CaptureStore(tmp_path / "cap").records() if r["type"] == "step"]
    assert [r["step"]["index"] for r in records] == list(range(steps))
