"""The engine that runs a capture plan on the dome: one owner of pause, resume, abort,
interlock suspension, step retry, crash recovery and cleanup.

Like bluesky's RunEngine it runs a plan step by step with deferred pause (at step
boundaries), suspension while an interlock is open, and ``finally`` cleanup that leaves
the rig safe (flashes disarmed, LED board off). Unlike it, it resumes after a crash:
the capture journal says which steps are complete, and the run continues at the first
incomplete one.

Each step: arm the cameras; ARM the controller (light, flash quantity, ISO, exposure);
wait for the flash to charge; FIRE (or EXPOSE without flash); wait for readout; collect
every camera's frame; check the frames (present, not dark from a misfire, not a
duplicate of the camera's previous frame, not truncated); write them and journal the
step. A step that fails its checks is retried with a new trigger.

A link that stops answering (every retry of a read or command timed out or came back
garbled: :class:`rig_driver.controller.LinkLost`) suspends the run like an open
interlock: it waits for the controller to answer again, for at most
``link_lost_timeout_s``, brings it back to IDLE and repeats the step it was on. A link
silent for longer fails the run; its journal continues it later (start it again).
A controller that answers with a new boot identity (it was power-cycled:
:class:`rig_driver.controller.ControllerRestarted`) suspends the run the same way: the
new identity is journaled, the controller re-verified (disarmed, no fault) and the step
repeated from a fresh ARM; nothing the earlier boot did (a sequence number, a spool
entry) is trusted. At run start the camera array's stale spool entries are quarantined.

Every committed frame file is checked against the journal's checksum on start (a resume)
and before the manifest: a damaged one is journaled (``frame-damaged``) and its step
captured again; damaged again, the run fails naming the file (docs/capture-format.md).

Frames are written by one writer thread while the next step is captured (at most
``MAX_PENDING_WRITES`` steps in flight, so memory stays bounded): a step counts as done,
and its progress event goes out, when its journal record is durable.
"""

from __future__ import annotations

import asyncio
import functools
import hashlib
import logging
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from rig_driver.cameras import CameraArray
from rig_driver.capture import CaptureStore, Frame
from rig_driver.controller import ControllerClient, ControllerError, ControllerRestarted, LinkLost, NotInControl
from rig_driver.modbus import LinkError
from rig_driver.plan import Plan, Step
from rig_driver.registers import Fault, State
from rig_driver.states import RUN_ENDS, RigState

log = logging.getLogger(__name__)

MAX_PENDING_WRITES = 2  # steps whose frames are being written while the next one is captured
MISFIRE_DN = 8  # a flash step is dark when no camera has more than MISFIRE_FRACTION of its pixels above this
# (5 sigma of the read noise: dark noise alone practically never reaches it, a dim flash loop does)
MISFIRE_FRACTION = 0.001
RESTART_SEQUENCE_MARGIN = 16  # after a controller power cycle: numbers skipped past the journal's highest
# (the commands of the steps in flight at a crash, not yet journaled; docs/rig-protocol.md, section 3.5)
SUSPENDING_FAULTS = {Fault.DOOR_OPEN, Fault.OVER_TEMPERATURE, Fault.CAPACITOR_FAULT, Fault.WATCHDOG}


class StepProblem(Exception):
    """A step's frames failed a check; the step is retried."""


class RunAborted(Exception):
    pass


@dataclass(frozen=True)
class EngineOptions:
    max_attempts: int = 3
    frame_timeout_s: float = 10.0
    command_timeout_s: float = 15.0
    heartbeat_s: float = 0.5
    suspend_poll_s: float = 0.05
    suspend_timeout_s: float = 3600.0
    link_lost_timeout_s: float = 60.0  # a link that stays silent this long fails the run (resumable from its journal)


@dataclass
class RunReport:
    status: RigState  # complete, aborted or failed (:data:`rig_driver.states.RUN_ENDS`)
    steps_total: int
    steps_done: int
    steps_this_run: int
    retries: int
    suspensions: int
    message: str = ""
    problems: list[str] = field(default_factory=list)
    seconds: float = 0.0
    overhead_s: list[float] = field(default_factory=list)  # per step: time not spent waiting on hardware


