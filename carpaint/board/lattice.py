"""Step 2 of :func:`carpaint.board.detect_board`, the lattice: the blobs' lattice vectors (from the top-hat's
power spectrum), integer lattice coordinates grown ring by ring from a seed, and the plane models (affine, then a
homography) that predict the sites."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

from carpaint.board.blobs import SQUARE_3
from carpaint.board.types import BoardNotFound

MATCH_TOLERANCE = 0.35  # a blob takes a predicted site within this many lattice steps along both axes
MIN_BASIS_PX = 1.5  # a lattice vector shorter than this is not an LED lattice
MAX_GROW_ROUNDS = 40
SEEDS = 6  # growths tried from the blobs nearest the middle; the largest labelling wins
ENVELOPE_CYCLES = 4.0  # spectral peaks below this many cycles across the blob cloud are its envelope
OFF_LATTICE_UNITS = 0.4  # a blob this many lattice steps off every site lies between LEDs
OFF_LATTICE_FRACTION = 0.05  # more such blobs inside the board than this: not the board's lattice


def label_lattice(points: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer lattice coordinates (m, 2) of the blobs that lie on one lattice, and their indices (m,)."""
    tree = cKDTree(points)
    middle = np.median(points, axis=0)
    order = np.argsort(np.linalg.norm(points - middle, axis=-1), kind="stable")
    best = (np.zeros((0, 2), int), np.zeros(0, int))
    for seed in order[:SEEDS]:
        local = _local_basis(points, tree, seed, basis)
        if local is None:
            continue
        sites, members = _grow(points, tree, seed, local)
        if len(members) > len(best[1]):
            best = (sites, members)
        if len(members) >= 0.9 * len(points):
            break
    sites, members = best
    if len(members) < 4:
        return sites, members
    sites, members = _refine(points, tree, sites, members)
    _check_off_lattice(points, sites, members)
    return sites, members


def lattice_basis(top: np.ndarray, points: np.ndarray, peaks: np.ndarray) -> np.ndarray | None:
    """The blobs' mean lattice vectors (columns of a 2 x 2 matrix, Lagrange-reduced), from the image's spectrum.

    The LEDs' image is periodic: its power spectrum peaks on the reciprocal lattice. The
    two strongest non-collinear peaks beyond the board's envelope (frequencies below a few
    cycles per board width, along each axis of the blob cloud) are reciprocal basis vectors
    k1, k2, and the lattice basis is [k1 k2]^-T. Unlike the nearest-neighbour vectors of the
    blob centres this is immune to the centroids' small errors, which under foreshortening
    to 2-3 px spacing make neighbour distances alternate between whole pixels.
    """
    if len(points) < 4:
        return None
    spread, axes = np.linalg.eigh(np.cov((points - points.mean(axis=0)).T))
    extent = np.sqrt(12.0 * np.maximum(spread, 1.0))  # of a uniform distribution with this variance
    clipped = np.clip(top, 0.0, np.median(peaks))  # every LED alike
    power = np.abs(np.fft.rfft2(clipped - clipped.mean())) ** 2
    ky, kx = np.meshgrid(np.fft.fftfreq(top.shape[0]), np.fft.rfftfreq(top.shape[1]), indexing="ij")
    k = np.stack([kx, ky], axis=-1)
    envelope = np.linalg.norm((k @ axes) * extent, axis=-1) < ENVELOPE_CYCLES
    power = np.where(envelope, 0.0, power).astype(np.float32)
    maxima = (power >= cv2.dilate(power, SQUARE_3)) & (power > 0)
    rows, cols = np.nonzero(maxima)
    strength = power[rows, cols]
    strongest = np.argpartition(-strength, min(8, len(strength)) - 1)[:8] if len(strength) else strength.astype(int)
    order = strongest[np.argsort(-strength[strongest], kind="stable")]
    peaks_k = k[rows[order], cols[order]]
    if len(peaks_k) < 2:
        return None
    k1 = peaks_k[0]
    cross = np.abs(k1[0] * peaks_k[:, 1] - k1[1] * peaks_k[:, 0])
    sines = cross / (np.linalg.norm(peaks_k, axis=-1) * np.linalg.norm(k1))
    k2 = next((q for q, sine in zip(peaks_k[1:], sines[1:], strict=True) if sine > 0.3), None)
    if k2 is None:
        return None
    basis = reduce_basis(np.linalg.inv(np.stack([k1, k2], axis=-1)).T)
    if np.linalg.norm(basis[:, 0]) < MIN_BASIS_PX:
        return None
    return basis


