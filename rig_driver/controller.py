"""The dome controller client: commands with sequence numbers, status, waiting.

Built on :class:`rig_driver.modbus.ModbusLink` and the register map; transport agnostic.
The rule that makes retries safe: every command carries a sequence number and the
controller executes a sequence number at most once. When a command write times out
the client reads ACCEPTED_SEQUENCE: if the controller has it, the command is done; if
not, the *same* write is sent again, which cannot fire twice. The transport itself
never retries.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import socket
import time
from dataclasses import dataclass

from rig_driver.modbus import LinkError, ModbusLink, Rejected
from rig_driver.registers import (
    INPUT_COUNT,
    PROTOCOL_VERSION,
    Command,
    FlashQuantity,
    Holding,
    State,
    Status,
    StepRequest,
    next_sequence,
)

log = logging.getLogger(__name__)

BUSY = 6
DEVICE_FAILURE = 4  # "not allowed now": a state that forbids it, or another master holding control


class ControllerError(Exception):
    """The controller refused a command or stopped answering; the message says which and why."""


class LinkLost(ControllerError):
    """The controller did not answer (or answered garbage) through every retry: the link, not
    the controller's state, is at fault. The engine suspends the run until it answers again."""


class NotInControl(ControllerError):
    """Another master holds control of the controller (its CLAIM): this host's writes are refused."""


def host_master_id() -> int:
    """This host's master id for CLAIM (1..65535): the same for every run on this machine, so that a run started
    again after a crash takes over its own claim at once (docs/rig-protocol.md, section 2.4)."""
    return int.from_bytes(hashlib.sha256(socket.gethostname().encode()).digest()[:2], "big") or 1


class ControllerRestarted(ControllerError):
    """The controller answers with another boot identity than the one this host accepted: it was
    power-cycled, its sequence numbers restarted, and what it held (ARMED, a trigger in flight) is
    gone. Raised by every status read and before every command until the host accepts the new
    identity (:meth:`ControllerClient.accept_boot`), after it has journaled it and re-verified the
    controller (docs/rig-protocol.md, section 3.5)."""

    def __init__(self, previous: int, status: Status):
        self.previous, self.status = previous, status
        super().__init__(f"the controller was power-cycled: boot id {previous:08x} -> {status.boot_id:08x}")


@dataclass(frozen=True)
class RetryPolicy:
    attempts: int = 6
    busy_backoff_s: float = 0.02
    poll_interval_s: float = 0.002


