"""Materials: create, list, search, filter, paginate, detail; fitted models are versions, never overwritten."""

from __future__ import annotations

import copy
import datetime as dt

import numpy as np
import pytest
from sqlalchemy import update

from carpaint.fit.result import FitResult
from carpaint.multiangle import display_colours, hex_colours, radiance_factors
from server.materials.service import canonical_sha256
from store.fit_file import EXAMPLE as FIT_EXAMPLE
from store.models import Material

URL = "/api/v1/materials"


@pytest.fixture
def three(api, sample_materials):
    """Silver, pearl and red, created a day apart (red newest)."""
    ids = {}
    for name in ("silver", "pearl", "red"):
        response = api.client.post(URL, json=sample_materials[name], headers=api.headers("technician"))
        assert response.status_code == 201, response.text
        ids[name] = response.json()["id"]
    return ids


def _backdate(engine, ids):
    base = dt.datetime(2025, 6, 1, 12, tzinfo=dt.UTC)
    with engine.begin() as connection:
        for days, name in enumerate(("silver", "pearl", "red")):
            connection.execute(update(Material).where(Material.id == ids[name])
                               .values(created_at=base + dt.timedelta(days=days)))


def names(response) -> list[str]:
    assert response.status_code == 200, response.text
    return [item["name"].split(",")[0] for item in response.json()["items"]]


def test_create_returns_the_material_and_its_location(api, sample_materials):
    response = api.client.post(URL, json={**sample_materials["silver"], "tags": ["Metallic ", "metallic", "silver"]},
                               headers=api.headers("technician"))
    assert response.status_code == 201
    body = response.json()
    assert response.headers["Location"] == f"{URL}/{body['id']}"
    assert body["tags"] == ["metallic", "silver"]  # normalised, deduplicated
    assert body["latest_version"] is None
    assert dt.datetime.fromisoformat(body["created_at"]).tzinfo is not None


@pytest.mark.parametrize(("body", "field"), [
    ({"name": ""}, "body.name"),
    ({"name": "x", "tags": ["bad tag!"]}, "body.tags.0"),
    ({"name": "x", "colour": "red"}, "body.colour"),
    ({}, "body.name"),
])
def test_create_validates_with_field_messages(api, body, field):
    response = api.client.post(URL, json=body, headers=api.headers("technician"))
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["code"] == "validation_error" and field in error["message"]
    assert any(detail["field"] == field for detail in error["details"])


def test_list_is_newest_first_with_total(api, engine, three):
    _backdate(engine, three)
    response = api.client.get(URL, headers=api.headers("viewer"))
    assert names(response) == ["Candy red", "Green-blue pearl", "Silver metallic"]
    assert response.json()["total"] == 3


@pytest.mark.parametrize(("query", "expected"), [
    ({"q": "PEARL"}, ["Green-blue pearl"]),  # name, any case
    ({"q": "aluminium"}, ["Silver metallic"]),  # notes
    ({"q": "100%"}, ["Candy red"]),  # LIKE wildcards are literal
    ({"q": "_"}, []),
    ({"tag": "metallic"}, ["Silver metallic"]),
    ({"tag": ["solid", "red"]}, ["Candy red"]),  # all of several tags
    ({"tag": ["solid", "silver"]}, []),
    ({"paint_code": "gbp1"}, ["Green-blue pearl"]),
    ({"manufacturer": "reflex"}, ["Candy red", "Silver metallic"]),
    ({"created_after": "2025-06-02T00:00:00Z"}, ["Candy red", "Green-blue pearl"]),
    ({"created_before": "2025-06-02T12:00:00"}, ["Silver metallic"]),  # no offset: UTC; before is exclusive
    ({"created_after": "2025-06-02T12:00:00+00:00", "created_before": "2025-06-03T12:00:00Z"}, ["Green-blue pearl"]),
    ({"q": "e", "manufacturer": "Reflex", "tag": "red"}, ["Candy red"]),
])
def test_search_and_filters(api, engine, three, query, expected):
    _backdate(engine, three)
    response = api.client.get(URL, params=query, headers=api.headers("viewer"))
    assert names(response) == expected
    assert response.json()["total"] == len(expected)


