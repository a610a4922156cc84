"""The materials list's orders and its filters on the latest fitted model (fit error, lobe count), on both
databases; and the migration that fills the fit-quality columns of models stored before it."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import JSON, column, insert, select, table, update

from store import db
from store.models import FittedModel, Material

URL = "/api/v1/materials"

# name, manufacturer, and the fits it gets in order (the last is its latest): (diagnostics, parameters)
MATERIALS = {
    "silver": ("Silver metallic", "Reflex Coatings GmbH",
               [({"fit_error": 0.09, "lobes": 1}, {}), ({"fit_error": 0.02, "lobes": 2}, {})]),
    "pearl": ("Green-blue pearl", "Chroma",  # as paintlab fit writes it: lobe_errors of the chosen lobe_count
              [({}, {"lobe_count": 3, "lobe_errors": {"2": 0.2, "3": 0.05}})]),
    "red": ("Candy red", "reflex", []),  # no model
    "blue": ("alpine blue", None, [({"relative_rms": 0.05}, {"lobes": [{"ks": 0.4}]})]),  # one lobe, by the list
}


@pytest.fixture
def four(api, engine, fit_body):
    """The materials above, created a day apart in that order (blue newest)."""
    ids = {}
    base = dt.datetime(2025, 6, 1, 12, tzinfo=dt.UTC)
    for day, (key, (name, manufacturer, fits)) in enumerate(MATERIALS.items()):
        created = api.client.post(URL, json={"name": name, "manufacturer": manufacturer},
                                  headers=api.headers("technician"))
        assert created.status_code == 201, created.text
        ids[key] = created.json()["id"]
        for diagnostics, parameters in fits:
            body = {**fit_body(), "diagnostics": diagnostics, "parameters": parameters or {"kd": [0.1] * 3}}
            response = api.client.post(f"{URL}/{ids[key]}/models", json=body, headers=api.headers("technician"))
            assert response.status_code == 201, response.text
        with engine.begin() as connection:
            connection.execute(update(Material).where(Material.id == ids[key])
                               .values(created_at=base + dt.timedelta(days=day)))
    return ids


def keys(four, response) -> list[str]:
    assert response.status_code == 200, response.text
    by_id = {v: k for k, v in four.items()}
    return [by_id[item["id"]] for item in response.json()["items"]]


SORTS = [
    (None, ["blue", "red", "pearl", "silver"]),  # newest first, as before
    ("-created_at", ["blue", "red", "pearl", "silver"]),
    ("created_at", ["silver", "pearl", "red", "blue"]),
    ("name", ["blue", "red", "pearl", "silver"]),  # any case: "alpine blue" first
    ("-name", ["silver", "pearl", "red", "blue"]),
    ("fit_error", ["silver", "pearl", "blue", "red"]),  # the latest model's (0.02); 0.05 tie by id; none last
    ("-fit_error", ["blue", "pearl", "silver", "red"]),  # ties by id descending; none still last
]
FILTERS = [
    ({"max_fit_error": 0.05}, ["blue", "pearl", "silver"]),  # inclusive; silver by its latest model (0.02)
    ({"max_fit_error": 0.03}, ["silver"]),
    ({"min_fit_error": 0.05}, ["blue", "pearl"]),
    ({"min_fit_error": 0.03, "max_fit_error": 0.06}, ["blue", "pearl"]),
    ({"max_fit_error": 1e6}, ["blue", "pearl", "silver"]),  # a material without a model matches no bound
    ({"lobes": 1}, ["blue"]),  # silver's first model had one lobe, its latest two
    ({"lobes": 2}, ["silver"]),
    ({"min_lobes": 2}, ["pearl", "silver"]),
    ({"max_lobes": 2}, ["blue", "silver"]),
    ({"min_lobes": 2, "max_lobes": 2}, ["silver"]),
    ({"manufacturer": "REFLEX"}, ["red", "silver"]),  # a substring, any case
    ({"manufacturer": "coatings g"}, ["silver"]),
    ({"manufacturer": "%"}, []),  # LIKE wildcards are literal
    ({"manufacturer": "reflex", "max_fit_error": 0.1}, ["silver"]),
    ({"lobes": 2, "sort": "name"}, ["silver"]),
    ({"min_fit_error": 0.5, "max_fit_error": 0.1}, []),  # a schema-valid request: empty, not refused
]


def test_sort_orders_and_filters_on_fit_quality_lobes_and_manufacturer(api, four):
    # one test over the cases (not one per case): the four materials and their fits are most of its time
    for sort, expected in SORTS:
        params = {"sort": sort} if sort else {}
        assert keys(four, api.client.get(URL, params=params, headers=api.headers("viewer"))) == expected, sort
    for query, expected in FILTERS:
        response = api.client.get(URL, params=query, headers=api.headers("viewer"))
        assert keys(four, response) == expected, query
        assert response.json()["total"] == len(expected), query


def test_sorted_pages_walk_every_material_once_with_ties_by_id(api, fit_body):
    ids = []
    for n in range(7):  # names tie in pairs and fit errors in threes: the id must break the ties
        material = api.client.post(URL, json={"name": f"Panel {n // 2}"}, headers=api.headers("technician")).json()
        ids.append(material["id"])
        body = {**fit_body(), "diagnostics": {"fit_error": [0.1, 0.2][n % 2] if n < 6 else None}}
        api.client.post(f"{URL}/{material['id']}/models", json=body, headers=api.headers("technician"))
    expected = {
        "name": sorted(ids, key=lambda i: (ids.index(i) // 2, i)),
        "-name": sorted(ids, key=lambda i: (-(ids.index(i) // 2), -i)),
        "fit_error": [ids[0], ids[2], ids[4], ids[1], ids[3], ids[5], ids[6]],
        "-fit_error": [ids[5], ids[3], ids[1], ids[4], ids[2], ids[0], ids[6]],
    }
    for sort, order in expected.items():
        seen = []
        for offset in range(0, 7, 3):
            page = api.client.get(URL, params={"sort": sort, "limit": 3, "offset": offset},
                                  headers=api.headers("viewer")).json()
            assert page["total"] == 7
            seen += [item["id"] for item in page["items"]]
        assert seen == order, sort


BAD = [
    ({"sort": "colour"}, "fit_error"),  # the valid orders are named
    ({"sort": "fit-error"}, "created_at"),
    ({"max_fit_error": -1}, "max_fit_error"),
    ({"max_fit_error": "nan"}, "max_fit_error"),
    ({"lobes": "two"}, "lobes"),
    ({"max_fit_eror": 0.1}, "max_fit_eror"),  # a typo is refused, not ignored
]


def test_bad_sort_and_filters_are_422s_naming_them(api):
    for query, message in BAD:
        response = api.client.get(URL, params=query, headers=api.headers("viewer"))
        assert response.status_code == 422, (query, response.text)
        assert message in response.text, query


# fitted_models as revision 0002 has it (without the fit-quality columns)
FITTED_0002 = table("fitted_models", *(column(name) for name in (
    "material_id", "version", "pipeline_version", "parameters_sha256", "inputs_sha256", "created_at")),
    *(column(name, JSON) for name in ("parameters", "diagnostics", "provenance")))


def test_migration_fills_the_fit_quality_of_existing_models(backend, new_database):
    url = new_database(backend)
    db.upgrade(url, "0002")
    engine = db.make_engine(url)
    try:
        now = dt.datetime(2025, 1, 1, tzinfo=dt.UTC)
        stored = [({"relative_rms": 0.04, "lobes": 2}, {}), ({}, {"lobe_count": 1, "lobe_errors": {"1": 0.3}}),
                  ({"fit_error": "n/a"}, {"kd": [0.1] * 3})]
        with engine.begin() as connection:
            material = connection.execute(insert(Material.__table__).values(name="old", notes="", created_at=now)
                                          .returning(Material.__table__.c.id)).scalar_one()
            for version, (diagnostics, parameters) in enumerate(stored, 1):
                connection.execute(insert(FITTED_0002).values(
                    material_id=material, version=version, parameters=parameters, diagnostics=diagnostics,
                    pipeline_version="0.1.0", provenance={}, parameters_sha256="a" * 64, inputs_sha256="b" * 64,
                    created_at=now))
        db.upgrade(url)
        with engine.connect() as connection:
            rows = connection.execute(select(FittedModel.version, FittedModel.fit_error, FittedModel.lobe_count)
                                      .order_by(FittedModel.version)).all()
        assert [tuple(r) for r in rows] == [(1, 0.04, 2), (2, 0.3, 1), (3, None, None)]
        db.downgrade(url, "0002")
    finally:
        engine.dispose()
