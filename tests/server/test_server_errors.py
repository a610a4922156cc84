"""Errors are JSON with a clear message and never a stack trace; an unreachable database is a 503."""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time

import live_server as live_servers
import pytest
from fastapi.testclient import TestClient

from server.app import create_app
from store import db
from store.models import Job
from workers.config import worker_settings
from workers.queue.backends import HEALTH_CACHE_S


def assert_error(response, status: int, code: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["Content-Type"].startswith("application/json")
    assert "Traceback" not in response.text and 'File "' not in response.text
    body = response.json()
    assert set(body) == {"error"} and body["error"]["code"] == code and body["error"]["message"]
    return body["error"]


def test_unknown_route_and_method(api):
    error = assert_error(api.client.get("/api/v2/materials"), 404, "not_found")
    assert "/api/v1" in error["message"]
    error = assert_error(api.client.delete("/api/v1/health"), 405, "method_not_allowed")
    assert "DELETE" in error["message"]


def test_validation_errors_name_the_fields(api):
    response = api.client.post("/api/v1/materials", content=b"{not json", headers=api.headers("admin",
                               **{"Content-Type": "application/json"}))
    assert_error(response, 422, "validation_error")
    response = api.client.get("/api/v1/materials/abc", headers=api.headers("viewer"))
    error = assert_error(response, 422, "validation_error")
    assert "path.material_id" in error["message"]


def test_an_unexpected_error_is_a_500_with_an_incident_id(api, caplog):
    app = api.client.app

    @app.get("/api/v1/boom")
    def boom() -> dict:
        raise ZeroDivisionError("secret internals")

    client = TestClient(app)  # nothing is raised past the app: the error is answered and logged, once
    with caplog.at_level(logging.INFO):
        error = assert_error(client.get("/api/v1/boom"), 500, "internal_error")
    assert "secret internals" not in error["message"] and "incident" in error["message"]
    incident = error["message"].split("incident ")[1].split()[0]
    tracebacks = [r for r in caplog.records if r.exc_info]
    assert len(tracebacks) == 1 and incident in tracebacks[0].getMessage()


def test_a_client_that_leaves_mid_upload_is_one_info_line_not_a_500(api, settings, engine, sample_materials,
                                                                      caplog):
    material = api.client.post("/api/v1/materials", json=sample_materials["red"], headers=api.as_admin()).json()
    server = live_servers.start(create_app(settings, engine=engine))
    try:
        host, port = server.url.removeprefix("http://").split(":")
        with caplog.at_level(logging.INFO), socket.create_connection((host, int(port))) as sock:
            sock.sendall(f"POST /api/v1/materials/{material['id']}/artifacts?kind=other HTTP/1.1\r\nHost: t\r\n"
                         f"Authorization: {api.as_admin()['Authorization']}\r\nContent-Length: 100000\r\n\r\n"
                         .encode() + b"x" * 1000)
            time.sleep(0.5)
            sock.close()
            deadline = time.monotonic() + 10
            while not any("disconnected" in r.getMessage() for r in caplog.records):
                assert time.monotonic() < deadline, [r.getMessage() for r in caplog.records]
                time.sleep(0.05)
    finally:
        server.stop()
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], [r.getMessage() for r in caplog.records]


@pytest.fixture
def unreachable(api, backend, tmp_path):
    """Point the running app at a database that is not there."""
    url = {"sqlite": f"sqlite:///{tmp_path / 'no-such-dir' / 'paintlab.db'}",
           "postgresql": "postgresql+psycopg://postgres@127.0.0.1:1/test"}[backend]
    app = api.client.app
    good = app.state.engine, app.state.sessions
    app.state.engine = db.make_engine(url, connect_timeout_s=1)
    app.state.sessions = db.session_factory(app.state.engine)
    yield api
    app.state.engine.dispose()
    app.state.engine, app.state.sessions = good


def test_unreachable_database_is_503_with_a_clear_message(unreachable, sample_materials):
    api = unreachable
    for method, path, body in (("GET", "/api/v1/materials", None), ("GET", "/api/v1/materials/1", None),
                               ("POST", "/api/v1/materials", sample_materials["red"])):
        response = api.client.request(method, path, json=body, headers=api.headers("admin"))
        error = assert_error(response, 503, "database_unavailable")
        assert "database is unreachable" in error["message"] and "127.0.0.1:1" not in error["message"]
        assert response.headers["Retry-After"] == "5"


def test_health_reports_an_unreachable_database_and_logs_why(unreachable, caplog):
    with caplog.at_level(logging.WARNING, logger="paintlab.server"):
        response = unreachable.client.get("/api/v1/health")
    assert response.status_code == 503
    body = response.json()
    assert body["status"] == "unavailable" and body["database"]["reachable"] is False
    assert "server log" in body["database"]["message"]
    assert "127.0.0.1" not in response.text and "no-such-dir" not in response.text  # where it is: admins' business
    assert any("health: the database is unreachable" in r.getMessage() for r in caplog.records)


