"""The renderer: environment maps, scenes, the MIS integrator, the flake term, against closed forms."""

from __future__ import annotations

import numpy as np
import pytest

from carpaint import brdf as ct
from carpaint import compress, flake_btf, synth
from carpaint.render import envmap, integrator
from carpaint.render.bsdf import CarPaintBSDF
from carpaint.render.flakes import CompressedFlakes, FlakeQuery
from carpaint.render.scene import Camera, Panel, Scene, Sphere, scene
from carpaint.virtual_paint import preset


def _grey(wi, wo):
    return np.ones(np.broadcast_shapes(wi.shape, wo.shape))


def _constant_env(value=1.0):
    return envmap.EnvironmentMap(np.full((9, 16, 3), value), "constant")


# ----------------------------------------------------------------------------- environment maps


@pytest.mark.parametrize("name", list(envmap.ENVIRONMENTS))
def test_environment_sampling_is_unbiased_and_consistent(name):
    env = envmap.environment(name)
    rng = np.random.default_rng(1)
    w, pdf, radiance = env.sample(rng.random((200_000, 2)))
    np.testing.assert_allclose(pdf, env.pdf(w), rtol=1e-9)
    np.testing.assert_allclose(radiance, env(w))
    np.testing.assert_allclose(np.linalg.norm(w, axis=-1), 1.0)
    # E[L cos / pdf] over the upper hemisphere is the irradiance (quadrature of the same function).
    y = np.where(w[:, 2] > 0, (radiance @ envmap.LUMINANCE) * w[:, 2] / pdf, 0.0)
    assert y.mean() == pytest.approx(env.irradiance_up(resolution=1024), abs=4 * y.std() / np.sqrt(y.size))


def test_environment_lookup_hits_its_nodes():
    env = envmap.environment("overcast")
    nodes = envmap.node_directions(*env.shape)
    np.testing.assert_allclose(env(nodes[5:-5]), env.radiance[5:-5], rtol=1e-9)


def test_the_sun_carries_most_of_the_sunny_irradiance():
    env = envmap.sunny_sky()
    sky = envmap.EnvironmentMap(np.minimum(env.radiance, 10.0), "sky only")
    assert env.irradiance_up() / sky.irradiance_up() == pytest.approx(9.0, rel=0.05)  # sun 8x the sky


def test_bad_environment_maps_are_refused():
    with pytest.raises(ValueError, match="must be finite and non-negative"):
        envmap.EnvironmentMap(np.full((4, 8, 3), -1.0))
    with pytest.raises(ValueError, match="is black"):
        envmap.EnvironmentMap(np.zeros((4, 8, 3))).sample(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="valid environments: sunny, overcast"):
        envmap.environment("studio")


# ----------------------------------------------------------------------------- scenes


def test_panel_hits_lie_on_the_surface_with_upward_normals():
    panel = Panel()
    cam = scene("panel").camera.with_resolution((40, 30))
    rows, cols = np.divmod(np.arange(40 * 30), 40)
    origin, direction = cam.rays(rows, cols, np.full((1200, 2), 0.5))
    hit = panel.intersect(origin, direction)
    assert hit.hit.mean() > 0.3
    p = hit.point[hit.hit]
    np.testing.assert_allclose(p[:, 2], panel.z0 - p[:, 0] ** 2 / (2 * panel.radius_x) - p[:, 1] ** 2
                               / (2 * panel.radius_y), atol=1e-9)
    assert (hit.normal[hit.hit][:, 2] > 0.8).all()
    np.testing.assert_allclose(np.sum(hit.normal * hit.tangent, -1)[hit.hit], 0.0, atol=1e-9)


def test_sphere_hits_and_frames():
    sphere = Sphere((0.0, 0.0, 0.0), 0.05)
    origin = np.array([[0.0, -1.0, 0.0], [0.0, -1.0, 0.2]])
    direction = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    hit = sphere.intersect(origin, direction)
    assert hit.hit.tolist() == [True, False]
    np.testing.assert_allclose(hit.point[0], [0.0, -0.05, 0.0], atol=1e-12)
    local = hit.to_local(-direction)
    np.testing.assert_allclose(local[0], [0.0, 0.0, 1.0], atol=1e-12)  # the camera along the normal
    np.testing.assert_allclose(hit.to_world(local), -direction, atol=1e-12)


# ----------------------------------------------------------------------------- the integrator


def test_white_furnace_scene():
    """A Lambertian sphere of albedo 0.8 in a uniform environment of radiance 1: every pixel 0.8."""
    bsdf = CarPaintBSDF(ct.CookTorrance(0.8, ()), _grey)
    sc = Scene("furnace", Camera((0.0, -0.3, 0.0), (0.0, 0.0, 0.0), fov_deg=12.0, resolution=(24, 24)),
               Sphere(radius=0.025))
    image = integrator.render(sc, bsdf, _constant_env(), spp=64, seed=3).image
    inside = np.zeros((24, 24), bool)
    inside[6:18, 6:18] = True  # well inside the silhouette
    np.testing.assert_allclose(image[inside].mean(), 0.8, rtol=3e-3)
    np.testing.assert_allclose(image[inside], 0.8, rtol=0.05)
    np.testing.assert_allclose(image[0, 0], 1.0)  # the background is the environment


