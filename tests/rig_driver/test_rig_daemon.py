"""The daemon's JSON-lines interface, and the engine over Modbus RTU on a serial pty."""

from __future__ import annotations

import asyncio
import json
import logging
import socket

from simdome import running_dome

from rig_driver import plan as plans
from rig_driver.capture import CaptureStore
from rig_driver.daemon import RigDaemon
from rig_driver.engine import Engine, EngineOptions

FAST = EngineOptions(frame_timeout_s=2.0, command_timeout_s=3.0, heartbeat_s=0.05)


async def _send(writer, reader, request, events):
    writer.write((json.dumps(request) + "\n").encode())
    await writer.drain()
    while True:
        message = json.loads(await asyncio.wait_for(reader.readline(), 10))
        if "event" in message:
            events.append(message)
        elif message.get("id") == request.get("id"):
            return message


def test_daemon_start_pause_resume_status_and_errors(tmp_path):
    async def scenario():
        async with running_dome(tmp_path, cameras=4, timing_scale=0.02) as dome:
            daemon = RigDaemon(dome.client, dome.cameras, tmp_path / "captures", options=FAST)
            server = await daemon.serve("127.0.0.1", 0)
            port = server.sockets[0].getsockname()[1]
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            events = [json.loads(await reader.readline())]
            bad = await _send(writer, reader, {"id": 1, "cmd": "fly"}, events)
            nothing = await _send(writer, reader, {"id": 2, "cmd": "pause"}, events)
            started = await _send(writer, reader, {"id": 3, "cmd": "start", "plan": "measurement",
                                                   "lights": [0, 1], "capture": "m-1"}, events)
            again = await _send(writer, reader, {"id": 4, "cmd": "start", "plan": "measurement", "capture": "m-2"},
                                events)
            await _send(writer, reader, {"id": 5, "cmd": "pause"}, events)
            while not any(e.get("state") == "paused" for e in events):
                events.append(json.loads(await asyncio.wait_for(reader.readline(), 10)))
            paused = await _send(writer, reader, {"id": 6, "cmd": "status"}, events)
            await _send(writer, reader, {"id": 7, "cmd": "resume"}, events)
            while not any(e.get("state") == "complete" for e in events):
                events.append(json.loads(await asyncio.wait_for(reader.readline(), 10)))
            writer.close()
            server.close()
            return bad, nothing, started, again, paused, events

    bad, nothing, started, again, paused, events = asyncio.run(asyncio.wait_for(scenario(), 60))
    assert events[0] == {"event": "state", "state": "idle"}
    assert not bad["ok"] and "valid: start, pause, resume, abort, status" in bad["error"]
    assert not nothing["ok"] and "no capture" in nothing["error"]
    assert started["ok"] and started["capture"].endswith("captures/m-1")
    assert not again["ok"] and "already running" in again["error"]
    assert paused["state"] == "paused"
    progress = [e for e in events if e["event"] == "progress"]
    assert [e["done"] for e in progress] == list(range(1, 9))  # 2 lights x 4 loops
    assert {(e["loop"], e["light"]) for e in progress} == {(loop, light) for loop in range(4) for light in (0, 1)}


def test_replies_show_the_state_after_the_command(tmp_path):
    """Each reply waits (here up to 5 s) for its command to take effect and shows the state it led to; one that takes
    effect later is named as pending. Before, resume answered "paused" and abort while paused "paused"."""
    async def scenario():
        async with running_dome(tmp_path, cameras=4, timing_scale=0.02) as dome:
            daemon = RigDaemon(dome.client, dome.cameras, tmp_path / "captures", options=FAST, settle_s=5.0)
            server = await daemon.serve("127.0.0.1", 0)
            reader, writer = await asyncio.open_connection("127.0.0.1", server.sockets[0].getsockname()[1])
            events = [json.loads(await reader.readline())]
            replies = {"start": await _send(writer, reader, {"id": 1, "cmd": "start", "plan": "measurement",
                                                             "lights": [0, 1, 2, 3], "capture": "m-1"}, events)}
            replies["pause"] = await _send(writer, reader, {"id": 2, "cmd": "pause"}, events)
            replies["status"] = await _send(writer, reader, {"id": 3, "cmd": "status"}, events)
            replies["resume"] = await _send(writer, reader, {"id": 4, "cmd": "resume"}, events)
            daemon.settle_s = 0  # a reply that does not wait: the pause is still to come
            replies["pause-now"] = await _send(writer, reader, {"id": 5, "cmd": "pause"}, events)
            daemon.settle_s = 5.0
            n = len(events)  # (events before the reply: none of them is this pause's)
            while not any(e.get("state") == "paused" for e in events[n:]):
                events.append(json.loads(await asyncio.wait_for(reader.readline(), 10)))
            replies["abort"] = await _send(writer, reader, {"id": 6, "cmd": "abort"}, events)
            writer.close()
            server.close()
            return replies

    replies = asyncio.run(asyncio.wait_for(scenario(), 60))
    assert {k: (r["ok"], r["state"], r["pending"]) for k, r in replies.items()} == {
        "start": (True, "running", None), "pause": (True, "paused", None), "status": (True, "paused", None),
        "resume": (True, "running", None), "pause-now": (True, "running", "pause"), "abort": (True, "aborted", None)}