def test_health_is_degraded_and_a_retry_says_so_while_redis_is_unreachable(api, engine, monkeypatch):
    monkeypatch.setenv("PAINTLAB_REDIS_URL", "redis://127.0.0.1:1/0")
    worker_settings.cache_clear()
    try:
        body = api.client.get("/api/v1/health").json()
        assert body["status"] == "degraded" and body["database"]["reachable"] is True
        assert body["queue"] == {"backend": "rq", "reachable": False,
                                 "message": "Redis is unreachable: jobs stay queued in the database until it answers"}
        with db.session_scope(engine) as session:
            job = Job(key="9" * 64, kind="fit", state="failed", error="boom", payload={})
            session.add(job)
            session.flush()
            job_id = job.id
        retried = api.client.post(f"/api/v1/jobs/{job_id}/retry", headers=api.headers("technician"))
        assert retried.status_code == 200 and retried.json()["state"] == "queued"
        assert "Redis is unreachable" in retried.json()["log"]
    finally:
        monkeypatch.delenv("PAINTLAB_REDIS_URL")
        worker_settings.cache_clear()
    assert api.client.get("/api/v1/health").json()["queue"] == {"backend": "embedded", "reachable": True,
                                                                 "message": None}


@pytest.fixture
def silent_redis():
    """A port that accepts connections and never answers (a hung Redis, or one behind a stalled link); yields
    (URL, the connections it accepted)."""
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(0.05)
    accepted: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                accepted.append(listener.accept()[0])  # kept open, never answered

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    yield f"redis://127.0.0.1:{listener.getsockname()[1]}/0", accepted
    stop.set()
    thread.join(5)
    for connection in accepted:
        connection.close()
    listener.close()


def test_health_answers_quickly_while_redis_is_silent_or_closed(api, monkeypatch, silent_redis):
    url, accepted = silent_redis
    with socket.create_server(("127.0.0.1", 0)) as closed:
        closed_url = f"redis://127.0.0.1:{closed.getsockname()[1]}/0"  # closed when the block ends
    try:
        monkeypatch.setenv("PAINTLAB_REDIS_URL", url)
        worker_settings.cache_clear()
        started = time.monotonic()
        body = api.client.get("/api/v1/health").json()
        first_s = time.monotonic() - started
        assert body["status"] == "degraded" and body["queue"]["reachable"] is False
        assert first_s < 3  # the PING's own 0.5 s timeouts, no retries (before: the queue connection's 10 s read)
        for _ in range(10):  # within the cache period: the same answer, no PING
            assert api.client.get("/api/v1/health").json()["queue"]["reachable"] is False
        assert len(accepted) <= 1 + int((time.monotonic() - started) / HEALTH_CACHE_S)

        monkeypatch.setenv("PAINTLAB_REDIS_URL", closed_url)
        worker_settings.cache_clear()
        started = time.monotonic()
        assert api.client.get("/api/v1/health").json()["queue"]["reachable"] is False
        assert time.monotonic() - started < 3
    finally:
        monkeypatch.delenv("PAINTLAB_REDIS_URL")
        worker_settings.cache_clear()


def test_nothing_is_lost_when_the_database_comes_back(api, backend, tmp_path, sample_materials):
    headers = api.headers("technician")
    assert api.client.post("/api/v1/materials", json=sample_materials["silver"], headers=headers).status_code == 201
    app = api.client.app
    good = app.state.engine, app.state.sessions
    app.state.engine = db.make_engine({"sqlite": f"sqlite:///{tmp_path / 'gone' / 'x.db'}",
                                       "postgresql": "postgresql+psycopg://postgres@127.0.0.1:1/test"}[backend])
    app.state.sessions = db.session_factory(app.state.engine)
    assert api.client.post("/api/v1/materials", json=sample_materials["red"], headers=headers).status_code == 503
    app.state.engine.dispose()
    app.state.engine, app.state.sessions = good
    listed = api.client.get("/api/v1/materials", headers=headers).json()
    assert [m["name"] for m in listed["items"]] == [sample_materials["silver"]["name"]]


def test_openapi_is_complete_with_examples(api):
    spec = api.client.get("/openapi.json").json()
    assert spec["info"]["title"] == "paintlab"
    schemas = spec["components"]["schemas"]
    for name in ("MaterialCreate", "MaterialPublic", "FittedModelCreate", "ArtifactPublic", "ErrorResponse",
                 "Health"):
        assert schemas[name].get("examples"), name
    create = spec["paths"]["/api/v1/materials"]["post"]
    assert {"401", "403", "422"} <= set(create["responses"])
    assert create["responses"]["403"]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorResponse")
    upload = spec["paths"]["/api/v1/materials/{material_id}/artifacts"]["post"]
    assert "application/octet-stream" in upload["requestBody"]["content"]


@pytest.mark.parametrize(("method", "path", "body"), [
    ("GET", "/api/v1/materials/99999999999", None),
    ("GET", "/api/v1/artifacts/99999999999", None),
    ("GET", "/api/v1/materials?offset=99999999999", None),
    ("POST", "/api/v1/materials", {"name": "nul \x00 inside"}),
    ("POST", "/api/v1/materials", {"name": "x" * 201}),
])
def test_values_the_database_cannot_hold_are_422_not_500(api, method, path, body):
    response = api.client.request(method, path, json=body, headers=api.headers("admin"))
    assert_error(response, 422, "validation_error")


def test_non_finite_numbers_in_a_fit_are_refused(api, sample_materials, fit_body):
    material = api.client.post("/api/v1/materials", json=sample_materials["red"], headers=api.headers("admin")).json()
    body = fit_body()
    text = __import__("json").dumps(body).replace('"relative_rms": 0.03', '"relative_rms": NaN')
    response = api.client.post(f"/api/v1/materials/{material['id']}/models", content=text,
                               headers=api.headers("admin", **{"Content-Type": "application/json"}))
    error = assert_error(response, 422, "validation_error")
    assert "non-finite number" in error["message"] and "relative_rms" in error["message"]
