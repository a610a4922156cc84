"""Browser login: ``paintlab user create`` gives a password, ``POST /login`` a signed HttpOnly SameSite=Strict
cookie that authenticates with the role's scopes; unsafe requests with it need the CSRF header; logout,
a changed password, a disabled user and a forged or expired cookie all end the session."""

from __future__ import annotations

import datetime as dt
import io
import secrets

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from paintlab.cli import main
from server import auth, sessions
from server import throttle as throttle_module
from server.throttle import LoginThrottle
from store import db
from store.models import User

PASSWORD = "correct horse battery"


@pytest.fixture
def alice(api, engine) -> str:
    with db.session_scope(engine) as session:
        user = auth.get_or_create_user(session, name="alice", role="technician")
        user.password_hash = auth.hash_password(PASSWORD)
    return "alice"


def login(api, name="alice", password=PASSWORD):
    return api.client.post("/api/v1/login", json={"name": name, "password": password})


def test_login_sets_a_strict_http_only_cookie_that_authenticates(api, alice):
    response = login(api)
    assert response.status_code == 200
    body = response.json()
    assert (body["user"], body["role"], body["csrf_header"]) == ("alice", "technician", "X-Requested-With")
    assert body["scopes"] == sorted(auth.ROLE_SCOPES["technician"])
    cookie = response.headers["set-cookie"]
    assert cookie.startswith(f"{sessions.COOKIE_NAME}=") and "HttpOnly" in cookie and "SameSite=strict" in cookie
    assert "Max-Age=43200" in cookie and "Secure" not in cookie  # Secure in production only
    me = api.client.get("/api/v1/me")  # the test client keeps the cookie, as a browser does
    assert me.status_code == 200 and me.json()["user"] == "alice"
    assert api.client.get("/api/v1/materials").status_code == 200


def test_unsafe_methods_with_the_cookie_need_the_csrf_header(api, alice, sample_materials):
    login(api)
    forged = api.client.post("/api/v1/materials", json=sample_materials["red"])
    assert forged.status_code == 403
    assert forged.json()["error"]["code"] == "csrf" and "X-Requested-With" in forged.json()["error"]["message"]
    assert api.client.get("/api/v1/materials").json()["total"] == 0  # nothing was created
    made = api.client.post("/api/v1/materials", json=sample_materials["red"],
                           headers={"X-Requested-With": "paintlab"})
    assert made.status_code == 201
    # an API key needs no such header
    api.client.cookies.clear()
    assert api.client.post("/api/v1/materials", json=sample_materials["red"],
                           headers=api.headers("technician")).status_code == 201


def test_the_session_has_the_role_scopes(api, engine, sample_materials):
    with db.session_scope(engine) as session:
        auth.get_or_create_user(session, name="vera", role="viewer").password_hash = auth.hash_password(PASSWORD)
    login(api, "vera")
    refused = api.client.post("/api/v1/materials", json=sample_materials["red"], headers={"X-Requested-With": "x"})
    assert refused.status_code == 403 and refused.json()["error"]["code"] == "forbidden"


@pytest.mark.parametrize("name, password", [("alice", "wrong password"), ("nobody", PASSWORD), ("alice", "")])
def test_a_wrong_name_or_password_is_refused_without_a_cookie(api, alice, name, password):
    response = login(api, name, password)
    assert response.status_code in (401, 422)
    assert "set-cookie" not in response.headers
    if response.status_code == 401:
        assert response.json()["error"]["message"] == "wrong user name or password"


def test_a_user_without_a_password_cannot_log_in(api):
    assert login(api, "admin-user", "anything at all").status_code == 401  # made with an API key only


def test_logout_clears_the_cookie(api, alice):
    login(api)
    response = api.client.post("/api/v1/logout")
    assert response.status_code == 204 and 'paintlab_session=""' in response.headers["set-cookie"]
    assert api.client.get("/api/v1/me").status_code == 401


def test_a_new_password_or_a_disabled_user_ends_the_session(api, engine, alice):
    login(api)
    with db.session_scope(engine) as session:
        session.scalar(select(User).where(User.name == "alice")).password_hash = auth.hash_password("another one!")
    ended = api.client.get("/api/v1/me")
    assert ended.status_code == 401 and "log in again" in ended.json()["error"]["message"]
    login(api, password="another one!")
    assert api.client.get("/api/v1/me").status_code == 200
    with db.session_scope(engine) as session:
        session.scalar(select(User).where(User.name == "alice")).disabled = True
    assert api.client.get("/api/v1/me").status_code == 401
    assert login(api, password="another one!").status_code == 401


