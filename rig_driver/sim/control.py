"""The simulator's control port: a technician trips and clears interlocks, or cuts the power, from outside.

``paintlab rig sim --control 127.0.0.1:5021`` listens for JSON lines on TCP, one request per
line, one reply per request (docs/rig-protocol.md, section 12.1):

    -> {"cmd": "trip", "interlock": "door"}          the door opens (stays open until "clear")
    -> {"cmd": "trip", "interlock": "door", "for_s": 2}   ... and closes again 2 s later
    -> {"cmd": "clear", "interlock": "door"}         the door closes (the FAULT stays until RESET)
    -> {"cmd": "power-cycle", "off_s": 1.0}          power off, 1 s later a new boot
    -> {"cmd": "outage", "for_s": 2.5, "mode": "refused"}   unreachable for 2.5 s, the same boot after
    -> {"cmd": "status"}
    <- {"ok": true, "state": "FAULT", "fault": "DOOR_OPEN", "interlocks": ["DOOR_OPEN"], "boot_id": ..., ...}
    <- {"ok": false, "error": "unknown interlock 'window'; valid: door, temperature, capacitor"}

It is not part of the controller's protocol: a real dome's interlocks are a door switch, a
thermostat and the capacitor bank's monitor. ``paintlab rig sim-control`` is its client.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math

from rig_driver.registers import Interlock
from rig_driver.sim.dome import OUTAGES, SimulatedDome
from rig_driver.sim.faultfile import interlock_named

log = logging.getLogger(__name__)
MAX_LINE_BYTES = 4096
COMMANDS = ("status", "trip", "clear", "power-cycle", "outage")


class ControlError(ValueError):
    pass


def _seconds(request: dict, key: str, default: float) -> float:
    value = request.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or not (
            0 <= value <= 3600):
        raise ControlError(f"{key}: seconds from 0 to 3600, not {value!r}")
    return float(value)


class ControlServer:
    def __init__(self, dome: SimulatedDome):
        self.dome = dome
        self._server: asyncio.Server | None = None

    def state(self) -> dict:
        controller = self.dome.controller
        if controller is None:
            return {"powered": False, "boots": len(self.dome.boots)}
        status = {"powered": True, "state": controller.state.name, "fault": controller.fault.name,
                  "interlocks": [i.name for i in Interlock if i and i in controller.interlocks],
                  "boot_id": controller.boot_id, "boots": len(self.dome.boots),
                  "accepted_sequence": controller.accepted_sequence,
                  "completed_sequence": controller.completed_sequence, "flash_count": controller.flash_count,
                  "led_board": controller.led_board, "outage": self.dome.outage_mode}
        status["trips"] = [{"time": t, "interlock": i.name, "first_out": first} for t, i, first in controller.trips]
        return status

    async def handle(self, request: dict) -> dict:
        cmd = request.get("cmd")
        if cmd not in COMMANDS:
            raise ControlError(f"unknown command {cmd!r}; valid: {', '.join(COMMANDS)}")
        unknown = set(request) - {"cmd", "interlock", "for_s", "off_s", "mode"}
        if unknown:
            raise ControlError(f"unknown field(s) {', '.join(sorted(unknown))}")
        if cmd == "power-cycle":
            await self.dome.power_cycle(_seconds(request, "off_s", 0.5))
            return self.state()
        if cmd == "status":
            return self.state()
        if cmd == "outage":  # the network fails, the controller keeps running; the reply comes once it is over
            mode = request.get("mode", "refused")
            if mode not in OUTAGES:
                raise ControlError(f"outage: mode {mode!r}; valid: {', '.join(OUTAGES)}")
            if self.dome.controller is None:
                raise ControlError("the controller is powered off")
            await self.dome.outage(_seconds(request, "for_s", 2.0), mode)
            return self.state()
        if not isinstance(request.get("interlock"), str):
            raise ControlError(f"{cmd}: which interlock? valid: door, temperature, capacitor")
        try:
            interlock = interlock_named(request["interlock"])
        except ValueError as error:
            raise ControlError(str(error)) from None
        controller = self.dome.controller
        if controller is None:
            raise ControlError("the controller is powered off")
        if cmd == "trip":
            log.warning("control port: trip %s", interlock.name)
            controller.trip(interlock, clear_after_s=_seconds(request, "for_s", 0.0))
        else:
            log.warning("control port: clear %s", interlock.name)
            controller.clear(interlock)
        return self.state()

    async def serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    line = await reader.readuntil(b"\n")
                except asyncio.IncompleteReadError as end:
                    line = end.partial
                    if not line.strip():
                        return
                except asyncio.LimitOverrunError:
                    writer.write(json.dumps({"ok": False, "error": f"line over {MAX_LINE_BYTES} bytes"})
                                 .encode() + b"\n")
                    await writer.drain()
                    return
                if not line.strip():
                    continue
                try:
                    request = json.loads(line)
                    if not isinstance(request, dict):
                        raise ControlError("a request is a JSON object")
                    reply = {"ok": True, **(await self.handle(request))}
                except (ControlError, json.JSONDecodeError, UnicodeDecodeError) as error:
                    reply = {"ok": False, "error": str(error)}
                writer.write(json.dumps(reply).encode() + b"\n")
                await writer.drain()
        except ConnectionError:
            pass
        finally:
            writer.close()

    async def start(self, host: str, port: int) -> None:
        self._server = await asyncio.start_server(self.serve_client, host, port, limit=MAX_LINE_BYTES)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()


async def request(host: str, port: int, message: dict, *, timeout_s: float = 10.0) -> dict:
    """One request to a simulator's control port; its reply."""
    reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), timeout_s)
    try:
        writer.write(json.dumps(message).encode() + b"\n")
        await writer.drain()
        line = await asyncio.wait_for(reader.readline(), timeout_s)
        if not line:
            raise ConnectionError(f"the simulator's control port {host}:{port} closed without a reply")
        return json.loads(line)
    finally:
        writer.close()
