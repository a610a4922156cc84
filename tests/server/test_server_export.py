"""Export: a material as one zip archive (every file checked, the model in it stored again), and a search
result as one archive of folders, bounded."""

from __future__ import annotations

import csv
import datetime as dt
import hashlib
import io
import json
import zipfile

import jsonschema_rs  # schemathesis's JSON Schema validator
import pytest

from server import __version__
from server.materials import export
from store import db
from store.fit_file import EXAMPLE as FIT_EXAMPLE
from store.models import Calibration, Job, Measurement, Rig

URL = "/api/v1/materials"
BTF = b"a difference BTF, as a tar would hold it\x00\x01" * 1000
GEOMETRY_SHA = hashlib.sha256(b"geometry.json").hexdigest()
H_NODES, D_NODES = [0.0, 0.5, 1.5], [0.0, 1.0]
CHI = [[[1.0 + i * 0.01, 1.0, 1.0 - j * 0.01] for j in range(2)] for i in range(3)]


def _fit(btf_sha: str, *, kd: float = 0.05) -> dict:
    return {"parameters": {**FIT_EXAMPLE, "brdf": {"kd": kd, "lobes": []},  # a FIT.json, with a small table
                           "lobe_count": 2, "lobe_errors": {"2": 0.04},
                           "colour_table": {"kind": "half-diff", "theta_h_nodes_rad": H_NODES,
                                            "theta_d_nodes_rad": D_NODES, "chi": CHI}},
            "diagnostics": {"fit_error": 0.04, "lobes": 2},
            "pipeline_version": "0.3.0",
            "provenance": {"inputs": [{"role": "bundle", "sha256": "a" * 64}, {"role": "geometric",
                                                                                "sha256": GEOMETRY_SHA}],
                           "options": {"record_job": "k-record", "difference_sha256": btf_sha},
                           "producer": "paintlab pipeline 0.3.0"}}


@pytest.fixture
def fitted(api, engine, sample_materials):
    """Silver with two versions (the second with a flake BTF, a measurement, its jobs and a calibration),
    and red without a model."""
    headers = api.headers("technician")
    silver = api.client.post(URL, json=sample_materials["silver"], headers=headers).json()["id"]
    red = api.client.post(URL, json=sample_materials["red"], headers=headers).json()["id"]
    btf_sha = hashlib.sha256(BTF).hexdigest()
    assert api.client.post(f"{URL}/{silver}/models", json=_fit("0" * 64, kd=0.07), headers=headers).status_code == 201
    model = api.client.post(f"{URL}/{silver}/models", json=_fit(btf_sha), headers=headers).json()
    artifact = api.client.post(f"{URL}/{silver}/artifacts", params={"kind": "other", "filename": "difference-btf.tar",
                                                                    "model_version": 2},
                               content=BTF, headers={**headers, "Content-Type": "application/x-tar"}).json()
    with db.session_scope(engine) as session:
        rig = Rig(name="dome", daemon_host="127.0.0.1", daemon_port=1, simulated=True)
        session.add(rig)
        session.flush()
        calibration = Calibration(rig_id=rig.id, kind="geometric", version=3, sha256=GEOMETRY_SHA,
                                  valid_from=dt.datetime(2025, 1, 1, tzinfo=dt.UTC))
        measurement = Measurement(material_id=silver, rig_id=rig.id, state="completed",
                                  plan={"name": "measurement"}, capture_path="/rig/only/path",
                                  fitted_model_id=model["id"])
        session.add_all([calibration, measurement])
        session.flush()
        fit_job = Job(key="k-fit", kind="pipeline.fit", state="succeeded", measurement_id=measurement.id,
                      log="Traceback (most recent call last): secret")
        session.add(fit_job)
        session.flush()
        record = Job(key="k-record", kind="pipeline.record", state="succeeded", parent_id=fit_job.id)
        session.add(record)
        session.flush()
        ids = {"rig": rig.id, "calibration": calibration.id, "measurement": measurement.id,
               "jobs": [fit_job.id, record.id]}
    return {"silver": silver, "red": red, "model": model, "artifact": artifact, **ids}


