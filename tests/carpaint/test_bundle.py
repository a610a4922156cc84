"""Rectified BTF bundle, version 1: round trip, refusal of bad bundles, streaming reads."""

from __future__ import annotations

import json
import math
import tracemalloc
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from carpaint.bundle import BundleError, BundleWriter, open_bundle, write_exr

W, H = 8, 6
CAMERAS = ("c000", "c001", "c002")
LIGHTS = ("l000", "l001")


def _positions(count: int, y: float = 0.0) -> list[list[float]]:
    return [[0.1 * i, y, 0.6] for i in range(count)]


def _write_bundle(root: Path, *, cameras=CAMERAS, lights=LIGHTS, resolution=(W, H), seed: int = 0,
                  nan_pixels: bool = False) -> dict[tuple[str, str], np.ndarray]:
    """A valid bundle of random positive images; returns the images written, by (camera, light)."""
    rng = np.random.default_rng(seed)
    writer = BundleWriter(root, size_m=(0.1, 0.08), resolution=resolution,
                          camera_ids=cameras, cameras_m=_positions(len(cameras)),
                          light_ids=lights, lights_m=_positions(len(lights), y=0.05),
                          metadata={"paint": "test"})
    images = {}
    for camera in cameras:
        for light in lights:
            rgb = rng.uniform(0.01, 5.0, size=(resolution[1], resolution[0], 3)).astype(np.float32)
            if nan_pixels:
                rgb[1, 2, :] = np.nan
                rgb[3, 0, 1] = np.nan
            writer.add(camera, light, rgb)
            images[camera, light] = rgb
    writer.close()
    return images


@pytest.fixture
def valid_bundle(tmp_path) -> Path:
    root = tmp_path / "bundle"
    _write_bundle(root)
    return root


def _edit_manifest(root: Path, edit) -> None:
    path = root / "manifest.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _refused(root: Path, *parts: str, **kwargs) -> str:
    """open_bundle(root) raises BundleError whose message contains every one of ``parts``."""
    with pytest.raises(BundleError) as info:
        open_bundle(root, **kwargs)
    message = str(info.value)
    for part in parts:
        assert part in message, f"{part!r} not in {message!r}"
    assert "\n" not in message
    return message


# -- round trip ---------------------------------------------------------------------------------------------


def test_round_trip(tmp_path):
    root = tmp_path / "bundle"
    written = _write_bundle(root, nan_pixels=True)
    bundle = open_bundle(root)

    assert bundle.root == root
    assert bundle.camera_ids == CAMERAS
    assert bundle.light_ids == LIGHTS
    assert bundle.resolution == (W, H)
    assert bundle.size_m == pytest.approx((0.1, 0.08))
    assert bundle.metadata == {"paint": "test"}
    np.testing.assert_allclose(bundle.cameras_m, _positions(3))
    np.testing.assert_allclose(bundle.lights_m, _positions(2, y=0.05))
    assert bundle.cameras_m.shape == (3, 3) and bundle.lights_m.shape == (2, 3)

    assert [(r.camera, r.light) for r in bundle.images] == [(c, lt) for c in CAMERAS for lt in LIGHTS]
    for ref in bundle.images:
        assert ref.file == f"images/{ref.camera}_{ref.light}.exr"
        assert bundle.camera_ids[ref.camera_index] == ref.camera
        assert bundle.light_ids[ref.light_index] == ref.light
        light_m, camera_m = bundle.image_positions(ref)
        np.testing.assert_array_equal(light_m, bundle.lights_m[ref.light_index])
        np.testing.assert_array_equal(camera_m, bundle.cameras_m[ref.camera_index])

    seen = []
    for ref, rgb in bundle.iter_images():
        expected = written[ref.camera, ref.light]
        assert rgb.dtype == np.float32
        assert rgb.shape == (H, W, 3)
        # Stored as half: exactly the float16 rounding of what was written, within its precision.
        np.testing.assert_array_equal(rgb, expected.astype(np.float16).astype(np.float32))
        np.testing.assert_allclose(rgb, expected, rtol=1e-3)
        assert np.isnan(rgb[1, 2]).all() and np.isnan(rgb[3, 0, 1])
        assert np.isnan(rgb).sum() == 4
        np.testing.assert_array_equal(bundle.read_image(ref), rgb, strict=True)
        seen.append((ref.camera, ref.light))
    assert seen == [(r.camera, r.light) for r in bundle.images]


