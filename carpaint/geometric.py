"""Geometric calibration: Zhang's method on the dome's LED board (the paper, section 3.1).

Zhang's method estimates a camera's intrinsics (focal lengths, principal point, radial
distortion k1, k2) and its pose relative to a planar target from several views of that
target (Zhang 2000). In the dome each camera sees the 11 x 11 LED board lying on the
sample holder; the technician captures it flat (pose 0, which defines the sample frame)
and tilted on a wedge in a few more poses. Calibration runs in two stages, as the
paper does:

1. **Common intrinsics.** The dome's cameras are one model with one lens type, so all
   cameras' views are pooled as views of one camera and solved together. This is well
   conditioned even where a single camera's views are not.
2. **Per-camera refinement.** Each camera's own intrinsics are refined from its views,
   starting from the common ones; how much is refined depends on what its views
   determine (:data:`REFINEMENT`): with one view of a plane, focal length and principal
   point are not separable from distance and orientation, so they stay common.

The camera's pose in the sample frame is its pose relative to the flat board. Its
flash sits at a fixed offset from the lens (``rig_layout.FLASH_OFFSET_CAMERA_M``), so
the light positions follow from the poses. Per camera the reprojection error is
reported, and cameras whose error is high are flagged ``poor``; cameras that could not
be calibrated are ``failed`` with the reason. A low reprojection error alone does not
prove a calibration right (a bias of blob centres at grazing views reprojects well),
so the tests check poses against the simulator's held-out truth.

Pixel coordinates follow OpenCV: the centre of pixel (column i, row j) is at (i, j).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from carpaint import rig_layout

log = logging.getLogger(__name__)

FORMAT = "paintlab-geometry"
VERSION = 1
POOLED_VIEWS_MAX = 60  # views in the common-intrinsics solve (OpenCV's solver is dense in the views)
POOR_RMS_PX = 0.5  # a camera reprojecting worse than this, or than 3x the median, is flagged poor
BASE_FLAGS = cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3
# What a camera's own views refine, by how many views of the board it has.
REFINEMENT = {
    1: cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_FOCAL_LENGTH | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2,
    2: cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_FIX_K2,
    3: cv2.CALIB_FIX_K2,
}
CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)


class CalibrationError(ValueError):
    """Calibration input that cannot be solved, with the reason."""


# --------------------------------------------------------------------------- models
@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera: intrinsics, distortion, and pose in the sample frame."""

    id: str
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (5,) OpenCV k1, k2, p1, p2, k3 (here p1 = p2 = k3 = 0)
    R: np.ndarray  # (3, 3) world -> camera
    t: np.ndarray  # (3,) camera = R @ world + t
    image_size: tuple[int, int]  # (W, H)
    rms_px: float
    views: int
    status: str = "ok"  # ok, poor
    message: str = ""

    @property
    def position_m(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def light_m(self) -> np.ndarray:
        return rig_layout.flash_position(self.position_m, self.R)

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """World points (..., 3) to pixel coordinates (..., 2), with distortion."""
        points = np.asarray(points_m, float)
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, self.t.astype(float), self.K, self.dist)
        return uv.reshape(*points.shape[:-1], 2)

    def depth(self, points_m: np.ndarray) -> np.ndarray:
        """Distance along the optical axis of world points (...,): positive in front."""
        return (np.asarray(points_m) @ self.R.T + self.t)[..., 2]

    def to_json(self) -> dict:
        return {"id": self.id, "image_size": list(self.image_size), "K": self.K.tolist(), "dist": self.dist.tolist(),
                "R": self.R.tolist(), "t": self.t.tolist(), "position_m": self.position_m.tolist(),
                "light_m": self.light_m.tolist(), "rms_px": self.rms_px, "views": self.views, "status": self.status,
                "message": self.message}

    @classmethod
    def from_json(cls, data: dict) -> CameraModel:
        return cls(data["id"], np.array(data["K"], float), np.array(data["dist"], float), np.array(data["R"], float),
                   np.array(data["t"], float), tuple(data["image_size"]), float(data["rms_px"]), int(data["views"]),
                   data.get("status", "ok"), data.get("message", ""))


