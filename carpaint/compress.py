"""Compression of the flake BTF: per-view factorisation with an error or size budget.

Per view v the difference BTF is a matrix, factorised by truncated SVD (PCA without
centring: the difference BTF has no base colour, its mean is near 0) after
[Sattler2003]. Two layouts (:data:`LAYOUTS`):

* ``"texel-rgb"`` - rows are texels x RGB (3T), columns lights (L): per view k eigen-
  images in colour and k weights per light. One component costs 3T + L numbers.
* ``"light-rgb"`` - rows are lights x RGB (3L), columns texels (T): per view k grey
  eigen-textures and k colour weights per light. One component costs 3L + T numbers,
  a third of the other at T >> L, and colour lives with the lights.

Either way M_v ~ left_v @ right_v.T with ``left_v`` (m, k_v) and ``right_v`` (n, k_v).

The number of components per view, k_v, is model selection, not a constant: a
:class:`Budget` asks for an RMS error over the whole BTF (``rms``, or ``relative_rms`` as a
fraction of the BTF's own RMS), or for a size in bytes (``size_bytes``), or for a fixed k per
view as in the paper (``components``); :data:`DEFAULT_BUDGET` is the pipeline's.
Every component of a layout costs the same, so the allocation that meets an RMS
budget with the fewest components keeps, over all views together, the components of
largest sigma^2 until the discarded energy fits the budget (reverse water-filling
[Cover2006], ch. 10.3.3); smooth views get few, glittery views more. Encoding is two
passes over the store: the spectra (exact, from the small Gram matrix of each view),
then the factors at the chosen k_v; memory holds one view and, per view, the Gram's
eigenvectors (at most 3L x 3L).

Factorisation methods (:data:`METHODS`): ``"svd"`` - LAPACK's full SVD (the baseline),
``"gram"`` - the eigenvectors of the smaller Gram matrix, reused in the second pass
(exact up to float32 rounding of the small components, which are discarded), and
``"rsvd"`` - randomised SVD [Halko2011] at the chosen k (range finder with
oversampling and power iterations). ``bench/compress.py`` measures which is faster at
equal error.

The compressed model is a Zarr v3 group (``docs/compression.md``): ``left/<v>`` and
``right/<v>`` float16 arrays per view, Blosc/Zstd, and attributes with the layout,
k_v, the budget and the error it meets and the size.

References
----------
[Sattler2003] M. Sattler, R. Sarlette, R. Klein, "Efficient and Realistic Visualization
    of Cloth", EGSR 2003.
[Halko2011] N. Halko, P.-G. Martinsson, J. Tropp, "Finding Structure with Randomness",
    SIAM Review 53(2), 2011.
[Cover2006] T. Cover, J. Thomas, "Elements of Information Theory", 2nd ed., 2006.
[Rump2008] M. Rump et al., CGF 27(2), 2008 (20-25 components per view).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import zarr
from scipy import cluster, linalg
from zarr.codecs import BloscCodec

from carpaint.flake_btf import COMPRESSOR, FlakeBTF, open_group

log = logging.getLogger(__name__)

FORMAT = "paintlab-flake-pca"
VERSION = 1
FACTOR_DTYPE = np.float16
FACTOR_BYTES = np.dtype(FACTOR_DTYPE).itemsize
RSVD_OVERSAMPLING = 10
RSVD_POWER_ITERATIONS = 2
MIP_FACTOR = 4.0 / 3.0  # box MIP levels add a third to the spatial factors
# The defaults are the scheme that won bench/compress.py's rate-distortion chart on a full-size
# virtual difference BTF (151 x 151 x 128 x 128): at the paper's 500 MB, 3.1% relative RMS error
# against 48% for the paper's 25 components per view in texel-rgb (docs/compression.md).
DEFAULT_LAYOUT = "light-rgb"
DEFAULT_GROUP_SIZE = 4

Progress = Callable[[str, int, int], None]


# --------------------------------------------------------------------------- layouts


def _texel_rgb(view: np.ndarray) -> np.ndarray:
    lights = view.shape[0]
    return view.reshape(lights, -1).T  # (3T, L), row = texel * 3 + channel


def _texel_rgb_back(matrix: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    return matrix.T.reshape(shape)


def _light_rgb(view: np.ndarray) -> np.ndarray:
    lights, height, width, _ = view.shape
    return view.reshape(lights, height * width, 3).transpose(0, 2, 1).reshape(lights * 3, height * width)


def _light_rgb_back(matrix: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    lights, height, width, _ = shape
    return matrix.reshape(lights, 3, height * width).transpose(0, 2, 1).reshape(shape)


@dataclass(frozen=True)
class Layout:
    """How a view (lights, H, W, 3) becomes a matrix, and back."""

    name: str
    to_matrix: Callable[[np.ndarray], np.ndarray]
    from_matrix: Callable[[np.ndarray, tuple[int, ...]], np.ndarray]
    spatial_side: str  # "left" or "right": the factor indexed by texels (MIP-mapped)

    def dims(self, lights: int, texels: int) -> tuple[int, int]:
        return (3 * texels, lights) if self.spatial_side == "left" else (3 * lights, texels)


LAYOUTS = {
    "texel-rgb": Layout("texel-rgb", _texel_rgb, _texel_rgb_back, "left"),
    "light-rgb": Layout("light-rgb", _light_rgb, _light_rgb_back, "right"),
}


def layout(name: str) -> Layout:
    try:
        return LAYOUTS[name]
    except KeyError:
        raise ValueError(f"unknown layout {name!r}; valid layouts: {', '.join(LAYOUTS)}") from None


# --------------------------------------------------------------------------- factorisation


@dataclass(frozen=True)
class Spectrum:
    """One group's sigma^2 (descending) and what the second pass needs to finish its factors."""

    sigma2: np.ndarray
    energy: float  # ||M||_F^2 (float64)
    basis: np.ndarray | None  # Gram eigenvectors (small side), "gram" only
    small_side: str  # "right" when the Gram is M^T M, "left" when M M^T


