"""Every route but health needs a credential; every role gets exactly its scopes, on every route."""

from __future__ import annotations

import datetime as dt
import json
import re
import time

import pytest
from sqlalchemy import select

from server import auth
from store import db
from store.models import ApiKey, Job, Measurement, User

PUBLIC = {("get", "/api/v1/health"), ("post", "/api/v1/login"), ("post", "/api/v1/logout")}
RESPONSE_JSON = json.dumps({"format": "paintlab-response", "version": 1, "method": "debevec", "cameras": {
    "c000": {"camera": "c000", "method": "debevec", "saturation_dn": 4095, "noise_dn": 2.0, "inverse": [[0.0]]}}})
# Routes that ask a rig daemon (resume: of the seeded failed capture, from its journal): the seeded rig's daemon
# is down, so a caller who passed auth gets this clear 503.
ASKS_THE_RIG = {("get", "/api/v1/rigs/{rig_id}/status"), ("post", "/api/v1/measurements/{measurement_id}/resume")}


@pytest.fixture
def seeded(api, engine, fit_body, sample_materials):
    """A material with one fitted model and one artifact, a rig (its daemon down) with a calibration, a failed
    measurement and its failed job, so every path can name real ids."""
    headers = api.as_admin()
    material = api.client.post("/api/v1/materials", json=sample_materials["silver"], headers=headers).json()
    api.client.post(f"/api/v1/materials/{material['id']}/models", json=fit_body(), headers=headers)
    artifact = api.client.post(f"/api/v1/materials/{material['id']}/artifacts?kind=other", content=b"abc",
                               headers=headers).json()
    rig = api.client.post("/api/v1/rigs", json={"name": "dome", "daemon_host": "127.0.0.1", "daemon_port": 9},
                          headers=headers).json()
    calibration = api.client.post(f"/api/v1/rigs/{rig['id']}/calibrations?kind=radiometric", content=RESPONSE_JSON,
                                  headers=headers).json()
    with db.session_scope(engine) as session:
        measurement = Measurement(material_id=material["id"], rig_id=rig["id"], state="failed", error="test")
        session.add(measurement)
        session.flush()
        job = Job(key="k" * 64, kind="fit", state="failed", measurement_id=measurement.id, error="test")
        session.add(job)
        session.flush()
        ids = {"measurement_id": measurement.id, "job_id": job.id}
    return {"material_id": material["id"], "version": 1, "artifact_id": artifact["id"], "rig_id": rig["id"],
            "calibration_id": calibration["id"], **ids}


def operations(api) -> list[tuple[str, str, list[str] | None]]:
    spec = api.client.get("/openapi.json").json()
    return [(method, path, op.get("x-required-scopes")) for path, ops in spec["paths"].items()
            for method, op in ops.items()]


def call(api, method: str, path: str, ids: dict, headers: dict | None = None):
    url = re.sub(r"\{(\w+)\}", lambda m: str(ids.get(m.group(1), 999999)), path)
    kwargs = {"headers": headers or {}}
    if path.endswith("/artifacts") and method == "post":
        url += "?kind=other"
        kwargs["content"] = b"payload"
    elif path.endswith("/calibrations") and method == "post":
        url += "?kind=radiometric"
        kwargs["content"] = RESPONSE_JSON.encode()
    elif method in ("post", "put", "patch"):
        kwargs["json"] = {}
    return api.client.request(method.upper(), url, **kwargs)


def test_every_route_but_health_declares_its_scope(api):
    for method, path, scopes in operations(api):
        if (method, path) in PUBLIC:
            assert scopes is None
        else:
            assert scopes is not None, f"{method.upper()} {path} declares no x-required-scopes"
            assert set(scopes) <= set(auth.SCOPES)


def test_health_needs_no_credential(api):
    response = api.client.get("/api/v1/health")
    assert response.status_code == 200
    body = response.json()
    assert body["status"] == "ok" and body["database"]["reachable"] is True
    assert body["database"]["schema_revision"] == db.head_revision()


def test_every_route_refuses_without_a_credential(api, seeded):
    for method, path, _scopes in operations(api):
        if (method, path) in PUBLIC:
            continue
        response = call(api, method, path, seeded)
        assert response.status_code == 401, f"{method.upper()} {path}: {response.status_code}"
        assert response.json()["error"]["code"] == "unauthenticated"
        assert response.headers["WWW-Authenticate"] == "Bearer"


@pytest.mark.parametrize("role", auth.ROLES)
def test_every_route_enforces_its_scope_for_every_role(api, seeded, role):
    for method, path, scopes in operations(api):
        if (method, path) in PUBLIC:
            continue
        response = call(api, method, path, seeded, api.headers(role))
        allowed = set(scopes or ()) <= auth.ROLE_SCOPES[role]
        where = f"{role}: {method.upper()} {path} -> {response.status_code} {response.text[:200]}"
        if allowed and (method, path) in ASKS_THE_RIG:
            assert response.status_code == 503 and response.json()["error"]["code"] == "rig_unreachable", where
        elif allowed:
            assert response.status_code not in (401, 403) and response.status_code < 500, where
        else:
            assert response.status_code == 403, where
            error = response.json()["error"]
            assert error["code"] == "forbidden" and scopes[0] in error["message"], where


def test_auth_is_checked_before_ids_are_looked_up(api):
    assert api.client.get("/api/v1/materials/999999").status_code == 401
    assert api.client.get("/api/v1/materials/999999", headers=api.headers("viewer")).status_code == 404
    assert api.client.post("/api/v1/materials/999999/models", json={}, headers=api.headers("viewer")).status_code \
        == 403


