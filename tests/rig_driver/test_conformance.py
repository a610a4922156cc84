"""Modbus conformance of the simulated controller (docs/rig-protocol.md, section 1.1), from the wire.

The masters here are the test's own: a raw TCP socket with its own MBAP framing, and pyserial on a
socat pty with modbus-tk's CRC. Neither is the simulator's code nor pymodbus. One TCP and one RTU
simulator (19200 baud) serve the whole module; every test gets a fresh controller behind them.
"""

from __future__ import annotations

import struct
import time

import pytest
import serial
from modbus_tk.utils import calculate_crc
from simdome import TcpMaster, exception, read_pdu, registers, simulator, wait_for_port, write_pdu

from paintlab.net import free_port
from rig_driver.registers import HOLDING_COUNT, INPUT_COUNT, UNIT_ID, Command, Fault, Holding, Input, Interlock, State
from rig_driver.sim.controller import SimulatedController, TimingModel
from rig_driver.sim.server import rtu_server, tcp_server

pytestmark = pytest.mark.timeout(60)

BAUDRATE = 19200
LIGHTS = 4
ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE, GATEWAY_TARGET_FAILED = 1, 2, 3, 0x0B


def crc(frame: bytes) -> bytes:
    return struct.pack(">H", calculate_crc(frame))


class RtuMaster:
    def __init__(self, path: str):
        self.port = serial.Serial(path, BAUDRATE, bytesize=8, parity="N", stopbits=1, timeout=0)

    def send(self, raw: bytes) -> None:
        self.port.write(raw)
        self.port.flush()

    def frame(self, pdu: bytes, unit: int = UNIT_ID) -> bytes:
        adu = bytes([unit]) + pdu
        return adu + crc(adu)

    def replies(self, timeout_s: float = 0.3, quiet_s: float = 0.05) -> bytes:
        """Everything the controller sends until ``quiet_s`` without a byte (or ``timeout_s`` without any)."""
        data, deadline, last = b"", time.monotonic() + timeout_s, None
        while True:
            chunk = self.port.read(256)
            now = time.monotonic()
            if chunk:
                data, last = data + chunk, now
            elif (last is not None and now - last > quiet_s) or (last is None and now > deadline):
                return data
            time.sleep(0.002)

    def request(self, pdu: bytes, unit: int = UNIT_ID) -> bytes | None:
        """The reply's PDU (CRC and unit checked), or None when there was no reply."""
        self.port.reset_input_buffer()
        self.send(self.frame(pdu, unit))
        reply = self.replies()
        if not reply:
            return None
        assert reply[0] == unit and crc(reply[:-2]) == reply[-2:], reply.hex()
        return reply[1:-2]

    def close(self) -> None:
        self.port.close()


@pytest.fixture(scope="module")
def wire(module_pty_pair):
    """(TCP server, TCP master, RTU server, RTU master), serving from a thread's event loop."""
    server_end, client_end = module_pty_pair
    port = free_port()
    placeholder = SimulatedController(light_count=LIGHTS, timing=TimingModel(scale=0))
    with simulator(lambda: tcp_server(placeholder, "127.0.0.1", port)) as tcp, \
            simulator(lambda: rtu_server(placeholder, server_end, BAUDRATE)) as rtu:
        wait_for_port(port)
        tcp_master, rtu_master = TcpMaster(port), RtuMaster(client_end)
        try:
            yield tcp, tcp_master, rtu, rtu_master
        finally:
            tcp_master.close()
            rtu_master.close()


@pytest.fixture
def controller(wire):
    """A fresh controller (4 lights, timing scale 0) behind both servers."""
    tcp, _, rtu, _ = wire
    fresh = SimulatedController(light_count=LIGHTS, timing=TimingModel(scale=0))
    tcp.device.controller = rtu.device.controller = fresh
    return fresh


@pytest.fixture(params=["tcp", "rtu"])
def master(request, wire, controller):
    return wire[1] if request.param == "tcp" else wire[3]


def arm(sequence: int, light: int) -> list[int]:
    return [int(Command.ARM), sequence, light, 2, 50, 0, 5000]


# Requests of function codes outside the protocol, each well formed for its own function code.
FOREIGN = {
    1: "01 0000 0001",  # read coils
    2: "02 0000 0001",  # read discrete inputs
    5: "05 0000 FF00",  # write single coil
    7: "07",  # read exception status
    8: "08 0000 1234",  # diagnostics: return query data
    11: "0B",  # get comm event counter
    12: "0C",  # get comm event log
    15: "0F 0000 0001 01 01",  # write multiple coils
    17: "11",  # report server id (pymodbus answered "Pymodbus")
    20: "14 07 06 0001 0000 0001",  # read file record
    22: "16 0007 0000 FFFF",  # mask write register 7 (the watchdog) to 0xFFFF
    23: "17 0000 0002 0002 0001 02 0063",  # read 0..1 and write LIGHT = 99
    24: "18 0000",  # read FIFO queue
    43: "2B 0E 01 00",  # read device identification
    65: "41 0000",  # a user-defined code
}


