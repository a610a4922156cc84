"""Radiometric calibration against the simulator's truth, and the API's contracts.

One small simulated exposure series (6 cameras at 96 x 72) per module. The truth:
DN = 4095 s^gamma per camera and channel, so the inverse is (DN / 4095)^(1 / gamma),
compared after normalising it at the curve's saturation level as the curve is.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from carpaint.radiometric import (
    RESPONSE_METHODS,
    ResponseCurve,
    calibrate_responses,
    fit_response,
    load_responses,
    save_responses,
)
from carpaint.raw_capture import RawCapture
from rig_driver.sim.session import simulate_session

WELL_EXPOSED_DN = np.arange(40, 4001)
# Max relative error of the normalised inverse over 40..4000 DN, every camera and channel.
# parametric: the brief's 1% (measured 0.35-0.4% over 6 sessions of this size).
# debevec: measured 3.4-4.6% (8-bit quantisation: DN 40 is level 2, 32-47 DN; smoothing).
# robertson: measured 7-8.3%, worst at low DN where the background's plateau crowds the
# levels it falls in (errors in variables, see the module docstring).
MAX_RELATIVE_ERROR = {"parametric": 0.01, "debevec": 0.06, "robertson": 0.12}
TRUE_DARK_NOISE_DN = 1.6  # 1.5 DN read noise with 3 e- of a 20000 e- well through the response


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("exposure-series")
    truth = simulate_session(root, cameras=6, frame_size=(96, 72), lights=range(1), poses=1,
                             skip=lambda step: step.kind != "exposure-series")
    capture = RawCapture(root / "exposure-series").require("exposure-series")
    return capture, {c["id"]: np.array(c["response_gamma"]) for c in truth["cameras"]}


@pytest.fixture(scope="module")
def curves(session):
    capture, _ = session
    return {method: calibrate_responses(capture, method=method) for method in RESPONSE_METHODS}


def true_inverse(gamma: np.ndarray, saturation_dn: int) -> np.ndarray:
    inverse = (np.arange(4096) / 4095.0)[None, :] ** (1.0 / gamma[:, None])
    return inverse / inverse[:, saturation_dn : saturation_dn + 1]


def synthetic_series(gamma=(0.9, 1.0, 1.1), *, exposures=4, seed=0):
    """A noisy ramp of radiances at doubling exposures, developed like the simulator."""
    rng = np.random.default_rng(seed)
    radiance = np.geomspace(2e-4, 1.5, 64 * 64).reshape(64, 64, 1) * np.ones(3)
    exposure_s = 0.001 * 2.0 ** np.arange(exposures)
    images = []
    for t in exposure_s:
        signal = np.clip(radiance * t / exposure_s[-1] * 4, 0, 1)
        dn = 4095 * signal ** np.asarray(gamma) + rng.normal(0, 1.5, signal.shape)
        images.append(np.clip(np.round(dn), 0, 4095).astype(np.uint16))
    return images, exposure_s


# ------------------------------------------------------------------ accuracy


@pytest.mark.parametrize("method", RESPONSE_METHODS)
def test_recovers_the_simulators_response(curves, session, method):
    _, gammas = session
    errors = []
    for camera, curve in curves[method].items():
        truth = true_inverse(gammas[camera], curve.saturation_dn)
        errors.append(curve.inverse[:, WELL_EXPOSED_DN] / truth[:, WELL_EXPOSED_DN] - 1)
    worst = float(np.abs(errors).max())
    assert worst < MAX_RELATIVE_ERROR[method], f"{method}: max relative error {worst:.4f}"


def test_parametric_recovers_a_synthetic_gamma_curve():
    images, exposure_s = synthetic_series((0.87, 1.0, 1.13))
    curve = fit_response(images, exposure_s, camera="synthetic")
    truth = true_inverse(np.array([0.87, 1.0, 1.13]), curve.saturation_dn)
    np.testing.assert_allclose(curve.inverse[:, WELL_EXPOSED_DN], truth[:, WELL_EXPOSED_DN], rtol=0.01)


@pytest.mark.parametrize("method", RESPONSE_METHODS)
def test_curve_invariants(curves, session, method):
    capture, _ = session
    assert list(curves[method]) == list(capture.cameras)
    for camera, curve in curves[method].items():
        assert curve.camera == camera and curve.method == method
        assert curve.inverse.shape == (3, 4096) and curve.inverse.dtype == np.float64
        assert (curve.inverse[:, 0] >= 0).all()
        assert (np.diff(curve.inverse, axis=1) >= 0).all()
        np.testing.assert_array_equal(curve.inverse[:, curve.saturation_dn], 1.0)
        assert 4070 <= curve.saturation_dn <= 4090  # the sim clips at 4095; a margin of read noise below
        assert not curve.inverse.flags.writeable


def test_noise_estimate_is_near_the_true_dark_noise(curves):
    for curve in curves["parametric"].values():
        assert TRUE_DARK_NOISE_DN / 1.5 < curve.noise_dn < TRUE_DARK_NOISE_DN * 1.5, curve.noise_dn


def test_dynamic_range_is_plausible(curves):
    for curve in curves["parametric"].values():  # log2(4080 / ~5 DN) with gamma near 1
        assert 7 < curve.dynamic_range_stops() < 13


def test_fit_response_on_frames_matches_the_streamed_calibration(session, curves):
    capture, _ = session
    images = [capture.frames(step)[2] for step in capture.steps]
    exposure_s = [capture.exposure_us(step, 2) * 1e-6 for step in capture.steps]
    camera = capture.cameras[2]
    curve = fit_response(images, exposure_s, camera=camera)
    np.testing.assert_array_equal(curve.inverse, curves["parametric"][camera].inverse)
    order = [5, 0, 7, 2, 1, 6, 3, 4]  # any order of exposures gives the same curve
    shuffled = fit_response([images[i] for i in order], [exposure_s[i] for i in order], camera=camera)
    np.testing.assert_allclose(shuffled.inverse, curve.inverse, rtol=1e-12)


def test_calibration_reads_each_step_once_and_reports_progress(session):
    capture, _ = session
    reads, calls = [], []

    class Counting:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def frames(self, step):
            reads.append(step.key)
            return self.inner.frames(step)

    curves = calibrate_responses(Counting(capture), method="robertson",
                                 progress=lambda stage, done, total: calls.append((stage, done, total)))
    assert sorted(reads) == sorted(step.key for step in capture.steps)
    steps, cameras = len(capture.steps), len(capture.cameras)
    assert calls == [("read", n, steps) for n in range(1, steps + 1)] + [("fit", n, cameras)
                                                                          for n in range(1, cameras + 1)]
    assert len(curves) == cameras


# ------------------------------------------------------------------ linearize


def test_linearize_is_an_exact_table_lookup(curves):
    curve = next(iter(curves["debevec"].values()))
    rng = np.random.default_rng(3)
    dn = rng.integers(0, 4096, (4, 5, 3)).astype(np.uint16)
    linear = curve.linearize(dn)
    assert linear.shape == dn.shape and linear.dtype == np.float32
    for c in range(3):
        np.testing.assert_array_equal(linear[..., c], curve.inverse[c, dn[..., c]].astype(np.float32))
    assert curve.linearize(np.array([0, 0, 0], np.uint16)).shape == (3,)


def test_linearize_is_monotonic_and_one_at_saturation(curves):
    curve = next(iter(curves["parametric"].values()))
    ramp = np.repeat(np.arange(4096, dtype=np.uint16)[:, None], 3, axis=1)
    linear = curve.linearize(ramp)
    assert (np.diff(linear, axis=0) >= 0).all()
    np.testing.assert_array_equal(linear[curve.saturation_dn], 1.0)


@pytest.mark.parametrize("bad, message", [(np.zeros((2, 2), np.uint16), r"\(\.\.\., 3\)"),
                                          (np.zeros((2, 3)), "integer"),
                                          (np.full((1, 3), 4096, np.uint16), "0..4095")])
def test_linearize_rejects_bad_input(curves, bad, message):
    curve = next(iter(curves["parametric"].values()))
    with pytest.raises(ValueError, match=message):
        curve.linearize(bad)


# ------------------------------------------------------------------ JSON


def test_json_round_trip(curves):
    curve = next(iter(curves["parametric"].values()))
    data = json.loads(json.dumps(curve.to_json()))
    back = ResponseCurve.from_json(data)
    assert (back.camera, back.method, back.saturation_dn) == (curve.camera, curve.method, curve.saturation_dn)
    assert back.noise_dn == pytest.approx(curve.noise_dn, abs=1e-4)
    np.testing.assert_allclose(back.inverse, curve.inverse, rtol=1e-5, atol=1e-12)
    assert back.to_json() == data  # rounding is idempotent


def test_save_and_load_responses(tmp_path, curves):
    path = tmp_path / "response.json"
    save_responses(path, curves["robertson"])
    document = json.loads(path.read_text())
    assert (document["format"], document["version"], document["method"]) == ("paintlab-response", 1, "robertson")
    loaded = load_responses(path)
    assert list(loaded) == list(curves["robertson"])
    for camera, curve in loaded.items():
        np.testing.assert_allclose(curve.inverse, curves["robertson"][camera].inverse, rtol=1e-5, atol=1e-12)


@pytest.mark.parametrize("content, message", [("{not json", "invalid JSON"),
                                              ('{"format": "other", "version": 1}', "not a paintlab-response"),
                                              ('{"format": "paintlab-response", "version": 9}', "version 9"),
                                              ('{"format": "paintlab-response", "version": 1, "cameras": '
                                               '{"c000": {"camera": "c000"}}}', "c000.*missing")])
def test_load_responses_names_the_file(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=message) as error:
        load_responses(path)
    assert str(path) in str(error.value)


def test_curve_validates_its_table():
    inverse = np.tile(np.linspace(0, 1, 4096), (3, 1))
    with pytest.raises(ValueError, match="non-decreasing"):
        ResponseCurve("c001", "parametric", inverse[:, ::-1], 4080, 1.5)
    with pytest.raises(ValueError, match=r"\(3, 4096\)"):
        ResponseCurve("c001", "parametric", inverse[:2], 4080, 1.5)


# ------------------------------------------------------------------ failures


def test_two_exposures_name_the_camera():
    images, exposure_s = synthetic_series(exposures=2)
    with pytest.raises(ValueError, match=r"^camera c012: a response curve needs at least 3 exposures, got 2$"):
        fit_response(images, exposure_s, camera="c012")


def test_all_saturated_frames_are_refused():
    images = [np.full((32, 32, 3), 4095, np.uint16)] * 4
    with pytest.raises(ValueError, match="camera c003: all frames are saturated"):
        fit_response(images, [0.001, 0.002, 0.004, 0.008], camera="c003")


@pytest.mark.parametrize("noise", [0.0, 1.5])
def test_all_dark_frames_are_refused(noise):
    rng = np.random.default_rng(0)
    images = [np.clip(np.round(rng.normal(0, noise, (48, 48, 3))), 0, 4095).astype(np.uint16) for _ in range(4)]
    with pytest.raises(ValueError, match="camera c004: all frames are dark"):
        fit_response(images, [0.001, 0.002, 0.004, 0.008], camera="c004")


def test_unknown_method_lists_the_valid_ones():
    images, exposure_s = synthetic_series()
    with pytest.raises(ValueError, match="camera c005: unknown response method 'mitsunaga'; "
                                         "valid: parametric, debevec, robertson"):
        fit_response(images, exposure_s, method="mitsunaga", camera="c005")


def test_repeated_exposures_are_refused():
    images, _ = synthetic_series()
    with pytest.raises(ValueError, match="camera c006: exposure times must be distinct"):
        fit_response(images, [0.001, 0.002, 0.002, 0.004], camera="c006")


@pytest.mark.parametrize("bad", [np.nan, -0.001, 0.0])
def test_bad_exposure_times_are_refused(bad):
    images, _ = synthetic_series()
    with pytest.raises(ValueError, match="camera c008: exposure times must be positive and finite"):
        fit_response(images, [0.001, 0.002, bad, 0.008], camera="c008")


def test_wrong_shapes_are_refused():
    images, exposure_s = synthetic_series()
    with pytest.raises(ValueError, match=r"camera c007: image 1 must be \(H, W, 3\)"):
        fit_response([images[0], images[1][..., 0], images[2]], exposure_s[:3], camera="c007")
    with pytest.raises(ValueError, match="camera c007: 4 images but 3 exposure times"):
        fit_response(images, exposure_s[:3], camera="c007")
