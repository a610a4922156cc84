"""Schedules and their runs: the API (scopes, cron validation, next run, run now), the material filter,
the scheduler's claims (two schedulers start a due schedule once), ``paintlab reprocess`` and ``scheduler``."""

from __future__ import annotations

import datetime as dt
import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import tarfile
import threading
from pathlib import Path

import pytest
from packaging.version import Version
from sqlalchemy import func, select, update

from paintlab.cli import main
from server.schedules.service import select_materials
from store import db
from store.models import Event, Schedule, ScheduleRun
from workers import scheduler

REPO = Path(__file__).resolve().parents[2]
URL = "/api/v1/schedules"
BODY = {"name": "nightly re-fit", "cron": "0 3 * * *", "stage": "fit", "filter": {"pipeline_version_below": "0.2.0"}}


def _create(api, **changes) -> dict:
    response = api.client.post(URL, json={**BODY, **changes}, headers=api.as_admin())
    assert response.status_code == 201, response.text
    return response.json()


# ------------------------------------------------------------------ the API


def test_create_returns_the_schedule_with_its_next_run(api):
    before = dt.datetime.now(dt.UTC)
    response = api.client.post(URL, json=BODY, headers=api.as_admin())
    assert response.status_code == 201, response.text
    body = response.json()
    assert response.headers["Location"] == f"{URL}/{body['id']}"
    assert {k: body[k] for k in BODY} == {**BODY, "filter": {**BODY["filter"], "material_ids": None, "tags": [],
                                                             "paint_code": None, "manufacturer": None, "q": None,
                                                             "fit_error_above": None}}
    following = dt.datetime.fromisoformat(body["next_run_at"])
    assert before < following <= before + dt.timedelta(days=1)
    assert (following.hour, following.minute, following.second) == (3, 0, 0)
    assert body["enabled"] is True and body["last_run_at"] is None
    listed = api.client.get(URL, headers=api.headers("technician")).json()
    assert listed == {"items": [body], "total": 1, "limit": 50, "offset": 0}
    assert api.client.get(f"{URL}/{body['id']}", headers=api.headers("technician")).json() == body


@pytest.mark.parametrize(("role", "method", "path", "status"), [
    ("technician", "post", "", 403),  # writing needs admin
    ("technician", "patch", "/{id}", 403),
    ("technician", "delete", "/{id}", 403),
    ("viewer", "get", "", 403),  # reading needs jobs:run
    ("designer", "get", "/{id}", 403),
    ("viewer", "post", "/{id}/run", 403),
    ("technician", "get", "/{id}/runs", 200),
    ("technician", "post", "/{id}/run", 202),  # running now is jobs:run
])
def test_scopes(api, role, method, path, status):
    schedule = _create(api)
    kwargs = {"json": {**BODY, "name": "other"}} if method == "post" and path == "" else {}
    if method == "patch":
        kwargs = {"json": {"enabled": False}}
    response = getattr(api.client, method)(f"{URL}{path.format(id=schedule['id'])}", headers=api.headers(role),
                                           **kwargs)
    assert response.status_code == status, response.text
    assert api.client.get(URL).status_code == 401


@pytest.mark.parametrize(("cron", "needle"), [
    ("61 * * * *", "out of range"),
    ("* * * *", "five fields"),
    ("* * * * * *", "five fields"),
    ("0 0 30 2 *", "never fires"),
    ("every day", "five fields"),
    ("@often", "unknown cron nickname"),
    ("", "at least 1 character"),
])
def test_cron_is_validated(api, cron, needle):
    response = api.client.post(URL, json={**BODY, "cron": cron}, headers=api.as_admin())
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "validation_error" and "body.cron" in error["message"] and needle in error["message"]


@pytest.mark.parametrize(("changes", "field", "needle"), [
    ({"stage": "compress"}, "body.stage", "valid stages: fit"),
    ({"filter": {"colour": "red"}}, "body.filter.colour", "Extra inputs"),
    ({"filter": {"pipeline_version_below": "new"}}, "body.filter.pipeline_version_below", "PEP 440"),
    ({"filter": {"tags": ["Bad tag!"]}}, "body.filter.tags.0", "pattern"),
    ({"name": ""}, "body.name", "at least 1"),
])
def test_stage_filter_and_name_are_validated(api, changes, field, needle):
    response = api.client.post(URL, json={**BODY, **changes}, headers=api.as_admin())
    assert response.status_code == 422, response.text
    message = response.json()["error"]["message"]
    assert field in message and needle in message