@dataclass
class DomeCalibration:
    """Every camera's model, the common intrinsics, and the cameras that failed."""

    cameras: dict[str, CameraModel]
    failed: dict[str, str]  # camera id -> why
    common_K: np.ndarray
    common_dist: np.ndarray
    image_size: tuple[int, int]
    board_poses: list[dict] = field(default_factory=list)  # estimated poses of the tilted boards

    def to_json(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "image_size": list(self.image_size),
                "common": {"K": self.common_K.tolist(), "dist": self.common_dist.tolist()},
                "layout": {"standards_centres_m": [list(c) for c in rig_layout.STANDARDS_CENTRES_M],
                           "standards_albedo": list(rig_layout.STANDARDS_ALBEDO),
                           "standard_size_m": rig_layout.STANDARD_SIZE_M,
                           "sample_size_m": list(rig_layout.SAMPLE_SIZE_M),
                           "flash_offset_camera_m": rig_layout.FLASH_OFFSET_CAMERA_M.tolist()},
                "cameras": [m.to_json() for m in self.cameras.values()],
                "failed": [{"id": c, "message": m} for c, m in self.failed.items()],
                "board_poses": self.board_poses}

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_json(), indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> DomeCalibration:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CalibrationError(f"{path}: cannot read a geometric calibration ({exc})") from None
        if data.get("format") != FORMAT or data.get("version") != VERSION:
            raise CalibrationError(f"{path}: not a {FORMAT} version {VERSION} file")
        try:
            cameras = {c["id"]: CameraModel.from_json(c) for c in data["cameras"]}
            return cls(cameras, {f["id"]: f["message"] for f in data.get("failed", [])},
                       np.array(data["common"]["K"], float), np.array(data["common"]["dist"], float),
                       tuple(data["image_size"]), data.get("board_poses", []))
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"{path}: malformed geometric calibration ({exc!r})") from None


# --------------------------------------------------------------------------- Zhang on points
@dataclass(frozen=True)
class PointsCalibration:
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    views: list[dict]  # per view: R, t, rms_px

    def to_json(self) -> dict:
        k1, k2 = self.dist[:2]
        return {"format": "paintlab-camera", "version": 1,
                "fx": self.K[0, 0], "fy": self.K[1, 1], "cx": self.K[0, 2], "cy": self.K[1, 2],
                "k1": float(k1), "k2": float(k2), "K": self.K.tolist(), "dist": self.dist.tolist(),
                "rms_px": self.rms_px, "views": self.views}


def _view_rms(obj: np.ndarray, img: np.ndarray, rvec, tvec, K, dist) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))


def calibrate_points(object_points: Sequence[np.ndarray], image_points: Sequence[np.ndarray],
                     image_size: tuple[int, int], *, K: np.ndarray | None = None, dist: np.ndarray | None = None,
                     flags: int = BASE_FLAGS) -> PointsCalibration:
    """Zhang's method on point correspondences: planar target points (N, 2 or 3, z = 0)
    and their image points (N, 2) per view. Radial distortion k1, k2 only, no skew, as
    Zhang's published result. ``K``/``dist`` start the solve (``flags`` must then hold
    ``CALIB_USE_INTRINSIC_GUESS``)."""
    if len(object_points) != len(image_points) or not object_points:
        raise CalibrationError(f"need matching views of target and image points, got {len(object_points)} and "
                               f"{len(image_points)}")
    obj, img = [], []
    for n, (o, i) in enumerate(zip(object_points, image_points, strict=True)):
        o, i = np.asarray(o, float), np.asarray(i, float)
        if o.ndim != 2 or o.shape[1] not in (2, 3) or i.shape != (len(o), 2):
            raise CalibrationError(f"view {n + 1}: expected (N, 2|3) target and (N, 2) image points, got "
                                   f"{o.shape} and {i.shape}")
        if len(o) < 6:
            raise CalibrationError(f"view {n + 1}: {len(o)} points; Zhang's method needs at least 6 per view")
        if o.shape[1] == 2:
            o = np.column_stack([o, np.zeros(len(o))])
        if np.abs(o[:, 2]).max() > 1e-9:
            raise CalibrationError(f"view {n + 1}: target points must be planar (z = 0)")
        obj.append(o.astype(np.float32).reshape(-1, 1, 3))
        img.append(i.astype(np.float32).reshape(-1, 1, 2))
    K0 = np.array(K, float) if K is not None else None
    d0 = np.array(dist, float) if dist is not None else np.zeros(5)
    rms, K1, d1, rvecs, tvecs = cv2.calibrateCamera(obj, img, tuple(int(v) for v in image_size), K0, d0,
                                                    flags=flags, criteria=CRITERIA)
    views = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        views.append({"R": cv2.Rodrigues(r)[0].tolist(), "t": t.ravel().tolist(),
                      "rms_px": _view_rms(o, i, r, t, K1, d1)})
    return PointsCalibration(K1, d1.ravel(), float(rms), views)


