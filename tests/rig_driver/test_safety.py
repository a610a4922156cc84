"""Safety semantics of the simulated controller and the host's reading of them, over a real Modbus TCP
socket (docs/rig-protocol.md, sections 7 and 8): interlocks apart from the recharge status, the watchdog."""

from __future__ import annotations

import asyncio

import pytest
from simdome import running_dome

from rig_driver.controller import ControllerError
from rig_driver.registers import Fault, FlashQuantity, Input, Interlock, State

pytestmark = pytest.mark.timeout(60)

ARM = {"light": 1, "flash_quantity": FlashQuantity.FQ0, "iso": 50, "exposure_us": 5000}


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, timeout=30))


def test_recharging_is_a_status_and_a_capacitor_trip_an_interlock(tmp_path):
    """A recharge sets no INTERLOCKS bit; a capacitor trip does, RESET waits for it to close, and the
    controller accepts ARM after the RESET (protocol version 1 refused it: the bit stayed set)."""

    async def scenario():
        seen = {}
        async with running_dome(tmp_path, cameras=2, timing_scale=1.0) as dome:  # FQ0 recharge: 0.25 s
            client = dome.client
            await client.connect()
            await client.heartbeat()
            await client.arm(**ARM)
            await client.fire()  # completes after the 0.15 s readout, 0.1 s before the recharge is done
            raw = await client.link.read_input(0, Input.CHARGE_PERCENT + 1)
            seen["recharging"] = raw, await client.status()
            await client.arm(**{**ARM, "light": 0})  # ARM does not wait for the capacitor
            seen["armed while recharging"] = (await client.status()).state
            await client.abort()

            dome.controller.trip(Interlock.CAPACITOR_FAULT)
            seen["tripped"] = await client.status()
            with pytest.raises(ControllerError, match="RESET .* refused.*CAPACITOR_FAULT"):
                await client.reset()  # exception 4: the capacitor interlock is still open
            seen["reset refused"] = await client.status()
            dome.controller.clear(Interlock.CAPACITOR_FAULT)
            await client.reset()
            seen["reset"] = await client.status()
            await client.arm(**ARM)
            seen["armed"] = await client.status()
            await client.abort()
        return seen

    seen = run(scenario())
    raw, recharging = seen["recharging"]
    assert raw[Input.STATE] == State.IDLE and raw[Input.INTERLOCKS] == 0 and raw[Input.CHARGE_PERCENT] < 100
    assert recharging.recharging and recharging.fault == Fault.NONE
    assert recharging.to_json()["interlocks"] == [] and recharging.to_json()["recharging"] is True
    assert seen["armed while recharging"] == State.ARMED

    tripped = seen["tripped"]
    assert (tripped.state, tripped.fault, tripped.interlocks) == (State.FAULT, Fault.CAPACITOR_FAULT,
                                                                   Interlock.CAPACITOR_FAULT)
    assert tripped.to_json()["interlocks"] == ["CAPACITOR_FAULT"] and tripped.to_json()["recharging"] is False
    assert seen["reset refused"].state == State.FAULT and seen["reset refused"].fault == Fault.CAPACITOR_FAULT
    reset = seen["reset"]
    assert (reset.state, reset.fault, reset.interlocks, reset.charge_percent) == (State.IDLE, Fault.NONE,
                                                                                  Interlock.NONE, 100)
    assert seen["armed"].state == State.ARMED


def test_the_host_refuses_a_controller_of_another_protocol_version(tmp_path):
    async def scenario():
        async with running_dome(tmp_path, cameras=2) as dome:
            dome.controller.protocol_version = 1  # a controller built to version 1 of the page
            with pytest.raises(ControllerError, match="protocol version 1"):
                await dome.client.connect()
            return dome.controller.accepted_sequence

    assert run(scenario()) == 0  # and nothing was commanded
