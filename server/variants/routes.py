"""Routes of variants: under ``/api/v1/materials/{material_id}/variants`` and ``/api/v1/variants``."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Response

from server.auth import Principal
from server.deps import MAX_ID, Limit, MaterialDep, Offset, SessionDep, guard, json_response, requires
from server.errors import error_responses
from server.variants import service
from server.variants.schemas import (
    VariantCreate,
    VariantDraft,
    VariantPage,
    VariantPublic,
    VariantResult,
    VariantSummary,
)

router = APIRouter(tags=["variants"])

READ = requires("materials:read")
WRITE = requires("variants:write")
VariantWriter = Annotated[Principal, Depends(guard("variants:write"))]
VariantId = Annotated[int, Path(ge=1, le=MAX_ID, description="variant id")]


@router.post("/materials/{material_id}/variants", status_code=201, summary="Save an edit as a new variant",
             description="The edit applies to the material's fitted-model version `fitted_model_version` "
                         "(default the latest); `flakes_from` names another fitted model whose flakes it takes. "
                         "Saving never overwrites a variant: each edit is a new one.",
             responses=error_responses(401, 403, 404, 409, 422), response_model=VariantPublic, **WRITE)
def create_variant(material: MaterialDep, data: VariantCreate, session: SessionDep,
                   principal: VariantWriter) -> Response:
    variant_id = service.create_variant(session, material=material, data=data, created_by=principal.user_id)
    variant, version, flakes, user = service.get_variant(session, variant_id=variant_id)
    body = VariantPublic.from_row(variant, version=version, flakes_from=flakes, created_by=user)
    return json_response(body, 201, {"Location": f"/api/v1/variants/{variant_id}"})


@router.post("/materials/{material_id}/variants/preview", summary="What an edit would make, nothing saved",
             description="The colour table the edit makes of the version `fitted_model_version` (default the "
                         "latest), how many entries its chromaticity map took out of the colour triangle (brought "
                         "back in), and Delta E 2000 to the fitted model at aspecular 15, 45 and 110 degrees "
                         "(the fitted table and 0 for an edit that keeps the colours). Validated as a saved edit is; "
                         "anyone who reads materials may preview.",
             responses=error_responses(401, 403, 404, 409, 422), response_model=VariantResult, **READ)
def preview_variant(material: MaterialDep, data: VariantDraft, session: SessionDep) -> Response:
    return json_response(service.preview_edit(session, material=material, data=data))


@router.get("/materials/{material_id}/variants", summary="A material's variants, newest first",
            responses=error_responses(401, 403, 404, 422), response_model=VariantPage, **READ)
def list_variants(material: MaterialDep, session: SessionDep,
                  limit: Limit = 50, offset: Offset = 0) -> Response:
    rows, total = service.list_variants(session, material_id=material.id, limit=limit, offset=offset)
    items = [VariantSummary.from_row(v, version=version, flakes_from=flakes, created_by=user)
             for v, version, flakes, user in rows]
    return json_response(VariantPage(items=items, total=total, limit=limit, offset=offset))


@router.get("/variants/{variant_id}", summary="One variant, with its edit in full",
            responses=error_responses(401, 403, 404), response_model=VariantPublic, **READ)
def get_variant(variant_id: VariantId, session: SessionDep) -> Response:
    variant, version, flakes, user = service.get_variant(session, variant_id=variant_id)
    return json_response(VariantPublic.from_row(variant, version=version, flakes_from=flakes, created_by=user))


@router.delete("/variants/{variant_id}", status_code=204, summary="Delete a variant (its creator or an admin)",
               responses=error_responses(401, 403, 404), **WRITE)
def delete_variant(variant_id: VariantId, session: SessionDep, principal: VariantWriter) -> Response:
    service.delete_variant(session, variant_id=variant_id, principal=principal)
    return Response(status_code=204)
