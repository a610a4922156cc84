"""The simulated controller behind real Modbus: TCP, or RTU on a serial port (a pty).

The Modbus server here is the simulator's own (asyncio, no pymodbus), because the
protocol's conformance rules (docs/rig-protocol.md, section 1.1) are decided at the
frame level: only function codes 3, 4, 6 and 16 exist, every other one is exception 1;
a controller answers its own unit id only; quantities outside Modbus's limits are
exception 3; RTU frames are delimited by the 3.5-character silence. The daemon's side
of the wire is :mod:`rig_driver.modbus` (the pymodbus client), and both are tested
against peers that are neither (modbus-tk, mbpoll, raw sockets and ptys).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import struct

import serial

from rig_driver.registers import HOLDING_COUNT, INPUT_COUNT, UNIT_ID
from rig_driver.sim.controller import ILLEGAL_ADDRESS, ILLEGAL_VALUE, SimulatedController

log = logging.getLogger(__name__)

READ_HOLDING, READ_INPUT, WRITE_SINGLE, WRITE_MULTIPLE = 3, 4, 6, 16
FUNCTION_CODES = (READ_HOLDING, READ_INPUT, WRITE_SINGLE, WRITE_MULTIPLE)
ILLEGAL_FUNCTION = 1
GATEWAY_TARGET_FAILED = 0x0B  # TCP: a request for another unit id ("gateway target device failed to respond")
MAX_READ = 125  # Modbus: FC 3 / FC 4 read 1..125 registers
MAX_WRITE = 123  # Modbus: FC 16 writes 1..123 registers
BROADCAST = 0


def exception_pdu(function_code: int, code: int) -> bytes:
    return bytes([(function_code | 0x80) & 0xFF, code])


def crc16(data: bytes) -> bytes:
    """Modbus RTU CRC-16 (polynomial 0xA001, initial 0xFFFF), low byte first as on the wire."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc.to_bytes(2, "little")


class ModbusDevice:
    """One controller's Modbus PDUs: function code, quantity and address checks, then the controller."""

    def __init__(self, controller: SimulatedController, unit: int = UNIT_ID):
        self.controller = controller
        self.unit = unit
        self.silent = False  # an outage (SimulatedDome.outage): requests are heard by nobody, answered by nobody

    async def respond(self, pdu: bytes, client: object = None) -> bytes | None:
        """The reply PDU to a request PDU addressed to this unit; None: no reply (a dropped-reply fault)."""
        function_code = pdu[0]
        if function_code not in FUNCTION_CODES:
            return exception_pdu(function_code, ILLEGAL_FUNCTION)
        controller = self.controller
        controller.requests += 1
        faults = controller.faults
        if controller.requests in faults.drop_replies:
            await asyncio.sleep(3600)  # the reply never comes: the client's timeout fires
            return None
        if faults.reply_delay_s:
            await asyncio.sleep(faults.reply_delay_s)
        body = pdu[1:]
        if function_code in (READ_HOLDING, READ_INPUT):
            if len(body) != 4:
                return exception_pdu(function_code, ILLEGAL_VALUE)
            address, count = struct.unpack(">HH", body)
            if not 1 <= count <= MAX_READ:
                return exception_pdu(function_code, ILLEGAL_VALUE)
            size = HOLDING_COUNT if function_code == READ_HOLDING else INPUT_COUNT
            if address + count > size:
                return exception_pdu(function_code, ILLEGAL_ADDRESS)
            if function_code == READ_HOLDING:
                controller.claim()  # a lapsed claim reads 0
            registers = controller.holding if function_code == READ_HOLDING else controller.input_registers()
            values = registers[address: address + count]
            return bytes([function_code, 2 * count]) + struct.pack(f">{count}H", *values)
        if function_code == WRITE_SINGLE:
            if len(body) != 4:
                return exception_pdu(function_code, ILLEGAL_VALUE)
            address, value = struct.unpack(">HH", body)
            code = controller.write_holding(address, [value], client)
            return pdu if code is None else exception_pdu(function_code, code)
        # WRITE_MULTIPLE
        if len(body) < 5:
            return exception_pdu(function_code, ILLEGAL_VALUE)
        address, count, byte_count = struct.unpack(">HHB", body[:5])
        if not 1 <= count <= MAX_WRITE or byte_count != 2 * count or len(body) != 5 + byte_count:
            return exception_pdu(function_code, ILLEGAL_VALUE)
        values = list(struct.unpack(f">{count}H", body[5:]))
        code = controller.write_holding(address, values, client)
        return pdu[:5] if code is None else exception_pdu(function_code, code)


class _Server:
    """What callers use of a server: ``serve_forever`` (until ``shutdown``) and ``shutdown``."""

    def __init__(self) -> None:
        self._stopped = asyncio.Event()

    async def _listen(self) -> None:
        raise NotImplementedError

    async def _close(self) -> None:
        raise NotImplementedError

    async def serve_forever(self, *, background: bool = False) -> None:
        """Start serving; unless ``background``, return only after :meth:`shutdown`."""
        await self._listen()
        if not background:
            await self._stopped.wait()

    async def shutdown(self) -> None:
        self._stopped.set()
        await self._close()


