"""CRC errors on the serial line: replies corrupted in flight are dropped and the
request retried safely (reads repeat; commands are confirmed by ACCEPTED_SEQUENCE)."""

from __future__ import annotations

import asyncio
import os
import select
import threading
import tty

from simdome import running_dome

from rig_driver import plan as plans
from rig_driver.capture import CaptureStore
from rig_driver.engine import Engine, EngineOptions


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
    plan = plans.measurement(range(3))
    options = EngineOptions(frame_timeout_s=2, command_timeout_s=5, heartbeat_s=0.5)

    async def scenario():
        async with running_dome(tmp_path, cameras=3, rtu=(controller_end, line.host_path), timeout_s=0.2) as dome:
            report = await Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "cap"), plan,
                                  options=options).run()
            return report, dome.controller.flash_count

    try:
        report, flashes = asyncio.run(asyncio.wait_for(scenario(), 90))
    finally:
        line.close()
    assert line.corrupted >= 5  # the line really was bad
    assert report.status == "complete", report.message
    assert flashes == len(plan.steps)  # no flash fired twice, none missing
    records = [r for r in CaptureStore(tmp_path / "cap").records() if r["type"] == "step"]
    assert [r["step"]["index"] for r in records] == [s.index for s in plan.steps]