@pytest.mark.parametrize("function_code", sorted(FOREIGN))
def test_function_codes_outside_the_protocol_get_illegal_function(master, controller, function_code):
    before = (list(controller.holding), controller.input_registers())
    assert master.request(bytes.fromhex(FOREIGN[function_code])) == exception(function_code, ILLEGAL_FUNCTION)
    assert (list(controller.holding), controller.input_registers()) == before  # FC 22 / 23 wrote nothing
    assert master.request(read_pdu(4, 0, INPUT_COUNT)) is not None  # and the link goes on


@pytest.mark.parametrize("count", [0, 126, 0xFFFF])
@pytest.mark.parametrize("function_code", [3, 4])
def test_read_quantity_outside_1_to_125_is_illegal_value(master, function_code, count):
    assert master.request(read_pdu(function_code, 0, count)) == exception(function_code, ILLEGAL_VALUE)
    past = HOLDING_COUNT + 1 if function_code == 3 else INPUT_COUNT + 1
    assert master.request(read_pdu(function_code, 0, past)) == exception(
        function_code, ILLEGAL_ADDRESS)  # a legal quantity past the block: illegal address, as before
    assert len(registers(master.request(read_pdu(function_code, 0, 1)))) == 1


def test_write_quantity_and_byte_count_are_checked(master, controller):
    assert master.request(struct.pack(">BHHB", 16, 7, 0, 0)) == exception(16, ILLEGAL_VALUE)
    assert master.request(struct.pack(">BHHBH", 16, 7, 2, 2, 1)) == exception(16, ILLEGAL_VALUE)  # 2 regs, 2 bytes
    assert controller.holding == [0] * HOLDING_COUNT


@pytest.mark.parametrize("unit", [0, 2, 247, 255])
def test_tcp_other_unit_ids_get_gateway_target_failed_and_execute_nothing(wire, controller, unit):
    master = wire[1]
    assert master.request(write_pdu(Holding.WATCHDOG, [5]), unit=unit) == exception(16, GATEWAY_TARGET_FAILED)
    assert master.request(write_pdu(0, arm(1, 0)), unit=unit) == exception(16, GATEWAY_TARGET_FAILED)
    assert master.request(read_pdu(4, 0, INPUT_COUNT), unit=unit) == exception(4, GATEWAY_TARGET_FAILED)
    assert controller.state == State.IDLE and controller.accepted_sequence == 0
    assert controller.holding == [0] * HOLDING_COUNT


@pytest.mark.parametrize("unit", [0, 2, 247])
def test_rtu_other_unit_ids_and_broadcast_get_no_reply_and_execute_nothing(wire, controller, unit):
    master = wire[3]
    assert master.request(write_pdu(Holding.WATCHDOG, [5]), unit=unit) is None
    assert master.request(write_pdu(0, arm(1, 0)), unit=unit) is None
    assert master.request(read_pdu(4, 0, INPUT_COUNT), unit=unit) is None
    assert controller.state == State.IDLE and controller.accepted_sequence == 0
    assert controller.holding == [0] * HOLDING_COUNT
    assert registers(master.request(read_pdu(4, 0, INPUT_COUNT)))[Input.STATE] == State.IDLE  # unit 1 answers