def _small_side(matrix: np.ndarray) -> str:
    return "right" if matrix.shape[1] <= matrix.shape[0] else "left"


def _energy(matrix: np.ndarray) -> float:
    return float(np.einsum("ij,ij->", matrix, matrix, dtype=np.float64))


def _spectrum_gram(matrix: np.ndarray) -> Spectrum:
    side = _small_side(matrix)
    gram = matrix.T @ matrix if side == "right" else matrix @ matrix.T
    # LAPACK's MRRR (evr) is 2x faster than divide and conquer at the sizes of view groups.
    values, vectors = linalg.eigh(gram.astype(np.float64), driver="evr")
    return Spectrum(np.clip(values[::-1], 0, None), _energy(matrix), vectors[:, ::-1].astype(np.float32), side)


def _spectrum_svd(matrix: np.ndarray) -> Spectrum:
    sigma = np.linalg.svd(matrix, compute_uv=False)
    return Spectrum(sigma.astype(np.float64) ** 2, _energy(matrix), None, _small_side(matrix))


def _factors_gram(matrix: np.ndarray, k: int, spectrum: Spectrum, rng) -> tuple[np.ndarray, np.ndarray]:
    basis = spectrum.basis[:, :k]
    if spectrum.small_side == "right":
        return matrix @ basis, basis
    return basis, matrix.T @ basis


def _factors_svd(matrix: np.ndarray, k: int, spectrum: Spectrum, rng) -> tuple[np.ndarray, np.ndarray]:
    u, s, vt = np.linalg.svd(matrix, full_matrices=False)
    return u[:, :k] * s[:k], vt[:k].T


def randomized_svd(matrix: np.ndarray, k: int, *, rng: np.random.Generator,
                   oversampling: int = RSVD_OVERSAMPLING, power_iterations: int = RSVD_POWER_ITERATIONS):
    """Rank-k factors (left (m, k) scaled by sigma, right (n, k)) of [Halko2011], alg. 4.4.

    The range of M is found from a Gaussian sketch of k + ``oversampling`` columns,
    sharpened by ``power_iterations`` QR-orthonormalised passes of M M^T.
    """
    m, n = matrix.shape
    width = min(k + oversampling, m, n)
    q, _ = np.linalg.qr(matrix @ rng.standard_normal((n, width), dtype=np.float32))
    for _ in range(power_iterations):
        z, _ = np.linalg.qr(matrix.T @ q)
        q, _ = np.linalg.qr(matrix @ z)
    u, s, vt = np.linalg.svd(q.T @ matrix, full_matrices=False)
    return (q @ u[:, :k]) * s[:k], vt[:k].T


