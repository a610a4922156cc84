"""The flake BTF store: a difference BTF patch, chunked per view, in Zarr v3.

The difference ("flake") BTF of DESIGN.md eq. 6, dB(x, wi, wo) = BTF(x, wi, wo) - f_hom(wi, wo),
is kept for one square patch of the rectified BTF (128 x 128 texels by default, as in
[Rump2008]). It is stored as one Zarr v3 array ``dB`` of shape (views, lights, H, W, 3),
float16 (signed; half precision is 1e-3 relative, far below the measurement noise), with
one chunk per view (``(1, lights, H, W, 3)``, 15 MB raw at 151 lights and 128 x 128) compressed
with Blosc/Zstd and byte shuffle. A view is the unit every later stage works on
(per-view PCA [Sattler2003], rendering), so a view is one read and nothing ever needs
the whole BTF in memory: :class:`FlakeBTFWriter` takes one view at a time and
:meth:`FlakeBTF.read_view` returns one. NaN marks a texel that was not measured.

The store's attributes (``zarr.json``) hold the format, the patch (origin and size in
texels of the source bundle, its size in metres), the camera and light ids and
positions, and ``complete``: written last, so a crash mid-write never leaves a store
that :func:`open_flake_btf` accepts. :meth:`FlakeBTF.export_exr` writes any view's
images as EXR files for inspection.

Two sources fill a store:

* :func:`difference_from_bundle` - a measured (or synthesised) bundle minus a fitted
  f_hom, streamed camera by camera (what the pipeline's difference stage needs);
* :func:`virtual_difference` - the ground truth of a virtual paint, its flake texture
  minus the texture's exact spatial mean (the difference a perfect fit leaves), for any
  dome and patch size without writing a bundle first (the benchmarks' full-size BTF).

Directions: each texel has its own wi and wo (near field, the bundle contract); the
direction of a view or a light *as a whole* (for interpolation at render time) is the
one seen from the patch's centre, :attr:`FlakeBTF.view_dirs` and :attr:`FlakeBTF.light_dirs`.

References
----------
[Rump2008] M. Rump et al., "Photo-realistic Rendering of Metallic Car Paint from
    Image-Based Measurements", CGF 27(2), 2008.
[Sattler2003] M. Sattler, R. Sarlette, R. Klein, "Efficient and Realistic Visualization
    of Cloth", EGSR 2003.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from carpaint.bundle import Bundle, write_exr
from carpaint.frame import directions_from_points, normalize, pixel_centres_m
from carpaint.synth import DomeGeometry
from carpaint.virtual_paint import VirtualPaint

log = logging.getLogger(__name__)

FORMAT = "paintlab-flake-btf"
VERSION = 1
ARRAY = "dB"
DEFAULT_PATCH = 128
COMPRESSOR = {"cname": "zstd", "clevel": 3, "shuffle": "shuffle"}

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class Patch:
    """A square of texels of the source sample: origin (column, row) and side, in texels.

    ``size_m`` is the side of the whole source sample in metres and ``resolution`` its
    (W, H) in texels, so every texel's centre follows the bundle contract.
    """

    origin: tuple[int, int]
    side: int
    size_m: tuple[float, float]
    resolution: tuple[int, int]

    @classmethod
    def centred(cls, side: int, *, size_m: tuple[float, float], resolution: tuple[int, int]) -> Patch:
        width, height = resolution
        if not 1 <= side <= min(width, height):
            raise ValueError(f"patch side {side} texels does not fit the {width}x{height} sample")
        return cls(((width - side) // 2, (height - side) // 2), side, tuple(size_m), tuple(resolution))

    def __post_init__(self):
        width, height = self.resolution
        col, row = self.origin
        if self.side < 1 or col < 0 or row < 0 or col + self.side > width or row + self.side > height:
            raise ValueError(f"patch at {self.origin} of side {self.side} lies outside the "
                             f"{width}x{height} sample")

    @property
    def texel_m(self) -> float:
        return self.size_m[0] / self.resolution[0]

    @property
    def side_m(self) -> float:
        return self.side * self.texel_m

    def points_m(self) -> np.ndarray:
        """Texel centres of the patch on the sample plane, (side, side, 3)."""
        col, row = self.origin
        return pixel_centres_m(self.size_m, self.resolution)[row:row + self.side, col:col + self.side]

    def centre_m(self) -> np.ndarray:
        return self.points_m().reshape(-1, 3).mean(axis=0)

    def crop(self, image: np.ndarray) -> np.ndarray:
        col, row = self.origin
        return image[row:row + self.side, col:col + self.side]

    def to_json(self) -> dict:
        return {"origin_texels": list(self.origin), "side_texels": self.side, "sample_size_m": list(self.size_m),
                "sample_resolution": list(self.resolution)}

    @classmethod
    def from_json(cls, data: dict) -> Patch:
        return cls(tuple(data["origin_texels"]), int(data["side_texels"]), tuple(data["sample_size_m"]),
                   tuple(data["sample_resolution"]))


class FlakeBTFWriter:
    """Writes a flake BTF store view by view; marked complete by :meth:`close`.

    Parameters
    ----------
    path : directory of the Zarr v3 store (replaced if it exists).
    patch : the texels this BTF covers.
    camera_ids, cameras_m, light_ids, lights_m : the views and lights, positions in metres.
    metadata : JSON-serialisable provenance (source bundle, fit, ...).
    """

    def __init__(self, path: str | os.PathLike, *, patch: Patch, camera_ids, cameras_m, light_ids, lights_m,
                 metadata: dict | None = None):
        self.path = Path(path)
        self.patch = patch
        cameras_m = np.asarray(cameras_m, float).reshape(-1, 3)
        lights_m = np.asarray(lights_m, float).reshape(-1, 3)
        if len(camera_ids) != len(cameras_m) or len(light_ids) != len(lights_m):
            raise ValueError("camera_ids/cameras_m and light_ids/lights_m must have equal lengths")
        shape = (len(camera_ids), len(light_ids), patch.side, patch.side, 3)
        self._attrs = {"format": FORMAT, "version": VERSION, "quantity": "brdf minus f_hom",
                       "units": "1/sr", "colour_space": "linear-rgb", "patch": patch.to_json(),
                       "cameras": [{"id": i, "position_m": p.tolist()} for i, p in zip(camera_ids, cameras_m,
                                                                                       strict=True)],
                       "lights": [{"id": i, "position_m": p.tolist()} for i, p in zip(light_ids, lights_m,
                                                                                      strict=True)],
                       "metadata": metadata or {}, "complete": False}
        self.group = zarr.open_group(str(self.path), mode="w", zarr_format=3)
        self.group.attrs.update(self._attrs)
        self.array = self.group.create_array(
            ARRAY, shape=shape, chunks=(1,) + shape[1:], dtype="float16", fill_value=np.nan,
            compressors=BloscCodec(**COMPRESSOR), dimension_names=("view", "light", "row", "col", "rgb"))
        self._written = np.zeros(shape[0], bool)

    def write_view(self, index: int, values: np.ndarray) -> None:
        """Store view ``index``: values (lights, H, W, 3) in 1/sr (NaN where unmeasured)."""
        expected = self.array.shape[1:]
        values = np.asarray(values)
        if values.shape != expected:
            raise ValueError(f"view {index}: expected values of shape {expected}, got {values.shape}")
        self.array[index] = values.astype(np.float16)
        self._written[index] = True

    def close(self, *, metadata: dict | None = None) -> FlakeBTF:
        """Mark the store complete (every view must have been written) and open it."""
        missing = np.flatnonzero(~self._written)
        if missing.size:
            raise ValueError(f"{self.path}: views {missing[:10].tolist()} were never written")
        self._attrs["metadata"].update(metadata or {})
        self._attrs["complete"] = True
        self.group.attrs.update(self._attrs)
        return open_flake_btf(self.path)


@dataclass(frozen=True, eq=False)
class FlakeBTF:
    """An open flake BTF store; pixels are read one view at a time."""

    path: Path
    array: zarr.Array
    patch: Patch
    camera_ids: tuple[str, ...]
    cameras_m: np.ndarray
    light_ids: tuple[str, ...]
    lights_m: np.ndarray
    metadata: dict

    @property
    def shape(self) -> tuple[int, int, int, int, int]:
        return tuple(self.array.shape)

    @property
    def view_dirs(self) -> np.ndarray:
        """Direction to each camera from the patch's centre, (views, 3)."""
        return normalize(self.cameras_m - self.patch.centre_m())

    @property
    def light_dirs(self) -> np.ndarray:
        """Direction to each light from the patch's centre, (lights, 3)."""
        return normalize(self.lights_m - self.patch.centre_m())

    def read_view(self, index: int) -> np.ndarray:
        """View ``index`` as float32 (lights, H, W, 3); NaN where unmeasured."""
        if not 0 <= index < self.shape[0]:
            raise IndexError(f"view {index} out of range 0..{self.shape[0] - 1}")
        return np.asarray(self.array[index], dtype=np.float32)

    def iter_views(self) -> Iterator[tuple[int, np.ndarray]]:
        for index in range(self.shape[0]):
            yield index, self.read_view(index)

    def stored_bytes(self) -> int:
        return sum(f.stat().st_size for f in (self.path / ARRAY).rglob("*") if f.is_file())

    def export_exr(self, out_dir: str | os.PathLike, *, views: list[int] | None = None) -> list[Path]:
        """Write views' images as ``<camera>_<light>.exr`` (float32, signed) for inspection."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        written = []
        for v in range(self.shape[0]) if views is None else views:
            block = self.read_view(v)
            for li, light in enumerate(self.light_ids):
                path = out / f"{self.camera_ids[v]}_{light}.exr"
                write_exr(path, block[li], half=False)
                written.append(path)
        return written


def open_group(path: Path, what: str) -> tuple[zarr.Group, dict]:
    """A Zarr v3 group opened read-only and its attributes; a ValueError saying it is not ``what``."""
    try:
        group = zarr.open_group(str(path), mode="r", zarr_format=3)
    except (FileNotFoundError, zarr.errors.GroupNotFoundError, ValueError) as error:
        raise ValueError(f"{path}: not {what} ({error})") from None
    return group, dict(group.attrs)


def open_flake_btf(path: str | os.PathLike) -> FlakeBTF:
    """Open and validate a flake BTF store; a ValueError naming the path and field otherwise."""
    path = Path(path)
    group, attrs = open_group(path, "a flake BTF store")
    if attrs.get("format") != FORMAT:
        raise ValueError(f"{path}: field 'format' is {attrs.get('format')!r}, expected {FORMAT!r}")
    if attrs.get("version") != VERSION:
        raise ValueError(f"{path}: unsupported version {attrs.get('version')!r}; this reader knows {VERSION}")
    if attrs.get("complete") is not True:
        raise ValueError(f"{path}: incomplete store (the writer did not finish)")
    if ARRAY not in group:
        raise ValueError(f"{path}: array {ARRAY!r} is missing")
    array = group[ARRAY]
    cameras, lights = attrs["cameras"], attrs["lights"]
    patch = Patch.from_json(attrs["patch"])
    expected = (len(cameras), len(lights), patch.side, patch.side, 3)
    if tuple(array.shape) != expected:
        raise ValueError(f"{path}: array shape {tuple(array.shape)} differs from the attributes' {expected}")
    return FlakeBTF(path, array, patch, tuple(c["id"] for c in cameras),
                    np.array([c["position_m"] for c in cameras], float), tuple(li["id"] for li in lights),
                    np.array([li["position_m"] for li in lights], float), attrs.get("metadata", {}))


# --------------------------------------------------------------------------- sources


def difference_from_bundle(bundle: Bundle, f_hom: Callable[[np.ndarray, np.ndarray], np.ndarray],
                           out: str | os.PathLike, *, side: int = DEFAULT_PATCH,
                           origin: tuple[int, int] | None = None, metadata: dict | None = None,
                           progress: Progress | None = None) -> FlakeBTF:
    """dB = BTF - f_hom on a patch of ``bundle`` (eq. 6), streamed one camera at a time.

    Parameters
    ----------
    f_hom : f_hom(wi, wo) -> (..., 3) in 1/sr (e.g. ``FitResult.f_hom``).
    side, origin : the patch; centred on the sample if ``origin`` is None.
    progress : called as ``progress(done_views, total_views)``.

    Memory: one view, lights x side^2 x 3 float32 (30 MB at 151 lights, 128 x 128).
    """
    if origin is None:
        patch = Patch.centred(side, size_m=bundle.size_m, resolution=bundle.resolution)
    else:
        patch = Patch(tuple(origin), side, bundle.size_m, bundle.resolution)
    points = patch.points_m()
    writer = FlakeBTFWriter(out, patch=patch, camera_ids=bundle.camera_ids, cameras_m=bundle.cameras_m,
                            light_ids=bundle.light_ids, lights_m=bundle.lights_m, metadata=metadata)
    by_camera: dict[int, list] = {}
    for ref in bundle.images:
        by_camera.setdefault(ref.camera_index, []).append(ref)
    views = len(bundle.camera_ids)
    for c in range(views):
        block = np.full((len(bundle.light_ids), side, side, 3), np.nan, np.float32)
        for ref in by_camera.get(c, []):
            light_m, camera_m = bundle.image_positions(ref)
            wi, wo = directions_from_points(light_m, camera_m, points)
            block[ref.light_index] = patch.crop(bundle.read_image(ref)) - f_hom(wi, wo)
        writer.write_view(c, block)
        if progress is not None:
            progress(c + 1, views)
    return writer.close(metadata={"source": "bundle", "bundle": str(bundle.root)})


def _flake_difference(texture, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """texture.brdf - layer.mean_brdf for directions (B, H, W, 3), in float32.

    The same sum as :meth:`FlakeTexture.brdf` (a Gaussian kernel per flake in slope
    space), arranged for speed: the kernel is built in place in float32 and contracted
    with the flakes' weights by one batched matrix product per texel (2.5x faster).
    """
    layer = texture.layer
    batch = wi.shape[0]
    height, width, slots, _ = texture.slopes.shape
    texels = height * width
    slopes = texture.slopes.reshape(texels, slots, 2).astype(np.float32)
    weight = texture.weight_rgb.reshape(texels, slots, 3).astype(np.float32)
    h_in, prefactor = layer.optics(wi, wo)
    cos_h = np.clip(h_in[..., 2], 1e-9, 1.0)
    slope_h = (h_in[..., :2] / cos_h[..., None]).reshape(batch, texels, 2).astype(np.float32)
    kernel = slope_h[:, :, None, 0] - slopes[None, :, :, 0]
    kernel *= kernel
    dy = slope_h[:, :, None, 1] - slopes[None, :, :, 1]
    dy *= dy
    kernel += dy
    kernel *= np.float32(-1.0 / layer.lobe_width**2)
    np.exp(kernel, out=kernel)
    d_rgb = np.matmul(kernel.transpose(1, 0, 2), weight).transpose(1, 0, 2).reshape(wi.shape)
    norm = 1.0 / (np.pi * layer.lobe_width**2 * cos_h**4)
    return (d_rgb * (norm[..., None] * prefactor) - layer.mean_brdf(wi, wo)).astype(np.float32)


def _virtual_view(args) -> np.ndarray:
    texture, light_m, camera_m, points, light_batch = args
    out = np.empty((len(light_m),) + points.shape, np.float32)
    for start in range(0, len(light_m), light_batch):
        wi, wo = directions_from_points(light_m[start:start + light_batch, None, None, :], camera_m, points)
        out[start:start + light_batch] = _flake_difference(texture, wi, np.broadcast_to(wo, wi.shape))
    return out


def virtual_difference(paint: VirtualPaint, out: str | os.PathLike, *, geometry: DomeGeometry,
                       side: int = DEFAULT_PATCH, texel_m: float = 1e-4, seed: int = 0, processes: int = 1,
                       progress: Progress | None = None) -> FlakeBTF:
    """The exact difference BTF of a virtual paint: flake texture minus its spatial mean.

    The patch is ``side`` texels of ``texel_m`` metres (0.1 mm: a 12.8 mm patch, about the
    paper's) at the centre of the dome. A perfect fit of f_hom leaves exactly this
    difference (the homogeneous part cancels). ``processes`` > 1 renders views in parallel.
    """
    if paint.flakes is None:
        raise ValueError(f"paint {paint.name!r} has no flakes: its difference BTF is zero")
    size_m = (side * texel_m, side * texel_m)
    patch = Patch((0, 0), side, size_m, (side, side))
    texture = paint.texture((side, side), seed, size_m=size_m)
    points = patch.points_m()
    writer = FlakeBTFWriter(out, patch=patch, camera_ids=geometry.camera_ids, cameras_m=geometry.cameras_m,
                            light_ids=geometry.light_ids, lights_m=geometry.lights_m,
                            metadata={"source": "virtual paint", "paint": paint.name, "seed": seed})
    # Batches of lights keep the flake kernel (lights, side, side, flakes) near 50 MB.
    slots = texture.slopes.shape[2]
    light_batch = max(1, int(50e6 / (4 * side * side * slots)))
    jobs = ((texture, geometry.lights_m, camera, points, light_batch) for camera in geometry.cameras_m)
    views = len(geometry.camera_ids)
    if processes > 1:
        with ProcessPoolExecutor(processes) as pool:
            for c, block in enumerate(pool.map(_virtual_view, jobs)):
                writer.write_view(c, block)
                if progress is not None:
                    progress(c + 1, views)
    else:
        for c, job in enumerate(jobs):
            writer.write_view(c, _virtual_view(job))
            if progress is not None:
                progress(c + 1, views)
    return writer.close()
