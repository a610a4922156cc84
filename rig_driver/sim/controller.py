"""The simulated dome controller: the state machine of docs/rig-protocol.md with timing.

It owns the registers; :mod:`rig_driver.sim.server` puts them behind real Modbus TCP or
RTU. Timing follows a model of the real hardware (flash recharge by flash quantity,
exposure, camera readout) multiplied by ``TimingModel.scale``: 1 for realistic runs,
0 for fast tests. Faults are injected through :class:`FaultPlan`.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from rig_driver.registers import (
    CLAIM_TIMEOUT_S,
    HOLDING_COUNT,
    INPUT_COUNT,
    ISO_VALUES,
    PROTOCOL_VERSION,
    SAFE_COMMANDS,
    SEQUENCE_MEMORY,
    Command,
    Fault,
    FlashQuantity,
    Holding,
    Input,
    Interlock,
    State,
    join_u32,
    split_u32,
)

log = logging.getLogger(__name__)

# Modbus exception codes the controller answers with (docs/rig-protocol.md).
ILLEGAL_ADDRESS = 2
ILLEGAL_VALUE = 3
DEVICE_FAILURE = 4
DEVICE_BUSY = 6
WATCHDOG_SCAN_S = 0.05  # how often the controller checks its watchdog on its own (a PLC's scan)


@dataclass(frozen=True)
class TimingModel:
    """Seconds each hardware action takes, before ``scale``."""

    charge_s: tuple[float, float, float] = (0.25, 0.6, 1.4)  # recharge after a flash, by FQ0..FQ2
    arm_s: float = 0.02
    flash_s: float = 0.002
    readout_s: float = 0.15  # slowest camera's readout and transfer
    watchdog_s: float = 3.0  # not scaled: a host that stops talking is a host that stopped
    scale: float = 1.0

    def seconds(self, value: float) -> float:
        return value * self.scale

    def event_seconds(self, flash_quantity: int, exposure_us: int) -> float:
        """Time of one flash event from ARM to completion, at this scale."""
        return self.seconds(self.arm_s + self.charge_s[flash_quantity] + exposure_us / 1e6 + self.flash_s
                            + self.readout_s)


@dataclass(frozen=True)
class FireEvent:
    """What the camera array sees when the controller triggers it."""

    sequence: int
    light: int
    flash_quantity: FlashQuantity
    iso: int
    exposure_us: int
    flash: bool  # False for EXPOSE (LED board, dark frames)
    led_board: bool
    misfire: bool  # the flash did not fire although commanded: dark frames
    time_s: float
    boot_id: int = 0  # the controller's boot identity: (boot_id, sequence) names the trigger


@dataclass
class FaultPlan:
    """Faults to inject, each keyed by the sequence number or call count that triggers it."""

    busy_writes: set[int] = field(default_factory=set)  # n-th command writes answered DEVICE_BUSY
    misfire_sequences: set[int] = field(default_factory=set)  # FIRE sequences whose flash does not fire
    interlock_after_fires: dict[int, Interlock] = field(default_factory=dict)  # trip after n fires
    interlock_clear_after_s: float = 0.2  # and clear again after this long (0: stay)
    reply_delay_s: float = 0.0  # every reply delayed by this much
    drop_replies: set[int] = field(default_factory=set)  # n-th request gets no reply (sleeps past timeout)


class SimulatedController:
    """The dome controller's behaviour, driven by register writes."""

    def __init__(self, *, light_count: int = 151, timing: TimingModel = TimingModel(),
                 faults: FaultPlan | None = None,
                 on_trigger: Callable[[FireEvent], Awaitable[None]] | None = None,
                 on_abort: Callable[[int, int], None] | None = None):
        self.light_count = light_count
        self.protocol_version = PROTOCOL_VERSION
        self.boot_id = secrets.randbelow(2**32 - 1) + 1  # drawn at power-up: 1..2^32-1
        self.timing = timing
        self.faults = faults or FaultPlan()
        self.on_trigger = on_trigger
        self.on_abort = on_abort  # (boot_id, sequence): a trigger cancelled after the cameras were triggered
        self.holding = [0] * HOLDING_COUNT
        self.state = State.IDLE
        self.fault = Fault.NONE
        self.accepted_sequence = 0
        self.completed_sequence = 0
        self.interlocks = Interlock.NONE
        self.trips: list[tuple[float, Interlock, bool]] = []  # every trip: (unix time, interlock, first-out)
        self.charged_at = 0.0  # monotonic time the capacitor is full again
        self.temperature_c = 31.5
        self.flash_count = 0
        self.active_light = 0
        self.led_board = False
        self.fires = 0
        self.command_writes = 0
        self.requests = 0
        self.last_watchdog = time.monotonic()
        self._watchdog_value = 0
        self._task: asyncio.Task | None = None
        self._watch: asyncio.Task | None = None  # the watchdog's own scan, while something it guards is live
        self._armed: dict | None = None
        self._triggered = 0  # the sequence of the last trigger that reached the cameras
        # registers 0..6 of each number accepted as a new command, the last SEQUENCE_MEMORY of them (since power-up)
        self._used: OrderedDict[int, list[int]] = OrderedDict()
        self.claim_timeout_s = CLAIM_TIMEOUT_S
        self._claim = 0  # the master id that holds control (CLAIM), 0: nobody
        self._claim_at = 0.0  # monotonic time of its master's last accepted write
        self._claimants: set[object] = set()  # the connections its master presented the claim on
        self.refused_unclaimed = 0  # writes refused because another master holds control

    # ------------------------------------------------------------------ registers
    def input_registers(self) -> list[int]:
        regs = [0] * INPUT_COUNT
        self._check_watchdog()
        charged = time.monotonic() >= self.charged_at  # recharging is CHARGE_PERCENT < 100, not an interlock
        regs[Input.STATE] = int(self.state)
        regs[Input.FAULT] = int(self.fault)
        regs[Input.ACCEPTED_SEQUENCE] = self.accepted_sequence
        regs[Input.COMPLETED_SEQUENCE] = self.completed_sequence
        regs[Input.INTERLOCKS] = int(self.interlocks)
        regs[Input.CHARGE_PERCENT] = 100 if charged else 50
        regs[Input.TEMPERATURE_DECI_C] = int(round(self.temperature_c * 10))
        regs[Input.FLASH_COUNT_HI], regs[Input.FLASH_COUNT_LO] = split_u32(self.flash_count % 2**32)
        regs[Input.ACTIVE_LIGHT] = self.active_light
        regs[Input.LED_BOARD] = int(self.led_board)
        regs[Input.LIGHT_COUNT] = self.light_count
        regs[Input.PROTOCOL_VERSION] = self.protocol_version
        regs[Input.WATCHDOG_ECHO] = self._watchdog_value
        regs[Input.BOOT_ID_HI], regs[Input.BOOT_ID_LO] = split_u32(self.boot_id)
        return regs

    def claim(self) -> int:
        """CLAIM as it reads now: the holder's id, or 0 when nobody holds it (or its claim lapsed)."""
        if self._claim and time.monotonic() - self._claim_at > self.claim_timeout_s:
            log.warning("claim of master %d lapsed (nothing written for %.0f s)", self._claim, self.claim_timeout_s)
            self._claim, self._claimants = 0, set()
            self.holding[Holding.CLAIM] = 0
        return self._claim

    def _write_claim(self, value: int, client: object) -> int | None:
        held = self.claim()
        if value == 0:  # release: only by the holder
            if held and client not in self._claimants:
                return DEVICE_FAILURE
            self._claim, self._claimants = 0, set()
        elif held and value != held:
            return DEVICE_FAILURE  # another master holds control
        else:
            if value != held:
                log.info("master %d claims control", value)
                self._claimants = set()
            self._claim = value
            self._claimants.add(client)
            self._claim_at = time.monotonic()
        self.holding[Holding.CLAIM] = self._claim
        return None

    def write_holding(self, address: int, values: list[int], client: object = None) -> int | None:
        """Apply a host write; returns a Modbus exception code, or None when accepted. ``client``: the
        connection it came on (one master may use several in turn; over RTU there is one line).

        The holding registers always show what the controller holds: COMMAND and SEQUENCE of the
        last accepted command, the parameters of the last accepted ARM (what is armed, while ARMED),
        and the last WATCHDOG value. Nothing that is refused, or that is a retransmission, is stored.
        """
        end = address + len(values)
        if address < 0 or end > HOLDING_COUNT:
            return ILLEGAL_ADDRESS
        written = dict(zip(range(address, end), values, strict=True))
        if Holding.CLAIM in written:
            if len(written) != 1:
                return ILLEGAL_ADDRESS  # CLAIM is written alone
            return self._write_claim(written[Holding.CLAIM], client)
        held = self.claim()
        if held and client not in self._claimants:
            self.refused_unclaimed += 1
            return DEVICE_FAILURE  # another master holds control: nothing is stored, the watchdog is not fed
        if held:
            self._claim_at = time.monotonic()
        self._check_watchdog()  # on every write too: a command that arrives after expiry meets the FAULT
        if Holding.WATCHDOG in written:
            value = written[Holding.WATCHDOG]
            if value != self._watchdog_value:  # only a changed value feeds it: a stuck writer does not
                self.last_watchdog = time.monotonic()
            self._watchdog_value = self.holding[Holding.WATCHDOG] = value
        block = range(Holding.COMMAND, Holding.EXPOSURE_US_LO + 1)
        touched = [register in written for register in block]
        if not any(touched):
            return None  # the heartbeat alone
        if not all(touched):
            return ILLEGAL_ADDRESS  # the command block is written whole, in one write, or not at all
        self.command_writes += 1
        if self.command_writes in self.faults.busy_writes:
            return DEVICE_BUSY
        new = [written[register] for register in block]
        sequence, code = new[Holding.SEQUENCE], new[Holding.COMMAND]
        if sequence == 0:
            return ILLEGAL_VALUE
        used = self._used.get(sequence)
        if used is not None and code not in SAFE_COMMANDS:
            # A used number: a retransmission of the block it was accepted with is acknowledged and does
            # nothing; a different block under it is refused (it is not the command that number stands for).
            return None if new == used else ILLEGAL_VALUE
        error = self._accept(Command(code) if code in Command._value2member_map_ else None, new)
        if error is None:
            if used is None:  # a new number (ABORT / LED_BOARD_OFF under a used one act, and renumber nothing)
                self._used[sequence] = new
                while len(self._used) > SEQUENCE_MEMORY:
                    self._used.popitem(last=False)
                self.accepted_sequence = sequence
            self.holding[Holding.COMMAND], self.holding[Holding.SEQUENCE] = code, sequence
            if code == Command.ARM:
                self.holding[Holding.LIGHT: Holding.EXPOSURE_US_LO + 1] = new[Holding.LIGHT:]
        return error

    # ------------------------------------------------------------------ behaviour
    def _accept(self, command: Command | None, regs: list[int]) -> int | None:
        if command is None:
            return ILLEGAL_VALUE
        busy = self.state in (State.FIRING, State.READING_OUT)
        if command == Command.ABORT:
            if self._task:
                self._task.cancel()
            self._disarm()
            self.led_board = False
            if self.state != State.FAULT:
                self.state = State.IDLE
            return None
        if command == Command.RESET:
            if self.state != State.FAULT:
                return None
            if self.interlocks:  # any interlock still open (door, temperature, capacitor): the fault stays
                return DEVICE_FAILURE
            self.state, self.fault = State.IDLE, Fault.NONE
            self.last_watchdog = time.monotonic()
            return None
        if command == Command.LED_BOARD_OFF:  # the LED board's way out: in every state (a trigger goes on)
            self.led_board = False
            return None
        if self.state == State.FAULT:
            return DEVICE_FAILURE
        if busy:
            return DEVICE_BUSY
        if command == Command.LED_BOARD_ON:
            if self._watchdog_expired():
                return DEVICE_FAILURE  # a host whose heartbeat has stopped cannot switch light on
            self.led_board = True
            self._start_watch()
            return None
        if command == Command.ARM:
            light, fq, iso = regs[Holding.LIGHT], regs[Holding.FLASH_QUANTITY], regs[Holding.ISO]
            exposure = join_u32(regs[Holding.EXPOSURE_US_HI], regs[Holding.EXPOSURE_US_LO])
            if not 0 <= light < self.light_count or fq not in (0, 1, 2) or iso not in ISO_VALUES:
                return ILLEGAL_VALUE
            if not 10 <= exposure <= 10_000_000:
                return ILLEGAL_VALUE
            if self.interlocks or self._watchdog_expired():
                return DEVICE_FAILURE  # an open interlock, or a host whose heartbeat has stopped
            self._armed = {"light": light, "fq": FlashQuantity(fq), "iso": iso, "exposure_us": exposure}
            self.state = State.ARMED
            self._start_watch()
            return None
        if command in (Command.FIRE, Command.EXPOSE):
            if self.state != State.ARMED:
                return DEVICE_FAILURE
            flash = command == Command.FIRE
            if flash and time.monotonic() < self.charged_at - 1e-9:
                return DEVICE_BUSY  # capacitor still charging: the host waits and re-sends
            self.state = State.FIRING
            self._task = asyncio.get_running_loop().create_task(self._fire(regs[Holding.SEQUENCE], flash))
            return None
        return ILLEGAL_VALUE

    async def _fire(self, sequence: int, flash: bool) -> None:
        armed = self._armed
        t = self.timing
        try:
            await asyncio.sleep(t.seconds(t.flash_s) + armed["exposure_us"] / 1e6 * t.scale)
            misfire = flash and sequence in self.faults.misfire_sequences
            event = FireEvent(sequence, armed["light"], armed["fq"], armed["iso"], armed["exposure_us"], flash,
                              self.led_board, misfire, time.time(), self.boot_id)
            if flash:
                self.flash_count += 1
                self.fires += 1
                self.active_light = armed["light"]
                self.charged_at = time.monotonic() + t.seconds(t.charge_s[armed["fq"]])
            self.state = State.READING_OUT
            self._triggered = sequence
            if self.on_trigger is not None:
                await self.on_trigger(event)
            await asyncio.sleep(t.seconds(t.readout_s))
            self.completed_sequence = sequence
            self._disarm()
            self.state = State.IDLE
            trip = self.faults.interlock_after_fires.pop(self.fires, None) if flash else None
            if trip:
                self.trip(trip, clear_after_s=self.faults.interlock_clear_after_s)
        except asyncio.CancelledError:
            self._disarm()
            if self._triggered == sequence and self.on_abort is not None:
                self.on_abort(self.boot_id, sequence)  # an aborted trigger never completes: no spool entry
            raise

    def trip(self, interlock: Interlock, *, clear_after_s: float = 0.0) -> None:
        """An interlock opens: disarm and fault. It stays open until :meth:`clear` (someone closes the
        door), or clears by itself after ``clear_after_s`` when that is above 0 (the fault plan's trips)."""
        self.interlocks |= interlock
        self._disarm()
        self.led_board = False
        if self._task and not self._task.done():
            self._task.cancel()
        fault = {Interlock.DOOR_OPEN: Fault.DOOR_OPEN, Interlock.OVER_TEMPERATURE: Fault.OVER_TEMPERATURE,
                 Interlock.CAPACITOR_FAULT: Fault.CAPACITOR_FAULT}[interlock]
        first = self.state != State.FAULT
        self.trips.append((time.time(), interlock, first))
        if first:  # first-out: the latched code is the first cause; a later trip does not overwrite it
            self.state, self.fault = State.FAULT, fault
        log.warning("interlock %s tripped%s", interlock.name,
                    "" if first else f" (in FAULT already: the latched fault stays {self.fault.name})")
        if clear_after_s > 0:
            asyncio.get_running_loop().call_later(clear_after_s, self.clear, interlock)

    def lose_power(self) -> None:
        """The supply drops (:class:`rig_driver.sim.dome.SimulatedDome`): a trigger in flight stops where it is, and
        nothing tidies up after it (no ``on_abort``: what the cameras spooled for it stays)."""
        self.on_abort = None
        if self._watch is not None:
            self._watch.cancel()
        if self._task is not None and not self._task.done():
            self._task.cancel()

    def clear(self, interlock: Interlock) -> None:
        self.interlocks &= ~interlock
        log.info("interlock %s cleared", interlock.name)

    def _disarm(self) -> None:
        self._armed = None
        self.led_board = False if self.state == State.FAULT else self.led_board

    def _watchdog_expired(self) -> bool:
        return time.monotonic() - self.last_watchdog > self.timing.watchdog_s

    def _guarded(self) -> bool:
        """Something the watchdog guards is live: the flash armed, a trigger in progress (an exposure open,
        however long), or the LED board on."""
        return self.led_board or self.state in (State.ARMED, State.FIRING, State.READING_OUT)

    def _check_watchdog(self) -> None:
        if not (self._guarded() and self._watchdog_expired()):
            return
        log.warning("watchdog expired (%.1f s without a new heartbeat) in %s%s: disarmed, LED board off",
                    time.monotonic() - self.last_watchdog, self.state.name,
                    ", LED board on" if self.led_board else "")
        if self.state == State.FAULT:  # (the LED board alone: FAULT keeps its first cause)
            self.led_board = False
            return
        self.state, self.fault = State.FAULT, Fault.WATCHDOG
        self.led_board = False
        if self._task is not None and not self._task.done():
            self._task.cancel()  # the trigger stops: it never completes, and its spool entry goes
        self._disarm()

    def _start_watch(self) -> None:
        """Run the watchdog on a timer while something it guards is live, so that a host that vanishes (no request
        at all) still has the flash disarmed and the light switched off within watchdog_s + one scan."""
        if self._watch is None or self._watch.done():
            self._watch = asyncio.get_running_loop().create_task(self._scan())

    async def _scan(self) -> None:
        while self._guarded():
            await asyncio.sleep(WATCHDOG_SCAN_S)
            self._check_watchdog()
