"""Variants: a designer's edits of a fitted model (colour adjustments, an edited colour table, another paint's
flakes), each saved as a new variant; validated, listed newest first, deleted by their creator or an admin."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hypothesis_settings
from schema_fuzzing import app_schema
from schemathesis.checks import positive_data_acceptance

from carpaint import colour_table, recolour
from server import auth
from store import db
from store.fit_file import EXAMPLE as FIT_EXAMPLE

MATERIALS = "/api/v1/materials"
ADJUST = {"hue_shift_deg": -8.0, "saturation_scale": 1.15, "lightness_scale": 0.9}


@pytest.fixture
def fitted(api, sample_materials, fit_body):
    """Silver with two fitted-model versions, pearl with one, red with none: their ids."""
    ids = {}
    for name, fits in (("silver", 2), ("pearl", 1), ("red", 0)):
        response = api.client.post(MATERIALS, json=sample_materials[name], headers=api.headers("technician"))
        ids[name] = response.json()["id"]
        for kd in (0.05, 0.07)[:fits]:
            response = api.client.post(f"{MATERIALS}/{ids[name]}/models", json=fit_body(kd),
                                       headers=api.headers("technician"))
            assert response.status_code == 201, response.text
    return ids


def _directions(n: int = 400, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    def hemisphere() -> np.ndarray:
        v = rng.normal(size=(n, 3))
        v[:, 2] = np.abs(v[:, 2]) + 0.05
        return v / np.linalg.norm(v, axis=1, keepdims=True)
    return hemisphere(), hemisphere()


def _observed_chi(wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """A colour that shifts from warm at the specular peak to blue-ish away from it."""
    theta_h = np.arccos(np.clip(((wi + wo) / np.linalg.norm(wi + wo, axis=1, keepdims=True))[:, 2], -1, 1))
    rgb = np.stack([1.3 - 0.4 * theta_h, np.ones_like(theta_h), 0.7 + 0.4 * theta_h], axis=1)
    return colour_table.observed_chi(rgb)[0]


@pytest.fixture(params=["half-diff", "scattered"])
def table(request) -> dict:
    """A colour table as carpaint writes it, fitted to synthetic observations."""
    wi, wo = _directions()
    chi = _observed_chi(wi, wo)
    if request.param == "half-diff":
        return colour_table.HalfDiffTable.fit(wi, wo, chi, shape=(8, 5)).to_json()
    return colour_table.ScatteredTable.build(wi, wo, chi, voxel_deg=10.0).to_json()


def post(api, material_id: int, body: dict, role: str = "designer"):
    return api.client.post(f"{MATERIALS}/{material_id}/variants", json=body, headers=api.headers(role))


def test_create_returns_the_variant_and_its_location_on_the_latest_version(api, fitted):
    response = post(api, fitted["silver"], {"name": "Silver, warmer", "edit": ADJUST})
    assert response.status_code == 201, response.text
    body = response.json()
    assert response.headers["Location"] == f"/api/v1/variants/{body['id']}"
    assert body["material_id"] == fitted["silver"] and body["fitted_model_version"] == 2  # the latest
    assert body["edit"] == {**ADJUST, "colour_table": None, "chromaticity_map": None}
    assert body["flakes_from"] is None and body["created_by"] == "designer-user"
    again = api.client.get(response.headers["Location"], headers=api.headers("viewer"))
    assert again.status_code == 200 and again.json() == body


def test_a_version_and_another_paints_flakes_can_be_named(api, fitted):
    response = post(api, fitted["silver"], {"name": "Silver v1 with pearl flakes", "fitted_model_version": 1,
                                            "flakes_from": {"material_id": fitted["pearl"], "version": 1}})
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["fitted_model_version"] == 1
    assert body["flakes_from"] == {"material_id": fitted["pearl"], "version": 1}
    assert body["edit"] == {"hue_shift_deg": 0.0, "saturation_scale": 1.0, "lightness_scale": 1.0,
                            "colour_table": None, "chromaticity_map": None}  # no edit given: as fitted


def test_an_edited_colour_table_round_trips_and_still_loads_in_carpaint(api, fitted, table):
    response = post(api, fitted["silver"], {"name": "Silver, edited table", "edit": {"colour_table": table}})
    assert response.status_code == 201, response.text
    stored = api.client.get(response.headers["Location"], headers=api.headers("viewer")).json()
    assert stored["edit"]["colour_table"] == table
    original, loaded = colour_table.from_json(table), colour_table.from_json(stored["edit"]["colour_table"])
    wi, wo = _directions(50, seed=9)
    np.testing.assert_allclose(loaded(wi, wo), original(wi, wo))
    listed = api.client.get(f"{MATERIALS}/{fitted['silver']}/variants", headers=api.headers("viewer")).json()
    assert listed["items"][0]["colour_table_kind"] == table["kind"] and "edit" not in listed["items"][0]


def _half_diff() -> dict:
    wi, wo = _directions()
    return colour_table.HalfDiffTable.fit(wi, wo, _observed_chi(wi, wo), shape=(4, 3)).to_json()


def _malformed() -> list[tuple[str, dict, str]]:
    good = _half_diff()
    scattered = colour_table.ScatteredTable.build(*_directions(), _observed_chi(*_directions()),
                                                  voxel_deg=20.0).to_json()
    return [
        ("chi grid of the wrong size", {**good, "chi": good["chi"][:3]}, "must be 4 x 3 x 3"),
        ("nodes out of order", {**good, "theta_h_nodes_rad": good["theta_h_nodes_rad"][::-1]}, "increasing"),
        ("unknown kind", {**good, "kind": "spectral"}, "kind"),
        ("a missing part", {k: v for k, v in good.items() if k != "theta_d_nodes_rad"}, "theta_d_nodes_rad"),
        ("two channels", {**good, "chi": [[rgb[:2] for rgb in row] for row in good["chi"]]}, "chi"),
        ("a negative chi", {**good, "chi": [[[-1.0, 1.0, 1.0]] * 3] * 4}, "chi"),
        ("black entries", {**good, "chi": [[[0.0, 0.0, 0.0]] * 3] * 4}, "channel above zero"),
        ("an angle beyond 90 degrees", {**good, "theta_d_nodes_rad": [0.0, 1.0, 2.0]}, "theta_d_nodes_rad"),
        ("fewer chi than points", {**scattered, "chi": scattered["chi"][:-1]}, "one RGB per point"),
    ]


@pytest.mark.parametrize(("case", "bad", "says"), _malformed(), ids=[c[0] for c in _malformed()])
def test_a_malformed_colour_table_is_a_422_naming_it(api, fitted, case, bad, says):
    response = post(api, fitted["silver"], {"name": "broken", "edit": {"colour_table": bad}})
    assert response.status_code == 422, f"{case}: {response.text[:300]}"
    error = response.json()["error"]
    assert error["code"] == "validation_error"
    assert any(d["field"].startswith("body.edit.colour_table") for d in error["details"]), error
    assert says in error["message"], error["message"]
    listed = api.client.get(f"{MATERIALS}/{fitted['silver']}/variants", headers=api.headers("viewer")).json()
    assert listed["total"] == 0


@pytest.mark.parametrize(("edit", "field"), [({"hue_shift_deg": 181}, "hue_shift_deg"),
                                             ({"saturation_scale": 0}, "saturation_scale"),
                                             ({"lightness_scale": -1}, "lightness_scale"),
                                             ({"brightness": 2}, "brightness")])
def test_adjustments_out_of_range_or_unknown_are_a_422(api, fitted, edit, field):
    response = post(api, fitted["silver"], {"name": "x", "edit": edit})
    assert response.status_code == 422, response.text
    assert response.json()["error"]["details"][0]["field"] == f"body.edit.{field}"


def test_missing_versions_and_materials_are_json_errors(api, fitted):
    silver, pearl = fitted["silver"], fitted["pearl"]
    cases = [
        (silver, {"name": "x", "fitted_model_version": 3}, 404, f"material {silver} has no fitted-model version 3"),
        (silver, {"name": "x", "flakes_from": {"material_id": pearl, "version": 2}}, 404,
         f"material {pearl} has no fitted-model version 2"),
        (silver, {"name": "x", "flakes_from": {"material_id": 999999, "version": 1}}, 404,
         "flakes_from: no material with id 999999"),
        (fitted["red"], {"name": "x"}, 409, "has no fitted model yet"),
        (999999, {"name": "x"}, 404, "no material with id 999999"),
    ]
    for material_id, body, status, message in cases:
        response = post(api, material_id, body)
        assert response.status_code == status, response.text
        assert message in response.json()["error"]["message"]
    assert api.client.get(f"{MATERIALS}/{silver}/variants", headers=api.headers("viewer")).json()["total"] == 0


@pytest.mark.parametrize(("role", "status"), [("viewer", 403), ("technician", 403), ("designer", 201),
                                              ("admin", 201)])
def test_only_designers_and_admins_save_variants_and_everyone_reads_them(api, fitted, role, status):
    response = post(api, fitted["silver"], {"name": f"by {role}", "edit": ADJUST}, role=role)
    assert response.status_code == status, response.text
    if status == 403:
        assert "variants:write" in response.json()["error"]["message"]
        return
    for reader in auth.ROLES:
        got = api.client.get(response.headers["Location"], headers=api.headers(reader))
        assert got.status_code == 200 and got.json()["name"] == f"by {role}"


def test_a_new_edit_is_a_new_variant_listed_newest_first_with_pages(api, fitted):
    ids = [post(api, fitted["silver"], {"name": "Silver, warmer", "edit": {"hue_shift_deg": -2.0 * i}}).json()["id"]
           for i in range(5)]
    assert len(set(ids)) == 5  # same name, never overwritten
    url = f"{MATERIALS}/{fitted['silver']}/variants"
    seen = []
    for offset in (0, 2, 4):
        page = api.client.get(url, params={"limit": 2, "offset": offset}, headers=api.headers("viewer")).json()
        assert page["total"] == 5 and page["limit"] == 2 and page["offset"] == offset
        seen += [(item["id"], item["hue_shift_deg"]) for item in page["items"]]
    assert seen == [(i, -2.0 * n) for n, i in reversed(list(enumerate(ids)))]
    other = api.client.get(f"{MATERIALS}/{fitted['pearl']}/variants", headers=api.headers("viewer")).json()
    assert other == {"items": [], "total": 0, "limit": 50, "offset": 0}


def test_the_creator_or_an_admin_deletes_a_variant(api, engine, fitted):
    with db.session_scope(engine) as session:
        other = auth.get_or_create_user(session, name="other-designer", role="designer")
        other_key = auth.create_api_key(session, owner=other, name="test")[1]
    mine = post(api, fitted["silver"], {"name": "mine"}).json()["id"]
    theirs = post(api, fitted["silver"], {"name": "theirs"}).json()["id"]
    url = "/api/v1/variants/{}"
    assert api.client.delete(url.format(mine), headers=api.headers("viewer")).status_code == 403
    refused = api.client.delete(url.format(mine), headers={"Authorization": f"Bearer {other_key}"})
    assert refused.status_code == 403 and "only its creator or an admin" in refused.json()["error"]["message"]
    assert api.client.delete(url.format(mine), headers=api.headers("designer")).status_code == 204
    assert api.client.get(url.format(mine), headers=api.headers("viewer")).status_code == 404
    assert api.client.delete(url.format(theirs), headers=api.headers("admin")).status_code == 204
    gone = api.client.delete(url.format(theirs), headers=api.headers("admin"))
    assert gone.status_code == 404 and gone.json()["error"]["message"] == f"no variant with id {theirs}"


def test_fuzzed_bodies_on_a_real_material_get_no_5xx_and_conforming_answers(api, engine, settings, fitted):
    """schemathesis on POST .../variants with the path fixed to a fitted material, so its bodies reach the
    validation and the store (test_schemathesis.py's fuzzed ids mostly find no material). A schema-valid
    colour table may rightly be a 422 (a chi grid of another size than its nodes), so only "valid data is
    accepted" is left out."""
    schema = app_schema(settings, engine, api.keys["designer"])
    operation = schema["/api/v1/materials/{material_id}/variants"]["POST"]

    def on_silver(case):
        case.path_parameters = {"material_id": fitted["silver"]}
        return case

    statuses = []

    @given(case=operation.as_strategy(auth_storage=schema.auth).map(on_silver))
    @hypothesis_settings(max_examples=40, deadline=None, derandomize=True, database=None,
                         suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                                HealthCheck.filter_too_much])
    def check(case):
        statuses.append(case.call_and_validate(excluded_checks=[positive_data_acceptance]).status_code)

    check()
    assert 201 in statuses and 422 in statuses, str(statuses)  # some bodies were stored, some refused


