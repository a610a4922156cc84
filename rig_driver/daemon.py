"""``paintlab rig daemon``: the engine as a service, with a command and event interface.

The interface (docs/rig-daemon.md) is JSON lines over TCP, one object per line. A
client sends commands and receives replies (with the command's ``id``) and, on the same
connection, every event the daemon publishes:

    -> {"id": 1, "cmd": "start", "plan": "measurement", "lights": [0, 1, 2], "capture": "m-0001"}
    <- {"event": "state", "state": "running", "done": 0, "total": 12}
    <- {"id": 1, "ok": true, "capture": "/data/captures/m-0001", "state": "running", "pending": null}
    <- {"event": "progress", "step": 0, "key": "...", "loop": 0, "light": 0, "done": 1, "total": 12, ...}
    -> {"id": 2, "cmd": "pause"}          (deferred: takes effect at the next step boundary)
    -> {"id": 3, "cmd": "resume"} | {"cmd": "abort"} | {"cmd": "status"}

Starting a capture whose directory already holds a journal of the same plan resumes it.
A reply shows the state after its command (it waits up to ``settle_s`` for it to take
effect; what takes effect later is named in ``pending``).

Every line is validated at the boundary (:data:`Request`, pydantic, strict): a line that is
not one well-formed command gets ``{"ok": false, "error": ...}`` and changes nothing, and
the connection stays usable. Lines are at most :data:`MAX_LINE_BYTES`; a longer one is
answered with an error and skipped to its end.

A client that does not read what the daemon sends it is dropped (its connection aborted,
and logged), never waited for: when more than :data:`SLOW_CLIENT_BYTES` of events wait for
it, or when a reply cannot be handed to its connection within ``client_timeout_s``. Each
client's socket send buffer is :data:`CLIENT_SNDBUF` bytes, so what a stuck client holds in
the kernel is bounded too.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
from pathlib import Path
from typing import Annotated, Literal

import pydantic_core
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from rig_driver import plan as plans
from rig_driver.cameras import CameraArray
from rig_driver.capture import CaptureStore
from rig_driver.controller import ControllerClient
from rig_driver.engine import Engine, EngineOptions, RunReport
from rig_driver.states import RigState

log = logging.getLogger(__name__)
SLOW_CLIENT_BYTES = 1 << 20  # a client this far behind on events is dropped, not waited for
CLIENT_TIMEOUT_S = 10.0  # a reply that cannot be handed to the client's connection within this long: dropped
CLIENT_SNDBUF = 1 << 16  # each client's socket send buffer (fixed: the kernel does not grow it for a stuck client)
MAX_LINE_BYTES = 1 << 16  # a command line longer than this is refused (and skipped to its newline)
SETTLE_S = 0.25  # a reply waits this long at most for its command to take effect (well inside a client's timeout)
COMMANDS = ("start", "pause", "resume", "abort", "status")
PlanName = Literal[tuple(plans.PLANS)]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    id: int | str | None = None


class StartRequest(_Request):
    cmd: Literal["start"]
    plan: PlanName
    lights: list[Annotated[int, Field(ge=0)]] | None = Field(default=None, min_length=1)
    capture: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")]

    @field_validator("lights")
    @classmethod
    def _lights_of_the_dome(cls, lights: list[int] | None, info: ValidationInfo) -> list[int] | None:
        count = (info.context or {}).get("light_count")
        if lights is None or count is None:
            return lights
        outside = sorted({light for light in lights if light >= count})
        if outside:
            raise ValueError(f"the dome has lights 0..{count - 1}, not {', '.join(map(str, outside))}")
        if len(set(lights)) != len(lights):
            raise ValueError("each light at most once")
        return lights

    @model_validator(mode="after")
    def _lights_for_a_measurement(self) -> StartRequest:
        if self.lights is not None and self.plan != "measurement":
            raise ValueError(f"lights apply to the measurement plan only, not to {self.plan}")
        return self


class ControlRequest(_Request):
    cmd: Literal["pause", "resume", "abort", "status"]


Request = TypeAdapter(Annotated[StartRequest | ControlRequest, Field(discriminator="cmd")])


class BadRequest(ValueError):
    """A line that is not a well-formed command: the reply's error says why, in one sentence."""


