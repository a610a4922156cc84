"""The cross-check against Mitsuba 3: the same model as a Mitsuba BSDF plugin, the same scene.

Mitsuba 3 (``mitsuba`` on PyPI) renders here with its LLVM variant (``llvm_ad_rgb``),
which needs an LLVM shared library: Debian's ``libLLVM-19.so`` (``libllvm19``; Dr.Jit 1.x
fails on libLLVM 15 with "Cannot select: fmaximum"), found through ``DRJIT_LIBLLVM_PATH``
(set by :func:`load_mitsuba` to the newest Debian one when it is unset).
:func:`load_mitsuba` raises :class:`MitsubaUnavailable` with the reason if it cannot be
imported, so a test can skip and say why.

:class:`PaintlabBSDF` is DESIGN.md's f_hom (multi-lobe Cook-Torrance times a colour
table) written in Dr.Jit for Mitsuba, with the same mixture importance sampling as
:class:`carpaint.render.bsdf.CarPaintBSDF`. Mitsuba's names are the opposite of ours:
its ``si.wi`` is our wo (towards the viewer) and its sampled ``wo`` is our wi; its
``eval`` includes the cosine, as ours. The colour table is a :class:`GridColour` (chi on a
uniform (theta_h, theta_d) grid, bilinear), which both renderers evaluate identically.

:func:`mitsuba_scene` builds the scene of a :class:`carpaint.render.scene.Scene` with a
sphere: the same pinhole camera (horizontal field of view, box pixel filter), Mitsuba's
``envmap`` emitter on the same array (whose bilinear node convention
:mod:`carpaint.render.envmap` follows; its +y-up frame rotated to our +z-up), and the
``direct`` integrator with one emitter and one BSDF sample per pixel sample (Mitsuba
weights them by the power heuristic, we by the balance heuristic: both are unbiased, so
the images converge to the same one). The flake term is not part of the cross-check: it
is a table lookup checked against the virtual paint's truth (``docs/rendering.md``).

References
----------
[Mitsuba3] W. Jakob et al., "Mitsuba 3 renderer", 2022, https://mitsuba-renderer.org
    (``docs/src/others/custom_plugin``: Python BSDF plugins).
"""

from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass

import numpy as np

from carpaint.brdf import CookTorrance
from carpaint.frame import half_diff
from carpaint.render.envmap import EnvironmentMap
from carpaint.render.scene import Scene, Sphere

HALF_PI = np.pi / 2
VARIANT = "llvm_ad_rgb"
PLUGIN = "paintlab_carpaint"
# The envmap's local frame (+y up, u = atan2(x, -z)) in our world (+z up, phi = atan2(y, x)).
ENVMAP_TO_WORLD = [[0, 0, -1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]


class MitsubaUnavailable(ImportError):
    """Mitsuba 3 or its LLVM backend cannot be loaded here; the message says why."""


_LOADED: dict = {}
_MODELS: dict = {}  # bsdf_dict's models, by the key its scene entry names
MIN_LLVM = 19  # Dr.Jit 1.x emits fminimum/fmaximum, which LLVM 15's x86 back end cannot lower


def _debian_llvm() -> str | None:
    """The newest Debian libLLVM of at least version MIN_LLVM, or None."""
    best = None
    for path in glob.glob("/usr/lib/*/libLLVM-*.so*") + glob.glob("/usr/lib/*/libLLVM.so.*"):
        match = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(path))
        if match and int(match.group(1)) >= MIN_LLVM and (best is None or int(match.group(1)) > best[0]):
            best = (int(match.group(1)), path)
    return best[1] if best else None


def load_mitsuba():
    """Import Mitsuba 3 with its LLVM variant set and the paintlab BSDF registered; returns ``mi``."""
    if "mi" in _LOADED:
        return _LOADED["mi"]
    if "DRJIT_LIBLLVM_PATH" not in os.environ:
        found = _debian_llvm()
        if found:
            os.environ["DRJIT_LIBLLVM_PATH"] = found
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as error:
        raise MitsubaUnavailable(f"mitsuba is not installed ({error})") from None
    try:
        mi.set_variant(VARIANT)
    except Exception as error:  # noqa: BLE001 - Mitsuba raises plain exceptions for a missing backend
        raise MitsubaUnavailable(f"Mitsuba's {VARIANT} variant cannot start (LLVM: "
                                 f"{os.environ.get('DRJIT_LIBLLVM_PATH', 'DRJIT_LIBLLVM_PATH unset')}): {error}"
                                 ) from None
    mi.register_bsdf(PLUGIN, lambda props: _make_bsdf(mi, dr, props))
    _LOADED["mi"] = mi
    return mi