def _factors_rsvd(matrix: np.ndarray, k: int, spectrum: Spectrum, rng) -> tuple[np.ndarray, np.ndarray]:
    return randomized_svd(matrix, k, rng=rng)


# The first pass of "rsvd" needs the spectrum only (k_v), so it shares the Gram's: the
# randomised part is the second pass at the chosen k_v.
METHODS = {
    "svd": (_spectrum_svd, _factors_svd),
    "gram": (_spectrum_gram, _factors_gram),
    "rsvd": (_spectrum_gram, _factors_rsvd),
}


def _method(name: str):
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}") from None


# --------------------------------------------------------------------------- view groups


def view_groups(view_dirs: np.ndarray, group_size: int, *, seed: int = 0) -> list[np.ndarray]:
    """Views in groups of about ``group_size`` neighbours (k-means on their directions).

    ``group_size`` 1 is the paper's per-view factorisation. Groups are sorted by their
    first view; views within a group ascending.
    """
    views = len(view_dirs)
    if group_size < 1:
        raise ValueError(f"group_size must be >= 1, got {group_size}")
    if group_size == 1 or views == 1:
        return [np.array([v]) for v in range(views)]
    count = max(1, round(views / group_size))
    _, labels = cluster.vq.kmeans2(np.asarray(view_dirs, float), count, seed=seed, minit="++")
    groups = [np.flatnonzero(labels == g) for g in range(count)]
    return sorted((g for g in groups if g.size), key=lambda g: g[0])


# --------------------------------------------------------------------------- budget


@dataclass(frozen=True)
class Budget:
    """What the compression must meet: exactly one of the four.

    rms : RMS error over every texel, light, view and channel, in 1/sr.
    relative_rms : that RMS error as a fraction of the BTF's own RMS (0.05: 5%), whatever the paint.
    size_bytes : the model's size including its MIP levels (``mip_factor``).
    components : a fixed k for every group (per view: the paper's 20-25).
    """

    rms: float | None = None
    size_bytes: float | None = None
    components: int | None = None
    relative_rms: float | None = None
    mip_factor: float = MIP_FACTOR

    def __post_init__(self):
        given = [v for v in (self.rms, self.size_bytes, self.components, self.relative_rms) if v is not None]
        if len(given) != 1:
            raise ValueError("a budget needs exactly one of rms, size_bytes, components, relative_rms")
        for name in ("rms", "relative_rms"):
            value = getattr(self, name)
            if value is not None and not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.size_bytes is not None and not self.size_bytes > 0:
            raise ValueError(f"size_bytes must be > 0, got {self.size_bytes}")
        if self.components is not None and self.components < 1:
            raise ValueError(f"components must be >= 1, got {self.components}")

    def to_json(self) -> dict:
        return {k: v for k, v in (("rms", self.rms), ("size_bytes", self.size_bytes),
                                  ("components", self.components), ("relative_rms", self.relative_rms))
                if v is not None}


# The pipeline's budget (workers/preview.py): an RMS error of 5% of the difference BTF's own, the same for any
# paint and patch size (the default scheme met 3.1% at the paper's 500 MB on the full-size BTF).
DEFAULT_BUDGET = Budget(relative_rms=0.05)


def component_bytes(lay: Layout, lights: int, texels: int, views: int = 1, *, mip_factor: float = 1.0) -> float:
    """Stored bytes of one component of a group of ``views``, the spatial factor's MIP levels included."""
    spatial = 3 * texels if lay.spatial_side == "left" else texels
    angular = lights if lay.spatial_side == "left" else 3 * lights
    return FACTOR_BYTES * (spatial * mip_factor + views * angular)


