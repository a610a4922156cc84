"""Artifacts: streamed upload into the blob store, download with ETag / If-None-Match, nothing half-stored."""

from __future__ import annotations

import errno
import hashlib
import os

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from store.blobs import BlobWriter
from store.models import Artifact

CONTENT = os.urandom(200_000)
SHA = hashlib.sha256(CONTENT).hexdigest()


@pytest.fixture
def material(api, sample_materials) -> int:
    response = api.client.post("/api/v1/materials", json=sample_materials["silver"], headers=api.headers("technician"))
    return response.json()["id"]


def upload(api, material, content=CONTENT, *, role="technician", query="kind=fit-json&filename=fit.json",
           **headers):
    return api.client.post(f"/api/v1/materials/{material}/artifacts?{query}", content=content,
                           headers=api.headers(role, **{"Content-Type": "application/json", **headers}))


def blob_files(api) -> list:
    return [p for p in (api.settings.blob_path / "sha256").rglob("*") if p.is_file()]


def staging_files(api) -> list:
    return list((api.settings.blob_path / "staging").iterdir())


def artifact_rows(engine) -> int:
    with engine.connect() as connection:
        return connection.scalar(select(func.count(Artifact.id)))


def test_upload_then_download_with_etag_and_304(api, material):
    response = upload(api, material)
    assert response.status_code == 201, response.text
    artifact = response.json()
    assert (artifact["sha256"], artifact["size_bytes"], artifact["kind"]) == (SHA, len(CONTENT), "fit-json")
    assert (artifact["media_type"], artifact["filename"], artifact["model_version"]) == \
        ("application/json", "fit.json", None)
    assert response.headers["Location"] == f"/api/v1/artifacts/{artifact['id']}"

    viewer = api.headers("viewer")
    download = api.client.get(artifact["download_url"], headers=viewer)
    assert download.status_code == 200 and download.content == CONTENT
    assert download.headers["ETag"] == f'"{SHA}"'
    assert download.headers["Content-Type"].startswith("application/json")
    assert 'filename="fit.json"' in download.headers["Content-Disposition"]

    for if_none_match in (f'"{SHA}"', f'W/"{SHA}"', f'"{"0" * 64}", "{SHA}"', "*"):
        cached = api.client.get(artifact["download_url"], headers={**viewer, "If-None-Match": if_none_match})
        assert cached.status_code == 304 and cached.content == b"", if_none_match
        assert cached.headers["ETag"] == f'"{SHA}"'
    stale = api.client.get(artifact["download_url"], headers={**viewer, "If-None-Match": f'"{"0" * 64}"'})
    assert stale.status_code == 200 and stale.content == CONTENT


def test_metadata_listing_and_detail(api, material):
    first = upload(api, material).json()
    second = upload(api, material, b"other", query="kind=exr", **{"Content-Type": "image/x-exr"}).json()
    assert second["filename"].startswith("exr-") and second["media_type"] == "image/x-exr"
    viewer = api.headers("viewer")
    assert api.client.get(f"/api/v1/artifacts/{first['id']}", headers=viewer).json() == first
    listed = api.client.get(f"/api/v1/materials/{material}/artifacts", headers=viewer).json()
    assert [a["id"] for a in listed["items"]] == [first["id"], second["id"]] and listed["total"] == 2
    second_page = api.client.get(f"/api/v1/materials/{material}/artifacts", params={"limit": 1, "offset": 1},
                                 headers=viewer).json()
    assert second_page == {"items": [second], "total": 2, "limit": 1, "offset": 1}
    detail = api.client.get(f"/api/v1/materials/{material}", headers=viewer).json()
    assert [a["id"] for a in detail["artifacts"]] == [first["id"], second["id"]]


def test_same_content_twice_is_one_blob_two_records(api, material, engine):
    upload(api, material)
    upload(api, material, query="kind=other")
    assert len(blob_files(api)) == 1 and artifact_rows(engine) == 2


