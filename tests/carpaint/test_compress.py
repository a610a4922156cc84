"""Compression of the flake BTF: Eckart-Young errors, budgets met, layouts and methods, view groups."""

from __future__ import annotations

import numpy as np
import pytest

from carpaint import compress, flake_btf, synth
from carpaint.virtual_paint import preset


@pytest.fixture(scope="module")
def btf(tmp_path_factory):
    path = tmp_path_factory.mktemp("compress") / "btf.zarr"
    return flake_btf.virtual_difference(preset("green-blue-pearl"), path, geometry=synth.dome(12), side=10, seed=5)


@pytest.fixture(scope="module")
def dense(btf):
    return np.stack([btf.read_view(v) for v in range(btf.shape[0])]).astype(np.float64)


def _decoded(path) -> np.ndarray:
    model = compress.open_compressed(path)
    return np.stack([model.decode_view(v) for v in range(model.shape[0])])


def _rms(a, b) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


@pytest.mark.parametrize("layout_name", list(compress.LAYOUTS))
def test_fixed_components_reach_the_truncated_svd_error(btf, dense, tmp_path, layout_name):
    lay = compress.layout(layout_name)
    report = compress.compress(btf, tmp_path / "c.zarr", budget=compress.Budget(components=4),
                               layout_name=layout_name, group_size=1)
    # Eckart-Young: the best rank-4 approximation of each view, computed here independently.
    expected = 0.0
    for v in range(btf.shape[0]):
        s = np.linalg.svd(lay.to_matrix(dense[v]), compute_uv=False)
        expected += float(np.sum(s[4:] ** 2))
    expected = np.sqrt(expected / dense.size)
    assert report.rms == pytest.approx(expected, rel=1e-3)
    # Stored in half precision: the measured error is the same within float16 rounding.
    assert _rms(_decoded(tmp_path / "c.zarr"), dense) == pytest.approx(expected, rel=1e-2)
    assert (report.components == 4).all()


@pytest.mark.parametrize("method", list(compress.METHODS))
def test_methods_agree_at_equal_k(btf, dense, tmp_path, method):
    compress.compress(btf, tmp_path / "c.zarr", budget=compress.Budget(components=6), layout_name="light-rgb",
                      method=method, group_size=1)
    reference = compress.compress(btf, tmp_path / "r.zarr", budget=compress.Budget(components=6),
                                  layout_name="light-rgb", method="svd", group_size=1)
    assert _rms(_decoded(tmp_path / "c.zarr"), dense) == pytest.approx(reference.rms, rel=2e-2)


def test_full_rank_is_lossless_to_half_precision(btf, dense, tmp_path):
    compress.compress(btf, tmp_path / "c.zarr", budget=compress.Budget(rms=0.0), layout_name="texel-rgb",
                      group_size=1)
    assert _rms(_decoded(tmp_path / "c.zarr"), dense) < 1e-3 * np.sqrt(np.mean(dense**2))


def test_an_rms_budget_is_met_with_the_fewest_components(btf, dense, tmp_path):
    signal = float(np.sqrt(np.mean(dense**2)))
    reports = {}
    for fraction in (0.6, 0.3):
        report = compress.compress(btf, tmp_path / f"c{fraction}.zarr", budget=compress.Budget(rms=fraction * signal),
                                   layout_name="light-rgb", group_size=1)
        measured = _rms(_decoded(tmp_path / f"c{fraction}.zarr"), dense)
        assert measured <= fraction * signal * 1.01
        reports[fraction] = report
    assert reports[0.3].components.sum() > reports[0.6].components.sum()
    # Fewest: one component less anywhere breaks the budget.
    spectra = compress.spectra_of(btf, compress.layout("light-rgb"), compress.view_groups(btf.view_dirs, 1))
    k = reports[0.3].components
    discarded = sum(s.energy - s.sigma2[:kv].sum() for s, kv in zip(spectra, k, strict=True))
    smallest_kept = min(s.sigma2[kv - 1] for s, kv in zip(spectra, k, strict=True) if kv > 0)
    assert (discarded + smallest_kept) / dense.size > (0.3 * signal) ** 2


def test_a_relative_rms_budget_is_the_rms_budget_at_that_fraction_of_the_signal(btf, dense, tmp_path):
    signal = float(np.sqrt(np.mean(np.nan_to_num(dense) ** 2)))
    relative = compress.compress(btf, tmp_path / "r.zarr", budget=compress.Budget(relative_rms=0.3),
                                 layout_name="light-rgb", group_size=1)
    absolute = compress.compress(btf, tmp_path / "a.zarr", budget=compress.Budget(rms=0.3 * signal),
                                 layout_name="light-rgb", group_size=1)
    np.testing.assert_array_equal(relative.components, absolute.components)
    assert relative.relative_rms <= 0.3 and relative.budget == {"relative_rms": 0.3}
    with pytest.raises(ValueError, match="relative_rms must be finite"):
        compress.Budget(relative_rms=-0.1)