def test_forged_tampered_and_expired_cookies_are_refused(api, engine, alice):
    secret = api.settings.secret_key.get_secret_value()
    with db.session_scope(engine) as session:
        user = session.scalar(select(User).where(User.name == "alice"))
        good = sessions.sign_session(secret, user=user)
        expired = sessions.sign_session(secret, user=user, now=db.utcnow() - dt.timedelta(hours=13))
        other_key = sessions.sign_session("some other secret key of the right length!!", user=user)
    payload, signature = good.split(".")
    admin_payload = sessions._b64(b'{"u":1,"e":9999999999,"p":"x"}')
    for token in (expired, other_key, f"{admin_payload}.{signature}", f"{payload}.{signature[:-2]}xx", "junk"):
        api.client.cookies.set(sessions.COOKIE_NAME, token)
        assert api.client.get("/api/v1/me").status_code == 401, token
    api.client.cookies.set(sessions.COOKIE_NAME, good)
    assert api.client.get("/api/v1/me").json()["user"] == "alice"


def test_paintlab_user_create_reads_the_password_from_stdin(api, monkeypatch, capsys):
    monkeypatch.setenv("PAINTLAB_DATABASE_URL", api.settings.database_url)
    monkeypatch.setenv("PAINTLAB_DATA_DIR", str(api.settings.data_dir))
    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))
    assert main(["user", "create", "bob", "--role", "designer", "--password-stdin"]) == 0
    assert "user bob created, role designer" in capsys.readouterr().out
    assert login(api, "bob").json()["role"] == "designer"

    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))
    assert main(["user", "create", "bob", "--role", "designer", "--password-stdin"]) == 2
    assert "user 'bob' exists already" in capsys.readouterr().err
    monkeypatch.setattr("sys.stdin", io.StringIO("short\n"))
    assert main(["user", "create", "carl", "--role", "viewer", "--password-stdin"]) == 2
    assert "at least 8 characters" in capsys.readouterr().err
    monkeypatch.setattr("sys.stdin", io.StringIO(PASSWORD + "\n"))  # not a terminal, and no --password-stdin
    assert main(["user", "create", "carl", "--role", "viewer"]) == 2
    assert "--password-stdin" in capsys.readouterr().err


def test_the_cookie_is_secure_in_production(settings, engine, alice):
    from fastapi.testclient import TestClient

    from server.app import create_app
    from store.settings import get_settings

    production = get_settings(**{**settings.model_dump(), "environment": "production",
                                 "secret_key": secrets.token_urlsafe(48)})
    with TestClient(create_app(production, engine=engine)) as client:
        response = client.post("/api/v1/login", json={"name": "alice", "password": PASSWORD})
    assert response.status_code == 200 and "Secure" in response.headers["set-cookie"]


def test_failed_logins_back_off_and_the_right_password_waits_too(api, alice):
    for _ in range(6):  # 5 are free; the 6th failure starts a 2 s wait
        assert login(api, password="wrong").status_code == 401
    refused = login(api)  # the right password, during the wait: not even checked
    assert refused.status_code == 429, refused.text
    assert refused.json()["error"]["code"] == "too_many_requests"
    assert 1 <= int(refused.headers["Retry-After"]) <= 2
    assert "set-cookie" not in refused.headers
    other = TestClient(api.client.app, client=("10.0.0.7", 40000))  # another client is not locked out by this one
    assert other.post("/api/v1/login", json={"name": "alice", "password": PASSWORD}).status_code == 200


def test_the_backoff_doubles_per_failure_is_capped_and_forgets():
    now = [0.0]
    throttle = LoginThrottle(clock=lambda: now[0])
    waits = []
    for _ in range(16):
        throttle.failed("alice", "1.2.3.4")
        waits.append(throttle.wait_s("alice", "1.2.3.4"))
    assert waits[:5] == [0.0] * 5 and waits[5:9] == [2.0, 4.0, 8.0, 16.0]
    assert max(waits) == throttle_module.PAIR.ceiling_s
    assert throttle.wait_s("alice", "5.6.7.8") == 0.0  # the account alone is far from its threshold
    throttle.succeeded("alice", "1.2.3.4")
    assert throttle.wait_s("alice", "1.2.3.4") == 0.0
    # one client guessing many accounts
    for n in range(21):
        throttle.failed(f"user{n}", "9.9.9.9")
    assert throttle.wait_s("someone-else", "9.9.9.9") > 0
    # an account guessed from everywhere: slowed, at most a minute
    for n in range(60):
        throttle.failed("bob", f"10.0.{n}.1")
    assert 0 < throttle.wait_s("bob", "10.9.9.9") <= throttle_module.ACCOUNT.ceiling_s
    now[0] += throttle_module.WINDOW_S + throttle_module.CLIENT.ceiling_s + 1
    throttle.failed("carol", "9.9.9.9")
    assert throttle.wait_s("someone-else", "9.9.9.9") == 0.0  # old failures left the window
