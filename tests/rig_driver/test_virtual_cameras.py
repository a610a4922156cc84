"""The virtual camera array renders what a calibration pipeline needs, and says its truth."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from carpaint.rig_layout import BOARD_LEDS_M
from rig_driver.registers import FlashQuantity
from rig_driver.sim.cameras import FLASH_ENERGY, STANDARDS_ALBEDO, VirtualCameraArray
from rig_driver.sim.controller import FireEvent


def event(*, light=0, fq=FlashQuantity.FQ2, iso=50, exposure_us=5000, flash=True, led_board=False):
    return FireEvent(1, light, fq, iso, exposure_us, flash, led_board, False, 0.0)


def project(cam, point):
    """Pixel (u, v) of a world point through the camera's true model (with distortion)."""
    p = cam.rotation @ (np.asarray(point) - cam.position_m)
    x, y = p[0] / p[2], p[1] / p[2]
    r2 = x * x + y * y
    d = 1 + cam.k1 * r2 + cam.k2 * r2 * r2
    return cam.fx * x * d + cam.cx, cam.fy * y * d + cam.cy


def test_led_board_shows_122_blobs_where_the_truth_projects_them():
    array = VirtualCameraArray(cameras=3, frame_size=(160, 120), paint="silver-metallic", noise=False)
    cam = array.cameras[0]  # near the zenith
    frame = array.render(0, event(flash=False, led_board=True, exposure_us=1000), 0.0).astype(float).mean(axis=-1)
    labels, count = ndimage.label(frame > 0.5 * frame.max())
    assert count == 122  # 11 x 11 and the orientation marker
    # Pixel (column i, row j) covers [i, i + 1) x [j, j + 1) in the projection's coordinates.
    centres = np.array(ndimage.center_of_mass(frame, labels, range(1, count + 1)))[:, ::-1] + 0.5
    truth = np.array([project(cam, (x, y, 0.0)) for x, y in BOARD_LEDS_M])
    nearest = np.min(np.linalg.norm(centres[:, None] - truth[None], axis=-1), axis=1)
    assert np.median(nearest) < 0.3  # pixels


def test_standards_are_ordered_and_the_loops_scale_with_flash_energy():
    array = VirtualCameraArray(cameras=3, frame_size=(160, 120), noise=False)
    cam = array.cameras[0]
    bright = array.render(0, event(fq=FlashQuantity.FQ0, iso=400), FLASH_ENERGY[0])
    dim = array.render(0, event(fq=FlashQuantity.FQ0, iso=50), FLASH_ENERGY[0])
    values, dims = [], []
    for n in range(4):
        u, v = project(cam, (-0.045 + 0.03 * n, -0.07, 0.0))
        values.append(bright[int(v), int(u)].astype(float).mean())
        dims.append(dim[int(v), int(u)].astype(float).mean())
    assert values == sorted(values) and values[0] < values[-1] / 10
    ratio = (values[-1] / dims[-1]) ** (1 / np.mean(cam.response_gamma))
    assert 5 < ratio < 12  # ISO 400 against ISO 50: 8x in light, through the response curve
    assert len(STANDARDS_ALBEDO) == 4 and min(STANDARDS_ALBEDO) == 0.023 and max(STANDARDS_ALBEDO) == 0.969


def test_frames_are_12_bit_noisy_and_saturate():
    array = VirtualCameraArray(cameras=5, frame_size=(48, 36))
    frames = [array.render(n, event(light=n), 1.0) for n in range(5)]
    assert all(f.dtype == np.uint16 and f.max() <= 4095 for f in frames)
    assert any((f == 4095).any() for f in frames)  # the gloss peak saturates at FQ2
    again = array.render(0, event(light=0), 1.0)
    assert not np.array_equal(again, frames[0])  # shot and read noise


def test_truth_has_every_camera_model():
    array = VirtualCameraArray(cameras=7, frame_size=(32, 24))
    truth = array.truth()
    assert len(truth["cameras"]) == 7
    nominal = array.geometry.cameras_m
    for entry, position in zip(truth["cameras"], nominal, strict=True):
        offset_mm = 1e3 * np.linalg.norm(np.array(entry["position_m"]) - position)
        assert 0 < offset_mm < 10  # perturbed by millimetres
        assert {"fx", "fy", "cx", "cy", "k1", "k2", "response_gamma", "rotation_world_to_camera"} <= set(entry)
    assert truth["paint"] == "silver-metallic" and len(truth["lights_m"]) == 7


def test_spooled_frames_of_a_repeated_light_match_a_fresh_render_at_any_flash_energy(tmp_path):
    """The spool path keeps each light's radiance at unit energy (a measurement's four loops repeat
    every light at another flash quantity); what it writes is what a fresh render gives, to 1 DN
    (float32 rounding), and a misfire (energy 0) stays dark."""
    array = VirtualCameraArray(cameras=5, frame_size=(48, 36), noise=False, spool=tmp_path)
    chunks = list(range(len(array._chunks)))
    none = {"missing": set(), "truncated": set()}
    for sequence, (fq, energy) in enumerate([(FlashQuantity.FQ2, 1.0), (FlashQuantity.FQ1, 1 / 32),
                                             (FlashQuantity.FQ0, 0.0)], start=1):
        fire = FireEvent(sequence, 2, fq, 50, 5000, True, False, False, 0.0, boot_id=0x1234)
        meta = array.spool_frames(fire, energy, chunks, none)
        assert sorted(meta) == sorted(array.camera_ids)
        fresh = array.render_all(fire, energy)
        for cam, expected in zip(array.cameras, fresh, strict=True):
            got = np.load(tmp_path / f"00001234-{sequence}" / f"{cam.id}.npy")
            assert got.shape == expected.shape and got.dtype == np.uint16
            assert np.abs(got.astype(int) - expected.astype(int)).max() <= 1
        if energy == 0.0:
            entry = tmp_path / f"00001234-{sequence}"
            assert max(int(np.load(entry / f"{c}.npy").max()) for c in array.camera_ids) == 0
    assert len(array._unit_radiance) == len(chunks)  # one light: rendered once per chunk
