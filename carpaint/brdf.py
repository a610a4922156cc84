"""Multi-lobe Cook-Torrance BRDF in the AxF CarPaint2 convention (DESIGN.md eq. 1).

    f_CT(wi, wo) = kd / pi + sum_k ks_k D(theta_h; m_k) F(wo.h; F0_k) G / (pi (n.wi)(n.wo))
    D(theta_h; m) = exp(-tan^2 theta_h / m^2) / (m^2 cos^4 theta_h)   (Beckmann without 1/pi)
    F = F0 + (1 - F0) (1 - wo.h)^5                                   (Schlick)
    G = min(1, 2 (n.h)(n.wo) / (wo.h), 2 (n.h)(n.wi) / (wo.h))

Parameters are a flat vector ``[kd, ks_1, m_1, F0_1, ..., ks_K, m_K, F0_K]`` so the
optimisers can work on it; :class:`CookTorrance` is the typed view of it. Lobes are
kept in order of decreasing m: the last lobe is the narrowest, the clear-coat gloss.

Domain: wi, wo unit vectors (..., 3) in the frame of :mod:`carpaint.frame`; below the
horizon (n.wi <= 0 or n.wo <= 0) the BRDF is 0. Range: 1/sr.

References
----------
[CookTorrance1982] R. Cook, K. Torrance, "A Reflectance Model for Computer Graphics", TOG 1982.
[AxF] X-Rite AxF CarPaint2, as evaluated in Unity HDRP ``AxF.hlsl``.
[Guenther2005] J. Günther et al., "Efficient Acquisition and Realistic Rendering of Car
    Paint", VMV 2005.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from carpaint.frame import half_vector

PARAMS_PER_LOBE = 3


@dataclass(frozen=True)
class CookTorrance:
    """A K-lobe Cook-Torrance BRDF: diffuse ``kd`` and lobes ``(ks, m, F0)``."""

    kd: float
    lobes: tuple[tuple[float, float, float], ...]

    @property
    def lobe_count(self) -> int:
        return len(self.lobes)

    @property
    def vector(self) -> np.ndarray:
        return pack(self.kd, np.asarray(self.lobes, float).reshape(-1, 3))

    @classmethod
    def from_vector(cls, x: np.ndarray) -> CookTorrance:
        kd, lobes = unpack(x)
        return cls(float(kd), tuple(tuple(float(v) for v in lobe) for lobe in lobes))

    @property
    def gloss_lobe(self) -> tuple[float, float, float]:
        """The lobe that makes the highlight: the highest peak ks F0 / m^2 (D(0) F(0) up to constants).

        Usually the last (the sharpest), but a weak lobe can end sharper than it (a sliver
        at grazing F0 = 1); such a lobe is not the gloss.
        """
        return max(self.lobes, key=lambda lobe: lobe[0] * lobe[2] / lobe[1] ** 2)

    def sorted(self) -> CookTorrance:
        """The same BRDF with lobes in order of decreasing m (gloss last)."""
        return CookTorrance(self.kd, tuple(sorted(self.lobes, key=lambda lobe: -lobe[1])))

    def __call__(self, wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
        return evaluate(self.vector, wi, wo)

    def to_json(self) -> dict:
        return {
            "kd": self.kd,
            "lobes": [{"ks": ks, "m": m, "F0": f0} for ks, m, f0 in self.lobes],
        }

    @classmethod
    def from_json(cls, data: dict) -> CookTorrance:
        lobes = tuple((float(lb["ks"]), float(lb["m"]), float(lb["F0"])) for lb in data["lobes"])
        return cls(float(data["kd"]), lobes)


def pack(kd: float, lobes: np.ndarray) -> np.ndarray:
    """Flat parameter vector from kd and a (K, 3) array of (ks, m, F0)."""
    return np.concatenate([[kd], np.asarray(lobes, float).reshape(-1)])


def unpack(x: np.ndarray) -> tuple[float, np.ndarray]:
    """(kd, lobes (K, 3)) from a flat parameter vector."""
    x = np.asarray(x, float)
    if (x.size - 1) % PARAMS_PER_LOBE:
        raise ValueError(f"parameter vector has {x.size} entries; expected 1 + 3K")
    return x[0], x[1:].reshape(-1, PARAMS_PER_LOBE)


@dataclass(frozen=True)
class Geometry:
    """The direction-dependent factors of eq. 1, computed once for many parameter sets."""

    cos_i: np.ndarray
    cos_o: np.ndarray
    cos_h: np.ndarray
    tan2_h: np.ndarray
    schlick: np.ndarray  # (1 - wo.h)^5
    shadowing_over_pi_cos: np.ndarray  # G / (pi (n.wi)(n.wo)), 0 below the horizon
    valid: np.ndarray

    @classmethod
    def of(cls, wi: np.ndarray, wo: np.ndarray) -> Geometry:
        # Broadcast first so every field has the full (...) shape: evaluate_with_jacobian
        # allocates its Jacobian from cos_i's shape.
        wi, wo = np.broadcast_arrays(np.asarray(wi, float), np.asarray(wo, float))
        h = half_vector(wi, wo)
        cos_i = wi[..., 2]
        cos_o = wo[..., 2]
        cos_h = np.clip(h[..., 2], 1e-9, 1.0)
        o_dot_h = np.clip(np.sum(wo * h, axis=-1), 1e-9, 1.0)
        valid = (cos_i > 0) & (cos_o > 0)
        g = np.minimum(1.0, np.minimum(2 * cos_h * cos_o / o_dot_h, 2 * cos_h * cos_i / o_dot_h))
        denom = np.pi * np.where(valid, cos_i * cos_o, 1.0)
        return cls(
            cos_i=cos_i,
            cos_o=cos_o,
            cos_h=cos_h,
            tan2_h=(1.0 - cos_h**2) / cos_h**2,
            schlick=(1.0 - o_dot_h) ** 5,
            shadowing_over_pi_cos=np.where(valid, g / denom, 0.0),
            valid=valid,
        )


def beckmann_axf(tan2_h: np.ndarray, cos_h: np.ndarray, m: np.ndarray) -> np.ndarray:
    """D(theta_h; m) = exp(-tan^2 / m^2) / (m^2 cos^4): Beckmann without its 1/pi."""
    m2 = m**2
    return np.exp(-tan2_h / m2) / (m2 * cos_h**4)


def evaluate(x: np.ndarray, wi: np.ndarray, wo: np.ndarray, *, geometry: Geometry | None = None):
    """f_CT for parameter vector ``x`` at (wi, wo). Returns (...) in 1/sr."""
    geo = geometry if geometry is not None else Geometry.of(wi, wo)
    kd, lobes = unpack(x)
    value = np.full(geo.cos_i.shape, kd / np.pi)
    for ks, m, f0 in lobes:
        d = beckmann_axf(geo.tan2_h, geo.cos_h, m)
        f = f0 + (1.0 - f0) * geo.schlick
        value = value + ks * d * f * geo.shadowing_over_pi_cos
    return np.where(geo.valid, value, 0.0)


def evaluate_with_jacobian(
    x: np.ndarray, wi: np.ndarray | None = None, wo: np.ndarray | None = None, *,
    geometry: Geometry | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """f_CT and its analytic Jacobian with respect to ``x``: shapes (...) and (..., 1+3K).

    d/dkd = 1/pi; d/dks = D F G'; d/dm = ks F G' D (2 tan^2/m^3 - 2/m);
    d/dF0 = ks D G' (1 - (1 - wo.h)^5), with G' = G / (pi (n.wi)(n.wo)).
    """
    geo = geometry if geometry is not None else Geometry.of(wi, wo)
    kd, lobes = unpack(x)
    shape = geo.cos_i.shape
    jac = np.empty(shape + (1 + PARAMS_PER_LOBE * len(lobes),))
    jac[..., 0] = 1.0 / np.pi
    value = np.full(shape, kd / np.pi)
    for k, (ks, m, f0) in enumerate(lobes):
        d = beckmann_axf(geo.tan2_h, geo.cos_h, m)
        f = f0 + (1.0 - f0) * geo.schlick
        dg = d * geo.shadowing_over_pi_cos
        lobe = dg * f
        value = value + ks * lobe
        base = 1 + PARAMS_PER_LOBE * k
        jac[..., base] = lobe
        jac[..., base + 1] = ks * lobe * (2 * geo.tan2_h / m**3 - 2 / m)
        jac[..., base + 2] = ks * dg * (1.0 - geo.schlick)
    valid = geo.valid
    return np.where(valid, value, 0.0), np.where(valid[..., None], jac, 0.0)