def test_artifact_linked_to_a_model_version(api, material, fit_body):
    api.client.post(f"/api/v1/materials/{material}/models", json=fit_body(), headers=api.headers("technician"))
    linked = upload(api, material, query="kind=fit-json&model_version=1")
    assert linked.status_code == 201 and linked.json()["model_version"] == 1
    missing = upload(api, material, query="kind=fit-json&model_version=5")
    assert missing.status_code == 404 and "no fitted-model version 5" in missing.json()["error"]["message"]


def test_expected_hash_mismatch_stores_nothing(api, material, engine):
    response = upload(api, material, **{"X-Content-SHA256": "0" * 64})
    assert response.status_code == 422 and response.json()["error"]["code"] == "hash_mismatch"
    assert artifact_rows(engine) == 0 and blob_files(api) == [] and staging_files(api) == []
    assert upload(api, material, **{"X-Content-SHA256": SHA}).status_code == 201


def test_a_crash_mid_upload_leaves_no_blob_and_no_record(api, material, engine, monkeypatch):
    real_write = BlobWriter.write

    def crashing(self, data):  # half the bytes reach the disk, then the writer dies
        real_write(self, data[: len(data) // 2])
        raise RuntimeError("simulated crash mid-write")

    monkeypatch.setattr(BlobWriter, "write", crashing)
    client = TestClient(api.client.app, raise_server_exceptions=False)
    response = client.post(f"/api/v1/materials/{material}/artifacts?kind=other", content=CONTENT,
                           headers=api.headers("technician"))
    assert response.status_code == 500
    assert response.json()["error"]["code"] == "internal_error" and "Traceback" not in response.text
    assert artifact_rows(engine) == 0 and blob_files(api) == [] and staging_files(api) == []


def test_disk_full_is_507_and_leaves_nothing(api, material, engine, monkeypatch):
    real_write = os.write

    def full_disk(fd, data):
        if "/staging/" in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", full_disk)
    response = upload(api, material)
    assert response.status_code == 507
    error = response.json()["error"]
    assert error["code"] == "storage_full" and "no space left in the blob store" in error["message"]
    assert artifact_rows(engine) == 0 and blob_files(api) == [] and staging_files(api) == []


def test_upload_limits_and_malformed_uploads(api, material, engine):
    too_big = upload(api, material, **{"Content-Length": str(api.settings.max_upload_bytes + 1)}, content=b"")
    assert too_big.status_code == 413
    multipart = upload(api, material, **{"Content-Type": "multipart/form-data; boundary=x"})
    assert multipart.status_code == 415 and "not multipart form data" in multipart.json()["error"]["message"]
    bad_kind = upload(api, material, query="kind=photo")
    assert bad_kind.status_code == 422 and "query.kind" in bad_kind.json()["error"]["message"]
    bad_name = upload(api, material, query="kind=other&filename=../../etc/passwd")
    assert bad_name.status_code == 422 and "filename" in bad_name.json()["error"]["message"]
    assert artifact_rows(engine) == 0 and blob_files(api) == []


def test_upload_over_the_configured_limit_while_streaming(api, material, engine, monkeypatch):
    api.client.app.state.settings = api.settings.model_copy(update={"max_upload_bytes": 1000})
    chunks = (CONTENT[i:i + 600] for i in range(0, 3000, 600))  # no Content-Length: chunked
    response = api.client.post(f"/api/v1/materials/{material}/artifacts?kind=other", content=chunks,
                               headers=api.headers("technician"))
    assert response.status_code == 413 and "limit of 1000 bytes" in response.json()["error"]["message"]
    assert artifact_rows(engine) == 0 and blob_files(api) == [] and staging_files(api) == []


def test_a_blob_missing_from_the_store_is_a_clear_503(api, material):
    artifact = upload(api, material).json()
    blob = blob_files(api)[0]
    blob.chmod(0o644)
    blob.unlink()
    response = api.client.get(artifact["download_url"], headers=api.headers("viewer"))
    assert response.status_code == 503 and "missing from the blob store" in response.json()["error"]["message"]
