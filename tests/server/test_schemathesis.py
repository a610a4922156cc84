"""schemathesis against the app's own OpenAPI schema, in process (ASGI), with an admin API key:
no 5xx, and every response conforms to the schema (status, content type, headers, body).

Left out: the live event stream (it never ends: tests/server/test_server_events.py covers it)
and the operations that talk to a rig daemon over the network (measurement control, rig status),
whose fuzzed hosts would only measure connect timeouts. Examples per operation are limited so
the whole run stays under a minute (PAINTLAB_SCHEMATHESIS_EXAMPLES=200 for a deeper run); the
seed is fixed, so a failure reproduces.
"""

from __future__ import annotations

import os
import tempfile

import pytest
from hypothesis import HealthCheck, given, settings
from schema_fuzzing import app_schema
from schemathesis.checks import positive_data_acceptance

from server.app import create_app
from store.settings import get_settings

EXAMPLES = int(os.environ.get("PAINTLAB_SCHEMATHESIS_EXAMPLES", "12"))  # more for a deeper run by hand
# Operations whose inputs are checked beyond what JSON Schema can say (a cron expression's ranges, and
# that it ever fires; a colour table's chi grid the size of its nodes): a schema-valid body may rightly get 422,
# so "valid data is accepted" does not apply.
SEMANTIC_VALIDATION = {("POST", "/api/v1/schedules"), ("PATCH", "/api/v1/schedules/{schedule_id}"),
                       ("POST", "/api/v1/materials/{material_id}/variants")}
NETWORK_OPERATIONS = {
    ("GET", "/api/v1/events"),
    ("POST", "/api/v1/measurements"),
    ("POST", "/api/v1/measurements/{measurement_id}/pause"),
    ("POST", "/api/v1/measurements/{measurement_id}/resume"),
    ("POST", "/api/v1/measurements/{measurement_id}/abort"),
    ("GET", "/api/v1/rigs/{rig_id}/status"),
}


def _operations() -> list[tuple[str, str]]:
    """Every (method, path) of the schema, read at collection from an app that connects to nothing."""
    with tempfile.TemporaryDirectory() as data_dir:
        app = create_app(get_settings(environment="test", data_dir=data_dir, check_schema=False))
        paths = app.openapi()["paths"]
        app.state.engine.dispose()
    return [(method.upper(), path) for path, operations in paths.items() for method in operations
            if (method.upper(), path) not in NETWORK_OPERATIONS]


@pytest.fixture
def api_schema(settings, engine, api):
    """The app's schema, served by a new app on the test database, with the admin key as its credential."""
    return app_schema(settings, engine, api.keys["admin"])


# SQLite by default (the API suites cover PostgreSQL); PAINTLAB_SCHEMATHESIS_BACKENDS=sqlite,postgresql for both.
BACKENDS = os.environ.get("PAINTLAB_SCHEMATHESIS_BACKENDS", "sqlite").split(",")


@pytest.mark.parametrize("backend", BACKENDS, indirect=True)
@pytest.mark.parametrize(("method", "path"), _operations(), ids=lambda value: value)
def test_operation_conforms_to_the_schema(api_schema, method, path):
    operation = api_schema[path][method]
    excluded = [positive_data_acceptance] if (method, path) in SEMANTIC_VALIDATION else []

    @given(case=operation.as_strategy(auth_storage=api_schema.auth))
    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                     HealthCheck.filter_too_much])
    def check(case):
        case.call_and_validate(excluded_checks=excluded)

    check()


# ------------------------------------------------------------------ what it found, kept fixed (both backends)


@pytest.mark.parametrize("params", [{"q": "a\x00"}, {"tag": ["ok", "b\x00"]}, {"paint_code": "\x00"},
                                    {"manufacturer": "x\x00y"}])
def test_a_nul_in_a_material_search_is_a_422_naming_the_parameter(api, params):
    response = api.client.get("/api/v1/materials", params=params, headers=api.headers("viewer"))
    assert response.status_code == 422, response.text  # PostgreSQL cannot compare text with NUL in it
    name = next(iter(params))
    assert response.json()["error"]["details"][0]["field"].startswith(f"query.{name}")


def test_the_schema_states_the_text_and_tag_rules(api):
    schemas = api.client.get("/openapi.json").json()["components"]["schemas"]
    material = schemas["MaterialCreate"]["properties"]
    assert material["name"]["pattern"] == "^[^\\u0000]*$"  # NUL-free text, as the validator enforces
    assert material["tags"]["items"]["pattern"].startswith("^\\s*[A-Za-z0-9]")  # the tag rule, any case
    assert "pattern" in schemas["ScheduleCreate"]["properties"]["cron"]