def test_cron_nicknames_and_spacing_are_normalised(api):
    assert _create(api, cron="@DAILY")["cron"] == "@daily"
    assert _create(api, name="b", cron=" */15   *  * * mon-fri")["cron"] == "*/15 * * * mon-fri"


def test_names_are_unique(api):
    _create(api)
    response = api.client.post(URL, json=BODY, headers=api.as_admin())
    assert response.status_code == 409 and "already a schedule named" in response.json()["error"]["message"]
    other = _create(api, name="other")
    response = api.client.patch(f"{URL}/{other['id']}", json={"name": BODY["name"]}, headers=api.as_admin())
    assert response.status_code == 409


def test_patch_changes_fields_and_the_next_run(api):
    schedule = _create(api)
    path = f"{URL}/{schedule['id']}"
    off = api.client.patch(path, json={"enabled": False}, headers=api.as_admin()).json()
    assert off["enabled"] is False and off["next_run_at"] is None and off["cron"] == BODY["cron"]
    on = api.client.patch(path, json={"enabled": True, "cron": "30 * * * *"}, headers=api.as_admin()).json()
    assert dt.datetime.fromisoformat(on["next_run_at"]).minute == 30 and on["cron"] == "30 * * * *"
    tagged = api.client.patch(path, json={"filter": {"tags": ["metallic"]}}, headers=api.as_admin()).json()
    assert tagged["filter"]["tags"] == ["metallic"] and tagged["filter"]["pipeline_version_below"] is None
    assert tagged["next_run_at"] == on["next_run_at"]  # the cron did not change
    bad = api.client.patch(path, json={"cron": "0 25 * * *"}, headers=api.as_admin())
    assert bad.status_code == 422 and "body.cron" in bad.json()["error"]["message"]
    assert api.client.patch(f"{URL}/999999", json={"enabled": False}, headers=api.as_admin()).status_code == 404


def test_run_now_queues_a_run_and_delete_keeps_the_runs(api, engine):
    schedule = _create(api)
    response = api.client.post(f"{URL}/{schedule['id']}/run", headers=api.headers("technician"))
    assert response.status_code == 202, response.text
    run = response.json()
    assert run["state"] == "queued" and run["schedule_id"] == schedule["id"] and run["materials"] == []
    assert run["filter"] == {"pipeline_version_below": "0.2.0"} and run["stage"] == "fit"
    assert response.headers["Location"] == f"/api/v1/schedule-runs/{run['id']}"
    assert api.client.get(response.headers["Location"], headers=api.headers("technician")).json() == run
    page = api.client.get(f"{URL}/{schedule['id']}/runs", headers=api.headers("technician")).json()
    assert page["total"] == 1 and [r["id"] for r in page["items"]] == [run["id"]]
    with db.session_scope(engine) as session:  # the event the dashboard sees
        event = session.scalars(select(Event).where(Event.channel == "schedules")).one()
        assert event.type == "run" and event.data["run_id"] == run["id"] and event.data["state"] == "queued"

    assert api.client.delete(f"{URL}/{schedule['id']}", headers=api.as_admin()).status_code == 204
    assert api.client.get(f"{URL}/{schedule['id']}", headers=api.as_admin()).status_code == 404
    kept = api.client.get(f"/api/v1/schedule-runs/{run['id']}", headers=api.as_admin()).json()
    assert kept["schedule_id"] is None
    assert api.client.get("/api/v1/schedule-runs/999999", headers=api.as_admin()).status_code == 404


# ------------------------------------------------------------------ the material filter