def test_engine_over_modbus_rtu_on_a_serial_pty(tmp_path, pty_pair):
    plan = plans.measurement(range(4))

    async def scenario():
        async with running_dome(tmp_path, cameras=4, rtu=pty_pair, timeout_s=0.5) as dome:
            report = await Engine(dome.client, dome.cameras, CaptureStore(tmp_path / "cap"), plan, options=FAST).run()
            return report, dome.controller.flash_count

    report, flashes = asyncio.run(asyncio.wait_for(scenario(), 60))
    assert report.status == "complete", report.message
    assert flashes == 16
    steps = [r for r in CaptureStore(tmp_path / "cap").records() if r["type"] == "step"]
    assert [r["step"]["index"] for r in steps] == list(range(16))


BAD_STARTS = [  # (request, what the error must say)
    ({"cmd": "start", "plan": "measurement", "capture": 7}, "capture: Input should be a valid string"),
    ({"cmd": "start", "plan": "measurement", "lights": "abc", "capture": "m-2"}, "lights: Input should be a valid"),
    ({"cmd": "start", "plan": "measurement", "lights": [-1], "capture": "m-3"}, "greater than or equal to 0"),
    ({"cmd": "start", "plan": "measurement", "lights": [0, 999], "capture": "m-4"}, "lights 0..3, not 999"),
    ({"cmd": "start", "plan": "measurement", "lights": [70000], "capture": "m-5"}, "lights 0..3, not 70000"),
    ({"cmd": "start", "plan": "measurement", "lights": [1, 1], "capture": "m-6"}, "each light at most once"),
    ({"cmd": "start", "plan": "measurement", "lights": [], "capture": "m-7"}, "at least 1 item"),
    ({"cmd": "start", "plan": "measurement", "lights": [1.0], "capture": "m-8"}, "valid integer"),
    ({"cmd": "start", "plan": "measurement", "lights": [True], "capture": "m-8b"}, "valid integer"),
    ({"cmd": "start", "capture": "m-9"}, "plan: Field required"),
    ({"cmd": "start", "plan": "paint-it-black", "capture": "m-10"}, "plan: Input should be 'measurement'"),
    ({"cmd": "start", "plan": "led-board", "lights": [0], "capture": "m-11"}, "measurement plan only"),
    ({"cmd": "start", "plan": "measurement", "capture": "../m-12"}, "capture: String should match pattern"),
    ({"cmd": "start", "plan": "measurement", "capture": "m-13", "light": [0]}, "light: Extra inputs are not permitted"),
    ({"cmd": "pause", "now": True}, "now: Extra inputs are not permitted"),
]