class Engine:
    def __init__(self, controller: ControllerClient, cameras: CameraArray, store: CaptureStore, plan: Plan, *,
                 rig: dict | None = None, options: EngineOptions = EngineOptions(),
                 emit: Callable[[dict], None] | None = None):
        self.controller = controller
        self.cameras = cameras
        self.store = store
        self.plan = plan
        self.rig = rig or {}
        self.options = options
        self.emit = emit or (lambda event: None)
        self.state = RigState.idle
        self._pause = asyncio.Event()
        self._resume = asyncio.Event()
        self._abort = False
        self._last_hash: dict[str, str] = {}
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="capture-writer")
        self._pending: deque = deque()
        self._boot_id: int | None = None  # the controller's boot identity this run started with
        self._reconnects = 0  # the link's reconnect count already journaled
        self._verified = False  # every committed frame file was checked against the journal at the end

    # ------------------------------------------------------------------ control
    def request_pause(self) -> None:
        """Pause at the next step boundary (deferred pause)."""
        self._resume.clear()
        self._pause.set()

    def resume(self) -> None:
        self._pause.clear()
        self._resume.set()

    def abort(self) -> None:
        self._abort = True
        self._resume.set()

    @property
    def pending(self) -> str | None:
        """A control request accepted but not yet in effect: ``start`` (not yet connected), ``pause`` (until the
        next step boundary), ``abort`` (until the run has ended); None when the state is what was asked for."""
        if self.state in RUN_ENDS:
            return None
        if self._abort:
            return "abort"
        if self._pause.is_set() and self.state != RigState.paused:
            return "pause"
        return "start" if self.state == RigState.idle else None

    def _set_state(self, state: RigState, **extra) -> None:
        self.state = state
        self.emit({"event": "state", "state": state, **extra})

    async def _checkpoint(self) -> None:
        if self._abort:
            raise RunAborted("aborted by request")
        if self._pause.is_set():
            await self._drain()  # paused means every captured step is on disk
            self._set_state(RigState.paused)
            await self._resume.wait()
            if self._abort:
                raise RunAborted("aborted by request")
            self._set_state(RigState.running)

    # ------------------------------------------------------------------ running
    async def run(self) -> RunReport:
        started = time.monotonic()
        self.store.begin(self.plan, cameras=list(self.cameras.camera_ids), rig=self.rig)
        await self._verify_frames("start")  # a committed frame damaged on disk since: its step is captured again
        done = self.store.completed_steps()
        report = RunReport(RigState.failed, len(self.plan.steps), len(done), 0, 0, 0)
        if done:
            self.store.log("resume", completed=len(done))
            log.info("resuming %s: %d of %d steps already complete", self.store.root, len(done), report.steps_total)
        heartbeat = None
        link_lost = False
        try:
            status = await self._connect(report)
            self._check_boot(status, journaled=self._journaled_boot())
            await self.controller.heartbeat()  # before the first ARM: the watchdog may have run out
            heartbeat = asyncio.create_task(self._heartbeat())
            await self._make_ready(status, report)
            await self._quarantine_stale()
            self._set_state(RigState.running, done=len(done), total=report.steps_total)
            for step in self.plan.steps:
                if step.index in done:
                    continue
                await self._checkpoint()
                await self._run_step(step, report)
            await self._drain()
            await self._recapture_damaged(report)
            report.status, report.message = RigState.complete, f"{report.steps_total} steps complete"
        except RunAborted as error:
            report.status, report.message = RigState.aborted, str(error)
        except (ControllerError, LinkError, StepProblem, OSError) as error:
            report.status, report.message = RigState.failed, str(error)
            log.error("run failed: %s", error)
            link_lost = isinstance(error, (LinkLost, LinkError))
        finally:
            if heartbeat:
                heartbeat.cancel()
            if report.status == RigState.failed and link_lost:  # nobody to tell: its watchdog disarms the flash
                self.store.log("unsafe", message="the link is lost; the controller's watchdog disarms it")
            else:
                await self._make_safe()
            try:
                await self._drain()
                if not self._verified:  # (a run that did not complete) the manifest lists no damaged step
                    report.steps_done -= len(await self._verify_frames("end"))
            except OSError as error:  # the frames of the last steps could not be written
                report.status, report.message = RigState.failed, str(error)
            report.seconds = time.monotonic() - started
            self.store.log("end", status=report.status, message=report.message, sequence=self.controller.sequence)
            self.store.write_manifest(status=report.status)
            self._writer.shutdown(wait=False)
            self._set_state(report.status, message=report.message, done=report.steps_done, total=report.steps_total)
        return report

    async def _verify_frames(self, when: str) -> list[dict]:
        """Check every committed frame file against its journaled checksum (in the writer thread: the event
        loop keeps the heartbeat going); journal the damaged ones (``frame-damaged``): no longer complete."""
        damaged = await asyncio.get_running_loop().run_in_executor(self._writer, self.store.verify)
        if damaged:
            self.store.mark_damaged(damaged, when=when)
            for fields in damaged:
                problem = (f"{fields['file']}: " + ("missing" if fields["found"] is None else
                                                    "does not match its journaled checksum")
                           + f"; step {fields['step']} is captured again")
                log.error("%s", problem)
                self.emit({"event": "fault", "step": fields["index"], "key": fields["step"], "problem": problem})
        return damaged

    async def _recapture_damaged(self, report: RunReport) -> None:
        """Before the manifest: every committed frame file is checked; a damaged one's step is captured again,
        once. A file damaged again after that stops the run with its name."""
        for check in (1, 2):
            damaged = await self._verify_frames("end")
            if not damaged:
                self._verified = True
                return
            report.steps_done -= len(damaged)
            if check == 2:
                raise OSError(f"frame file(s) damaged again after they were captured again: "
                              f"{', '.join(d['file'] for d in damaged)}")
            indices = {d["index"] for d in damaged}
            for step in self.plan.steps:
                if step.index in indices:
                    await self._checkpoint()
                    await self._run_step(step, report)
            await self._drain()

    async def _connect(self, report: RunReport):
        """Connect; a controller that cannot be reached yet is waited for (journaled) within the link window."""
        lost_at = None
        while True:
            try:
                status = await self.controller.connect()
                break
            except (LinkError, LinkLost) as error:
                if lost_at is None:
                    lost_at = time.monotonic()
                    report.suspensions += 1
                    self._set_state(RigState.suspended, reason=f"link lost: {error}")
                    self.store.log("suspended", reason=f"link lost: {error}")
                if self._abort:
                    raise RunAborted("aborted while the controller could not be reached") from None
                if time.monotonic() - lost_at > self.options.link_lost_timeout_s:
                    raise LinkLost(f"the controller could not be reached for {self.options.link_lost_timeout_s:.0f} "
                                   f"s ({error}); start the capture again once it answers") from None
                await asyncio.sleep(max(self.options.suspend_poll_s, 0.1))
        if lost_at is not None:
            self.store.log("resumed", reason="link", boot_id=status.boot_id, found=_found(status),
                           outage_s=round(time.monotonic() - lost_at, 3))
        self._reconnects = self.controller.link.reconnects
        return status

    def _journal_reconnects(self, step: Step) -> None:
        """Outages that the client's retries rode out (the link reopened, each new connection greeted and its
        boot identity found unchanged) are journaled with the step they happened in."""
        reconnects = self.controller.link.reconnects
        if reconnects > self._reconnects:
            self.store.log("reconnected", step=step.key, reconnects=reconnects - self._reconnects,
                           boot_id=self._boot_id)
        self._reconnects = reconnects

    def _journaled_boot(self) -> tuple[int | None, int]:
        """The last boot identity the journal holds, and the highest sequence number it holds."""
        boot, highest = None, 0
        for record in self.store.records():
            fields = record.get("controller", record)
            if isinstance(fields, dict) and fields.get("boot_id") is not None:
                boot = fields["boot_id"]
            if isinstance(fields, dict) and isinstance(fields.get("sequence"), int):
                highest = max(highest, fields["sequence"])
        return boot, highest

    def _check_boot(self, status, *, journaled: tuple[int | None, int] | None = None) -> None:
        """Journal the controller's boot identity; a changed one means it was power-cycled and its sequence
        numbers restarted: number on past every number already used (docs/rig-protocol.md, section 3.5)."""
        previous, highest = journaled if journaled is not None else (self._boot_id, self.controller.sequence)
        self._boot_id = status.boot_id
        self.store.log("controller", boot_id=status.boot_id, accepted_sequence=status.accepted_sequence)
        if previous is None or previous == status.boot_id:
            return
        self._journal_restart(previous, status.boot_id,
                              sequence=max(self.controller.sequence, highest + RESTART_SEQUENCE_MARGIN) % 0xFFFF)

    def _journal_restart(self, previous: int, boot_id: int, *, sequence: int, step: str | None = None) -> None:
        """The controller has a new boot identity: journal it, accept it, number on after ``sequence``."""
        log.warning("the controller was power-cycled (boot id %08x -> %08x): numbering on after #%d", previous,
                    boot_id, sequence)
        self.store.log("controller-restarted", previous=previous, boot_id=boot_id, sequence=sequence,
                       **({"step": step} if step else {}))
        self._boot_id = boot_id
        self.controller.sequence = sequence
        self.controller.accept_boot(boot_id)

    def _restarted(self, error: ControllerRestarted, step: Step | None = None) -> None:
        self._journal_restart(error.previous, error.status.boot_id, sequence=self.controller.sequence,
                              step=step.key if step else None)

    async def _quarantine_stale(self) -> None:
        """Put aside every spool entry left from before this run: none of them can belong to one of its triggers."""
        moved = await self.cameras.quarantine_stale()
        if moved:
            log.warning("quarantined %d stale spool entries: %s", len(moved), ", ".join(moved[:5]))
            self.store.log("spool-quarantined", entries=moved)

    async def _commit(self, step: Step, frames: list[Frame], controller: dict, attempt: int,
                      report: RunReport) -> None:
        write = functools.partial(self.store.write_step, step, frames, controller=controller, attempts=attempt)
        future = asyncio.get_running_loop().run_in_executor(self._writer, write)
        self._pending.append((future, step, attempt, report))
        while len(self._pending) > MAX_PENDING_WRITES:
            await self._drain_one()

    async def _drain_one(self) -> None:
        future, step, attempt, report = self._pending.popleft()
        record = await future
        report.steps_done += 1
        report.steps_this_run += 1
        self.emit({"event": "progress", "step": step.index, "key": step.key, "loop": step.loop, "light": step.light,
                   "done": report.steps_done, "total": report.steps_total, "frames": len(record["frames"]),
                   "attempts": attempt})

    async def _drain(self) -> None:
        while self._pending:
            await self._drain_one()

    async def _heartbeat(self) -> None:
        while True:
            await asyncio.sleep(self.options.heartbeat_s)
            await self.controller.heartbeat()

    async def _make_ready(self, status, report: RunReport) -> None:
        """Bring the controller to IDLE: abort leftovers of a crashed run, wait out interlocks."""
        if status.state in (State.ARMED, State.FIRING, State.READING_OUT):
            await self.controller.abort()
        if status.state == State.FAULT or status.interlocks:
            await self._suspend(report, status)

    async def _make_safe(self) -> None:
        try:
            try:
                await self.controller.abort()  # disarms the flash and switches the LED board off
            except ControllerRestarted as restarted:  # ABORT is safe for any boot: journal it, then send it
                self._restarted(restarted)
                await self.controller.abort()
        except NotInControl as error:  # another master holds control: it is that master's rig to make safe
            log.error("could not send ABORT: %s", error)
        except ControllerError as error:
            log.error("could not make the rig safe: %s", error)
            self.store.log("unsafe", message=str(error))

    async def _suspend(self, report: RunReport, status) -> None:
        """Wait until the interlocks clear, then reset the fault (suspender)."""
        report.suspensions += 1
        reason = status.fault.name if status.fault != Fault.NONE else ",".join(status.to_json()["interlocks"])
        self._set_state(RigState.suspended, reason=reason)
        self.store.log("suspended", reason=reason)
        deadline = time.monotonic() + self.options.suspend_timeout_s
        while True:
            if self._abort:
                raise RunAborted(f"aborted while suspended ({reason})")
            try:
                status = await self.controller.status()
            except ControllerRestarted as restarted:  # power-cycled while suspended: a fresh controller
                self._restarted(restarted)
                continue
            except LinkLost as lost:  # unreachable while suspended: wait for it (bounded), then poll on
                await self._wait_for_link(report, lost, verify=False)
                self._set_state(RigState.suspended, reason=reason)  # still held by what suspended it
                continue
            if not status.interlocks:  # every interlock closed: RESET can clear the fault
                break
            if time.monotonic() > deadline:
                raise ControllerError(f"interlock {reason} did not clear within {self.options.suspend_timeout_s} s")
            await asyncio.sleep(self.options.suspend_poll_s)
        if status.state == State.FAULT:
            await self.controller.reset()
        self.store.log("resumed", reason=reason)
        self._set_state(RigState.running)

    async def _wait_for_link(self, report: RunReport, error: LinkLost | ControllerRestarted,
                             step: Step | None = None, *, verify: bool = True) -> None:
        """The controller stopped answering, or answers as a new boot (power-cycled): wait (bounded) until it
        answers, journal a new boot identity, and bring it back to IDLE (abort a half-done trigger; wait out
        an interlock or reset a fault). The step it was on is then repeated from a fresh ARM. ``verify=False``
        (while suspended for an interlock, whose loop goes on checking the controller): only wait until it
        answers, and journal what it found."""
        lost_at = self.controller.link.last_reply_at  # its last answer: the outage began after it
        report.suspensions += 1
        restarted = isinstance(error, ControllerRestarted)
        reason = str(error) if restarted else f"link lost: {error}"
        log.warning("suspended: %s", reason)
        self._set_state(RigState.suspended, reason=reason)
        self.store.log("suspended", reason=reason)
        if restarted:
            self._restarted(error, step)
        timeout_s = self.options.link_lost_timeout_s
        deadline = time.monotonic() + timeout_s
        while True:
            if self._abort:
                raise RunAborted("aborted while the link was lost" if not restarted else
                                 "aborted while the controller restarted")
            try:
                status = await self.controller.status()
                found = status
                log.info("the controller answers (state %s, boot id %08x)", status.state.name, status.boot_id)
                if not verify:
                    break
                if status.state in (State.ARMED, State.FIRING, State.READING_OUT):
                    await self.controller.abort()
                if status.state == State.FAULT or status.interlocks:
                    await self._suspend(report, status)
                await self.controller.heartbeat()
                break
            except ControllerRestarted as again:  # (again) a new boot: journal it, then verify that one
                self._restarted(again, step)
                continue
            except LinkLost as again:
                if time.monotonic() > deadline:
                    raise LinkLost(f"the controller did not answer for {timeout_s:.0f} s ({again}); the capture "
                                   f"can be resumed from its journal once it answers") from None
            await asyncio.sleep(self.options.suspend_poll_s)
        # What the host verified: the boot identity it talks to now (the same one unless power-cycled, which
        # is journaled as controller-restarted), and what it found when the controller answered again.
        self.store.log("resumed", reason="controller restarted" if restarted else "link", boot_id=self._boot_id,
                       found=_found(found), outage_s=round(time.monotonic() - lost_at, 3))
        self._reconnects = self.controller.link.reconnects
        if verify:
            self._set_state(RigState.running)

    async def _run_step(self, step: Step, report: RunReport) -> None:
        attempt = 0
        while True:
            attempt += 1
            t0 = time.monotonic()
            try:
                frames, hardware_s, controller = await self._trigger(step)
                self._check(step, frames)
            except (LinkLost, ControllerRestarted) as error:
                await self._wait_for_link(report, error, step)
                attempt -= 1  # the link, or a power cycle, is not the step's fault
                continue
            except ControllerError as error:
                try:
                    status = await self.controller.status()
                except (LinkLost, ControllerRestarted) as lost:
                    await self._wait_for_link(report, lost, step)
                    attempt -= 1
                    continue
                if status.state == State.FAULT and status.fault in SUSPENDING_FAULTS:
                    await self._suspend(report, status)
                    attempt -= 1  # an interlock is not the step's fault
                    continue
                problem = f"step {step.key}, attempt {attempt}: {error}"
            except StepProblem as error:
                problem = f"step {step.key}, attempt {attempt}: {error}"
            else:
                for camera, frame in frames.items():
                    self._last_hash[camera] = frame.metadata["pixel_sha256"]
                ordered = [frames[c] for c in self.cameras.camera_ids]
                report.overhead_s.append(time.monotonic() - t0 - hardware_s)
                self._journal_reconnects(step)
                await self._commit(step, ordered, controller, attempt, report)
                return
            report.problems.append(problem)
            log.warning("%s", problem)
            self.store.log("retry", step=step.key, attempt=attempt, problem=problem, sequence=self.controller.sequence)
            self.emit({"event": "fault", "step": step.index, "key": step.key, "problem": problem})
            report.retries += 1
            try:
                await self.controller.abort()
            except ControllerError:
                pass
            if attempt >= self.options.max_attempts:
                raise StepProblem(f"{problem}; giving up after {attempt} attempts")
            await self._checkpoint()

    async def _trigger(self, step: Step) -> tuple[dict[str, Frame], float, dict]:
        """One trigger of the dome; returns frames, the time spent waiting on hardware, and status."""
        hardware_s = 0.0
        await self.cameras.arm(step)
        if step.kind in ("led-board", "exposure-series"):
            await self.controller.led_board(True)
        t = time.monotonic()
        await self.controller.arm(light=step.light, flash_quantity=step.flash_quantity, iso=step.iso,
                                  exposure_us=step.exposure_us, timeout_s=self.options.command_timeout_s)
        sequence = await self.controller.fire(flash=step.flash, timeout_s=self.options.command_timeout_s)
        # The frames of trigger (boot, sequence): the boot every status read since the FIRE has confirmed.
        frames = await self.cameras.collect(step, sequence, self.options.frame_timeout_s,
                                            boot_id=self.controller.boot_id)
        hardware_s += time.monotonic() - t
        status = await self.controller.status()
        for frame in frames.values():
            frame.metadata["pixel_sha256"] = hashlib.sha256(frame.pixels.tobytes()).hexdigest()
        return frames, hardware_s, {**status.to_json(), "sequence": sequence}

    def _check(self, step: Step, frames: dict[str, Frame]) -> None:
        missing = [c for c in self.cameras.camera_ids if c not in frames]
        if missing:
            raise StepProblem(f"{len(missing)} camera(s) delivered no frame: {', '.join(missing[:5])}")
        for camera, frame in frames.items():
            shape = frame.metadata.get("shape")
            if frame.pixels.dtype != np.uint16 or frame.pixels.ndim != 3 or (
                    shape is not None and list(frame.pixels.shape) != list(shape)):
                raise StepProblem(f"camera {camera}: truncated frame {frame.pixels.shape}, expected {shape}")
            if self._last_hash.get(camera) == frame.metadata["pixel_sha256"]:
                raise StepProblem(f"camera {camera}: frame identical to its previous one (stale buffer)")
        if step.flash and not any(np.count_nonzero(f.pixels > MISFIRE_DN) > MISFIRE_FRACTION * f.pixels.size
                                  for f in frames.values()):
            raise StepProblem(f"dark frames: no camera has more than {MISFIRE_FRACTION:.1%} of its pixels above "
                              f"{MISFIRE_DN} DN; the flash misfired")


def _found(status) -> dict:
    """What the host found when the controller answered again (journaled with ``resumed``)."""
    return {"state": status.state.name, "fault": status.fault.name, "interlocks": status.to_json()["interlocks"]}
