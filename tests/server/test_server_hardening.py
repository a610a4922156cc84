"""Odd bytes that used to be 500s (each now a 4xx that names what is wrong), and the security headers."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from store import db
from store.models import Job, Material, Measurement


def test_a_nul_in_a_dashboard_path_is_a_400(api):
    response = api.client.get("/index.html%00.txt")
    assert response.status_code == 400, response.text
    assert "NUL" in response.json()["error"]["message"]


def test_a_non_ascii_session_cookie_is_a_401(api):
    response = api.client.get("/api/v1/me", headers={"Cookie": "paintlab_session=a.\u00e9".encode("latin-1")})
    assert response.status_code == 401, response.text


@pytest.mark.parametrize(("where", "field"), [
    (lambda body: body["parameters"].update(name="\ud800"), "parameters"),
    (lambda body: body["parameters"].update({"\udfff": 1}), "parameters"),
    (lambda body: body["diagnostics"].update(note=["ok", "x\ud800y"]), "diagnostics"),
    (lambda body: body["provenance"].update(producer="fit \ud800"), "provenance.producer"),
    (lambda body: body["provenance"]["options"].update(method="\ud800"), "provenance.options"),
    (lambda body: body.update(pipeline_version="0.\ud800"), "pipeline_version"),
])
def test_a_lone_surrogate_in_a_fitted_model_is_a_422_naming_the_field(api, sample_materials, fit_body, where,
                                                                       field):
    created = api.client.post("/api/v1/materials", json=sample_materials["silver"], headers=api.as_admin()).json()
    body = fit_body()
    where(body)
    response = api.client.post(f"/api/v1/materials/{created['id']}/models", content=json.dumps(body),  # as \\ud800
                               headers={**api.as_admin(), "Content-Type": "application/json"})
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert "surrogate" in error["message"] or "unicode" in error["message"]
    assert any(d["field"].startswith(f"body.{field}") for d in error["details"]), error


def test_every_response_has_the_security_headers(api):
    for path in ("/", "/api/v1/health", "/api/v1/materials", "/docs", "/no/such/page"):
        headers = api.client.get(path).headers
        assert headers["x-content-type-options"] == "nosniff", path
        assert headers["x-frame-options"] == "DENY", path
        assert "frame-ancestors 'none'" in headers["content-security-policy"], path
        assert "strict-transport-security" not in headers  # development: plain HTTP on loopback
    assert "script-src 'self';" in api.client.get("/").headers["content-security-policy"]


def test_production_adds_hsts(settings, engine):
    production = settings.model_copy(update={"environment": "production"})
    with TestClient(create_app(production, engine=engine)) as client:
        assert client.get("/api/v1/health").headers["strict-transport-security"].startswith("max-age=31536000")


def test_options_lists_every_method_of_the_path_and_head_works_like_get(api, sample_materials):
    options = api.client.options("/api/v1/materials")
    assert options.status_code == 204
    assert options.headers["allow"] == "GET, HEAD, OPTIONS, POST"
    wrong = api.client.put("/api/v1/materials", headers=api.as_admin())
    assert wrong.status_code == 405 and wrong.headers["allow"] == "GET, HEAD, OPTIONS, POST"
    created = api.client.post("/api/v1/materials", json=sample_materials["silver"], headers=api.as_admin()).json()
    artifact = api.client.post(f"/api/v1/materials/{created['id']}/artifacts?kind=other", content=b"12345",
                               headers=api.as_admin()).json()
    head = api.client.head(f"/api/v1/artifacts/{artifact['id']}/content", headers=api.headers("viewer"))
    assert head.status_code == 200 and head.content == b""
    assert head.headers["content-length"] == "5" and head.headers["etag"] == f'"{artifact["sha256"]}"'
    assert api.client.options("/api/v1/no/such/route").status_code in (404, 405)


def test_paths_and_tracebacks_are_for_those_who_run_the_rig_and_the_jobs(api, engine):
    trace = ('Traceback (most recent call last):\n  File "/srv/paintlab/workers/stages.py", line 12, in run\n'
             '    fit(bundle)\nValueError: the bundle has no valid pixels\n')
    with db.session_scope(engine) as session:
        material = Material(name="exposed")
        session.add(material)
        session.flush()
        measurement = Measurement(material_id=material.id, state="failed", capture_path="/data/captures/m-1")
        session.add(measurement)
        session.flush()
        job = Job(key="e" * 64, kind="fit", state="failed", measurement_id=measurement.id, payload={},
                  error="ValueError: the bundle has no valid pixels",
                  log=f"[10:00:00] started\n{trace}[10:00:05] failed: the bundle has no valid pixels\n")
        session.add(job)
        session.flush()
        ids = measurement.id, job.id
    for role, sees in (("viewer", False), ("designer", False), ("technician", True), ("admin", True)):
        headers = api.headers(role)
        listed = api.client.get("/api/v1/measurements", headers=headers).json()["items"][0]
        detail = api.client.get(f"/api/v1/measurements/{ids[0]}", headers=headers).json()
        assert (listed["capture_path"], detail["capture_path"]) == (("/data/captures/m-1",) * 2 if sees
                                                                    else (None, None)), role
        log = api.client.get(f"/api/v1/jobs/{ids[1]}", headers=headers).json()["log"]
        assert ("/srv/paintlab" in log) is sees, role
        assert "ValueError: the bundle has no valid pixels" in log and "failed: the bundle" in log
        if not sees:
            assert "(a traceback: shown to technicians and admins)" in log and "File " not in log


def test_an_unknown_query_parameter_is_a_422_naming_it(api):
    viewer = api.headers("viewer")
    typo = api.client.get("/api/v1/materials?manufacturor=acme&limit=5", headers=viewer)
    assert typo.status_code == 422, typo.text
    error = typo.json()["error"]
    assert "manufacturor" in error["message"] and error["details"][0]["field"] == "query.manufacturor"
    assert api.client.get("/api/v1/materials?manufacturer=acme&limit=5", headers=viewer).status_code == 200
    assert api.client.head("/api/v1/materials?bogus=1", headers=viewer).status_code == 422
    assert api.client.get("/no/such/page?anything=1").status_code == 200  # the dashboard's, not the API's


def test_materials_and_model_versions_have_etags_and_answer_304(api, sample_materials, fit_body):
    viewer, admin = api.headers("viewer"), api.as_admin()
    material = api.client.post("/api/v1/materials", json=sample_materials["silver"], headers=admin).json()
    api.client.post(f"/api/v1/materials/{material['id']}/models", json=fit_body(), headers=admin)
    version = api.client.get(f"/api/v1/materials/{material['id']}/models/1", headers=viewer)
    assert version.status_code == 200 and version.json()["version"] == 1
    assert version.headers["cache-control"] == "private, max-age=31536000, immutable"
    etag = version.headers["etag"]
    again = api.client.get(f"/api/v1/materials/{material['id']}/models/1", headers={**viewer, "If-None-Match": etag})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == etag
    first = api.client.get(f"/api/v1/materials/{material['id']}", headers=viewer)
    assert first.headers["cache-control"] == "private, no-cache"
    unchanged = api.client.get(f"/api/v1/materials/{material['id']}",
                               headers={**viewer, "If-None-Match": first.headers["etag"]})
    assert unchanged.status_code == 304
    api.client.post(f"/api/v1/materials/{material['id']}/models", json=fit_body(kd=0.07), headers=admin)
    changed = api.client.get(f"/api/v1/materials/{material['id']}",
                             headers={**viewer, "If-None-Match": first.headers["etag"]})
    assert changed.status_code == 200 and changed.json()["latest_model"]["version"] == 2
    assert changed.headers["etag"] != first.headers["etag"]
