"""The rig daemon's states, as its ``state`` events and ``status`` replies name them (the API reads them too)."""

from __future__ import annotations

from enum import StrEnum


class RigState(StrEnum):
    """What the engine is doing; the last three end a run (they are also a :class:`RunReport`'s ``status``)."""

    idle = "idle"
    running = "running"
    paused = "paused"
    suspended = "suspended"  # an interlock holds the run (door open, ...)
    complete = "complete"
    aborted = "aborted"
    failed = "failed"


RUN_ENDS = frozenset({RigState.complete, RigState.aborted, RigState.failed})
