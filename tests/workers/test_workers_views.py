"""A view reads only its camera's bytes of each step file, checked against that camera's own
pixel hash: a damaged frame is refused by camera and file, the other cameras' views read on."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from carpaint.process import camera_frame
from carpaint.raw_capture import CaptureError, RawCapture
from rig_driver.sim.session import simulate_session


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    root = tmp_path_factory.mktemp("small")
    simulate_session(root, cameras=6, frame_size=(48, 36), texture_resolution=16, seed=1, lights=[0, 1], poses=1)
    return root / "measurement"


def test_a_camera_frame_is_the_camera_s_slice_of_the_step(capture):
    raw = RawCapture(capture)
    for step in raw.steps:
        stack = raw.frames(step)
        for index in range(len(raw.cameras)):
            np.testing.assert_array_equal(camera_frame(raw, step, index), stack[index])


def test_a_damaged_frame_is_refused_by_camera_and_the_others_still_read(capture, tmp_path):
    damaged = tmp_path / "measurement"
    shutil.copytree(capture, damaged)
    raw = RawCapture(damaged)
    step = raw.steps[0]
    path = damaged / step.file
    stack = np.load(path)
    stack[2, 10, 10, 0] ^= 1  # one bit of camera 2's frame
    path.chmod(0o644)
    np.save(path, stack)
    with pytest.raises(CaptureError, match=rf"{step.file}: camera {raw.cameras[2]}'s frame does not match its "
                                           r"pixel_sha256"):
        camera_frame(raw, step, 2)
    np.testing.assert_array_equal(camera_frame(raw, step, 3), stack[3])
    with pytest.raises(CaptureError, match="checksum mismatch"):  # the whole-file read refuses the whole step
        raw.frames(step)
