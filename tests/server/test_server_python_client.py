"""A typed Python client generated from /openapi.json with openapi-python-client (clients/python-client.yaml),
used against the API under a live uvicorn: list, search, fetch a model version, upload a measurement's results
(its bundle, then its fit naming the bundle), download an artifact, export."""

from __future__ import annotations

import hashlib
import importlib
import io
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import live_server as live_servers
import pytest
from api_client import TestClient, make_keys

from server.app import create_app
from store import db
from store.fit_file import EXAMPLE as FIT_EXAMPLE
from store.settings import get_settings

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = "paintlab_client"


@pytest.fixture(scope="module")
def client_package(tmp_path_factory):
    """The generated client package, imported (generated once per module: its schema is the same on every
    backend)."""
    where = tmp_path_factory.mktemp("client")
    url = f"sqlite:///{where / 'schema.db'}"
    db.upgrade(url)
    with TestClient(create_app(get_settings(environment="test", data_dir=where, database_url=url,
                                            blob_dir=where / "blobs"))) as client:
        schema = client.get("/openapi.json")
    assert schema.status_code == 200
    (where / "openapi.json").write_bytes(schema.content)
    result = subprocess.run([sys.executable, "-m", "openapi_python_client", "generate", "--path",
                             str(where / "openapi.json"), "--output-path", str(where / PACKAGE), "--meta", "none",
                             "--config", str(ROOT / "clients" / "python-client.yaml")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Warning" not in result.stdout, result.stdout  # every operation and response generated
    sys.path.insert(0, str(where))
    try:
        yield importlib.import_module(PACKAGE)
    finally:
        sys.path.remove(str(where))
        for name in [n for n in sys.modules if n == PACKAGE or n.startswith(f"{PACKAGE}.")]:
            del sys.modules[name]


@pytest.fixture
def live(settings, engine):
    server = live_servers.start(create_app(settings, engine=engine))
    yield server, make_keys(engine)
    server.stop()


def operation(group: str, name: str):
    """A generated operation's module: ``sync`` (the typed answer) and ``sync_detailed`` (with status and headers)."""
    return importlib.import_module(f"{PACKAGE}.api.{group}.{name}")


def test_the_generated_client_lists_searches_fetches_uploads_and_downloads(client_package, live):
    server, keys = live
    models = importlib.import_module(f"{PACKAGE}.models")
    types = importlib.import_module(f"{PACKAGE}.types")
    technician = client_package.AuthenticatedClient(base_url=server.url, token=keys["technician"])
    viewer = client_package.AuthenticatedClient(base_url=server.url, token=keys["viewer"])
    create = operation("materials", "create_material_api_v1_materials_post")
    upload = operation("artifacts", "upload_artifact_api_v1_materials_material_id_artifacts_post")
    add_model = operation("materials", "add_model_api_v1_materials_material_id_models_post")
    listing = operation("materials", "list_materials_api_v1_materials_get")
    get_model = operation("materials", "get_model_api_v1_materials_material_id_models_version_get")
    download = operation("artifacts", "download_artifact_api_v1_artifacts_artifact_id_content_get")
    export = operation("materials", "export_material_api_v1_materials_material_id_export_get")

    # a measurement's results, uploaded: the material, its bundle, its fit naming the bundle
    created = create.sync(client=technician, body=models.MaterialCreate(
        name="Silver metallic, panel 3", manufacturer="Reflex Coatings", tags=["metallic"]))
    assert isinstance(created, models.MaterialPublic) and created.latest_version is None
    create.sync(client=technician, body=models.MaterialCreate(name="Candy red", manufacturer="Chroma"))
    bundle = b"a rectified bundle, as a tar\x00" * 500
    artifact = upload.sync(created.id, client=technician, body=types.File(payload=io.BytesIO(bundle)),
                           kind=models.ArtifactKind.BUNDLE, filename="bundle.tar",
                           x_content_sha256=hashlib.sha256(bundle).hexdigest())
    assert isinstance(artifact, models.ArtifactPublic) and artifact.sha256 == hashlib.sha256(bundle).hexdigest()
    fit = models.FittedModelCreate.from_dict({
        "parameters": {**FIT_EXAMPLE, "brdf": {"kd": 0.05, "lobes": []}, "lobe_count": 2},
        "diagnostics": {"fit_error": 0.03, "lobes": 2}, "pipeline_version": "0.3.0",
        "provenance": {"inputs": [{"role": "bundle", "sha256": artifact.sha256, "artifact_id": artifact.id}],
                       "options": {"method": "trf"}, "producer": "paintlab fit 0.3.0"}})
    stored = add_model.sync(created.id, client=technician, body=fit)
    assert isinstance(stored, models.FittedModelPublic) and stored.version == 1

    # list and search
    page = listing.sync(client=viewer)
    assert isinstance(page, models.MaterialPage) and page.total == 2
    assert [m.name for m in page.items] == ["Candy red", "Silver metallic, panel 3"]  # newest first
    found = listing.sync(client=viewer, manufacturer="reflex", max_fit_error=0.05, lobes=2,
                         sort=models.MaterialSort.FIT_ERROR)
    assert [(m.id, m.latest_version) for m in found.items] == [(created.id, 1)] and found.total == 1
    assert listing.sync(client=viewer, manufacturer="reflex", max_fit_error=0.01).total == 0
    assert listing.sync_detailed(client=viewer, limit=0).status_code == 422

    # fetch a model version, typed
    model = get_model.sync(created.id, 1, client=viewer)
    assert isinstance(model, models.FittedModelPublic)
    assert model.parameters.to_dict()["lobe_count"] == 2 and model.pipeline_version == "0.3.0"
    assert model.provenance.inputs[0].artifact_id == artifact.id
    assert model.provenance.parameters_sha256 == stored.provenance.parameters_sha256

    # download the artifact, then the material's export
    response = download.sync_detailed(artifact.id, client=viewer)
    assert response.status_code == 200 and response.content == bundle
    assert response.headers["etag"] == f'"{artifact.sha256}"'
    assert download.sync_detailed(artifact.id, client=viewer, if_none_match=f'"{artifact.sha256}"').status_code == 304
    archive = export.sync(created.id, client=viewer)
    assert isinstance(archive, types.File)
    with zipfile.ZipFile(archive.payload) as opened:
        assert json.loads(opened.read(f"material-{created.id}-v1/FIT.json"))["id"] == model.id

    # without a key: a typed error
    refused = get_model.sync_detailed(created.id, 1, client=client_package.Client(base_url=server.url))
    assert refused.status_code == 401 and isinstance(refused.parsed, models.ErrorResponse)
