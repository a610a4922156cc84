"""Admins manage users and API keys over the API: create, list, change, disable; keys created (shown once),
listed (never their secrets) and revoked, with effect at once on this server process."""

from __future__ import annotations


def test_an_admin_creates_a_user_and_a_key_that_works_then_revokes_it(api):
    admin = api.as_admin()
    created = api.client.post("/api/v1/users", json={"name": "erin", "role": "technician",
                                                     "password": "correct horse battery"}, headers=admin)
    assert created.status_code == 201, created.text
    user = created.json()
    assert (user["role"], user["has_password"], user["disabled"]) == ("technician", True, False)
    assert created.headers["Location"] == f"/api/v1/users/{user['id']}"
    again = api.client.post("/api/v1/users", json={"name": "erin", "role": "viewer"}, headers=admin)
    assert again.status_code == 409 and "exists already" in again.json()["error"]["message"]
    assert api.client.post("/api/v1/login", json={"name": "erin", "password": "correct horse battery"}
                           ).status_code == 200

    key = api.client.post(f"/api/v1/users/{user['id']}/keys", json={"label": "lab PC", "expires_days": 30},
                          headers=admin)
    assert key.status_code == 201, key.text
    body = key.json()
    assert body["key"].startswith(f"pl_{body['prefix']}_") and body["owner"] == "erin"
    assert body["expires_at"] is not None and "jobs:run" in body["scopes"]
    erin = {"X-API-Key": body["key"]}
    assert api.client.get("/api/v1/me", headers=erin).json()["user"] == "erin"

    listed = api.client.get("/api/v1/keys", headers=admin).json()
    mine = next(k for k in listed["items"] if k["prefix"] == body["prefix"])
    assert "key" not in mine and mine["revoked_at"] is None and listed["total"] >= 1
    users = api.client.get("/api/v1/users", headers=admin).json()
    assert "erin" in [u["name"] for u in users["items"]] and "password_hash" not in users["items"][0]

    assert api.client.delete(f"/api/v1/keys/{body['prefix']}", headers=admin).status_code == 204
    assert api.client.get("/api/v1/me", headers=erin).status_code == 401  # at once, not after the cache time
    assert api.client.delete("/api/v1/keys/ffffffff", headers=admin).status_code == 404


def test_demoting_or_disabling_a_user_takes_effect_at_once(api):
    admin = api.as_admin()
    user = api.client.post("/api/v1/users", json={"name": "fred", "role": "technician"}, headers=admin).json()
    key = api.client.post(f"/api/v1/users/{user['id']}/keys", json={"label": "script"}, headers=admin).json()["key"]
    fred = {"X-API-Key": key}
    assert "rig:control" in api.client.get("/api/v1/me", headers=fred).json()["scopes"]
    demoted = api.client.patch(f"/api/v1/users/{user['id']}", json={"role": "viewer"}, headers=admin)
    assert demoted.status_code == 200 and demoted.json()["role"] == "viewer"
    assert api.client.get("/api/v1/me", headers=fred).json()["scopes"] == ["materials:read"]
    api.client.patch(f"/api/v1/users/{user['id']}", json={"disabled": True}, headers=admin)
    assert api.client.get("/api/v1/me", headers=fred).status_code == 401


def test_key_scopes_beyond_the_role_and_bad_bodies_are_422(api):
    admin = api.as_admin()
    user = api.client.post("/api/v1/users", json={"name": "gina", "role": "viewer"}, headers=admin).json()
    beyond = api.client.post(f"/api/v1/users/{user['id']}/keys", json={"label": "x", "scopes": ["admin"]},
                             headers=admin)
    assert beyond.status_code == 422 and "does not have scope(s) admin" in beyond.json()["error"]["message"]
    for body in ({"label": "x", "expires_days": 0}, {"label": ""}, {"label": "x", "extra": 1}):
        response = api.client.post(f"/api/v1/users/{user['id']}/keys", json=body, headers=admin)
        assert response.status_code == 422, body
    assert api.client.post("/api/v1/users", json={"name": "h", "role": "root"}, headers=admin).status_code == 422
    assert api.client.post("/api/v1/users/999999/keys", json={"label": "x"}, headers=admin).status_code == 404
    assert api.client.get("/api/v1/users", headers=api.headers("technician")).status_code == 403