def test_float32_exr_is_read(valid_bundle):
    rgb = np.random.default_rng(5).uniform(0.1, 1.0, size=(H, W, 3)).astype(np.float32)
    write_exr(valid_bundle / "images/c001_l000.exr", rgb, half=False)
    bundle = open_bundle(valid_bundle)
    ref = next(r for r in bundle.images if (r.camera, r.light) == ("c001", "l000"))
    out = bundle.read_image(ref)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, rgb)


def test_writer_leaves_no_temporary_files(valid_bundle):
    names = sorted(p.relative_to(valid_bundle).as_posix() for p in valid_bundle.rglob("*") if p.is_file())
    assert names == sorted(["manifest.json"] + [f"images/{c}_{lt}.exr" for c in CAMERAS for lt in LIGHTS])


# -- bad manifests ------------------------------------------------------------------------------------------


def test_manifest_missing(valid_bundle):
    (valid_bundle / "manifest.json").unlink()
    message = _refused(valid_bundle, "manifest.json", "missing")
    assert str(valid_bundle) in message


def test_not_a_directory(tmp_path):
    _refused(tmp_path / "nowhere", "manifest.json", "missing")


@pytest.mark.parametrize("text", [
    pytest.param("{not json", id="syntax"),
    pytest.param("", id="empty"),
    pytest.param('{"format": "paintlab-btf-bundle",', id="truncated"),
])
def test_manifest_not_json(valid_bundle, text):
    (valid_bundle / "manifest.json").write_text(text)
    _refused(valid_bundle, "manifest.json", "invalid JSON")


def test_manifest_not_utf8(valid_bundle):
    (valid_bundle / "manifest.json").write_bytes(b"\xff\xfe{\x00}")
    _refused(valid_bundle, "manifest.json", "invalid JSON")


def test_manifest_not_an_object(valid_bundle):
    (valid_bundle / "manifest.json").write_text("[1, 2, 3]")
    _refused(valid_bundle, "manifest.json", "top level")


def _set(*path_and_value):
    """An edit that sets data[k0][k1]...[kn] = value (a missing last key with value DELETE removes it)."""
    *keys, value = path_and_value

    def edit(data):
        target = data
        for key in keys[:-1]:
            target = target[key]
        if value is DELETE:
            del target[keys[-1]]
        else:
            target[keys[-1]] = value

    return edit


DELETE = object()


def _duplicate_image(data):
    data["images"].append(dict(data["images"][0]))


def _nonfinite(value):
    return [[0.0, 0.0, value]]