def load_points(path: str | Path) -> tuple[list[np.ndarray], list[np.ndarray], tuple[int, int]]:
    """Read a correspondences file laid out as ``shared/data/zhang1998/zhang1998.json``:
    ``image_size`` [W, H], ``model_points`` [[x, y], ...] shared by all views, and
    ``views`` [{"image_points": [[u, v], ...]}, ...] in model-point order."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        model = np.array(data["model_points"], float)
        views = [np.array(v["image_points"], float) for v in data["views"]]
        size = (int(data["image_size"][0]), int(data["image_size"][1]))
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError, IndexError) as exc:
        raise CalibrationError(f"{path}: cannot read point correspondences ({exc!r}); expected image_size, "
                               f"model_points and views[].image_points") from None
    for n, v in enumerate(views):
        if v.shape != model.shape[:1] + (2,):
            raise CalibrationError(f"{path}: view {n + 1} has {len(v)} image points for {len(model)} model points")
    return [model] * len(views), views, size


# --------------------------------------------------------------------------- the dome
def _board_points(detection) -> tuple[np.ndarray, np.ndarray]:
    obj = np.column_stack([detection.board_m, np.zeros(len(detection.board_m))]).astype(np.float32)
    return obj.reshape(-1, 1, 3), detection.points_px.astype(np.float32).reshape(-1, 1, 2)


def calibrate_dome(detections: Mapping[str, Sequence], image_size: tuple[int, int], *,
                   progress: Callable[[int, int], None] | None = None) -> DomeCalibration:
    """Calibrate every camera from its board detections.

    ``detections[camera]`` is a list over board poses (pose 0 first: the flat board that
    defines the sample frame) of ``board_detect.BoardDetection`` or ``None`` where the
    board was not found (then ``failed_reasons`` may name why, see :func:`calibrate_from_captures`).
    """
    views = [(cam, pose, det) for cam, dets in detections.items() for pose, det in enumerate(dets)
             if det is not None]
    if not views:
        raise CalibrationError("the board was found in no camera's image")
    # Stage 1: common intrinsics from a spread of all cameras' views.
    pick = np.linspace(0, len(views) - 1, min(POOLED_VIEWS_MAX, len(views))).round().astype(int)
    pooled = [views[n] for n in np.unique(pick)]
    obj, img = zip(*(_board_points(d) for _, _, d in pooled), strict=True)
    w, h = image_size
    f_guess = 1.2 * max(w, h)
    K0 = np.array([[f_guess, 0, (w - 1) / 2], [0, f_guess, (h - 1) / 2], [0, 0, 1.0]])
    try:
        _, K_common, d_common, _, _ = cv2.calibrateCamera(list(obj), list(img), (w, h), K0, np.zeros(5),
                                                          flags=BASE_FLAGS | cv2.CALIB_USE_INTRINSIC_GUESS,
                                                          criteria=CRITERIA)
    except cv2.error as exc:
        raise CalibrationError(f"common intrinsics: the solver failed ({exc.err})") from None
    d_common = d_common.ravel()
    log.info("common intrinsics from %d views: fx %.1f fy %.1f cx %.1f cy %.1f k1 %.4f", len(pooled),
             K_common[0, 0], K_common[1, 1], K_common[0, 2], K_common[1, 2], d_common[0])
    # Stage 2: each camera refined from its own views.
    cameras, failed = {}, {}
    for n, (cam, dets) in enumerate(detections.items()):
        if progress is not None:
            progress(n + 1, len(detections))
        if not dets or dets[0] is None:
            failed[cam] = "the flat board (pose 0) was not detected, so the camera cannot be placed in the sample frame"
            continue
        mine = [d for d in dets if d is not None]
        obj, img = zip(*(_board_points(d) for d in mine), strict=True)
        flags = BASE_FLAGS | cv2.CALIB_USE_INTRINSIC_GUESS | REFINEMENT[min(len(mine), 3)]
        try:
            rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(list(obj), list(img), (w, h), K_common.copy(),
                                                             d_common.copy(), flags=flags, criteria=CRITERIA)
        except cv2.error as exc:
            failed[cam] = f"the solver failed on its {len(mine)} board view(s) ({exc.err})"
            continue
        R, _ = cv2.Rodrigues(rvecs[0])
        message = "" if len(mine) >= 3 else (
            f"only {len(mine)} board view(s): focal length and principal point are "
            f"{'the common ones' if len(mine) == 1 else 'partly common'}")
        cameras[cam] = CameraModel(cam, K, dist.ravel(), R, tvecs[0].ravel(), (w, h), float(rms), len(mine),
                                   "ok", message)
    if not cameras:
        raise CalibrationError("no camera could be calibrated: " + "; ".join(f"{c}: {m}" for c, m in failed.items()))
    median = float(np.median([m.rms_px for m in cameras.values()]))
    for cam, model in cameras.items():
        if model.rms_px > max(POOR_RMS_PX, 3 * median):
            cameras[cam] = CameraModel(**{**model.__dict__, "status": "poor",
                                          "message": f"reprojection error {model.rms_px:.2f} px (median "
                                                     f"{median:.2f} px)" + (f"; {model.message}" if model.message
                                                                            else "")})
    return DomeCalibration(cameras, failed, K_common, d_common, (w, h))


def detect_captures(board_captures: Sequence, *, progress: Callable[[int, int], None] | None = None
                    ) -> tuple[dict[str, list], dict[str, list[str]], tuple[int, int]]:
    """Detect the board in every camera's frame of each board capture (one capture per
    pose, the flat one first). Returns detections per camera (None where not found),
    the reasons per camera, and the image size."""
    from carpaint.board_detect import BoardNotFound, detect_board

    if not board_captures:
        raise CalibrationError("no LED board capture given")
    cameras = board_captures[0].cameras
    for capture in board_captures[1:]:
        if capture.cameras != cameras:
            raise CalibrationError(f"{capture.root}: other cameras than {board_captures[0].root}")
    detections = {c: [None] * len(board_captures) for c in cameras}
    reasons = {c: [] for c in cameras}
    size = None
    total = len(board_captures) * len(cameras)
    for pose, capture in enumerate(board_captures):
        capture.require("led-board")
        stack = capture.frames(capture.steps[0])
        size = (stack.shape[2], stack.shape[1])
        for n, cam in enumerate(cameras):
            try:
                detections[cam][pose] = detect_board(stack[n])
            except BoardNotFound as exc:
                reasons[cam].append(f"pose {pose}: {exc}")
            if progress is not None:
                progress(pose * len(cameras) + n + 1, total)
    return detections, reasons, size


def calibrate_from_captures(board_captures: Sequence, *, progress: Callable[[str, int, int], None] | None = None
                            ) -> DomeCalibration:
    """Board captures (RawCapture, pose 0 = flat first) to a dome calibration."""
    detections, reasons, size = detect_captures(
        board_captures, progress=None if progress is None else lambda d, t: progress("detect", d, t))
    calibration = calibrate_dome(detections, size,
                                 progress=None if progress is None else lambda d, t: progress("calibrate", d, t))
    for cam in list(calibration.failed):
        if reasons[cam]:
            calibration.failed[cam] += " (" + "; ".join(reasons[cam]) + ")"
    return calibration