def _local_basis(points: np.ndarray, tree: cKDTree, seed: int, basis: np.ndarray) -> np.ndarray | None:
    """The lattice vectors at ``seed``: the mean basis refitted to the blobs within a few lattice steps."""
    reach = 3.5 * np.linalg.norm(basis, axis=0).max()
    near = np.array(tree.query_ball_point(points[seed], reach))
    steps = np.linalg.solve(basis, (points[near] - points[seed]).T).T
    whole = np.round(steps)
    fits = (np.abs(steps - whole).max(axis=-1) < MATCH_TOLERANCE) & np.any(whole != 0, axis=-1)
    if fits.sum() < 3 or np.linalg.matrix_rank(whole[fits]) < 2:
        return None
    local = np.linalg.lstsq(whole[fits], points[near][fits] - points[seed], rcond=None)[0].T
    return local


def reduce_basis(basis: np.ndarray, *, coefficients: bool = False):
    """Lagrange-Gauss reduction: the two shortest vectors (columns) spanning the same lattice.

    With ``coefficients``, also the integer matrix C with reduced = basis @ C.
    """
    a, b = basis[:, 0], basis[:, 1]
    ca, cb = np.array([1, 0]), np.array([0, 1])
    for _ in range(32):
        if b @ b < a @ a:
            a, b, ca, cb = b, a, cb, ca
        mu = np.round((a @ b) / (a @ a))
        if mu == 0:
            break
        b, cb = b - mu * a, cb - int(mu) * ca
    reduced = np.stack([a, b], axis=-1)
    return (reduced, np.stack([ca, cb], axis=-1)) if coefficients else reduced


_RING_2 = np.array([(i, j) for i in range(-2, 3) for j in range(-2, 3) if (i, j) != (0, 0)])