class ControllerClient:
    def __init__(self, link: ModbusLink, *, retry: RetryPolicy = RetryPolicy(), first_sequence: int = 1,
                 master_id: int | None = None):
        self.link = link
        self.master_id = master_id or host_master_id()  # written to CLAIM at connect and on every reconnect
        self.retry = retry
        self.sequence = first_sequence - 1
        self._watchdog = 0
        self.boot_id: int | None = None  # the boot identity this host accepted (read at connect)
        self.seen_boot_id: int | None = None  # the one the controller reported last
        self._reclaim = False  # claim control again before the next write (a new boot was accepted)
        link.on_reconnect = self._greet  # every connection opened again reads the boot identity first

    def _greet(self, registers: list[int]) -> None:
        """The first read on a connection opened again: refuse to talk on as before to a power-cycled controller."""
        try:
            status = Status.from_registers(registers)
        except ValueError as error:
            raise LinkError(f"read input registers on a new connection: undecodable reply: {error}") from None
        self._check_boot(status)

    def _check_boot(self, status: Status) -> None:
        self.seen_boot_id = status.boot_id
        if self.boot_id is not None and status.boot_id != self.boot_id:
            raise ControllerRestarted(self.boot_id, status)

    def accept_boot(self, boot_id: int) -> None:
        """Talk to the controller of this boot from now on (the host has journaled it, and re-verifies its state);
        the next write claims control of it first (a power-cycled controller holds no claim)."""
        self.boot_id = boot_id
        self._reclaim = self.link.claim is not None or self._reclaim

    async def connect(self) -> Status:
        """Connect and read the status: the controller's boot identity is accepted as it is now."""
        self.boot_id = None
        await self.link.connect()
        status = await self.status()
        self.boot_id = status.boot_id
        if status.protocol_version != PROTOCOL_VERSION:  # its registers would mean something else
            raise ControllerError(f"the controller speaks protocol version {status.protocol_version}; this host "
                                  f"speaks {PROTOCOL_VERSION} (docs/rig-protocol.md)")
        # Never reuse a sequence number the controller has already seen.
        self.sequence = max(self.sequence, status.accepted_sequence)
        # Only a changed WATCHDOG value feeds the watchdog: carry on from the value the controller holds.
        self._watchdog = status.watchdog_echo
        await self.claim()
        return status

    async def claim(self) -> None:
        """Claim control (CLAIM = this host's master id): refused while another master holds it."""
        self.link.claim = None
        try:
            await self.link.write(Holding.CLAIM, [self.master_id])
        except Rejected as error:
            holder = await self.link.read_holding(Holding.CLAIM, 1)
            raise NotInControl(f"another master ({holder[0]}) holds control of the controller at "
                               f"{self.link.describe()}; this host is master {self.master_id} ({error}). One "
                               f"master at a time: stop the other one, or wait until its claim lapses "
                               f"(docs/rig-protocol.md, section 2.4)") from None
        self.link.claim = self.master_id  # presented again on every new connection

    async def _claim_holder(self) -> int | None:
        """CLAIM as the controller reads it now (None if that read fails)."""
        try:
            return (await self.link.read_holding(Holding.CLAIM, 1))[0]
        except (LinkError, Rejected):
            return None

    async def release(self) -> None:
        """Give control up (CLAIM = 0)."""
        self.link.claim = None
        try:
            await self.link.write(Holding.CLAIM, [0])
        except (LinkError, Rejected) as error:
            log.warning("releasing the claim failed: %s", error)

    def close(self) -> None:
        self.link.close()

    async def status(self) -> Status:
        last: Exception | None = None
        for _ in range(self.retry.attempts):
            try:
                status = Status.from_registers(await self.link.read_input(0, INPUT_COUNT))
            except LinkError as error:  # reads are safe to repeat
                last = error
            except ValueError as error:  # registers that decode to no state: a garbled reply
                last = LinkError(f"read input registers: undecodable reply: {error}")
            except Rejected as error:
                raise ControllerError(f"controller refused a status read: {error}") from None
            else:
                self._check_boot(status)
                return status
            await asyncio.sleep(self.retry.busy_backoff_s)
        raise LinkLost(f"controller not answering: {last}")

    async def _claim_if_needed(self) -> None:
        if self._reclaim and (self.boot_id is None or self.seen_boot_id == self.boot_id):
            await self.claim()
            self._reclaim = False

    async def heartbeat(self) -> None:
        self._watchdog = (self._watchdog + 1) & 0xFFFF
        try:
            await self._claim_if_needed()
            await self.link.write(Holding.WATCHDOG, [self._watchdog])
        except (LinkError, Rejected, ControllerRestarted, NotInControl) as error:  # a restart: raised by next status
            log.warning("heartbeat failed: %s", error)

    async def command(self, command: Command, **fields) -> int:
        """Send one command; returns its sequence number once the controller accepted it."""
        self.sequence = next_sequence(self.sequence)
        request = StepRequest(command, self.sequence, **fields)
        registers = request.registers()
        for attempt in range(1, self.retry.attempts + 1):
            if self.boot_id is not None and self.seen_boot_id != self.boot_id:
                await self.status()  # raises ControllerRestarted while the new boot identity is not accepted
            try:
                await self._claim_if_needed()
                await self.link.write(Holding.COMMAND, registers)
                return request.sequence
            except LinkError as error:  # a timeout, or a reply lost on the way: did the write arrive?
                log.warning("%s #%d: %s; checking whether it arrived", command.name, request.sequence, error)
                try:
                    status = await self.status()
                except LinkLost:
                    continue
                if status.accepted_sequence == request.sequence:
                    return request.sequence
            except Rejected as error:
                if error.code == BUSY and attempt < self.retry.attempts:
                    await asyncio.sleep(self.retry.busy_backoff_s * attempt)
                    continue
                holder = await self._claim_holder() if error.code == DEVICE_FAILURE else None
                if holder not in (None, 0, self.master_id):
                    raise NotInControl(f"{command.name} #{request.sequence} refused: another master holds control "
                                       f"of the controller ({holder}; this host is master {self.master_id})") from None
                status = await self.status()
                raise ControllerError(f"{command.name} #{request.sequence} refused: {error} "
                                      f"(state {status.state.name}, fault {status.fault.name}, "
                                      f"interlocks {status.to_json()['interlocks']})") from None
        raise LinkLost(f"{command.name} #{request.sequence}: no confirmed delivery after "
                       f"{self.retry.attempts} attempts")

    async def wait_until(self, predicate, *, timeout_s: float, what: str) -> Status:
        deadline = time.monotonic() + timeout_s
        while True:
            status = await self.status()
            if predicate(status):
                return status
            if status.state == State.FAULT:
                raise ControllerError(f"waiting for {what}: controller in FAULT ({status.fault.name})")
            if time.monotonic() > deadline:
                raise ControllerError(f"waiting for {what}: timed out after {timeout_s:.1f} s "
                                      f"(state {status.state.name})")
            await asyncio.sleep(self.retry.poll_interval_s)

    async def arm(self, *, light: int, flash_quantity: FlashQuantity, iso: int, exposure_us: int,
                  timeout_s: float = 10.0) -> int:
        sequence = await self.command(Command.ARM, light=light, flash_quantity=flash_quantity, iso=iso,
                                      exposure_us=exposure_us)
        await self.wait_until(lambda s: s.state == State.ARMED and s.charge_percent >= 100, timeout_s=timeout_s,
                              what="ARMED and flash charged")
        return sequence

    async def fire(self, *, flash: bool = True, timeout_s: float = 10.0) -> int:
        """Trigger (flash and cameras, or cameras only) and wait until readout completed."""
        sequence = await self.command(Command.FIRE if flash else Command.EXPOSE)
        await self.wait_until(lambda s: s.completed_sequence == sequence, timeout_s=timeout_s,
                              what=f"completion of #{sequence}")
        return sequence

    async def abort(self) -> None:
        await self.command(Command.ABORT)

    async def reset(self) -> None:
        await self.command(Command.RESET)

    async def led_board(self, on: bool) -> None:
        await self.command(Command.LED_BOARD_ON if on else Command.LED_BOARD_OFF)
