"""Every collection answers one page shape, {items, total, limit, offset} (docs/api.md, "Lists"): read off the
OpenAPI schema, so a new list route that answers a bare array fails here."""

from __future__ import annotations

import pytest

from server.openapi_dump import openapi_schema

# Read whole (small, per parent): a material's models and artifacts, a rig's calibrations.
ARRAYS = {"/api/v1/materials/{material_id}/models", "/api/v1/materials/{material_id}/artifacts",
          "/api/v1/rigs/{rig_id}/calibrations"}


@pytest.fixture(scope="module")
def schema() -> dict:
    return openapi_schema()


def _ok_schema(operation: dict) -> dict:
    return operation["responses"].get("200", {}).get("content", {}).get("application/json", {}).get("schema", {})


def test_every_list_route_answers_a_page(schema):
    arrays = {path for path, operations in schema["paths"].items()
              if "get" in operations and _ok_schema(operations["get"]).get("type") == "array"}
    assert arrays == ARRAYS
    components = schema["components"]["schemas"]
    refs = {path: _ok_schema(operations["get"]).get("$ref", "") for path, operations in schema["paths"].items()
            if "get" in operations}
    pages = {path: ref.rsplit("/", 1)[1] for path, ref in refs.items() if ref.endswith("Page")}
    assert {"/api/v1/rigs", "/api/v1/schedules", "/api/v1/materials", "/api/v1/jobs"} <= set(pages)
    for path, name in pages.items():
        page = components[name]
        assert set(page["properties"]) == set(page["required"]) == {"items", "total", "limit", "offset"}, path
        assert page["properties"]["items"]["type"] == "array", path
        parameters = {p["name"] for p in schema["paths"][path]["get"].get("parameters", [])}
        assert {"limit", "offset"} <= parameters, path
