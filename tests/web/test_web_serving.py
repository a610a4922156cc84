"""server/web.py: the dashboard's build served at / beside the API, which keeps its own 404 and 405 answers."""

from __future__ import annotations

import warnings

import pytest

from server.app import create_app
from store import db
from store.settings import get_settings

warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient` is deprecated")
from fastapi.testclient import TestClient  # noqa: E402

INDEX = "<!doctype html><title>paintlab</title><div id=page></div>"
SCRIPT = "console.log('dashboard')"


@pytest.fixture(scope="module")
def database(tmp_path_factory) -> str:
    url = f"sqlite:///{tmp_path_factory.mktemp('db') / 'paintlab.db'}"
    db.upgrade(url)
    return url


def client_for(dist, database: str, tmp_path, monkeypatch) -> TestClient:
    monkeypatch.setenv("PAINTLAB_WEB_DIST", str(dist))
    return TestClient(create_app(get_settings(data_dir=tmp_path, database_url=database)))


@pytest.fixture
def built(tmp_path, database, monkeypatch) -> TestClient:
    dist = tmp_path / "dist"
    (dist / "assets").mkdir(parents=True)
    (dist / "index.html").write_text(INDEX)
    (dist / "assets" / "index-abc123.js").write_text(SCRIPT)
    (dist / "favicon.svg").write_text("<svg/>")
    (tmp_path / "secret.txt").write_text("outside the build")
    return client_for(dist, database, tmp_path, monkeypatch)


@pytest.mark.parametrize("path", ["/", "/materials", "/materials/7?version=2", "/rigs/1", "/jobs/3", "/login"])
def test_every_page_path_gets_index_html(built, path):
    response = built.get(path)
    assert response.status_code == 200 and response.text == INDEX
    assert response.headers["content-type"].startswith("text/html")
    assert response.headers["cache-control"] == "no-cache"  # a new build is picked up on the next load


def test_build_files_are_served_and_hashed_assets_cached_for_good(built):
    script = built.get("/assets/index-abc123.js")
    assert script.status_code == 200 and script.text == SCRIPT
    assert "javascript" in script.headers["content-type"]
    assert script.headers["cache-control"] == "public, max-age=31536000, immutable"
    assert built.get("/favicon.svg").headers["cache-control"] == "no-cache"
    assert built.head("/assets/index-abc123.js").status_code == 200


def test_a_missing_asset_is_a_json_404_not_the_page(built):
    response = built.get("/assets/index-old.js")
    assert response.status_code == 404
    assert response.json()["error"]["code"] == "not_found"
    assert "reload" in response.json()["error"]["message"]


@pytest.mark.parametrize("path", ["/../secret.txt", "/%2e%2e/secret.txt", "/assets/../../secret.txt",
                                  "/..%2fsecret.txt"])
def test_nothing_outside_the_build_is_served(built, path):
    response = built.get(path)
    assert "outside the build" not in response.text


def test_the_api_keeps_its_answers(built):
    unknown = built.get("/api/v2/materials")
    assert unknown.status_code == 404 and unknown.json()["error"]["message"].startswith("no route GET /api/v2")
    assert built.get("/api/v1/no-such-thing").json()["error"]["code"] == "not_found"
    assert built.delete("/api/v1/health").status_code == 405  # a wrong method is still 405, not the page
    assert built.get("/api/v1/health").json()["status"] == "ok"
    assert built.get("/api/v1/materials").status_code == 401
    assert built.get("/openapi.json").json()["info"]["title"] == "paintlab"
    assert built.get("/docs").status_code == 200 and "swagger" in built.get("/docs").text.lower()
    assert not any(path.startswith("/{") for path in built.get("/openapi.json").json()["paths"])


@pytest.mark.parametrize("method", ["POST", "PUT", "PATCH", "DELETE"])
def test_other_methods_on_page_paths_are_the_apis_no_route(built, method):
    response = built.request(method, "/materials")
    assert response.status_code == 404
    assert response.json()["error"]["message"].startswith(f"no route {method} /materials")


def test_without_a_build_the_root_says_how_to_build_it(tmp_path, database, monkeypatch):
    client = client_for(tmp_path / "no-dist", database, tmp_path, monkeypatch)
    for path in ("/", "/materials/7"):
        response = client.get(path)
        assert response.status_code == 503
        assert "npm ci &amp;&amp; npm run build" in response.text and "scripts/setup.sh" in response.text
        assert str(tmp_path / "no-dist") in response.text
    assert client.get("/api/v1/health").status_code == 200  # the API is unaffected


def test_a_build_made_while_serving_is_served_at_once(tmp_path, database, monkeypatch):
    dist = tmp_path / "dist"
    client = client_for(dist, database, tmp_path, monkeypatch)
    assert client.get("/").status_code == 503
    dist.mkdir()
    (dist / "index.html").write_text(INDEX)
    assert client.get("/").text == INDEX
