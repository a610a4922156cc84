"""A whole simulated lab session written straight to capture directories.

The simulated dome behind Modbus (``paintlab rig sim`` with ``paintlab rig run``) is the
faithful path, and the rig tests drive it. Processing needs many captures of one
virtual dome (the board in several poses, an exposure series, a measurement) and needs
them fast; this module renders them with the same camera array and writes them through
the same ``CaptureStore``, so the files are byte-for-byte what the engine writes, minus
the controller's timing and faults.

    SESSION/
      led-board-0/ .. led-board-<P-1>/   the LED board in each pose (0: flat, the reference)
      exposure-series/                   the standards under the calibration lamp, 8 exposures
      measurement/                       4 exposure loops x every light
      simulator-truth.json               the truth (poses, intrinsics, responses, energies)
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from rig_driver import plan as plans
from rig_driver.capture import CaptureStore, Frame
from rig_driver.plan import Plan, Step
from rig_driver.sim.cameras import FLASH_ENERGY, VirtualCameraArray, board_poses
from rig_driver.sim.controller import FireEvent


def _capture(array: VirtualCameraArray, root: Path, plan: Plan, *, sequence: list[int],
             skip: Callable[[Step], bool] = lambda step: False,
             progress: Callable[[str, int, int], None] | None = None) -> Path:
    store = CaptureStore(root)
    store.begin(plan, cameras=list(array.camera_ids), rig={"controller": "simulated (rig_driver.sim.session)"})
    for n, step in enumerate(plan.steps):
        if skip(step):
            continue
        sequence[0] += 1
        event = FireEvent(sequence[0], step.light, step.flash_quantity, step.iso, step.exposure_us, step.flash,
                          not step.flash, False, time.time())
        energy = FLASH_ENERGY[int(step.flash_quantity)] * float(array.rng.normal(1.0, 0.02)) if step.flash else 0.0
        array.flash_energies[event.sequence] = energy
        frames = []
        for cam, pixels in zip(array.cameras, array.render_all(event, energy), strict=True):
            meta = {"exposure_us": step.exposure_us, "iso": step.iso, "timestamp": event.time_s,
                    "shape": list(pixels.shape), "sequence": event.sequence,
                    "pixel_sha256": hashlib.sha256(pixels.tobytes()).hexdigest()}
            frames.append(Frame(cam.id, pixels, meta))
        store.write_step(step, frames, controller={"sequence": event.sequence}, attempts=1)
        if progress is not None:
            progress(plan.name, n + 1, len(plan.steps))
    complete = not any(skip(step) for step in plan.steps)
    store.log("end", status="complete" if complete else "aborted",
              message=f"simulated session: {len(plan.steps)} steps")
    store.write_manifest(status="complete" if complete else "aborted")
    return root


def simulate_session(root: str | Path, *, cameras: int = 40, frame_size: tuple[int, int] = (160, 120),
                     paint: str = "silver-metallic", lights: Sequence[int] | None = None, poses: int = 8,
                     texture_resolution: int = 128, seed: int = 0, noise: bool = True,
                     skip: Callable[[Step], bool] = lambda step: False,
                     array: VirtualCameraArray | None = None,
                     progress: Callable[[str, int, int], None] | None = None, measurement: bool = True) -> dict:
    """Render and write every capture of a session; returns the simulator's truth.

    ``skip`` drops steps from the captures (a missing loop, say); ``array`` reuses a
    camera array (to capture several paints with one dome); ``measurement=False`` writes
    the calibration captures only (the board poses and the exposure series)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if array is None:
        array = VirtualCameraArray(cameras=cameras, frame_size=frame_size, paint=paint, seed=seed, noise=noise,
                                   texture_resolution=texture_resolution, board=board_poses(poses))
    sequence = [0]
    for pose in range(len(array.board_poses)):
        array.board_pose = pose
        _capture(array, root / f"led-board-{pose}", plans.led_board(), sequence=sequence, skip=skip,
                 progress=progress)
    array.board_pose = 0
    _capture(array, root / "exposure-series", plans.exposure_series(), sequence=sequence, skip=skip,
             progress=progress)
    if measurement:
        lights = list(range(len(array.cameras))) if lights is None else list(lights)
        _capture(array, root / "measurement", plans.measurement(lights), sequence=sequence, skip=skip,
                 progress=progress)
    truth = array.truth()
    truth["texture_resolution"] = array.texture_resolution
    truth["seed"] = seed
    (root / "simulator-truth.json").write_text(json.dumps(truth, indent=1))
    return truth


def board_steps_only(step: Step) -> bool:
    """A ``skip`` that keeps only the board captures (for geometric calibration tests)."""
    return step.kind != "led-board"
