"""Safety semantics of the simulated controller and the host's reading of them, over a real Modbus TCP
socket (docs/rig-protocol.md, sections 7 and 8): interlocks apart from the recharge status, the watchdog."""

from __future__ import annotations

import asyncio
import time

import pytest
from simdome import TcpMaster, exception, read_pdu, registers, running_dome, simulator, wait_for_port, write_pdu

from paintlab.net import free_port
from rig_driver.controller import ControllerClient, ControllerError
from rig_driver.modbus import ModbusLink
from rig_driver.registers import INPUT_COUNT, Command, Fault, FlashQuantity, Holding, Input, Interlock, State
from rig_driver.sim.controller import DEVICE_FAILURE, SimulatedController, TimingModel
from rig_driver.sim.server import tcp_server

pytestmark = pytest.mark.timeout(60)

ARM = {"light": 1, "flash_quantity": FlashQuantity.FQ0, "iso": 50, "exposure_us": 5000}
WATCHDOG_S = 0.3  # the tests' controllers expire after 0.3 s instead of 3 s
PAST_EXPIRY_S = 0.45
OK = bytes([16, 0, 0, 0, 7])  # the reply to an accepted command write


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


# ------------------------------------------------------------------------------------------- watchdog
@pytest.fixture(scope="module")
def tcp(tmp_path_factory):
    """One TCP simulator for the module, and a raw master of the test's own (no pymodbus)."""
    port = free_port()
    placeholder = SimulatedController(light_count=4, timing=TimingModel(scale=0))
    with simulator(lambda: tcp_server(placeholder, "127.0.0.1", port)) as server:
        wait_for_port(port)
        master = TcpMaster(port)
        try:
            yield server, master, port
        finally:
            master.close()


@pytest.fixture
def wire(tcp):
    """A fresh controller (timing scale 0, a 0.3 s watchdog) behind the module's server, and the master."""
    server, master, port = tcp
    server.device.controller = SimulatedController(light_count=4, timing=TimingModel(scale=0,
                                                                                      watchdog_s=WATCHDOG_S))
    return server.device.controller, master, port


def block(command: Command, sequence: int, light: int = 1) -> list[int]:
    return [int(command), sequence, light, 0, 50, 0, 5000]


def heartbeat(master, value: int) -> None:
    assert master.request(write_pdu(Holding.WATCHDOG, [value])) == bytes([16, 0, 7, 0, 1])


def inputs(master) -> list[int]:
    return registers(master.request(read_pdu(4, 0, INPUT_COUNT)))


@pytest.mark.parametrize("with_heartbeat", [False, True], ids=["7 registers", "8 with a new heartbeat"])
def test_a_fire_written_after_expiry_is_refused_and_nothing_flashes(wire, with_heartbeat):
    """No read between ARM and the late FIRE: the write itself finds the watchdog expired, and a new heartbeat
    in the same write comes too late to count."""
    controller, master, _ = wire
    heartbeat(master, 1)
    assert master.request(write_pdu(0, block(Command.ARM, 1))) == OK
    time.sleep(PAST_EXPIRY_S)
    fire = block(Command.FIRE, 2) + ([2] if with_heartbeat else [])
    assert master.request(write_pdu(0, fire)) == exception(16, DEVICE_FAILURE)
    regs = inputs(master)
    assert (regs[Input.STATE], regs[Input.FAULT], regs[Input.ACCEPTED_SEQUENCE]) == (State.FAULT, Fault.WATCHDOG, 1)
    assert regs[Input.FLASH_COUNT_LO] == 0 and controller.flash_count == 0 and controller.fires == 0
    assert controller.trips == []  # a watchdog fault is no interlock trip


def test_an_arm_written_after_expiry_is_refused_until_the_heartbeat_resumes(wire):
    controller, master, _ = wire
    heartbeat(master, 1)
    time.sleep(PAST_EXPIRY_S)
    assert master.request(write_pdu(0, block(Command.ARM, 1))) == exception(16, DEVICE_FAILURE)
    regs = inputs(master)
    assert (regs[Input.STATE], regs[Input.FAULT], regs[Input.ACCEPTED_SEQUENCE]) == (State.IDLE, Fault.NONE, 0)
    heartbeat(master, 2)
    assert master.request(write_pdu(0, block(Command.ARM, 1))) == OK  # the refused number was not consumed
    assert inputs(master)[Input.STATE] == State.ARMED


@pytest.mark.parametrize("changing", [False, True], ids=["constant value", "changing value"])
def test_only_a_changing_heartbeat_feeds_the_watchdog(wire, changing):
    controller, master, _ = wire
    heartbeat(master, 5)
    assert master.request(write_pdu(0, block(Command.ARM, 1))) == OK
    deadline = time.monotonic() + PAST_EXPIRY_S
    value = 5
    while time.monotonic() < deadline:  # every 50 ms, well inside the 0.3 s
        value += changing
        heartbeat(master, value)
        time.sleep(0.05)
    regs = inputs(master)
    assert regs[Input.WATCHDOG_ECHO] == value  # stored and echoed either way
    if changing:
        assert (regs[Input.STATE], regs[Input.FAULT]) == (State.ARMED, Fault.NONE)
    else:
        assert (regs[Input.STATE], regs[Input.FAULT]) == (State.FAULT, Fault.WATCHDOG)


