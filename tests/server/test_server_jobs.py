"""Jobs: list with filters and pages, detail with log and error; retry and cancel (``jobs:run``) go through
the queue (:mod:`workers.queue`): the same row, its events, a clear 409 for a job in the wrong state."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from store import db
from store.models import Event, Job, Material, Measurement


@pytest.fixture
def jobs(api, engine, sample_materials) -> dict[str, int]:
    """A measurement with a failed fit, a running merge and a succeeded rectify; a queued fit of another material."""
    with db.session_scope(engine) as session:
        silver, red = Material(name="silver"), Material(name="red")
        session.add_all([silver, red])
        session.flush()
        measurement = Measurement(material_id=silver.id, state="failed", error="fit failed")
        session.add(measurement)
        session.flush()
        rows = {
            "failed": Job(key="1" * 64, kind="fit", state="failed", measurement_id=measurement.id,
                          material_id=silver.id, attempts=3, error="the bundle has no valid pixels",
                          log="[10:00:00] started\n[10:00:05] failed: the bundle has no valid pixels\n",
                          payload={"measurement_id": measurement.id}),
            "running": Job(key="2" * 64, kind="merge", state="running", measurement_id=measurement.id,
                           material_id=silver.id, progress=0.5, worker="embedded-1"),
            "succeeded": Job(key="3" * 64, kind="rectify", state="succeeded", measurement_id=measurement.id,
                             material_id=silver.id, progress=1.0, result={"bundle": "abc"}),
            "queued": Job(key="4" * 64, kind="fit", state="queued", material_id=red.id),
        }
        session.add_all(rows.values())
        session.flush()
        return {name: row.id for name, row in rows.items()} | {"measurement": measurement.id, "silver": silver.id}


def test_list_filters_and_paginates_newest_first(api, jobs):
    viewer = api.headers("viewer")
    page = api.client.get("/api/v1/jobs", headers=viewer).json()
    assert page["total"] == 4 and [j["id"] for j in page["items"]] == sorted(jobs[k] for k in
                                                                             ("failed", "running", "succeeded",
                                                                              "queued"))[::-1]
    assert "log" not in page["items"][0]  # the list is light; the detail has the log
    assert [j["id"] for j in api.client.get("/api/v1/jobs?state=failed", headers=viewer).json()["items"]] == \
        [jobs["failed"]]
    assert api.client.get("/api/v1/jobs?kind=fit", headers=viewer).json()["total"] == 2
    assert api.client.get(f"/api/v1/jobs?measurement_id={jobs['measurement']}", headers=viewer).json()["total"] == 3
    assert api.client.get(f"/api/v1/jobs?material_id={jobs['silver']}&kind=fit",
                          headers=viewer).json()["total"] == 1
    second = api.client.get("/api/v1/jobs?limit=2&offset=2", headers=viewer).json()
    assert second["total"] == 4 and len(second["items"]) == 2 and (second["limit"], second["offset"]) == (2, 2)
    assert api.client.get("/api/v1/jobs?state=done", headers=viewer).status_code == 422


def test_detail_has_the_log_the_error_and_the_payload(api, jobs):
    detail = api.client.get(f"/api/v1/jobs/{jobs['failed']}", headers=api.headers("viewer")).json()
    assert detail["error"] == "the bundle has no valid pixels" and detail["attempts"] == 3
    assert detail["log"].splitlines()[-1] == "[10:00:05] failed: the bundle has no valid pixels"
    assert detail["payload"] == {"measurement_id": jobs["measurement"]} and detail["result"] is None
    assert api.client.get("/api/v1/jobs/999999", headers=api.headers("viewer")).status_code == 404
    measurement = api.client.get(f"/api/v1/measurements/{jobs['measurement']}", headers=api.headers("viewer")).json()
    assert [j["id"] for j in measurement["jobs"]] == [jobs["failed"], jobs["running"], jobs["succeeded"]]


def test_retry_requeues_a_failed_job_in_its_row_and_refuses_others(api, engine, jobs):
    tech = api.headers("technician")
    assert api.client.post(f"/api/v1/jobs/{jobs['failed']}/retry", headers=api.headers("viewer")).status_code == 403
    retried = api.client.post(f"/api/v1/jobs/{jobs['failed']}/retry", headers=tech)
    assert retried.status_code == 200, retried.text
    body = retried.json()
    assert body["id"] == jobs["failed"] and body["state"] == "queued" and body["error"] is None
    assert body["attempts"] == 0 and "retried (was: the bundle has no valid pixels)" in body["log"]
    again = api.client.post(f"/api/v1/jobs/{jobs['failed']}/retry", headers=tech)
    assert again.status_code == 409 and "only a failed or cancelled job" in again.json()["error"]["message"]
    assert api.client.post(f"/api/v1/jobs/{jobs['succeeded']}/retry", headers=tech).status_code == 409
    assert api.client.post("/api/v1/jobs/999999/retry", headers=tech).status_code == 404
    with db.session_scope(engine) as session:
        assert session.get(Measurement, jobs["measurement"]).state == "processing"  # back in the pipeline
        assert session.scalar(select(Job.id).where(Job.key == "1" * 64)) == jobs["failed"]  # the same row
        kinds = [e.data["message"] for e in session.scalars(select(Event).where(Event.channel == "jobs"))]
        assert "retried" in kinds


def test_cancel_stops_a_queued_or_running_job_and_refuses_a_finished_one(api, jobs):
    tech = api.headers("technician")
    assert api.client.post(f"/api/v1/jobs/{jobs['running']}/cancel", headers=api.headers("designer")).status_code \
        == 403
    cancelled = api.client.post(f"/api/v1/jobs/{jobs['running']}/cancel", headers=tech).json()
    assert cancelled["state"] == "cancelled" and cancelled["finished_at"] is not None
    assert api.client.post(f"/api/v1/jobs/{jobs['queued']}/cancel", headers=tech).json()["state"] == "cancelled"
    finished = api.client.post(f"/api/v1/jobs/{jobs['succeeded']}/cancel", headers=tech)
    assert finished.status_code == 409 and "already succeeded" in finished.json()["error"]["message"]
    assert api.client.post(f"/api/v1/jobs/{jobs['running']}/retry", headers=tech).json()["state"] == "queued"
