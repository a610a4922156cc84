"""The daemon's JSON-lines interface, and the engine over Modbus RTU on a serial pty."""

from __future__ import annotations

import asyncio
import json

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
            again = await _send(writer, reader, {"id": 4, "cmd": "start", "capture": "m-2"}, events)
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
