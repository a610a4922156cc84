"""Step 5 of :func:`detect_board` and the whole of it: the steps in order, then each LED's centre again in its
Voronoi cell and the checks that refuse an image (edge-on, aliased, not a square grid through a pinhole)."""

from __future__ import annotations

import logging

import numpy as np

from carpaint.board.blobs import find_blobs, image_intensity, sample, top_hat
from carpaint.board.identity import LAYOUT, grid_axes, identify
from carpaint.board.lattice import (
    apply_homography,
    contains,
    fit_homography,
    label_lattice,
    lattice_basis,
    model_jacobian,
    model_spacing,
    reduce_basis,
)
from carpaint.board.types import BoardDetection, BoardNotFound
from carpaint.rig_layout import BOARD_LEDS_M

log = logging.getLogger(__name__)

OUTLIER_PX = 0.5  # an identified LED farther than this from the homography ...
OUTLIER_FACTOR = 4.0  # ... and this many times the median distance is dropped
SQUARE_TOLERANCE = 0.35  # |log aspect| + |cos angle| of the board's axes as the homography sees them
CELL_ITERATIONS = 2  # placements of the identified LEDs' Voronoi cells, each from a refitted homography
TRUNCATED_FRACTION = 0.5  # a blob with less light than this fraction of its lattice neighbours' is cut off ...
OVERBRIGHT_FACTOR = 2.0  # ... and one with more than this many times theirs is not an LED
MAX_FORESHORTENING = 10.0  # ratio of the homography's singular values: about 84 degrees from the board normal
MIN_SPACING_PX = 2.0  # identified LEDs closer than this are not trusted (a 2 px period is the sampling limit)
MAX_BRIDGE_RATIO = 0.45  # light halfway between neighbouring LEDs above this fraction of theirs: not resolved


def detect_board(image: np.ndarray, *, min_leds: int = 40) -> BoardDetection:
    """Find and identify the LEDs of the calibration board in one frame.

    Parameters
    ----------
    image : (H, W) or (H, W, C) array
        The frame, any real dtype (the simulated dome's are 12-bit uint16 RGB); the LEDs
        must be brighter than their surroundings. Colour channels are averaged.
    min_leds : int, keyword-only
        Fewest identified LEDs (marker included) to accept.

    Returns
    -------
    BoardDetection

    Raises
    ------
    BoardNotFound
        No board, too few LEDs, blobs that do not form the board's grid, the orientation
        marker not found, or an ambiguous labelling; the message says which.
    ValueError, TypeError
        For an image that is not a finite 2-d or 3-d real array, or a bad ``min_leds``.

    References
    ----------
    Vincent 1993; Hartley & Zisserman 2004.
    """
    intensity = image_intensity(image)
    if not isinstance(min_leds, (int, np.integer)) or isinstance(min_leds, bool) or min_leds < 4:
        raise ValueError(f"min_leds must be an integer >= 4, got {min_leds!r}")
    top = top_hat(intensity)
    points, peaks = find_blobs(top, intensity)
    count = len(points)
    if count < min_leds:
        raise BoardNotFound(f"only {count} bright blobs found, fewer than the {min_leds} LEDs required")
    basis = lattice_basis(top, points, peaks)
    if basis is None:
        raise BoardNotFound(f"blobs do not form a grid: no lattice in the image of the {count} blobs")
    sites, members = label_lattice(points, basis)
    if len(members) < min_leds:
        raise BoardNotFound(f"blobs do not form a grid: only {len(members)} of {count} blobs lie on one lattice")
    sites, members = _drop_odd_light(top, sites, members, points)
    if len(members) < min_leds:
        raise BoardNotFound(f"only {len(members)} of {len(BOARD_LEDS_M)} LEDs found (at least {min_leds} needed)")
    sites = grid_axes(sites, points[members])
    ids = identify(sites)
    order = np.argsort(ids)
    ids, points = ids[order], points[members][order]
    points = _cell_centroids(top, ids, points)
    ids, points, homography = _drop_outliers(ids, points)
    if len(ids) < min_leds:
        raise BoardNotFound(f"only {len(ids)} of {len(BOARD_LEDS_M)} LEDs found (at least {min_leds} needed)")
    board_m = BOARD_LEDS_M[ids]
    residual = np.sqrt(np.mean(np.sum((apply_homography(homography, board_m) - points) ** 2, axis=-1)))
    log.debug("board: %d LEDs identified of %d blobs, residual %.3f px", len(ids), count, residual)
    spacing = _check_resolved(top, homography, ids)
    _check_square(homography, intensity.shape)
    return BoardDetection(points_px=points, ids=ids, board_m=board_m, homography=homography,
                          residual_px=float(residual), spacing_px=float(spacing), blob_count=count)


