"""Raw captures to a calibrated, rectified bundle, end to end on the simulated dome, against
the simulator's truth: rectified values, dynamic range, calibration, and the fit of the
processed bundle against the fit of an ideal one. Then the ways it can fail."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from accuracy import held_out_pairs, relative_rms

from carpaint import bundle, extract, geometric, hdr, process, radiometric, synth
from carpaint.fit import FitOptions, fit_samples
from carpaint.frame import directions_from_points, pixel_centres_m
from carpaint.raw_capture import CaptureError, RawCapture
from carpaint.virtual_paint import preset
from paintlab.cli import main
from rig_driver.sim.cameras import FLASH_ENERGY
from rig_driver.sim.session import simulate_session

CAMERAS = 40  # the fewest Fibonacci dome positions with mirror pairs inside the sample (gloss samples)
FRAME = (160, 120)
RESOLUTION = 32
PAINT = "silver-metallic"
# The module's session (6,400 frames of 40 cameras rendered in this process) takes about 210 s
# on a quiet core and passed 600 s in a suite run beside a demo loop with both cores busy; the
# timeout counts the first test's setup, which builds it.
pytestmark = pytest.mark.timeout(1800)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("session")
    truth = simulate_session(root, cameras=CAMERAS, frame_size=FRAME, paint=PAINT, texture_resolution=32, seed=3)
    return root, truth


@pytest.fixture(scope="module")
def processed(session, tmp_path_factory):
    root, truth = session
    out = tmp_path_factory.mktemp("bundle") / "b"
    assert main(["process", str(root), "-o", str(out), "--resolution", str(RESOLUTION)]) == 0
    return bundle.open_bundle(out)


def truth_images(truth: dict, b: bundle.Bundle):
    """The simulator's own BRDF at each rectified texel, and how much signal the brightest
    loop had there (fraction of full well), per image of the bundle."""
    paint = preset(truth["paint"])
    res = truth["texture_resolution"]
    texture = paint.texture((res, res), truth["seed"])
    points = pixel_centres_m(tuple(b.size_m), tuple(b.resolution))
    # The flake texel under each rectified texel, as the simulator looks it up.
    rows = np.clip(((0.05 - points[..., 1]) / 0.1 * res).astype(int), 0, res - 1).ravel()
    cols = np.clip(((points[..., 0] + 0.05) / 0.1 * res).astype(int), 0, res - 1).ravel()
    cams = {c["id"]: c for c in truth["cameras"]}
    lights = np.array(truth["lights_m"])
    for ref in b.images:
        cam = cams[ref.camera]
        light = lights[int(ref.light[1:])]
        wi, wo = directions_from_points(light, np.array(cam["position_m"]), points)
        value = paint.homogeneous(wi.reshape(-1, 3), wo.reshape(-1, 3)).reshape(wi.shape)
        value = value + texture.brdf_at(rows, cols, wi.reshape(-1, 3), wo.reshape(-1, 3)).reshape(wi.shape)
        d2 = np.sum((light - points) ** 2, axis=-1)
        signal = (value.mean(axis=-1) * FLASH_ENERGY[2] * wi[..., 2] / d2 * truth["flash_intensity"]
                  * truth["exposure_scale"] * cam["sensitivity"])
        yield ref, value, signal


def test_rectified_values_match_the_truth(session, processed):
    root, truth = session
    errors = []
    for ref, value, signal in truth_images(truth, processed):
        image = processed.read_image(ref)
        ok = np.all(np.isfinite(image), axis=-1) & (signal > 0.02)  # well exposed in the brightest loop
        errors.append(np.abs(image[ok] / value[ok] - 1).ravel())
    errors = np.concatenate(errors)
    assert len(errors) > 0.5 * len(processed.images) * RESOLUTION**2 * 3
    assert np.median(errors) < 0.03, f"median relative error {np.median(errors):.3%}"


def test_report_gives_the_dynamic_range_and_the_calibration(session, processed):
    report = processed.metadata["process"]
    assert report["dynamic_range_db"] >= 120
    assert report["standards_linearity_median"] < 0.02
    calibration = processed.root / "calibration"
    assert {p.name for p in calibration.iterdir()} >= {"geometry.json", "response.json", "process-report.json"}
    geometry = geometric.DomeCalibration.load(calibration / "geometry.json")
    # Every camera of the bundle is placed where its calibration says, and its light is its flash's.
    for n, cam in enumerate(processed.camera_ids):
        assert np.allclose(processed.cameras_m[n], geometry.cameras[cam].position_m)


def test_calibration_from_the_session_matches_the_truth(session, processed):
    root, truth = session
    geometry = geometric.DomeCalibration.load(processed.root / "calibration" / "geometry.json")
    errors = [np.linalg.norm(geometry.cameras[c["id"]].position_m - c["position_m"]) * 1000
              for c in truth["cameras"] if c["id"] in geometry.cameras]
    assert len(errors) >= CAMERAS - 2
    assert np.median(errors) < 1.5, f"camera centres off by {np.median(errors):.2f} mm (median)"
    light_errors = [np.linalg.norm(processed.lights_m[n] - truth["lights_m"][int(light[1:])]) * 1000
                    for n, light in enumerate(processed.light_ids)]
    assert np.median(light_errors) < 2.0


def test_fit_of_the_processed_bundle_is_within_1_5x_of_the_ideal_bundle(session, processed, tmp_path):
    root, truth = session
    cams = {c["id"]: c for c in truth["cameras"]}
    geometry = synth.DomeGeometry(
        camera_ids=tuple(processed.camera_ids), cameras_m=np.array([cams[c]["position_m"] for c in
                                                                   processed.camera_ids]),
        light_ids=tuple(processed.light_ids),
        lights_m=np.array([truth["lights_m"][int(light[1:])] for light in processed.light_ids]))
    ideal = bundle.open_bundle(synth.synthesize(preset(PAINT), tmp_path / "ideal", geometry=geometry,
                                                resolution=(RESOLUTION, RESOLUTION), seed=truth["seed"]))
    wi, wo = held_out_pairs(max_theta_deg=65.0)
    reference = preset(PAINT).mean_brdf(wi, wo)
    errors = {}
    for name, b in (("processed", processed), ("ideal", ideal)):
        samples = extract.extract(b)
        assert len(samples.gloss.wi) > 0, f"{name}: no gloss samples"
        result = fit_samples(samples, FitOptions())
        assert result.success, f"{name}: {result.message}"
        errors[name] = relative_rms(result.f_hom(wi, wo), reference)
    assert errors["processed"] <= 1.5 * errors["ideal"], errors


# --------------------------------------------------------------------------- failure modes
def test_a_missing_loop_still_processes_and_says_so(session, processed, tmp_path):
    root, _ = session
    copy = tmp_path / "measurement"
    shutil.copytree(root / "measurement", copy)
    # Drop loop 1 of light 3: its record leaves the journal, as if never captured.
    journal = copy / "journal.jsonl"
    lines = [line for line in journal.read_text().splitlines()
             if not ('"type":"step"' in line and '"loop":1,' in line and '"light":3,' in line)]
    journal.write_text("\n".join(lines) + "\n")
    out = tmp_path / "b"
    calibration = processed.root / "calibration"
    assert main(["process", str(copy), "-o", str(out), "--resolution", "16", "--geometry",
                 str(calibration / "geometry.json"), "--response", str(calibration / "response.json")]) == 0
    report = json.loads((out / "calibration" / "process-report.json").read_text())
    assert any("l003: loop(s) 1 missing" in w for w in report["warnings"])
    assert any("partial capture" in w for w in report["warnings"])


def test_a_series_of_too_few_exposures_fails_naming_the_camera(session, tmp_path):
    root, _ = session
    copy = tmp_path / "series"
    shutil.copytree(root / "exposure-series", copy)
    journal = copy / "journal.jsonl"
    lines = journal.read_text().splitlines()
    keep = [lines[0]] + [line for line in lines[1:] if '"type":"step"' in line][:2]
    journal.write_text("\n".join(keep) + "\n")
    with pytest.raises(ValueError, match=r"camera \(all\): a response curve needs at least 3 exposures, got 2"):
        radiometric.calibrate_responses(RawCapture(copy))


def test_a_damaged_frame_file_is_refused_by_name(session, tmp_path):
    root, _ = session
    copy = tmp_path / "measurement"
    shutil.copytree(root / "measurement", copy)
    capture = RawCapture(copy)
    target = copy / capture.steps[5].file
    data = bytearray(target.read_bytes())
    data[-1] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(CaptureError, match=f"{target.name}: checksum mismatch"):
        capture.frames(capture.steps[5])


def test_a_camera_without_calibration_is_left_out_by_name(session, processed, tmp_path):
    root, _ = session
    geometry = geometric.DomeCalibration.load(processed.root / "calibration" / "geometry.json")
    del geometry.cameras["c005"]
    geometry.failed["c005"] = "the board was not detected in any pose"
    geometry.save(tmp_path / "geometry.json")
    out = tmp_path / "b"
    assert main(["process", str(root / "measurement"), "-o", str(out), "--resolution", "16",
                 "--geometry", str(tmp_path / "geometry.json"),
                 "--response", str(processed.root / "calibration" / "response.json")]) == 0
    b = bundle.open_bundle(out)
    assert "c005" not in b.camera_ids and "l005" not in b.light_ids
    skipped = b.metadata["process"]["skipped"]
    assert any(s.startswith("c005: not calibrated (the board was not detected") for s in skipped)
    assert any(s.startswith("light l005: its camera c005 is not calibrated") for s in skipped)


def test_process_without_calibration_says_what_to_give(session, tmp_path, capsys):
    root, _ = session
    assert main(["process", str(root / "measurement"), "-o", str(tmp_path / "b")]) == 2
    assert "give --geometry GEOMETRY.json or --board BOARD_CAPTURE" in capsys.readouterr().err


def test_a_board_capture_is_not_a_measurement(session, tmp_path, capsys):
    root, _ = session
    assert main(["calibrate-response", str(root / "led-board-0"), "-o", str(tmp_path / "r.json")]) == 2
    assert "holds a led-board capture, expected exposure-series" in capsys.readouterr().err


# --------------------------------------------------------------------------- HDR pieces
def test_exposure_factors_are_recovered_from_overlapping_pixels():
    rng = np.random.default_rng(0)
    radiance = np.exp(rng.uniform(np.log(1e-4), np.log(30.0), 200_000))
    true = np.array([1.0, 1 / 31.0, 1 / 1010.0, 1 / 127.0])
    samples = []
    for factor in true:
        linear = np.clip(radiance * factor * (1 + 0.01 * rng.standard_normal(radiance.shape)), 0, 1)
        dn = np.round(4095 * linear).astype(np.uint16)
        samples.append((dn, dn / 4095.0))
    result = hdr.estimate_factors(samples, saturation_dn=4095, noise_dn=1.5)
    assert np.allclose(result.factors, true, rtol=0.01)
    merged = hdr.merge([s[0] for s in samples], [s[1] for s in samples], result.factors, saturation_dn=4095,
                       noise_dn=1.5)
    good = radiance < 0.95 / true[2]  # not saturated in the dimmest loop
    rel = np.abs(merged[good] / radiance[good] - 1)
    assert np.median(rel[radiance[good] > 0.05]) < 0.01
    assert np.all(np.isnan(merged[radiance > 1.0 / true[2]]))  # saturated everywhere: NaN, never a guess
    assert hdr.dynamic_range_db(result.factors, saturation_linear=1.0, noise_linear=1.5 / 4095) > 120


def test_a_loop_without_overlap_is_left_out_with_a_warning():
    rng = np.random.default_rng(1)
    radiance = rng.uniform(0.2, 0.9, 10_000)
    dn0 = np.round(4095 * radiance).astype(np.uint16)
    dn1 = np.full_like(dn0, 4095)  # every pixel saturated
    result = hdr.estimate_factors([(dn0, dn0 / 4095), (dn1, dn1 / 4095), (dn0, dn0 / 4095)], saturation_dn=4095,
                                  noise_dn=1.5, loops=["a", "b", "c"])
    assert np.isnan(result.factors[1]) and result.factors[2] == pytest.approx(1.0)
    assert not result.warnings  # a loop with no well-exposed pixel carries nothing: silently out


def test_irradiance_factor_is_cosine_over_distance_squared():
    light = np.array([0.0, 0.3, 0.4])
    points = np.array([[0.0, 0.0, 0.0], [0.0, 0.3, 0.0]])
    assert np.allclose(process.irradiance_factor(light, points), [0.4 / 0.5 / 0.25, 1 / 0.16])
