"""The ``paintlab`` command line (paintlab.cli): synth -> fit -> eval end to end, and its errors.

Commands run in-process through ``paintlab.cli.main``; one subprocess call proves the
console script is installed. Errors must be one line on stderr and exit status 2,
never a traceback (DESIGN.md "Command line").

The end-to-end bundle has 40 cameras: on the default dome fewer than 38 cameras put no
reflection point well inside the sample (each camera's own flash sees it at the sample's
edge at best); a smaller bundle still fits, its gloss lobe from edge highlights or
near-specular samples, and says so (tested too).
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from accuracy import held_out_pairs

from carpaint.fit import FitResult
from carpaint.virtual_paint import PRESETS
from paintlab import cli

SMALL = ["--resolution", "16", "--no-flakes"]
HALF_STEP = 2.0**-24  # the spacing of half-precision floats below their normal range (6e-8)
TRUTH_TOLERANCE = 0.02  # relative RMS of f_hom against the truth for an in-family paint (0.5% seen)


def run_quietly(argv: list[str]) -> tuple[int, str, str]:
    """main(argv) with stdout and stderr captured (for module-scoped fixtures, where capsys is not available)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """synth (40 cameras, 16 x 16, solid-1-lobe without flakes) then fit: paths and outputs."""
    root = tmp_path_factory.mktemp("cli")
    bundle, fit = root / "bundle", root / "FIT.json"
    synth = run_quietly(["synth", "solid-1-lobe", "-o", str(bundle), "--cameras", "40", *SMALL])
    fitted = run_quietly(["fit", str(bundle), "-o", str(fit)])
    return {"root": root, "bundle": bundle, "fit": fit, "synth": synth, "fitted": fitted}


def assert_one_line_error(err: str, command: str, *fragments: str) -> str:
    line = err.strip()
    assert line, "nothing on stderr"
    assert "\n" not in line, f"more than one line on stderr:\n{err}"
    assert "Traceback" not in line
    assert line.startswith(f"paintlab {command}: error: "), line
    for fragment in fragments:
        assert fragment in line, line
    return line


def save_dirs(path: Path, dirs) -> Path:
    np.save(path, dirs)
    return path


def unit_dirs(count: int = 50, seed: int = 3) -> np.ndarray:
    wi, wo = held_out_pairs(count, seed=seed)
    return np.stack([wi, wo], axis=1)  # (N, 2, 3)


