"""Cross-check against Mitsuba 3: the same model (a Dr.Jit BSDF plugin) and scene converge to the same image.

Skipped, with the reason, where Mitsuba or its LLVM back end cannot be loaded
(``carpaint.render.mitsuba_check.load_mitsuba``).
"""

from __future__ import annotations

import numpy as np
import pytest

from carpaint.render import envmap, integrator
from carpaint.render import mitsuba_check as mc
from carpaint.render.bsdf import CarPaintBSDF
from carpaint.render.scene import scene
from carpaint.virtual_paint import preset

try:
    mc.load_mitsuba()
    REASON = ""
except mc.MitsubaUnavailable as error:
    REASON = str(error)

pytestmark = pytest.mark.skipif(bool(REASON), reason=f"Mitsuba 3 unavailable: {REASON}")


def _pair(render, seeds=(1, 2)):
    return [render(seed) for seed in seeds]


@pytest.mark.parametrize(("paint_name", "env_name", "spp", "mean_tolerance"), [
    ("silver-metallic", "overcast", 256, 0.01),
    ("solid-3-lobe", "overcast", 256, 0.01),
    # Mitsuba's independent samples and power heuristic leave a heavy tail on the sun's
    # highlight (its image mean scatters by 2% between seeds at 512 spp; ours by 0.1%).
    ("silver-metallic", "sunny", 512, 0.03),
])
def test_both_renderers_converge_to_the_same_image(paint_name, env_name, spp, mean_tolerance):
    paint = preset(paint_name)
    colour = mc.GridColour.from_half_diff(paint.colour)
    ours_bsdf = CarPaintBSDF(paint.base, colour)
    env = envmap.environment(env_name)
    sc = scene("sphere").with_resolution((16, 16))
    ours = _pair(lambda seed: integrator.render(sc, ours_bsdf, env, spp=spp, seed=seed).image)
    theirs = _pair(lambda seed: mc.render_mitsuba(sc, env, mc.bsdf_dict(paint.base, colour), spp=spp, seed=seed))
    mean_ours, mean_theirs = np.mean(ours), np.mean(theirs)
    assert mean_ours == pytest.approx(mean_theirs, rel=mean_tolerance)
    # Pixel by pixel, the difference of the two means is noise: its energy matches the
    # variance the seed pairs show (a bias anywhere in the image would raise the ratio).
    difference = (ours[0] + ours[1]) / 2 - (theirs[0] + theirs[1]) / 2
    noise = ((ours[0] - ours[1]) ** 2 + (theirs[0] - theirs[1]) ** 2) / 4
    if env_name == "overcast":
        assert np.sum(difference**2) / np.sum(noise) < 2.5
    # The silhouette, the background and the highlight are in the same places.
    assert np.corrcoef(ours[0].ravel(), theirs[0].ravel())[0, 1] > 0.98


def test_the_environment_is_the_same_function_in_both():
    """Mitsuba's envmap emitter, rotated to our frame, returns our map's radiance."""
    mi = mc.load_mitsuba()
    env = envmap.environment("sunny")
    emitter = mi.load_dict({"type": "envmap", "bitmap": mi.Bitmap(env.radiance.astype(np.float32)),
                            "to_world": mi.ScalarTransform4f(mc.ENVMAP_TO_WORLD)})
    rng = np.random.default_rng(3)
    w = rng.normal(size=(500, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    si = mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(-w[:, 0], -w[:, 1], -w[:, 2])  # Mitsuba evaluates the radiance arriving along -wi
    theirs = np.array(emitter.eval(si)).T
    np.testing.assert_allclose(theirs, env(w), rtol=2e-3, atol=1e-4)
