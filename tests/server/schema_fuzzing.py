"""The app's OpenAPI schema for schemathesis, in process, with an API key as its credential
(tests/server/test_schemathesis.py and the variants' fuzzing in test_server_variants.py)."""

from __future__ import annotations

import schemathesis

from server.app import create_app


def app_schema(settings, engine, key: str):
    """The schema served by a new app on the test database; every case sends ``key`` as a bearer."""
    schema = schemathesis.openapi.from_asgi("/openapi.json", create_app(settings, engine=engine))

    @schema.auth.auth(refresh_interval=None)
    class Key:
        def get(self, case, context):
            return key

        def set(self, case, data, context):
            case.headers = {**(case.headers or {}), "Authorization": f"Bearer {data}"}

    return schema
