"""A simulated dome on a real Modbus TCP socket (or RTU on a serial pty), in the test's own event loop."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from paintlab.net import free_port
from rig_driver.cameras import SpoolCameraArray
from rig_driver.controller import ControllerClient
from rig_driver.modbus import ModbusLink
from rig_driver.registers import UNIT_ID
from rig_driver.sim.cameras import VirtualCameraArray
from rig_driver.sim.controller import FaultPlan, SimulatedController, TimingModel
from rig_driver.sim.server import rtu_server, tcp_server


@dataclass
class Dome:
    controller: SimulatedController
    virtual_cameras: VirtualCameraArray
    client: ControllerClient
    cameras: SpoolCameraArray
    url: str


@contextlib.asynccontextmanager
async def running_dome(tmp: Path, *, cameras: int = 6, frame=(24, 18), timing_scale: float = 0.0,
                       faults: FaultPlan | None = None, timeout_s: float = 0.3, paint: str = "silver-metallic",
                       rtu: tuple[str, str] | None = None):
    """``rtu=(controller_port, host_port)`` serves Modbus RTU on the first serial port and
    connects the client to the second (the two ends of a pty pair, or of a faulty line)."""
    virtual = VirtualCameraArray(cameras=cameras, frame_size=frame, spool=tmp / "spool", paint=paint,
                                 texture_resolution=64)
    controller = SimulatedController(light_count=cameras, timing=TimingModel(scale=timing_scale), faults=faults,
                                     on_trigger=virtual.on_trigger, on_abort=virtual.discard)
    if rtu is None:
        port = free_port()
        server = tcp_server(controller, "127.0.0.1", port)
        url = f"tcp://127.0.0.1:{port}"
    else:
        server = rtu_server(controller, rtu[0], 115200)
        url = f"rtu://{rtu[1]}?baudrate=115200"
    task = asyncio.create_task(server.serve_forever())
    await asyncio.sleep(0.2 if rtu else 0.05)
    client = ControllerClient(ModbusLink.from_url(url, timeout_s=timeout_s))
    try:
        yield Dome(controller, virtual, client, SpoolCameraArray(tmp / "spool", virtual.camera_ids), url)
    finally:
        client.close()
        await server.shutdown()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


def wait_for_port(port: int, timeout_s: float = 5.0) -> None:
    """Block until something accepts TCP connections on 127.0.0.1:port."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing listens on port {port} after {timeout_s} s") from None
            time.sleep(0.02)


@contextlib.contextmanager
def simulator(make_server):
    """Serve ``make_server()`` (built inside the loop, which its asyncio objects belong to) from a thread's own
    event loop; yields the server."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="simulator", daemon=True)
    thread.start()

    async def start():
        server = make_server()
        await server.serve_forever(background=True)  # returns once it listens (or has the port open)
        return server

    server = None
    try:
        server = asyncio.run_coroutine_threadsafe(start(), loop).result(timeout=5)
        yield server
    finally:
        if server is not None:
            asyncio.run_coroutine_threadsafe(server.shutdown(), loop).result(timeout=5)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout=5)
        if not thread.is_alive():
            loop.close()


class TcpMaster:
    """A Modbus TCP master of the test's own: a raw socket and MBAP framing, no pymodbus."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2)
        self.transaction = 0

    def request(self, pdu: bytes, unit: int = UNIT_ID) -> bytes:
        self.transaction += 1
        self.sock.sendall(struct.pack(">HHHB", self.transaction, 0, len(pdu) + 1, unit) + pdu)
        header = self._exactly(7)
        transaction, protocol, length, echoed_unit = struct.unpack(">HHHB", header)
        assert (transaction, protocol, echoed_unit) == (self.transaction, 0, unit)
        return self._exactly(length - 1)

    def _exactly(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            assert chunk, "the controller closed the connection"
            data += chunk
        return data

    def close(self) -> None:
        self.sock.close()


def write_pdu(address: int, values: list[int]) -> bytes:
    return struct.pack(f">BHHB{len(values)}H", 16, address, len(values), 2 * len(values), *values)


def read_pdu(function_code: int, address: int, count: int) -> bytes:
    return struct.pack(">BHH", function_code, address, count)


def exception(function_code: int, code: int) -> bytes:
    return bytes([function_code | 0x80, code])


def registers(reply: bytes) -> list[int]:
    assert reply[1] == len(reply) - 2, reply.hex()
    return list(struct.unpack(f">{reply[1] // 2}H", reply[2:]))
