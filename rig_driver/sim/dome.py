"""The simulated controller behind its Modbus server, with a power switch.

A power cycle is what a real controller does when its supply drops: every connection
ends, the state is gone (a trigger in flight stops where it is, and nobody tidies up
after it: whatever the cameras had spooled for it stays), and the controller that comes
back is a new one: a new BOOT_ID, ACCEPTED_SEQUENCE and COMPLETED_SEQUENCE 0, IDLE
(docs/rig-protocol.md, section 3.5). The camera array is not the controller and keeps
running. ``paintlab rig sim-control power-cycle`` drives it from outside the process.

An outage is the other way a controller goes away: the network (a switch, a cable, the
serial line) fails while the controller keeps running. Its state, its boot identity and
its watchdog timer carry on; a host that comes back talks to the same boot. ``refused``
ends every connection and refuses new ones (TCP; over RTU the serial port is closed);
``silent`` keeps the connections but answers nothing (docs/rig-protocol.md, section 5.4).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from rig_driver.sim.controller import SimulatedController
from rig_driver.sim.server import _Server

log = logging.getLogger(__name__)
OUTAGES = ("refused", "silent")


class SimulatedDome:
    """``make_controller()`` builds a controller as it powers up; ``make_server(controller)`` its Modbus server."""

    def __init__(self, make_controller: Callable[[], SimulatedController],
                 make_server: Callable[[SimulatedController], _Server]):
        self.make_controller = make_controller
        self.make_server = make_server
        self.controller: SimulatedController | None = None
        self.server: _Server | None = None
        self.boots: list[int] = []  # every boot identity, in order
        self.outages: list[tuple[str, float]] = []  # every outage: (mode, seconds)
        self.outage_mode: str | None = None  # the outage now, if any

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
        if server is not None:  # (None during a refused outage)
            await server.shutdown()
        log.warning("controller powered down (boot id %08x)", controller.boot_id)

    async def power_cycle(self, off_s: float = 0.5) -> SimulatedController:
        await self.power_off()
        await asyncio.sleep(off_s)
        return await self.power_on()

    async def outage(self, seconds: float, mode: str = "refused") -> None:
        """The controller stays powered but cannot be reached for ``seconds``; returns when it can again."""
        if mode not in OUTAGES:
            raise ValueError(f"unknown outage {mode!r}; valid: {', '.join(OUTAGES)}")
        controller, server = self.controller, self.server
        if controller is None:
            raise RuntimeError("the controller is powered off")
        self.outages.append((mode, seconds))
        self.outage_mode = mode
        log.warning("outage (%s) for %.1f s: the controller (boot id %08x) keeps running", mode, seconds,
                    controller.boot_id)
        try:
            if mode == "silent":
                server.device.silent = True
                try:
                    await asyncio.sleep(seconds)
                finally:
                    server.device.silent = False
            else:
                self.server = None
                await server.shutdown()
                await asyncio.sleep(seconds)
                if self.controller is controller:  # (not power-cycled meanwhile)
                    server = self.make_server(controller)
                    await server.serve_forever(background=True)
                    self.server = server
        finally:
            self.outage_mode = None
        log.warning("outage over: the controller (boot id %08x) answers again", controller.boot_id)