def test_a_new_host_carries_on_from_the_watchdog_value_the_controller_holds(wire):
    """A restarted host must not begin with the value the last one left (it would not feed the watchdog)."""
    controller, master, port = wire
    heartbeat(master, 1)  # what the previous host wrote last; the new client's own counter starts at 0

    async def scenario():
        client = ControllerClient(ModbusLink.from_url(f"tcp://127.0.0.1:{port}", timeout_s=0.5))
        try:
            await client.connect()
            fed = controller.last_watchdog
            await client.heartbeat()
            return fed, (await client.status()).watchdog_echo
        finally:
            client.close()

    fed, echo = run(scenario())
    assert echo == 2 and controller.last_watchdog > fed


# ------------------------------------------------- the watchdog on a timer: long exposures, the LED board
@pytest.fixture
def timed(tcp):
    """A controller at timing scale 1 (a 5 s exposure takes 5 s) with the 0.3 s watchdog, and the master."""
    server, master, _ = tcp
    server.device.controller = SimulatedController(light_count=4, timing=TimingModel(scale=1.0,
                                                                                      watchdog_s=WATCHDOG_S))
    return server.device.controller, master


def test_a_long_exposure_is_stopped_when_the_host_vanishes(timed):
    """The host falls silent during a 5 s exposure (no request of any kind): the controller's own scan stops the
    trigger within the watchdog (no flash, never completed) and faults; nothing waits for a read to notice."""
    controller, master = timed
    heartbeat(master, 1)
    assert master.request(write_pdu(0, [int(Command.ARM), 1, 2, 0, 50, 76, 19264])) == OK  # 5,000,000 us
    assert master.request(write_pdu(0, block(Command.FIRE, 2))) == OK
    assert controller.state == State.FIRING
    time.sleep(WATCHDOG_S + 0.25)  # silence: not a read, not a write
    assert (controller.state, controller.fault) == (State.FAULT, Fault.WATCHDOG)  # its own attributes: no request
    assert controller.fires == 0 and controller.flash_count == 0 and controller.completed_sequence == 0
    regs = inputs(master)
    assert (regs[Input.STATE], regs[Input.FAULT], regs[Input.COMPLETED_SEQUENCE]) == (State.FAULT, Fault.WATCHDOG, 0)


def test_a_long_exposure_runs_to_its_end_while_the_heartbeat_goes_on(timed):
    controller, master = timed
    heartbeat(master, 1)
    assert master.request(write_pdu(0, [int(Command.ARM), 1, 2, 0, 50, 0, 60000])) == OK  # 60 ms ...
    assert master.request(write_pdu(0, block(Command.FIRE, 2))) == OK
    for value in range(2, 12):  # ... plus the 0.15 s readout, heartbeats every 50 ms for 0.5 s
        heartbeat(master, value)
        time.sleep(0.05)
    regs = inputs(master)
    assert (regs[Input.STATE], regs[Input.COMPLETED_SEQUENCE], regs[Input.FLASH_COUNT_LO]) == (State.IDLE, 2, 1)


def test_the_led_board_goes_off_when_the_host_vanishes(timed):
    controller, master = timed
    heartbeat(master, 1)
    assert master.request(write_pdu(0, block(Command.LED_BOARD_ON, 1))) == OK
    for value in range(2, 14):  # 0.6 s of a changing heartbeat: the LED board stays on
        heartbeat(master, value)
        time.sleep(0.05)
    assert controller.led_board and controller.state == State.IDLE
    time.sleep(WATCHDOG_S + 0.25)  # silence
    assert not controller.led_board and (controller.state, controller.fault) == (State.FAULT, Fault.WATCHDOG)
    regs = inputs(master)
    assert (regs[Input.LED_BOARD], regs[Input.STATE], regs[Input.FAULT]) == (0, State.FAULT, Fault.WATCHDOG)
    assert master.request(write_pdu(0, block(Command.RESET, 2))) == OK  # RESET restarts the watchdog
    time.sleep(PAST_EXPIRY_S)
    assert master.request(write_pdu(0, block(Command.LED_BOARD_ON, 3))) == exception(16, DEVICE_FAILURE)  # expired
    assert not controller.led_board and controller.state == State.IDLE  # refused in IDLE: no fault
    heartbeat(master, 20)
    assert master.request(write_pdu(0, block(Command.LED_BOARD_ON, 3))) == OK  # the refused number, again
    assert inputs(master)[Input.LED_BOARD] == 1