def _cell_centroids(top: np.ndarray, ids: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Centroid (n, 2) of each identified LED's light in its own lattice cell.

    The cell is the LED's Voronoi cell in the image lattice (bounded halfway to each of
    its nearest neighbours, from the homography's local Jacobian) around the position the
    homography predicts, cut to 5 x 5 px, each pixel weighted by the fraction of it inside
    the cell. Where foreshortening packs LEDs 2-3 px apart a square window reaches into a
    neighbour on one side only (integer windows, non-integer spacing) and pulls the
    centroid towards it; the cell stops halfway to every neighbour, on every side. It is
    not re-centred on its own centroid, which would let a cell whose LED is mostly hidden
    walk towards a bright neighbour; instead the homography is refitted and the cells
    placed again.
    """
    sites = LAYOUT[ids].astype(float)
    half = 2
    dy, dx = np.mgrid[-half: half + 1, -half: half + 1]
    offsets = np.stack([dx.ravel(), dy.ravel()], axis=-1)  # (25, 2)
    sub = (np.arange(3) - 1.0) / 3
    sub = np.stack(np.meshgrid(sub, sub), axis=-1).reshape(-1, 2)  # (9, 2) within a pixel
    padded = np.pad(np.maximum(top, 0.0), half + 1).astype(np.float64)
    size = np.array(top.shape[::-1])
    centres = points
    for _ in range(CELL_ITERATIONS):
        homography = fit_homography(BOARD_LEDS_M[ids], centres)
        model = _board_model(homography)
        predicted, jacobian = model(sites), model_jacobian(model, sites)  # px, px per board step
        # The Voronoi cell's faces are halfway along the reduced basis vectors and their sum
        # and difference; as board steps they are the same all over the board.
        middle = np.argmin(np.linalg.norm(sites - sites.mean(axis=0), axis=-1))
        _, steps = reduce_basis(jacobian[middle], coefficients=True)
        steps = np.stack([steps[:, 0], steps[:, 1], steps[:, 0] + steps[:, 1], steps[:, 0] - steps[:, 1]])
        faces = np.einsum("nab,kb->nka", jacobian, steps)  # (n, 4, 2) px
        reach = 0.5 * np.sum(faces**2, axis=-1)  # |x . v| <= |v|^2 / 2 inside the cell
        pixel = np.round(predicted).astype(int)[:, None] + offsets  # (n, 25, 2)
        inside = np.all((pixel >= 0) & (pixel < size), axis=-1)
        value = padded[pixel[..., 1] + half + 1, pixel[..., 0] + half + 1] * inside
        # Projections of the 9 points of each of the 25 pixels onto the 4 face normals: the
        # pixel centre's projection plus the sub-pixel offset's, (n, 25, 1, 4) + (n, 1, 9, 4).
        centre = np.einsum("npa,nka->npk", pixel - predicted[:, None], faces)[:, :, None]
        along = np.abs(centre + np.einsum("sa,nka->nsk", sub, faces)[:, None])
        coverage = np.mean(np.all(along <= reach[:, None, None, :], axis=-1), axis=-1)  # (n, 25)
        weight = value * coverage
        total = weight.sum(axis=1)
        moved = np.sum(weight[..., None] * pixel, axis=1) / np.where(total > 0, total, 1.0)[:, None]
        centres = np.where((total > 0)[:, None], moved, centres)
    return centres


def _drop_odd_light(top: np.ndarray, sites: np.ndarray, members: np.ndarray,
                    points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop labelled blobs much dimmer or brighter than their lattice neighbours.

    The LEDs' brightness varies smoothly over the board. A much dimmer blob is an LED cut
    by an occluder or the image border (its centroid is that of the part left in view); a
    much brighter one is not an LED (a sliver of a reflectance standard behind the tilted
    board). Either can land on a lattice site beyond the board's edge and pose as the marker.
    """
    pixel = np.round(points[members]).astype(int)
    padded = np.pad(np.maximum(top, 0.0), 1)
    light = sum(padded[pixel[:, 1] + 1 + dy, pixel[:, 0] + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1))
    near = np.abs(sites[:, None] - sites[None]).max(axis=-1) <= 2
    reference = np.nanmedian(np.where(near, light[None], np.nan), axis=1)
    keep = (light >= TRUNCATED_FRACTION * reference) & (light <= OVERBRIGHT_FACTOR * reference)
    return sites[keep], members[keep]


def _drop_outliers(ids: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop LEDs far from the board homography (cut by an occluder's edge, merged with a neighbour).

    Returns the kept ids, their centres and the homography (board metres -> px) fitted to them.
    """
    board_m = BOARD_LEDS_M[ids]
    keep = np.ones(len(ids), bool)
    for _ in range(3):
        homography = fit_homography(board_m[keep], points[keep])
        error = np.linalg.norm(apply_homography(homography, board_m) - points, axis=-1)
        within = error <= max(OUTLIER_PX, OUTLIER_FACTOR * np.median(error[keep]))
        if np.array_equal(within, keep) or within.sum() < 4:
            break
        keep = within
    return ids[keep], points[keep], fit_homography(board_m[keep], points[keep])


def _check_square(homography: np.ndarray, shape: tuple[int, ...]) -> None:
    """Raise unless the homography is that of a square grid seen by a pinhole camera.

    With square pixels and the principal point at the image centre, H = K [r1 r2 t] with
    K = diag(f, f, 1) after moving the origin to the centre: for some focal length f the
    first two columns, unscaled by K, must be orthogonal and of equal length. A labelling
    that has slipped or aliased by a row gives a rectangle or a parallelogram instead.
    """
    height, width = shape[:2]
    centre = np.array([[1.0, 0.0, (width - 1) / 2], [0.0, 1.0, (height - 1) / 2], [0.0, 0.0, 1.0]])
    columns = np.linalg.solve(centre, homography)[:, :2]
    focal = np.geomspace(0.05, 50.0, 240) * max(width, height)
    rays = columns[None] / np.stack([focal, focal, np.ones_like(focal)], axis=-1)[:, :, None]
    a, b = rays[..., 0], rays[..., 1]
    na = np.maximum(np.linalg.norm(a, axis=-1), 1e-300)
    nb = np.maximum(np.linalg.norm(b, axis=-1), 1e-300)
    deviation = np.abs(np.log(na / nb)) + np.abs(np.sum(a * b, axis=-1) / (na * nb))
    if deviation.min() > SQUARE_TOLERANCE:
        raise BoardNotFound(f"blobs do not form the image of a square grid (off by {deviation.min():.2f}): "
                            "the labelling is not trusted")


def _check_resolved(top: np.ndarray, homography: np.ndarray, ids: np.ndarray) -> float:
    """The identified LEDs' smallest spacing (px); raises if neighbouring LEDs are not resolved.

    Seen within a few degrees of edge-on (one board axis foreshortened ten times more than
    the other), closer than 2 px (the sampling limit along a pixel axis), or where the
    light halfway between neighbours (at the positions the identification predicts) is
    close to theirs, rows of LEDs are lines: a labelling can slip by a row, or aliasing
    can fake a coarser lattice, unnoticed.
    """
    sites = LAYOUT[ids]
    model = _board_model(homography)
    singular = np.linalg.svd(model_jacobian(model, sites), compute_uv=False)  # (n, 2)
    foreshortening = float(np.max(singular[:, 0] / np.maximum(singular[:, 1], 1e-12)))
    if foreshortening > MAX_FORESHORTENING:
        raise BoardNotFound(f"board seen nearly edge-on: its axes foreshortened {foreshortening:.0f}:1 "
                            f"(at most {MAX_FORESHORTENING:g}:1)")
    spacing = float(model_spacing(model, sites).min())
    if spacing < MIN_SPACING_PX:
        raise BoardNotFound(f"LEDs too close to tell apart: {spacing:.2f} px between neighbours, "
                            f"{MIN_SPACING_PX:g} px needed")
    ratios = []
    for step in ((1, 0), (0, 1), (1, 1), (1, -1)):
        pairs = sites[contains(sites, sites + step) & (ids < len(BOARD_LEDS_M) - 1)]
        pairs = pairs[contains(LAYOUT[:-1], pairs + step)]
        if not len(pairs):
            continue
        ends = [sample(top, model(pairs)), sample(top, model(pairs + step))]
        middle = sample(top, model(pairs + 0.5 * np.array(step)))
        ratios.append(np.median(middle / np.maximum(0.5 * (ends[0] + ends[1]), 1e-12)))
    if ratios and max(ratios) > MAX_BRIDGE_RATIO:
        raise BoardNotFound(f"LEDs too close to tell apart: the light between neighbours is {max(ratios):.0%} "
                            f"of theirs ({spacing:.2f} px apart)")
    return spacing


def _board_model(homography: np.ndarray):
    """Image position (px) of board sites in pitch units, from a board (metres) -> image homography."""
    pitch_m = BOARD_LEDS_M[1, 0] - BOARD_LEDS_M[0, 0]

    def model(sites: np.ndarray) -> np.ndarray:
        return apply_homography(homography, np.asarray(sites, float) * pitch_m)

    return model
