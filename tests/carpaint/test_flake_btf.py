"""The flake BTF store: the difference of a bundle against the virtual paint's truth, the store's checks."""

from __future__ import annotations

import numpy as np
import OpenEXR
import pytest

from carpaint import flake_btf, synth
from carpaint.frame import directions_from_points
from carpaint.virtual_paint import preset


@pytest.fixture(scope="module")
def small_btf(tmp_path_factory):
    path = tmp_path_factory.mktemp("flake") / "btf.zarr"
    return flake_btf.virtual_difference(preset("silver-metallic"), path, geometry=synth.dome(7), side=12, seed=3)


def test_virtual_difference_is_the_texture_minus_its_mean(small_btf):
    paint = preset("silver-metallic")
    patch = small_btf.patch
    texture = paint.texture((12, 12), 3, size_m=patch.size_m)
    geometry = synth.dome(7)
    for v in (0, 4):
        view = small_btf.read_view(v)
        for light in (0, 6):
            wi, wo = directions_from_points(geometry.lights_m[light], geometry.cameras_m[v], patch.points_m())
            truth = texture.brdf(wi, wo) - paint.flakes.mean_brdf(wi, wo)  # the float64 reference sum
            np.testing.assert_allclose(view[light], truth, rtol=2e-3, atol=2e-3 * np.abs(truth).max())


def test_difference_from_a_bundle_against_the_truth(make_bundle, tmp_path):
    paint = preset("silver-metallic")
    bundle = make_bundle("silver-metallic", cameras=6, resolution=24)
    # With the true mean BRDF as f_hom the difference is exactly the flakes' deviation.
    btf = flake_btf.difference_from_bundle(bundle, paint.mean_brdf, tmp_path / "d.zarr", side=10, origin=(3, 5))
    assert btf.shape == (6, 6, 10, 10, 3)
    texture = paint.texture(bundle.resolution, 1, size_m=bundle.size_m)
    points = btf.patch.points_m()
    np.testing.assert_allclose(points, synth.pixel_centres_m(bundle.size_m, bundle.resolution)[5:15, 3:13])
    for ref in bundle.images[::5]:
        light_m, camera_m = bundle.image_positions(ref)
        wi, wo = directions_from_points(light_m, camera_m, points)
        full = texture.brdf(*directions_from_points(light_m, camera_m,
                                                    synth.pixel_centres_m(bundle.size_m, bundle.resolution)))
        truth = full[5:15, 3:13] + paint.homogeneous(wi, wo) - paint.mean_brdf(wi, wo)
        got = btf.read_view(ref.camera_index)[ref.light_index]
        # The bundle's EXR is half precision: 1e-3 of the BRDF's value.
        scale = np.abs(paint.mean_brdf(wi, wo)).max() + np.abs(full).max()
        np.testing.assert_allclose(got, truth, atol=2e-3 * scale)


def test_store_attributes_and_directions(small_btf):
    again = flake_btf.open_flake_btf(small_btf.path)
    assert again.camera_ids == small_btf.camera_ids and again.light_ids[0] == "l000"
    np.testing.assert_allclose(np.linalg.norm(again.view_dirs, axis=-1), 1.0)
    assert (again.light_dirs[:, 2] > 0).all()
    assert again.metadata["paint"] == "silver-metallic"
    assert again.array.chunks == (1, 7, 12, 12, 3)  # one chunk per view


def test_export_exr_round_trips(small_btf, tmp_path):
    files = small_btf.export_exr(tmp_path, views=[2])
    assert len(files) == 7
    with OpenEXR.File(str(files[3]), separate_channels=True) as exr:
        red = exr.channels()["R"].pixels
    np.testing.assert_array_equal(red, small_btf.read_view(2)[3][..., 0])


def test_incomplete_or_foreign_stores_are_refused(tmp_path):
    writer = flake_btf.FlakeBTFWriter(tmp_path / "x.zarr", patch=flake_btf.Patch((0, 0), 4, (1e-3, 1e-3), (4, 4)),
                                      camera_ids=["c0", "c1"], cameras_m=[[0, 0, 1], [0.1, 0, 1]],
                                      light_ids=["l0"], lights_m=[[0, 0.1, 1]])
    writer.write_view(0, np.zeros((1, 4, 4, 3)))
    with pytest.raises(ValueError, match="incomplete"):
        flake_btf.open_flake_btf(tmp_path / "x.zarr")
    with pytest.raises(ValueError, match=r"views \[1\] were never written"):
        writer.close()
    with pytest.raises(ValueError, match="expected values of shape"):
        writer.write_view(1, np.zeros((1, 4, 5, 3)))
    with pytest.raises(ValueError, match="not a flake BTF store"):
        flake_btf.open_flake_btf(tmp_path / "missing.zarr")


def test_patch_bounds_are_checked():
    with pytest.raises(ValueError, match="outside"):
        flake_btf.Patch((10, 0), 8, (0.1, 0.1), (16, 16))
    with pytest.raises(ValueError, match="does not fit"):
        flake_btf.Patch.centred(20, size_m=(0.1, 0.1), resolution=(16, 16))
    patch = flake_btf.Patch.centred(8, size_m=(0.1, 0.1), resolution=(16, 16))
    assert patch.origin == (4, 4) and patch.texel_m == pytest.approx(0.1 / 16)