def test_holding_registers_show_what_is_armed(master, controller):
    holding = read_pdu(3, 0, HOLDING_COUNT)
    assert master.request(write_pdu(Holding.WATCHDOG, [9])) == bytes([16, 0, 7, 0, 1])
    assert master.request(write_pdu(0, arm(1, 3))) == bytes([16, 0, 0, 0, 7])
    armed = [*arm(1, 3), 9, 0]  # CLAIM 0: no master claimed control
    assert registers(master.request(holding)) == armed
    assert master.request(write_pdu(0, arm(1, 3))) == bytes([16, 0, 0, 0, 7])  # a retransmission: acknowledged
    assert master.request(write_pdu(0, arm(1, 2))) == exception(16, ILLEGAL_VALUE)  # another block, used number
    assert master.request(write_pdu(0, arm(2, 99))) == exception(16, ILLEGAL_VALUE)  # light 99 of 4: refused
    assert master.request(struct.pack(">BHH", 6, Holding.LIGHT, 99)) == exception(6, ILLEGAL_ADDRESS)  # a part
    assert master.request(write_pdu(Holding.LIGHT, [1, 2, 50, 0, 5000])) == exception(16, ILLEGAL_ADDRESS)
    assert registers(master.request(holding)) == armed  # none of the refused values was stored
    assert controller.accepted_sequence == 1 and controller.state == State.ARMED

    fire = [int(Command.FIRE), 2, 0, 0, 50, 0, 5000]
    assert master.request(write_pdu(0, fire)) == bytes([16, 0, 0, 0, 7])
    assert registers(master.request(holding)) == [int(Command.FIRE), 2, *arm(1, 3)[2:], 9, 0]  # the fired parameters

    assert master.request(write_pdu(0, arm(3, 1))) == bytes([16, 0, 0, 0, 7])
    assert controller.state == State.ARMED
    abort = [int(Command.ABORT), 3, 0, 0, 50, 0, 5000]  # ABORT under the number just used: it still acts
    assert master.request(write_pdu(0, abort)) == bytes([16, 0, 0, 0, 7])
    assert controller.state == State.IDLE
    assert registers(master.request(holding)) == [int(Command.ABORT), 3, *arm(3, 1)[2:], 9, 0]


def command(code: Command, sequence: int) -> list[int]:
    return [int(code), sequence, 0, 0, 50, 0, 5000]


def test_used_numbers_are_remembered_and_abort_and_led_off_always_act(master, controller):
    """A command under any number the controller has used (not only the last) is either the retransmission
    of the block it was accepted with (acknowledged, nothing else happens) or refused with 3; ABORT and
    LED_BOARD_OFF act whatever their number. With only the last number remembered, the late copy of FIRE #2
    fired a second time, with the parameters of ARM #3."""
    ok, holding = bytes([16, 0, 0, 0, 7]), read_pdu(3, 0, HOLDING_COUNT)
    inputs = read_pdu(4, 0, INPUT_COUNT)

    def wait_completed(sequence: int) -> list[int]:
        deadline = time.monotonic() + 2
        while (regs := registers(master.request(inputs)))[Input.COMPLETED_SEQUENCE] != sequence:
            assert time.monotonic() < deadline, regs
        return regs

    assert master.request(write_pdu(Holding.WATCHDOG, [9])) == bytes([16, 0, 7, 0, 1])
    assert master.request(write_pdu(0, arm(1, 3))) == ok
    assert master.request(write_pdu(0, command(Command.FIRE, 2))) == ok
    wait_completed(2)
    assert master.request(write_pdu(0, arm(3, 1))) == ok
    assert master.request(write_pdu(0, command(Command.FIRE, 2))) == ok  # a late copy of FIRE #2: acknowledged
    assert master.request(write_pdu(0, arm(1, 2))) == exception(16, ILLEGAL_VALUE)  # another block under #1
    assert master.request(write_pdu(0, command(Command.LED_BOARD_ON, 2))) == exception(16, ILLEGAL_VALUE)
    regs = registers(master.request(inputs))
    assert (regs[Input.STATE], regs[Input.ACCEPTED_SEQUENCE], regs[Input.FLASH_COUNT_LO]) == (State.ARMED, 3, 1)
    assert controller.fires == 1 and not controller.led_board  # nothing of it ran: one flash, the LEDs off
    assert registers(master.request(holding)) == [*arm(3, 1), 9, 0]  # what is armed: ARM #3's light 1

    assert master.request(write_pdu(0, command(Command.ABORT, 1))) == ok  # ABORT under an old number acts
    regs = registers(master.request(inputs))
    assert (regs[Input.STATE], regs[Input.ACCEPTED_SEQUENCE]) == (State.IDLE, 3)  # numbering not moved back
    assert registers(master.request(holding)) == [int(Command.ABORT), 1, *arm(3, 1)[2:], 9, 0]
    assert master.request(write_pdu(0, arm(3, 1))) == ok  # ARM #3 again: a retransmission, it does not re-arm
    assert controller.state == State.IDLE

    assert master.request(write_pdu(0, command(Command.LED_BOARD_ON, 4))) == ok
    assert registers(master.request(read_pdu(4, Input.LED_BOARD, 1))) == [1]
    assert master.request(write_pdu(0, command(Command.LED_BOARD_OFF, 4))) == ok  # under the used #4: it acts
    assert registers(master.request(read_pdu(4, Input.LED_BOARD, 1))) == [0]
    assert master.request(write_pdu(0, command(Command.LED_BOARD_ON, 4))) == ok  # #4's block: a retransmission
    assert registers(master.request(read_pdu(4, Input.LED_BOARD, 1))) == [0]  # ... which does not switch it on

    assert master.request(write_pdu(0, arm(5, 2))) == ok  # a new number is a new command
    assert master.request(write_pdu(0, command(Command.FIRE, 6))) == ok
    regs = wait_completed(6)
    assert (regs[Input.ACTIVE_LIGHT], regs[Input.FLASH_COUNT_LO], regs[Input.ACCEPTED_SEQUENCE]) == (2, 2, 6)