def _archive(response) -> zipfile.ZipFile:
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/zip"
    archive = zipfile.ZipFile(io.BytesIO(response.content))
    assert archive.testzip() is None  # every entry's CRC checks
    return archive


def test_a_material_exports_as_one_self_describing_archive(api, fitted):
    silver = fitted["silver"]
    response = api.client.get(f"{URL}/{silver}/export", headers=api.headers("viewer"))
    archive = _archive(response)
    folder = f"material-{silver}-v2"
    assert response.headers["content-disposition"] == f'attachment; filename="{folder}.zip"'
    files = {name.removeprefix(f"{folder}/"): archive.read(name) for name in archive.namelist()}
    assert set(files) == {"README.txt", "material.json", "FIT.json", "FIT.schema.json", "colour_table.csv",
                          "flake-btf.tar", "provenance.json"}
    assert all(name.startswith(f"{folder}/") for name in archive.namelist())

    readme = files["README.txt"].decode()
    for name in files:
        assert name in readme
    assert f"Material {silver}: Silver metallic, panel 3" in readme and __version__ in readme

    material = api.client.get(f"{URL}/{silver}", headers=api.headers("viewer")).json()
    assert json.loads(files["material.json"]) == {k: material[k] for k in (
        "id", "name", "paint_code", "manufacturer", "tags", "notes", "created_at", "latest_version")}

    fit = json.loads(files["FIT.json"])
    assert fit == api.client.get(f"{URL}/{silver}/models/2", headers=api.headers("viewer")).json()
    jsonschema_rs.validator_for(json.loads(files["FIT.schema.json"])).validate(fit)
    assert not jsonschema_rs.validator_for(json.loads(files["FIT.schema.json"])).is_valid({**fit, "version": "2"})

    rows = list(csv.reader(io.StringIO(files["colour_table.csv"].decode())))
    assert rows[0] == ["theta_h_rad", "theta_d_rad", "chi_r", "chi_g", "chi_b"]
    assert [[float(x) for x in row] for row in rows[1:]] == [
        [h, d, *CHI[i][j]] for i, h in enumerate(H_NODES) for j, d in enumerate(D_NODES)]

    assert files["flake-btf.tar"] == BTF

    provenance = json.loads(files["provenance.json"])
    assert provenance["software"] == {"name": "paintlab", "version": __version__}
    assert provenance["fitted_model"]["version"] == 2 and provenance["fitted_model"]["pipeline_version"] == "0.3.0"
    assert provenance["fitted_model"]["fit_error"] == 0.04 and provenance["fitted_model"]["lobe_count"] == 2
    assert provenance["measurement"]["id"] == fitted["measurement"]
    assert provenance["measurement"]["rig_id"] == fitted["rig"]
    assert "capture_path" not in provenance["measurement"]  # a path on the rig's machine
    assert [c["id"] for c in provenance["calibrations"]] == [fitted["calibration"]]
    assert [j["id"] for j in provenance["jobs"]] == fitted["jobs"]  # the measurement's and the record's chain
    assert "Traceback" not in files["provenance.json"].decode()
    assert [(a["id"], a["in_archive"]) for a in provenance["artifacts"]] == [(fitted["artifact"]["id"],
                                                                                "flake-btf.tar")]
    assert provenance["inputs"] == fit["provenance"]["inputs"]


def test_the_model_in_the_archive_round_trips(api, fitted, sample_materials):
    archive = _archive(api.client.get(f"{URL}/{fitted['silver']}/export", headers=api.headers("viewer")))
    fit = json.loads(archive.read(f"material-{fitted['silver']}-v2/FIT.json"))
    elsewhere = api.client.post(URL, json=sample_materials["pearl"], headers=api.headers("technician")).json()["id"]
    body = {"parameters": fit["parameters"], "diagnostics": fit["diagnostics"],
            "pipeline_version": fit["pipeline_version"],
            "provenance": {k: fit["provenance"][k] for k in ("inputs", "options", "producer")}}
    stored = api.client.post(f"{URL}/{elsewhere}/models", json=body, headers=api.headers("technician"))
    assert stored.status_code == 201, stored.text
    again = stored.json()
    assert again["parameters"] == fit["parameters"] and again["diagnostics"] == fit["diagnostics"]
    assert again["provenance"]["parameters_sha256"] == fit["provenance"]["parameters_sha256"]
    assert again["provenance"]["inputs_sha256"] == fit["provenance"]["inputs_sha256"]