@pytest.fixture
def materials(api, sample_materials, fit_body):
    """silver (fit by pipeline 0.1.0, error 0.03), pearl (0.2.0, error 0.01), red (no model)."""
    ids = {}
    for name in ("silver", "pearl", "red"):
        ids[name] = api.client.post("/api/v1/materials", json=sample_materials[name],
                                    headers=api.headers("technician")).json()["id"]
    for name, pipeline, error in (("silver", "0.1.0", 0.03), ("pearl", "0.2.0", 0.01)):
        body = fit_body(pipeline=pipeline)
        body["diagnostics"] = {"relative_rms": error}
        response = api.client.post(f"/api/v1/materials/{ids[name]}/models", json=body,
                                   headers=api.headers("technician"))
        assert response.status_code == 201, response.text
    return ids


@pytest.mark.parametrize(("spec", "expected"), [
    ({}, ["silver", "pearl", "red"]),
    ({"pipeline_version_below": "0.2.0"}, ["silver", "red"]),  # no model: never fitted by the current one
    ({"pipeline_version_below": "0.10.0"}, ["silver", "pearl", "red"]),  # versions compare as versions
    ({"pipeline_version_below": "0.1.0"}, ["red"]),
    ({"tags": ["metallic"]}, ["silver"]),
    ({"tags": ["solid", "red"]}, ["red"]),
    ({"paint_code": "gbp1"}, ["pearl"]),
    ({"manufacturer": "reflex", "q": "candy"}, ["red"]),
    ({"manufacturer": "EFLE"}, ["silver", "red"]),  # a substring, any case, as in GET /materials
    ({"fit_error_above": 0.02}, ["silver"]),
    ({"material_ids": []}, []),
])
def test_filter_selects_materials(engine, materials, spec, expected):
    with db.session_scope(engine) as session:
        chosen = [m.id for m in select_materials(session, filter=spec)]
    assert chosen == [materials[name] for name in expected]


# ------------------------------------------------------------------ the scheduler


def _make_due(engine, schedule_id: int, when: dt.datetime) -> None:
    with engine.begin() as connection:
        connection.execute(update(Schedule).where(Schedule.id == schedule_id).values(next_run_at=when))


def test_a_due_schedule_runs_and_moves_on(api, engine):
    schedule = _create(api, filter={"material_ids": []}, cron="*/10 * * * *")
    now = db.utcnow().replace(microsecond=0)
    _make_due(engine, schedule["id"], now - dt.timedelta(minutes=1))
    runs = scheduler.tick(db.session_factory(engine), now=now)
    assert len(runs) == 1
    run = runs[0]
    assert run.state == "succeeded" and run.schedule_id == schedule["id"] and run.finished_at is not None
    assert run.report["summary"] == {"matched": 0, "refitted": 0, "unchanged": 0, "failed": 0, "skipped": 0}
    after = api.client.get(f"{URL}/{schedule['id']}", headers=api.as_admin()).json()
    assert dt.datetime.fromisoformat(after["last_run_at"]) == now
    following = dt.datetime.fromisoformat(after["next_run_at"])
    assert now < following <= now + dt.timedelta(minutes=10) and following.minute % 10 == 0
    assert scheduler.tick(db.session_factory(engine), now=now) == []  # not due again


def test_disabled_and_future_schedules_do_not_run(api, engine):
    later = _create(api, name="later", filter={"material_ids": []})
    off = _create(api, name="off", filter={"material_ids": []})
    api.client.patch(f"{URL}/{off['id']}", json={"enabled": False}, headers=api.as_admin())
    with db.session_scope(engine) as session:  # a disabled row with a stale next_run_at must not run either
        session.execute(update(Schedule).where(Schedule.id == off["id"])
                        .values(next_run_at=db.utcnow() - dt.timedelta(hours=1)))
    assert scheduler.tick(db.session_factory(engine)) == []
    assert api.client.get(f"{URL}/{later['id']}/runs", headers=api.as_admin()).json()["total"] == 0