def test_glittery_views_get_more_components(tmp_path):
    """A view of rank 1 and a view of full rank: a budget gives the second far more components."""
    rng = np.random.default_rng(0)
    patch = flake_btf.Patch((0, 0), 6, (1e-3, 1e-3), (6, 6))
    writer = flake_btf.FlakeBTFWriter(tmp_path / "b.zarr", patch=patch, camera_ids=["c0", "c1"],
                                      cameras_m=[[0, 0, 1], [0.3, 0, 1]], light_ids=[f"l{i}" for i in range(20)],
                                      lights_m=[[0.01 * i, 0.1, 1] for i in range(20)])
    smooth = np.outer(rng.normal(size=20), rng.normal(size=108)).reshape(20, 6, 6, 3)
    writer.write_view(0, smooth)
    writer.write_view(1, 0.3 * rng.normal(size=(20, 6, 6, 3)))
    btf = writer.close()
    report = compress.compress(btf, tmp_path / "c.zarr", budget=compress.Budget(rms=0.05), group_size=1,
                               layout_name="texel-rgb")  # the smooth view is rank 1 in this layout
    assert report.components[0] == 1 and report.components[1] > 10


def test_a_size_budget_is_not_exceeded(btf, tmp_path):
    for layout_name in compress.LAYOUTS:
        for group_size in (1, 3):
            budget = compress.Budget(size_bytes=60_000)
            report = compress.compress(btf, tmp_path / "c.zarr", budget=budget, layout_name=layout_name,
                                       group_size=group_size)
            assert report.size_with_mip_bytes <= 60_000
            assert report.size_with_mip_bytes > 60_000 - 2 * compress.component_bytes(
                compress.layout(layout_name), 12, 100, 4, mip_factor=compress.MIP_FACTOR)


def test_view_groups_share_a_spatial_basis(btf, dense, tmp_path):
    report = compress.compress(btf, tmp_path / "g.zarr", budget=compress.Budget(size_bytes=60_000),
                               layout_name="light-rgb", group_size=3)
    model = compress.open_compressed(tmp_path / "g.zarr")
    assert sorted(np.concatenate(model.groups).tolist()) == list(range(12))
    assert len(model.groups) == 4 and len(model.spatial) == 4
    assert _rms(_decoded(tmp_path / "g.zarr"), dense) == pytest.approx(report.rms, rel=1e-2)
    image = model.decode_image(5, 2)
    np.testing.assert_allclose(image, model.decode_view(5)[2], atol=1e-6)


def test_rate_distortion_curve_matches_encodes(btf, tmp_path):
    lay = compress.layout("texel-rgb")
    groups = compress.view_groups(btf.view_dirs, 1)
    spectra = compress.spectra_of(btf, lay, groups)
    costs = np.full(len(groups), compress.component_bytes(lay, 12, 100, mip_factor=compress.MIP_FACTOR))
    values = int(np.prod(btf.shape))
    size, rms = compress.rate_distortion([s.sigma2 for s in spectra], costs=costs,
                                         energy=sum(s.energy for s in spectra), values=values)
    assert (np.diff(size) > 0).all() and (np.diff(rms) <= 1e-12).all()
    report = compress.compress(btf, tmp_path / "c.zarr", budget=compress.Budget(size_bytes=float(size[40])),
                               layout_name="texel-rgb", group_size=1)
    assert report.rms == pytest.approx(rms[40], rel=1e-6)


def test_bad_arguments_are_refused_with_the_valid_names(btf, tmp_path):
    with pytest.raises(ValueError, match="valid layouts: texel-rgb, light-rgb"):
        compress.compress(btf, tmp_path / "c.zarr", budget=compress.Budget(components=2), layout_name="rgb")
    with pytest.raises(ValueError, match="valid methods: svd, gram, rsvd"):
        compress.compress(btf, tmp_path / "c.zarr", budget=compress.Budget(components=2), method="qr")
    with pytest.raises(ValueError, match="exactly one"):
        compress.Budget(rms=0.1, components=3)
    with pytest.raises(ValueError, match="rms must be finite"):
        compress.Budget(rms=float("nan"))
    with pytest.raises(ValueError, match="not a compressed flake BTF"):
        compress.open_compressed(tmp_path / "nothing.zarr")
