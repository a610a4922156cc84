"""Wire compatibility with Modbus peers that are not pymodbus, both ways, over TCP and RTU.

* our client (:class:`rig_driver.modbus.ModbusLink`) against modbus-tk's TCP and RTU servers;
* our simulator (:mod:`rig_driver.sim.server`) against libmodbus's command-line master, mbpoll.

RTU runs over a socat pty pair (the ``pty_pair`` fixture in conftest.py). Every peer is bounded
by a timeout, so a peer that hangs fails its test instead of hanging the run.
"""

from __future__ import annotations

import asyncio
import re
import shutil
import subprocess
from contextlib import contextmanager

import modbus_tk.defines as cst
import pytest
import serial
from modbus_tk import modbus_rtu, modbus_tcp
from simdome import simulator, wait_for_port

from rig_driver.modbus import ModbusLink, Rejected
from rig_driver.registers import (
    HOLDING_COUNT,
    INPUT_COUNT,
    PROTOCOL_VERSION,
    UNIT_ID,
    Command,
    FlashQuantity,
    Holding,
    Input,
    State,
    StepRequest,
)
from rig_driver.sim.controller import SimulatedController, TimingModel
from rig_driver.sim.server import rtu_server, tcp_server

pytestmark = [
    pytest.mark.timeout(30),
    pytest.mark.filterwarnings("ignore:isSet\\(\\) is deprecated:DeprecationWarning"),  # modbus-tk 1.1
]

BAUDRATE = 115200
LIGHT_COUNT = 151
ILLEGAL_ADDRESS = 2

needs_mbpoll = pytest.mark.skipif(
    shutil.which("mbpoll") is None,
    reason="mbpoll (libmodbus's Modbus master) is not installed: apt-get install mbpoll "
           "(scripts/setup.sh does it when run as root)")


# ---------------------------------------------------------------------------------------- our client vs modbus-tk
INPUT_VALUES = [0, 0, 7, 6, 0, 100, 315, 0, 42, 5, 1, LIGHT_COUNT, PROTOCOL_VERSION, 0xBEEF, 0x1234, 0x5678]
HOLDING_VALUES = [0, 6, 4, 1, 400, 1, 0x86A0, 0xFFFF, 0x1234]  # exposure 100000 us; a register's top; CLAIM


def add_modbus_tk_slave(server):
    slave = server.add_slave(UNIT_ID)
    slave.add_block("holding", cst.HOLDING_REGISTERS, 0, HOLDING_COUNT)
    slave.add_block("input", cst.ANALOG_INPUTS, 0, INPUT_COUNT)
    slave.set_values("holding", 0, HOLDING_VALUES)
    slave.set_values("input", 0, INPUT_VALUES)
    return slave


@contextmanager
def running(server):
    server.start()  # modbus-tk serves from its own thread
    try:
        yield
    finally:
        server.stop()


async def exercise_our_client(url: str, slave) -> None:
    """Reads, writes and refusals through ModbusLink, checked on the modbus-tk side."""
    link = ModbusLink.from_url(url, timeout_s=1.0)
    try:
        await link.connect()
        assert await link.read_input(0, INPUT_COUNT) == INPUT_VALUES
        assert await link.read_input(Input.LIGHT_COUNT, 2) == [LIGHT_COUNT, PROTOCOL_VERSION]
        assert await link.read_holding(0, HOLDING_COUNT) == HOLDING_VALUES

        step = StepRequest(Command.ARM, sequence=7, light=150, flash_quantity=FlashQuantity.FQ2, iso=50,
                           exposure_us=5_000_000)
        await link.write(Holding.COMMAND, step.registers())
        assert list(slave.get_values("holding", 0, 7)) == [1, 7, 150, 2, 50, 0x4C, 0x4B40]
        await link.write(Holding.WATCHDOG, [0xFFFF])  # a one-register block write (FC16, count 1)
        assert list(slave.get_values("holding", Holding.WATCHDOG, 1)) == [0xFFFF]
        assert await link.read_holding(0, HOLDING_COUNT) == [1, 7, 150, 2, 50, 0x4C, 0x4B40, 0xFFFF, 0x1234]

        with pytest.raises(Rejected) as refused:
            await link.read_input(0, INPUT_COUNT + 1)
        assert refused.value.code == ILLEGAL_ADDRESS
        with pytest.raises(Rejected) as refused:
            await link.read_holding(HOLDING_COUNT - 2, 4)
        assert refused.value.code == ILLEGAL_ADDRESS
        with pytest.raises(Rejected) as refused:
            await link.write(Holding.CLAIM, [1, 2])  # past the last register
        assert refused.value.code == ILLEGAL_ADDRESS
        assert list(slave.get_values("holding", Holding.WATCHDOG, 2)) == [0xFFFF, 0x1234]  # refused: unchanged

        assert await link.read_input(Input.STATE, 3) == INPUT_VALUES[:3]  # the link still works after refusals
    finally:
        link.close()


def test_our_client_against_modbus_tk_tcp(free_port):
    server = modbus_tcp.TcpServer(port=free_port, address="127.0.0.1")
    slave = add_modbus_tk_slave(server)
    with running(server):
        wait_for_port(free_port)
        asyncio.run(asyncio.wait_for(exercise_our_client(f"tcp://127.0.0.1:{free_port}", slave), timeout=20))


