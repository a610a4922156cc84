"""The dome controller's Modbus register map (docs/rig-protocol.md), as plain data.

No transport here: this module says what each register means and converts between
register values and typed values. The Modbus adapter (:mod:`rig_driver.modbus`) moves
the words; the simulated controller (:mod:`rig_driver.sim.controller`) implements the
state machine behind them.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, IntFlag

UNIT_ID = 1
PROTOCOL_VERSION = 2  # 2: INTERLOCKS are trips only (recharging is CHARGE_PERCENT < 100); BOOT_ID; CLAIM


class Command(IntEnum):
    NONE = 0
    ARM = 1  # select light, flash quantity, ISO, exposure; charge and arm the flash
    FIRE = 2  # trigger flash and all cameras; completes after camera readout
    ABORT = 3  # disarm, LEDs off, back to IDLE from any state but FAULT
    RESET = 4  # clear a fault (only when no interlock is active)
    LED_BOARD_ON = 5  # geometric calibration board LEDs on (flashes stay off)
    LED_BOARD_OFF = 6
    EXPOSE = 7  # trigger cameras without a flash (LED board, exposure series)


class State(IntEnum):
    IDLE = 0
    ARMED = 1
    FIRING = 2
    READING_OUT = 3
    FAULT = 4


class Fault(IntEnum):
    NONE = 0
    DOOR_OPEN = 1
    OVER_TEMPERATURE = 2
    CAPACITOR_FAULT = 3  # the capacitor interlock tripped (not: recharging, which is no fault)
    WATCHDOG = 4
    FLASH_FAILED = 5
    CAMERA_TRIGGER = 6


class Interlock(IntFlag):
    """INTERLOCKS: the interlocks that are open (tripped) now. Never a status: the capacitor's recharge
    after a flash is CHARGE_PERCENT < 100 (:attr:`Status.recharging`), not a bit here."""

    NONE = 0
    DOOR_OPEN = 1
    OVER_TEMPERATURE = 2
    CAPACITOR_FAULT = 4  # the flash capacitor's interlock tripped (charging circuit, bleeder, ...)


class FlashQuantity(IntEnum):
    FQ0 = 0  # lowest energy
    FQ1 = 1
    FQ2 = 2  # full energy


ISO_VALUES = (50, 400)


class Holding(IntEnum):
    """Holding registers (function codes 3, 6, 16): written by the host."""

    COMMAND = 0
    SEQUENCE = 1
    LIGHT = 2
    FLASH_QUANTITY = 3
    ISO = 4
    EXPOSURE_US_HI = 5
    EXPOSURE_US_LO = 6
    WATCHDOG = 7
    CLAIM = 8  # the master that holds control: its id (1..65535), 0 while nobody does (docs/rig-protocol.md 2.4)


HOLDING_COUNT = 9
SEQUENCE_MEMORY = 256  # the controller remembers the blocks of its last 256 new sequence numbers (section 3.2)
SAFE_COMMANDS = frozenset({Command.ABORT, Command.LED_BOARD_OFF})  # act under any number, in any state
CLAIM_TIMEOUT_S = 10.0  # a claim lapses when its master has written nothing for this long


class Input(IntEnum):
    """Input registers (function code 4): reported by the controller."""

    STATE = 0
    FAULT = 1
    ACCEPTED_SEQUENCE = 2
    COMPLETED_SEQUENCE = 3
    INTERLOCKS = 4
    CHARGE_PERCENT = 5
    TEMPERATURE_DECI_C = 6
    FLASH_COUNT_HI = 7
    FLASH_COUNT_LO = 8
    ACTIVE_LIGHT = 9
    LED_BOARD = 10
    LIGHT_COUNT = 11
    PROTOCOL_VERSION = 12
    WATCHDOG_ECHO = 13
    BOOT_ID_HI = 14  # a random 32-bit value drawn at power-up (never 0): a new one means sequences restarted
    BOOT_ID_LO = 15


INPUT_COUNT = 16


def split_u32(value: int) -> tuple[int, int]:
    if not 0 <= value < 2**32:
        raise ValueError(f"value {value} does not fit in 32 bits")
    return value >> 16, value & 0xFFFF


def join_u32(hi: int, lo: int) -> int:
    return (hi << 16) | lo


def next_sequence(sequence: int) -> int:
    """Sequence numbers run 1..65535 and wrap to 1; 0 means "never"."""
    return sequence % 0xFFFF + 1


@dataclass(frozen=True)
class StepRequest:
    """What the host asks for with one command write."""

    command: Command
    sequence: int
    light: int = 0
    flash_quantity: FlashQuantity = FlashQuantity.FQ0
    iso: int = 50
    exposure_us: int = 5000

    def registers(self) -> list[int]:
        """Holding registers 0..6 in one block: a single FC16 write is atomic."""
        hi, lo = split_u32(self.exposure_us)
        return [int(self.command), self.sequence, self.light, int(self.flash_quantity), self.iso, hi, lo]


@dataclass(frozen=True)
class Status:
    """The controller's input registers, decoded."""

    state: State
    fault: Fault
    accepted_sequence: int
    completed_sequence: int
    interlocks: Interlock
    charge_percent: int
    temperature_c: float
    flash_count: int
    active_light: int
    led_board: bool
    light_count: int
    protocol_version: int
    watchdog_echo: int
    boot_id: int

    @classmethod
    def from_registers(cls, regs: list[int]) -> Status:
        if len(regs) < INPUT_COUNT:
            raise ValueError(f"expected {INPUT_COUNT} input registers, got {len(regs)}")
        return cls(
            state=State(regs[Input.STATE]),
            fault=Fault(regs[Input.FAULT]),
            accepted_sequence=regs[Input.ACCEPTED_SEQUENCE],
            completed_sequence=regs[Input.COMPLETED_SEQUENCE],
            interlocks=Interlock(regs[Input.INTERLOCKS]),
            charge_percent=regs[Input.CHARGE_PERCENT],
            temperature_c=regs[Input.TEMPERATURE_DECI_C] / 10.0,
            flash_count=join_u32(regs[Input.FLASH_COUNT_HI], regs[Input.FLASH_COUNT_LO]),
            active_light=regs[Input.ACTIVE_LIGHT],
            led_board=bool(regs[Input.LED_BOARD]),
            light_count=regs[Input.LIGHT_COUNT],
            protocol_version=regs[Input.PROTOCOL_VERSION],
            watchdog_echo=regs[Input.WATCHDOG_ECHO],
            boot_id=join_u32(regs[Input.BOOT_ID_HI], regs[Input.BOOT_ID_LO]),
        )

    @property
    def recharging(self) -> bool:
        """The flash capacitor is recharging after a flash: a status (FIRE waits), not an interlock."""
        return self.charge_percent < 100

    def to_json(self) -> dict:
        return {
            "state": self.state.name, "fault": self.fault.name, "accepted_sequence": self.accepted_sequence,
            "completed_sequence": self.completed_sequence,
            "interlocks": [flag.name for flag in Interlock if flag and flag in self.interlocks],
            "charge_percent": self.charge_percent, "recharging": self.recharging, "temperature_c": self.temperature_c,
            "flash_count": self.flash_count, "active_light": self.active_light, "led_board": self.led_board,
            "boot_id": self.boot_id,
        }
