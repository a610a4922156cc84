"""LED-board detection against the simulated dome's truth: sub-pixel centres and the id of
every LED, under perspective, foreshortening, rotation, dropouts, occlusion and no board."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from carpaint.board import BoardDetection, BoardNotFound, detect_board
from carpaint.rig_layout import BOARD_LEDS_M
from rig_driver.registers import FlashQuantity
from rig_driver.sim.cameras import VirtualCameraArray, board_poses
from rig_driver.sim.controller import FireEvent

POSES = 5
MARKER = len(BOARD_LEDS_M) - 1


def expose(*, led_board: bool = True) -> FireEvent:
    """EXPOSE with the LED board (and the continuous lamp) on, 1000 us at ISO 50."""
    return FireEvent(1, 0, FlashQuantity.FQ0, 50, 1000, False, led_board, False, 0.0)


def truth_px(cam, pose) -> np.ndarray:
    """(122, 2) true image positions of BOARD_LEDS_M in OpenCV pixel coordinates."""
    rotation, origin = pose
    world = np.c_[BOARD_LEDS_M, np.zeros(len(BOARD_LEDS_M))] @ rotation.T + origin
    p = (world - cam.position_m) @ cam.rotation.T
    x, y = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    r2 = x * x + y * y
    d = 1 + cam.k1 * r2 + cam.k2 * r2 * r2
    # The simulator's pixel (i, j) covers [i, i + 1) x [j, j + 1): its centre is OpenCV's (i, j).
    return np.stack([cam.fx * x * d + cam.cx, cam.fy * y * d + cam.cy], axis=-1) - 0.5


@dataclasses.dataclass
class Dome:
    frames: dict  # (camera, pose) -> frame
    truth: dict  # (camera, pose) -> (122, 2)
    zenith_deg: np.ndarray
    array: VirtualCameraArray


def render(cameras: int, frame_size: tuple[int, int], seed: int) -> Dome:
    array = VirtualCameraArray(cameras=cameras, frame_size=frame_size, noise=True, board=board_poses(POSES),
                               seed=seed)
    frames, truth = {}, {}
    for k in range(POSES):
        array.board_pose = k
        for n, cam in enumerate(array.cameras):
            frames[n, k] = array.render(n, expose(), 0.0)
            truth[n, k] = truth_px(cam, array.board_poses[k])
    zenith = np.array([np.degrees(np.arccos(c.position_m[2] / np.linalg.norm(c.position_m))) for c in array.cameras])
    return Dome(frames, truth, zenith, array)


@pytest.fixture(scope="module")
def dome160() -> Dome:
    return render(40, (160, 120), seed=3)


@pytest.fixture(scope="module")
def dome320() -> Dome:
    return render(12, (320, 240), seed=5)


@pytest.fixture(params=["dome160", "dome320"])
def dome(request) -> Dome:
    return request.getfixturevalue(request.param)


def assert_correct(found: BoardDetection, truth: np.ndarray, *, median_px: float = 0.3, max_px: float = 1.0) -> None:
    """Every id is the LED the centre really is, and the centres are sub-pixel accurate."""
    assert found.points_px.shape == (len(found.ids), 2) and found.points_px.dtype == np.float64
    assert len(np.unique(found.ids)) == len(found.ids) and found.ids.min() >= 0 and found.ids.max() <= MARKER
    np.testing.assert_array_equal(found.board_m, BOARD_LEDS_M[found.ids])
    nearest = cKDTree(truth).query(found.points_px)[1]
    np.testing.assert_array_equal(nearest, found.ids)
    error = np.linalg.norm(found.points_px - truth[found.ids], axis=-1)
    assert np.median(error) <= median_px and error.max() <= max_px


def background(frame: np.ndarray) -> np.ndarray:
    return np.median(frame.reshape(-1, frame.shape[-1]), axis=0).astype(frame.dtype)


def remove(frame: np.ndarray, truth: np.ndarray, leds: np.ndarray) -> np.ndarray:
    """The frame with the given LEDs painted over with the background (each LED's own Voronoi
    region of the image, out to 3/4 of the way to its nearest neighbour)."""
    height, width = frame.shape[:2]
    rows, cols = np.mgrid[0:height, 0:width]
    tree = cKDTree(truth)
    distance, owner = tree.query(np.c_[cols.ravel(), rows.ravel()])
    reach = np.maximum(0.75 * tree.query(truth, k=2)[0][:, 1], 1.5)
    hidden = (np.isin(owner, leds) & (distance < reach[owner])).reshape(height, width)
    out = frame.copy()
    out[hidden] = background(frame)
    return out


# --------------------------------------------------------------------------- every view
def test_every_view_is_identified_correctly_or_refused(dome):
    found_leds = {}
    for (n, k), frame in dome.frames.items():
        try:
            found = detect_board(frame)
        except BoardNotFound:
            continue
        assert_correct(found, dome.truth[n, k])
        assert found.blob_count >= len(found.ids) and found.residual_px < 0.5 and found.spacing_px >= 2.0
        found_leds[n, k] = len(found.ids)
    # Flat at the sample position, every camera up to 70 degrees from the zenith sees the board.
    for n in np.flatnonzero(dome.zenith_deg <= 70):
        assert found_leds.get((n, 0), 0) >= 100, f"camera {n} at {dome.zenith_deg[n]:.0f} deg"
    # The tilted poses are seen edge-on or from behind by some cameras, but not by most.
    tilted = [found_leds.get((n, k), 0) >= 100 for n in range(len(dome.zenith_deg)) for k in range(1, POSES)]
    assert np.mean(tilted) > 0.7


def rotate_points(points: np.ndarray, shape: tuple[int, ...], quarters: int) -> np.ndarray:
    """Where points (x, y) of an image of ``shape`` go under np.rot90(image, quarters)."""
    height, width = shape[:2]
    for _ in range(quarters):  # counter-clockwise: (x, y) -> (y, W - 1 - x), then W and H swap
        points = np.c_[points[:, 1], width - 1 - points[:, 0]]
        height, width = width, height
    return points


def test_a_rotated_image_gives_the_rotated_detection(dome160):
    for n in range(0, 40, 5):
        for k in (0, 3):
            frame = dome160.frames[n, k]
            try:
                found = detect_board(frame)
            except BoardNotFound:
                for quarters in (1, 2, 3):
                    with pytest.raises(BoardNotFound):
                        detect_board(np.rot90(frame, quarters))
                continue
            for quarters in (1, 2, 3):
                turned = detect_board(np.rot90(frame, quarters))
                np.testing.assert_array_equal(turned.ids, found.ids)
                np.testing.assert_allclose(turned.points_px, rotate_points(found.points_px, frame.shape, quarters),
                                           atol=1e-6)


# --------------------------------------------------------------------------- missing LEDs
def test_with_60_percent_of_leds_missing_the_ids_are_right_or_refused(dome160):
    rng = np.random.default_rng(7)
    found_any = 0
    for n in np.flatnonzero(dome160.zenith_deg <= 65):
        for k in (0, 1):
            truth = dome160.truth[n, k]
            for _ in range(2):
                removed = rng.choice(len(BOARD_LEDS_M), size=73, replace=False)
                frame = remove(dome160.frames[n, k], truth, removed)
                try:
                    found = detect_board(frame)
                except BoardNotFound:
                    continue
                assert_correct(found, truth)
                assert not np.isin(found.ids, removed).any()
                found_any += 1
    assert found_any >= 10  # not refused every time


def test_without_the_marker_the_board_is_refused(dome160):
    for n in np.flatnonzero(dome160.zenith_deg <= 65)[::2]:
        frame = remove(dome160.frames[n, 0], dome160.truth[n, 0], np.array([MARKER]))
        with pytest.raises(BoardNotFound, match="marker"):
            detect_board(frame)


def cover(frame: np.ndarray, truth: np.ndarray, corners_pitch: np.ndarray) -> np.ndarray:
    """The frame with a dark rectangle lying on the board (corners in board pitch units) drawn over it."""
    pitch = BOARD_LEDS_M[1, 0] - BOARD_LEDS_M[0, 0]
    homography, _ = cv2.findHomography(BOARD_LEDS_M, truth)
    corners = cv2.perspectiveTransform((corners_pitch * pitch)[None].astype(np.float64), homography)[0]
    out = np.ascontiguousarray(frame.copy())
    cv2.fillConvexPoly(out, np.round(corners * 16).astype(np.int32), (0, 0, 0), lineType=cv2.LINE_8, shift=4)
    return out


# A third of the board away from the marker at (6, 5): its four columns at x <= -2 or rows at y <= -2.
THIRDS = {"left": np.array([(-6.5, -6.5), (-1.5, -6.5), (-1.5, 6.5), (-6.5, 6.5)]),
          "bottom": np.array([(-6.5, -6.5), (7.5, -6.5), (7.5, -1.5), (-6.5, -1.5)])}


@pytest.mark.parametrize("third", sorted(THIRDS))
def test_a_third_of_the_board_occluded_leaves_the_rest_identified(dome, third):
    sites = np.round(BOARD_LEDS_M / (BOARD_LEDS_M[1, 0] - BOARD_LEDS_M[0, 0])).astype(int)
    hidden = sites[:, 0] <= -2 if third == "left" else sites[:, 1] <= -2
    checked = 0
    for n in np.flatnonzero(dome.zenith_deg <= 65):
        for k in (0, 2):
            truth, frame = dome.truth[n, k], dome.frames[n, k]
            try:
                if len(detect_board(frame).ids) < 100:
                    continue
            except BoardNotFound:
                continue
            found = detect_board(cover(frame, truth, THIRDS[third]))
            assert_correct(found, truth)
            assert not hidden[found.ids].any() and len(found.ids) >= 70
            checked += 1
    assert checked >= 10


# --------------------------------------------------------------------------- no board
def test_no_board_is_refused(dome160):
    array = dome160.array
    array.board_pose = 0
    for n in (0, 10, 30):
        with pytest.raises(BoardNotFound):
            detect_board(array.render(n, expose(led_board=False), 0.0))
    rng = np.random.default_rng(1)
    with pytest.raises(BoardNotFound):
        detect_board(rng.normal(20.0, 2.0, (120, 160, 3)))
    with pytest.raises(BoardNotFound):
        detect_board(np.zeros((120, 160), np.uint16))


def test_pose_0_from_the_zenith_finds_all_122(dome160):
    found = detect_board(dome160.frames[0, 0])
    np.testing.assert_array_equal(found.ids, np.arange(len(BOARD_LEDS_M)))
    assert found.residual_px < 0.1
    with pytest.raises(dataclasses.FrozenInstanceError):
        found.ids = None  # type: ignore[misc]


def test_min_leds_is_honoured(dome160):
    frame = dome160.frames[0, 0]
    with pytest.raises(BoardNotFound, match="found"):
        detect_board(remove(frame, dome160.truth[0, 0], np.arange(60)), min_leds=100)


# --------------------------------------------------------------------------- bad input
def test_bad_input_is_a_programmer_error():
    assert issubclass(BoardNotFound, ValueError)
    with pytest.raises(TypeError, match="numpy array"):
        detect_board([[0, 1], [2, 3]])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shape"):
        detect_board(np.zeros(10))
    with pytest.raises(ValueError, match="finite"):
        detect_board(np.full((20, 20), np.nan))
    with pytest.raises(ValueError, match="min_leds"):
        detect_board(np.zeros((20, 20)), min_leds=0)