@dataclass(frozen=True, eq=False)
class GridColour:
    """chi on a uniform grid of (theta_h, theta_d) nodes over [0, pi/2]^2, bilinear; (Nh, Nd, 3)."""

    values: np.ndarray

    @classmethod
    def from_half_diff(cls, colour, *, shape: tuple[int, int] = (46, 46)) -> GridColour:
        """Tabulate ``colour(theta_h, theta_d) -> (..., 3)`` (e.g. a virtual paint's ColourShift)."""
        th = np.linspace(0, HALF_PI, shape[0])
        td = np.linspace(0, HALF_PI, shape[1])
        grid_h, grid_d = np.meshgrid(th, td, indexing="ij")
        return cls(np.asarray(colour(grid_h, grid_d), float))

    def lookup(self, theta_h: np.ndarray, theta_d: np.ndarray) -> np.ndarray:
        nh, nd, _ = self.values.shape
        fh = np.clip(theta_h / HALF_PI, 0, 1) * (nh - 1)
        fd = np.clip(theta_d / HALF_PI, 0, 1) * (nd - 1)
        h0 = np.minimum(fh.astype(int), nh - 2)
        d0 = np.minimum(fd.astype(int), nd - 2)
        th, td = (fh - h0)[..., None], (fd - d0)[..., None]
        v = self.values
        return ((1 - th) * ((1 - td) * v[h0, d0] + td * v[h0, d0 + 1])
                + th * ((1 - td) * v[h0 + 1, d0] + td * v[h0 + 1, d0 + 1]))

    def __call__(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        return self.lookup(*half_diff(wi, wo))


def _make_bsdf(mi, dr, props):
    class PaintlabBSDF(mi.BSDF):
        """f_hom = chi f_CT (DESIGN.md eqs. 1-4) in Dr.Jit; see the module docstring."""

        def __init__(self, props):
            mi.BSDF.__init__(self, props)
            brdf, colour, sampling_lobes = _MODELS[props["model"]]
            self.kd = float(brdf.kd)
            self.lobes = [tuple(float(v) for v in lobe) for lobe in brdf.lobes]
            self.sampling_lobes = [tuple(float(v) for v in lobe) for lobe in sampling_lobes]
            self.nh, self.nd = colour.values.shape[:2]
            self.colour = mi.Float(np.asarray(colour.values, np.float32).ravel())
            flags = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
            self.m_components = [flags]
            self.m_flags = flags

        def _chi(self, theta_h, theta_d):
            fh = dr.clip(theta_h / HALF_PI, 0.0, 1.0) * (self.nh - 1)
            fd = dr.clip(theta_d / HALF_PI, 0.0, 1.0) * (self.nd - 1)
            h0 = dr.minimum(mi.UInt32(fh), self.nh - 2)
            d0 = dr.minimum(mi.UInt32(fd), self.nd - 2)
            th, td = fh - mi.Float(h0), fd - mi.Float(d0)
            base = h0 * self.nd + d0

            def at(index):
                return dr.gather(mi.Color3f, self.colour, index)

            return ((1 - th) * ((1 - td) * at(base) + td * at(base + 1))
                    + th * ((1 - td) * at(base + self.nd) + td * at(base + self.nd + 1)))

        def _f(self, wi, wo):
            """Our f(wi, wo) * cos_i for our wi (to the light), wo (to the viewer)."""
            cos_i, cos_o = wi.z, wo.z
            h = dr.normalize(wi + wo)
            cos_h = dr.clip(h.z, 1e-9, 1.0)
            o_dot_h = dr.clip(dr.dot(wo, h), 1e-9, 1.0)
            valid = (cos_i > 0) & (cos_o > 0)
            tan2 = (1 - cos_h * cos_h) / (cos_h * cos_h)
            g = dr.minimum(1.0, dr.minimum(2 * cos_h * cos_o / o_dot_h, 2 * cos_h * cos_i / o_dot_h))
            shadow = g / (dr.pi * dr.select(valid, cos_i * cos_o, 1.0))
            schlick = dr.power(1 - o_dot_h, 5.0)
            f_ct = mi.Float(self.kd / np.pi)
            for ks, m, f0 in self.lobes:
                d = dr.exp(-tan2 / (m * m)) / (m * m * cos_h**4)
                f_ct += ks * d * (f0 + (1 - f0) * schlick) * shadow
            theta_d = dr.safe_acos(dr.clip(dr.dot(wi, h), -1.0, 1.0))
            value = self._chi(dr.safe_acos(cos_h), theta_d) * f_ct * cos_i
            return dr.select(valid, value, 0.0)

        def _weights(self, wo):
            cos_o = dr.clip(wo.z, 0.0, 1.0)
            weights = [mi.Float(max(self.kd, 0.0))]
            ms = []
            for ks, m, f0 in self.lobes:
                weights.append(4 * max(ks, 0.0) * (f0 + (1 - f0) * dr.power(1 - cos_o, 5.0)))
                ms.append(m)
            for m, albedo in self.sampling_lobes:
                weights.append(mi.Float(albedo))
                ms.append(m)
            total = weights[0]
            for w in weights[1:]:
                total = total + w
            return [w / total for w in weights], ms

        def _pdf(self, wi, wo):
            probs, ms = self._weights(wo)
            h = dr.normalize(wi + wo)
            cos_h = dr.clip(h.z, 1e-9, 1.0)
            o_dot_h = dr.abs(dr.dot(wo, h))
            density = probs[0] * dr.maximum(wi.z, 0.0) / dr.pi
            tan2 = (1 - cos_h * cos_h) / (cos_h * cos_h)
            for p, m in zip(probs[1:], ms, strict=True):
                d = dr.exp(-tan2 / (m * m)) / (m * m * cos_h**4) / dr.pi
                lobe = dr.select((h.z > 0) & (o_dot_h > 0), d * cos_h / (4 * dr.maximum(o_dot_h, 1e-12)), 0.0)
                density += p * lobe
            return dr.select((wi.z > 0) & (wo.z > 0), density, 0.0)

        def eval(self, ctx, si, wo, active=True):
            return self._f(wo, si.wi) & active

        def pdf(self, ctx, si, wo, active=True):
            return self._pdf(wo, si.wi) & active

        def eval_pdf(self, ctx, si, wo, active=True):
            return self._f(wo, si.wi) & active, self._pdf(wo, si.wi) & active

        def sample(self, ctx, si, sample1, sample2, active=True):
            wo = si.wi  # ours: towards the viewer
            probs, ms = self._weights(wo)
            r = mi.warp.square_to_cosine_hemisphere(sample2)
            wi = mi.Vector3f(r)
            cumulative = probs[0]
            for p, m in zip(probs[1:], ms, strict=True):
                tan2 = -(m * m) * dr.log(1 - dr.minimum(sample2.x, 1 - 1e-7))
                cos_t = dr.rsqrt(1 + tan2)
                sin_t = dr.safe_sqrt(1 - cos_t * cos_t)
                phi = 2 * dr.pi * sample2.y
                h = mi.Vector3f(sin_t * dr.cos(phi), sin_t * dr.sin(phi), cos_t)
                reflected = 2 * dr.dot(wo, h) * h - wo
                wi = dr.select(sample1 >= cumulative, reflected, wi)
                cumulative = cumulative + p
            bs = dr.zeros(mi.BSDFSample3f)
            bs.wo = wi
            bs.pdf = self._pdf(wi, wo)
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.GlossyReflection)
            bs.sampled_component = mi.UInt32(0)
            ok = active & (bs.pdf > 0) & (wi.z > 0)
            value = self._f(wi, wo) / dr.select(ok, bs.pdf, 1.0)
            return bs, dr.select(ok, value, 0.0)

        def traverse(self, callback):
            pass

        def parameters_changed(self, keys):
            pass

        def to_string(self):
            return f"PaintlabBSDF[kd={self.kd}, lobes={self.lobes}]"

    return PaintlabBSDF(props)


