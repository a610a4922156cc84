"""The Modbus adapter: register reads and writes over TCP or RTU, and nothing else.

This is the only module that imports the pymodbus client; no pymodbus type leaves it.
Callers get lists of ints, or one of the exceptions below. The link itself never
retries a request (``retries=0``): whether a request may be repeated is decided one
layer up (:mod:`rig_driver.controller`), where command sequence numbers make that safe.

URLs: ``tcp://host:port`` and ``rtu:///dev/ttyUSB0?baudrate=115200&parity=N&stopbits=1``.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from urllib.parse import parse_qs, urlparse

from pymodbus import FramerType, ModbusException
from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient

from rig_driver.registers import UNIT_ID

log = logging.getLogger(__name__)


class LinkError(Exception):
    """The controller could not be reached or did not answer."""


class LinkTimeout(LinkError):
    """No reply within the timeout: the request may or may not have been executed."""


class Rejected(Exception):
    """The controller answered with a Modbus exception code."""

    NAMES = {1: "illegal function", 2: "illegal address", 3: "illegal value", 4: "device failure",
             6: "device busy"}

    def __init__(self, code: int):
        self.code = code
        super().__init__(f"controller refused the request: exception {code} ({self.NAMES.get(code, 'unknown')})")


@dataclass(frozen=True)
class Endpoint:
    kind: str  # "tcp" or "rtu"
    host: str = ""
    port: int = 0
    device: str = ""
    baudrate: int = 115200
    parity: str = "N"
    stopbits: int = 1

    @classmethod
    def parse(cls, url: str) -> Endpoint:
        parsed = urlparse(url)
        if parsed.scheme == "tcp":
            if not parsed.hostname or not parsed.port:
                raise ValueError(f"{url!r}: expected tcp://host:port")
            return cls("tcp", host=parsed.hostname, port=parsed.port)
        if parsed.scheme == "rtu":
            if not parsed.path:
                raise ValueError(f"{url!r}: expected rtu:///dev/ttyX?baudrate=115200")
            query = {k: v[-1] for k, v in parse_qs(parsed.query).items()}
            unknown = set(query) - {"baudrate", "parity", "stopbits"}
            if unknown:
                raise ValueError(f"{url!r}: unknown option(s) {', '.join(sorted(unknown))}; "
                                 f"valid: baudrate, parity, stopbits")
            return cls("rtu", device=parsed.path, baudrate=int(query.get("baudrate", 115200)),
                       parity=query.get("parity", "N").upper(), stopbits=int(query.get("stopbits", 1)))
        raise ValueError(f"{url!r}: unknown scheme {parsed.scheme!r}; valid: tcp://host:port, rtu:///dev/tty...")


class ModbusLink:
    """Register access to one controller. Async; one request in flight at a time."""

    def __init__(self, endpoint: Endpoint, *, timeout_s: float = 0.5, unit: int = UNIT_ID):
        self.endpoint = endpoint
        self.timeout_s = timeout_s
        self.unit = unit
        self._lock = asyncio.Lock()
        if endpoint.kind == "tcp":
            self._client = AsyncModbusTcpClient(endpoint.host, port=endpoint.port, timeout=timeout_s, retries=0,
                                                reconnect_delay=0.05, reconnect_delay_max=1.0)
        else:
            self._client = AsyncModbusSerialClient(endpoint.device, framer=FramerType.RTU,
                                                   baudrate=endpoint.baudrate, parity=endpoint.parity,
                                                   stopbits=endpoint.stopbits, bytesize=8, timeout=timeout_s,
                                                   retries=0, reconnect_delay=0.05, reconnect_delay_max=1.0)

    @classmethod
    def from_url(cls, url: str, **kwargs) -> ModbusLink:
        return cls(Endpoint.parse(url), **kwargs)

    async def connect(self) -> None:
        if not await self._client.connect():
            raise LinkError(f"cannot connect to the controller at {self.describe()}")

    def close(self) -> None:
        self._client.close()

    def describe(self) -> str:
        e = self.endpoint
        return f"tcp://{e.host}:{e.port}" if e.kind == "tcp" else f"rtu://{e.device}?baudrate={e.baudrate}"

    async def _call(self, what: str, coro_factory):
        async with self._lock:
            if not self._client.connected:
                await self.connect()
            try:
                response = await asyncio.wait_for(coro_factory(), timeout=self.timeout_s * 2 + 0.5)
            except TimeoutError:
                raise LinkTimeout(f"{what}: no reply from {self.describe()} within {self.timeout_s} s") from None
            except ModbusException as error:
                message = str(error)
                if "timeout" in message.lower() or "no response" in message.lower():
                    raise LinkTimeout(f"{what}: no reply from {self.describe()} ({message})") from None
                raise LinkError(f"{what}: {message}") from None
            if response.isError():
                code = getattr(response, "exception_code", 0)
                raise Rejected(int(code))
            return response

    async def read_input(self, address: int, count: int) -> list[int]:
        response = await self._call(f"read input registers {address}+{count}",
                                    lambda: self._client.read_input_registers(address, count=count,
                                                                              device_id=self.unit))
        return list(response.registers)

    async def read_holding(self, address: int, count: int) -> list[int]:
        response = await self._call(f"read holding registers {address}+{count}",
                                    lambda: self._client.read_holding_registers(address, count=count,
                                                                                device_id=self.unit))
        return list(response.registers)

    async def write(self, address: int, values: list[int]) -> None:
        await self._call(f"write registers {address}+{len(values)}",
                         lambda: self._client.write_registers(address, values, device_id=self.unit))