def test_daemon_refuses_malformed_requests_with_a_reason_and_stays_usable(tmp_path, capfd, caplog):
    captures = tmp_path / "captures"

    async def scenario():
        async with running_dome(tmp_path, cameras=4) as dome:
            daemon = RigDaemon(dome.client, dome.cameras, captures, options=FAST)
            server = await daemon.serve("127.0.0.1", 0)
            port = server.sockets[0].getsockname()[1]
            reader, writer = await asyncio.open_connection("127.0.0.1", port, limit=1 << 20)
            events = [json.loads(await reader.readline())]

            async def raw(line: bytes) -> dict:
                writer.write(line + b"\n")
                await writer.drain()
                while "event" in (message := json.loads(await asyncio.wait_for(reader.readline(), 20))):
                    events.append(message)
                return message

            replies = [await _send(writer, reader, {**request, "id": n}, events)
                       for n, (request, _) in enumerate(BAD_STARTS)]
            specials = {
                "nan": await raw(b'{"id": 100, "cmd": "start", "plan": "measurement", "lights": [NaN], '
                                 b'"capture": "n"}'),
                "nan id": await raw(b'{"id": NaN, "cmd": "status"}'),
                "not an object": await raw(b"[1, 2]"),
                "not json": await raw(b'{"cmd": "status"'),
                "no cmd": await raw(b'{"id": 101}'),
                "nested": await raw(b"[" * 5000 + b"]" * 5000),
                "nested object": await raw(b'{"id": 102, "cmd": "start", "plan": ' + b'{"a": ' * 5000 + b"1"
                                           + b"}" * 5000 + b"}"),
                "1 MB": await raw(b'{"cmd": "status", "pad": "' + b"x" * (1 << 20) + b'"}'),
                "16 MB": await raw(b"[" * (16 << 20)),
            }
            status = await _send(writer, reader, {"id": 200, "cmd": "status"}, events)  # the connection still works
            writer.close()
            server.close()
            return replies, specials, status

    replies, specials, status = asyncio.run(asyncio.wait_for(scenario(), 60))
    for n, ((request, message), reply) in enumerate(zip(BAD_STARTS, replies, strict=True)):
        assert reply["id"] == n and reply["ok"] is False, (request, reply)
        assert message in reply["error"], (request, reply)
    assert specials["nan"] == {"id": 100, "ok": False, "error": specials["nan"]["error"]}
    assert specials["nan"]["error"].startswith("not JSON")
    assert specials["nan id"]["ok"] is False and specials["nan id"]["id"] is None
    assert specials["not an object"]["error"] == "a command is a JSON object"
    assert specials["not json"]["error"].startswith("not JSON")
    assert specials["no cmd"] == {"id": 101, "ok": False, "error": "no cmd; valid: start, pause, resume, abort, status"}
    assert "recursion limit" in specials["nested"]["error"]
    assert "recursion limit" in specials["nested object"]["error"]
    for size in ("1 MB", "16 MB"):
        assert specials[size] == {"id": None, "ok": False, "error": "line longer than 65536 bytes: skipped"}
    assert status["ok"] is True and status["state"] == "idle"
    assert not captures.exists() or not any(captures.iterdir())  # nothing refused left a directory behind
    assert "Traceback" not in capfd.readouterr().err
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_a_client_that_never_reads_its_replies_is_dropped_and_the_others_are_served(tmp_path, caplog):
    """It sends status requests and reads nothing: once its replies have nowhere to go for client_timeout_s,
    the daemon aborts its connection (and says so), and a client that reads is answered all along."""
    async def scenario():
        async with running_dome(tmp_path, cameras=4) as dome:
            daemon = RigDaemon(dome.client, dome.cameras, tmp_path / "captures", options=FAST, client_timeout_s=0.5)
            server = await daemon.serve("127.0.0.1", 0)
            port = server.sockets[0].getsockname()[1]
            sock = socket.socket()
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect: a small window
            sock.setblocking(False)
            await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", port))
            deaf_reader, deaf_writer = await asyncio.open_connection(sock=sock)
            deaf_writer.write(b'{"cmd": "status"}\n' * 40000)  # ~7 MB of replies asked for, none read
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            events = [json.loads(await reader.readline())]
            started = asyncio.get_running_loop().time()
            answered = []
            while not daemon.dropped and asyncio.get_running_loop().time() - started < 30:
                t0 = asyncio.get_running_loop().time()
                await _send(writer, reader, {"id": len(answered), "cmd": "status"}, events)
                answered.append(asyncio.get_running_loop().time() - t0)
                await asyncio.sleep(0.05)
            dropped_after = asyncio.get_running_loop().time() - started
            # the deaf client finds its connection ended once it reads what was already on its way
            received = 0
            try:
                while chunk := await asyncio.wait_for(deaf_reader.read(1 << 16), 10):
                    received += len(chunk)
                ended = "eof"
            except ConnectionResetError:
                ended = "reset"
            still = await _send(writer, reader, {"id": "after", "cmd": "status"}, events)
            deaf_writer.close()
            writer.close()
            server.close()
            return daemon.dropped, dropped_after, answered, received, ended, still

    dropped, dropped_after, answered, received, ended, still = asyncio.run(asyncio.wait_for(scenario(), 60))
    assert dropped == 1 and dropped_after < 15, dropped_after
    assert ended in ("eof", "reset") and received < 2 << 20  # bounded: far less than the 7 MB it asked for
    assert answered and max(answered) < 1.0  # the reading client was served while the deaf one was stuck
    assert still["ok"] and still["state"] == "idle"
    assert any("does not read its replies" in r.getMessage() for r in caplog.records)
