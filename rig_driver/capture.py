"""The raw capture directory: frames, the durable journal, and the manifest (docs/capture-format.md).

    CAPTURE/
      journal.jsonl            append-only, fsync'd per record: the truth after a crash
      manifest.json            rebuilt from the journal, written atomically
      frames/<step-key>.npy    every camera's frame of the step stacked, uint16 (C, H, W, 3), 12-bit
                               values, RGB, frame i from the step record's frames[i].camera
                               (frames/<step-key>.npz, arrays named by camera, when sizes differ);
                               written atomically, fsync'd

A step is complete when its ``step`` record is in the journal (and no ``frame-damaged``
record after it). A step's frames are written before the record, to a temporary name
that is fsync'd and renamed, so after a crash a step is either complete (every frame
present, checksums recorded) or redone from scratch under the same file name: no frame
is lost, duplicated or mislabelled. A frame file damaged on disk afterwards is caught
by :meth:`CaptureStore.verify` (the engine runs it on resume and before the manifest)
and its step captured again.
The simulated dome's ground truth (poses, intrinsics, response curves, flash energies,
paint) is written by ``paintlab rig sim --truth DIR`` when the simulator stops.

One file per step rather than per frame: 151 fsyncs per flash event would cost more
than the event itself (docs/capture-format.md).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig_driver.plan import Plan, Step

FORMAT = "paintlab-capture"
VERSION = 1


@dataclass(frozen=True)
class Frame:
    """One camera's image of one step, with what the camera reported about it."""

    camera: str
    pixels: np.ndarray  # (H, W, 3) uint16, 12-bit values
    metadata: dict  # trigger sequence, exposure_us, iso, timestamp, sensor shape


_JOURNAL_LOCK = threading.Lock()  # the engine's writer thread and its event loop both append