class TestEndToEnd:
    def test_synth_writes_the_bundle(self, pipeline):
        code, out, err = pipeline["synth"]
        assert code == 0
        assert (pipeline["bundle"] / "manifest.json").is_file()
        manifest = json.loads((pipeline["bundle"] / "manifest.json").read_text())
        assert len(manifest["images"]) == 40 * 40
        assert manifest["sample"]["resolution"] == [16, 16]
        assert manifest["metadata"]["paint"] == "solid-1-lobe" and manifest["metadata"]["flakes"] is False
        assert "40 cameras x 40 lights = 1600 images at 16x16" in out
        assert "synth: 1600/1600 (100%)" in err  # progress goes to stderr

    def test_fit_reports_lobes_and_the_truth(self, pipeline):
        code, out, _ = pipeline["fitted"]
        assert code == 0
        assert pipeline["fit"].is_file()
        result = FitResult.load(pipeline["fit"])
        assert result.success and result.lobe_count == 1
        lines = out.splitlines()
        assert lines[0].startswith("fit: OK")
        assert any(re.match(r"lobes: K = 1 \(held-out error K=1: ", line) for line in lines)
        (truth,) = [line for line in lines if line.startswith("against the virtual paint's truth (solid-1-lobe")]
        error = float(re.search(r"relative RMS error of f_hom ([0-9.]+)%", truth).group(1)) / 100
        assert error < TRUTH_TOLERANCE
        (gloss,) = [line for line in lines if line.startswith("gloss lobe m:")]
        assert f"true {PRESETS['solid-1-lobe'].base.gloss_lobe[1]:.4f}" in gloss
        assert lines[-1] == f"wrote {pipeline['fit']}"

    def test_eval_writes_f_hom(self, pipeline, tmp_path, capsys):
        dirs = unit_dirs(200)
        values_path = tmp_path / "VALUES.npy"
        code = cli.main(["eval", str(pipeline["fit"]), str(save_dirs(tmp_path / "DIRS.npy", dirs)), "-o",
                         str(values_path)])
        assert code == 0
        assert capsys.readouterr().out.strip() == f"wrote {values_path}: 200 RGB values in 1/sr"
        values = np.load(values_path)
        assert values.shape == (200, 3) and values.dtype == np.float64
        expected = FitResult.load(pipeline["fit"]).f_hom(dirs[:, 0], dirs[:, 1])
        np.testing.assert_allclose(values, expected, rtol=1e-12)

    def test_difference_writes_the_bundle_minus_the_fit(self, pipeline, tmp_path, capsys):
        from carpaint import bundle as bundle_io
        from carpaint.frame import directions_from_points, pixel_centres_m

        out = tmp_path / "difference"
        assert cli.main(["difference", str(pipeline["bundle"]), str(pipeline["fit"]), "-o", str(out)]) == 0
        line = capsys.readouterr().out.strip()
        source, written = bundle_io.open_bundle(pipeline["bundle"]), bundle_io.open_bundle(out)
        assert line.startswith(f"wrote {out}: {len(source.images)} images of the BTF minus f_hom, RMS ")
        assert written.metadata["quantity"] == "brdf minus f_hom" and len(written.images) == len(source.images)
        f_hom = FitResult.load(pipeline["fit"]).f_hom
        texels = pixel_centres_m(source.size_m, source.resolution)
        for ref in source.images[::97]:
            wi, wo = directions_from_points(*source.image_positions(ref), texels)
            expected = source.read_image(ref) - f_hom(wi, wo)
            # The written bundle is half precision: 1e-3 of the values it stores, 6e-8 below half's normal range.
            np.testing.assert_allclose(written.read_image(ref), expected,
                                       atol=2e-3 * np.abs(expected).max() + HALF_STEP)
        assert cli.main(["difference", str(pipeline["bundle"]), str(pipeline["fit"]), "-o", str(out)]) == 2
        assert_one_line_error(capsys.readouterr().err, "difference", "already holds a bundle", "--force")

    def test_a_sparse_dome_fits_and_says_where_its_gloss_came_from(self, tmp_path, capsys):
        bundle, fit = tmp_path / "bundle", tmp_path / "FIT.json"
        assert cli.main(["synth", "solid-1-lobe", "-o", str(bundle), "--cameras", "20", *SMALL]) == 0
        capsys.readouterr()
        assert cli.main(["fit", str(bundle), "-o", str(fit)]) == 0
        out = capsys.readouterr().out
        result = FitResult.load(fit)
        assert result.success and result.gloss_source != "highlights"
        assert f"gloss: from {result.gloss_source}" in out and f"confidence {result.confidence}" in out

    def test_a_refused_fit_is_written_and_cannot_be_evaluated(self, tmp_path, capsys):
        from carpaint import synth
        from carpaint.bundle import BundleWriter

        bundle, fit = tmp_path / "bundle", tmp_path / "FIT.json"
        dome = synth.dome(12)
        writer = BundleWriter(bundle, size_m=(0.1, 0.1), resolution=(8, 8), camera_ids=dome.camera_ids,
                              cameras_m=dome.cameras_m, light_ids=dome.light_ids, lights_m=dome.lights_m)
        for camera in dome.camera_ids:
            for light in dome.light_ids:
                writer.add(camera, light, np.zeros((8, 8, 3)))
        writer.close()
        assert cli.main(["fit", str(bundle), "-o", str(fit)]) == 1
        out = capsys.readouterr().out
        assert out.startswith("fit: FAILED (black)")
        assert not FitResult.load(fit).success  # still written: the record of the failure
        # ...and evaluating a failed fit is a clear error.
        code = cli.main(["eval", str(fit), str(save_dirs(tmp_path / "d.npy", unit_dirs(5))), "-o",
                         str(tmp_path / "v.npy")])
        assert code == 2
        assert_one_line_error(capsys.readouterr().err, "eval", "this fit failed")
        assert not (tmp_path / "v.npy").exists()