def _grow(points: np.ndarray, tree: cKDTree, seed: int, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label blobs ring by ring from the seed; returns lattice sites (m, 2) and blob indices (m,)."""
    sites = np.zeros((1, 2), int)
    members = np.array([seed])
    used = np.zeros(len(points), bool)
    used[seed] = True
    fresh = sites  # sites labelled in the last round: the next candidates lie around them
    for _ in range(MAX_GROW_ROUNDS):
        candidates = _unkey(np.setdiff1d(_key(fresh[:, None] + _RING_2[None]), _key(sites)))
        if len(sites) < 3 or np.linalg.matrix_rank(sites - sites[0]) < 2:
            # Too few labels to fit a model: the seed's basis, from the nearest labelled site.
            nearest = np.argmin(np.abs(candidates[:, None] - sites[None]).max(axis=-1), axis=1)
            predicted = points[members[nearest]] + (candidates - sites[nearest]) @ basis.T
            jacobian = np.broadcast_to(basis, (len(candidates), 2, 2))
        else:
            model = _fit_model(sites, points[members])
            predicted, jacobian = model(candidates), model_jacobian(model, candidates)
        rows, blobs = _match(points, tree, used, predicted, jacobian)
        if not len(rows):
            break
        fresh = candidates[rows]
        sites = np.r_[sites, fresh]
        members = np.r_[members, blobs]
        used[blobs] = True
    return sites, members


def _refine(points: np.ndarray, tree: cKDTree, sites: np.ndarray,
            members: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop labels the global homography does not explain, then add every blob it predicts."""
    for _ in range(3):
        model = _fit_model(sites, points[members])
        good = _lattice_error(model, sites, points[members]) < MATCH_TOLERANCE
        if not good.all() and good.sum() >= 4:
            sites, members = sites[good], members[good]
            model = _fit_model(sites, points[members])
        low, high = sites.min(axis=0) - 1, sites.max(axis=0) + 1
        grid = np.stack(np.meshgrid(np.arange(low[0], high[0] + 1), np.arange(low[1], high[1] + 1),
                                    indexing="ij"), axis=-1).reshape(-1, 2)
        grid = grid[~contains(sites, grid)]
        used = np.zeros(len(points), bool)
        used[members] = True
        rows, blobs = _match(points, tree, used, model(grid), model_jacobian(model, grid))
        if not len(rows) and good.all():
            break
        sites = np.r_[sites, grid[rows]]
        members = np.r_[members, blobs]
    return sites, members


def _check_off_lattice(points: np.ndarray, sites: np.ndarray, members: np.ndarray) -> None:
    """Bright blobs inside the labelled patch but halfway between its sites mean the lattice is too coarse."""
    others = np.setdiff1d(np.arange(len(points)), members)
    if not len(others):
        return
    homography = fit_homography(sites.astype(float), points[members])
    try:
        inverse = np.linalg.inv(homography)
    except np.linalg.LinAlgError as error:
        raise BoardNotFound("blobs do not form a grid (degenerate lattice)") from error
    coords = apply_homography(inverse, points[others])
    inside = np.all((coords >= sites.min(axis=0) - 0.5) & (coords <= sites.max(axis=0) + 0.5), axis=-1)
    between = np.abs(coords - np.round(coords)).max(axis=-1) > OFF_LATTICE_UNITS
    stray = int(np.sum(inside & between))
    if stray > max(2, OFF_LATTICE_FRACTION * len(members)):
        raise BoardNotFound(f"blobs do not form a grid: {stray} blobs inside the board lie between its LEDs")


def _match(points: np.ndarray, tree: cKDTree, used: np.ndarray, predicted: np.ndarray,
           jacobian: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one assignment of free blobs to predicted sites, nearest in lattice units first.

    A blob takes a site if it lies within ``MATCH_TOLERANCE`` lattice steps of the prediction
    along both lattice axes (so the tolerance follows the local, foreshortened spacing).
    Returns the rows of ``predicted`` that got a blob and the blobs' indices.
    """
    if not len(predicted):
        return np.zeros(0, int), np.zeros(0, int)
    k = min(4, len(points))
    _, blob = tree.query(predicted, k=k)
    blob = blob.reshape(len(predicted), k)
    jacobian = np.array(jacobian, float)
    singular = np.abs(np.linalg.det(jacobian)) < 1e-9
    jacobian[singular] = np.eye(2)
    offset = np.einsum("mab,mkb->mka", np.linalg.inv(jacobian), points[blob] - predicted[:, None])
    error = np.where(used[blob] | singular[:, None], np.inf, np.abs(offset).max(axis=-1))
    best = np.argmin(error, axis=1)
    blob, error = blob[np.arange(len(blob)), best], error[np.arange(len(blob)), best]
    rows = np.flatnonzero(error < MATCH_TOLERANCE)
    rows = rows[np.argsort(error[rows], kind="stable")]
    _, first = np.unique(blob[rows], return_index=True)  # a blob goes to its nearest prediction
    rows = np.sort(rows[first])
    return rows, blob[rows]


def _lattice_error(model, sites: np.ndarray, image_points: np.ndarray) -> np.ndarray:
    """Distance (max over the two lattice axes, in lattice steps) of image points from their sites."""
    jacobian = model_jacobian(model, sites)
    singular = np.abs(np.linalg.det(jacobian)) < 1e-9
    jacobian[singular] = np.eye(2)
    offset = np.einsum("mab,mb->ma", np.linalg.inv(jacobian), image_points - model(sites))
    return np.where(singular, np.inf, np.abs(offset).max(axis=-1))


_KEY = 1 << 16  # lattice sites as integer keys, for fast set operations


def _key(sites: np.ndarray) -> np.ndarray:
    sites = np.asarray(sites).reshape(-1, 2)
    return (sites[:, 0] + _KEY // 2) * _KEY + (sites[:, 1] + _KEY // 2)


def _unkey(keys: np.ndarray) -> np.ndarray:
    return np.stack([keys // _KEY - _KEY // 2, keys % _KEY - _KEY // 2], axis=-1)


def contains(sites: np.ndarray, query: np.ndarray) -> np.ndarray:
    return np.isin(_key(query), _key(sites))


def _fit_model(sites: np.ndarray, image_points: np.ndarray):
    """Map lattice sites to image points: affine for a small patch, else a homography."""
    span = sites.max(axis=0) - sites.min(axis=0)
    if len(sites) >= 8 and span.min() >= 2:
        homography = fit_homography(sites.astype(float), image_points)
        return lambda s: apply_homography(homography, np.asarray(s, float))
    design = np.c_[sites, np.ones(len(sites))]
    affine = np.linalg.lstsq(design, image_points, rcond=None)[0]
    return lambda s: np.c_[np.asarray(s, float), np.ones(len(s))] @ affine


def model_jacobian(model, sites: np.ndarray) -> np.ndarray:
    """(m, 2, 2) image displacement per lattice step at each site, columns along the two lattice axes."""
    sites = np.asarray(sites, float)
    steps = [model(sites + e) - model(sites - e) for e in (np.array([0.5, 0.0]), np.array([0.0, 0.5]))]
    return np.stack(steps, axis=-1)


def model_spacing(model, sites: np.ndarray) -> np.ndarray:
    """Smallest image distance from each site to its lattice neighbours (along the axes and diagonals)."""
    here = model(sites)
    steps = np.array([(1, 0), (0, 1), (1, 1), (1, -1)])
    return np.min([np.linalg.norm(model(sites + s) - here, axis=-1) for s in steps], axis=0)


def fit_homography(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares homography (normalised DLT, OpenCV) from ``source`` (n, 2) to ``target`` (n, 2)."""
    homography, _ = cv2.findHomography(source.astype(np.float64), target.astype(np.float64), 0)
    if homography is None:
        raise BoardNotFound("blobs do not form a grid (degenerate homography)")
    return homography


def apply_homography(homography: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = np.c_[points, np.ones(len(points))] @ homography.T
    return p[:, :2] / p[:, 2:]
