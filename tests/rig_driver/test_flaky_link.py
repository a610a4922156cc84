"""The host over a flaky link, against a hand-written Modbus TCP peer on a real socket.

The peer answers read-input-registers (FC4) from a script, one entry per request: a good
reply, a short one (fewer registers than asked for), garbage, no reply at all, or a reply
that comes late, after the client's timeout, on the same connection (a stale transaction
id). Whatever it does, the client reports a link error (never a ValueError), the
controller client retries it away, and no stale reply is ever taken for a later answer.
"""

from __future__ import annotations

import asyncio
import struct

import pytest

from rig_driver.controller import ControllerClient, LinkLost, RetryPolicy
from rig_driver.modbus import LinkError, ModbusLink
from rig_driver.registers import INPUT_COUNT, PROTOCOL_VERSION, UNIT_ID, Input, State

pytestmark = pytest.mark.timeout(60)

GOOD = [0] * INPUT_COUNT
GOOD[Input.STATE] = int(State.IDLE)
GOOD[Input.LIGHT_COUNT] = 40
GOOD[Input.PROTOCOL_VERSION] = PROTOCOL_VERSION


def fc4_reply(tid: int, registers: list[int]) -> bytes:
    pdu = struct.pack(">BB", 4, 2 * len(registers)) + b"".join(struct.pack(">H", r) for r in registers)
    return struct.pack(">HHHB", tid, 0, len(pdu) + 1, UNIT_ID) + pdu


class ScriptedPeer:
    """Serves FC4 from ``script`` (one action per request, then "good" for ever)."""

    def __init__(self, script: list[str]):
        self.script = list(script)
        self.requests: list[tuple[int, int]] = []  # (connection number, transaction id)
        self.connections = 0

    async def serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        connection = self.connections
        try:
            while True:
                header = await reader.readexactly(7)
                tid, _, length, _ = struct.unpack(">HHHB", header)
                await reader.readexactly(length - 1)
                self.requests.append((connection, tid))
                action = self.script.pop(0) if self.script else "good"
                if action == "good":
                    writer.write(fc4_reply(tid, GOOD))
                elif action == "short":
                    writer.write(fc4_reply(tid, []))  # byte count 0: "expected 14 input registers, got 0"
                elif action == "garbage":
                    writer.write(struct.pack(">HHHB", tid, 0, 3, UNIT_ID) + b"\x04\xff")
                elif action == "late":  # answer after the client gave up, then the next request's too
                    await asyncio.sleep(0.4)
                    writer.write(fc4_reply(tid, [0xDEAD] * INPUT_COUNT))
                # "silent": no reply
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()


async def with_peer(script: list[str], body):
    peer = ScriptedPeer(script)
    server = await asyncio.start_server(peer.serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    link = ModbusLink.from_url(f"tcp://127.0.0.1:{port}", timeout_s=0.2)
    try:
        return await body(link, peer)
    finally:
        link.close()
        server.close()


@pytest.mark.parametrize("fault", ["short", "garbage", "silent"])
def test_a_bad_reply_is_a_link_error_and_the_next_request_gets_a_fresh_connection(fault):
    async def body(link, peer):
        with pytest.raises(LinkError):
            await link.read_input(0, INPUT_COUNT)
        registers = await link.read_input(0, INPUT_COUNT)
        return registers, peer.connections, link.reconnects

    registers, connections, reconnects = asyncio.run(with_peer([fault], body))
    assert registers == GOOD
    assert connections == 2 and reconnects == 1


def test_a_status_read_rides_out_short_and_garbled_replies():
    async def body(link, peer):
        client = ControllerClient(link)
        return await client.status(), len(peer.requests)

    status, requests = asyncio.run(with_peer(["short", "garbage", "short"], body))
    assert status.state == State.IDLE and status.light_count == 40
    assert requests == 4


def test_a_late_reply_is_never_taken_for_the_answer_to_a_later_request():
    """The late reply carries 0xDEAD registers and the first request's transaction id; it
    arrives on the old connection, which the client has dropped."""
    async def body(link, peer):
        client = ControllerClient(link)
        statuses = [await client.status() for _ in range(3)]
        return statuses, peer.requests

    statuses, requests = asyncio.run(with_peer(["late", "good", "late", "good"], body))
    assert all(s.state == State.IDLE and s.light_count == 40 for s in statuses)
    assert [connection for connection, _ in requests] == [1, 2, 2, 3, 3]


def test_a_controller_that_only_answers_short_is_a_lost_link_not_a_crash():
    async def body(link, peer):
        client = ControllerClient(link, retry=RetryPolicy(attempts=3, busy_backoff_s=0.0))
        with pytest.raises(LinkLost, match="short reply"):
            await client.status()
        return len(peer.requests)

    assert asyncio.run(with_peer(["short"] * 100, body)) == 3
