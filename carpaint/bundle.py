"""Rectified BTF bundle, version 1 (DESIGN.md "Contracts"): reading, validating, writing.

A bundle is a directory with ``manifest.json`` and one RGB EXR per (camera, light)
pair. :func:`open_bundle` validates the manifest and every image header up front and
refuses a bad bundle with a :class:`BundleError` that names the file and the field;
:meth:`Bundle.iter_images` then streams the pixels one image at a time, so memory stays
bounded whatever the bundle's size, and refuses unreadable or NaN-only images as it
meets them.
"""

from __future__ import annotations

import json
import math
import os
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path

import numpy as np
import OpenEXR

FORMAT = "paintlab-btf-bundle"
VERSION = 1
CHANNELS = ("R", "G", "B")


class BundleError(ValueError):
    """A bundle that cannot be used, with the file and field at fault in the message."""


@dataclass(frozen=True)
class ImageRef:
    camera: str
    light: str
    file: str
    camera_index: int
    light_index: int


@dataclass(frozen=True)
class Bundle:
    """A validated bundle; pixels are read lazily by :meth:`iter_images`."""

    root: Path
    size_m: tuple[float, float]
    resolution: tuple[int, int]  # (W, H)
    camera_ids: tuple[str, ...]
    cameras_m: np.ndarray  # (C, 3)
    light_ids: tuple[str, ...]
    lights_m: np.ndarray  # (L, 3)
    images: tuple[ImageRef, ...]
    metadata: dict = field(default_factory=dict)

    def image_positions(self, ref: ImageRef) -> tuple[np.ndarray, np.ndarray]:
        return self.lights_m[ref.light_index], self.cameras_m[ref.camera_index]

    def read_image(self, ref: ImageRef) -> np.ndarray:
        """The image of ``ref`` as float32 (H, W, 3); NaN marks invalid pixels."""
        path = self.root / ref.file
        try:
            with OpenEXR.File(str(path), separate_channels=True) as exr:
                channels = exr.channels()
                missing = [c for c in CHANNELS if c not in channels]
                if missing:
                    raise _fail(path, f"channels: missing {', '.join(missing)} (has {', '.join(sorted(channels))})")
                rgb = np.stack([channels[c].pixels for c in CHANNELS], axis=-1)
        except BundleError:
            raise
        except Exception as error:  # OpenEXR raises bare RuntimeErrors
            raise BundleError(f"{path}: unreadable EXR ({error})") from None
        width, height = self.resolution
        if rgb.shape[:2] != (height, width):
            raise _fail(path, f"size {rgb.shape[1]}x{rgb.shape[0]} differs from sample.resolution {width}x{height}")
        rgb = rgb.astype(np.float32, copy=False)
        if np.isnan(rgb).all():
            raise BundleError(f"{path}: every pixel is NaN (no valid data in this image)")
        return rgb

    def iter_images(self, *, threads: int = 1, ahead: int = 64) -> Iterator[tuple[ImageRef, np.ndarray]]:
        """The images in manifest order, one at a time.

        With ``threads`` > 1, up to ``ahead`` images are decoded ahead on that many threads
        (OpenEXR releases the GIL while it decodes), so memory stays bounded by ``ahead``
        images whatever the bundle's size.
        """
        if threads <= 1:
            for ref in self.images:
                yield ref, self.read_image(ref)
            return
        refs = iter(self.images)
        with ThreadPoolExecutor(max_workers=threads) as pool:
            pending = deque((ref, pool.submit(self.read_image, ref)) for ref in islice(refs, ahead))
            try:
                while pending:
                    ref, future = pending.popleft()
                    following = next(refs, None)
                    if following is not None:
                        pending.append((following, pool.submit(self.read_image, following)))
                    yield ref, future.result()
            finally:
                for _, future in pending:
                    future.cancel()


