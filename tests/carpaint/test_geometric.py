"""Geometric calibration: Zhang's method reproduces Zhang's published result, and the dome
calibration recovers the simulator's held-out camera poses (not only a low residual)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from carpaint import geometric
from carpaint.rig_layout import BOARD_LEDS_M
from paintlab.cli import main
from rig_driver.sim.cameras import VirtualCameraArray, board_poses

ZHANG = Path(__file__).resolve().parents[1] / "data" / "zhang1998.json"  # a copy of shared/data/zhang1998


def test_calibrate_points_reproduces_zhangs_published_result(tmp_path, capsys):
    out = tmp_path / "camera.json"
    assert main(["calibrate-points", str(ZHANG), "-o", str(out)]) == 0
    result = json.loads(out.read_text())
    published = json.loads(ZHANG.read_text())["published"]
    assert abs(result["fx"] / published["alpha"] - 1) < 0.005
    assert abs(result["fy"] / published["beta"] - 1) < 0.005
    assert np.hypot(result["cx"] - published["u0"], result["cy"] - published["v0"]) < 2.0
    assert abs(result["k1"] - published["k1"]) < 0.01
    assert result["rms_px"] < 0.4  # OpenCV on the same data: 0.337 px
    assert len(result["views"]) == 5
    # The extrinsics of view 1 agree with Zhang's too (translation in inches).
    assert np.allclose(result["views"][0]["t"], published["extrinsics"][0]["t"], atol=0.1)
    assert "fx 832" in capsys.readouterr().out


@pytest.mark.parametrize("content, message", [
    ("{}", "cannot read point correspondences"),
    ('{"image_size": [640, 480], "model_points": [[0, 0], [1, 0]], "views": [{"image_points": [[1, 2]]}]}',
     "view 1 has 1 image points for 2 model points"),
    ("not json", "cannot read point correspondences"),
])
def test_calibrate_points_refuses_bad_input_in_one_line(tmp_path, capsys, content, message):
    points = tmp_path / "points.json"
    points.write_text(content)
    assert main(["calibrate-points", str(points), "-o", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_too_few_points_per_view_is_refused():
    with pytest.raises(geometric.CalibrationError, match="at least 6"):
        geometric.calibrate_points([np.zeros((4, 2))], [np.zeros((4, 2))], (640, 480))


# --------------------------------------------------------------------------- the dome
@dataclass
class Detection:  # what carpaint.board.detect_board returns, made from the truth
    points_px: np.ndarray
    ids: np.ndarray
    board_m: np.ndarray


def project(cam, points_world: np.ndarray) -> np.ndarray:
    """The simulator's true projection, in OpenCV pixel coordinates (centre of pixel 0 at 0)."""
    p = (points_world - cam.position_m) @ cam.rotation.T
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    r2 = x * x + y * y
    d = 1 + cam.k1 * r2 + cam.k2 * r2 * r2
    return np.column_stack([cam.fx * x * d + cam.cx - 0.5, cam.fy * y * d + cam.cy - 0.5])


def truth_detections(array, noise_px: float, seed: int = 0, *, min_cos: float = 0.26):
    """Board detections as a perfect detector with ``noise_px`` centring noise would
    report them: LEDs in the frame, on boards that face the camera within 75 degrees."""
    rng = np.random.default_rng(seed)
    width, height = array.cameras[0].width, array.cameras[0].height
    out = {}
    for cam in array.cameras:
        views = []
        for rotation, origin in array.board_poses:
            world = np.column_stack([BOARD_LEDS_M, np.zeros(len(BOARD_LEDS_M))]) @ rotation.T + origin
            towards = cam.position_m - origin
            cos = towards @ rotation[:, 2] / np.linalg.norm(towards)
            uv = project(cam, world)
            inside = (uv[:, 0] > 1) & (uv[:, 0] < width - 2) & (uv[:, 1] > 1) & (uv[:, 1] < height - 2)
            if cos < min_cos or inside.sum() < 40:
                views.append(None)
                continue
            ids = np.nonzero(inside)[0]
            views.append(Detection(uv[ids] + rng.normal(0, noise_px, (len(ids), 2)), ids, BOARD_LEDS_M[ids]))
        out[cam.id] = views
    return out


def pose_errors(calibration, array):
    """Per camera: centre error (mm), rotation error (deg), and the largest angle (deg)
    between calibrated and true rays through the image's corners, edges and centre."""
    width, height = array.cameras[0].width, array.cameras[0].height
    uv = np.array([[u, v] for u in (0, width / 2, width - 1) for v in (0, height / 2, height - 1)], float)
    centre, rotation, rays = [], [], []
    for cam in array.cameras:
        model = calibration.cameras[cam.id]
        centre.append(np.linalg.norm(model.position_m - cam.position_m) * 1000)
        d = model.R @ cam.rotation.T
        rotation.append(np.degrees(np.arccos(np.clip((np.trace(d) - 1) / 2, -1, 1))))
        true_K = np.array([[cam.fx, 0, cam.cx - 0.5], [0, cam.fy, cam.cy - 0.5], [0, 0, 1]])
        pairs = []
        for K, dist, R in ((model.K, model.dist, model.R), (true_K, np.array([cam.k1, cam.k2, 0, 0, 0]),
                                                            cam.rotation)):
            x = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
            ray = np.column_stack([x, np.ones(len(x))]) @ R
            pairs.append(ray / np.linalg.norm(ray, axis=1, keepdims=True))
        rays.append(np.degrees(np.arccos(np.clip(np.sum(pairs[0] * pairs[1], axis=1), -1, 1))).max())
    return np.array(centre), np.array(rotation), np.array(rays)


