"""The car-paint BSDF for rendering: f = f_hom + dB, with importance sampling of the whole BRDF.

The interface (:class:`BSDF`), written once, for every BSDF of the renderer:

* Local frame: the surface normal is +z (the sample frame of :mod:`carpaint.frame`).
* ``wo`` points from the surface towards the viewer and is given; ``wi`` points towards
  the light and is what :meth:`BSDF.sample` draws. (Mitsuba 3 names these two the other
  way round, ``si.wi`` towards the viewer and ``wo`` sampled; pbrt-v4 names them as
  here. The formulas are the same.)
* :meth:`BSDF.eval` returns f(wi, wo) * cos(theta_i), **cosine included** (as Mitsuba),
  RGB (N, 3), 0 where either direction is below the horizon.
* :meth:`BSDF.pdf` is the density of the sampled wi per steradian, (N,).
* :meth:`BSDF.eval_pdf` returns both at once; :meth:`BSDF.sample` returns
  (wi (N, 3), weight = eval / pdf (N, 3), pdf (N,)), with weight 0 where the sample
  falls below the horizon.
* All arguments are arrays of N directions; ``where`` carries per-point data for a
  spatially varying term (the flake texture: texel and MIP level), None otherwise.

:class:`CarPaintBSDF` evaluates DESIGN.md's model, f_hom(wi, wo) = chi(wi, wo) f_CT(wi, wo)
(eqs. 1-4) plus an optional flake term dB(x, wi, wo) (eq. 8), clamped at 0 (the
difference BTF is signed, and a compressed one can dip below -f_hom by its error;
a BRDF cannot). It samples the whole BRDF as a mixture [Veach1997, sec. 9.2.2]:
cosine-weighted hemisphere for the diffuse term and Beckmann half vectors for every
Cook-Torrance lobe [Walter2007], each chosen with probability proportional to its
approximate albedo at wo (kd for the diffuse term, 4 ks F(wo.n) for a lobe, which is the
lobe's albedo for a narrow lobe). Extra sampling lobes (``sampling_lobes``) cover energy that
no f_CT lobe carries (the virtual paint's flakes).

References
----------
[Veach1997] E. Veach, "Robust Monte Carlo Methods for Light Transport Simulation",
    PhD thesis, Stanford, 1997 (chapter 9: multiple importance sampling).
[Walter2007] B. Walter et al., "Microfacet Models for Refraction through Rough
    Surfaces", EGSR 2007 (Beckmann sampling).
[CookTorrance1982] R. Cook, K. Torrance, TOG 1982.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from carpaint import brdf as ct
from carpaint.frame import half_diff, half_vector

ColourFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class FlakeTerm(Protocol):
    """dB(x, wi, wo) in 1/sr, (N, 3), for N points described by ``where``."""

    def __call__(self, wi: np.ndarray, wo: np.ndarray, where: Any) -> np.ndarray: ...


class BSDF(Protocol):
    """See the module docstring for the conventions (wo given, cosine included)."""

    def eval(self, wi: np.ndarray, wo: np.ndarray, where: Any = None) -> np.ndarray: ...

    def pdf(self, wi: np.ndarray, wo: np.ndarray, where: Any = None) -> np.ndarray: ...

    def eval_pdf(self, wi: np.ndarray, wo: np.ndarray, where: Any = None) -> tuple[np.ndarray, np.ndarray]: ...

    def sample(self, wo: np.ndarray, u: np.ndarray, where: Any = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def _cosine_hemisphere(u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    r = np.sqrt(u1)
    phi = 2 * np.pi * u2
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.clip(1.0 - u1, 0.0, 1.0))], axis=-1)


def _beckmann_half(u1: np.ndarray, u2: np.ndarray, m: float) -> np.ndarray:
    tan2 = -(m**2) * np.log1p(-np.clip(u1, 0.0, 1.0 - 1e-12))
    cos_t = 1.0 / np.sqrt(1.0 + tan2)
    sin_t = np.sqrt(np.clip(1.0 - cos_t**2, 0.0, 1.0))
    phi = 2 * np.pi * u2
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=-1)


def _beckmann_pdf(wi: np.ndarray, wo: np.ndarray, m: float) -> np.ndarray:
    """Density per steradian of wi = reflect(wo, h), h ~ D_Beckmann(h) cos(theta_h)."""
    h = half_vector(wi, wo)
    cos_h = np.clip(h[..., 2], 1e-9, 1.0)
    d = ct.beckmann_axf((1 - cos_h**2) / cos_h**2, cos_h, m) / np.pi  # normalised: integral D cos = 1
    o_dot_h = np.abs(np.sum(wo * h, axis=-1))
    return np.where((h[..., 2] > 0) & (o_dot_h > 0), d * cos_h / (4 * np.maximum(o_dot_h, 1e-12)), 0.0)


@dataclass(frozen=True, eq=False)
class CarPaintBSDF:
    """f = chi * f_CT + dB, cosine-weighted, with mixture importance sampling (module docstring).

    Parameters
    ----------
    brdf : the Cook-Torrance part f_CT.
    colour : chi(wi, wo) -> (..., 3), channel mean 1 (a colour table, or the virtual paint's).
    flakes : the flake term, or None for f_hom alone.
    sampling_lobes : extra Beckmann lobes (m, albedo) for sampling only.
    """

    brdf: ct.CookTorrance
    colour: ColourFn
    flakes: FlakeTerm | None = None
    sampling_lobes: tuple[tuple[float, float], ...] = ()

    @classmethod
    def from_fit(cls, fit, flakes: FlakeTerm | None = None) -> CarPaintBSDF:
        """The fitted model of a :class:`carpaint.fit.FitResult`."""
        fit._require()
        return cls(fit.brdf, fit.colour, flakes)

    @classmethod
    def from_virtual_paint(cls, paint, flakes: FlakeTerm | None = None) -> CarPaintBSDF:
        """The virtual paint's homogeneous part (its truth), with a flake term if given."""
        def colour(wi, wo):
            return paint.colour(*half_diff(wi, wo))

        lobes = ()
        if paint.flakes is not None and flakes is not None:
            layer = paint.flakes
            lobes = ((layer.effective_roughness * 1.2, 4 * layer.coverage * float(np.mean(layer.reflectance_rgb))),)
        return cls(paint.base, colour, flakes, lobes)

    def f_hom(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        return self.colour(wi, wo) * self.brdf(wi, wo)[..., None]

    def _brdf(self, wi: np.ndarray, wo: np.ndarray, where: Any) -> np.ndarray:
        value = self.f_hom(wi, wo)
        if self.flakes is not None:
            value = np.maximum(value + self.flakes(wi, wo, where), 0.0)
        return value

    def eval(self, wi: np.ndarray, wo: np.ndarray, where: Any = None) -> np.ndarray:
        wi, wo = np.asarray(wi, float), np.asarray(wo, float)
        valid = (wi[..., 2] > 0) & (wo[..., 2] > 0)
        return np.where(valid[..., None], self._brdf(wi, wo, where) * np.clip(wi[..., 2], 0, None)[..., None], 0.0)

    def _components(self, wo: np.ndarray) -> tuple[np.ndarray, tuple[float, ...]]:
        """Selection probabilities (N, 1 + lobes) at wo, and each lobe's m."""
        cos_o = np.clip(wo[..., 2], 0.0, 1.0)
        weights = [np.full(cos_o.shape, max(self.brdf.kd, 0.0))]
        ms = []
        for ks, m, f0 in self.brdf.lobes:
            weights.append(np.full(cos_o.shape, 4 * max(ks, 0.0)) * (f0 + (1 - f0) * (1 - cos_o) ** 5))
            ms.append(m)
        for m, albedo in self.sampling_lobes:
            weights.append(np.full(cos_o.shape, albedo))
            ms.append(m)
        w = np.stack(weights, axis=-1)
        total = w.sum(axis=-1, keepdims=True)
        w = np.where(total > 0, w / np.where(total > 0, total, 1.0), 1.0 / w.shape[-1])
        return w, tuple(ms)

    def pdf(self, wi: np.ndarray, wo: np.ndarray, where: Any = None) -> np.ndarray:
        wi, wo = np.asarray(wi, float), np.asarray(wo, float)
        probs, ms = self._components(wo)
        valid = (wi[..., 2] > 0) & (wo[..., 2] > 0)
        density = probs[..., 0] * np.clip(wi[..., 2], 0, None) / np.pi
        for j, m in enumerate(ms, start=1):
            density = density + probs[..., j] * _beckmann_pdf(wi, wo, m)
        return np.where(valid, density, 0.0)

    def eval_pdf(self, wi: np.ndarray, wo: np.ndarray, where: Any = None) -> tuple[np.ndarray, np.ndarray]:
        return self.eval(wi, wo, where), self.pdf(wi, wo, where)

    def sample(self, wo: np.ndarray, u: np.ndarray, where: Any = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """wi from uniform numbers u (N, 3): u[:, 0] picks the component, u[:, 1:] the direction."""
        wo = np.asarray(wo, float)
        u = np.asarray(u, float)
        probs, ms = self._components(wo)
        choice = (np.cumsum(probs, axis=-1) <= u[:, :1]).sum(axis=-1)
        wi = _cosine_hemisphere(u[:, 1], u[:, 2])
        for j, m in enumerate(ms, start=1):
            pick = choice == j
            if pick.any():
                h = _beckmann_half(u[pick, 1], u[pick, 2], m)
                wi[pick] = 2 * np.sum(wo[pick] * h, axis=-1, keepdims=True) * h - wo[pick]
        value, pdf = self.eval_pdf(wi, wo, where)
        ok = (pdf > 0) & (wi[:, 2] > 0)
        weight = np.where(ok[:, None], value / np.where(ok, pdf, 1.0)[:, None], 0.0)
        return wi, weight, pdf
