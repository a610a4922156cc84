"""``paintlab rig daemon``: the engine as a service, with a command and event interface.

The interface (docs/rig-daemon.md) is JSON lines over TCP, one object per line. A
client sends commands and receives replies (with the command's ``id``) and, on the same
connection, every event the daemon publishes:

    -> {"id": 1, "cmd": "start", "plan": "measurement", "lights": [0, 1, 2], "capture": "m-0001"}
    <- {"id": 1, "ok": true, "capture": "/data/captures/m-0001"}
    <- {"event": "state", "state": "running", "done": 0, "total": 12}
    <- {"event": "progress", "step": 0, "key": "...", "loop": 0, "light": 0, "done": 1, "total": 12, ...}
    -> {"id": 2, "cmd": "pause"}          (deferred: takes effect at the next step boundary)
    -> {"id": 3, "cmd": "resume"} | {"cmd": "abort"} | {"cmd": "status"}

Starting a capture whose directory already holds a journal of the same plan resumes it.
"""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

from rig_driver import plan as plans
from rig_driver.cameras import CameraArray
from rig_driver.capture import CaptureStore
from rig_driver.controller import ControllerClient
from rig_driver.engine import Engine, EngineOptions, RunReport
from rig_driver.states import RigState

log = logging.getLogger(__name__)
SLOW_CLIENT_BYTES = 1 << 20  # a client this far behind on events is dropped, not waited for


class RigDaemon:
    def __init__(self, controller: ControllerClient, cameras: CameraArray, captures: Path, *,
                 options: EngineOptions | None = None, rig: dict | None = None):
        self.controller = controller
        self.cameras = cameras
        self.captures = Path(captures)
        self.options = options or EngineOptions()
        self.rig = rig or {}
        self.engine: Engine | None = None
        self.run_task: asyncio.Task | None = None
        self.last_report: RunReport | None = None
        self.last_event: dict = {"event": "state", "state": RigState.idle}
        self._clients: set[asyncio.StreamWriter] = set()

    def publish(self, event: dict) -> None:
        self.last_event = event if event.get("event") == "state" else self.last_event
        line = (json.dumps(event) + "\n").encode()
        for writer in list(self._clients):
            if writer.transport.get_write_buffer_size() > SLOW_CLIENT_BYTES:
                log.warning("dropping a client that does not read its events")
                self._clients.discard(writer)
                writer.close()
                continue
            try:
                writer.write(line)
            except (ConnectionError, RuntimeError):
                self._clients.discard(writer)

    def start(self, *, plan_name: str, lights: list[int] | None, capture: str) -> Path:
        if self.run_task and not self.run_task.done():
            raise ValueError("a capture is already running; pause, resume or abort it first")
        if plan_name not in plans.PLANS:
            raise ValueError(f"unknown plan {plan_name!r}; valid: {', '.join(plans.PLANS)}")
        if not capture or "/" in capture or capture.startswith("."):
            raise ValueError(f"capture must be a plain name, got {capture!r}")
        if plan_name == "measurement":
            plan = plans.measurement(lights if lights is not None else range(len(self.cameras.camera_ids)))
        else:
            plan = plans.PLANS[plan_name]()
        root = self.captures / capture
        store = CaptureStore(root)
        store.begin(plan, cameras=list(self.cameras.camera_ids), rig=self.rig)  # refuses another plan's capture
        self.engine = Engine(self.controller, self.cameras, store, plan, rig=self.rig, options=self.options,
                             emit=self.publish)
        self.run_task = asyncio.get_running_loop().create_task(self._run(self.engine))
        return root

    async def _run(self, engine: Engine) -> None:
        try:
            self.last_report = await engine.run()
        except Exception as error:  # the engine reports expected failures itself; this is the rest
            log.exception("capture run crashed")
            self.publish({"event": "state", "state": RigState.failed, "message": f"internal error: {error}"})

    def status(self) -> dict:
        report = self.last_report
        return {"state": self.engine.state if self.engine else RigState.idle, "last_event": self.last_event,
                "last_report": None if report is None else {"status": report.status, "message": report.message,
                                                             "steps_done": report.steps_done,
                                                             "steps_total": report.steps_total}}

    async def handle(self, request: dict) -> dict:
        cmd = request.get("cmd")
        if cmd == "start":
            root = self.start(plan_name=request.get("plan", "measurement"), lights=request.get("lights"),
                              capture=request.get("capture", ""))
            return {"capture": str(root)}
        if cmd in ("pause", "resume", "abort"):
            if self.run_task is None or self.run_task.done():
                raise ValueError(f"nothing to {cmd}: no capture is running")
            {"pause": self.engine.request_pause, "resume": self.engine.resume, "abort": self.engine.abort}[cmd]()
            return {"state": self.engine.state}
        if cmd == "status":
            return self.status()
        raise ValueError(f"unknown command {cmd!r}; valid: start, pause, resume, abort, status")

    async def serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._clients.add(writer)
        writer.write((json.dumps(self.last_event) + "\n").encode())
        try:
            while line := await reader.readline():
                request = None
                try:
                    request = json.loads(line)
                    if not isinstance(request, dict):
                        raise ValueError("a command is a JSON object")
                    reply = {"id": request.get("id"), "ok": True, **(await self.handle(request))}
                except (ValueError, json.JSONDecodeError) as error:
                    reply = {"id": request.get("id") if isinstance(request, dict) else None, "ok": False,
                             "error": str(error)}
                writer.write((json.dumps(reply) + "\n").encode())
                await writer.drain()
        except (ConnectionError, asyncio.CancelledError):
            pass  # the client went away, or the daemon is stopping: either way this connection ends here
        finally:
            self._clients.discard(writer)
            writer.close()

    def close_clients(self) -> None:
        """Hang up on every client (the daemon is stopping): each sees the connection end."""
        for writer in list(self._clients):
            writer.close()

    async def serve(self, host: str, port: int) -> asyncio.Server:
        return await asyncio.start_server(self.serve_client, host, port)