def test_the_documented_example_body_is_accepted(api, fitted):
    examples = api.client.get("/openapi.json").json()["components"]["schemas"]["VariantCreate"]["examples"]
    response = post(api, fitted["silver"], examples[0])  # silver has the version 2 it names
    assert response.status_code == 201, response.text
    second = {k: v for k, v in examples[1].items() if k != "flakes_from"}  # its flakes' material is not here
    assert post(api, fitted["silver"], second).status_code == 201


# --- the chromaticity map (carpaint.recolour applied by the server) ------------------------------------------

WARMER = [[1.1, 0.05, -0.03], [-0.02, 0.95, 0.02]]


@pytest.fixture
def real_fit(api, sample_materials) -> int:
    """A material whose fitted model is a real FIT.json (store/fit_example.json: a BRDF and a half-diff table)."""
    material = api.client.post(MATERIALS, json=sample_materials["pearl"], headers=api.headers("technician")).json()
    body = {"parameters": FIT_EXAMPLE, "pipeline_version": "0.1.0",
            "provenance": {"inputs": [{"role": "bundle", "sha256": "b" * 64}], "producer": "test"}}
    response = api.client.post(f"{MATERIALS}/{material['id']}/models", json=body, headers=api.headers("technician"))
    assert response.status_code == 201, response.text
    return material["id"]


