"""The Modbus adapter: register reads and writes over TCP or RTU, and nothing else.

This is the only module that imports the pymodbus client; no pymodbus type leaves it.
Callers get lists of ints, or one of the exceptions below. The link itself never
retries a request (``retries=0``): whether a request may be repeated is decided one
layer up (:mod:`rig_driver.controller`), where command sequence numbers make that safe.

Every fault of the link is a :class:`LinkError`: no reply (:class:`LinkTimeout`), a
reply that does not parse, a short one (fewer registers than asked for), a dropped
connection. After any of them the connection is dropped and the next request opens a
fresh one (pymodbus's own reconnect is off), so a late reply to an earlier request
(a stale transaction id) can never be taken for the answer to a later one.

Every connection the link opens again after a fault is greeted before the request that
opened it: ``on_reconnect`` (when set) gets the controller's input registers, read on the
new connection first, and may refuse the connection by raising. The controller client
uses it to check the controller's boot identity (docs/rig-protocol.md, section 3.5)
before any write reaches a controller that may have been power-cycled meanwhile. A read
of all the input registers is not greeted: its reply is the same registers, which the
client checks itself. Then, when ``claim`` is set (the master id that holds control,
docs/rig-protocol.md section 2.4), it is written to CLAIM on the new connection, so that
the controller takes this connection's writes as the holder's; a refusal (another master
holds control now) is logged, and the request goes on (a read is open to every master; a
write is then refused by the controller).

URLs: ``tcp://host:port`` and ``rtu:///dev/ttyUSB0?baudrate=115200&parity=N&stopbits=1``.
"""

from __future__ import annotations

import asyncio
import logging
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import parse_qs, urlparse

from pymodbus import FramerType, ModbusException
from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient

from rig_driver.registers import INPUT_COUNT, UNIT_ID, Holding

log = logging.getLogger(__name__)


class LinkError(Exception):
    """The controller could not be reached or did not answer."""


class LinkTimeout(LinkError):
    """No reply within the timeout: the request may or may not have been executed."""


class Rejected(Exception):
    """The controller answered with a Modbus exception code."""

    NAMES = {1: "illegal function", 2: "illegal address", 3: "illegal value", 4: "device failure",
             6: "device busy", 11: "gateway target device failed to respond (another unit id)"}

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
        self.reconnects = 0  # fresh connections opened after a fault
        self.last_reply_at = time.monotonic()  # when the controller last answered (a refusal is an answer too)
        # Called with the input registers read first on every connection a request opens (after a fault), before
        # that request; what it raises is raised for the request, which is then not sent.
        self.on_reconnect: Callable[[list[int]], None] | None = None
        self.claim: int | None = None  # presented on every connection opened again (CLAIM)
        self._lock = asyncio.Lock()
        self._client = self._new_client()

    def _new_client(self):
        e, timeout_s = self.endpoint, self.timeout_s
        if e.kind == "tcp":  # reconnect_delay=0: pymodbus never reconnects by itself; _call does
            return AsyncModbusTcpClient(e.host, port=e.port, timeout=timeout_s, retries=0, reconnect_delay=0)
        return AsyncModbusSerialClient(e.device, framer=FramerType.RTU, baudrate=e.baudrate, parity=e.parity,
                                       stopbits=e.stopbits, bytesize=8, timeout=timeout_s, retries=0,
                                       reconnect_delay=0)

    def _drop_connection(self) -> None:
        """Forget the connection (and any reply still in flight on it): the next request opens a new one."""
        self._client.close()
        self._client = self._new_client()
        self.reconnects += 1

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

    async def _call(self, what: str, request, registers: int | None = None, *, greet: bool = True):
        """One request; ``registers``: how many registers the reply must carry; ``greet``: call
        ``on_reconnect`` first if this request opens a new connection."""
        async with self._lock:
            if not self._client.connected:
                try:
                    await self.connect()
                except (OSError, ModbusException) as error:
                    self._drop_connection()
                    raise LinkError(f"{what}: cannot connect to {self.describe()}: {error}") from None
                except LinkError:
                    self._drop_connection()
                    raise
                if greet and self.on_reconnect is not None:
                    greeting = await self._request(
                        f"{what}: read input registers 0+{INPUT_COUNT} on the new connection",
                        lambda client: client.read_input_registers(0, count=INPUT_COUNT, device_id=self.unit),
                        INPUT_COUNT)
                    try:
                        self.on_reconnect(list(greeting.registers))
                    except LinkError:  # a greeting that does not decode: this connection is no good either
                        self._drop_connection()
                        raise
                if self.claim:
                    await self._present_claim(what)
            return await self._request(what, request, registers)

    async def _present_claim(self, what: str) -> None:
        try:
            await self._request(f"{what}: write CLAIM on the new connection",
                                lambda client: client.write_register(Holding.CLAIM, self.claim, device_id=self.unit),
                                None)
        except Rejected as error:
            log.warning("the controller refused this host's claim (master %d) on a new connection: %s", self.claim,
                        error)

    async def _request(self, what: str, request, registers: int | None):
        try:
            response = await asyncio.wait_for(request(self._client), timeout=self.timeout_s * 2 + 0.5)
        except TimeoutError:
            self._drop_connection()
            raise LinkTimeout(f"{what}: no reply from {self.describe()} within {self.timeout_s} s") from None
        except ModbusException as error:
            self._drop_connection()
            message = str(error)
            if "timeout" in message.lower() or "no response" in message.lower():
                raise LinkTimeout(f"{what}: no reply from {self.describe()} ({message})") from None
            raise LinkError(f"{what}: {message}") from None
        except (OSError, ValueError, struct.error, AttributeError, IndexError) as error:  # a garbled reply
            self._drop_connection()
            raise LinkError(f"{what}: bad reply from {self.describe()}: {type(error).__name__}: {error}") from None
        if response is None:
            self._drop_connection()
            raise LinkError(f"{what}: empty reply from {self.describe()}")
        self.last_reply_at = time.monotonic()
        if response.isError():
            code = getattr(response, "exception_code", 0)
            raise Rejected(int(code))
        if registers is not None and len(getattr(response, "registers", None) or []) != registers:
            got = len(getattr(response, "registers", None) or [])
            self._drop_connection()
            raise LinkError(f"{what}: short reply from {self.describe()}: {got} of {registers} registers")
        return response

    async def read_input(self, address: int, count: int) -> list[int]:
        response = await self._call(f"read input registers {address}+{count}",
                                    lambda client: client.read_input_registers(address, count=count,
                                                                               device_id=self.unit), count,
                                    greet=not (address == 0 and count == INPUT_COUNT))
        return list(response.registers)

    async def read_holding(self, address: int, count: int) -> list[int]:
        response = await self._call(f"read holding registers {address}+{count}",
                                    lambda client: client.read_holding_registers(address, count=count,
                                                                                 device_id=self.unit), count)
        return list(response.registers)

    async def write(self, address: int, values: list[int]) -> None:
        await self._call(f"write registers {address}+{len(values)}",
                         lambda client: client.write_registers(address, values, device_id=self.unit))
