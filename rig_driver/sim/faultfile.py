"""``paintlab rig sim --faults FILE``: the fault plan of docs/rig-protocol.md, section 12, as a JSON file.

    {
      "busy_writes": [3],                         the 3rd command write is answered with exception 6
      "misfire_sequences": [8],                   FIRE #8 completes without a flash (dark frames)
      "interlock_after_fires": {"5": "door"},     the door opens right after the 5th flash completes
      "interlock_clear_after_s": 0.5,             and closes again 0.5 s later (0: stays open)
      "reply_delay_s": 0.01,                      every reply 10 ms late
      "drop_replies": [40],                       the 40th request is never answered
      "missing_frames": [[12, "c003"]],           camera c003 delivers nothing for trigger #12
      "truncated_frames": [[14, "c000"]]          camera c000's frame of #14 is cut short
    }

Every key is optional; an unknown key, a wrong type or a value out of range is refused with
one clear sentence per problem (:class:`FaultFileError`), before the simulator starts.
Interlocks are named ``door``, ``temperature`` and ``capacitor`` (or DOOR_OPEN,
OVER_TEMPERATURE, CAPACITOR_FAULT).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, ValidationError, field_validator

from rig_driver.registers import Interlock
from rig_driver.sim.controller import FaultPlan

INTERLOCKS = {"door": Interlock.DOOR_OPEN, "temperature": Interlock.OVER_TEMPERATURE,
              "capacitor": Interlock.CAPACITOR_FAULT}


def interlock_named(name: str) -> Interlock:
    """``door``, ``temperature``, ``capacitor`` (or the register's names); ValueError for anything else."""
    key = name.strip().lower()
    for short, interlock in INTERLOCKS.items():
        if key in (short, interlock.name.lower()):
            return interlock
    raise ValueError(f"unknown interlock {name!r}; valid: {', '.join(INTERLOCKS)}")


Count = Annotated[StrictInt, Field(ge=1)]  # the n-th request, write or flash, counted from 1 at power-up
Sequence = Annotated[StrictInt, Field(ge=1, le=65535)]
Seconds = Annotated[StrictFloat | StrictInt, Field(ge=0, le=3600)]
CameraFault = tuple[Sequence, Annotated[str, Field(pattern=r"^c\d{3}$")]]


class FaultFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    busy_writes: list[Count] = []
    misfire_sequences: list[Sequence] = []
    interlock_after_fires: dict[str, str] = {}
    interlock_clear_after_s: Seconds = 0.2
    reply_delay_s: Annotated[StrictFloat | StrictInt, Field(ge=0, le=10)] = 0.0
    drop_replies: list[Count] = []
    missing_frames: list[CameraFault] = []
    truncated_frames: list[CameraFault] = []

    @field_validator("interlock_after_fires")
    @classmethod
    def _fires_and_interlocks(cls, value: dict[str, str]) -> dict[str, str]:
        for fires, name in value.items():
            if not fires.isdigit() or int(fires) < 1:
                raise ValueError(f"{fires!r} is not a flash count (1, 2, ...)")
            interlock_named(name)
        return value

    def plan(self) -> FaultPlan:
        return FaultPlan(busy_writes=set(self.busy_writes), misfire_sequences=set(self.misfire_sequences),
                         interlock_after_fires={int(n): interlock_named(name)
                                                for n, name in self.interlock_after_fires.items()},
                         interlock_clear_after_s=float(self.interlock_clear_after_s),
                         reply_delay_s=float(self.reply_delay_s), drop_replies=set(self.drop_replies))

    def camera_faults(self) -> dict[str, set]:
        """``VirtualCameraArray.faults``: {(sequence, camera)} by kind."""
        return {"missing": {tuple(f) for f in self.missing_frames},
                "truncated": {tuple(f) for f in self.truncated_frames}}


class FaultFileError(ValueError):
    """A fault file that cannot be used; the message names the file and every problem."""


def load_fault_file(path: str | Path) -> FaultFile:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise FaultFileError(f"{path}: cannot read the fault file: {error.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise FaultFileError(f"{path}: not JSON: {error}") from None
    if not isinstance(data, dict):
        raise FaultFileError(f"{path}: a fault file is a JSON object (docs/rig-protocol.md, section 12)")
    try:
        return FaultFile.model_validate(data)
    except ValidationError as error:
        problems = []
        for problem in error.errors(include_url=False):
            where = ".".join(str(part) for part in problem["loc"]) or "file"
            message = problem["msg"].removeprefix("Value error, ")
            if problem["type"] == "extra_forbidden":
                message = f"unknown key; valid: {', '.join(FaultFile.model_fields)}"
            problems.append(f"{where}: {message}")
        raise FaultFileError(f"{path}: {'; '.join(problems)}") from None


def fresh_plan(faults: FaultFile | None) -> FaultPlan:
    """A new controller's own copy of the plan (its counts start at its power-up)."""
    return faults.plan() if faults is not None else FaultPlan()
