"""Odd bytes that used to be 500s: each is a 4xx that names what is wrong, on both databases."""

from __future__ import annotations

import json

import pytest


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