def bsdf_dict(brdf: CookTorrance, colour: GridColour, sampling_lobes=()) -> dict:
    """The Mitsuba scene-dictionary entry of the paintlab BSDF for f_CT ``brdf`` and ``colour``.

    Mitsuba's properties hold scalars and strings only, so the model is kept in a
    registry of this process and the entry names it.
    """
    key = f"model-{len(_MODELS)}"
    _MODELS[key] = (brdf, colour, tuple(sampling_lobes))
    return {"type": PLUGIN, "model": key}


def mitsuba_scene(scene: Scene, env: EnvironmentMap, bsdf: dict, *, spp: int, seed: int = 0):
    """A loaded Mitsuba scene equal to ``scene`` (a sphere) under ``env`` with ``bsdf`` (:func:`bsdf_dict`)."""
    mi = load_mitsuba()
    if not isinstance(scene.shape, Sphere):
        raise ValueError(f"the Mitsuba cross-check renders spheres; scene {scene.name!r} has a "
                         f"{type(scene.shape).__name__}")
    cam = scene.camera
    width, height = cam.resolution
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 1},
        "sensor": {
            "type": "perspective", "fov": float(cam.fov_deg), "fov_axis": "x",
            "to_world": mi.ScalarTransform4f().look_at(origin=list(cam.origin), target=list(cam.target),
                                                       up=list(cam.up)),
            "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": "box"},
                     "pixel_format": "rgb"},
            "sampler": {"type": "independent", "sample_count": int(spp), "seed": int(seed)},
        },
        "emitter": {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(env.radiance, np.float32)),
                    "to_world": mi.ScalarTransform4f(ENVMAP_TO_WORLD)},
        "shape": {"type": "sphere", "center": list(scene.shape.centre), "radius": float(scene.shape.radius),
                  "bsdf": bsdf},
    })


def render_mitsuba(scene: Scene, env: EnvironmentMap, bsdf: dict, *, spp: int, seed: int = 0) -> np.ndarray:
    """Mitsuba's HDR image (H, W, 3) of the scene (float64)."""
    mi = load_mitsuba()
    loaded = mitsuba_scene(scene, env, bsdf, spp=spp, seed=seed)
    return np.array(mi.render(loaded, spp=spp, seed=seed), dtype=np.float64)
