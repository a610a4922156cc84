"""The OpenAPI schema: every collection answers one page shape, {items, total, limit, offset} (docs/api.md,
"Lists"), read off the schema so that a new list route answering a bare array fails here; and web/openapi.json,
which the dashboard's types are generated from where no Python is at hand (the Docker image), is the current one."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from server.openapi_dump import openapi_schema

COMMITTED = Path(__file__).resolve().parents[2] / "web" / "openapi.json"

@pytest.fixture(scope="module")
def schema() -> dict:
    return openapi_schema()


def _ok_schema(operation: dict) -> dict:
    return operation["responses"].get("200", {}).get("content", {}).get("application/json", {}).get("schema", {})


def test_every_list_route_answers_a_page(schema):
    arrays = {path for path, operations in schema["paths"].items()
              if "get" in operations and _ok_schema(operations["get"]).get("type") == "array"}
    assert not arrays, f"list routes answering a bare array instead of a page: {sorted(arrays)}"
    components = schema["components"]["schemas"]
    refs = {path: _ok_schema(operations["get"]).get("$ref", "") for path, operations in schema["paths"].items()
            if "get" in operations}
    pages = {path: ref.rsplit("/", 1)[1] for path, ref in refs.items() if ref.endswith("Page")}
    assert {"/api/v1/rigs", "/api/v1/schedules", "/api/v1/materials", "/api/v1/jobs",
            "/api/v1/materials/{material_id}/models", "/api/v1/materials/{material_id}/artifacts",
            "/api/v1/rigs/{rig_id}/calibrations"} <= set(pages)
    for path, name in pages.items():
        page = components[name]
        assert set(page["properties"]) == set(page["required"]) == {"items", "total", "limit", "offset"}, path
        assert page["properties"]["items"]["type"] == "array", path
        parameters = {p["name"] for p in schema["paths"][path]["get"].get("parameters", [])}
        assert {"limit", "offset"} <= parameters, path


def test_the_committed_schema_of_the_dashboard_is_current(schema):
    assert json.loads(COMMITTED.read_text(encoding="utf-8")) == schema, \
        "web/openapi.json is behind the server: run `.venv/bin/python -m server.openapi_dump web/openapi.json` " \
        "(npm run build does) and commit it"