def test_led_board_off_is_accepted_in_fault(master, controller):
    ok = bytes([16, 0, 0, 0, 7])
    controller.trip(Interlock.DOOR_OPEN)
    assert master.request(write_pdu(0, command(Command.LED_BOARD_ON, 1))) == exception(16, 4)
    assert master.request(write_pdu(0, command(Command.LED_BOARD_OFF, 2))) == ok  # in FAULT too: it is safe
    assert controller.accepted_sequence == 2 and controller.state == State.FAULT and not controller.led_board


def test_light_count_is_the_domes_camera_count(master, controller):
    assert registers(master.request(read_pdu(4, Input.LIGHT_COUNT, 1))) == [LIGHTS]
    assert master.request(write_pdu(Holding.WATCHDOG, [1])) is not None
    assert master.request(write_pdu(0, arm(1, LIGHTS))) == exception(16, ILLEGAL_VALUE)
    assert master.request(write_pdu(0, arm(1, LIGHTS - 1))) == bytes([16, 0, 0, 0, 7])
    assert controller.state == State.ARMED


def test_interlock_first_out_keeps_the_first_cause(wire, controller):
    master = wire[1]
    controller.trip(Interlock.DOOR_OPEN)
    controller.trip(Interlock.OVER_TEMPERATURE)  # a second trip while in FAULT
    inputs = registers(master.request(read_pdu(4, 0, INPUT_COUNT)))
    assert inputs[Input.STATE] == State.FAULT and inputs[Input.FAULT] == Fault.DOOR_OPEN  # the first cause
    assert inputs[Input.INTERLOCKS] == Interlock.DOOR_OPEN | Interlock.OVER_TEMPERATURE  # both live
    assert [(interlock, first) for _, interlock, first in controller.trips] == [
        (Interlock.DOOR_OPEN, True), (Interlock.OVER_TEMPERATURE, False)]  # the later trip, recorded on its own
    controller.clear(Interlock.DOOR_OPEN)
    controller.clear(Interlock.OVER_TEMPERATURE)
    assert master.request(write_pdu(0, [int(Command.RESET), 1, 0, 0, 50, 0, 5000])) == bytes([16, 0, 0, 0, 7])
    controller.trip(Interlock.OVER_TEMPERATURE)  # after RESET, a new first cause
    assert registers(master.request(read_pdu(4, Input.FAULT, 1))) == [Fault.OVER_TEMPERATURE]


# ---------------------------------------------------------------------------------------- RTU framing
def test_rtu_truncated_frame_then_good_requests_are_answered(wire, controller):
    master = wire[3]
    status = master.frame(read_pdu(4, 0, INPUT_COUNT))
    master.send(master.frame(write_pdu(0, arm(1, 0)))[:9])  # the line drops out mid-frame
    assert master.replies() == b""
    for _ in range(2):
        assert master.request(read_pdu(4, 0, INPUT_COUNT)) is not None
    master.send(status[:4])
    time.sleep(0.03)  # far more than 3.5 characters (1.8 ms at 19200 baud): the frame ended at the gap
    master.send(status[4:])
    assert master.replies() == b""  # neither half is a frame
    assert master.request(read_pdu(4, 0, INPUT_COUNT)) is not None
    assert controller.accepted_sequence == 0


def test_rtu_back_to_back_requests_are_both_answered(wire, controller):
    master = wire[3]
    master.port.reset_input_buffer()
    master.send(master.frame(write_pdu(Holding.WATCHDOG, [77])))
    time.sleep(0.005)  # the 3.5-character silence between the two frames, and a little more
    master.send(master.frame(read_pdu(4, 0, INPUT_COUNT)))
    replies = master.replies(timeout_s=1.0)
    write_reply = master.frame(bytes([16, 0, 7, 0, 1]))
    assert replies[:len(write_reply)] == write_reply, replies.hex()
    status = replies[len(write_reply):]
    assert len(status) == 5 + 2 * INPUT_COUNT and crc(status[:-2]) == status[-2:], status.hex()
    assert registers(status[1:-2])[Input.WATCHDOG_ECHO] == 77