def test_our_client_against_modbus_tk_rtu(pty_pair):
    server_end, client_end = pty_pair
    port = serial.Serial(server_end, BAUDRATE, bytesize=8, parity="N", stopbits=1)
    try:
        server = modbus_rtu.RtuServer(port)
        slave = add_modbus_tk_slave(server)
        with running(server):
            url = f"rtu://{client_end}?baudrate={BAUDRATE}"
            asyncio.run(asyncio.wait_for(exercise_our_client(url, slave), timeout=20))
    finally:
        port.close()


# ---------------------------------------------------------------------------------------- mbpoll vs our simulator
def mbpoll(target: list[str], *options: str) -> subprocess.CompletedProcess:
    """One mbpoll request (-1: poll once; -o 1: one-second reply timeout), slave 1, 1-based references.

    ``target`` is the transport's options, then the host or device, then any values to write.
    """
    command = ["mbpoll", "-a", str(UNIT_ID), "-1", "-o", "1", *options, *target]
    return subprocess.run(command, capture_output=True, text=True, timeout=10, stdin=subprocess.DEVNULL)


def read_registers(target: list[str], table: int, count: int) -> list[int]:
    """Registers 0..count-1 of table 3 (input) or 4 (holding), as mbpoll prints them ("[ref]: value", and
    "(signed)" after a value above 32767)."""
    done = mbpoll(target, "-t", str(table), "-r", "1", "-c", str(count))
    assert done.returncode == 0, f"mbpoll read failed ({done.returncode}): {done.stderr.strip()}"
    found = re.findall(r"^\[(\d+)\]:\s+(-?\d+)(?:\s+\(-?\d+\))?\s*$", done.stdout, re.M)
    values = {int(ref): int(value) for ref, value in found}
    assert sorted(values) == list(range(1, count + 1)), f"unexpected mbpoll output:\n{done.stdout}"
    return [values[ref] for ref in range(1, count + 1)]


def write_registers(target: list[str], address: int, values: list[int]) -> subprocess.CompletedProcess:
    """Holding registers from ``address`` (0-based): FC6 for one value, FC16 for several."""
    return mbpoll([*target, *(str(v) for v in values)], "-t", "4", "-r", str(address + 1))


def exercise_simulator(target: list[str], controller: SimulatedController) -> None:
    inputs = read_registers(target, 3, INPUT_COUNT)
    assert inputs[Input.LIGHT_COUNT] == LIGHT_COUNT
    assert inputs[Input.PROTOCOL_VERSION] == PROTOCOL_VERSION
    assert inputs[Input.STATE] == State.IDLE and inputs[Input.ACCEPTED_SEQUENCE] == 0

    # One value: mbpoll sends FC6. Feeding the watchdog also keeps the coming ARMED state from timing out.
    done = write_registers(target, Holding.WATCHDOG, [7])
    assert done.returncode == 0, f"FC6 write refused: {done.stderr.strip()}"
    assert read_registers(target, 3, INPUT_COUNT)[Input.WATCHDOG_ECHO] == 7

    arm = [int(Command.ARM), 1, 5, int(FlashQuantity.FQ2), 50, 0, 5000]  # sequence 1, light 5, ISO 50, 5000 us
    assert arm == StepRequest(Command.ARM, 1, 5, FlashQuantity.FQ2, 50, 5000).registers()
    done = write_registers(target, Holding.COMMAND, arm)  # seven values: FC16
    assert done.returncode == 0 and "Written 7 references" in done.stdout, f"ARM refused: {done.stderr.strip()}"
    inputs = read_registers(target, 3, INPUT_COUNT)
    assert inputs[Input.STATE] == State.ARMED
    assert inputs[Input.ACCEPTED_SEQUENCE] == 1
    assert read_registers(target, 4, HOLDING_COUNT) == [*arm, 7, 0]  # CLAIM 0: nobody claimed control
    assert controller.state == State.ARMED

    illegal = [int(Command.ARM), 2, 5, int(FlashQuantity.FQ2), 100, 0, 5000]  # ISO 100 is not a camera setting
    done = write_registers(target, Holding.COMMAND, illegal)
    assert done.returncode != 0, f"ISO 100 was accepted:\n{done.stdout}"
    assert "illegal data value" in done.stderr.lower(), done.stderr
    inputs = read_registers(target, 3, INPUT_COUNT)
    assert inputs[Input.STATE] == State.ARMED and inputs[Input.ACCEPTED_SEQUENCE] == 1
    assert read_registers(target, 4, HOLDING_COUNT) == [*arm, 7, 0]  # the refused write changed nothing

    done = mbpoll(target, "-t", "3", "-r", "1", "-c", str(INPUT_COUNT + 1))
    assert done.returncode != 0 and "illegal data address" in done.stderr.lower(), done.stderr


@needs_mbpoll
def test_mbpoll_against_simulator_tcp(free_port):
    controller = SimulatedController(light_count=LIGHT_COUNT, timing=TimingModel(scale=0))
    with simulator(lambda: tcp_server(controller, "127.0.0.1", free_port)):
        wait_for_port(free_port)
        exercise_simulator(["-m", "tcp", "-p", str(free_port), "127.0.0.1"], controller)


@needs_mbpoll
def test_mbpoll_against_simulator_rtu(pty_pair):
    server_end, client_end = pty_pair
    controller = SimulatedController(light_count=LIGHT_COUNT, timing=TimingModel(scale=0))
    with simulator(lambda: rtu_server(controller, server_end, baudrate=BAUDRATE)):
        exercise_simulator(["-m", "rtu", "-b", str(BAUDRATE), "-P", "none", "-s", "1", "-d", "8", client_end],
                           controller)