def _fail(where: Path | str, what: str) -> BundleError:
    return BundleError(f"{where}: {what}")


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _position(manifest: Path, entry: object, where: str) -> np.ndarray:
    if not isinstance(entry, list) or len(entry) != 3:
        raise _fail(manifest, f"{where}: expected [x, y, z] in metres, got {entry!r}")
    if not all(_is_number(v) for v in entry):
        raise _fail(manifest, f"{where}: non-numeric coordinate in {entry!r}")
    position = np.array([float(v) for v in entry])
    if not np.isfinite(position).all():
        raise _fail(manifest, f"{where}: non-finite coordinate in {entry!r}")
    if position[2] <= 0:
        raise _fail(manifest, f"{where}: z = {position[2]} m is not above the sample plane")
    return position


def _devices(manifest: Path, data: dict, key: str) -> tuple[tuple[str, ...], np.ndarray]:
    entries = data.get(key)
    if not isinstance(entries, list) or not entries:
        raise _fail(manifest, f"field '{key}': expected a non-empty list")
    ids, positions = [], []
    for n, entry in enumerate(entries):
        if not isinstance(entry, dict) or not isinstance(entry.get("id"), str):
            raise _fail(manifest, f"field '{key}[{n}].id': expected a string id")
        if entry["id"] in ids:
            raise _fail(manifest, f"field '{key}[{n}].id': duplicate id {entry['id']!r}")
        ids.append(entry["id"])
        positions.append(_position(manifest, entry.get("position_m"), f"field '{key}[{n}].position_m'"))
    return tuple(ids), np.array(positions)


def _check_header(root: Path, ref: ImageRef, resolution: tuple[int, int]) -> None:
    path = root / ref.file
    if not path.is_file():
        raise _fail(path, f"missing image for camera {ref.camera}, light {ref.light}")
    try:
        with OpenEXR.File(str(path), separate_channels=True, header_only=True) as exr:
            header = exr.header()  # emptied when the file closes: read it inside
            names = {channel.name for channel in header["channels"]}
            lo, hi = (np.asarray(v) for v in header["dataWindow"])
    except Exception as error:
        raise _fail(path, f"unreadable EXR ({error})") from None
    missing = [c for c in CHANNELS if c not in names]
    if missing:
        raise _fail(path, f"channels: missing {', '.join(missing)} (has {', '.join(sorted(names))})")
    size = (int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1))
    if size != tuple(resolution):
        raise _fail(path, f"size {size[0]}x{size[1]} differs from sample.resolution "
                          f"{resolution[0]}x{resolution[1]}")


def open_bundle(path: str | os.PathLike, *, check_images: bool = True) -> Bundle:
    """Open and validate a bundle directory; raises :class:`BundleError` if it is bad."""
    root = Path(path)
    manifest = root / "manifest.json"
    if not manifest.is_file():
        raise _fail(root, "not a bundle: manifest.json is missing")
    try:
        data = json.loads(manifest.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise _fail(manifest, f"invalid JSON ({error})") from None
    if not isinstance(data, dict):
        raise _fail(manifest, "expected a JSON object at the top level")
    expected = {"format": FORMAT, "version": VERSION, "quantity": "brdf",
                "colour_space": "linear-rgb"}
    for key, value in expected.items():
        if data.get(key) != value or type(data.get(key)) is not type(value):
            raise _fail(manifest, f"field '{key}': expected {value!r}, got {data.get(key)!r}")
    sample = data.get("sample")
    if not isinstance(sample, dict):
        raise _fail(manifest, "field 'sample': expected an object with size_m and resolution")
    size_m = sample.get("size_m")
    if (not isinstance(size_m, list) or len(size_m) != 2
            or not all(_is_number(v) and 0 < v < math.inf for v in size_m)):
        raise _fail(manifest, f"field 'sample.size_m': expected two positive numbers, got {size_m!r}")
    resolution = sample.get("resolution")
    if (not isinstance(resolution, list) or len(resolution) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in resolution)):
        raise _fail(manifest, f"field 'sample.resolution': expected [W, H] positive integers, "
                              f"got {resolution!r}")
    camera_ids, cameras_m = _devices(manifest, data, "cameras")
    light_ids, lights_m = _devices(manifest, data, "lights")
    camera_index = {c: n for n, c in enumerate(camera_ids)}
    light_index = {c: n for n, c in enumerate(light_ids)}
    entries = data.get("images")
    if not isinstance(entries, list) or not entries:
        raise _fail(manifest, "field 'images': expected a non-empty list")
    refs, seen = [], set()
    for n, entry in enumerate(entries):
        where = f"images[{n}]"
        if not isinstance(entry, dict):
            raise _fail(manifest, f"field '{where}': expected an object")
        camera, light, file = entry.get("camera"), entry.get("light"), entry.get("file")
        if not isinstance(camera, str) or camera not in camera_index:
            raise _fail(manifest, f"field '{where}.camera': unknown camera {camera!r}")
        if not isinstance(light, str) or light not in light_index:
            raise _fail(manifest, f"field '{where}.light': unknown light {light!r}")
        if not isinstance(file, str) or not file or Path(file).is_absolute() or ".." in Path(file).parts:
            raise _fail(manifest, f"field '{where}.file': expected a relative path inside the bundle, got {file!r}")
        if (camera, light) in seen:
            raise _fail(manifest, f"field '{where}': duplicate image for camera {camera}, light {light}")
        seen.add((camera, light))
        refs.append(ImageRef(camera, light, file, camera_index[camera], light_index[light]))
    metadata = data.get("metadata", {})
    if not isinstance(metadata, dict):
        raise _fail(manifest, "field 'metadata': expected an object")
    bundle = Bundle(
        root=root,
        size_m=(float(size_m[0]), float(size_m[1])),
        resolution=(resolution[0], resolution[1]),
        camera_ids=camera_ids,
        cameras_m=cameras_m,
        light_ids=light_ids,
        lights_m=lights_m,
        images=tuple(refs),
        metadata=metadata,
    )
    if check_images:
        for ref in refs:
            _check_header(root, ref, bundle.resolution)
    return bundle