class ModbusTcpServer(_Server):
    """Modbus TCP (MBAP framing). Requests on one connection are answered in order.

    A request for another unit id is answered with exception 0x0B (gateway target device failed to
    respond) and executes nothing; a frame whose protocol id is not 0, or whose length field is not
    that of a Modbus PDU, ends the connection (the stream cannot be resynchronised).
    """

    def __init__(self, device: ModbusDevice, host: str, port: int):
        super().__init__()
        self.device, self.host, self.port = device, host, port
        self._server: asyncio.Server | None = None
        self._connections: set[asyncio.StreamWriter] = set()

    async def _listen(self) -> None:
        self._server = await asyncio.start_server(self._serve, self.host, self.port)

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._connections.add(writer)
        try:
            while True:
                header = await reader.readexactly(7)
                transaction, protocol, length, unit = struct.unpack(">HHHB", header)
                if protocol != 0 or not 2 <= length <= 254:
                    log.warning("modbus tcp: protocol id %d, length %d: closing the connection", protocol, length)
                    return
                pdu = await reader.readexactly(length - 1)
                if self.device.silent:
                    continue  # an outage: the request never arrives
                if unit != self.device.unit:
                    reply = exception_pdu(pdu[0], GATEWAY_TARGET_FAILED)
                else:
                    reply = await self.device.respond(pdu, writer)  # the connection: which master's claim
                if reply is not None:
                    writer.write(struct.pack(">HHHB", transaction, 0, len(reply) + 1, unit) + reply)
                    await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass  # the master hung up, or the server is shutting down
        finally:
            self._connections.discard(writer)
            writer.close()

    async def _close(self) -> None:
        if self._server is not None:
            self._server.close()
        for writer in list(self._connections):
            writer.transport.abort()  # the connection's reader sees the end at once
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2)


class ModbusRtuServer(_Server):
    """Modbus RTU on a serial port: a frame is the bytes between two silences of 3.5 characters.

    Every received byte restarts a timer of ``frame_gap_s``; when it runs out, the bytes received
    since the last silence are one frame. A frame with a bad CRC, or one too short, is discarded
    (no reply), and so is a frame for another unit id, broadcast 0 included: on a shared RS-485 line
    only the addressed controller may talk. Requests are answered one at a time, in order.

    Within one silence-delimited chunk the bytes are also parsed as back-to-back frames, and a
    chunk that does not start with a good frame is hunted for one (a byte at a time): an operating
    system can hand over two frames, or a fragment and a frame, in one read even when they were
    sent with a gap on the wire.
    """

    def __init__(self, device: ModbusDevice, port: str, baudrate: int):
        super().__init__()
        self.device, self.port_name, self.baudrate = device, port, baudrate
        # 8N1 = 10 bits a character; Modbus fixes 1.75 ms above 19200 baud.
        self.frame_gap_s = max(3.5 * 10 / baudrate, 0.00175)
        self._serial: serial.Serial | None = None
        self._buffer = bytearray()
        self._timer: asyncio.TimerHandle | None = None
        self._queue: asyncio.Queue[bytes] = asyncio.Queue()
        self._worker: asyncio.Task | None = None
        self.discarded = 0  # chunks (or parts of chunks) that held no good frame for us

    async def _listen(self) -> None:
        self._serial = serial.Serial(self.port_name, self.baudrate, bytesize=8, parity="N", stopbits=1, timeout=0)
        self._serial.reset_input_buffer()  # a UART that powers up has heard nothing: what came while off is gone
        loop = asyncio.get_running_loop()
        loop.add_reader(self._serial.fileno(), self._readable)
        self._worker = loop.create_task(self._answer())

    def _readable(self) -> None:
        try:
            data = self._serial.read(4096)
        except serial.SerialException as error:
            log.warning("modbus rtu: read failed: %s", error)
            return
        if not data:
            return
        self._buffer += data
        if self._timer is not None:
            self._timer.cancel()
        self._timer = asyncio.get_running_loop().call_later(self.frame_gap_s, self._silence)

    def _silence(self) -> None:
        self._timer = None
        chunk, self._buffer = bytes(self._buffer), bytearray()
        for frame in self._frames(chunk):
            self._queue.put_nowait(frame)

    def _frames(self, chunk: bytes) -> list[bytes]:
        """The good frames in one chunk: CRC-checked, in order; everything else is discarded."""
        frames, at, skipped = [], 0, False
        while len(chunk) - at >= 4:
            size = self._frame_size(chunk, at)
            if size and at + size <= len(chunk) and crc16(chunk[at: at + size - 2]) == chunk[at + size - 2: at + size]:
                frames.append(chunk[at: at + size])
                at += size
                continue
            skipped = True
            at += 1
        if skipped or at < len(chunk):
            self.discarded += 1
        return frames

    @staticmethod
    def _frame_size(chunk: bytes, at: int) -> int:
        """The length of a request frame starting at ``at``, from its function code; 0 if unknown."""
        function_code = chunk[at + 1]
        if function_code in (READ_HOLDING, READ_INPUT, WRITE_SINGLE):
            return 8  # unit, fc, 4 bytes, crc
        if function_code == WRITE_MULTIPLE:
            return 9 + chunk[at + 6] if len(chunk) > at + 6 else 0
        # Any other function code: this controller does not know its layout; the whole rest is the frame.
        return len(chunk) - at

    async def _answer(self) -> None:
        while True:
            frame = await self._queue.get()
            unit, pdu = frame[0], frame[1:-2]
            if self.device.silent:
                continue  # an outage: the request never arrives
            if unit != self.device.unit:
                continue  # another station's request, or a broadcast: never answered, never executed
            reply = await self.device.respond(pdu, "rtu")  # one line, one master
            if reply is not None:
                adu = bytes([unit]) + reply
                self._serial.write(adu + crc16(adu))

    async def _close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        if self._worker is not None:
            self._worker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._worker
        if self._serial is not None:
            asyncio.get_running_loop().remove_reader(self._serial.fileno())
            self._serial.close()


def tcp_server(controller: SimulatedController, host: str, port: int) -> ModbusTcpServer:
    return ModbusTcpServer(ModbusDevice(controller), host, port)


def rtu_server(controller: SimulatedController, port: str, baudrate: int = 115200) -> ModbusRtuServer:
    return ModbusRtuServer(ModbusDevice(controller), port, baudrate)
