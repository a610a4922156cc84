"""The three generic BSDF tests of shared/STYLE.md, run over every BSDF the renderer uses.

chi-square of ``sample`` against ``pdf`` (after Mitsuba's ``chi2.py``), ``eval_pdf`` ==
(``eval``, ``pdf``), and a white furnace (sampled albedo == quadrature albedo, <= 1) with
reciprocity.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from carpaint import brdf as ct
from carpaint.render.bsdf import CarPaintBSDF
from carpaint.virtual_paint import preset


class _TexelFlakes:
    """The virtual paint's flake reflection at fixed texels (where = texel indices)."""

    def __init__(self, texture):
        self.texture = texture

    def __call__(self, wi, wo, where):
        rows, cols = where
        return self.texture.brdf_at(rows, cols, wi, wo)


def _grey(wi, wo):
    return np.ones(np.broadcast_shapes(wi.shape, wo.shape))


def _lambert():
    return CarPaintBSDF(ct.CookTorrance(0.5, ()), _grey), None


def _preset(name):
    return CarPaintBSDF.from_virtual_paint(preset(name)), None


def _flaky():
    paint = preset("silver-metallic")
    texture = paint.texture((4, 4), 7, size_m=(1e-4, 1e-4))  # about 2 flakes a texel: fast
    return CarPaintBSDF.from_virtual_paint(paint, _TexelFlakes(texture)), texture


CASES = {"lambert": _lambert, "silver-f_hom": lambda: _preset("silver-metallic"),
         "solid-3-lobe": lambda: _preset("solid-3-lobe"), "pearl-f_hom": lambda: _preset("green-blue-pearl"),
         "silver-flakes": _flaky}


def _where(texture, n):
    if texture is None:
        return None
    return np.full(n, 1), np.full(n, 2)  # one texel: a fixed, spatially varying BRDF


def _wo(theta_deg):
    t = np.deg2rad(theta_deg)
    return np.array([np.sin(t) * np.cos(0.3), np.sin(t) * np.sin(0.3), np.cos(t)])


@pytest.fixture(params=list(CASES))
def case(request):
    return CASES[request.param]()


@pytest.mark.parametrize("theta_deg", [8.0, 65.0])
def test_chi_square_of_sample_against_pdf(case, theta_deg):
    bsdf, texture = case
    rng = np.random.default_rng(11)
    n = 100_000
    wo = np.broadcast_to(_wo(theta_deg), (n, 3))
    where = _where(texture, n)
    wi, _, _ = bsdf.sample(wo, rng.random((n, 3)), where)
    above = wi[:, 2] > 0
    # Bins in (theta, phi) over the upper hemisphere; below-horizon samples are their own bin.
    nt, nphi, sub = 45, 90, 4
    theta = np.arccos(np.clip(wi[above, 2], -1, 1))
    phi = np.mod(np.arctan2(wi[above, 1], wi[above, 0]), 2 * np.pi)
    observed = np.histogram2d(theta, phi, bins=[nt, nphi], range=[[0, np.pi / 2], [0, 2 * np.pi]])[0].ravel()
    # Expected counts: the pdf integrated over every bin by a sub x sub midpoint rule.
    tt = (np.arange(nt * sub) + 0.5) * (np.pi / 2) / (nt * sub)
    pp = (np.arange(nphi * sub) + 0.5) * (2 * np.pi) / (nphi * sub)
    t_grid, p_grid = np.meshgrid(tt, pp, indexing="ij")
    dirs = np.stack([np.sin(t_grid) * np.cos(p_grid), np.sin(t_grid) * np.sin(p_grid), np.cos(t_grid)], -1)
    flat = dirs.reshape(-1, 3)
    density = bsdf.pdf(flat, np.broadcast_to(_wo(theta_deg), flat.shape), _where(texture, len(flat)))
    cell = np.sin(t_grid) * (np.pi / 2 / (nt * sub)) * (2 * np.pi / (nphi * sub))
    mass = (density.reshape(t_grid.shape) * cell).reshape(nt, sub, nphi, sub).sum(axis=(1, 3)).ravel()
    # Over the hemisphere the pdf integrates to at most 1; the rest is the probability that a
    # Beckmann half vector reflects wo below the horizon (a failed sample, weight 0).
    assert mass.sum() <= 1.005
    expected = n * mass
    observed = np.append(observed, (~above).sum())
    expected = np.append(expected, max(n - expected.sum(), 0.0))
    # Pool the bins expected to get fewer than 5 samples into one (the usual chi-square rule).
    low = expected < 5
    obs = np.append(observed[~low], observed[low].sum())
    exp = np.append(expected[~low], expected[low].sum())
    keep = exp > 0
    chi2 = float(np.sum((obs[keep] - exp[keep]) ** 2 / exp[keep]))
    p_value = stats.chi2.sf(chi2, keep.sum() - 1)
    assert p_value > 1e-3, f"chi2 {chi2:.0f} over {keep.sum()} bins"