def test_two_schedulers_claim_a_due_schedule_once(api, engine, migrated_url):
    schedule = _create(api, filter={"material_ids": []})
    seen = db.utcnow().replace(microsecond=0) - dt.timedelta(minutes=1)
    _make_due(engine, schedule["id"], seen)
    engines = [db.make_engine(migrated_url) for _ in range(2)]  # two processes' worth of connections
    try:
        sessions = [db.session_factory(e)() for e in engines]
        # both read the schedule as due before either claims it
        assert [scheduler.due_schedules(s, now=db.utcnow()) for s in sessions] == [[(schedule["id"], seen)]] * 2
        barrier, results = threading.Barrier(2), []

        def claim(session):
            barrier.wait()
            results.append(scheduler.claim_schedule(session, schedule_id=schedule["id"], seen_next_run_at=seen,
                                                    now=db.utcnow()))

        threads = [threading.Thread(target=claim, args=(s,)) for s in sessions]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert sorted(results) == [False, True]
        for s in sessions:
            s.close()
    finally:
        for e in engines:
            e.dispose()


def test_two_scheduler_processes_run_a_due_schedule_once(api, engine, settings):
    schedule = _create(api, filter={"material_ids": []})
    _make_due(engine, schedule["id"], db.utcnow() - dt.timedelta(minutes=1))
    queued = api.client.post(f"{URL}/{schedule['id']}/run", headers=api.as_admin()).json()  # started once too
    env = {**os.environ, "PAINTLAB_DATABASE_URL": settings.database_url, "PAINTLAB_DATA_DIR": str(settings.data_dir)}
    processes = [subprocess.Popen([sys.executable, "-m", "paintlab.cli", "scheduler", "--once"], cwd=REPO, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outputs = [p.communicate(timeout=60)[0] for p in processes]
    assert [p.returncode for p in processes] == [0, 0], outputs
    with db.session_scope(engine) as session:
        runs = list(session.scalars(select(ScheduleRun).order_by(ScheduleRun.id)))
    assert [r.id for r in runs].count(queued["id"]) == 1
    assert len(runs) == 2 and all(r.state == "succeeded" for r in runs), [(r.id, r.state, r.report) for r in runs]


def test_a_run_that_cannot_go_on_is_failed_with_the_reason(api, engine):
    with db.session_scope(engine) as session:
        run = ScheduleRun(schedule_id=None, stage="fit", filter={"colour": "red"}, state="running", report={},
                          started_at=db.utcnow())
        session.add(run)
        session.flush()
        run_id = run.id
    run = scheduler.run_schedule(db.session_factory(engine), None, run_id=run_id)
    assert run.state == "failed" and "colour" in run.report["error"]
    got = api.client.get(f"/api/v1/schedule-runs/{run_id}", headers=api.as_admin()).json()
    assert got["state"] == "failed" and "colour" in got["error"]


def test_describe_change_in_words():
    before = {"version": 1, "pipeline_version": "0.1.0", "fit_error": 0.04, "fitted_model_id": 1}
    after = {"version": 2, "pipeline_version": "0.2.0", "fit_error": 0.03, "fitted_model_id": 5}
    assert scheduler.describe_change(before, after) == \
        "version 1 -> 2; pipeline 0.1.0 -> 0.2.0; fit error 0.04 -> 0.03 (-25.0%)"
    assert scheduler.describe_change(before, before) == "unchanged: still version 1"
    assert scheduler.describe_change(None, after) == "first version 2 (pipeline 0.2.0), fit error 0.03"


# ------------------------------------------------------------------ the commands


@pytest.fixture
def env(api, monkeypatch):
    monkeypatch.setenv("PAINTLAB_DATABASE_URL", api.settings.database_url)
    monkeypatch.setenv("PAINTLAB_DATA_DIR", str(api.settings.data_dir))
    return api


@pytest.mark.parametrize(("argv", "needle"), [
    (["--filter", "{bad"], "--filter is not JSON"),
    (["--filter", '{"colour": "red"}'], "colour: Extra inputs"),
    (["--stage", "compress"], "unknown stage 'compress'; valid stages: fit"),
])
def test_reprocess_errors_are_one_line(env, capsys, argv, needle):
    assert main(["reprocess", *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_reprocess_prints_the_report(env, engine, capsys):
    assert main(["reprocess", "--filter", '{"material_ids": []}', "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["state"] == "succeeded" and report["schedule_id"] is None and report["materials"] == []
    with db.session_scope(engine) as session:
        assert session.scalar(select(func.count(ScheduleRun.id))) == 1


# ------------------------------------------------------------------ a real re-fit, on a real worker


@pytest.fixture(scope="session")
def bundle_tar(tmp_path_factory) -> bytes:
    """A small rectified bundle of a virtual solid paint (paintlab synth), as the tar the pipeline stores."""
    root = tmp_path_factory.mktemp("bundle") / "solid"
    subprocess.run([sys.executable, "-m", "paintlab.cli", "synth", "solid-1-lobe", "-o", str(root), "--cameras", "40",
                    "--resolution", "16", "--seed", "3"], cwd=REPO, check=True, capture_output=True)
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            tar.add(path, arcname=path.relative_to(root).as_posix())
    return buffer.getvalue()


@pytest.fixture
def worker(api, settings):
    """One embedded worker process (``paintlab worker``) on the test database and blob store."""
    env = {k: v for k, v in os.environ.items() if k != "PAINTLAB_REDIS_URL"}
    env.update(PAINTLAB_DATABASE_URL=settings.database_url, PAINTLAB_DATA_DIR=str(settings.data_dir),
               PAINTLAB_BLOB_DIR=str(settings.blob_path), PAINTLAB_JOB_POLL_S="0.2")
    process = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "worker"], cwd=REPO, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield process
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def _material_with_fit(api, body: dict, fit: dict, bundle: bytes | None = None) -> int:
    material_id = api.client.post("/api/v1/materials", json=body, headers=api.headers("technician")).json()["id"]
    if bundle is not None:
        response = api.client.post(f"/api/v1/materials/{material_id}/artifacts", params={"kind": "bundle"},
                                   content=bundle, headers=api.headers("technician", **{"Content-Type":
                                                                                      "application/x-tar"}))
        assert response.status_code == 201, response.text
    response = api.client.post(f"/api/v1/materials/{material_id}/models", json=fit, headers=api.headers("technician"))
    assert response.status_code == 201, response.text
    return material_id


def test_a_run_refits_old_materials_and_reports_what_changed(api, engine, worker, bundle_tar, sample_materials,
                                                             fit_body):
    from workers.pipeline import PIPELINE_VERSION

    old = f"0.{PIPELINE_VERSION}" if PIPELINE_VERSION != "0" else "0.0.1"  # a version below the pipeline's
    assert Version(old) < Version(PIPELINE_VERSION)
    bundle_sha = hashlib.sha256(bundle_tar).hexdigest()
    fit = fit_body(pipeline=old, bundle_sha=bundle_sha)
    fit["diagnostics"] = {"relative_rms": 0.05}
    silver = _material_with_fit(api, sample_materials["silver"], fit, bundle_tar)
    red = _material_with_fit(api, sample_materials["red"], fit_body(pipeline=old))  # no bundle to fit
    current = fit_body(pipeline=PIPELINE_VERSION)
    _material_with_fit(api, sample_materials["pearl"], current)  # fitted by the current pipeline: not selected
    sessions = db.session_factory(engine)

    run = scheduler.run_schedule(sessions, {"pipeline_version_below": PIPELINE_VERSION}, stage="fit", wait_s=300,
                                 poll_s=0.2)
    public = api.client.get(f"/api/v1/schedule-runs/{run.id}", headers=api.headers("technician")).json()
    assert public["state"] == "succeeded", json.dumps(public["materials"])  # a string: shown whole
    assert public["summary"] == {"matched": 2, "refitted": 1, "unchanged": 0, "failed": 0, "skipped": 1}
    by_id = {m["material_id"]: m for m in public["materials"]}
    assert set(by_id) == {silver, red}
    assert by_id[red]["outcome"] == "skipped" and "no bundle" in by_id[red]["error"]

    entry = by_id[silver]
    assert entry["outcome"] == "refitted" and entry["job_state"] == "succeeded"
    # The refit's stages up to the record; the compression and previews that follow the record (workers/preview.py)
    # may still be running when the run reports.
    assert [(j["kind"], j["state"]) for j in entry["jobs"] if j["kind"] not in ("pipeline.compress",
                                                                                 "pipeline.preview")] == [
        ("pipeline.fit", "succeeded"), ("pipeline.difference", "succeeded"), ("pipeline.record", "succeeded")]
    assert entry["before"]["version"] == 1 and entry["before"]["pipeline_version"] == old
    assert entry["before"]["fit_error"] == 0.05
    models = api.client.get(f"/api/v1/materials/{silver}/models", headers=api.headers("viewer")).json()["items"]
    assert [m["version"] for m in models] == [1, 2]  # the old version is kept
    new = models[1]
    assert models[0]["pipeline_version"] == old and new["pipeline_version"] == PIPELINE_VERSION
    new_error = new["parameters"]["lobe_errors"][str(new["parameters"]["lobe_count"])]
    assert entry["after"] == {"version": 2, "fitted_model_id": new["id"], "pipeline_version": PIPELINE_VERSION,
                              "fit_error": new_error}
    assert 0 < new_error < 0.05  # a noiseless solid paint: the model family fits it closely
    assert entry["change"].startswith(f"version 1 -> 2; pipeline {old} -> {PIPELINE_VERSION}; fit error 0.05 -> ")

    # the same inputs again: the job is found, not re-run, and no version is added
    again = scheduler.run_schedule(sessions, {"material_ids": [silver]}, stage="fit", wait_s=120, poll_s=0.2)
    assert again.state == "succeeded"
    (entry,) = again.report["materials"]
    assert entry["outcome"] == "unchanged" and entry["after"]["version"] == 2
    assert "already" in entry["change"]
    with db.session_scope(engine) as session:
        states = [e.data["state"] for e in session.scalars(select(Event).where(Event.channel == "schedules")
                                                             .order_by(Event.id))]
    assert states == ["running", "running", "succeeded"] * 2  # started, jobs submitted, finished


def test_the_scheduler_prunes_old_events(api, engine):
    from store.event_settings import EventSettings
    from store.events import publish

    with db.session_scope(engine) as session:
        old, new = (publish(session, "jobs", "job", {"n": n}).id for n in range(2))
    with engine.begin() as connection:
        connection.execute(update(Event).where(Event.id == old).values(created_at=db.utcnow() - dt.timedelta(days=3)))
    scheduler.serve(db.session_factory(engine), once=True, events=EventSettings(retention_days=2))
    with db.session_scope(engine) as session:
        assert list(session.scalars(select(Event.id).where(Event.channel == "jobs"))) == [new]


def test_paintlab_scheduler_stops_on_sigterm(api, settings):
    env = {**os.environ, "PAINTLAB_DATABASE_URL": settings.database_url, "PAINTLAB_DATA_DIR": str(settings.data_dir)}
    process = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "scheduler", "--poll", "0.2"], cwd=REPO,
                               env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "paintlab scheduler: due schedules every 0.2 s" in process.stdout.readline()
        process.send_signal(signal.SIGTERM)
        assert process.wait(10) == 0
        assert "Traceback" not in process.stdout.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_a_run_whose_scheduler_died_is_failed_by_the_next_tick(api, engine):
    now = db.utcnow()
    with db.session_scope(engine) as session:
        dead = ScheduleRun(stage="fit", filter={}, state="running", started_at=now - dt.timedelta(hours=1),
                           report={"heartbeat_at": (now - dt.timedelta(minutes=20)).isoformat()})
        alive = ScheduleRun(stage="fit", filter={}, state="running", started_at=now - dt.timedelta(hours=1),
                            report={"heartbeat_at": (now - dt.timedelta(seconds=5)).isoformat()})
        session.add_all([dead, alive])
        session.flush()
        dead_id, alive_id = dead.id, alive.id
    assert scheduler.tick(db.session_factory(engine), now=now) == []
    runs = {r["id"]: r for r in (api.client.get(f"/api/v1/schedule-runs/{i}", headers=api.as_admin()).json()
                                 for i in (dead_id, alive_id))}
    assert runs[dead_id]["state"] == "failed" and "scheduler running it stopped" in runs[dead_id]["error"]
    assert runs[alive_id]["state"] == "running"
