"""The virtual camera array: renders what each camera of the dome would capture.

Every camera has its own intrinsics (focal length, principal point, radial distortion
k1, k2) and a pose perturbed from nominal by millimetres and tenths of a degree, a
per-channel nonlinear response curve, shot and read noise, 12-bit quantisation and
saturation. Each frame renders, with finite-distance flash and view, the virtual
paint (homogeneous part plus its flake texture), the four reflectance standards beside
the sample and, when lit, the 11 x 11 LED calibration board (with its orientation
marker, area-sampled and blurred by the lens, in any of several board poses); the flash
energy varies a little from shot to shot. The truth (poses, intrinsics, responses, flash energies,
paint) is written next to the capture for tests (:meth:`VirtualCameraArray.truth`).
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from carpaint.frame import directions_from_points, normalize
from carpaint.rig_layout import (
    BOARD_GRID,
    BOARD_LEDS_M,
    BOARD_PITCH_M,
    STANDARD_SIZE_M,
    STANDARDS_ALBEDO,
    STANDARDS_CENTRES_M,
    flash_position,
)
from carpaint.synth import dome
from carpaint.virtual_paint import VirtualPaint, preset
from rig_driver.cameras import spool_entry
from rig_driver.sim.controller import FireEvent

FLASH_ENERGY = (1.0 / 1024, 1.0 / 32, 1.0)  # FQ0, FQ1, FQ2 relative to FQ2 (10 stops, a studio flash)
ISO_GAIN = {50: 1.0, 400: 8.0}
BOARD_LED_RADIUS_M = 0.0008  # Gaussian emission profile exp(-d^2 / r^2) of one LED
BOARD_LED_RADIANCE = 2.0  # peak radiance, relative to the flash's units
BOARD_SUPERSAMPLING = 4  # the board is integrated over each pixel on a 4 x 4 grid
LENS_BLUR_PX = 0.5  # Gaussian point-spread function of the lens (sigma), applied to the board's image
FLASH_INTENSITY = 0.4  # radiant intensity of a flash at FQ2, in the simulator's units
CALIBRATION_LAMP = 0.3  # radiance scale of the dome's continuous lamp that the LED_BOARD switch also powers
FULL_WELL_DN = 4095
RENDER_CHUNK_PIXELS = 4096
RADIANCE_CACHE_BYTES = 512 * 2**20  # per camera array (so per render process): see _flash_radiance


def board_poses(count: int = 8, *, tilt_deg: float = 25.0, lift_m: float = 0.01, raise_m: float = 0.04
                ) -> list[tuple[np.ndarray, np.ndarray]]:
    """The calibration board's poses (R, t) with world = R @ board + t: flat at the sample
    position first (the reference that defines the sample frame), then flat on a 4 cm
    spacer, then tilted on a wedge towards +x, -x, +y, -y and two diagonals. The spread
    in depth is what separates each camera's focal length from its distance."""
    poses = [(np.eye(3), np.zeros(3)), (np.eye(3), np.array([0.0, 0.0, raise_m]))]
    for axis in [(0, 1, 0), (0, -1, 0), (-1, 0, 0), (1, 0, 0), (1, 1, 0), (-1, -1, 0)]:
        axis = np.array(axis, float) / np.linalg.norm(axis)
        poses.append((_rotation(np.deg2rad(tilt_deg) * axis), np.array([0.0, 0.0, lift_m])))
    if not 1 <= count <= len(poses):
        raise ValueError(f"board poses: 1 to {len(poses)}, got {count}")
    return poses[:count]