def _expected(matrix, table: dict | None = None) -> tuple[np.ndarray, int]:
    done = recolour.recolour_table(colour_table.from_json(table or FIT_EXAMPLE["colour_table"]), np.asarray(matrix))
    return done.table.values, done.out_of_gamut


def test_a_map_is_applied_by_carpaint_and_the_edited_table_stored_with_its_delta_e(api, real_fit):
    response = post(api, real_fit, {"name": "warmer", "edit": {"chromaticity_map": {"matrix": WARMER}}})
    assert response.status_code == 201, response.text
    body = api.client.get(response.headers["Location"], headers=api.headers("viewer")).json()
    assert body["edit"]["chromaticity_map"] == {"matrix": WARMER, "control_points": None}
    assert body["edit"]["colour_table"] is None  # the edit as sent; the table it makes is the result's
    values, out = _expected(WARMER)
    result = body["result"]
    np.testing.assert_allclose(result["colour_table"]["chi"], values, atol=1e-12)
    assert result["colour_table"]["theta_h_nodes_rad"] == FIT_EXAMPLE["colour_table"]["theta_h_nodes_rad"]
    assert result["entries"] == values.shape[0] * values.shape[1] and result["out_of_gamut_entries"] == out
    assert [d["aspecular_deg"] for d in result["delta_e"]] == [15.0, 45.0, 110.0]
    assert all(d["delta_e_2000"] > 0.1 for d in result["delta_e"])
    listed = api.client.get(f"{MATERIALS}/{real_fit}/variants", headers=api.headers("viewer")).json()["items"][0]
    assert listed["delta_e"] == result["delta_e"]


