"""Service functions of variants (keyword-only, the session first). A variant is never changed: a new edit is
a new row; only its creator or an admin deletes one."""

from __future__ import annotations

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session, aliased

from server.auth import Principal
from server.errors import ApiError
from server.materials.service import get_fitted_model, latest_version
from server.variants.schemas import ModelRef, VariantCreate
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


def create_variant(session: Session, *, material: Material, data: VariantCreate, created_by: int | None) -> int:
    """Store the edit as a new variant of the material's version ``data.fitted_model_version`` (default the
    latest); 404 for a version or ``flakes_from`` model that does not exist, 409 if the material has no fit yet.
    Returns the new variant's id."""
    version = data.fitted_model_version
    if version is None:
        version = latest_version(session, material_id=material.id)
        if version is None:
            raise ApiError(409, f"material {material.id} has no fitted model yet: a variant edits one, so fit "
                                f"it first (POST /api/v1/materials/{material.id}/models)")
    edited = get_fitted_model(session, material_id=material.id, version=version)
    flakes_id = None
    if data.flakes_from is not None:
        ref = data.flakes_from
        if session.get(Material, ref.material_id) is None:
            raise ApiError(404, f"flakes_from: no material with id {ref.material_id}")
        flakes_id = get_fitted_model(session, material_id=ref.material_id, version=ref.version).id
    row = Variant(material_id=material.id, fitted_model_id=edited.id, flakes_from_id=flakes_id, name=data.name,
                  edit=data.edit.model_dump(mode="json"), created_by=created_by)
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
