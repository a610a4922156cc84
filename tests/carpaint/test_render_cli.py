"""``paintlab compress`` and ``paintlab render`` end to end on small inputs, and their errors."""

from __future__ import annotations

import numpy as np
import pytest

from carpaint import flake_btf, synth
from carpaint.colour_table import HalfDiffTable
from carpaint.fit import FitResult
from carpaint.virtual_paint import preset
from paintlab import cli


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    flake_btf.virtual_difference(preset("silver-metallic"), root / "btf.zarr", geometry=synth.dome(8), side=16)
    paint = preset("silver-metallic")
    table = HalfDiffTable(np.linspace(0, np.pi / 2, 4), np.linspace(0, np.pi / 2, 3), np.ones((4, 3, 3)))
    FitResult(True, "ok", "test model", paint.base, paint.base.lobe_count, {}, table, {}, {}, {}, 0, "sr1",
              0).save(root / "fit.json")
    return root


def test_compress_then_render(files, capsys):
    assert cli.main(["compress", str(files / "btf.zarr"), "-o", str(files / "model.zarr"), "--size-mb", "0.05",
                     "--group-size", "2"]) == 0
    assert "MB with MIP levels" in capsys.readouterr().out
    assert cli.main(["render", str(files / "fit.json"), "--flakes", str(files / "model.zarr"), "-o",
                     str(files / "out.png"), "--size", "24", "--spp", "2", "--env", "overcast",
                     "--exr", str(files / "out.exr")]) == 0
    import cv2

    image = cv2.imread(str(files / "out.png"))
    assert image.shape == (24, 24, 3) and image.max() > 0
    assert (files / "out.exr").stat().st_size > 0


def test_bad_inputs_are_one_line_errors(files, capsys):
    assert cli.main(["compress", str(files / "btf.zarr"), "-o", str(files / "m.zarr"), "--rms", "0.1",
                     "--components", "3"]) == 2
    assert "exactly one budget" in capsys.readouterr().err
    assert cli.main(["compress", str(files / "nothing.zarr"), "-o", str(files / "m.zarr"), "--rms", "0.1"]) == 2
    assert "not a flake BTF store" in capsys.readouterr().err
    assert cli.main(["render", str(files / "missing.json"), "-o", str(files / "x.png")]) == 2
    assert "cannot read fit" in capsys.readouterr().err
