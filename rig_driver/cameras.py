"""The camera-array protocol, and the spool implementation the simulated dome uses.

The engine sees cameras only through :class:`CameraArray`:

* ``camera_ids``: the cameras, in dome order;
* ``await arm(step)``: get every camera ready for the next hardware trigger with the
  step's exposure and ISO (the trigger itself comes from the controller's line);
* ``await collect(step, sequence, timeout_s)``: the frames of the trigger with that
  sequence number, one per camera that delivered (missing cameras are simply absent);
* ``await health()``: ``{camera: "ok" | reason}``.

A real camera SDK plugs in by implementing these four members (docs/rig-protocol.md,
"Cameras"). :class:`SpoolCameraArray` is the implementation for cameras that deliver
each frame as a file into a spool directory, which is how the simulated dome delivers
them: ``SPOOL/<sequence>/<camera>.npy`` and a ``SPOOL/<sequence>/complete.json`` written
when the array has delivered what it is going to deliver.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import time
from pathlib import Path
from typing import Protocol

import numpy as np

from rig_driver.capture import Frame
from rig_driver.plan import Step


class CameraArray(Protocol):
    camera_ids: tuple[str, ...]

    async def arm(self, step: Step) -> None: ...

    async def collect(self, step: Step, sequence: int, timeout_s: float) -> dict[str, Frame]: ...

    async def health(self) -> dict[str, str]: ...


class SpoolCameraArray:
    """Cameras that deliver frames as files into ``spool`` (see the module docstring)."""

    def __init__(self, spool: str | Path, camera_ids: tuple[str, ...], *, poll_s: float = 0.002):
        self.spool = Path(spool)
        self.camera_ids = tuple(camera_ids)
        self.poll_s = poll_s
        self.spool.mkdir(parents=True, exist_ok=True)

    async def arm(self, step: Step) -> None:
        return None  # the spool cameras take exposure and ISO from the trigger metadata

    async def collect(self, step: Step, sequence: int, timeout_s: float) -> dict[str, Frame]:
        directory = self.spool / str(sequence)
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
                                                    "sequence": sequence})
        shutil.rmtree(directory, ignore_errors=True)
        return frames

    async def health(self) -> dict[str, str]:
        return {c: "ok" for c in self.camera_ids}