def test_control_points_are_solved_on_the_server_and_an_agreeing_matrix_is_accepted(api, real_fit):
    source = [[0.3, 0.3], [0.5, 0.2], [0.2, 0.6], [0.35, 0.35]]
    target = recolour.apply_affine(np.asarray(WARMER), np.asarray(source)).tolist()
    points = [{"source": s, "target": t} for s, t in zip(source, target, strict=True)]
    response = post(api, real_fit, {"name": "by points", "edit": {"chromaticity_map": {"control_points": points}}})
    assert response.status_code == 201, response.text
    stored = response.json()["edit"]["chromaticity_map"]
    np.testing.assert_allclose(stored["matrix"], WARMER, atol=1e-12)
    assert stored["control_points"] == points
    both = {"control_points": points, "matrix": (np.asarray(WARMER) + 4e-7).tolist()}  # within 1e-6
    assert post(api, real_fit, {"name": "both", "edit": {"chromaticity_map": both}}).status_code == 201


def test_a_map_far_out_of_the_triangle_brings_entries_back_and_counts_them(api, real_fit):
    push = [[1.0, 0.0, 0.4], [0.0, 1.0, 0.0]]  # r + 0.4: most entries leave the triangle
    result = post(api, real_fit, {"name": "too red", "edit": {"chromaticity_map": {"matrix": push}}}).json()["result"]
    values, out = _expected(push)
    assert out > 0 and result["out_of_gamut_entries"] == out
    chi = np.asarray(result["colour_table"]["chi"])
    assert np.all(chi >= 0) and np.allclose(chi.mean(-1), np.asarray(FIT_EXAMPLE["colour_table"]["chi"]).mean(-1))