@pytest.fixture(scope="module")
def dome_array():
    return VirtualCameraArray(cameras=60, frame_size=(320, 240), board=board_poses(8))


def test_dome_calibration_recovers_the_held_out_poses(dome_array):
    calibration = geometric.calibrate_dome(truth_detections(dome_array, 0.05), (320, 240))
    assert not calibration.failed
    centre, rotation, rays = pose_errors(calibration, dome_array)
    assert np.median(centre) < 1.0 and np.percentile(centre, 90) < 2.0
    assert rays.max() < 0.1 and np.median(rays) < 0.05
    rms = np.array([m.rms_px for m in calibration.cameras.values()])
    assert np.all(rms < 0.1)  # the residual is at the detection noise: it would not have shown the errors
    # The tilted boards' poses are recovered as well.
    for estimate, (R, t) in zip(calibration.board_poses, dome_array.board_poses, strict=True):
        assert np.linalg.norm(np.array(estimate["origin_m"]) - t) < 0.0005
        assert np.degrees(np.arccos(np.clip((np.trace(np.array(estimate["rotation"]) @ R.T) - 1) / 2, -1, 1))) < 0.02


def test_a_camera_that_sees_no_board_fails_by_name_and_the_rest_calibrate(dome_array):
    detections = truth_detections(dome_array, 0.05)
    detections["c007"] = [None] * len(detections["c007"])
    calibration = geometric.calibrate_dome(detections, (320, 240))
    assert "c007" in calibration.failed and "not detected in any pose" in calibration.failed["c007"]
    assert len(calibration.cameras) == 59


def test_a_camera_that_misses_the_flat_board_is_placed_through_a_tilted_one(dome_array):
    detections = truth_detections(dome_array, 0.05)
    detections["c003"][0] = None
    calibration = geometric.calibrate_dome(detections, (320, 240))
    centre, _, rays = pose_errors(calibration, dome_array)
    assert centre[3] < 2.0 and rays[3] < 0.1


def test_a_camera_with_wrong_correspondences_is_flagged_poor(dome_array):
    detections = truth_detections(dome_array, 0.05)
    for view in detections["c010"]:
        if view is not None:
            view.points_px[::3] += 3.0  # a third of its LEDs 3 px off
    calibration = geometric.calibrate_dome(detections, (320, 240))
    assert calibration.cameras["c010"].status == "poor"
    assert "reprojection error" in calibration.cameras["c010"].message


def test_calibration_round_trips_through_json(dome_array, tmp_path):
    calibration = geometric.calibrate_dome(truth_detections(dome_array, 0.05), (320, 240))
    loaded = geometric.DomeCalibration.load(calibration.save(tmp_path / "geometry.json"))
    for cam, model in calibration.cameras.items():
        again = loaded.cameras[cam]
        assert np.allclose(again.position_m, model.position_m) and np.allclose(again.light_m, model.light_m)
        point = np.array([[0.01, -0.02, 0.0]])
        assert np.allclose(again.project(point), model.project(point))
    (tmp_path / "bad.json").write_text('{"format": "something-else"}')
    with pytest.raises(geometric.CalibrationError, match="not a paintlab-geometry"):
        geometric.DomeCalibration.load(tmp_path / "bad.json")


def test_dome_calibration_from_rendered_board_images_at_320x240(tmp_path):
    """The whole path: the board rendered in 8 poses, detected in every image, calibrated."""
    from carpaint.raw_capture import RawCapture
    from rig_driver.sim.session import board_steps_only, simulate_session

    truth = simulate_session(tmp_path, cameras=60, frame_size=(320, 240), skip=board_steps_only)
    captures = [RawCapture(tmp_path / f"led-board-{pose}") for pose in range(8)]
    calibration = geometric.calibrate_from_captures(captures)
    assert not calibration.failed
    array = VirtualCameraArray(cameras=60, frame_size=(320, 240), board=board_poses(8))  # the same seed: same dome
    assert np.allclose([c.position_m for c in array.cameras], [c["position_m"] for c in truth["cameras"]])
    centre, rotation, rays = pose_errors(calibration, array)
    assert np.median(centre) < 1.0 and np.percentile(centre, 90) < 1.5, np.round(np.sort(centre), 2)
    assert np.median(rays) < 0.05 and rays.max() < 0.1
    assert np.median(rotation) < 0.05  # the rotation matrix alone trades against the principal point