def write_exr(path: str | os.PathLike, rgb: np.ndarray, *, half: bool = True) -> None:
    """Write an (H, W, 3) image as an RGB EXR (half by default), atomically."""
    dtype = np.float16 if half else np.float32
    rgb = np.asarray(rgb)
    channels = {c: np.ascontiguousarray(rgb[..., n].astype(dtype)) for n, c in enumerate(CHANNELS)}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    tmp = f"{path}.tmp.exr"
    with OpenEXR.File(header, channels) as exr:
        exr.write(tmp)
    os.replace(tmp, path)


def _device_entries(ids, positions_m) -> list[dict]:
    return [{"id": i, "position_m": [float(v) for v in p]} for i, p in zip(ids, positions_m, strict=True)]


class BundleWriter:
    """Writes a bundle image by image; the manifest is written last, atomically.

    A directory without a manifest is not a bundle, so a crash mid-write never leaves
    something :func:`open_bundle` would accept.
    """

    def __init__(self, root: str | os.PathLike, *, size_m: tuple[float, float],
                 resolution: tuple[int, int], camera_ids, cameras_m, light_ids, lights_m,
                 metadata: dict | None = None):
        self.root = Path(root)
        (self.root / "images").mkdir(parents=True, exist_ok=True)
        (self.root / "manifest.json").unlink(missing_ok=True)  # overwriting: not a bundle until close()
        self._manifest = {
            "format": FORMAT,
            "version": VERSION,
            "quantity": "brdf",
            "colour_space": "linear-rgb",
            "sample": {"size_m": [float(s) for s in size_m], "resolution": [int(r) for r in resolution]},
            "cameras": _device_entries(camera_ids, cameras_m),
            "lights": _device_entries(light_ids, lights_m),
            "images": [],
            "metadata": metadata or {},
        }

    def add(self, camera: str, light: str, rgb: np.ndarray) -> None:
        file = f"images/{camera}_{light}.exr"
        write_exr(self.root / file, rgb)
        self._manifest["images"].append({"camera": camera, "light": light, "file": file})

    def close(self, *, metadata: dict | None = None) -> Path:
        """Write the manifest (with ``metadata`` merged into the metadata given at the start)."""
        self._manifest["metadata"].update(metadata or {})
        tmp = self.root / "manifest.json.tmp"
        tmp.write_text(json.dumps(self._manifest, indent=1))
        os.replace(tmp, self.root / "manifest.json")
        return self.root
