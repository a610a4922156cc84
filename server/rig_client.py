"""Talking to a rig daemon (``paintlab rig daemon``, docs/rig-daemon.md): one command, one reply, a deadline.

The daemon speaks JSON lines over TCP and sends events on the same connection as the
replies; :func:`command` skips the events and returns the reply with its ``id``. Every
call has a deadline, so a daemon that is down (:class:`RigUnreachable`, 503) or hangs
(:class:`RigTimeout`, 504) becomes a clear error instead of a hung request. A command
the daemon refuses (a second ``start``, ``pause`` with nothing running) is
:class:`RigRefused` (409) with the daemon's own sentence.

The request handlers call :func:`command` from their worker threads (blocking sockets
with a deadline); the monitor (:mod:`server.rig_monitor`) keeps its own asyncio
connections with :func:`encode` and :func:`decode`.
"""

from __future__ import annotations

import itertools
import json
import socket
import time

from pydantic import JsonValue

from server.errors import ApiError

MAX_LINE_BYTES = 1 << 20  # a reply line longer than this is not the daemon talking
_ids = itertools.count(1)


class RigError(ApiError):
    """A rig daemon did not do what was asked; the message names the daemon."""


class RigUnreachable(RigError):
    def __init__(self, where: str, reason: str):
        super().__init__(503, f"the rig daemon at {where} does not answer: {reason}; check that `paintlab rig "
                              f"daemon` runs there and the network", code="rig_unreachable",
                         headers={"Retry-After": "5"})


class RigTimeout(RigError):
    def __init__(self, where: str, timeout_s: float):
        super().__init__(504, f"the rig daemon at {where} does not answer: no reply within {timeout_s:g} s (the "
                              f"command may still reach it; check the rig's status before repeating it)",
                         code="rig_timeout", headers={"Retry-After": "5"})


class RigRefused(RigError):
    def __init__(self, where: str, reason: str):
        super().__init__(409, f"the rig daemon at {where} refused: {reason}", code="rig_refused")


def encode(message: dict[str, JsonValue]) -> bytes:
    return (json.dumps(message, separators=(",", ":")) + "\n").encode()


def decode(line: bytes) -> dict[str, JsonValue] | None:
    """One line from the daemon as an object; None for a line that is not a JSON object."""
    try:
        message = json.loads(line)
    except (ValueError, UnicodeDecodeError):
        return None
    return message if isinstance(message, dict) else None


def command(host: str, port: int, request: dict[str, JsonValue], *, timeout_s: float = 3.0) -> dict[str, JsonValue]:
    """Send one command (``{"cmd": "start", ...}``) and return the daemon's reply without ``id`` and ``ok``.

    Raises :class:`RigUnreachable`, :class:`RigTimeout` or :class:`RigRefused`; never
    blocks past ``timeout_s`` in total.
    """
    where = f"{host}:{port}"
    request_id = next(_ids)
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as sock:
            sock.sendall(encode({**request, "id": request_id}))
            buffer = b""
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError
                sock.settimeout(remaining)
                chunk = sock.recv(65536)
                if not chunk:
                    raise RigUnreachable(where, "it closed the connection before replying")
                buffer += chunk
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    message = decode(line)
                    if message is None or "event" in message or message.get("id") != request_id:
                        continue  # an event, or a reply to someone else's command
                    if not message.get("ok"):
                        raise RigRefused(where, str(message.get("error") or "no reason given"))
                    return {k: v for k, v in message.items() if k not in ("id", "ok")}
                if len(buffer) > MAX_LINE_BYTES:
                    raise RigUnreachable(where, "it sent a line of over 1 MiB, which is not the rig daemon protocol")
    except TimeoutError:
        raise RigTimeout(where, timeout_s) from None
    except OSError as error:
        raise RigUnreachable(where, error.strerror or str(error) or type(error).__name__) from None