# (id, edit, field the message must name, further words it must contain)
MANIFEST_CASES = [
    ("format-wrong", _set("format", "paintlab-btf"), "format", []),
    ("format-missing", _set("format", DELETE), "format", []),
    ("version-2", _set("version", 2), "version", []),
    ("version-string", _set("version", "1"), "version", []),
    ("version-bool", _set("version", True), "version", []),
    ("version-missing", _set("version", DELETE), "version", []),
    ("quantity-wrong", _set("quantity", "radiance"), "quantity", []),
    ("colour-space-wrong", _set("colour_space", "srgb"), "colour_space", []),
    ("sample-missing", _set("sample", DELETE), "sample", []),
    ("sample-not-object", _set("sample", [0.1, 0.1]), "sample", []),
    ("size-missing", _set("sample", "size_m", DELETE), "sample.size_m", []),
    ("size-one-value", _set("sample", "size_m", [0.1]), "sample.size_m", []),
    ("size-three-values", _set("sample", "size_m", [0.1, 0.1, 0.1]), "sample.size_m", []),
    ("size-zero", _set("sample", "size_m", [0.1, 0]), "sample.size_m", []),
    ("size-negative", _set("sample", "size_m", [-0.1, 0.1]), "sample.size_m", []),
    ("size-string", _set("sample", "size_m", ["0.1", 0.1]), "sample.size_m", []),
    ("size-bool", _set("sample", "size_m", [True, 0.1]), "sample.size_m", []),
    ("size-nan", _set("sample", "size_m", [math.nan, 0.1]), "sample.size_m", []),
    ("size-inf", _set("sample", "size_m", [math.inf, 0.1]), "sample.size_m", []),
    ("size-scalar", _set("sample", "size_m", 0.1), "sample.size_m", []),
    ("resolution-missing", _set("sample", "resolution", DELETE), "sample.resolution", []),
    ("resolution-float", _set("sample", "resolution", [8.0, 6]), "sample.resolution", []),
    ("resolution-fraction", _set("sample", "resolution", [8, 6.5]), "sample.resolution", []),
    ("resolution-zero", _set("sample", "resolution", [0, 6]), "sample.resolution", []),
    ("resolution-negative", _set("sample", "resolution", [8, -6]), "sample.resolution", []),
    ("resolution-bool", _set("sample", "resolution", [True, 6]), "sample.resolution", []),
    ("resolution-string", _set("sample", "resolution", ["8", "6"]), "sample.resolution", []),
    ("resolution-one-value", _set("sample", "resolution", [8]), "sample.resolution", []),
    ("resolution-text", _set("sample", "resolution", "8x6"), "sample.resolution", []),
    ("cameras-empty", _set("cameras", []), "cameras", ["non-empty"]),
    ("cameras-missing", _set("cameras", DELETE), "cameras", []),
    ("cameras-not-list", _set("cameras", {"id": "c000"}), "cameras", []),
    ("lights-empty", _set("lights", []), "lights", ["non-empty"]),
    ("camera-id-number", _set("cameras", 1, "id", 7), "cameras[1].id", []),
    ("camera-id-null", _set("cameras", 1, "id", None), "cameras[1].id", []),
    ("camera-id-missing", _set("cameras", 1, "id", DELETE), "cameras[1].id", []),
    ("camera-not-object", _set("cameras", 1, "c001"), "cameras[1].id", []),
    ("light-id-number", _set("lights", 0, "id", 0), "lights[0].id", []),
    ("camera-id-duplicate", _set("cameras", 1, "id", "c000"), "cameras[1].id", ["duplicate", "c000"]),
    ("camera-id-duplicate-later", _set("cameras", 2, "id", "c001"), "cameras[2].id", ["duplicate", "c001"]),
    ("light-id-duplicate", _set("lights", 1, "id", "l000"), "lights[1].id", ["duplicate", "l000"]),
    ("camera-z-zero", _set("cameras", 1, "position_m", [0.1, 0.0, 0.0]), "cameras[1].position_m",
     ["sample plane"]),
    ("camera-z-negative", _set("cameras", 1, "position_m", [0.1, 0.0, -0.6]), "cameras[1].position_m",
     ["sample plane"]),
    ("light-z-negative", _set("lights", 1, "position_m", [0.1, 0.0, -0.01]), "lights[1].position_m",
     ["sample plane"]),
    ("camera-coordinate-text", _set("cameras", 1, "position_m", [0.1, "north", 0.6]), "cameras[1].position_m",
     ["non-numeric"]),
    ("camera-coordinate-numeric-string", _set("cameras", 1, "position_m", [0.1, "0.0", 0.6]),
     "cameras[1].position_m", ["non-numeric"]),
    ("camera-coordinate-null", _set("cameras", 1, "position_m", [0.1, None, 0.6]), "cameras[1].position_m",
     ["non-numeric"]),
    ("camera-coordinate-bool", _set("cameras", 1, "position_m", [0.1, 0.0, True]), "cameras[1].position_m",
     ["non-numeric"]),
    ("camera-coordinate-list", _set("cameras", 1, "position_m", [0.1, [0.0], 0.6]), "cameras[1].position_m",
     ["non-numeric"]),
    ("camera-coordinate-nan", _set("cameras", 1, "position_m", [0.1, math.nan, 0.6]), "cameras[1].position_m",
     ["non-finite"]),
    ("camera-coordinate-inf", _set("cameras", 1, "position_m", [0.1, 0.0, math.inf]), "cameras[1].position_m",
     ["non-finite"]),
    ("camera-position-two", _set("cameras", 1, "position_m", [0.1, 0.6]), "cameras[1].position_m", []),
    ("camera-position-four", _set("cameras", 1, "position_m", [0.1, 0.0, 0.6, 1.0]), "cameras[1].position_m",
     []),
    ("camera-position-missing", _set("cameras", 1, "position_m", DELETE), "cameras[1].position_m", []),
    ("camera-position-object", _set("cameras", 1, "position_m", {"x": 0.1, "y": 0, "z": 0.6}),
     "cameras[1].position_m", []),
    ("images-empty", _set("images", []), "images", ["non-empty"]),
    ("images-missing", _set("images", DELETE), "images", []),
    ("image-not-object", _set("images", 2, "images/c001_l000.exr"), "images[2]", []),
    ("image-camera-unknown", _set("images", 2, "camera", "c999"), "images[2].camera", ["unknown camera", "c999"]),
    ("image-camera-missing", _set("images", 2, "camera", DELETE), "images[2].camera", ["unknown camera"]),
    ("image-camera-list", _set("images", 2, "camera", ["c000"]), "images[2].camera", ["unknown camera"]),
    ("image-camera-object", _set("images", 2, "camera", {"id": "c000"}), "images[2].camera", ["unknown camera"]),
    ("image-light-unknown", _set("images", 3, "light", "l007"), "images[3].light", ["unknown light", "l007"]),
    ("image-light-list", _set("images", 3, "light", ["l000"]), "images[3].light", ["unknown light"]),
    ("image-duplicate", _duplicate_image, "images[6]", ["duplicate", "c000", "l000"]),
    ("file-absolute", _set("images", 1, "file", "/tmp/c000_l001.exr"), "images[1].file", ["relative"]),
    ("file-parent", _set("images", 1, "file", "../c000_l001.exr"), "images[1].file", ["relative"]),
    ("file-parent-inside", _set("images", 1, "file", "images/../../c000_l001.exr"), "images[1].file",
     ["relative"]),
    ("file-empty", _set("images", 1, "file", ""), "images[1].file", []),
    ("file-number", _set("images", 1, "file", 3), "images[1].file", []),
    ("file-missing", _set("images", 1, "file", DELETE), "images[1].file", []),
    ("metadata-not-object", _set("metadata", ["note"]), "metadata", []),
]