def _greedy_order(spectra: list[np.ndarray], costs: np.ndarray):
    owner = np.concatenate([np.full(len(s), g) for g, s in enumerate(spectra)]).astype(int)
    flat = np.concatenate(spectra)
    order = np.argsort(-(flat / costs[owner]), kind="stable")
    return owner[order], flat[order], costs[owner[order]]


def allocate(spectra: list[np.ndarray], budget: Budget, *, values: int, costs: np.ndarray,
             energy: float) -> np.ndarray:
    """k per group for ``budget``: components by decreasing sigma^2 per byte (reverse water-filling).

    Parameters
    ----------
    spectra : per group sigma^2, descending.
    values : number of values in the whole BTF (views x lights x texels x 3), for the RMS.
    costs : bytes of one component of each group (MIP levels included).
    energy : ||BTF||^2, the total the discarded sigma^2 are part of.

    With equal costs (per-view groups) the result is the optimum; with unequal costs
    it is the greedy (convex-hull) solution, within one component per group of it.
    """
    ranks = np.array([len(s) for s in spectra])
    if budget.components is not None:
        return np.minimum(ranks, budget.components)
    owner, sigma2, cost = _greedy_order(spectra, np.asarray(costs, float))
    if budget.size_bytes is not None:
        keep = int(np.searchsorted(np.cumsum(cost), budget.size_bytes, side="right"))
    else:
        discarded = energy - np.cumsum(sigma2)
        allowed = budget.rms**2 * values if budget.rms is not None else budget.relative_rms**2 * energy
        ok = np.flatnonzero(discarded <= allowed)
        keep = 0 if energy <= allowed else (int(ok[0]) + 1 if ok.size else sigma2.size)
    return np.bincount(owner[:keep], minlength=len(spectra))


def rate_distortion(spectra: list[np.ndarray], *, costs: np.ndarray, energy: float, values: int,
                    points: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """(size_bytes, rms) along the greedy allocation: the scheme's rate-distortion curve.

    Exact for the truncated factorisation (Eckart-Young): the error of keeping the
    first n components is the square root of the discarded energy over ``values``.
    """
    _, sigma2, cost = _greedy_order(spectra, np.asarray(costs, float))
    size = np.concatenate([[0.0], np.cumsum(cost)])
    rms = np.sqrt(np.clip(energy - np.concatenate([[0.0], np.cumsum(sigma2)]), 0, None) / values)
    pick = np.unique(np.geomspace(1, size.size - 1, points).astype(int))
    return size[pick], rms[pick]


# --------------------------------------------------------------------------- encode


@dataclass(frozen=True)
class CompressionReport:
    """What a compression met: per-group k, the size, the error, the time."""

    layout: str
    method: str
    group_size: int
    budget: dict
    components: np.ndarray  # per group
    size_bytes: int  # factors at FACTOR_DTYPE, MIP levels not included
    size_with_mip_bytes: float
    rms: float  # RMS error over the whole BTF (from the discarded spectrum)
    relative_rms: float  # rms / RMS of the BTF
    seconds: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"layout": self.layout, "method": self.method, "group_size": self.group_size,
                "budget": self.budget, "components": self.components.tolist(), "size_bytes": self.size_bytes,
                "size_with_mip_bytes": self.size_with_mip_bytes, "rms": self.rms,
                "relative_rms": self.relative_rms, "seconds": self.seconds}


def _view_matrix(btf: FlakeBTF, v: int, lay: Layout) -> np.ndarray:
    view = btf.read_view(v)
    np.nan_to_num(view, copy=False, nan=0.0)  # unmeasured: the difference's expectation, 0
    return np.ascontiguousarray(lay.to_matrix(view), dtype=np.float32)


def _group_matrix(btf: FlakeBTF, group: np.ndarray, lay: Layout) -> np.ndarray:
    """The views of a group side by side along their angular axis (the spatial one shared)."""
    blocks = [_view_matrix(btf, int(v), lay) for v in group]
    if len(blocks) == 1:
        return blocks[0]
    return np.hstack(blocks) if lay.spatial_side == "left" else np.vstack(blocks)


