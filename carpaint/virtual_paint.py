"""The virtual paint: synthetic car paints with known truth.

Every accuracy test of paintlab is measured against this module. A paint has

* a homogeneous part ``chi_true(theta_h, theta_d) * f_CT_true(wi, wo)``: K Cook-Torrance
  lobes (eq. 1), optionally plus lobes outside the model family (GGX, :class:`GGXLobe`),
  times a smooth angular colour shift;
* optionally a flake layer under a clear coat of index ``coat_ior``: every texel holds a
  random population of mirror-like flakes (a Poisson number per texel, random area,
  brightness and tint, normals spread around +z), each with a narrow reflection lobe.
  Light refracts into the coat (Snell), is attenuated by Fresnel transmission on the way
  in and out, reflects off the flakes and leaves again; radiance is divided by
  ior^2 on exit (the solid-angle compression of refraction).

The flake normals are Gaussian in slope space with roughness ``orientation_spread`` and
each flake's lobe is Gaussian in slope space around its normal with width
``lobe_width``; the sum of the two Gaussians is Gaussian, so the spatial average over an
infinite sample is exact in closed form: a Beckmann lobe over the *refracted* half
vector with ``m = sqrt(orientation_spread^2 + lobe_width^2)``. That average
(:meth:`VirtualPaint.mean_brdf`) is the truth; a finite sample (:class:`FlakeTexture`)
sparkles around it. Because the lobe lives inside the coat, outer-frame Beckmann lobes
cannot match it exactly: the fit has a floor, which tests compute rather than hide.

Domain: wi, wo unit vectors (..., 3), upper hemisphere. Range: BRDF in 1/sr, linear RGB.

References
----------
[Ershov2001] S. Ershov et al., "Rendering Pearlescent Appearance Based on Paint-Composition
    Modelling", CGF 2001.
[Weidlich2007] A. Weidlich, A. Wilkie, "Arbitrarily Layered Micro-Facet Surfaces", 2007.
[Rump2008] M. Rump et al., "Photo-realistic Rendering of Metallic Car Paint from
    Image-Based Measurements", CGF 27(2), 2008.
[Walter2007] B. Walter et al., "Microfacet Models for Refraction through Rough Surfaces",
    EGSR 2007 (the GGX distribution).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from carpaint import brdf
from carpaint.frame import fresnel_dielectric, half_diff, half_vector, refract_into

MAX_SIMULATED_FLAKES = 24.0


def _normalise_chroma(rgb: np.ndarray) -> np.ndarray:
    """Scale RGB (..., 3) so the channel mean is 1 (the colour-table convention, eq. 2)."""
    return rgb / np.mean(rgb, axis=-1, keepdims=True)


@dataclass(frozen=True)
class ColourShift:
    """Smooth angular colour of the homogeneous part: chi_true(theta_h, theta_d).

    The colour moves from ``face_rgb`` at the specular peak to ``flop_rgb`` at
    theta_h >= ``shift_theta_h_rad`` (smoothstep), and is tinted by ``grazing_rgb`` as
    theta_d goes to 90 degrees. The result is normalised to channel mean 1.
    """

    face_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    flop_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    shift_theta_h_rad: float = 0.5
    grazing_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __call__(self, theta_h: np.ndarray, theta_d: np.ndarray) -> np.ndarray:
        t = np.clip(np.asarray(theta_h) / self.shift_theta_h_rad, 0.0, 1.0)
        t = (t * t * (3 - 2 * t))[..., None]
        colour = (1 - t) * np.asarray(self.face_rgb) + t * np.asarray(self.flop_rgb)
        g = (np.asarray(theta_d) / (np.pi / 2))[..., None] ** 2
        colour = colour * ((1 - g) + g * np.asarray(self.grazing_rgb))
        return _normalise_chroma(colour)


@dataclass(frozen=True)
class FlakeLayer:
    """Flakes under a clear coat; see the module docstring for the optics.

    coverage : mean fraction of a texel's area covered by flakes, in [0, 1].
    reflectance_rgb : mean flake reflectance at normal incidence inside the coat.
    orientation_spread : Beckmann roughness (slope space) of the flake normals.
    lobe_width : Beckmann roughness of one flake's own reflection lobe.
    flakes_per_mm2 : flake density. A texel of a low-resolution sample holds thousands of
        flakes; the texture simulates at most ``MAX_SIMULATED_FLAKES`` per texel with the
        same expected sum, so sparkle is never weaker than the real paint's.
    interference_rgb : for pearlescent flakes, the reflectance colour reached at
        grazing inner angle (theta_d inside the coat = 50 degrees); None for metallic.
    coat_ior : refractive index of the clear coat.
    """

    coverage: float
    reflectance_rgb: tuple[float, float, float]
    orientation_spread: float
    lobe_width: float = 0.06
    flakes_per_mm2: float = 2000.0
    interference_rgb: tuple[float, float, float] | None = None
    coat_ior: float = 1.5
    tint_spread: float = 0.08
    brightness_spread: float = 0.35

    @property
    def effective_roughness(self) -> float:
        return float(np.hypot(self.orientation_spread, self.lobe_width))

    def reflectance(self, inner_cos_d: np.ndarray) -> np.ndarray:
        """Flake reflectance (..., 3) at the inner difference angle (interference shift)."""
        base = np.asarray(self.reflectance_rgb, float)
        if self.interference_rgb is None:
            return np.broadcast_to(base, np.shape(inner_cos_d) + (3,))
        theta = np.arccos(np.clip(inner_cos_d, -1, 1))
        t = np.clip(theta / np.deg2rad(50.0), 0.0, 1.0)[..., None]
        return (1 - t) * base + t * np.asarray(self.interference_rgb, float)

    def optics(self, wi: np.ndarray, wo: np.ndarray):
        """Direction-only factors: (refracted half vector, prefactor (..., 3))."""
        ior = self.coat_ior
        wi_in = refract_into(wi, ior)
        wo_in = refract_into(wo, ior)
        h_in = half_vector(wi_in, wo_in)
        transmission = (1 - fresnel_dielectric(wi[..., 2], ior)) * (
            1 - fresnel_dielectric(wo[..., 2], ior)
        )
        inner_cos_d = np.sum(wi_in * h_in, axis=-1)
        geometric = transmission / (ior**2 * 4.0 * wi_in[..., 2] * wo_in[..., 2])
        prefactor = geometric[..., None] * self.reflectance(inner_cos_d)
        return h_in, prefactor

    def mean_brdf(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        """Exact spatial average of the flake BRDF over an infinite sample, (..., 3)."""
        h_in, prefactor = self.optics(wi, wo)
        d = _beckmann_normalised(h_in, self.effective_roughness)
        return self.coverage * d[..., None] * prefactor

    def texture(self, resolution: tuple[int, int], rng: np.random.Generator, *,
                size_m: tuple[float, float] = (0.1, 0.1)) -> FlakeTexture:
        """Draw a finite flake population for a W x H texel sample of ``size_m``."""
        width, height = resolution
        texel_mm2 = (size_m[0] * 1e3 / width) * (size_m[1] * 1e3 / height)
        lam = min(self.flakes_per_mm2 * texel_mm2, MAX_SIMULATED_FLAKES)
        slots = int(np.ceil(lam + 6 * np.sqrt(lam) + 4))
        counts = np.minimum(rng.poisson(lam, size=(height, width)), slots)
        present = np.arange(slots)[None, None, :] < counts[..., None]
        shape_k = 4.0
        area = rng.gamma(shape_k, 1.0 / shape_k, size=(height, width, slots))
        area = np.where(present, area * self.coverage / lam, 0.0)
        slopes = rng.normal(0.0, self.orientation_spread / np.sqrt(2), (height, width, slots, 2))
        sb = self.brightness_spread
        st = self.tint_spread
        brightness = np.exp(rng.normal(-sb**2 / 2, sb, (height, width, slots, 1)))
        tint = np.exp(rng.normal(-st**2 / 2, st, (height, width, slots, 3)))
        weight = area[..., None] * brightness * tint
        return FlakeTexture(layer=self, slopes=slopes, weight_rgb=weight)


@dataclass(frozen=True)
class GGXLobe:
    """A specular lobe outside the model family: GGX (Trowbridge-Reitz) [Walter2007].

    In the AxF convention of eq. 1 with D replaced:
    ``ks D(theta_h; alpha) F(wo.h; F0) G / (pi (n.wi)(n.wo))``,
    ``D = alpha^2 / (cos^4 theta_h (alpha^2 + tan^2 theta_h)^2)``, normalised as the family's
    Beckmann (without 1/pi: the integral of D cos(theta_h) over the hemisphere is pi). Its
    tails are polynomial where Beckmann's are Gaussian, so no Beckmann lobe matches it.
    Range: 1/sr, 0 below the horizon.
    """

    ks: float
    alpha: float
    f0: float

    def __call__(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        geo = brdf.Geometry.of(wi, wo)
        a2 = self.alpha**2
        d = a2 / (geo.cos_h**4 * (a2 + geo.tan2_h) ** 2)
        f = self.f0 + (1.0 - self.f0) * geo.schlick
        return np.where(geo.valid, self.ks * d * f * geo.shadowing_over_pi_cos, 0.0)


def _beckmann_normalised(h: np.ndarray, m: float) -> np.ndarray:
    """Beckmann normal distribution with the 1/pi: integrates to 1 against cos(theta_h)."""
    cos_h = np.clip(h[..., 2], 1e-9, 1.0)
    return brdf.beckmann_axf((1 - cos_h**2) / cos_h**2, cos_h, m) / np.pi


@dataclass(frozen=True)
class FlakeTexture:
    """One finite flake population: per texel (H, W, F) flakes with slope and RGB weight."""

    layer: FlakeLayer
    slopes: np.ndarray  # (H, W, F, 2)
    weight_rgb: np.ndarray  # (H, W, F, 3): area fraction x brightness x tint

    @property
    def resolution(self) -> tuple[int, int]:
        return self.slopes.shape[1], self.slopes.shape[0]

    def brdf(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        """Flake BRDF per texel for per-texel directions wi, wo of shape (H, W, 3)."""
        return self._evaluate(self.slopes, self.weight_rgb, wi, wo)

    def brdf_at(self, rows: np.ndarray, cols: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        """Flake BRDF of texels (rows, cols) (N,) for their own directions wi, wo (N, 3)."""
        return self._evaluate(self.slopes[rows, cols], self.weight_rgb[rows, cols], wi, wo)

    def _evaluate(self, slopes: np.ndarray, weight_rgb: np.ndarray, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        h_in, prefactor = self.layer.optics(wi, wo)
        cos_h = np.clip(h_in[..., 2], 1e-9, 1.0)
        slope_h = h_in[..., :2] / cos_h[..., None]
        s = self.layer.lobe_width
        d2 = np.sum((slope_h[..., None, :] - slopes) ** 2, axis=-1)
        kernel = np.exp(-d2 / s**2) / (np.pi * s**2 * cos_h[..., None] ** 4)
        d_rgb = np.einsum("...f,...fc->...c", kernel, weight_rgb)
        return d_rgb * prefactor


@dataclass(frozen=True)
class VirtualPaint:
    """A synthetic car paint with known truth.

    ``base`` is the homogeneous Cook-Torrance part, ``extra_lobes`` lobes outside the
    model family added to it (GGX), ``colour`` the angular colour and ``flakes`` the
    optional flake layer.
    """

    name: str
    base: brdf.CookTorrance
    colour: ColourShift = field(default_factory=ColourShift)
    flakes: FlakeLayer | None = None
    extra_lobes: tuple[GGXLobe, ...] = ()

    def intensity_brdf(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        """The homogeneous part's intensity: f_CT_true plus the extra lobes, (...) in 1/sr."""
        value = self.base(wi, wo)
        for lobe in self.extra_lobes:
            value = value + lobe(wi, wo)
        return value

    def homogeneous(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        """chi_true * (f_CT_true + extra lobes), (..., 3) in 1/sr."""
        theta_h, theta_d = half_diff(wi, wo)
        return self.colour(theta_h, theta_d) * self.intensity_brdf(wi, wo)[..., None]

    def mean_brdf(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        """The truth: the spatially averaged BTF at (wi, wo), (..., 3) in 1/sr."""
        value = self.homogeneous(wi, wo)
        if self.flakes is not None:
            value = value + self.flakes.mean_brdf(wi, wo)
        return value

    def without_flakes(self) -> VirtualPaint:
        return replace(self, flakes=None)

    def texture(self, resolution: tuple[int, int], seed: int, *,
                size_m: tuple[float, float] = (0.1, 0.1)) -> FlakeTexture | None:
        if self.flakes is None:
            return None
        return self.flakes.texture(resolution, np.random.default_rng(seed), size_m=size_m)


def _ct(kd: float, *lobes: tuple[float, float, float]) -> brdf.CookTorrance:
    return brdf.CookTorrance(kd, tuple(lobes)).sorted()


PRESETS: dict[str, VirtualPaint] = {
    # The paper's three paints.
    "silver-metallic": VirtualPaint(
        name="silver-metallic",
        base=_ct(0.04, (1.0, 0.05, 0.04)),
        colour=ColourShift((1.0, 1.0, 1.0), (0.95, 0.98, 1.05), 0.6, (1.0, 1.0, 1.02)),
        flakes=FlakeLayer(coverage=0.5, reflectance_rgb=(0.8, 0.8, 0.82), orientation_spread=0.3),
    ),
    "dark-blue-metallic": VirtualPaint(
        name="dark-blue-metallic",
        base=_ct(0.05, (1.0, 0.045, 0.04)),
        colour=ColourShift((0.9, 0.95, 1.15), (0.35, 0.55, 2.1), 0.25, (1.0, 1.0, 1.0)),
        flakes=FlakeLayer(
            coverage=0.3, reflectance_rgb=(0.3, 0.4, 0.75), orientation_spread=0.25,
        ),
    ),
    "green-blue-pearl": VirtualPaint(
        name="green-blue-pearl",
        base=_ct(0.06, (1.0, 0.05, 0.04)),
        colour=ColourShift((0.7, 1.3, 1.0), (0.4, 0.9, 1.7), 0.35, (0.9, 1.0, 1.1)),
        flakes=FlakeLayer(
            coverage=0.4,
            reflectance_rgb=(0.25, 0.75, 0.45),
            interference_rgb=(0.15, 0.35, 0.85),
            orientation_spread=0.35,
        ),
    ),
    # In-family paints without flakes: the fit can match these exactly.
    "solid-1-lobe": VirtualPaint(
        name="solid-1-lobe",
        base=_ct(0.15, (0.8, 0.12, 0.05)),
        colour=ColourShift((0.9, 1.0, 1.1), (1.3, 0.9, 0.8), 0.6, (1.0, 1.0, 1.0)),
    ),
    "solid-3-lobe": VirtualPaint(
        name="solid-3-lobe",
        base=_ct(0.05, (0.06, 0.5, 0.3), (0.25, 0.18, 0.1), (1.0, 0.05, 0.04)),
        colour=ColourShift((1.0, 1.0, 1.0), (0.6, 0.8, 1.6), 0.4, (1.0, 1.0, 1.1)),
    ),
}


def preset(name: str) -> VirtualPaint:
    """The preset called ``name``; raises with the list of valid names otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(
            f"unknown paint preset {name!r}; valid presets: {', '.join(sorted(PRESETS))}"
        ) from None
