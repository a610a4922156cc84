"""Reading raw captures (docs/capture-format.md) for processing, with the checks a reader owes.

The rig daemon writes captures (``rig_driver.capture.CaptureStore``); processing only
reads them, through this module, so that ``carpaint`` does not depend on the rig. A
capture is refused with a message naming the directory, the file and what is wrong:
not a capture, a damaged journal, a step file whose checksum does not match, frames of
the wrong shape or type. A partial capture (a run that did not complete) is readable,
but :attr:`RawCapture.complete` says so and processing decides what to do with it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "paintlab-capture"
VERSION = 1
MAX_DN = 4095


class CaptureError(ValueError):
    """A capture that cannot be read as it claims to be."""


@dataclass(frozen=True)
class RawStep:
    """One completed step: what was triggered and every camera's frame metadata."""

    index: int
    kind: str  # flash, led-board, exposure-series
    loop: int
    light: int
    flash_quantity: int
    iso: int
    exposure_us: int
    key: str
    file: str
    sha256: str
    frames: tuple[dict, ...]  # per camera: camera, exposure_us, iso, shape, ...


class RawCapture:
    """A capture directory, read-only."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        journal = self.root / "journal.jsonl"
        if not journal.is_file():
            raise CaptureError(f"{self.root}: not a capture (no journal.jsonl)")
        text = journal.read_text(encoding="utf-8")
        text = text[: text.rfind("\n") + 1]  # a torn last line (crash mid-append) is not a record
        records = []
        for number, line in enumerate(text.splitlines(), 1):
            if not line:
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise CaptureError(f"{journal}: line {number} is not valid JSON ({exc.msg})") from None
        if not records:
            raise CaptureError(f"{journal}: empty journal")
        header = records[0]
        if header.get("type") != "run" or header.get("format") != FORMAT or header.get("version") != VERSION:
            raise CaptureError(f"{journal}: first record is not a {FORMAT} version {VERSION} run header")
        self.header = header
        self.plan_name: str = header["plan"]["name"]
        self.cameras: tuple[str, ...] = tuple(header["cameras"])
        planned = {s["index"]: s for s in header["plan"]["steps"]}
        self.steps_planned = len(planned)
        steps: dict[int, RawStep] = {}
        for record in records[1:]:
            if record.get("type") == "frame-damaged":  # its file no longer matched: the step was captured again
                steps.pop(record.get("index"), None)
                continue
            if record.get("type") != "step":
                continue
            step = record["step"]
            index = step["index"]
            if index not in planned or planned[index]["key"] != step["key"]:
                raise CaptureError(f"{journal}: step {step.get('key')} is not step {index} of the plan")
            if index in steps:
                raise CaptureError(f"{journal}: step {step['key']} is recorded twice")
            cameras = tuple(f["camera"] for f in record["frames"])
            if cameras != self.cameras:
                raise CaptureError(f"{journal}: step {step['key']} has frames of cameras other than the header's")
            steps[index] = RawStep(index, step["kind"], int(step["loop"]), int(step["light"]),
                                   int(step["flash_quantity"]), int(step["iso"]), int(step["exposure_us"]),
                                   step["key"], record["file"], record["sha256"], tuple(record["frames"]))
        self.steps: tuple[RawStep, ...] = tuple(steps[i] for i in sorted(steps))
        ends = [r for r in records if r.get("type") == "end"]
        self.status = ends[-1]["status"] if ends else "incomplete"
        self.events = [r for r in records[1:] if r.get("type") not in ("step",)]

    @property
    def complete(self) -> bool:
        return len(self.steps) == self.steps_planned and self.status == "complete"

    def describe(self) -> str:
        return (f"{self.root}: {self.plan_name}, {len(self.steps)} of {self.steps_planned} steps, "
                f"{len(self.cameras)} cameras, {self.status}")

    def require(self, plan: str) -> RawCapture:
        """This capture, if it holds ``plan``; a clear error otherwise."""
        if self.plan_name != plan:
            raise CaptureError(f"{self.root}: holds a {self.plan_name} capture, expected {plan}")
        if not self.steps:
            raise CaptureError(f"{self.root}: no completed steps")
        return self

    def frames(self, step: RawStep) -> np.ndarray:
        """Every camera's frame of a step, stacked (C, H, W, 3) uint16, in ``cameras`` order,
        after checking the file's checksum, type, shape and range."""
        path = self.root / step.file
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise CaptureError(f"{path}: cannot read step {step.key} ({exc.strerror})") from None
        if hashlib.sha256(data).hexdigest() != step.sha256:
            raise CaptureError(f"{path}: checksum mismatch (the file was damaged after it was written)")
        try:
            if path.suffix == ".npy":
                stack = np.load(io.BytesIO(data), allow_pickle=False)
            else:
                with np.load(io.BytesIO(data), allow_pickle=False) as archive:
                    arrays = [archive[c] for c in self.cameras]
                if len({a.shape for a in arrays}) != 1:
                    raise CaptureError(f"{path}: cameras' frames differ in size; processing needs equal sizes")
                stack = np.stack(arrays)
        except (ValueError, KeyError) as exc:
            raise CaptureError(f"{path}: unreadable frames ({exc})") from None
        if stack.dtype != np.uint16 or stack.ndim != 4 or stack.shape[0] != len(self.cameras) or stack.shape[3] != 3:
            raise CaptureError(f"{path}: expected uint16 (cameras, H, W, 3), got {stack.dtype} {stack.shape}")
        for entry in step.frames:
            if "shape" in entry and list(entry["shape"]) != list(stack.shape[1:]):
                raise CaptureError(f"{path}: camera {entry['camera']} frame shape {list(stack.shape[1:])} "
                                   f"differs from the recorded {entry['shape']}")
        if int(stack.max(initial=0)) > MAX_DN:
            raise CaptureError(f"{path}: values above {MAX_DN} DN; frames must be 12-bit")
        return stack

    def exposure_us(self, step: RawStep, camera: int) -> float:
        """The exposure the camera reported for this step (falling back to the plan's)."""
        return float(step.frames[camera].get("exposure_us", step.exposure_us))

    def frame_shape(self) -> tuple[int, int]:
        """(H, W) of the cameras' frames, from the first step's metadata."""
        shape = self.steps[0].frames[0].get("shape") if self.steps else None
        if shape is None:
            return tuple(self.frames(self.steps[0]).shape[1:3])
        return int(shape[0]), int(shape[1])