def parse_request(line: bytes, *, light_count: int) -> StartRequest | ControlRequest:
    """One command line, validated: JSON (no NaN or Infinity, nesting bounded), then :data:`Request`."""
    try:
        data = pydantic_core.from_json(line, allow_inf_nan=False)
    except ValueError as error:
        raise BadRequest(f"not JSON: {error}") from None
    if not isinstance(data, dict):
        raise BadRequest("a command is a JSON object")
    try:
        return Request.validate_python(data, context={"light_count": light_count})
    except ValidationError as error:
        problems = []
        for problem in error.errors(include_url=False):
            if problem["type"] in ("union_tag_invalid", "union_tag_not_found"):
                what = f"unknown command {data['cmd']!r}" if "cmd" in data else "no cmd"
                raise BadRequest(f"{what}; valid: {', '.join(COMMANDS)}") from None
            where = ".".join(str(part) for part in problem["loc"][1:]) or "request"
            problems.append(f"{where}: {problem['msg']}")
        raise BadRequest(f"{data['cmd']}: {'; '.join(problems)}") from None


def _request_id(line: bytes) -> int | str | None:
    """The ``id`` of a line that fails validation, for its error reply (None if it has none usable). NaN is
    parsed here, so that a request refused for a NaN still gets its own id back."""
    try:
        data = pydantic_core.from_json(line)
    except ValueError:
        return None
    request_id = data.get("id") if isinstance(data, dict) else None
    return request_id if isinstance(request_id, int | str) and not isinstance(request_id, bool) else None