def test_pagination_walks_every_material_once(api, sample_materials):
    for n in range(7):
        api.client.post(URL, json={**sample_materials["silver"], "name": f"Panel {n}"},
                        headers=api.headers("technician"))
    seen = []
    for offset in range(0, 7, 3):
        page = api.client.get(URL, params={"limit": 3, "offset": offset}, headers=api.headers("viewer")).json()
        assert page["total"] == 7 and (page["limit"], page["offset"]) == (3, offset)
        seen += [item["name"] for item in page["items"]]
    assert sorted(seen) == [f"Panel {n}" for n in range(7)]
    for bad in ({"limit": 0}, {"limit": 201}, {"offset": -1}, {"created_after": "yesterday"}):
        response = api.client.get(URL, params=bad, headers=api.headers("viewer"))
        assert response.status_code == 422 and response.json()["error"]["code"] == "validation_error"


def test_a_fit_json_as_parameters_is_checked_against_its_schema_and_kept_as_sent(api, three, fit_body):
    url, headers = f"{URL}/{three['silver']}/models", api.headers("technician")
    stored = api.client.post(url, json={**fit_body(), "parameters": FIT_EXAMPLE}, headers=headers)
    assert stored.status_code == 201, stored.text
    assert stored.json()["parameters"] == FIT_EXAMPLE
    assert stored.json()["provenance"]["parameters_sha256"] == canonical_sha256(FIT_EXAMPLE)
    broken = copy.deepcopy(FIT_EXAMPLE)
    del broken["brdf"]["lobes"][0]["F0"]
    refused = api.client.post(url, json={**fit_body(), "parameters": broken}, headers=headers)
    assert refused.status_code == 422 and refused.json()["error"]["code"] == "validation_error"
    assert "F0" in refused.text and "lobes" in refused.text, refused.text
    assert api.client.get(url, headers=headers).json()["total"] == 1


def test_a_refit_adds_a_version_and_keeps_the_old_one(api, three, fit_body):
    material = f"{URL}/{three['silver']}"
    headers = api.headers("technician")
    first = api.client.post(f"{material}/models", json=fit_body(0.05), headers=headers)
    assert first.status_code == 201 and first.json()["version"] == 1
    assert first.headers["Location"] == f"{material}/models/1"
    second = api.client.post(f"{material}/models", json=fit_body(0.07, pipeline="0.2.0"), headers=headers)
    assert second.status_code == 201 and second.json()["version"] == 2

    versions = api.client.get(f"{material}/models", headers=api.headers("viewer")).json()
    assert [(v["version"], v["parameters"]["kd"][0], v["pipeline_version"]) for v in versions["items"]] == \
        [(1, 0.05, "0.1.0"), (2, 0.07, "0.2.0")]
    assert (versions["total"], versions["limit"], versions["offset"]) == (2, 50, 0)
    latest = api.client.get(f"{material}/models", params={"offset": 1}, headers=api.headers("viewer")).json()
    assert latest["items"] == [second.json()] and latest["total"] == 2
    one = api.client.get(f"{material}/models/1", headers=api.headers("viewer")).json()
    assert one == first.json()

    detail = api.client.get(material, headers=api.headers("viewer")).json()
    assert detail["latest_version"] == 2 and detail["latest_model"]["version"] == 2
    assert detail["latest_model"]["parameters"]["kd"] == [0.07] * 3
    assert [v["version"] for v in detail["versions"]] == [1, 2]
    other = api.client.get(f"{URL}/{three['pearl']}", headers=api.headers("viewer")).json()
    assert other["latest_model"] is None and other["versions"] == []
    listed = {m["id"]: m["latest_version"] for m in api.client.get(URL, headers=api.headers("viewer")).json()["items"]}
    assert listed == {three["silver"]: 2, three["pearl"]: None, three["red"]: None}


def test_provenance_hashes_are_computed_by_the_server(api, three, fit_body):
    body = fit_body(bundle_sha="b" * 64)
    model = api.client.post(f"{URL}/{three['red']}/models", json=body, headers=api.headers("admin")).json()
    provenance = model["provenance"]
    assert provenance["parameters_sha256"] == canonical_sha256(body["parameters"])
    assert provenance["inputs_sha256"] == canonical_sha256([["bundle", "b" * 64]])
    assert provenance["inputs"] == [{"role": "bundle", "sha256": "b" * 64, "artifact_id": None}]
    assert provenance["options"] == {"method": "sr1"} and provenance["producer"] == "test"