@pytest.mark.parametrize(("edit", "field", "words"), [pytest.param(e, f, w, id=i) for i, e, f, w in MANIFEST_CASES])
def test_bad_manifest_is_refused(valid_bundle, edit, field, words):
    _edit_manifest(valid_bundle, edit)
    message = _refused(valid_bundle, "manifest.json", f"'{field}'", *words)
    assert str(valid_bundle / "manifest.json") in message
    # The manifest is checked before any image, whether or not images are checked.
    _refused(valid_bundle, "manifest.json", f"'{field}'", *words, check_images=False)


def test_metadata_may_be_absent(valid_bundle):
    _edit_manifest(valid_bundle, _set("metadata", DELETE))
    assert open_bundle(valid_bundle).metadata == {}


# -- bad images ---------------------------------------------------------------------------------------------

BAD_FILE = "images/c001_l001.exr"


def _delete(path: Path) -> None:
    path.unlink()


def _garbage(path: Path) -> None:
    path.write_bytes(np.random.default_rng(3).bytes(512))


def _empty(path: Path) -> None:
    path.write_bytes(b"")


def _truncated(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:40])


def _directory(path: Path) -> None:
    path.unlink()
    path.mkdir()


def _exr(path: Path, channels: dict[str, np.ndarray]) -> None:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, channels).write(str(path))


def _luminance_only(path: Path) -> None:
    _exr(path, {"Y": np.ones((H, W), np.float16)})


def _no_blue(path: Path) -> None:
    _exr(path, {"R": np.ones((H, W), np.float16), "G": np.ones((H, W), np.float16)})


def _too_small(path: Path) -> None:
    write_exr(path, np.ones((4, 4, 3), np.float32))


def _transposed(path: Path) -> None:
    write_exr(path, np.ones((W, H, 3), np.float32))


