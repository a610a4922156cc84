"""Races on the same row, on a real uvicorn server with both databases: one transition wins, the rest are refused.

Each state change is one conditional UPDATE (``workers.queue.retry`` and ``cancel``,
``server.rigs.service.delete_rig``). Before, ten simultaneous retries of one job got up
to ten 200s, a cancel racing a finishing job turned ``succeeded`` (its result stored) into
``cancelled``, and ten deletes of one rig all got 204 on PostgreSQL.
"""

from __future__ import annotations

import threading

import httpx
import live_server as live_servers
import pytest
from sqlalchemy import update

from server.app import create_app
from store import db
from store.models import Job, Material

ROUNDS = 15


@pytest.fixture
def live_url(api, settings, engine):
    server = live_servers.start(create_app(settings, engine=engine))
    yield server.url
    server.stop()


def _at_once(calls) -> list[httpx.Response]:
    """Run the calls in threads released together; their responses in order."""
    barrier = threading.Barrier(len(calls))
    responses: list = [None] * len(calls)

    def run(index, call):
        barrier.wait()
        responses[index] = call()

    threads = [threading.Thread(target=run, args=(i, c)) for i, c in enumerate(calls)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    return responses


def _job(engine, *, state: str, n: int, material_id: int) -> int:
    with db.session_scope(engine) as session:
        job = Job(key=f"{n:064x}", kind="fit", state=state, material_id=material_id, worker="embedded-1",
                  attempts=1, error="the bundle has no valid pixels" if state == "failed" else None,
                  payload={"n": n})
        session.add(job)
        session.flush()
        return job.id


@pytest.fixture
def material_id(engine) -> int:
    with db.session_scope(engine) as session:
        material = Material(name="race")
        session.add(material)
        session.flush()
        return material.id


def test_ten_simultaneous_retries_of_one_job_give_one_200(api, engine, live_url, material_id):
    job_id = _job(engine, state="failed", n=1, material_id=material_id)
    headers = api.headers("technician")
    with httpx.Client(base_url=live_url, headers=headers, timeout=30) as client:
        responses = _at_once([lambda: client.post(f"/api/v1/jobs/{job_id}/retry") for _ in range(10)])
    statuses = sorted(r.status_code for r in responses)
    assert statuses == [200] + [409] * 9, [r.text for r in responses]
    refused = next(r for r in responses if r.status_code == 409)
    assert "is queued" in refused.json()["error"]["message"]
    detail = httpx.get(f"{live_url}/api/v1/jobs/{job_id}", headers=headers).json()
    assert detail["log"].count("retried (was: the bundle has no valid pixels)") == 1


def test_a_cancel_racing_a_finishing_job_never_changes_a_finished_one(api, engine, live_url, material_id):
    headers = api.headers("technician")
    outcomes = set()
    with httpx.Client(base_url=live_url, headers=headers, timeout=30) as client:
        for n in range(ROUNDS):
            job_id = _job(engine, state="running", n=100 + n, material_id=material_id)

            def finish(job_id=job_id) -> int:
                # the worker's own end: conditional on it still owning a running job (workers/execute.py)
                with db.session_scope(engine) as session:
                    return session.execute(
                        update(Job).where(Job.id == job_id, Job.state == "running", Job.worker == "embedded-1")
                        .values(state="succeeded", result={"model": 1}, progress=1.0, finished_at=db.utcnow())
                    ).rowcount

            cancel, finished = _at_once([lambda job_id=job_id: client.post(f"/api/v1/jobs/{job_id}/cancel"),
                                         finish])
            detail = client.get(f"/api/v1/jobs/{job_id}").json()
            if cancel.status_code == 200:
                assert finished == 0 and detail["state"] == "cancelled" and detail["result"] is None, detail
            else:
                assert cancel.status_code == 409 and "already succeeded" in cancel.json()["error"]["message"]
                assert finished == 1 and detail["state"] == "succeeded" and detail["result"] == {"model": 1}
            outcomes.add(detail["state"])
    assert outcomes <= {"cancelled", "succeeded"}


def test_ten_simultaneous_deletes_of_one_rig_give_one_204(api, live_url):
    rig = httpx.post(f"{live_url}/api/v1/rigs", json={"name": "dome race", "daemon_host": "127.0.0.1",
                                                        "daemon_port": 7999}, headers=api.as_admin())
    assert rig.status_code == 201, rig.text
    with httpx.Client(base_url=live_url, headers=api.as_admin(), timeout=30) as client:
        responses = _at_once([lambda: client.delete(f"/api/v1/rigs/{rig.json()['id']}") for _ in range(10)])
    assert sorted(r.status_code for r in responses) == [204] + [404] * 9, [r.text for r in responses]


def test_ten_simultaneous_announcements_of_a_calibration_give_one_201(api, live_url):
    rig = httpx.post(f"{live_url}/api/v1/rigs", json={"name": "dome calibrated twice", "daemon_host": "127.0.0.1",
                                                        "daemon_port": 7998}, headers=api.as_admin()).json()["id"]
    with httpx.Client(base_url=live_url, headers=api.headers("technician"), timeout=30) as client:
        responses = _at_once([lambda: client.post(f"/api/v1/rigs/{rig}/calibration-runs", json={})
                              for _ in range(10)])
    assert sorted(r.status_code for r in responses) == [201] + [409] * 9, [r.text for r in responses]


def test_both_kinds_uploaded_at_once_complete_the_calibration_run(api, live_url, tmp_path):
    from test_server_calibrations import geometry_json, response_json

    files = {"geometric": geometry_json(tmp_path), "radiometric": response_json(tmp_path)}
    for round_ in range(5):
        rig = httpx.post(f"{live_url}/api/v1/rigs", json={"name": f"dome {round_}", "daemon_host": "127.0.0.1",
                                                            "daemon_port": 7997}, headers=api.as_admin()).json()["id"]
        with httpx.Client(base_url=live_url, headers=api.headers("technician"), timeout=30) as client:
            run = client.post(f"/api/v1/rigs/{rig}/calibration-runs", json={}).json()
            uploads = _at_once([lambda kind=kind, rig=rig: client.post(
                f"/api/v1/rigs/{rig}/calibrations", params={"kind": kind}, content=files[kind],
                headers={"Content-Type": "application/json"}) for kind in files])
            assert [r.status_code for r in uploads] == [201, 201], [r.text for r in uploads]
            ended = client.get(f"/api/v1/calibration-runs/{run['id']}").json()
        assert ended["state"] == "completed", ended  # neither kind lost to the other
        assert ended["calibrations"] == {kind: r.json()["id"] for kind, r in zip(files, uploads, strict=True)}
