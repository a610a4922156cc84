"""Calibrations under way outside the pipeline (``/rigs/{id}/calibration-runs``): a client announces one and
reports its stage and progress; its uploads complete it, its failure or silence ends it, so none stays "in
progress"; and the measurements whose processing used a calibration (``GET /measurements?calibration_id=``)."""

from __future__ import annotations

import datetime as dt

import pytest
from test_server_calibrations import geometry_json, response_json, upload

from store import db
from store.calibration_runs import expire_stale
from store.models import Job, Material, Measurement


@pytest.fixture
def rig_id(api) -> int:
    return api.client.post("/api/v1/rigs", json={"name": "dome-1", "daemon_host": "127.0.0.1", "daemon_port": 7020},
                           headers=api.as_admin()).json()["id"]


def runs(api, rig_id, **params):
    response = api.client.get(f"/api/v1/rigs/{rig_id}/calibration-runs", params=params, headers=api.headers("viewer"))
    assert response.status_code == 200, response.text
    return response.json()


def announce(api, rig_id, role="technician", **body):
    return api.client.post(f"/api/v1/rigs/{rig_id}/calibration-runs", json=body, headers=api.headers(role))


def report(api, run_id, role="technician", **body):
    return api.client.patch(f"/api/v1/calibration-runs/{run_id}", json=body, headers=api.headers(role))


def test_a_run_reports_its_stages_and_the_uploads_complete_it(api, rig_id, tmp_path):
    created = announce(api, rig_id, stage="rendering the calibration captures", timeout_s=120)
    assert created.status_code == 201, created.text
    run = created.json()
    assert created.headers["Location"] == f"/api/v1/calibration-runs/{run['id']}"
    assert (run["state"], run["kinds"], run["progress"], run["operator"]) == (
        "running", ["geometric", "radiometric"], 0.0, "technician-user")
    assert run["calibrations"] == {} and run["finished_at"] is None
    expires = dt.datetime.fromisoformat(run["expires_at"]) - dt.datetime.fromisoformat(run["updated_at"])
    assert expires == dt.timedelta(seconds=120)
    assert runs(api, rig_id, state="running")["items"] == [run]

    # one at a time per rig; the refusal says which runs and how to end it
    second = announce(api, rig_id)
    assert second.status_code == 409 and f"calibration run {run['id']}" in second.json()["error"]["message"]

    step = report(api, run["id"], stage="the geometric calibration", progress=0.4)
    assert step.status_code == 200, step.text
    assert (step.json()["stage"], step.json()["progress"]) == ("the geometric calibration", 0.4)
    assert step.json()["updated_at"] >= run["updated_at"]

    geometric = upload(api, rig_id, "geometric", geometry_json(tmp_path)).json()
    half = api.client.get(f"/api/v1/calibration-runs/{run['id']}", headers=api.headers("viewer")).json()
    assert (half["state"], half["calibrations"]) == ("running", {"geometric": geometric["id"]})
    radiometric = upload(api, rig_id, "radiometric", response_json(tmp_path)).json()
    done = api.client.get(f"/api/v1/calibration-runs/{run['id']}", headers=api.headers("viewer")).json()
    assert done["state"] == "completed" and done["progress"] == 1.0 and done["finished_at"] is not None
    assert done["calibrations"] == {"geometric": geometric["id"], "radiometric": radiometric["id"]}
    assert runs(api, rig_id, state="running")["total"] == 0

    late = report(api, run["id"], progress=0.9)
    assert late.status_code == 409 and "has ended (completed)" in late.json()["error"]["message"]
    assert announce(api, rig_id).status_code == 201  # the rig may be calibrated again


def test_a_failed_or_cancelled_run_ends_with_its_reason(api, rig_id):
    run = announce(api, rig_id, kinds=["radiometric"]).json()
    failed = report(api, run["id"], state="failed", message="calibrate-response exited with 1")
    assert failed.status_code == 200, failed.text
    assert (failed.json()["state"], failed.json()["message"]) == ("failed", "calibrate-response exited with 1")
    assert failed.json()["finished_at"] is not None
    again = announce(api, rig_id).json()
    assert report(api, again["id"], state="cancelled").json()["state"] == "cancelled"
    page = runs(api, rig_id, limit=1)
    assert page["total"] == 2 and [r["id"] for r in page["items"]] == [again["id"]]  # newest first
    assert [r["id"] for r in runs(api, rig_id, state="failed")["items"]] == [run["id"]]


def test_a_run_not_heard_from_times_out(api, rig_id, engine, tmp_path):
    run = announce(api, rig_id, timeout_s=30).json()
    with db.session_scope(engine) as session:  # 29 s later it still runs, 31 s later it has timed out
        assert expire_stale(session, rig_id=rig_id, now=dt.datetime.now(dt.UTC) + dt.timedelta(seconds=29)) == 0
        assert expire_stale(session, rig_id=rig_id, now=dt.datetime.now(dt.UTC) + dt.timedelta(seconds=31)) == 1
    ended = api.client.get(f"/api/v1/calibration-runs/{run['id']}", headers=api.headers("viewer")).json()
    assert ended["state"] == "timed_out" and ended["finished_at"] == ended["expires_at"]
    assert "nothing was heard from the client for 30 s" in ended["message"]
    # an upload after it does not revive it
    upload(api, rig_id, "geometric", geometry_json(tmp_path))
    assert api.client.get(f"/api/v1/calibration-runs/{run['id']}",
                          headers=api.headers("viewer")).json()["calibrations"] == {}


