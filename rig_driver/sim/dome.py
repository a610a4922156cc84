"""The simulated controller behind its Modbus server, with a power switch.

A power cycle is what a real controller does when its supply drops: every connection
ends, the state is gone (a trigger in flight stops where it is, and nobody tidies up
after it: whatever the cameras had spooled for it stays), and the controller that comes
back is a new one: a new BOOT_ID, ACCEPTED_SEQUENCE and COMPLETED_SEQUENCE 0, IDLE
(docs/rig-protocol.md, section 3.5). The camera array is not the controller and keeps
running. ``paintlab rig sim-control power-cycle`` drives it from outside the process.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from rig_driver.sim.controller import SimulatedController
from rig_driver.sim.server import _Server

log = logging.getLogger(__name__)


class SimulatedDome:
    """``make_controller()`` builds a controller as it powers up; ``make_server(controller)`` its Modbus server."""

    def __init__(self, make_controller: Callable[[], SimulatedController],
                 make_server: Callable[[SimulatedController], _Server]):
        self.make_controller = make_controller
        self.make_server = make_server
        self.controller: SimulatedController | None = None
        self.server: _Server | None = None
        self.boots: list[int] = []  # every boot identity, in order

    async def power_on(self) -> SimulatedController:
        """Power up a new controller and serve it; returns once it listens."""
        if self.controller is not None:
            raise RuntimeError("the controller is already powered")
        controller = self.make_controller()
        server = self.make_server(controller)
        await server.serve_forever(background=True)
        self.controller, self.server = controller, server
        self.boots.append(controller.boot_id)
        if len(self.boots) > 1:  # (the first power-up is the simulator's own "ready" line)
            log.warning("controller powered up again: boot id %08x", controller.boot_id)
        return controller

    async def power_off(self) -> None:
        """Cut the power: connections drop, the state is lost, nothing is cleaned up."""
        controller, server = self.controller, self.server
        if controller is None:
            return
        self.controller = self.server = None
        controller.lose_power()
        await server.shutdown()
        log.warning("controller powered down (boot id %08x)", controller.boot_id)

    async def power_cycle(self, off_s: float = 0.5) -> SimulatedController:
        await self.power_off()
        await asyncio.sleep(off_s)
        return await self.power_on()