class RigDaemon:
    def __init__(self, controller: ControllerClient, cameras: CameraArray, captures: Path, *,
                 options: EngineOptions | None = None, rig: dict | None = None,
                 client_timeout_s: float = CLIENT_TIMEOUT_S, settle_s: float = SETTLE_S):
        self.controller = controller
        self.cameras = cameras
        self.captures = Path(captures)
        self.options = options or EngineOptions()
        self.rig = rig or {}
        self.engine: Engine | None = None
        self.run_task: asyncio.Task | None = None
        self.last_report: RunReport | None = None
        self.last_event: dict = {"event": "state", "state": RigState.idle}
        self.client_timeout_s = client_timeout_s
        self.settle_s = settle_s
        self._changed = asyncio.Event()  # set (and replaced) on every state event
        self.dropped = 0  # clients dropped because they did not read
        self._clients: set[asyncio.StreamWriter] = set()

    def _drop(self, writer: asyncio.StreamWriter, why: str) -> None:
        """Hang up on a client that does not read: abort (a close would wait to flush to it for ever)."""
        if writer.transport.is_closing() and writer not in self._clients:
            return
        self._clients.discard(writer)
        self.dropped += 1
        peer = writer.get_extra_info("peername")
        log.warning("dropping client %s: it does not read %s", peer, why)
        writer.transport.abort()

    def publish(self, event: dict) -> None:
        if event.get("event") == "state":
            self.last_event = event
            self._changed.set()  # wakes the replies waiting for their command to take effect
            self._changed = asyncio.Event()
        line = (json.dumps(event) + "\n").encode()
        for writer in list(self._clients):
            if writer.transport.get_write_buffer_size() > SLOW_CLIENT_BYTES:
                self._drop(writer, f"its events ({SLOW_CLIENT_BYTES} bytes wait for it)")
                continue
            try:
                writer.write(line)
            except (ConnectionError, RuntimeError):
                self._clients.discard(writer)

    async def _send(self, writer: asyncio.StreamWriter, message: dict) -> None:
        """A reply: written, then handed to the connection within ``client_timeout_s``, or the client is dropped."""
        writer.write((json.dumps(message) + "\n").encode())
        try:
            await asyncio.wait_for(writer.drain(), self.client_timeout_s)
        except TimeoutError:
            self._drop(writer, f"its replies (none taken for {self.client_timeout_s:g} s)")
            raise ConnectionAbortedError("client dropped") from None

    def start(self, *, plan_name: str, lights: list[int] | None, capture: str) -> Path:
        """Start (or resume) a validated request (:class:`StartRequest`)."""
        if self.run_task and not self.run_task.done():
            raise ValueError("a capture is already running; pause, resume or abort it first")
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

    async def _settled(self, cmd: str) -> dict:
        """The state after a command: wait (``settle_s`` at most) until it has taken effect, so that the reply
        shows the state it led to; a command that takes effect later (a pause at the next step boundary, an
        abort while a step runs) is named as ``pending``."""
        engine = self.engine
        deadline = asyncio.get_running_loop().time() + self.settle_s
        while engine.pending is not None or (cmd == "resume" and engine.state == RigState.paused):
            remaining = deadline - asyncio.get_running_loop().time()
            if remaining <= 0:
                break
            try:
                await asyncio.wait_for(self._changed.wait(), remaining)
            except TimeoutError:
                break
        return {"state": engine.state, "pending": engine.pending}

    def status(self) -> dict:
        report = self.last_report
        return {"state": self.engine.state if self.engine else RigState.idle,
                "pending": self.engine.pending if self.engine else None, "last_event": self.last_event,
                "last_report": None if report is None else {"status": report.status, "message": report.message,
                                                             "steps_done": report.steps_done,
                                                             "steps_total": report.steps_total}}

    async def handle(self, request: StartRequest | ControlRequest) -> dict:
        cmd = request.cmd
        if isinstance(request, StartRequest):
            root = self.start(plan_name=request.plan, lights=request.lights, capture=request.capture)
            return {"capture": str(root), **(await self._settled(cmd))}
        if cmd in ("pause", "resume", "abort"):
            if self.run_task is None or self.run_task.done():
                raise ValueError(f"nothing to {cmd}: no capture is running")
            {"pause": self.engine.request_pause, "resume": self.engine.resume, "abort": self.engine.abort}[cmd]()
            return await self._settled(cmd)
        return self.status()

    async def reply(self, line: bytes) -> dict:
        """The reply to one command line: ``ok`` with the command's result, or ``ok: false`` with why not."""
        try:
            request = parse_request(line, light_count=len(self.cameras.camera_ids))
        except BadRequest as error:
            return {"id": _request_id(line), "ok": False, "error": str(error)}
        try:
            return {"id": request.id, "ok": True, **(await self.handle(request))}
        except (ValueError, OSError) as error:  # refused now (a capture runs, another plan's journal), or the disk
            return {"id": request.id, "ok": False, "error": str(error)}

    async def serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, CLIENT_SNDBUF)
        self._clients.add(writer)
        writer.write((json.dumps(self.last_event) + "\n").encode())
        skipping = False  # inside a line that was too long: its rest is dropped up to its newline
        try:
            while True:
                try:
                    line = await reader.readuntil(b"\n")
                except asyncio.IncompleteReadError as end:
                    if end.partial.strip() and not skipping:
                        await self._send(writer, await self.reply(end.partial))
                    return
                except asyncio.LimitOverrunError as overrun:
                    await reader.readexactly(overrun.consumed)
                    if not skipping:
                        skipping = True
                        await self._send(writer, {"id": None, "ok": False,
                                                  "error": f"line longer than {MAX_LINE_BYTES} bytes: skipped"})
                    continue
                if skipping:
                    skipping = False  # the newline that ends the long line
                    continue
                if not line.strip():
                    continue
                await self._send(writer, await self.reply(line))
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
        return await asyncio.start_server(self.serve_client, host, port, limit=MAX_LINE_BYTES)