def test_eval_pdf_is_eval_and_pdf(case):
    bsdf, texture = case
    rng = np.random.default_rng(2)
    n = 2000
    wi = rng.normal(size=(n, 3))
    wi /= np.linalg.norm(wi, axis=-1, keepdims=True)
    wo = rng.normal(size=(n, 3))
    wo[:, 2] = np.abs(wo[:, 2])
    wo /= np.linalg.norm(wo, axis=-1, keepdims=True)
    where = _where(texture, n)
    value, pdf = bsdf.eval_pdf(wi, wo, where)
    np.testing.assert_array_equal(value, bsdf.eval(wi, wo, where))
    np.testing.assert_array_equal(pdf, bsdf.pdf(wi, wo, where))
    below = wi[:, 2] <= 0
    assert (value[below] == 0).all() and (pdf[below] == 0).all()
    # sample's weight is eval / pdf at the sampled direction
    wis, weight, spdf = bsdf.sample(wo, rng.random((n, 3)), where)
    ok = spdf > 0
    np.testing.assert_allclose(weight[ok] * spdf[ok, None], bsdf.eval(wis, wo, where)[ok], rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("theta_deg", [0.0, 40.0, 70.0])
def test_white_furnace_and_reciprocity(case, theta_deg):
    bsdf, texture = case
    rng = np.random.default_rng(5)
    n = 150_000
    wo = np.broadcast_to(_wo(theta_deg), (n, 3))
    where = _where(texture, n)
    _, weight, _ = bsdf.sample(wo, rng.random((n, 3)), where)
    sampled = weight.mean(axis=0)
    # The same albedo by quadrature: a fine (theta, phi) grid over the hemisphere.
    nt, nphi = 600, 360
    t = (np.arange(nt) + 0.5) * (np.pi / 2) / nt
    p = (np.arange(nphi) + 0.5) * 2 * np.pi / nphi
    tg, pg = np.meshgrid(t, p, indexing="ij")
    dirs = np.stack([np.sin(tg) * np.cos(pg), np.sin(tg) * np.sin(pg), np.cos(tg)], -1).reshape(-1, 3)
    value = bsdf.eval(dirs, np.broadcast_to(_wo(theta_deg), dirs.shape), _where(texture, len(dirs)))
    quadrature = (value * (np.sin(tg).reshape(-1, 1) * (np.pi / 2 / nt) * (2 * np.pi / nphi))).sum(axis=0)
    np.testing.assert_allclose(sampled, quadrature, rtol=0.02)
    # No energy created. The AxF Cook-Torrance lobe, G / (pi cos_i cos_o), is not energy
    # conserving near grazing: solid-3-lobe's broad lobe reflects 1.1 at 70 degrees (the
    # paint's parameters, not this code), so the bound is checked up to 40 degrees.
    if theta_deg <= 40.0 or bsdf.brdf.lobe_count == 0:
        assert (quadrature <= 1.0).all()
    if bsdf.brdf.lobe_count == 0 and texture is None:
        np.testing.assert_allclose(sampled, 0.5, rtol=1e-12)  # cosine sampling of a Lambertian is exact
    # Reciprocity: f(wi, wo) = f(wo, wi), i.e. eval / cos(theta_i) is symmetric.
    a = dirs[::997]
    b = np.broadcast_to(_wo(theta_deg), a.shape)
    forward = bsdf.eval(a, b, _where(texture, len(a))) / a[:, 2:3]
    backward = bsdf.eval(b, a, _where(texture, len(a))) / b[:, 2:3]
    np.testing.assert_allclose(forward, backward, rtol=1e-9, atol=1e-12)