def test_runs_need_rig_control_and_are_checked(api, rig_id):
    assert announce(api, rig_id, role="viewer").status_code == 403
    assert announce(api, rig_id, role="designer").status_code == 403
    assert announce(api, 9999).status_code == 404
    assert announce(api, rig_id, progress=1.5).status_code == 422
    assert announce(api, rig_id, kinds=["flat-field"]).status_code == 422
    assert announce(api, rig_id, timeout_s=1).status_code == 422
    run = announce(api, rig_id).json()
    assert report(api, run["id"], role="viewer", progress=0.5).status_code == 403
    assert report(api, run["id"], state="completed").status_code == 422  # the uploads complete it
    assert report(api, run["id"], stage=None).status_code == 422
    assert report(api, 9999, progress=0.5).status_code == 404
    assert api.client.get(f"/api/v1/rigs/{rig_id}/calibration-runs", params={"state": "done"},
                          headers=api.headers("viewer")).status_code == 422


def test_the_measurements_that_used_a_calibration(api, rig_id, engine, tmp_path):
    geometric = upload(api, rig_id, "geometric", geometry_json(tmp_path)).json()["id"]
    radiometric = upload(api, rig_id, "radiometric", response_json(tmp_path)).json()["id"]
    newer = upload(api, rig_id, "geometric", geometry_json(tmp_path, rms_px=(0.4,))).json()["id"]
    with db.session_scope(engine) as session:
        material = Material(name="panel")
        session.add(material)
        session.flush()
        ids = []
        # three processed with (geometric, radiometric), one with the newer geometric; one whose calibrate job
        # failed, one not processed yet
        for n, (used, state) in enumerate([((geometric, radiometric), "succeeded")] * 3 +
                                          [((newer, radiometric), "succeeded"), ((geometric, radiometric), "failed"),
                                           (None, None)]):
            m = Measurement(material_id=material.id, rig_id=rig_id, plan={"name": "measurement"}, state="completed",
                            created_at=dt.datetime(2026, 1, 1, tzinfo=dt.UTC) + dt.timedelta(hours=n))
            session.add(m)
            session.flush()
            ids.append(m.id)
            if used:
                result = {"calibrations": {kind: {"calibration_id": cid, "source": "rig"}
                                           for kind, cid in zip(("geometric", "radiometric"), used, strict=True)}}
                session.add(Job(key=f"calibrate-{m.id}", kind="pipeline.calibrate", state=state, measurement_id=m.id,
                                result=result if state == "succeeded" else None))
        # another kind of job with the same shape of result does not count
        session.add(Job(key="other", kind="pipeline.prepare", state="succeeded", measurement_id=ids[5],
                        result={"calibrations": {"geometric": {"calibration_id": geometric}}}))

    def used(calibration_id, **params):
        response = api.client.get("/api/v1/measurements", params={"calibration_id": calibration_id, **params},
                                  headers=api.headers("viewer"))
        assert response.status_code == 200, response.text
        return response.json()

    page = used(geometric)
    assert page["total"] == 3 and [m["id"] for m in page["items"]] == ids[2::-1]  # newest first
    assert [m["id"] for m in used(radiometric)["items"]] == ids[3::-1]
    assert [m["id"] for m in used(newer)["items"]] == [ids[3]]
    second = used(geometric, limit=2, offset=2)
    assert (second["total"], [m["id"] for m in second["items"]]) == (3, [ids[0]])
    assert used(geometric, state="failed")["total"] == 0  # with the other filters
    assert used(9999)["total"] == 0


def test_every_rig_s_runs_in_one_list(api, rig_id):
    other = api.client.post("/api/v1/rigs", json={"name": "dome-2", "daemon_host": "127.0.0.1", "daemon_port": 7021},
                            headers=api.as_admin()).json()["id"]
    first = announce(api, rig_id).json()
    report(api, first["id"], state="cancelled")
    second = announce(api, other).json()
    third = announce(api, rig_id).json()

    def listed(**params):
        response = api.client.get("/api/v1/calibration-runs", params=params, headers=api.headers("viewer"))
        assert response.status_code == 200, response.text
        return [(r["id"], r["rig_id"]) for r in response.json()["items"]]

    assert listed(state="running") == [(third["id"], rig_id), (second["id"], other)]
    assert listed() == [(third["id"], rig_id), (second["id"], other), (first["id"], rig_id)]
    assert listed(rig_id=other) == [(second["id"], other)]
    assert listed(state="running", limit=1, offset=1) == [(second["id"], other)]
