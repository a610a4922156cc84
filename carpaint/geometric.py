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
2. **A start per camera.** Each camera's own views refine its intrinsics as far as they
   determine them (:data:`REFINEMENT`: with one view of a plane, focal length and
   principal point are not separable from distance and orientation) and give its pose
   in each view; the tilted boards' poses follow from cameras that saw them and the
   flat board.
3. **Bundle adjustment.** Every camera's intrinsics and pose and every tilted board's
   pose are refined together (:func:`bundle_adjust`): the board poses together are a 3D
   target seen by all cameras at once, which separates focal length from distance.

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
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from carpaint import rig_layout
from carpaint.board import BoardNotFound, detect_board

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


def _rodrigues(rvecs: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of rotation vectors (N, 3)."""
    theta = np.linalg.norm(rvecs, axis=1)
    safe = np.where(theta > 1e-12, theta, 1.0)
    k = rvecs / safe[:, None]
    K = np.zeros((len(rvecs), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    R = np.eye(3)[None] + s * K + (1 - c) * K @ K
    R[theta <= 1e-12] = np.eye(3)
    return R


CAMERA_PARAMS = 11  # rvec (3), t (3), fx, fy, cx, cy, k1
BA_LOSS_SCALE_PX = 0.5  # residuals beyond this are down-weighted (soft L1): a stray blob cannot pull the fit
# How far a camera's intrinsics may stray from the common ones before the prior resists:
# lenses of one type differ by a few percent in focal length and principal point.
# Only cameras with fewer than PRIOR_BELOW_VIEWS views get it: a prior, however weak,
# biases a well-observed camera along the nearly flat valley of focal length against
# distance (measured: 1.2 mm median position error with a 3% prior, 0.17 mm without).
PRIOR_SIGMA = {"f": 0.03, "c": 0.02, "k1": 0.1}
PRIOR_BELOW_VIEWS = 3


def _levenberg_marquardt(residuals: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, pattern, groups: list,
                         *, scale: float, points: int, iterations: int = 60) -> tuple[np.ndarray, int]:
    """Levenberg-Marquardt with a grouped finite-difference sparse Jacobian and a soft-L1
    robust loss on the first ``points`` residual pairs (by iteratively reweighted least
    squares). The normal equations are small (parameters, not points), so they are
    solved densely: fast and exact where an iterative sparse solver crawls along the
    flat valley of focal length against distance."""
    from scipy.sparse import csc_matrix

    indptr, indices = pattern.indptr, pattern.indices
    n = len(x0)

    def robust(r: np.ndarray) -> tuple[float, np.ndarray]:
        pair = np.hypot(r[: 2 * points: 2], r[1: 2 * points: 2])
        z = (pair / scale) ** 2
        cost = float(np.sum(2 * scale**2 * (np.sqrt(1 + z) - 1)) + np.sum(r[2 * points:] ** 2))
        weight = np.ones(len(r))
        w = 1 / np.sqrt(1 + z)
        weight[: 2 * points: 2], weight[1: 2 * points: 2] = w, w
        return cost, weight

    def jacobian(x: np.ndarray, r0: np.ndarray):
        data = np.zeros(len(indices))
        for group in groups:
            step = 1e-6 * np.maximum(np.abs(x[group]), 1e-2)
            trial = x.copy()
            trial[group] += step
            r1 = residuals(trial)
            for column, h in zip(group, step, strict=True):
                rows = indices[indptr[column]: indptr[column + 1]]
                data[indptr[column]: indptr[column + 1]] = (r1[rows] - r0[rows]) / h
        return csc_matrix((data, indices, indptr), shape=(len(r0), n))

    x = x0.astype(float).copy()
    r = residuals(x)
    cost, weight = robust(r)
    damping = 1e-3
    for iteration in range(1, iterations + 1):
        J = jacobian(x, r)
        JW = J.multiply(weight[:, None]).tocsc()
        A = (J.T @ JW).toarray()
        g = JW.T @ r
        improved = False
        for _ in range(10):
            step = np.linalg.solve(A + damping * np.diag(np.diag(A) + 1e-12), -g)
            trial = x + step
            r_trial = residuals(trial)
            cost_trial, weight_trial = robust(r_trial)
            if cost_trial < cost:
                improved = True
                break
            damping *= 10
        if not improved:
            return x, iteration
        change = (cost - cost_trial) / max(cost, 1e-300)
        x, r, cost, weight = trial, r_trial, cost_trial, weight_trial
        damping = max(damping / 3, 1e-9)
        if change < 1e-10:
            return x, iteration
    return x, iterations


def bundle_adjust(cameras: list[dict], boards: list, observations: list[tuple[int, int, np.ndarray, np.ndarray]],
                  k2: float, *, prior: dict, image_size: tuple[int, int]) -> tuple[list[dict], list, np.ndarray]:
    """Refine every camera's intrinsics and pose and every tilted board pose jointly.

    ``cameras[c]`` holds rvec, t, fx, fy, cx, cy, k1; ``boards[p]`` is (rvec, t) of
    board pose p (pose 0 is the sample frame and stays fixed); ``observations`` are
    (camera, pose, board_points (N, 2), image_points (N, 2)). The union of the board
    poses is a 3D target seen by all cameras at once, which is what separates each
    camera's focal length from its distance. Returns refined cameras, boards, and the
    residuals (px) per observation point.
    """
    from scipy.sparse import lil_matrix

    n_cam, n_board = len(cameras), len(boards)
    x0 = np.concatenate([np.concatenate([c["rvec"], c["t"], [c["fx"], c["fy"], c["cx"], c["cy"], c["k1"]]])
                         for c in cameras] + [np.concatenate(b) for b in boards[1:]])
    cam_index = np.concatenate([np.full(len(o[2]), o[0]) for o in observations])
    pose_index = np.concatenate([np.full(len(o[2]), o[1]) for o in observations])
    board_pts = np.concatenate([o[2] for o in observations])
    board_pts = np.column_stack([board_pts, np.zeros(len(board_pts))])
    image_pts = np.concatenate([o[3] for o in observations])

    def project(x: np.ndarray) -> np.ndarray:
        cams = x[: n_cam * CAMERA_PARAMS].reshape(n_cam, CAMERA_PARAMS)
        poses = np.vstack([np.zeros(6), x[n_cam * CAMERA_PARAMS:].reshape(n_board - 1, 6)]) if n_board > 1 else \
            np.zeros((1, 6))
        Rb = _rodrigues(poses[:, :3])
        world = np.einsum("nij,nj->ni", Rb[pose_index], board_pts) + poses[pose_index, 3:]
        Rc = _rodrigues(cams[:, :3])
        p = np.einsum("nij,nj->ni", Rc[cam_index], world) + cams[cam_index, 3:6]
        z = np.where(np.abs(p[:, 2]) > 1e-9, p[:, 2], 1e-9)
        xn, yn = p[:, 0] / z, p[:, 1] / z
        r2 = xn * xn + yn * yn
        d = 1 + cams[cam_index, 10] * r2 + k2 * r2 * r2
        c = cams[cam_index]
        return np.column_stack([c[:, 6] * xn * d + c[:, 8], c[:, 7] * yn * d + c[:, 9]])

    w, h = image_size
    sigma = np.array([PRIOR_SIGMA["f"] * prior["fx"], PRIOR_SIGMA["f"] * prior["fy"], PRIOR_SIGMA["c"] * w,
                      PRIOR_SIGMA["c"] * h, PRIOR_SIGMA["k1"]])
    centre = np.array([prior["fx"], prior["fy"], prior["cx"], prior["cy"], prior["k1"]])
    views = np.bincount([o[0] for o in observations], minlength=n_cam)
    prior_weight = (views < PRIOR_BELOW_VIEWS).astype(float)[:, None]

    def residuals(x: np.ndarray) -> np.ndarray:
        intrinsics = x[: n_cam * CAMERA_PARAMS].reshape(n_cam, CAMERA_PARAMS)[:, 6:]
        pull = ((intrinsics - centre) / sigma * BA_LOSS_SCALE_PX * prior_weight).ravel()  # px-equivalent
        return np.concatenate([(project(x) - image_pts).ravel(), pull])

    sparsity = lil_matrix((2 * len(image_pts) + 5 * n_cam, len(x0)), dtype=np.int8)
    for c in range(n_cam):
        for j in range(5):
            sparsity[2 * len(image_pts) + 5 * c + j, c * CAMERA_PARAMS + 6 + j] = 1
    rows = np.arange(len(image_pts))
    for j in range(CAMERA_PARAMS):
        for r in (2 * rows, 2 * rows + 1):
            sparsity[r, cam_index * CAMERA_PARAMS + j] = 1
    tilted = pose_index > 0
    for j in range(6):
        for r in (2 * rows[tilted], 2 * rows[tilted] + 1):
            sparsity[r, n_cam * CAMERA_PARAMS + (pose_index[tilted] - 1) * 6 + j] = 1
    # Columns that touch disjoint rows are differenced together: one group per camera
    # parameter (cameras are independent) and one per board parameter.
    groups = [np.arange(n_cam) * CAMERA_PARAMS + j for j in range(CAMERA_PARAMS)]
    groups += [np.array([n_cam * CAMERA_PARAMS + k]) for k in range(6 * (n_board - 1))]
    x, iterations = _levenberg_marquardt(residuals, x0, sparsity.tocsc(), groups, scale=BA_LOSS_SCALE_PX,
                                         points=len(image_pts))
    log.info("bundle adjustment: %d cameras, %d board poses, %d points, %d iterations", n_cam, n_board,
             len(image_pts), iterations)
    cams = x[: n_cam * CAMERA_PARAMS].reshape(n_cam, CAMERA_PARAMS)
    refined = [{"rvec": c[:3], "t": c[3:6], "fx": c[6], "fy": c[7], "cx": c[8], "cy": c[9], "k1": c[10]}
               for c in cams]
    new_boards = [boards[0]] + [(x[n_cam * CAMERA_PARAMS + 6 * p: n_cam * CAMERA_PARAMS + 6 * p + 3],
                                 x[n_cam * CAMERA_PARAMS + 6 * p + 3: n_cam * CAMERA_PARAMS + 6 * p + 6])
                                for p in range(n_board - 1)]
    error = np.linalg.norm((project(x) - image_pts), axis=1)
    return refined, new_boards, error


def calibrate_dome(detections: Mapping[str, Sequence], image_size: tuple[int, int], *,
                   progress: Callable[[int, int], None] | None = None) -> DomeCalibration:
    """Calibrate every camera from its board detections.

    ``detections[camera]`` is a list over board poses (pose 0 first: the flat board that
    defines the sample frame) of ``carpaint.board.BoardDetection`` or ``None`` where the
    board was not found (:func:`calibrate_from_captures` adds the detector's reasons to
    the failures).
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
    # Stage 2: a start per camera from its own views (intrinsics as far as they determine
    # them, a pose per view).
    starts, failed = {}, {}
    for n, (cam, dets) in enumerate(detections.items()):
        if progress is not None:
            progress(n + 1, len(detections))
        mine = [(pose, d) for pose, d in enumerate(dets) if d is not None]
        if not mine:
            failed[cam] = "the board was not detected in any pose"
            continue
        obj, img = zip(*(_board_points(d) for _, d in mine), strict=True)
        flags = BASE_FLAGS | cv2.CALIB_USE_INTRINSIC_GUESS | REFINEMENT[min(len(mine), 3)]
        try:
            _, K, dist, rvecs, tvecs = cv2.calibrateCamera(list(obj), list(img), (w, h), K_common.copy(),
                                                           d_common.copy(), flags=flags, criteria=CRITERIA)
        except cv2.error as exc:
            failed[cam] = f"the solver failed on its {len(mine)} board view(s) ({exc.err})"
            continue
        starts[cam] = {"K": K, "k1": float(dist.ravel()[0]),
                       "views": {pose: (rv.ravel(), tv.ravel()) for (pose, _), rv, tv in zip(mine, rvecs, tvecs,
                                                                                            strict=True)}}
    # The tilted boards' poses in the sample frame, from cameras that saw them and the flat board.
    n_poses = max(len(d) for d in detections.values())
    boards = [(np.zeros(3), np.zeros(3))]
    for pose in range(1, n_poses):
        estimates = []
        for start in starts.values():
            if 0 in start["views"] and pose in start["views"]:
                R0 = cv2.Rodrigues(start["views"][0][0])[0]
                Rk = cv2.Rodrigues(start["views"][pose][0])[0]
                R = R0.T @ Rk  # board k -> world
                t = R0.T @ (start["views"][pose][1] - start["views"][0][1])
                estimates.append(np.concatenate([cv2.Rodrigues(R)[0].ravel(), t]))
        if not estimates:
            boards.append(None)
            continue
        median = np.median(estimates, axis=0)
        boards.append((median[:3], median[3:]))
    # Every camera's pose in the sample frame: from the flat board, else through a tilted one.
    cam_ids, init, observations = [], [], []
    for cam, start in starts.items():
        view = start["views"]
        if 0 in view:
            rvec, t = view[0]
        else:
            known = [p for p in view if boards[p] is not None]
            if not known:
                failed[cam] = ("the flat board (pose 0) was not detected and no pose it saw is known from other "
                               "cameras, so it cannot be placed in the sample frame")
                continue
            p = known[0]
            Rv, tv = cv2.Rodrigues(view[p][0])[0], view[p][1]
            Rb, tb = cv2.Rodrigues(boards[p][0])[0], boards[p][1]
            R = Rv @ Rb.T  # world -> camera
            rvec, t = cv2.Rodrigues(R)[0].ravel(), tv - R @ tb
        K = start["K"]
        index = len(cam_ids)
        cam_ids.append(cam)
        init.append({"rvec": rvec, "t": t, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                     "k1": start["k1"]})
        for pose, det in enumerate(detections[cam]):
            if det is not None and boards[pose] is not None:
                observations.append((index, pose, det.board_m, det.points_px))
    if not cam_ids:
        raise CalibrationError("no camera could be calibrated: " + "; ".join(f"{c}: {m}" for c, m in failed.items()))
    # Stage 3: all cameras and tilted boards together.
    boards = [b if b is not None else (np.zeros(3), np.zeros(3)) for b in boards]
    prior = {"fx": K_common[0, 0], "fy": K_common[1, 1], "cx": K_common[0, 2], "cy": K_common[1, 2],
             "k1": float(d_common[0])}
    refined, boards, error = bundle_adjust(init, boards, observations, float(d_common[1]), prior=prior,
                                           image_size=(w, h))
    per_camera = np.concatenate([np.full(len(o[2]), o[0]) for o in observations])
    view_count = defaultdict(int)
    for o in observations:
        view_count[o[0]] += 1
    cameras = {}
    for index, cam in enumerate(cam_ids):
        r = refined[index]
        K = np.array([[r["fx"], 0.0, r["cx"]], [0.0, r["fy"], r["cy"]], [0.0, 0.0, 1.0]])
        dist = np.array([r["k1"], d_common[1], 0.0, 0.0, 0.0])
        rms = float(np.sqrt(np.mean(error[per_camera == index] ** 2)))
        views = view_count[index]
        message = "" if views >= 3 else (f"only {views} board view(s): its focal length and principal point lean "
                                         f"on the common ones")
        cameras[cam] = CameraModel(cam, K, dist, cv2.Rodrigues(r["rvec"])[0], np.asarray(r["t"], float), (w, h),
                                   rms, views, "ok", message)
    median = float(np.median([m.rms_px for m in cameras.values()]))
    for cam, model in cameras.items():
        if model.rms_px > max(POOR_RMS_PX, 3 * median):
            cameras[cam] = CameraModel(**{**model.__dict__, "status": "poor",
                                          "message": f"reprojection error {model.rms_px:.2f} px (median "
                                                     f"{median:.2f} px)" + (f"; {model.message}" if model.message
                                                                            else "")})
    poses = [{"pose": p, "rotation": cv2.Rodrigues(np.asarray(b[0], float))[0].tolist(),
              "origin_m": np.asarray(b[1], float).tolist()} for p, b in enumerate(boards)]
    return DomeCalibration(cameras, failed, K_common, d_common, (w, h), poses)


def detect_captures(board_captures: Sequence, *, progress: Callable[[int, int], None] | None = None
                    ) -> tuple[dict[str, list], dict[str, list[str]], tuple[int, int]]:
    """Detect the board in every camera's frame of each board capture (one capture per
    pose, the flat one first). Returns detections per camera (None where not found),
    the reasons per camera, and the image size."""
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