def test_provenance_must_name_this_materials_artifacts_truthfully(api, three, fit_body):
    headers = api.headers("admin")
    artifact = api.client.post(f"{URL}/{three['silver']}/artifacts?kind=bundle", content=b"bundle bytes",
                               headers=headers).json()
    good = fit_body(bundle_sha=artifact["sha256"])
    good["provenance"]["inputs"][0]["artifact_id"] = artifact["id"]
    assert api.client.post(f"{URL}/{three['silver']}/models", json=good, headers=headers).status_code == 201
    wrong_hash = fit_body(bundle_sha="c" * 64)
    wrong_hash["provenance"]["inputs"][0]["artifact_id"] = artifact["id"]
    response = api.client.post(f"{URL}/{three['silver']}/models", json=wrong_hash, headers=headers)
    assert response.status_code == 422 and "has sha256" in response.json()["error"]["message"]
    response = api.client.post(f"{URL}/{three['pearl']}/models", json=good, headers=headers)
    assert response.status_code == 422 and "has no artifact" in response.json()["error"]["message"]
    huge = fit_body()
    huge["provenance"]["inputs"][0]["artifact_id"] = 2**31  # over the ids' 32 bits: our 422, not the database's
    response = api.client.post(f"{URL}/{three['silver']}/models", json=huge, headers=headers)
    assert response.status_code == 422
    assert response.json()["error"]["details"][0]["field"] == "body.provenance.inputs.0.artifact_id"


def test_unknown_material_or_version_is_a_json_404(api, three):
    for path in (f"{URL}/999999", f"{URL}/999999/models", f"{URL}/{three['red']}/models/3"):
        response = api.client.get(path, headers=api.headers("viewer"))
        assert response.status_code == 404
        assert response.json()["error"]["code"] == "not_found"
    assert "no material with id 999999" in api.client.get(f"{URL}/999999", headers=api.headers("viewer")).text


def test_a_lost_race_for_the_next_version_takes_the_one_after(api, three, fit_body, monkeypatch):
    from store import fitted_models as service

    material = f"{URL}/{three['silver']}"
    headers = api.headers("technician")
    assert api.client.post(f"{material}/models", json=fit_body(), headers=headers).json()["version"] == 1
    real = service.latest_version
    calls = []

    def stale_once(session, *, material_id):  # as if another writer committed version 1 after we looked
        calls.append(material_id)
        return None if len(calls) == 1 else real(session, material_id=material_id)

    monkeypatch.setattr(service, "latest_version", stale_once)
    response = api.client.post(f"{material}/models", json=fit_body(0.09), headers=headers)
    assert response.status_code == 201 and response.json()["version"] == 2 and len(calls) == 2
    versions = api.client.get(f"{material}/models", headers=headers).json()["items"]
    assert [(v["version"], v["parameters"]["kd"][0]) for v in versions] == [(1, 0.05), (2, 0.09)]


@pytest.mark.parametrize("when", ["0001-01-01T00:00:00+01:00", "9999-12-31T23:00:00-02:00"])
def test_a_date_filter_outside_utc_is_a_422_not_a_500(api, when):
    response = api.client.get("/api/v1/materials", params={"created_after": when}, headers=api.headers("viewer"))
    assert response.status_code == 422, response.text
    assert "out of range in UTC" in response.json()["error"]["message"]


def test_the_list_gives_each_latest_models_colour_swatch(api, three, fit_body):
    """At aspecular 15, 45, 110 degrees (carpaint.multiangle) from the latest version's brdf and colour table; none
    for a model without them or a material without a model. The same answer on a second read (from the cache)."""
    headers = api.headers("technician")
    silver, pearl = f"{URL}/{three['silver']}", f"{URL}/{three['pearl']}"
    assert api.client.post(f"{silver}/models", json=fit_body(0.05), headers=headers).status_code == 201
    assert api.client.post(f"{silver}/models", json={**fit_body(), "parameters": FIT_EXAMPLE},
                           headers=headers).status_code == 201
    assert api.client.post(f"{pearl}/models", json=fit_body(0.05), headers=headers).status_code == 201
    listed = api.client.get(URL, headers=api.headers("viewer")).json()["items"]
    swatches = {m["id"]: m["swatch"] for m in listed}
    assert swatches[three["pearl"]] is None and swatches[three["red"]] is None  # no brdf; no model
    expected = radiance_factors(FitResult.from_json(FIT_EXAMPLE).f_hom)
    got = swatches[three["silver"]]
    assert [c["aspecular_deg"] for c in got] == [15, 45, 110]
    np.testing.assert_allclose([c["radiance_factor"] for c in got], expected, rtol=1e-5, atol=1e-6)
    assert [c["hex"] for c in got] == hex_colours(display_colours(np.array([c["radiance_factor"] for c in got])))
    assert api.client.get(URL, headers=api.headers("viewer")).json()["items"] == listed