def test_the_key_is_accepted_as_bearer_or_x_api_key(api):
    me = api.client.get("/api/v1/me", headers={"X-API-Key": api.keys["technician"]}).json()
    assert me == {"user": "technician-user", "role": "technician", "scopes": sorted(auth.ROLE_SCOPES["technician"])}
    assert api.client.get("/api/v1/me", headers=api.headers("viewer")).json()["role"] == "viewer"


@pytest.mark.parametrize("key", ["nonsense", "pl_zzzzzzzz_secret", "pl_0123abcd_", "Bearer", "pl_0123abcd_wrong"])
def test_malformed_or_unknown_keys_are_refused(api, key):
    response = api.client.get("/api/v1/materials", headers={"Authorization": f"Bearer {key}"})
    assert response.status_code == 401
    assert "not valid" in response.json()["error"]["message"]


def test_a_wrong_secret_with_a_real_prefix_is_refused(api):
    _, prefix, _ = api.keys["admin"].split("_", 2)
    response = api.client.get("/api/v1/materials", headers={"X-API-Key": f"pl_{prefix}_{'x' * 43}"})
    assert response.status_code == 401


def test_revoked_expired_and_disabled_keys_are_refused(api, engine):
    headers = api.headers("viewer")
    assert api.client.get("/api/v1/materials", headers=headers).status_code == 200
    with db.session_scope(engine) as session:
        auth.revoke_api_key(session, prefix=api.keys["viewer"].split("_")[1])
    assert api.client.get("/api/v1/materials", headers=headers).status_code == 401

    with db.session_scope(engine) as session:
        user = session.scalar(select(User).where(User.name == "designer-user"))
        _, expired = auth.create_api_key(session, owner=user, name="old",
                                         expires_at=db.utcnow() - dt.timedelta(seconds=1))
        user = session.scalar(select(User).where(User.name == "technician-user"))
        user.disabled = True
    assert api.client.get("/api/v1/materials", headers={"X-API-Key": expired}).status_code == 401
    assert api.client.get("/api/v1/materials", headers=api.headers("technician")).status_code == 401


def test_checked_keys_are_trusted_for_the_cache_time_then_read_again(api, engine):
    """With the cache on (the served default), a revocation done elsewhere takes effect within
    ``auth_cache_s``; an entry never outlives its key's expiry; a bad key is never cached."""
    now = [1000.0]
    cache = api.client.app.state.key_cache = auth.KeyCache(5.0, clock=lambda: now[0])
    client, viewer = api.client, api.headers("viewer")
    assert client.get("/api/v1/materials", headers=viewer).status_code == 200  # the app's first request: warm
    with db.session_scope(engine) as session:
        user = session.scalar(select(User).where(User.name == "designer-user"))
        _, short = auth.create_api_key(session, owner=user, name="short",
                                       expires_at=db.utcnow() + dt.timedelta(seconds=0.5))
    assert client.get("/api/v1/materials", headers={"X-API-Key": short}).status_code == 200
    with db.session_scope(engine) as session:
        auth.revoke_api_key(session, prefix=api.keys["viewer"].split("_")[1])
    now[0] += 4.0
    assert client.get("/api/v1/materials", headers=viewer).status_code == 200  # trusted from the cache
    time.sleep(0.6)  # past the short key's expiry, well within the cache time
    assert client.get("/api/v1/materials", headers={"X-API-Key": short}).status_code == 401
    now[0] += 1.5
    assert client.get("/api/v1/materials", headers=viewer).status_code == 401  # read again: revoked
    wrong = {"X-API-Key": api.keys["admin"][:-4] + "xxxx"}
    assert client.get("/api/v1/materials", headers=wrong).status_code == 401
    assert client.get("/api/v1/materials", headers=wrong).status_code == 401
    assert len(cache._entries) == 2  # the viewer's and the short key: a wrong secret is never kept


def test_demoting_a_user_narrows_their_existing_keys(api, engine, sample_materials):
    headers = api.headers("technician")
    assert api.client.post("/api/v1/materials", json=sample_materials["red"], headers=headers).status_code == 201
    with db.session_scope(engine) as session:
        session.scalar(select(User).where(User.name == "technician-user")).role = "viewer"
    assert api.client.post("/api/v1/materials", json=sample_materials["red"], headers=headers).status_code == 403
    assert api.client.get("/api/v1/materials", headers=headers).status_code == 200


def test_keys_are_stored_hashed_and_restricted_keys_stay_restricted(engine):
    with db.session_scope(engine) as session:
        user = auth.get_or_create_user(session, name="worker-1", role="technician")
        row, key = auth.create_api_key(session, owner=user, name="worker", scopes=["materials:read"])
        prefix, secret = auth.split_key(key)
        stored = session.scalar(select(ApiKey).where(ApiKey.prefix == prefix))
        assert secret not in (stored.secret_sha256, stored.prefix, stored.name)
        principal = auth.authenticate_key(session, key)
        assert principal.scopes == {"materials:read"}
        with pytest.raises(auth.AuthError, match="does not have scope"):
            auth.create_api_key(session, owner=user, name="x", scopes=["admin"])
        with pytest.raises(auth.AuthError, match="unknown scope"):
            auth.create_api_key(session, owner=user, name="x", scopes=["everything"])
        with pytest.raises(auth.AuthError, match="valid roles: viewer, designer, technician, admin"):
            auth.get_or_create_user(session, name="root", role="root")


def test_password_hashes_verify_and_differ_per_salt():
    stored = auth.hash_password("correct horse")
    assert stored.startswith("scrypt$") and "correct horse" not in stored
    assert auth.verify_password("correct horse", stored)
    assert not auth.verify_password("wrong", stored)
    assert stored != auth.hash_password("correct horse")
    assert not auth.verify_password("x", "garbage")
