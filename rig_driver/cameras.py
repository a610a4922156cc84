"""The camera-array protocol, and the spool implementation the simulated dome uses.

The engine sees cameras only through :class:`CameraArray`:

* ``camera_ids``: the cameras, in dome order;
* ``await arm(step)``: get every camera ready for the next hardware trigger with the
  step's exposure and ISO (the trigger itself comes from the controller's line);
* ``await collect(step, sequence, timeout_s, boot_id=...)``: the frames of the trigger
  (boot_id, sequence): that sequence number under that controller boot identity, one per
  camera that delivered (missing cameras are simply absent);
* ``await quarantine_stale()``: at run start, put aside whatever earlier triggers left, so
  that none of it can be collected for a trigger of this run; returns what was put aside;
* ``await health()``: ``{camera: "ok" | reason}``.

A real camera SDK plugs in by implementing these four members (docs/rig-protocol.md,
"Cameras"). :class:`SpoolCameraArray` is the implementation for cameras that deliver
each frame as a file into a spool directory, which is how the simulated dome delivers
them: ``SPOOL/<boot id>-<sequence>/<camera>.npy`` and a ``complete.json`` in the same
directory, written when the array has delivered what it is going to deliver. The boot id
(the controller's BOOT_ID, 8 hex digits) is part of the key because sequence numbers
restart when the controller is power-cycled (docs/rig-protocol.md, sections 3.5, 11.3).
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Protocol

import numpy as np

from rig_driver.capture import Frame
from rig_driver.plan import Step


class CameraArray(Protocol):
    camera_ids: tuple[str, ...]

    async def arm(self, step: Step) -> None: ...

    async def collect(self, step: Step, sequence: int, timeout_s: float, *, boot_id: int) -> dict[str, Frame]: ...

    async def quarantine_stale(self) -> list[str]: ...

    async def health(self) -> dict[str, str]: ...


QUARANTINE = ".quarantine"  # SPOOL/.quarantine/<run start>/: stale entries, moved aside, never collected


def spool_entry(boot_id: int, sequence: int) -> str:
    """The spool directory name of trigger (boot_id, sequence): ``3fa2c001-36``."""
    return f"{boot_id:08x}-{sequence}"


class SpoolCameraArray:
    """Cameras that deliver frames as files into ``spool`` (see the module docstring)."""

    def __init__(self, spool: str | Path, camera_ids: tuple[str, ...], *, poll_s: float = 0.002):
        self.spool = Path(spool)
        self.camera_ids = tuple(camera_ids)
        self.poll_s = poll_s
        self.spool.mkdir(parents=True, exist_ok=True)

    async def arm(self, step: Step) -> None:
        return None  # the spool cameras take exposure and ISO from the trigger metadata

    async def collect(self, step: Step, sequence: int, timeout_s: float, *, boot_id: int) -> dict[str, Frame]:
        directory = self.spool / spool_entry(boot_id, sequence)
        marker = directory / "complete.json"
        deadline = time.monotonic() + timeout_s
        while not marker.exists() and time.monotonic() < deadline:
            await asyncio.sleep(self.poll_s)
        frames: dict[str, Frame] = {}
        if not directory.exists():
            return frames
        meta = json.loads(marker.read_text()) if marker.exists() else {}
        for camera in self.camera_ids:
            path = directory / f"{camera}.npy"
            if not path.exists():
                continue
            try:
                pixels = np.load(path, allow_pickle=False)
            except (ValueError, OSError, EOFError):
                continue  # a truncated transfer: treated as missing, the step is retried
            frames[camera] = Frame(camera, pixels, {**meta.get("frames", {}).get(camera, {}),
                                                    "sequence": sequence, "boot_id": boot_id})
        shutil.rmtree(directory, ignore_errors=True)
        return frames

    async def quarantine_stale(self) -> list[str]:
        """Move every entry of the spool into a new ``SPOOL/.quarantine/<UTC time>-<random>/`` (at run start, when
        no trigger of the run exists yet); returns the moved entries' new paths, relative to the spool."""
        self.spool.mkdir(parents=True, exist_ok=True)
        stale = sorted(entry.name for entry in self.spool.iterdir() if entry.name != QUARANTINE)
        if not stale:
            return []
        (self.spool / QUARANTINE).mkdir(exist_ok=True)
        into = Path(tempfile.mkdtemp(prefix=time.strftime("%Y%m%dT%H%M%SZ-", time.gmtime()),
                                     dir=self.spool / QUARANTINE))
        moved = []
        for name in stale:
            try:
                os.replace(self.spool / name, into / name)
            except FileNotFoundError:  # removed meanwhile (an aborted trigger's entry being discarded)
                continue
            moved.append(str((into / name).relative_to(self.spool)))
        return moved

    async def health(self) -> dict[str, str]:
        return {c: "ok" for c in self.camera_ids}