def _fsync_append(path: Path, record: dict) -> None:
    line = (json.dumps(record, separators=(",", ":")) + "\n").encode()
    with _JOURNAL_LOCK, open(path, "ab") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class CaptureStore:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.journal_path = self.root / "journal.jsonl"

    # --------------------------------------------------------------- journal
    def records(self) -> list[dict]:
        """Journal records; a torn last line (a crash mid-append) is ignored."""
        if not self.journal_path.exists():
            return []
        text = self.journal_path.read_text(encoding="utf-8")
        complete = text[: text.rfind("\n") + 1]  # only newline-terminated lines were fully written
        return [json.loads(line) for line in complete.splitlines() if line]

    def _repair(self) -> None:
        """Cut a torn last line, so the next record does not continue it."""
        if not self.journal_path.exists():
            return
        data = self.journal_path.read_bytes()
        keep = data.rfind(b"\n") + 1
        if keep != len(data):
            with open(self.journal_path, "r+b") as f:
                f.truncate(keep)
                f.flush()
                os.fsync(f.fileno())

    def begin(self, plan: Plan, *, cameras: list[str], rig: dict) -> dict:
        """Start a run, or return the existing one's header (same plan required)."""
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "frames").mkdir(exist_ok=True)
        self._repair()
        records = self.records()
        if records:
            header = records[0]
            if header.get("plan") != plan.to_json():
                raise ValueError(f"{self.root} holds a different plan ({header['plan']['name']}); "
                                 f"use a new capture directory")
            return header
        header = {"type": "run", "format": FORMAT, "version": VERSION, "plan": plan.to_json(),
                  "cameras": cameras, "rig": rig, "started": time.time()}
        _fsync_append(self.journal_path, header)
        return header

    def completed_steps(self, records: list[dict] | None = None) -> dict[int, dict]:
        """The step record of every complete step, by index: the last one journaled for it, unless a
        ``frame-damaged`` record came after it (its frame file no longer matched the checksum)."""
        done: dict[int, dict] = {}
        for record in self.records() if records is None else records:
            if record.get("type") == "step":
                done[record["step"]["index"]] = record
            elif record.get("type") == "frame-damaged":
                done.pop(record["index"], None)
        return done

    def verify(self) -> list[dict]:
        """Check every complete step's frame file against its journaled checksum; the damaged ones, as
        ``frame-damaged`` fields: ``step`` (key), ``index``, ``file``, ``sha256`` (journaled), ``found``
        (the file's, or None when it is missing). Journal them with :meth:`mark_damaged`."""
        damaged = []
        for index, record in sorted(self.completed_steps().items()):
            path = self.root / record["file"]
            try:
                found = _file_sha256(path)
            except FileNotFoundError:
                found = None
            if found != record["sha256"]:
                damaged.append({"step": record["step"]["key"], "index": index, "file": record["file"],
                                "sha256": record["sha256"], "found": found})
        return damaged

    def mark_damaged(self, damaged: list[dict], *, when: str) -> None:
        """Journal damaged frame files (:meth:`verify`): those steps are no longer complete."""
        for fields in damaged:
            self.log("frame-damaged", when=when, **fields)

    def log(self, kind: str, **fields) -> None:
        _fsync_append(self.journal_path, {"type": kind, "time": time.time(), **fields})

    # --------------------------------------------------------------- frames
    def write_step(self, step: Step, frames: list[Frame], *, controller: dict, attempts: int) -> dict:
        """Write every frame of a step, then journal the step (the commit point)."""
        buffer = io.BytesIO()
        if len({frame.pixels.shape for frame in frames}) == 1:
            np.save(buffer, np.stack([frame.pixels for frame in frames]))  # one array: no per-member zip cost
            path = self.root / "frames" / f"{step.key}.npy"
        else:
            np.savez(buffer, **{frame.camera: np.ascontiguousarray(frame.pixels) for frame in frames})
            path = self.root / "frames" / f"{step.key}.npz"
        data = buffer.getvalue()
        _atomic_write(path, data)
        entries = [{"camera": frame.camera, **frame.metadata} for frame in frames]
        record = {"type": "step", "time": time.time(), "step": step.to_json(),
                  "file": str(path.relative_to(self.root)), "sha256": hashlib.sha256(data).hexdigest(),
                  "frames": entries, "controller": controller, "attempts": attempts}
        _fsync_append(self.journal_path, record)
        return record

    def read_frames(self, record: dict) -> dict[str, np.ndarray]:
        """Every frame of a journalled step, after checking the file's checksum."""
        path = self.root / record["file"]
        data = path.read_bytes()
        if hashlib.sha256(data).hexdigest() != record["sha256"]:
            raise OSError(f"{path}: checksum mismatch (file damaged after it was written)")
        if path.suffix == ".npy":
            stack = np.load(io.BytesIO(data), allow_pickle=False)
            return {entry["camera"]: stack[n] for n, entry in enumerate(record["frames"])}
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            return {camera: archive[camera] for camera in archive.files}

    # --------------------------------------------------------------- manifest
    def write_manifest(self, *, status: str) -> Path:
        records = self.records()
        if not records:
            raise ValueError(f"{self.root}: no journal, nothing to describe")
        header = records[0]
        steps = list(self.completed_steps(records).values())  # a damaged or superseded record is not a step
        manifest = {
            "format": FORMAT, "version": VERSION, "status": status,
            "plan": header["plan"]["name"], "cameras": header["cameras"], "rig": header["rig"],
            "started": header["started"], "finished": time.time(),
            "steps_planned": len(header["plan"]["steps"]), "steps_completed": len(steps),
            "steps": [{**r["step"], "time": r["time"], "file": r["file"], "sha256": r["sha256"],
                       "controller": r["controller"], "attempts": r["attempts"], "frames": r["frames"]}
                      for r in sorted(steps, key=lambda r: r["step"]["index"])],
            "events": [r for r in records[1:] if r.get("type") != "step"],
        }
        path = self.root / "manifest.json"
        _atomic_write(path, json.dumps(manifest, indent=1).encode())
        return path
