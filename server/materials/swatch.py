"""The colour swatch of each listed material: its latest fitted model's colour at aspecular 15, 45 and 110 degrees.

Evaluated from the stored model's ``brdf`` and ``colour_table`` (the rest of its parameters is
not read): about 1.3 ms a model (loading the colour table dominates; three directions), kept by
the model's ``parameters_sha256`` (content-addressed, so never stale) for the next page. Measured
through ``paintlab serve`` on SQLite (a shared, busy machine): a page of 50 answered in 84 ms the
first time, 12 ms after, against 13 ms for 50 materials without a model: not work for the queue.
A failed fit (no ``brdf``) or one whose parameters do not load has no swatch.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Iterable

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from carpaint import colour_table
from carpaint.brdf import CookTorrance
from carpaint.multiangle import ASPECULAR_DEG, display_colours, hex_colours, radiance_factors
from server.materials.schemas import SwatchColour
from store.models import FittedModel

log = logging.getLogger(__name__)

CACHE_SIZE = 4096  # swatches kept, by parameters_sha256: ~1 kB each


class _SwatchCache:
    """The swatches of models seen, least recently used first out; shared by the server's request threads."""

    def __init__(self, size: int) -> None:
        self._size = size
        self._items: OrderedDict[str, list[SwatchColour] | None] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, sha256: str) -> tuple[bool, list[SwatchColour] | None]:
        with self._lock:
            if sha256 not in self._items:
                return False, None
            self._items.move_to_end(sha256)
            return True, self._items[sha256]

    def put(self, sha256: str, swatch: list[SwatchColour] | None) -> None:
        with self._lock:
            self._items[sha256] = swatch
            self._items.move_to_end(sha256)
            while len(self._items) > self._size:
                self._items.popitem(last=False)


_cache = _SwatchCache(CACHE_SIZE)


def swatch_of(brdf: object, table: object) -> list[SwatchColour] | None:
    """The swatch of a model's ``brdf`` and ``colour_table`` (as FIT.json writes them); None if either is missing
    or does not load."""
    if not isinstance(brdf, dict) or not isinstance(table, dict):
        return None
    try:
        ct = CookTorrance.from_json(brdf)
        chi = colour_table.from_json(table)
        factors = radiance_factors(lambda wi, wo: chi(wi, wo) * ct(wi, wo)[..., None])
    except (KeyError, TypeError, ValueError) as error:
        log.warning("no swatch: the model's brdf or colour table does not load (%s)", error)
        return None
    if not np.all(np.isfinite(factors)):
        return None
    return [SwatchColour(aspecular_deg=angle, radiance_factor=[round(float(v), 6) for v in rgb], hex=code)
            for angle, rgb, code in zip(ASPECULAR_DEG, factors, hex_colours(display_colours(factors)), strict=True)]


def latest_swatches(session: Session, *, material_ids: Iterable[int]) -> dict[int, list[SwatchColour] | None]:
    """The swatch of each material's latest fitted model (materials without one are left out): one query for the
    models' hashes, and one for the parameters of those not seen before."""
    ids = list(material_ids)
    if not ids:
        return {}
    latest = (select(FittedModel.material_id, func.max(FittedModel.version).label("version"))
              .where(FittedModel.material_id.in_(ids)).group_by(FittedModel.material_id).subquery())
    joined = (FittedModel.material_id == latest.c.material_id) & (FittedModel.version == latest.c.version)
    hashes = {material_id: sha256 for material_id, sha256 in session.execute(
        select(FittedModel.material_id, FittedModel.parameters_sha256).join(latest, joined))}
    out: dict[int, list[SwatchColour] | None] = {}
    for material_id, sha256 in hashes.items():
        found, swatch = _cache.get(sha256)
        if found:
            out[material_id] = swatch
    missing = [material_id for material_id in hashes if material_id not in out]
    if missing:
        rows = session.execute(select(FittedModel.material_id, FittedModel.parameters["brdf"],
                                      FittedModel.parameters["colour_table"])
                               .join(latest, joined).where(FittedModel.material_id.in_(missing)))
        for material_id, brdf, table in rows:
            out[material_id] = swatch_of(brdf, table)
            _cache.put(hashes[material_id], out[material_id])
    return out