class TestErrors:
    def test_fit_on_a_missing_directory(self, tmp_path, capsys):
        code = cli.main(["fit", str(tmp_path / "nowhere"), "-o", str(tmp_path / "FIT.json")])
        assert code == 2
        assert_one_line_error(capsys.readouterr().err, "fit", str(tmp_path / "nowhere"), "manifest.json is missing")
        assert not (tmp_path / "FIT.json").exists()

    @pytest.mark.parametrize("breakage", ["invalid-json", "wrong-version", "unknown-camera"])
    def test_fit_on_a_broken_manifest(self, tmp_path, capsys, breakage):
        bundle = tmp_path / "bundle"
        assert cli.main(["synth", "solid-1-lobe", "-o", str(bundle), "--cameras", "2", "--resolution", "4"]) == 0
        manifest_path = bundle / "manifest.json"
        manifest = json.loads(manifest_path.read_text())
        if breakage == "invalid-json":
            manifest_path.write_text(manifest_path.read_text()[:-10])
            field = "invalid JSON"
        elif breakage == "wrong-version":
            manifest["version"] = 2
            manifest_path.write_text(json.dumps(manifest))
            field = "'version'"
        else:
            manifest["images"][1]["camera"] = "c999"
            manifest_path.write_text(json.dumps(manifest))
            field = "'images[1].camera'"
        capsys.readouterr()
        code = cli.main(["fit", str(bundle), "-o", str(tmp_path / "FIT.json")])
        assert code == 2
        assert_one_line_error(capsys.readouterr().err, "fit", "manifest.json", field)
        assert not (tmp_path / "FIT.json").exists()

    @pytest.mark.parametrize(
        ("dirs", "fragment"),
        [
            (np.zeros((5, 3)), "expected a float array of shape (N, 2, 3)"),
            (np.zeros((5, 3, 3)), "expected a float array of shape (N, 2, 3)"),
            (np.zeros((2, 5, 2, 3)), "expected a float array of shape (N, 2, 3)"),
            (np.ones((5, 2, 3), dtype=np.int64), "expected a float array of shape (N, 2, 3), got int64"),
            (np.full((5, 2, 3), np.nan), "NaN or inf"),
            (2 * unit_dirs(5), "must be unit vectors"),
            (unit_dirs(5) * [[[1.0], [0.9]]], "must be unit vectors"),
        ],
        ids=["N3", "N33", "4d", "int", "nan", "norm-2", "wo-norm-0.9"],
    )
    def test_eval_refuses_bad_directions(self, pipeline, tmp_path, capsys, dirs, fragment):
        path = save_dirs(tmp_path / "DIRS.npy", dirs)
        code = cli.main(["eval", str(pipeline["fit"]), str(path), "-o", str(tmp_path / "VALUES.npy")])
        assert code == 2
        assert_one_line_error(capsys.readouterr().err, "eval", str(path), fragment)
        assert not (tmp_path / "VALUES.npy").exists()

    def test_eval_refuses_a_file_that_is_not_npy(self, pipeline, tmp_path, capsys):
        path = tmp_path / "DIRS.npy"
        path.write_text("0 0 1 0 0 1\n")
        code = cli.main(["eval", str(pipeline["fit"]), str(path), "-o", str(tmp_path / "VALUES.npy")])
        assert code == 2
        assert_one_line_error(capsys.readouterr().err, "eval", str(path), "cannot read directions")

    @pytest.mark.parametrize("which", ["bundle-manifest", "missing"])
    def test_eval_refuses_what_is_not_a_fit(self, pipeline, tmp_path, capsys, which):
        fit = pipeline["bundle"] / "manifest.json" if which == "bundle-manifest" else tmp_path / "nofit.json"
        dirs = save_dirs(tmp_path / "DIRS.npy", unit_dirs(5))
        code = cli.main(["eval", str(fit), str(dirs), "-o", str(tmp_path / "VALUES.npy")])
        assert code == 2
        fragment = "not a paintlab fit" if which == "bundle-manifest" else "cannot read fit"
        assert_one_line_error(capsys.readouterr().err, "eval", fragment)

    def test_eval_refuses_a_json_list(self, tmp_path, capsys):
        fit = tmp_path / "list.json"
        fit.write_text("[1, 2, 3]")
        dirs = save_dirs(tmp_path / "DIRS.npy", unit_dirs(5))
        code = cli.main(["eval", str(fit), str(dirs), "-o", str(tmp_path / "VALUES.npy")])
        assert code == 2
        assert_one_line_error(capsys.readouterr().err, "eval", str(fit))

    def test_synth_unknown_preset_lists_the_valid_ones(self, tmp_path, capsys):
        code = cli.main(["synth", "chrome", "-o", str(tmp_path / "b")])
        assert code == 2
        assert_one_line_error(capsys.readouterr().err, "synth", "'chrome'", *PRESETS)
        assert not (tmp_path / "b").exists()

    def test_synth_does_not_overwrite_a_bundle_without_force(self, tmp_path, capsys):
        bundle = tmp_path / "b"
        tiny = ["--cameras", "2", "--resolution", "4"]
        assert cli.main(["synth", "solid-1-lobe", "-o", str(bundle), *tiny]) == 0
        before = (bundle / "manifest.json").read_text()
        capsys.readouterr()
        assert cli.main(["synth", "solid-3-lobe", "-o", str(bundle), *tiny]) == 2
        assert_one_line_error(capsys.readouterr().err, "synth", str(bundle), "--force")
        assert (bundle / "manifest.json").read_text() == before
        assert cli.main(["synth", "solid-3-lobe", "-o", str(bundle), *tiny, "--force"]) == 0
        assert json.loads((bundle / "manifest.json").read_text())["metadata"]["paint"] == "solid-3-lobe"

    def test_no_command_prints_help(self, capsys):
        assert cli.main([]) == 2
        out = capsys.readouterr().out
        assert out.startswith("usage: paintlab")
        for command in ("synth", "fit", "eval"):
            assert command in out

    def test_usage_errors_exit_2(self, capsys):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["fit", "somewhere"])  # -o is required
        assert exit_info.value.code == 2
        assert "-o/--output" in capsys.readouterr().err


def test_console_script_is_installed():
    script = Path(sys.executable).with_name("paintlab")
    done = subprocess.run([str(script), "--help"], capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: paintlab")
    for command in ("synth", "fit", "eval"):
        assert command in done.stdout