@dataclass(frozen=True)
class VirtualCamera:
    id: str
    position_m: np.ndarray  # true centre
    rotation: np.ndarray  # world -> camera (3, 3)
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float
    k2: float
    width: int
    height: int
    response_gamma: np.ndarray  # (3,) DN = 4095 (x / x_sat) ** gamma
    sensitivity: float

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Pixel-centre ray directions in the world (H, W, 3), inverting the distortion.
        Pixel (column i, row j) covers [i, i + 1) x [j, j + 1)."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        d = self.rays_through(u, v)
        return d, np.broadcast_to(self.position_m, d.shape)

    def rays_through(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """World directions (..., 3) of the rays through image points (u, v)."""
        xd, yd = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        x, y = xd.copy(), yd.copy()
        for _ in range(8):
            r2 = x * x + y * y
            factor = 1 + self.k1 * r2 + self.k2 * r2 * r2
            x, y = xd / factor, yd / factor
        d_cam = np.stack([x, y, np.ones_like(x)], axis=-1)
        return normalize(d_cam @ self.rotation)


def _look_at(position: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``position`` looking at the origin (rows: x, y, z)."""
    up_hint = np.array([0.0, 1.0, 0.0])
    forward = normalize(-position)
    if abs(forward @ up_hint) > 0.99:
        up_hint = np.array([1.0, 0.0, 0.0])
    right = normalize(np.cross(forward, up_hint))
    down = np.cross(forward, right)
    return np.stack([right, down, forward])  # rows: camera x, y, z in world


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(axis_angle)
    if angle < 1e-15:
        return np.eye(3)
    k = axis_angle / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


class VirtualCameraArray:
    """Renders frames for controller triggers and delivers them into a spool directory."""

    def __init__(self, *, cameras: int = 151, frame_size: tuple[int, int] = (48, 36), paint: str | VirtualPaint =
                 "silver-metallic", texture_resolution: int = 128, seed: int = 0, spool: str | Path | None = None,
                 pose_sigma_m: float = 0.002, angle_sigma_deg: float = 0.2, noise: bool = True,
                 board: list[tuple[np.ndarray, np.ndarray]] | None = None):
        rng = np.random.default_rng(seed)
        self.seed = seed
        self.rng = np.random.default_rng(seed + 1)
        self.pool: RenderPool | None = None
        self.paint = preset(paint) if isinstance(paint, str) else paint
        self.texture = self.paint.texture((texture_resolution, texture_resolution), seed)
        self.texture_resolution = texture_resolution
        self.geometry = dome(cameras)
        self.noise = noise
        self.spool = Path(spool) if spool is not None else None
        width, height = frame_size
        half_field_m = 0.095
        self.cameras = []
        for cid, nominal in zip(self.geometry.camera_ids, self.geometry.cameras_m, strict=True):
            position = nominal + rng.normal(0, pose_sigma_m, 3)
            rotation = _rotation(np.deg2rad(rng.normal(0, angle_sigma_deg, 3))) @ _look_at(nominal).T
            f = (width / 2) / (half_field_m / np.linalg.norm(nominal)) * rng.uniform(0.98, 1.02)
            self.cameras.append(VirtualCamera(
                id=cid, position_m=position, rotation=rotation.T, fx=f, fy=f * rng.uniform(0.995, 1.005),
                cx=width / 2 + rng.normal(0, 0.01 * width), cy=height / 2 + rng.normal(0, 0.01 * height),
                k1=rng.uniform(-0.15, 0.05), k2=rng.uniform(-0.02, 0.02), width=width, height=height,
                response_gamma=rng.uniform(0.85, 1.15, 3), sensitivity=rng.uniform(0.9, 1.1)))
        # Each flash is fixed to its camera: the true light positions follow the true poses.
        self.lights_m = np.array([flash_position(c.position_m, c.rotation) for c in self.cameras])
        self.board_poses = board if board is not None else board_poses(1)
        self.board_pose = 0  # which of board_poses the board is in (a technician moves it)
        self._board_layers: dict[int, list[np.ndarray]] = {}
        self._views = [self._view(c) for c in self.cameras]
        # Cameras render in chunks of a few thousand pixels: one vectorised pass per chunk
        # instead of per camera (Python overhead), small enough to stay in cache.
        per_chunk = max(1, RENDER_CHUNK_PIXELS // (width * height))
        self._chunks = [self._concatenate(range(n, min(n + per_chunk, len(self.cameras))))
                        for n in range(0, len(self.cameras), per_chunk)]
        self.flash_energies: dict[int, float] = {}
        self._unit_radiance: dict[tuple[int, int], np.ndarray] = {}  # (chunk, light) -> radiance at unit energy
        self._cached_bytes = 0
        # The loops span 10 stops: FQ2 at ISO 50 exposes the dark, grazing views and
        # saturates the white standard (about 5x full well); FQ1 puts it at 15%, FQ0 at
        # ISO 400 at 4% and FQ0 at ISO 50 at 0.5% (about 20 DN, so that a dim loop is
        # not mistaken for a misfire); the gloss peak saturates there only above 65 / sr.
        self.exposure_scale = 16.0
        # The LED board: 11 x 11 LEDs plus one orientation marker (rig_layout.BOARD_LEDS_M).
        self.board_leds_m = BOARD_LEDS_M
        self.faults: dict[str, set] = {"missing": set(), "truncated": set()}  # {(sequence, camera)}
        self.truth_file: Path | None = None  # when set, the truth is rewritten there after every trigger

    @property
    def camera_ids(self) -> tuple[str, ...]:
        return tuple(c.id for c in self.cameras)

    # ----------------------------------------------------------------- rendering
    def _view(self, cam: VirtualCamera) -> dict:
        """What a camera sees, independent of the light: computed once per camera."""
        directions, _ = cam.rays()
        d = directions.reshape(-1, 3)
        t = -cam.position_m[2] / np.minimum(d[:, 2], -1e-9)
        points = cam.position_m + t[:, None] * d
        x, y = points[:, 0], points[:, 1]
        standard = np.full(len(points), -1)
        for n, (sx, sy) in enumerate(STANDARDS_CENTRES_M):
            inside = (np.abs(x - sx) < STANDARD_SIZE_M / 2) & (np.abs(y - sy) < STANDARD_SIZE_M / 2)
            standard[inside] = n
        on_sample = (np.abs(x) < 0.05) & (np.abs(y) < 0.05)
        res = self.texture_resolution
        return {
            "points": points, "wo": normalize(cam.position_m - points), "on_sample": on_sample,
            "standard": standard,
            "rows": np.clip(((0.05 - y[on_sample]) / 0.1 * res).astype(int), 0, res - 1),
            "cols": np.clip(((x[on_sample] + 0.05) / 0.1 * res).astype(int), 0, res - 1),
        }

    def _board_image(self, cam: VirtualCamera, pose: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """The lit board's radiance over one camera's pixels (H * W,): LEDs with a Gaussian
        profile and a Lambertian falloff, integrated over each pixel's area, then blurred by
        the lens. Only pixels near the board are integrated."""
        import cv2

        rotation, origin = pose
        normal = rotation[:, 2]

        def on_board(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            d = cam.rays_through(u, v)
            facing = -(d @ normal)
            s = ((origin - cam.position_m) @ normal) / np.where(facing > 1e-6, -facing, -1.0)
            local = (cam.position_m + s[..., None] * d - origin) @ rotation  # board coordinates
            return local[..., :2], facing

        v, u = np.mgrid[0: cam.height, 0: cam.width] + 0.5
        local, facing = on_board(u, v)
        reach = (BOARD_GRID // 2 + 2) * BOARD_PITCH_M
        near = (facing > 1e-6) & (np.abs(local[..., 0]) < reach) & (np.abs(local[..., 1]) < reach)
        image = np.zeros((cam.height, cam.width))
        if near.any():
            n = BOARD_SUPERSAMPLING
            steps = (np.arange(n) + 0.5) / n - 0.5
            du, dv = np.meshgrid(steps, steps)
            uu = u[near][:, None] + du.ravel()[None]
            vv = v[near][:, None] + dv.ravel()[None]
            local, facing = on_board(uu, vv)
            lx, ly = local[..., 0], local[..., 1]
            half = BOARD_GRID // 2  # the nearest grid LED, then the marker
            gx = np.clip(np.round(lx / BOARD_PITCH_M), -half, half) * BOARD_PITCH_M
            gy = np.clip(np.round(ly / BOARD_PITCH_M), -half, half) * BOARD_PITCH_M
            mx, my = self.board_leds_m[-1]
            d2 = np.minimum((lx - gx) ** 2 + (ly - gy) ** 2, (lx - mx) ** 2 + (ly - my) ** 2)
            lit = np.where(facing > 1e-6, np.exp(-d2 / BOARD_LED_RADIUS_M**2) * facing, 0.0)
            image[near] = lit.mean(axis=1) * BOARD_LED_RADIANCE
        return cv2.GaussianBlur(image, (0, 0), LENS_BLUR_PX).ravel()

    def _board(self, chunk: dict) -> np.ndarray:
        layers = self._board_layers.get(self.board_pose)
        if layers is None:
            pose = self.board_poses[self.board_pose]
            layers = self._board_layers[self.board_pose] = [self._board_image(c, pose) for c in self.cameras]
        return np.concatenate([layers[n] for n in chunk["cameras"]])

    def _concatenate(self, cameras: range) -> dict:
        views = [self._views[n] for n in cameras]
        joined = {k: np.concatenate([v[k] for v in views]) for k in
                  ("points", "wo", "on_sample", "standard", "rows", "cols")}
        sizes = [len(v["points"]) for v in views]
        camera = np.repeat(np.arange(len(views)), sizes)
        cams = [self.cameras[n] for n in cameras]
        joined.update(cameras=list(cameras), offsets=np.cumsum([0, *sizes]),
                      gamma=np.stack([c.response_gamma for c in cams])[camera],
                      sensitivity=np.array([c.sensitivity for c in cams])[camera])
        return joined

    def render_all(self, event: FireEvent, energy: float) -> list[np.ndarray]:
        """Every camera's 12-bit frame of one event, in dome order."""
        return [frame for chunk in self._chunks for frame in self._render_chunk(chunk, event, energy)]

    def _render_chunk(self, chunk: dict, event: FireEvent, energy: float, rng: np.random.Generator | None = None,
                      radiance: np.ndarray | None = None) -> list[np.ndarray]:
        exposure = (event.exposure_us / 5000.0) * ISO_GAIN[event.iso] * self.exposure_scale * chunk["sensitivity"]
        if radiance is None:
            radiance = self._scene_radiance(chunk, event, energy)
        dn = self._develop(radiance * exposure[:, None], chunk["gamma"], rng)
        offsets = chunk["offsets"]
        frames = []
        for k, n in enumerate(chunk["cameras"]):
            cam = self.cameras[n]
            frames.append(dn[offsets[k]: offsets[k + 1]].reshape(cam.height, cam.width, 3))
        return frames

    def _develop(self, signal: np.ndarray, gamma: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Sensor: shot and read noise, the response curve, 12-bit quantisation and saturation."""
        rng = self.rng if rng is None else rng
        signal = np.clip(signal, 0.0, None)  # fraction of full well before the response
        if self.noise:
            electrons = signal * 20000.0  # full well, e-
            electrons = electrons + rng.normal(0, 1, electrons.shape) * np.sqrt(electrons + 9.0)
            signal = np.clip(electrons / 20000.0, 0.0, None)
        dn = FULL_WELL_DN * np.clip(signal, 0.0, 1.0) ** gamma
        if self.noise:
            dn = dn + rng.normal(0, 1.5, dn.shape)
        return np.clip(np.round(dn), 0, FULL_WELL_DN).astype(np.uint16)

    def _scene_radiance(self, view: dict, event: FireEvent, energy: float) -> np.ndarray:
        """Radiance (N, 3) leaving a camera's pixel footprints towards it, relative units."""
        points, wo, on_sample, standard = view["points"], view["wo"], view["on_sample"], view["standard"]
        if event.flash:
            light = self.lights_m[event.light]
            wi, _ = directions_from_points(light, light, points)
            distance2 = np.sum((light - points) ** 2, axis=-1)
            irradiance = energy * np.clip(wi[:, 2], 0, None) / distance2 * FLASH_INTENSITY
            brdf = np.full((len(points), 3), 0.005 / np.pi)  # black velvet around the sample
            if on_sample.any():
                s_wi, s_wo = wi[on_sample], wo[on_sample]
                value = self.paint.homogeneous(s_wi, s_wo)
                if self.texture is not None:
                    value = value + self.texture.brdf_at(view["rows"], view["cols"], s_wi, s_wo)
                brdf[on_sample] = value
            for n, albedo in enumerate(STANDARDS_ALBEDO):
                brdf[standard == n] = albedo / np.pi
            return brdf * irradiance[:, None]
        # No flash: the LED_BOARD switch powers the board and the dome's continuous
        # calibration lamp (the exposure series' light); otherwise the dome is dark.
        ambient = CALIBRATION_LAMP if event.led_board else 0.0
        radiance = np.full((len(points), 3), ambient * 0.005 / np.pi)
        for n, albedo in enumerate(STANDARDS_ALBEDO):
            radiance[standard == n] = ambient * albedo / np.pi
        if event.led_board:
            radiance = radiance + self._board(view)[:, None]
        return radiance

    def render(self, camera_index: int, event: FireEvent, energy: float) -> np.ndarray:
        """One 12-bit frame (H, W, 3) uint16."""
        cam = self.cameras[camera_index]
        view = {**self._views[camera_index], "cameras": [camera_index]}
        radiance = self._scene_radiance(view, event, energy)
        exposure = (event.exposure_us / 5000.0) * ISO_GAIN[event.iso] * cam.sensitivity * self.exposure_scale
        return self._develop(radiance * exposure, cam.response_gamma).reshape(cam.height, cam.width, 3)

    # ----------------------------------------------------------------- delivery
    def flash_energy(self, event: FireEvent) -> float:
        """The flash energy of one trigger (drawn once, in the controller's process)."""
        energy = 0.0 if event.misfire else FLASH_ENERGY[int(event.flash_quantity)] * float(
            self.rng.normal(1.0, 0.02))
        self.flash_energies[event.sequence] = energy
        return energy

    def spool_frames(self, event: FireEvent, energy: float, chunks: list[int], faults: dict[str, set]) -> dict:
        """Render the cameras of ``chunks`` (indices into the render chunks) for one trigger and
        write each frame into the spool; returns their complete.json records. The noise comes
        from (seed, sequence, first chunk), so it does not depend on which process renders."""
        directory = self.spool / spool_entry(event.boot_id, event.sequence)
        directory.mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng([self.seed, event.sequence, chunks[0] if chunks else 0])
        meta = {}
        for index in chunks:
            chunk = self._chunks[index]
            radiance = self._flash_radiance(index, event, energy) if event.flash else None
            for n, frame in zip(chunk["cameras"], self._render_chunk(chunk, event, energy, rng, radiance),
                                strict=True):
                cam = self.cameras[n]
                if (event.sequence, cam.id) in faults["missing"]:
                    continue
                path = directory / f"{cam.id}.npy"
                tmp = directory / f".{cam.id}.tmp.npy"
                np.save(tmp, frame)
                if (event.sequence, cam.id) in faults["truncated"]:
                    with open(tmp, "r+b") as f:
                        f.truncate(os.path.getsize(tmp) // 2)
                os.replace(tmp, path)
                meta[cam.id] = {"exposure_us": event.exposure_us, "iso": event.iso, "timestamp": event.time_s,
                                "flash_quantity": int(event.flash_quantity), "light": event.light,
                                "flash": event.flash, "shape": list(frame.shape), "boot_id": event.boot_id}
        return meta

    def _flash_radiance(self, index: int, event: FireEvent, energy: float) -> np.ndarray:
        """A flash's scene radiance over render chunk ``index``: linear in the flash energy, so the
        radiance at unit energy is kept per (chunk, light), in float32, up to RADIANCE_CACHE_BYTES,
        and a measurement's four exposure loops over the same lights render the scene once."""
        key = (index, event.light)
        unit = self._unit_radiance.get(key)
        if unit is None:
            unit = self._scene_radiance(self._chunks[index], event, 1.0).astype(np.float32)
            if self._cached_bytes + unit.nbytes <= RADIANCE_CACHE_BYTES:
                self._unit_radiance[key] = unit
                self._cached_bytes += unit.nbytes
        return unit * energy

    async def on_trigger(self, event: FireEvent) -> None:
        """Called by the simulated controller at each trigger: render and spool every frame, then
        write the spool entry's complete.json (before the controller reports COMPLETED).

        With a :class:`RenderPool` (``attach``) the frames render in its worker processes and
        this coroutine only waits for them; without one, in a thread. Either way the
        controller's event loop keeps answering Modbus while the frames render."""
        energy = self.flash_energy(event)
        if self.truth_file is not None:
            self.write_truth()  # before rendering: a simulator killed now still has this trigger's energy
        if self.spool is None:
            return
        faults = {kind: {f for f in found if f[0] == event.sequence} for kind, found in self.faults.items()}
        if self.pool is not None:
            render = asyncio.ensure_future(self.pool.render(event, energy, self.board_pose, len(self._chunks), faults))
        else:
            render = asyncio.ensure_future(asyncio.to_thread(self.spool_frames, event, energy,
                                                             list(range(len(self._chunks))), faults))
        try:
            meta = await asyncio.shield(render)
        except asyncio.CancelledError:
            # Aborted while rendering: the renderers cannot be stopped mid-frame, so let them finish and
            # then remove what they wrote. complete.json is never written for an aborted trigger.
            render.add_done_callback(lambda _: self.discard(event.boot_id, event.sequence))
            raise
        directory = self.spool / spool_entry(event.boot_id, event.sequence)
        ordered = {cam.id: meta[cam.id] for cam in self.cameras if cam.id in meta}
        (directory / "complete.json.tmp").write_text(json.dumps({"frames": ordered}))
        os.replace(directory / "complete.json.tmp", directory / "complete.json")

    def discard(self, boot_id: int, sequence: int) -> None:
        """Remove the spool entry of an aborted trigger (the controller's ``on_abort``)."""
        if self.spool is not None:
            shutil.rmtree(self.spool / spool_entry(boot_id, sequence), ignore_errors=True)

    def attach(self, pool: RenderPool) -> None:
        self.pool = pool

    def write_truth(self, path: Path | None = None) -> None:
        """Write :meth:`truth` to ``path`` (default :attr:`truth_file`) atomically: a temporary file in the
        same directory, then ``os.replace``, so a reader (or a simulator killed with SIGKILL mid-write)
        only ever leaves the previous truth or the new one, never a torn file."""
        path = Path(path or self.truth_file)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.truth(), indent=1))
        os.replace(tmp, path)

    def truth(self) -> dict:
        """The simulator's ground truth, for tests of calibration and processing."""
        return {
            "paint": self.paint.name,
            "lights_m": self.lights_m.tolist(),
            "flash_energy_relative": list(FLASH_ENERGY),
            "flash_intensity": FLASH_INTENSITY, "exposure_scale": self.exposure_scale,
            "iso_gain": {str(k): v for k, v in ISO_GAIN.items()},
            "standards_albedo": list(STANDARDS_ALBEDO),
            "board_poses": [{"rotation": r.tolist(), "origin_m": t.tolist()} for r, t in self.board_poses],
            "cameras": [{"id": c.id, "position_m": c.position_m.tolist(),
                         "rotation_world_to_camera": c.rotation.tolist(), "fx": c.fx, "fy": c.fy, "cx": c.cx,
                         "cy": c.cy, "k1": c.k1, "k2": c.k2, "size": [c.width, c.height],
                         "response_gamma": c.response_gamma.tolist(),
                         "sensitivity": c.sensitivity} for c in self.cameras],
            "flash_energies_by_sequence": {str(k): v for k, v in self.flash_energies.items()},
        }


# ----------------------------------------------------------------- the render pool
_worker_array: VirtualCameraArray | None = None


def _start_worker(kwargs: dict, niceness: int) -> None:
    global _worker_array
    if niceness:
        os.nice(niceness)  # the controller's event loop wins the CPU over the renderers
    _worker_array = VirtualCameraArray(**kwargs)


def _worker_ready() -> int:
    return os.getpid()


def _worker_render(event: FireEvent, energy: float, board_pose: int, chunks: list[int],
                   faults: dict[str, set]) -> dict:
    _worker_array.board_pose = board_pose
    return _worker_array.spool_frames(event, energy, chunks, faults)


class RenderPool:
    """Worker processes that render and spool the virtual cameras' frames, so that the
    simulated controller's event loop (which serves Modbus) only schedules work and never
    misses a reply. Each worker builds the same camera array (same arguments, same seed);
    a trigger's render chunks are split among the workers. Workers run at a lower OS
    priority (``niceness``) than the controller."""

    def __init__(self, array_kwargs: dict, *, workers: int = 2, niceness: int = 2):
        self.workers = max(1, workers)
        self._executor = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("forkserver"),
                                             initializer=_start_worker, initargs=(array_kwargs, niceness))

    def start(self) -> list[int]:
        """Start every worker and build its camera array now (before the controller serves);
        returns the workers' process ids."""
        import time

        futures = [self._executor.submit(time.sleep, 0.2) for _ in range(self.workers)]
        for future in futures:
            future.result()
        return sorted({self._executor.submit(_worker_ready).result() for _ in range(self.workers)})

    async def render(self, event: FireEvent, energy: float, board_pose: int, chunk_count: int,
                     faults: dict[str, set]) -> dict:
        loop = asyncio.get_running_loop()
        groups = [list(range(n, chunk_count, self.workers)) for n in range(min(self.workers, chunk_count))]
        parts = await asyncio.gather(*(loop.run_in_executor(self._executor, _worker_render, event, energy,
                                                            board_pose, group, faults) for group in groups))
        return {camera: record for part in parts for camera, record in part.items()}

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