def test_export_caching_versions_and_permissions(api, fitted):
    silver = f"{URL}/{fitted['silver']}/export"
    first = api.client.get(silver, headers=api.headers("viewer"))
    second = api.client.get(silver, headers=api.headers("designer"))
    assert first.content == second.content  # the same bytes: no export time in it
    etag = first.headers["etag"]
    assert second.headers["etag"] == etag and first.headers["cache-control"] == "private, no-cache"
    cached = api.client.get(silver, headers=api.headers("viewer", **{"If-None-Match": etag}))
    assert cached.status_code == 304 and cached.content == b"" and cached.headers["etag"] == etag

    old = api.client.get(silver, params={"version": 1}, headers=api.headers("viewer"))
    archive = _archive(old)
    folder = f"material-{fitted['silver']}-v1"
    assert old.headers["etag"] != etag
    assert json.loads(archive.read(f"{folder}/FIT.json"))["parameters"]["brdf"]["kd"] == 0.07
    assert f"{folder}/flake-btf.tar" not in archive.namelist()  # its BTF hash names no artifact
    assert "no difference BTF is stored" in archive.read(f"{folder}/README.txt").decode()

    assert api.client.get(silver, params={"version": 3}, headers=api.headers("viewer")).status_code == 404
    assert api.client.get(f"{URL}/999999/export", headers=api.headers("viewer")).status_code == 404
    assert api.client.get(silver).status_code == 401

    bare = _archive(api.client.get(f"{URL}/{fitted['red']}/export", headers=api.headers("viewer")))
    assert sorted(bare.namelist()) == [f"material-{fitted['red']}/{name}" for name in
                                       ("README.txt", "material.json", "provenance.json")]
    assert "No fitted model yet" in bare.read(f"material-{fitted['red']}/README.txt").decode()


def test_a_search_exports_as_one_archive_of_folders_and_is_bounded(api, fitted, monkeypatch):
    silver, red = fitted["silver"], fitted["red"]
    response = api.client.get(f"{URL}/export", params={"manufacturer": "refl", "sort": "name"},
                              headers=api.headers("viewer"))
    archive = _archive(response)
    assert response.headers["content-disposition"] == 'attachment; filename="materials-export.zip"'
    index = json.loads(archive.read("index.json"))
    assert [(m["material_id"], m["folder"]) for m in index["materials"]] == [
        (red, f"material-{red}"), (silver, f"material-{silver}-v2")]  # the search's order: by name
    assert "2 materials matched" in archive.read("README.txt").decode()
    single = _archive(api.client.get(f"{URL}/{silver}/export", headers=api.headers("viewer")))
    for name in single.namelist():  # each folder is the material's own export
        assert archive.read(name) == single.read(name), name
    assert {n.split("/")[0] for n in archive.namelist() if "/" in n} == {f"material-{red}", f"material-{silver}-v2"}

    only = _archive(api.client.get(f"{URL}/export", params={"max_fit_error": 0.05}, headers=api.headers("viewer")))
    assert [m["material_id"] for m in json.loads(only.read("index.json"))["materials"]] == [silver]

    monkeypatch.setattr(export, "MAX_BULK_EXPORT", 1)
    too_many = api.client.get(f"{URL}/export", params={"manufacturer": "refl"}, headers=api.headers("viewer"))
    assert too_many.status_code == 422
    assert too_many.json()["error"]["message"] == ("the search matches 2 materials; one export holds at most 1: "
                                                   "narrow the filters")
    assert api.client.get(f"{URL}/export", params={"manufactur": "x"}, headers=api.headers("viewer")).status_code \
        == 422
    assert api.client.get(f"{URL}/export").status_code == 401