def test_a_map_applies_to_an_edited_table_when_one_is_given(api, real_fit, table):
    response = post(api, real_fit, {"name": "both", "edit": {"colour_table": table,
                                                              "chromaticity_map": {"matrix": WARMER}}})
    assert response.status_code == 201, response.text
    np.testing.assert_allclose(response.json()["result"]["colour_table"]["chi"], _expected(WARMER, table)[0],
                               atol=1e-12)


def test_preview_says_what_an_edit_makes_without_saving_and_a_viewer_may_ask(api, real_fit):
    url = f"{MATERIALS}/{real_fit}/variants/preview"
    response = api.client.post(url, json={"edit": {"chromaticity_map": {"matrix": WARMER}}},
                               headers=api.headers("viewer"))
    assert response.status_code == 200, response.text
    saved = post(api, real_fit, {"name": "warmer", "edit": {"chromaticity_map": {"matrix": WARMER}}}).json()
    assert response.json() == saved["result"]
    unchanged = api.client.post(url, json={}, headers=api.headers("viewer")).json()
    assert unchanged["colour_table"] == FIT_EXAMPLE["colour_table"] and unchanged["out_of_gamut_entries"] == 0
    assert all(d["delta_e_2000"] == 0 for d in unchanged["delta_e"])
    listed = api.client.get(f"{MATERIALS}/{real_fit}/variants", headers=api.headers("viewer")).json()
    assert listed["total"] == 1  # previews are not saved


def test_an_edit_keeping_the_colours_has_no_result(api, fitted):
    body = post(api, fitted["silver"], {"name": "adjusted", "edit": ADJUST}).json()
    assert body["result"] is None
    assert api.client.get(f"{MATERIALS}/{fitted['silver']}/variants",
                          headers=api.headers("viewer")).json()["items"][0]["delta_e"] is None


def test_a_map_on_a_model_without_a_colour_table_is_a_409(api, fitted):
    response = post(api, fitted["silver"], {"name": "x", "edit": {"chromaticity_map": {"matrix": WARMER}}})
    assert response.status_code == 409, response.text
    assert "no colour table and BRDF to edit" in response.json()["error"]["message"]


COLLINEAR = [{"source": [0.1 * i, 0.1 * i], "target": [0.1 * i, 0.2]} for i in (1, 2, 3)]


@pytest.mark.parametrize(("case", "mapping", "field", "says"), [
    ("nothing", {}, "body.edit.chromaticity_map", "give a matrix, control_points, or both"),
    ("3 x 3", {"matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "body.edit.chromaticity_map.matrix", "at most 2"),
    ("2 x 2", {"matrix": [[1, 0], [0, 1]]}, "body.edit.chromaticity_map.matrix.0", "at least 3"),
    ("huge", {"matrix": [[1e9, 0, 0], [0, 1, 0]]}, "body.edit.chromaticity_map.matrix.0.0", "less than or equal"),
    ("two pairs", {"control_points": COLLINEAR[:2]}, "body.edit.chromaticity_map.control_points", "at least 3"),
    ("on a line", {"control_points": COLLINEAR}, "body.edit.chromaticity_map", "lie on one line"),
    ("disagreeing", {"control_points": [{"source": [0.3, 0.3], "target": [0.3, 0.3]},
                                        {"source": [0.5, 0.2], "target": [0.5, 0.2]},
                                        {"source": [0.2, 0.6], "target": [0.2, 0.6]}], "matrix": WARMER},
     "body.edit.chromaticity_map", "not the control points' solution"),
    ("a point far off", {"control_points": [{"source": [5, 0], "target": [0, 0]}] * 3},
     "body.edit.chromaticity_map.control_points.0.source.0", "less than or equal"),
    ("unknown part", {"matrix": WARMER, "shear": 1}, "body.edit.chromaticity_map.shear", "Extra"),
])
def test_a_malformed_map_is_a_422_naming_it(api, real_fit, case, mapping, field, says):
    for url in (f"{MATERIALS}/{real_fit}/variants", f"{MATERIALS}/{real_fit}/variants/preview"):
        response = api.client.post(url, json={"name": "x", "edit": {"chromaticity_map": mapping}}
                                   if url.endswith("variants") else {"edit": {"chromaticity_map": mapping}},
                                   headers=api.headers("designer"))
        assert response.status_code == 422, f"{case}: {response.text[:300]}"
        error = response.json()["error"]
        assert any(d["field"] == field for d in error["details"]), (case, error["details"])
        assert says in error["message"], (case, error["message"])