def _one_row_more(path: Path) -> None:
    write_exr(path, np.ones((H + 1, W, 3), np.float32))


# (id, damage, words the message must contain besides the file's path)
IMAGE_CASES = [
    ("missing", _delete, ["missing image", "c001", "l001"]),
    ("directory", _directory, ["missing image"]),
    ("garbage", _garbage, ["unreadable EXR"]),
    ("empty", _empty, ["unreadable EXR"]),
    ("truncated", _truncated, ["unreadable EXR"]),
    ("channel-Y-only", _luminance_only, ["channels", "missing R, G, B", "has Y"]),
    ("channel-no-B", _no_blue, ["channels", "missing B"]),
    ("size-4x4", _too_small, ["size 4x4", f"sample.resolution {W}x{H}"]),
    ("size-transposed", _transposed, [f"size {H}x{W}", f"sample.resolution {W}x{H}"]),
    ("size-extra-row", _one_row_more, [f"size {W}x{H + 1}", "sample.resolution"]),
]


@pytest.mark.parametrize(("damage", "words"), [pytest.param(d, w, id=i) for i, d, w in IMAGE_CASES])
def test_bad_image_is_refused_on_open(valid_bundle, damage, words):
    damage(valid_bundle / BAD_FILE)
    message = _refused(valid_bundle, "c001_l001.exr", *words)
    assert str(valid_bundle / BAD_FILE) in message
    assert "manifest.json" not in message


# What read_image says when an image goes bad after the bundle was opened (or it was opened unchecked).
READ_CASES = [
    ("missing", _delete, "unreadable EXR"),
    ("garbage", _garbage, "unreadable EXR"),
    ("truncated", _truncated, "unreadable EXR"),
    ("channel-Y-only", _luminance_only, "channels"),
    ("channel-no-B", _no_blue, "channels"),
    ("size-4x4", _too_small, "size"),
    ("size-transposed", _transposed, "size"),
]


@pytest.mark.parametrize(("damage", "word"), [pytest.param(d, w, id=i) for i, d, w in READ_CASES])
def test_bad_image_is_refused_on_read(valid_bundle, damage, word):
    bundle = open_bundle(valid_bundle)
    damage(valid_bundle / BAD_FILE)
    ref = next(r for r in bundle.images if r.file == BAD_FILE)
    with pytest.raises(BundleError, match=word) as info:
        bundle.read_image(ref)
    assert str(valid_bundle / BAD_FILE) in str(info.value)
    with pytest.raises(BundleError, match=word) as info:
        for _ in bundle.iter_images():
            pass
    assert str(valid_bundle / BAD_FILE) in str(info.value)


def test_all_nan_image_is_refused_when_read(valid_bundle):
    write_exr(valid_bundle / BAD_FILE, np.full((H, W, 3), np.nan, np.float32))
    bundle = open_bundle(valid_bundle)  # the header is fine: only the pixels tell
    ref = next(r for r in bundle.images if r.file == BAD_FILE)
    with pytest.raises(BundleError, match="NaN") as info:
        bundle.read_image(ref)
    assert str(valid_bundle / BAD_FILE) in str(info.value)

    read = []
    with pytest.raises(BundleError, match="NaN") as info:
        for good, _ in bundle.iter_images():
            read.append(good.file)
    assert "c001_l001.exr" in str(info.value)
    # Images before the bad one stream out; the bad one stops the iteration.
    assert read == [r.file for r in bundle.images[: bundle.images.index(ref)]]


def test_image_with_some_valid_pixels_is_accepted(valid_bundle):
    rgb = np.full((H, W, 3), np.nan, np.float32)
    rgb[0, 0, 0] = 0.5
    write_exr(valid_bundle / BAD_FILE, rgb)
    bundle = open_bundle(valid_bundle)
    ref = next(r for r in bundle.images if r.file == BAD_FILE)
    out = bundle.read_image(ref)
    assert out[0, 0, 0] == 0.5 and np.isnan(out).sum() == H * W * 3 - 1


# -- crashed writes -----------------------------------------------------------------------------------------


