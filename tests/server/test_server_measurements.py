"""Measurements against a real rig daemon (processes, TCP): start, pause, resume, abort, the monitor's events,
the capture reaching processing, and a daemon that is down or stops answering."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest
from api_client import Api, make_keys
from fastapi.testclient import TestClient
from polling import wait_until
from rig_processes import RigProcesses, start_rig
from sqlalchemy import select

from paintlab.net import free_port
from rig_driver.capture import CaptureStore
from server.app import create_app
from store import db
from store.models import Event, Measurement
from store.settings import get_settings


@pytest.fixture
def monitored_api(migrated_url, engine, tmp_path) -> Iterator[Api]:
    """The API with the rig monitor running (PAINTLAB_RIG_MONITOR=1) and a 1 s rig deadline."""
    settings = get_settings(environment="test", data_dir=tmp_path, database_url=migrated_url,
                            blob_dir=tmp_path / "blobs", rig_monitor=True, rig_timeout_s=1.0)
    with TestClient(create_app(settings, engine=engine)) as client:
        yield Api(client=client, keys=make_keys(engine), settings=settings)


@pytest.fixture
def rig_daemon(tmp_path) -> Iterator[RigProcesses]:
    rig = start_rig(tmp_path / "rig", cameras=4, timing_scale=0.3)
    yield rig
    rig.stop()


def register(api: Api, host: str, port: int, name: str = "dome-1") -> int:
    response = api.client.post("/api/v1/rigs", json={"name": name, "daemon_host": host, "daemon_port": port,
                                                     "simulated": True}, headers=api.as_admin())
    assert response.status_code == 201, response.text
    return response.json()["id"]


def material(api: Api, sample_materials) -> int:
    return api.client.post("/api/v1/materials", json=sample_materials["silver"], headers=api.as_admin()).json()["id"]


def wait_for(api: Api, measurement_id: int, done: Callable[[dict], bool], timeout_s: float = 30) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        body = api.client.get(f"/api/v1/measurements/{measurement_id}", headers=api.headers("viewer")).json()
        if done(body):
            return body
        time.sleep(0.05)
    raise AssertionError(f"measurement {measurement_id} did not get there in {timeout_s} s: {body}")


def events(engine, channel: str) -> list[dict]:
    with db.session_scope(engine) as session:
        return [e.data for e in session.scalars(select(Event).where(Event.channel == channel).order_by(Event.id))]


def test_a_measurement_runs_on_the_rig_and_reaches_processing(monitored_api, rig_daemon, engine, sample_materials):
    api = monitored_api
    rig_id = register(api, rig_daemon.host, rig_daemon.port)
    body = {"material_id": material(api, sample_materials), "rig_id": rig_id,
            "plan": {"name": "measurement", "lights": [0, 1]}}
    response = api.client.post("/api/v1/measurements", json=body, headers=api.headers("technician"))
    assert response.status_code == 201, response.text
    started = response.json()
    mid = started["id"]
    assert response.headers["Location"] == f"/api/v1/measurements/{mid}"
    assert started["state"] == "capturing" and started["operator"] == "technician-user"
    assert started["capture_path"] == str(rig_daemon.captures / f"m-{mid}")

    final = wait_for(api, mid, lambda m: m["state"] != "capturing" and (m["state"] != "processing" or m["jobs"]))
    assert final["state"] == "processing", final
    assert final["error"] is None  # progress now counts processing (workers.pipeline), from 0
    assert [(j["kind"], j["state"]) for j in final["jobs"]] == [("pipeline.calibrate", "queued")]  # no worker here
    assert final["started_at"] and final["captured_at"] and final["started_at"] <= final["captured_at"]
    assert final["manifest"]["status"] == "complete" and final["manifest"]["steps_completed"] == 8
    assert final["plan"] == {"name": "measurement", "lights": [0, 1]}

    mine = events(engine, f"measurement:{mid}")
    assert all(e["measurement_id"] == mid for e in mine)
    assert any(e.get("job_id") == final["jobs"][0]["id"] for e in mine)  # the pipeline's job, on the same channel
    assert [e["done"] for e in mine if e.get("event") == "progress"] == list(range(1, 9))  # 2 lights x 4 loops
    assert {e.get("state") for e in mine if e.get("event") == "state"} >= {"running", "complete"}
    rig_events = events(engine, f"rig:{rig_id}")
    assert {"event": "connection", "state": "connected", "daemon": f"127.0.0.1:{rig_daemon.port}"} in rig_events
    assert sum(e["event"] == "progress" for e in rig_events) == 8

    listed = api.client.get(f"/api/v1/measurements?state=processing&rig_id={rig_id}",
                            headers=api.headers("viewer")).json()
    assert listed["total"] == 1 and listed["items"][0]["id"] == mid


def test_pause_resume_and_abort_are_relayed_to_the_rig(monitored_api, rig_daemon, engine, sample_materials):
    api = monitored_api
    tech = api.headers("technician")
    rig_id = register(api, rig_daemon.host, rig_daemon.port)
    mid = api.client.post("/api/v1/measurements", json={"material_id": material(api, sample_materials),
                                                        "rig_id": rig_id}, headers=tech).json()["id"]
    assert api.client.post(f"/api/v1/measurements/{mid}/resume", headers=tech).status_code == 409  # not paused
    paused = api.client.post(f"/api/v1/measurements/{mid}/pause", headers=tech)
    assert paused.status_code == 202 and paused.json()["command"] == "pause"
    at_pause = wait_for(api, mid, lambda m: m["state"] == "paused")
    time.sleep(0.5)
    still = api.client.get(f"/api/v1/measurements/{mid}", headers=tech).json()
    assert still["state"] == "paused" and still["progress"] == at_pause["progress"] < 1.0  # nothing moves

    second = api.client.post("/api/v1/measurements", json={"material_id": still["material_id"], "rig_id": rig_id},
                             headers=tech)
    assert second.status_code == 409 and f"busy with measurement {mid}" in second.json()["error"]["message"]

    resumed = api.client.post(f"/api/v1/measurements/{mid}/resume", headers=tech)
    assert resumed.status_code == 202 and resumed.json()["command"] == "resume"
    wait_for(api, mid, lambda m: m["state"] == "capturing" and m["progress"] > at_pause["progress"])
    assert api.client.post(f"/api/v1/measurements/{mid}/abort", headers=tech).status_code == 202
    aborted = wait_for(api, mid, lambda m: m["state"] == "aborted")
    assert aborted["finished_at"] and "abort" in aborted["error"] and 0 < aborted["progress"] < 1
    assert api.client.post(f"/api/v1/measurements/{mid}/pause", headers=tech).status_code == 409
    again = api.client.post(f"/api/v1/measurements/{mid}/abort", headers=tech)  # the refusal reads as English
    assert again.status_code == 409 and again.json()["error"]["message"].endswith("can be aborted"), again.text
    assert aborted["manifest"]["status"] == "aborted"  # the steps captured before the abort are kept
    states = [e.get("state") for e in events(engine, f"measurement:{mid}") if e.get("event") == "state"]
    assert states.index("paused") < states.index("aborted")


def test_a_daemon_that_stops_answering_gives_a_clear_error_and_loses_nothing(monitored_api, rig_daemon, engine,
                                                                            sample_materials):
    api = monitored_api
    tech = api.headers("technician")
    rig_id = register(api, rig_daemon.host, rig_daemon.port)
    mid = api.client.post("/api/v1/measurements", json={"material_id": material(api, sample_materials),
                                                        "rig_id": rig_id}, headers=tech).json()["id"]
    wait_for(api, mid, lambda m: m["progress"] > 0)
    rig_daemon.freeze()
    try:
        began = time.monotonic()
        response = api.client.post(f"/api/v1/measurements/{mid}/pause", headers=tech)
        assert time.monotonic() - began < 5
        assert response.status_code == 504
        error = response.json()["error"]
        assert error["code"] == "rig_timeout"
        assert f"the rig daemon at 127.0.0.1:{rig_daemon.port} does not answer" in error["message"]
        status = api.client.get(f"/api/v1/rigs/{rig_id}/status", headers=tech)
        assert status.status_code == 504 and "does not answer" in status.json()["error"]["message"]

        deadline = time.monotonic() + 15
        while not any(e.get("state") == "unreachable" for e in events(engine, f"rig:{rig_id}")):
            assert time.monotonic() < deadline, "the monitor did not notice the silent daemon"
            time.sleep(0.1)
        during = api.client.get(f"/api/v1/measurements/{mid}", headers=tech).json()
        assert during["state"] == "capturing"  # a lost connection does not end the measurement
    finally:
        rig_daemon.thaw()
    # The pause that timed out was in the daemon's socket all along: it takes effect now, and the monitor sees it.
    wait_for(api, mid, lambda m: m["state"] == "paused")
    assert api.client.post(f"/api/v1/measurements/{mid}/resume", headers=tech).status_code == 202
    final = wait_for(api, mid, lambda m: m["state"] == "processing" and m["jobs"])
    assert final["manifest"]["steps_completed"] == final["manifest"]["steps_planned"] and final["jobs"]
    unreachable = [e for e in events(engine, f"measurement:{mid}") if e.get("state") == "unreachable"]
    assert unreachable and "does not answer" in unreachable[0]["message"]
    connections = [e["state"] for e in events(engine, f"rig:{rig_id}") if e["event"] == "connection"]
    assert connections[:3] == ["connected", "unreachable", "connected"]  # reconnected after the thaw
    assert api.client.get(f"/api/v1/rigs/{rig_id}/status", headers=tech).json()["state"] == "complete"


def test_a_daemon_that_is_down_fails_the_start_clearly_and_keeps_the_record(api, engine, sample_materials):
    port = free_port()  # nothing listens there
    rig_id = register(api, "127.0.0.1", port)
    response = api.client.post("/api/v1/measurements", json={"material_id": material(api, sample_materials),
                                                              "rig_id": rig_id}, headers=api.headers("technician"))
    assert response.status_code == 503
    error = response.json()["error"]
    assert error["code"] == "rig_unreachable"
    assert error["message"].startswith(f"the rig daemon at 127.0.0.1:{port} does not answer")
    with db.session_scope(engine) as session:
        row = session.scalar(select(Measurement).where(Measurement.rig_id == rig_id))
        assert row.state == "failed" and "does not answer" in row.error and row.finished_at is not None
    listed = api.client.get("/api/v1/measurements?state=failed", headers=api.headers("viewer")).json()
    assert listed["total"] == 1


def test_start_validates_its_body(api, sample_materials):
    tech = api.headers("technician")
    rig_id = register(api, "127.0.0.1", free_port())
    material_id = material(api, sample_materials)
    cases = [({"material_id": 999999, "rig_id": rig_id}, 422, "no material"),
             ({"material_id": material_id, "rig_id": 999999}, 422, "no rig"),
             ({"material_id": material_id, "rig_id": rig_id, "plan": {"name": "fly"}}, 422, "plan.name"),
             ({"material_id": material_id, "rig_id": rig_id, "plan": {"name": "led-board", "lights": [1]}}, 422,
              "measurement plan only"),
             ({"material_id": material_id, "rig_id": rig_id, "plan": {"lights": [1, 1]}}, 422, "distinct"),
             ({"material_id": material_id, "rig_id": rig_id, "plan": {"lights": [10000]}}, 422, "plan.lights.0"),
             ({"material_id": material_id, "rig_id": rig_id, "plan": {"lights": [-1]}}, 422, "plan.lights.0")]
    for body, status, text in cases:
        response = api.client.post("/api/v1/measurements", json=body, headers=tech)
        assert response.status_code == status and text in response.json()["error"]["message"], response.text
    assert api.client.get("/api/v1/measurements", headers=tech).json()["total"] == 0


def test_list_filters_and_paginates(api, engine, sample_materials):
    first = material(api, sample_materials)
    second = api.client.post("/api/v1/materials", json=sample_materials["red"], headers=api.as_admin()).json()["id"]
    rig_id = register(api, "127.0.0.1", free_port())
    with db.session_scope(engine) as session:
        for index in range(5):
            session.add(Measurement(material_id=first if index < 3 else second, rig_id=rig_id,
                                    state="completed" if index % 2 else "failed", plan={"name": "measurement"}))
    viewer = api.headers("viewer")
    page = api.client.get("/api/v1/measurements?limit=2&offset=1", headers=viewer).json()
    assert page["total"] == 5 and len(page["items"]) == 2 and page["limit"] == 2 and page["offset"] == 1
    everything = [m["id"] for m in api.client.get("/api/v1/measurements", headers=viewer).json()["items"]]
    assert everything == sorted(everything, reverse=True)  # newest first
    assert [m["id"] for m in page["items"]] == everything[1:3]
    assert api.client.get(f"/api/v1/measurements?material_id={first}", headers=viewer).json()["total"] == 3
    assert api.client.get(f"/api/v1/measurements?material_id={second}&state=completed",
                          headers=viewer).json()["total"] == 1
    assert api.client.get("/api/v1/measurements?state=sleeping", headers=viewer).status_code == 422
    # each names its sample and rig (the dashboard's lists show names, not ids); a deleted rig's is none
    names = {(m["material_id"], m["material_name"], m["rig_name"]) for m in page["items"]}
    material_names = {first: sample_materials["silver"]["name"], second: sample_materials["red"]["name"]}
    assert names <= {(mid, material_names[mid], "dome-1") for mid in (first, second)}
    one = api.client.get(f"/api/v1/measurements/{everything[0]}", headers=viewer).json()
    assert (one["material_name"], one["rig_name"]) == (material_names[second], "dome-1")
    with db.session_scope(engine) as session:
        session.add(Measurement(material_id=first, rig_id=None, state="failed", plan={"name": "measurement"}))
    assert api.client.get("/api/v1/measurements?limit=1", headers=viewer).json()["items"][0]["rig_name"] is None
    assert api.client.get("/api/v1/measurements/999999", headers=viewer).status_code == 404


def test_a_daemon_killed_mid_capture_leaves_the_measurement_resumable_from_its_journal(monitored_api, rig_daemon,
                                                                                      engine, sample_materials):
    api = monitored_api
    tech = api.headers("technician")
    rig_id = register(api, rig_daemon.host, rig_daemon.port)
    mid = api.client.post("/api/v1/measurements", json={"material_id": material(api, sample_materials),
                                                        "rig_id": rig_id}, headers=tech).json()["id"]
    wait_for(api, mid, lambda m: m["progress"] >= 0.25)
    rig_daemon.kill_daemon()
    down = api.client.post(f"/api/v1/measurements/{mid}/pause", headers=tech)
    assert down.status_code == 503 and down.json()["error"]["code"] == "rig_unreachable"
    assert api.client.get(f"/api/v1/measurements/{mid}", headers=tech).json()["state"] == "capturing"

    rig_daemon.restart_daemon()  # a new daemon: idle, the capture's journal on disk
    interrupted = wait_for(api, mid, lambda m: m["state"] == "paused")
    assert "restarted" in interrupted["error"] and 0 < interrupted["progress"] < 1
    resumed = api.client.post(f"/api/v1/measurements/{mid}/resume", headers=tech)
    assert resumed.status_code == 202 and resumed.json()["measurement"]["state"] == "capturing", resumed.text
    final = wait_for(api, mid, lambda m: m["state"] == "processing" and m["jobs"])
    manifest = final["manifest"]
    assert manifest["steps_completed"] == manifest["steps_planned"] == 16  # every step once, none lost
    assert sorted(s["index"] for s in manifest["steps"]) == list(range(16))
    assert any(e["type"] == "resume" for e in manifest["events"])  # the daemon resumed from the journal


def test_a_capture_failed_by_a_lost_link_resumes_from_its_journal(monitored_api, engine, sample_materials, tmp_path):
    """The controller stops answering for longer than the daemon's --link-lost-timeout: the measurement fails
    with that reason; once the controller answers again, resume continues the capture at the first step not
    yet captured."""
    rig = start_rig(tmp_path / "rig", cameras=4, timing_scale=0.3, daemon_options=("--link-lost-timeout", "1"))
    try:
        api = monitored_api
        tech = api.headers("technician")
        rig_id = register(api, rig.host, rig.port)
        mid = api.client.post("/api/v1/measurements", json={"material_id": material(api, sample_materials),
                                                            "rig_id": rig_id}, headers=tech).json()["id"]
        # Freeze at the first committed step, read off the daemon's journal itself: the API's progress lags by
        # the monitor's poll, and on a loaded machine the 16 steps were once all done before it showed a quarter.
        wait_until(lambda: any(CaptureStore(d).completed_steps() for d in rig.captures.glob("*")
                               if (d / "journal.jsonl").exists()), 60, "a first committed step")
        rig.freeze_controller()
        failed = wait_for(api, mid, lambda m: m["state"] == "failed", timeout_s=60)
        assert "did not answer for 1 s" in failed["error"] and "resumed" in failed["error"], failed["error"]
        rig.thaw_controller()
        resumed = api.client.post(f"/api/v1/measurements/{mid}/resume", headers=tech)
        assert resumed.status_code == 202 and resumed.json()["measurement"]["state"] == "capturing", resumed.text
        final = wait_for(api, mid, lambda m: m["state"] == "processing" and m["jobs"], timeout_s=60)
    finally:
        rig.stop()
    manifest = final["manifest"]
    assert manifest["steps_completed"] == manifest["steps_planned"] == 16
    assert sorted(s["index"] for s in manifest["steps"]) == list(range(16))
    assert any(e["type"] == "resume" for e in manifest["events"])
    again = api.client.post(f"/api/v1/measurements/{mid}/resume", headers=tech)
    assert again.status_code == 409  # processing: nothing to resume


def test_one_rig_monitor_per_deployment(engine):
    """However many server processes enable the monitor, one holds the lock; another takes it when it is freed."""
    from server.rig_monitor import MonitorLock

    first, second = MonitorLock(engine), MonitorLock(engine)
    try:
        assert first.try_acquire() and first.try_acquire()  # taken, and still good when checked again
        assert not second.try_acquire() and not second.held
        first.release()
        assert second.try_acquire()
        assert not first.try_acquire()
    finally:
        first.release()
        second.release()