def spectra_of(btf: FlakeBTF, lay: Layout, groups: list[np.ndarray], *, method: str = "gram",
               progress: Progress | None = None) -> list[Spectrum]:
    """The first pass: every group's spectrum (and Gram basis), one group in memory at a time."""
    spectrum_of, _ = _method(method)
    out = []
    for g, group in enumerate(groups):
        out.append(spectrum_of(_group_matrix(btf, group, lay)))
        if progress is not None:
            progress("spectra", g + 1, len(groups))
    return out


def compress(btf: FlakeBTF, out: str | os.PathLike, *, budget: Budget, layout_name: str = DEFAULT_LAYOUT,
             method: str = "gram", group_size: int = DEFAULT_GROUP_SIZE, seed: int = 0,
             progress: Progress | None = None) -> CompressionReport:
    """Compress a flake BTF store into a factor store at ``out``; see the module docstring.

    Parameters
    ----------
    budget : the error, size or fixed component count to meet.
    layout_name : one of :data:`LAYOUTS` (default: the rate-distortion winner, ``bench/compress.py``).
    method : one of :data:`METHODS`.
    group_size : views sharing one spatial basis (1: per view, [Sattler2003]; default 4, the winner).
    progress : called as ``progress(stage, done, total)``.
    """
    lay = layout(layout_name)
    _, factors_of = _method(method)
    views, lights, height, width, _ = btf.shape
    texels = height * width
    rng = np.random.default_rng(seed)
    groups = view_groups(btf.view_dirs, group_size, seed=seed)
    t0 = time.perf_counter()
    spectra = spectra_of(btf, lay, groups, method=method, progress=progress)
    t1 = time.perf_counter()
    values = views * lights * texels * 3
    energy = sum(s.energy for s in spectra)
    costs = np.array([component_bytes(lay, lights, texels, len(g), mip_factor=budget.mip_factor) for g in groups])
    k = allocate([s.sigma2 for s in spectra], budget, values=values, costs=costs, energy=energy)
    store = zarr.open_group(str(out), mode="w", zarr_format=3)
    codec = BloscCodec(**COMPRESSOR)
    angular_dim = lights if lay.spatial_side == "left" else 3 * lights
    for g, group in enumerate(groups):
        left, right = factors_of(_group_matrix(btf, group, lay), int(k[g]), spectra[g], rng)
        spatial, angular = (left, right) if lay.spatial_side == "left" else (right, left)
        _put(store, f"spatial/{g:04d}", spatial, codec)
        for n, v in enumerate(group):
            _put(store, f"angular/{int(v):04d}", angular[n * angular_dim:(n + 1) * angular_dim], codec)
        spectra[g] = Spectrum(spectra[g].sigma2, spectra[g].energy, None, spectra[g].small_side)  # free
        if progress is not None:
            progress("factors", g + 1, len(groups))
    t2 = time.perf_counter()
    discarded = sum(max(s.energy - float(s.sigma2[:kg].sum()), 0.0) for s, kg in zip(spectra, k, strict=True))
    rms = float(np.sqrt(discarded / values))
    signal = float(np.sqrt(energy / values))
    size = int(sum(kg * component_bytes(lay, lights, texels, len(g)) for kg, g in zip(k, groups, strict=True)))
    with_mip = float(sum(kg * component_bytes(lay, lights, texels, len(g), mip_factor=MIP_FACTOR)
                         for kg, g in zip(k, groups, strict=True)))
    report = CompressionReport(lay.name, method, group_size, budget.to_json(), k, size, with_mip, rms,
                               rms / signal if signal > 0 else 0.0,
                               {"spectra": t1 - t0, "factors": t2 - t1, "total": t2 - t0})
    store.attrs.update({"format": FORMAT, "version": VERSION, "shape": list(btf.shape),
                        "groups": [g.tolist() for g in groups], "source": str(btf.path),
                        "view_dirs": btf.view_dirs.tolist(), "light_dirs": btf.light_dirs.tolist(),
                        "texel_m": btf.patch.texel_m, "report": report.to_json()})
    log.info("compressed %s: %s, groups of %d, %d components, %.1f MB, rms %.4g (%.2f%%)", btf.path, lay.name,
             group_size, k.sum(), size / 1e6, rms, 100 * report.relative_rms)
    return report


