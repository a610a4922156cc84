"""Request bodies on a real uvicorn server: stalled or huge bodies cannot take the API down.

Before ``server.limits.BodyGuard``, 16 connections without a credential that sent a few
bytes of a ``POST /api/v1/login`` body and then nothing held every place inside the
concurrency limit: ``/health`` timed out for as long as they stayed. And a 200 MiB body
without a credential was read into memory before its 401.
"""

from __future__ import annotations

import json
import socket
import time

import httpx
import live_server as live_servers
import pytest

from server.app import create_app
from server.limits import ANONYMOUS_BODY_LIMIT_BYTES, BODY_LIMIT_BYTES, MODEL_BODY_LIMIT_BYTES

TIMEOUT_S = 3.0


@pytest.fixture
def live(api, settings, engine):
    server = live_servers.start(create_app(settings.model_copy(update={"body_timeout_s": TIMEOUT_S}), engine=engine))
    yield server
    server.stop()


def _address(url: str) -> tuple[str, int]:
    host, port = url.removeprefix("http://").split(":")
    return host, int(port)


def _stalled(url: str, path: str, *, headers: str = "") -> socket.socket:
    """A connection that sends its headers, 3 bytes of a 1000-byte body, then nothing."""
    sock = socket.create_connection(_address(url), timeout=30)
    sock.sendall(f"POST {path} HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n{headers}"
                 f"Content-Length: 1000\r\n\r\n{{\"a".encode())
    return sock


def _response(sock: socket.socket) -> tuple[int, dict]:
    data = b""
    while b"\r\n\r\n" not in data or len(data.split(b"\r\n\r\n", 1)[1]) < _length(data):
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    head, body = data.split(b"\r\n\r\n", 1)
    return int(head.split()[1]), json.loads(body)


def _length(data: bytes) -> int:
    for line in data.split(b"\r\n\r\n", 1)[0].split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return int(value)
    return 0


def test_200_stalled_bodies_leave_the_api_answering_and_time_out(api, live):
    admin_key = api.as_admin()["Authorization"]
    stalled = [_stalled(live.url, "/api/v1/login") for _ in range(100)]
    stalled += [_stalled(live.url, "/api/v1/materials", headers=f"Authorization: {admin_key}\r\n")
                for _ in range(100)]
    try:
        time.sleep(0.5)  # every connection is in, waiting for the rest of its body
        with httpx.Client(base_url=live.url, timeout=5) as client:
            for path in ("/api/v1/health", "/openapi.json"):
                start = time.monotonic()
                assert client.get(path).status_code == 200
                assert time.monotonic() - start < 2.0, f"{path} waited behind the stalled bodies"
            assert client.get("/api/v1/materials", headers=api.headers("viewer")).status_code == 200
        start = time.monotonic()
        answers = [_response(sock) for sock in stalled]
        assert time.monotonic() - start < TIMEOUT_S + 10
        assert {status for status, _ in answers} == {408}
        assert answers[0][1]["error"]["code"] == "request_timeout"
        assert f"{TIMEOUT_S:g} s" in answers[0][1]["error"]["message"]
    finally:
        for sock in stalled:
            sock.close()


def test_a_huge_declared_body_is_refused_before_it_is_sent(live):
    sock = socket.create_connection(_address(live.url), timeout=10)
    with sock:
        sock.sendall(f"POST /api/v1/login HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
                     f"Content-Length: {200 * 2**20}\r\n\r\n".encode())
        start = time.monotonic()
        status, body = _response(sock)
    assert status == 413 and time.monotonic() - start < 2.0
    assert "without a credential" in body["error"]["message"]
    assert body["error"]["code"] == "payload_too_large"


def _chunked(size: int):
    piece = b" " * 65536
    for _ in range(size // len(piece) + 1):
        yield piece


@pytest.mark.parametrize(("route", "credential", "limit"), [
    ("/api/v1/login", False, ANONYMOUS_BODY_LIMIT_BYTES),
    ("/api/v1/materials", True, BODY_LIMIT_BYTES),
    ("/api/v1/materials/1/models", True, MODEL_BODY_LIMIT_BYTES),
])
def test_a_streamed_body_over_its_limit_is_refused_while_it_streams(api, live, route, credential, limit):
    headers = {"Content-Type": "application/json", **(api.as_admin() if credential else {})}
    with httpx.Client(base_url=live.url, timeout=30) as client:
        try:
            response = client.post(route, content=_chunked(limit + 2**16), headers=headers)
        except httpx.WriteError:  # the server answered and closed while the body was still going out
            pytest.fail("the server closed without an answer")
    assert response.status_code == 413, response.text
    assert str(limit) in response.json()["error"]["message"]


def test_bodies_within_their_limits_pass_through(api, live, sample_materials, fit_body):
    with httpx.Client(base_url=live.url, timeout=30) as client:
        created = client.post("/api/v1/materials", json=sample_materials["silver"], headers=api.as_admin())
        assert created.status_code == 201, created.text
        model = fit_body()
        model["diagnostics"] = {"padding": "x" * (2 * 2**20)}  # a 2 MB fitted model: over the default limit
        stored = client.post(f"/api/v1/materials/{created.json()['id']}/models", json=model, headers=api.as_admin())
        assert stored.status_code == 201, stored.text
        wrong = client.post("/api/v1/login", json={"name": "nobody", "password": "x"})
        assert wrong.status_code == 401