def test_unclosed_writer_leaves_no_bundle(tmp_path):
    root = tmp_path / "partial"
    writer = BundleWriter(root, size_m=(0.1, 0.1), resolution=(W, H), camera_ids=CAMERAS,
                          cameras_m=_positions(3), light_ids=LIGHTS, lights_m=_positions(2))
    rgb = np.ones((H, W, 3), np.float32)
    writer.add("c000", "l000", rgb)
    writer.add("c000", "l001", rgb)
    # The writer is abandoned here, as if the process had crashed.
    assert (root / "images/c000_l000.exr").is_file()
    assert not (root / "manifest.json").exists()
    assert not list(root.glob("manifest*"))
    _refused(root, "manifest.json", "missing")

    writer.close()
    bundle = open_bundle(root)
    assert [(r.camera, r.light) for r in bundle.images] == [("c000", "l000"), ("c000", "l001")]


# -- streaming ----------------------------------------------------------------------------------------------

STREAM_SIDE = 64
STREAM_CAMERAS = tuple(f"c{i:03d}" for i in range(20))
STREAM_LIGHTS = tuple(f"l{i:03d}" for i in range(20))
IMAGE_BYTES = STREAM_SIDE * STREAM_SIDE * 3 * 4  # one image as float32


@pytest.fixture(scope="module")
def large_bundle(tmp_path_factory):
    root = tmp_path_factory.mktemp("stream") / "bundle"
    rng = np.random.default_rng(11)
    writer = BundleWriter(root, size_m=(0.1, 0.1), resolution=(STREAM_SIDE, STREAM_SIDE),
                          camera_ids=STREAM_CAMERAS, cameras_m=_positions(20),
                          light_ids=STREAM_LIGHTS, lights_m=_positions(20))
    rgb = rng.uniform(0.01, 1.0, size=(STREAM_SIDE, STREAM_SIDE, 3)).astype(np.float32)
    for n, (camera, light) in enumerate((c, lt) for c in STREAM_CAMERAS for lt in STREAM_LIGHTS):
        writer.add(camera, light, rgb * (1 + n % 7))
    writer.close()
    return open_bundle(root)


def _peak_while(run) -> int:
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        before, _ = tracemalloc.get_traced_memory()
        run()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak - before


def test_tracemalloc_sees_image_memory(large_bundle):
    """Calibration: holding images in memory does show in the traced peak, so the bound below means something."""
    held = []

    def hold():
        for _, rgb in large_bundle.iter_images():
            held.append(rgb)
            if len(held) == 50:
                break

    assert _peak_while(hold) >= 50 * IMAGE_BYTES


def test_iter_images_streams_in_bounded_memory(large_bundle):
    assert len(large_bundle.images) == 400
    total = len(large_bundle.images) * IMAGE_BYTES  # 19.7 MB as float32
    count, checksum = 0, 0.0

    def stream():
        nonlocal count, checksum
        for _ref, rgb in large_bundle.iter_images():
            assert rgb.shape == (STREAM_SIDE, STREAM_SIDE, 3)
            checksum += float(rgb[0, 0, 0])
            count += 1

    peak = _peak_while(stream)
    assert count == 400 and checksum > 0
    assert peak < 3_000_000, f"peak {peak / 1e6:.1f} MB while streaming {total / 1e6:.1f} MB of images"
    assert peak < total / 6


def test_reading_ahead_on_threads_gives_the_same_images_in_order(large_bundle):
    sequential = [(ref, rgb) for ref, rgb in large_bundle.iter_images()]
    threaded = list(large_bundle.iter_images(threads=2, ahead=16))
    assert [ref for ref, _ in threaded] == [ref for ref, _ in sequential]
    for (_, a), (_, b) in zip(threaded, sequential, strict=True):
        np.testing.assert_array_equal(a, b)


def test_reading_ahead_streams_in_bounded_memory_and_stops_early(large_bundle):
    def stream():
        for n, (_ref, _rgb) in enumerate(large_bundle.iter_images(threads=2, ahead=16)):
            if n == 200:
                break  # the pending reads are cancelled, nothing hangs

    peak = _peak_while(stream)
    assert peak < 40 * IMAGE_BYTES, f"peak {peak / 1e6:.1f} MB reading 16 ahead"