def _put(store, name: str, factor: np.ndarray, codec) -> None:
    data = np.ascontiguousarray(factor, dtype=FACTOR_DTYPE)
    store.create_array(name, data=data, compressors=codec, chunks=data.shape if data.size else "auto")


# --------------------------------------------------------------------------- decode


@dataclass(frozen=True, eq=False)
class CompressedBTF:
    """A compressed flake BTF in memory, float32: per group a spatial factor, per view an angular one.

    dB(view v, light l, texel x, channel c) = sum_k spatial[g(v)][x, c_s, k] angular[v][l, c_a, k]
    with (c_s, c_a) = (c, 0) for texel-rgb and (0, c) for light-rgb.
    """

    layout: Layout
    shape: tuple[int, int, int, int, int]
    groups: tuple[np.ndarray, ...]
    spatial: tuple[np.ndarray, ...]  # per group (H, W, 3 or 1, k)
    angular: tuple[np.ndarray, ...]  # per view (L, 1 or 3, k)
    report: dict
    view_dirs: np.ndarray | None = None  # (views, 3), from the patch's centre
    light_dirs: np.ndarray | None = None  # (lights, 3)
    texel_m: float | None = None  # the patch's texel size

    @cached_property
    def group_of(self) -> np.ndarray:
        owner = np.empty(self.shape[0], int)
        for g, members in enumerate(self.groups):
            owner[members] = g
        return owner

    @property
    def components(self) -> np.ndarray:
        """k per view (that of its group)."""
        return np.array([self.spatial[g].shape[-1] for g in self.group_of])

    def decode_view(self, v: int) -> np.ndarray:
        """View v as (lights, H, W, 3) float32: one matrix product."""
        _, lights, height, width, _ = self.shape
        spatial = self.spatial[self.group_of[v]]
        k = spatial.shape[-1]
        angular = self.angular[v]
        if self.layout.spatial_side == "left":
            matrix = spatial.reshape(-1, k) @ angular.reshape(lights, k).T
        else:
            matrix = angular.reshape(3 * lights, k) @ spatial.reshape(-1, k).T
        return self.layout.from_matrix(matrix, self.shape[1:])

    def decode_image(self, v: int, light: int) -> np.ndarray:
        """One image (H, W, 3) of view v under ``light``."""
        spatial = self.spatial[self.group_of[v]]
        if spatial.shape[2] == 1:  # light-rgb: grey eigen-textures, colour in the light weights
            return spatial[:, :, 0] @ self.angular[v][light].T
        return spatial @ self.angular[v][light, 0]


def open_compressed(path: str | os.PathLike) -> CompressedBTF:
    """Load a factor store written by :func:`compress` into memory (float32)."""
    path = Path(path)
    group, attrs = open_group(path, "a compressed flake BTF")
    if attrs.get("format") != FORMAT or attrs.get("version") != VERSION:
        raise ValueError(f"{path}: not a {FORMAT} v{VERSION} store (format {attrs.get('format')!r}, "
                         f"version {attrs.get('version')!r})")
    shape = tuple(attrs["shape"])
    views, lights, height, width, _ = shape
    report = attrs["report"]
    lay = layout(report["layout"])
    groups = tuple(np.array(g, int) for g in attrs["groups"])
    spatial_channels, angular_channels = (3, 1) if lay.spatial_side == "left" else (1, 3)
    spatial = tuple(np.asarray(group[f"spatial/{g:04d}"][...], np.float32).reshape(height, width, spatial_channels,
                                                                                    -1)
                    for g in range(len(groups)))
    angular = tuple(np.asarray(group[f"angular/{v:04d}"][...], np.float32).reshape(lights, angular_channels, -1)
                    for v in range(views))
    dirs = {k: np.asarray(attrs[k], float) if k in attrs else None for k in ("view_dirs", "light_dirs")}
    return CompressedBTF(lay, shape, groups, spatial, angular, report, dirs["view_dirs"], dirs["light_dirs"],
                         attrs.get("texel_m"))