def test_images_do_not_depend_on_the_process_count():
    bsdf = CarPaintBSDF.from_virtual_paint(preset("silver-metallic"))
    sc = scene("sphere").with_resolution((80, 80))  # two bands
    env = envmap.environment("sunny")
    one = integrator.render(sc, bsdf, env, spp=2, seed=9, processes=1).image
    two = integrator.render(sc, bsdf, env, spp=2, seed=9, processes=2).image
    np.testing.assert_array_equal(one, two)
    other = integrator.render(sc, bsdf, env, spp=2, seed=10, processes=1).image
    assert not np.array_equal(one, other)


# One technique alone has a heavy tail where the other one's feature dominates (BSDF samples
# rarely hit the sun; environment samples rarely fall in a 3-degree gloss lobe), so each is
# compared where its variance is finite.
@pytest.mark.parametrize(("paint", "env_name", "technique"), [
    ("lambert", "overcast", "bsdf"), ("lambert", "overcast", "env"), ("lambert", "sunny", "env"),
    ("dark-blue-metallic", "overcast", "bsdf"), ("solid-1-lobe", "sunny", "env")])
def test_each_technique_alone_converges_to_the_mis_image(paint, env_name, technique):
    if paint == "lambert":
        bsdf = CarPaintBSDF(ct.CookTorrance(0.8, ()), _grey)
    else:
        bsdf = CarPaintBSDF.from_virtual_paint(preset(paint))
    sc = scene("sphere").with_resolution((24, 24))
    env = envmap.environment(env_name)
    balance = integrator.render(sc, bsdf, env, spp=256, seed=4).image
    alone = integrator.render(sc, bsdf, env, spp=256, seed=5, mis=technique).image
    assert alone.mean() == pytest.approx(balance.mean(), rel=0.02)


def test_bad_render_arguments():
    bsdf = CarPaintBSDF(ct.CookTorrance(0.5, ()), _grey)
    with pytest.raises(ValueError, match="valid: balance, bsdf, env"):
        integrator.render(scene("sphere"), bsdf, _constant_env(), mis="power")
    with pytest.raises(ValueError, match="spp must be >= 1"):
        integrator.render(scene("sphere"), bsdf, _constant_env(), spp=0)
    with pytest.raises(ValueError, match="valid scenes"):
        scene("teapot")


# ----------------------------------------------------------------------------- the flake term


@pytest.fixture(scope="module")
def flake_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("flakes")
    btf = flake_btf.virtual_difference(preset("silver-metallic"), root / "b.zarr", geometry=synth.dome(30), side=16,
                                       seed=4)
    compress.compress(btf, root / "c.zarr", budget=compress.Budget(rms=0.0), layout_name="light-rgb")
    return btf, compress.open_compressed(root / "c.zarr")


def test_the_flake_term_reproduces_the_btf_at_measured_directions(flake_model):
    btf, model = flake_model
    term = CompressedFlakes(model, btf.view_dirs, btf.light_dirs, texel_m=btf.patch.texel_m, tile=16)
    rows, cols = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")  # one tile: an exact copy
    rows, cols = rows.ravel(), cols.ravel()
    src_row, src_col = term.tiling.source(rows, cols)
    errors, scale = [], []
    for v, light in [(3, 7), (10, 2), (0, 20)]:
        wi = np.broadcast_to(btf.light_dirs[light], (rows.size, 3))
        wo = np.broadcast_to(btf.view_dirs[v], (rows.size, 3))
        got = term(wi, wo, FlakeQuery(rows, cols, np.zeros(rows.size), np.zeros(rows.size)))
        truth = btf.read_view(v)[light][src_row, src_col]
        errors.append(np.sqrt(np.mean((got - truth) ** 2)))
        scale.append(np.sqrt(np.mean(truth**2)))
    # The direction table is a grid on the disc: a measured direction gets weight ~1, not exactly 1.
    assert max(e / s for e, s in zip(errors, scale, strict=True)) < 0.15


def test_beyond_the_average_level_the_flake_term_is_zero(flake_model):
    btf, model = flake_model
    term = CompressedFlakes(model, btf.view_dirs, btf.light_dirs, texel_m=btf.patch.texel_m, average_from_level=2)
    n = 50
    w = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    level = np.where(np.arange(n) < 25, 0.5, 2.5)
    value = term(w, w, FlakeQuery(np.arange(n), np.arange(n), level, np.full(n, 0.5)))
    assert (value[25:] == 0).all() and np.abs(value[:25]).max() > 0
