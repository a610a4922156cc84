"""Server fixtures: every API test runs on SQLite (a temporary file) and on the real PostgreSQL
(the database fixtures: tests/plugins/database.py).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from api_client import Api, TestClient, make_keys

from server.app import create_app
from store.settings import Settings, get_settings


@pytest.fixture
def settings(migrated_url, tmp_path) -> Settings:
    # auth_cache_s=0: a key revoked or a user demoted in a test counts from the next request
    # (test_server_auth.py tests the cache itself).
    return get_settings(environment="test", data_dir=tmp_path, database_url=migrated_url,
                        blob_dir=tmp_path / "blobs", auth_cache_s=0)


@pytest.fixture
def api(settings, engine) -> Iterator[Api]:
    app = create_app(settings, engine=engine)
    with TestClient(app) as client:
        yield Api(client=client, keys=make_keys(engine), settings=settings)


SAMPLE_MATERIALS = {
    "silver": {"name": "Silver metallic, panel 3", "paint_code": "LY7W", "manufacturer": "Reflex",
               "tags": ["metallic", "silver"], "notes": "fine aluminium flakes"},
    "pearl": {"name": "Green-blue pearl", "paint_code": "GBP1", "manufacturer": "Chroma",
              "tags": ["pearl", "colour-shift"], "notes": "interference mica, strong flop"},
    "red": {"name": "Candy red", "paint_code": "R900", "manufacturer": "Reflex", "tags": ["solid", "red"],
            "notes": "no flakes; 100% solid tint"},
}


def _fit_body(kd: float = 0.05, *, pipeline: str = "0.1.0", bundle_sha: str = "a" * 64) -> dict:
    return {"parameters": {"kd": [kd, kd, kd], "lobes": [{"ks": 0.4, "m": 0.3, "f0": 0.9}]},
            "diagnostics": {"relative_rms": 0.03},
            "pipeline_version": pipeline,
            "provenance": {"inputs": [{"role": "bundle", "sha256": bundle_sha}], "options": {"method": "sr1"},
                           "producer": "test"}}


@pytest.fixture
def sample_materials() -> dict[str, dict]:
    """Three material bodies: silver (metallic), pearl, red (solid)."""
    return {name: dict(body) for name, body in SAMPLE_MATERIALS.items()}


@pytest.fixture
def fit_body() -> Callable[..., dict]:
    """fit_body(kd=0.05, *, pipeline="0.1.0", bundle_sha="a"*64) -> body of POST .../models."""
    return _fit_body
