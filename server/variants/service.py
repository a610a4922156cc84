"""Service functions of variants (keyword-only, the session first). A variant is never changed: a new edit is
a new row; only its creator or an admin deletes one."""

from __future__ import annotations

import numpy as np
from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session, aliased

from carpaint import colour_table, recolour
from carpaint.brdf import CookTorrance
from carpaint.multiangle import ASPECULAR_DEG
from server.auth import Principal
from server.errors import ApiError
from server.materials.service import get_fitted_model, latest_version
from server.variants.schemas import DeltaE, ModelRef, VariantCreate, VariantDraft, VariantEdit, VariantResult
from store.models import FittedModel, Material, User, Variant

# A variant with what its responses show: its model's version, the flakes' model, the creator's name.
VariantRow = tuple[Variant, int, ModelRef | None, str | None]

_Edited = aliased(FittedModel)
_Flakes = aliased(FittedModel)


def _with_references() -> Select:
    return (select(Variant, _Edited.version, _Flakes.material_id, _Flakes.version, User.name)
            .join(_Edited, _Edited.id == Variant.fitted_model_id)
            .outerjoin(_Flakes, _Flakes.id == Variant.flakes_from_id)
            .outerjoin(User, User.id == Variant.created_by))


def _row(result) -> VariantRow:
    variant, version, flakes_material, flakes_version, user = result
    flakes = None if flakes_material is None else ModelRef(material_id=flakes_material, version=flakes_version)
    return variant, version, flakes, user


def edited_version(session: Session, *, material: Material, version: int | None) -> FittedModel:
    """The fitted-model version an edit applies to (default the latest); 404 if it does not exist, 409 if the
    material has no fit yet."""
    if version is None:
        version = latest_version(session, material_id=material.id)
        if version is None:
            raise ApiError(409, f"material {material.id} has no fitted model yet: a variant edits one, so fit "
                                f"it first (POST /api/v1/materials/{material.id}/models)")
    return get_fitted_model(session, material_id=material.id, version=version)


def edit_result(model: FittedModel, edit: VariantEdit, *, unchanged: bool = False) -> VariantResult | None:
    """What ``edit`` makes of ``model``'s colours (``carpaint.recolour``): its colour table (the edited one if
    given, else the fitted one) with the chromaticity map applied, entries brought into gamut, and Delta E 2000
    to the fitted model at the aspecular angles; for an edit with neither a table nor a map None (or, with
    ``unchanged``, the fitted table with a difference of 0). A few
    milliseconds for a half-diff table; a scattered one is tetrahedralised once for its three directions. A
    model without a BRDF and colour table that load (a failed fit, a hand-made record) has no Delta E, and a map
    on its fitted colours is a 409."""
    if edit.colour_table is None and edit.chromaticity_map is None and not unchanged:
        return None
    parameters = model.parameters or {}
    try:
        brdf = CookTorrance.from_json(parameters["brdf"])
        fitted = colour_table.from_json(parameters["colour_table"])
    except (KeyError, TypeError, ValueError) as error:
        if edit.colour_table is None:
            raise ApiError(409, f"fitted-model version {model.version} has no colour table and BRDF to edit "
                                f"({error}): fit the material again") from None
        brdf = fitted = None
    table = fitted if edit.colour_table is None else colour_table.from_json(edit.colour_table.model_dump())
    out_of_gamut = 0
    if edit.chromaticity_map is not None:
        done = recolour.recolour_table(table, np.asarray(edit.chromaticity_map.matrix))
        table, out_of_gamut = done.table, done.out_of_gamut
    delta_e = None
    if brdf is not None:
        delta = recolour.delta_e_at_angles(lambda wi, wo: fitted(wi, wo) * brdf(wi, wo)[..., None],
                                           lambda wi, wo: table(wi, wo) * brdf(wi, wo)[..., None])
        delta_e = [DeltaE(aspecular_deg=a, delta_e_2000=round(float(d), 6))
                   for a, d in zip(ASPECULAR_DEG, delta, strict=True)]
    return VariantResult(colour_table=table.to_json(), entries=int(np.prod(table.values.shape[:-1])),
                         out_of_gamut_entries=out_of_gamut, delta_e=delta_e)


def preview_edit(session: Session, *, material: Material, data: VariantDraft) -> VariantResult:
    """``edit_result`` of a draft (an edit keeping the fitted colours too), nothing stored."""
    model = edited_version(session, material=material, version=data.fitted_model_version)
    result = edit_result(model, data.edit, unchanged=True)
    assert result is not None  # unchanged=True always gives one
    return result


def create_variant(session: Session, *, material: Material, data: VariantCreate, created_by: int | None) -> int:
    """Store the edit as a new variant of the material's version ``data.fitted_model_version`` (default the
    latest), with what it makes (``edit_result``); 404 for a version or ``flakes_from`` model that does not
    exist, 409 if the material has no fit yet. Returns the new variant's id."""
    edited = edited_version(session, material=material, version=data.fitted_model_version)
    result = edit_result(edited, data.edit)
    flakes_id = None
    if data.flakes_from is not None:
        ref = data.flakes_from
        if session.get(Material, ref.material_id) is None:
            raise ApiError(404, f"flakes_from: no material with id {ref.material_id}")
        flakes_id = get_fitted_model(session, material_id=ref.material_id, version=ref.version).id
    row = Variant(material_id=material.id, fitted_model_id=edited.id, flakes_from_id=flakes_id, name=data.name,
                  edit=data.edit.model_dump(mode="json"), created_by=created_by,
                  result=None if result is None else result.model_dump(mode="json"))
    session.add(row)
    session.commit()
    return row.id


def list_variants(session: Session, *, material_id: int, limit: int = 50,
                  offset: int = 0) -> tuple[list[VariantRow], int]:
    """The material's variants, newest first, and how many it has."""
    total = session.scalar(select(func.count(Variant.id)).where(Variant.material_id == material_id)) or 0
    query = (_with_references().where(Variant.material_id == material_id)
             .order_by(Variant.created_at.desc(), Variant.id.desc()).limit(limit).offset(offset))
    return [_row(result) for result in session.execute(query).all()], total


def get_variant(session: Session, *, variant_id: int) -> VariantRow:
    result = session.execute(_with_references().where(Variant.id == variant_id)).first()
    if result is None:
        raise ApiError(404, f"no variant with id {variant_id}")
    return _row(result)


def delete_variant(session: Session, *, variant_id: int, principal: Principal) -> None:
    """Delete a variant: its creator may, and an admin; anyone else gets 403."""
    row = session.get(Variant, variant_id)
    if row is None:
        raise ApiError(404, f"no variant with id {variant_id}")
    if row.created_by != principal.user_id and "admin" not in principal.scopes:
        raise ApiError(403, f"variant {variant_id} was saved by another user: only its creator or an admin may "
                            f"delete it")
    session.delete(row)
    session.commit()
