"""Everything linked, every state visible: a calibration in progress on the rig page (and what Start would use), the
capture's and the processing's progress apart, and material <-> measurement <-> jobs <-> rig <-> calibration linked
both ways.

The measurements, jobs and calibrations are written to the server's database as the rig monitor and the workers
leave them (a calibration capture under way; a measurement half-way through its per-view jobs), so no capture runs.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from browser_harness import ROOT, Server, console_errors
from test_dashboard import sign_in_with_key
from test_server_calibrations import geometry_json, response_json

from paintlab.net import free_port

pytestmark = pytest.mark.timeout(120)

STATES = """
import datetime as dt, json, sys
from store.db import make_engine, session_factory
from store.models import Calibration, Job, Measurement
from store.settings import get_settings
calibrating_rig, processing_rig, computing_rig, board, panel = (int(v) for v in sys.argv[1:6])
now = dt.datetime.now(dt.UTC)
engine = make_engine(get_settings().database_url)
with session_factory(engine)() as session:
    # the first rig captures its LED board: 3 of 8 steps, no calibration stored yet
    board_capture = Measurement(material_id=board, rig_id=calibrating_rig, plan={"name": "led-board"},
                                state="capturing", progress=0.375, started_at=now)
    # the second rig's measurement is captured and half-way through its per-view jobs
    processing = Measurement(material_id=panel, rig_id=processing_rig, plan={"name": "measurement"},
                             state="processing", progress=0.2, started_at=now, captured_at=now,
                             manifest={"steps_completed": 16, "steps_planned": 16})
    # the third rig has no calibration in force: its measurement's calibrate job computes one from the session
    computed = Measurement(material_id=panel, rig_id=computing_rig, plan={"name": "measurement"},
                           state="processing", progress=0.05, started_at=now, captured_at=now)
    session.add_all([board_capture, processing, computed])
    session.flush()
    computing = Job(key=f"calibrate-{computed.id}", kind="pipeline.calibrate", state="running", progress=0.4,
                    attempts=1, measurement_id=computed.id, material_id=panel, started_at=now,
                    payload={"measurement_id": computed.id, "rig_id": computing_rig})
    session.add(computing)
    session.flush()
    def job(kind, state, *, progress=1.0, parent=None, payload=None, result=None):
        row = Job(key=f"{kind}-{processing.id}-{session.info.setdefault('n', 0)}", kind=kind, state=state,
                  progress=progress, attempts=1 if state != "queued" else 0, measurement_id=processing.id,
                  material_id=panel, parent_id=parent, payload=payload or {}, result=result)
        session.info["n"] += 1
        session.add(row)
        session.flush()
        return row
    calibrate = job("pipeline.calibrate", "succeeded", payload={"measurement_id": processing.id,
                                                               "rig_id": processing_rig})
    calibrations = {}
    for kind in ("geometric", "radiometric"):
        row = Calibration(rig_id=processing_rig, kind=kind, version=1, valid_from=now - dt.timedelta(hours=1),
                          sha256=kind[0] * 64, summary={"cameras": 4}, job_id=calibrate.id)
        session.add(row)
        session.flush()
        calibrations[kind] = row.id
    calibrate.result = {"calibrations": {kind: {"calibration_id": cid, "version": 1, "source": "session"}
                                         for kind, cid in calibrations.items()}}
    prepare = job("pipeline.prepare", "succeeded")
    for state, progress in (("succeeded", 1.0), ("succeeded", 1.0), ("running", 0.5), ("queued", 0.0)):
        job("pipeline.view", state, progress=progress, parent=prepare.id)
    session.commit()
    print(json.dumps({"board_capture": board_capture.id, "processing": processing.id, "calibrate_job": calibrate.id,
                      "computed": computed.id, "computing_job": computing.id,
                      "prepare_job": prepare.id, **{f"{k}_calibration": v for k, v in calibrations.items()}}))
engine.dispose()
"""


@pytest.fixture(scope="module")
def technician(server: Server) -> str:
    return server.key("theo", "technician")


@pytest.fixture(scope="module")
def lab(server: Server) -> dict[str, int]:
    ids = {}
    # daemons that are not there: the records tell the state
    for name in ("dome-calibrating", "dome-processing", "dome-computing"):
        status, body = server.api("POST", "/rigs", {"name": name, "daemon_host": "127.0.0.1",
                                                    "daemon_port": free_port(), "simulated": True})
        assert status == 201, body
        ids[name] = body["id"]
    for name in ("LED board", "Processing panel"):
        status, body = server.api("POST", "/materials", {"name": name})
        assert status == 201, body
        ids[name] = body["id"]
    args = [str(ids[name]) for name in ("dome-calibrating", "dome-processing", "dome-computing", "LED board",
                                        "Processing panel")]
    done = subprocess.run([sys.executable, "-c", STATES, *args], env=server.env, capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    return {**ids, **json.loads(done.stdout)}


@pytest.fixture
def console(page) -> list[str]:
    return console_errors(page)


def test_the_rig_page_shows_a_calibration_in_progress_and_holds_start(page, server: Server, technician, lab,
                                                                      console):
    sign_in_with_key(page, server, technician, f"/rigs/{lab['dome-calibrating']}")
    page.wait_for_selector("#calibration-progress")
    progress = page.inner_text("#calibration-progress")
    assert "geometric calibration (the LED board)" in progress and "capturing, 38% of the steps" in progress
    assert page.locator("#calibration-progress progress").get_attribute("value") == "0.375"
    assert "No calibration yet" not in page.inner_text("main")
    assert "the one in progress" in page.inner_text("main")
    # Start is held while the rig captures, and says what it would use
    assert page.locator("#start-form button[type=submit]").is_disabled()
    uses = page.inner_text("#start-uses")
    assert f"busy with measurement #{lab['board_capture']}" in uses
    assert page.inner_text("#start-calibration") == ("Start would use no geometric calibration (none is in force) and "
                                                    "no radiometric calibration (none is in force).")
    assert "LED board" in page.inner_text("#rig-measurements") and "led-board" in page.inner_text("#rig-measurements")
    assert page.title() == "Rig dome-calibrating - paintlab"

    page.click(f"#calibration-progress a[href='/measurements/{lab['board_capture']}']")
    page.wait_for_selector("#measurement-rig")
    links = page.inner_text("#measurement-links")
    assert links.startswith("Material LED board, on rig dome-calibrating, plan led-board")
    page.click("#measurement-rig")
    page.wait_for_selector("#calibration-progress")
    assert not console, console


def test_the_rig_list_says_what_each_rig_measures_now(page, server: Server, technician, lab, console):
    sign_in_with_key(page, server, technician, "/rigs")
    now = {name: page.locator("#rig-table tbody tr", has_text=name).locator(".rig-now")
           for name in ("dome-calibrating", "dome-processing")}
    now["dome-calibrating"].locator("a").wait_for()
    assert now["dome-calibrating"].inner_text() == (f"#{lab['board_capture']} the geometric calibration (the LED "
                                                   "board), capturing, 38% of the steps")
    processing = now["dome-processing"].inner_text()
    assert processing == f"#{lab['processing']} measurement, processing, captured; 20% processed"
    now["dome-calibrating"].locator("a").click()
    page.wait_for_url(f"{server.url}/measurements/{lab['board_capture']}")
    assert not console, console


def test_a_calibration_computed_in_processing_is_in_progress_too(page, server: Server, technician, lab, console):
    sign_in_with_key(page, server, technician, f"/rigs/{lab['dome-computing']}")
    page.wait_for_selector("#calibration-progress")
    progress = page.inner_text("#calibration-progress")
    assert (f"Job #{lab['computing_job']} computes the rig's calibration from the session of measurement "
            f"#{lab['computed']}: running, 40% done.") in progress
    assert "the one in progress" in page.inner_text("main") and "No calibration yet" not in page.inner_text("main")
    assert page.locator("#start-form button[type=submit]").is_enabled()  # processing does not hold the rig
    assert page.inner_text("#start-calibration").startswith("Start would use no geometric calibration")
    assert f"The calibration being computed from measurement #{lab['computed']} is not in force yet" in \
        page.inner_text("#start-uses")
    page.click(f"#calibration-progress a[href='/jobs/{lab['computing_job']}']")
    page.wait_for_selector("#job-related")
    assert f"Rig #{lab['dome-computing']}" in page.inner_text("#job-related")
    assert not console, console


def test_processing_is_shown_apart_from_the_capture(page, server: Server, technician, lab, console):
    sign_in_with_key(page, server, technician, f"/measurements/{lab['processing']}")
    page.wait_for_selector("#processing-counts:not([hidden])")
    assert page.inner_text("#measurement-counts") == "Capture complete: 16 of 16 steps."
    processing = page.inner_text("#processing-counts")
    assert processing.startswith("Processing: 20% done; 2 of 4 per-view jobs done")
    assert "now: HDR and rectification per view" in processing and "next" not in processing
    assert "% of the steps" not in page.inner_text("main")  # the processing's share is not steps
    assert page.locator("#measurement-progress").get_attribute("value") == "1"
    assert page.locator("#processing-progress").get_attribute("value") == "0.2"
    assert page.title() == f"Measurement #{lab['processing']} - paintlab"
    assert not console, console


def test_measurement_calibration_job_rig_and_material_link_both_ways(page, server: Server, technician, lab,
                                                                    console):
    rig, geometric = lab["dome-processing"], lab["geometric_calibration"]
    sign_in_with_key(page, server, technician, f"/measurements/{lab['processing']}")
    page.wait_for_selector("#measurement-calibration:not([hidden])")
    used = page.inner_text("#measurement-calibration")
    assert "geometric v1 (calibrated from this session's captures)" in used and "radiometric v1" in used
    # measurement -> calibration on its rig -> the job that computed it
    page.click(f"#measurement-calibration a[href='/rigs/{rig}#calibration-{geometric}']")
    page.wait_for_selector(f"#rig-calibrations tr#calibration-{geometric}")
    assert page.inner_text("#start-calibration").startswith("Start would use the geometric calibration v1")
    assert page.locator("#start-form button[type=submit]").is_enabled()  # processing does not hold the rig
    assert "captured; 20% processed" in page.inner_text("#rig-measurements")
    page.click(f"#calibration-{geometric} a[href='/jobs/{lab['calibrate_job']}']")
    page.wait_for_selector("#job-related")
    related = page.inner_text("#job-related")
    assert f"Measurement #{lab['processing']}" in related and f"Rig #{rig}" in related
    assert "Calibration geometric v1, radiometric v1" in related
    assert page.locator(f"#job-related a[href='/rigs/{rig}#calibration-{geometric}']").count() == 1
    # job -> material -> its measurement (with its rig) -> back
    page.click(f"#job-related a[href='/materials/{lab['Processing panel']}']")
    page.wait_for_selector("#material-measurement-table")
    row = page.locator("#material-measurement-table tbody tr", has_text=f"#{lab['processing']}")
    assert row.locator(f"a[href='/rigs/{rig}']").inner_text() == "dome-processing"
    assert "captured; 20% processed" in row.inner_text()
    # material -> every job of it (narrowed by state too) -> back
    material = lab["Processing panel"]
    page.click(f"#material-measurements a[href='/jobs?material_id={material}']")
    page.wait_for_selector("#job-table")
    assert page.inner_text("main h1") == f"Jobs of material #{material}"
    rows = page.locator("#job-table tbody tr")
    assert rows.count() == 7  # this measurement's six, and the calibrate job of the third rig's
    assert page.locator(f"#job-table tbody a[href='/materials/{material}']").count() == 7
    page.select_option("#job-state", "running")
    page.wait_for_url(f"{server.url}/jobs?material_id={material}&state=running")
    page.wait_for_function("() => document.querySelectorAll('#job-table tbody tr').length === 2")
    page.click(f"#job-owner a[href='/materials/{material}']")
    page.wait_for_selector("#material-measurement-table")
    row = page.locator("#material-measurement-table tbody tr", has_text=f"#{lab['processing']}")
    row.locator(f"a[href='/measurements/{lab['processing']}']").click()
    page.wait_for_selector("#measurement-job-table")
    assert page.locator(f"a[href='/jobs?measurement_id={lab['processing']}']").count() == 1
    view = page.locator("#measurement-job-table tbody tr", has_text="pipeline.view").first
    view.locator("a").click()
    page.wait_for_selector("#job-related")
    assert f"Fanned out by job #{lab['prepare_job']}" in page.inner_text("#job-related")
    assert not console, console


def test_a_calibration_its_client_announces_is_in_progress_until_uploaded(page, server: Server, technician,
                                                                        console, tmp_path):
    """As ``paintlab demo`` does: the calibration is rendered and fitted in processes of the client's own, which
    tells the server (a calibration run) and uploads the files at the end."""
    status, rig = server.api("POST", "/rigs", {"name": "dome-announced", "daemon_host": "127.0.0.1",
                                               "daemon_port": free_port(), "simulated": True})
    assert status == 201, rig
    status, run = server.api("POST", f"/rigs/{rig['id']}/calibration-runs",
                             {"stage": "rendering the calibration captures (step 1 of 3)"}, key=technician)
    assert status == 201, run
    sign_in_with_key(page, server, technician, f"/rigs/{rig['id']}")
    page.wait_for_selector(f"#calibration-run-{run['id']}")
    progress = page.inner_text("#calibration-progress")
    assert ("The geometric and radiometric calibration, computed outside the pipeline by theo since" in progress
            and "rendering the calibration captures (step 1 of 3), 0% done." in progress), progress
    assert "It is in force once its files are uploaded." in progress
    main = page.inner_text("main")
    assert "No calibration yet" not in main and "the one in progress (above) is the first" in main
    # Start is held meanwhile, and says what it would use and why it waits
    assert page.locator("#start-form button[type=submit]").is_disabled()
    assert page.inner_text("#start-calibration").startswith("Start would use no geometric calibration")
    assert ("The rig is being calibrated (the geometric and radiometric calibration: rendering the calibration "
            "captures (step 1 of 3), 0% done). Start is held until it is stored") in page.inner_text("#start-uses")

    # the client's next stage reaches the page live (an event on the rig's channel)
    status, _ = server.api("PATCH", f"/calibration-runs/{run['id']}",
                           {"stage": "the geometric calibration (step 2 of 3)", "progress": 0.33}, key=technician)
    assert status == 200
    page.wait_for_function("([selector, text]) => document.querySelector(selector)?.textContent === text",
                           arg=[f"#calibration-run-{run['id']} .calibration-stage",
                                "the geometric calibration (step 2 of 3)"])
    assert page.locator(f"#calibration-run-{run['id']} progress").get_attribute("value") == "0.33"
    assert "33% done" in page.inner_text("#calibration-progress")
    # the rig list says it too, linked to it on the rig's page
    page.click("a[href='/rigs']:not(nav a)")
    now = page.locator("#rig-table tbody tr", has_text="dome-announced").locator(".rig-now")
    now.locator("a").wait_for()
    assert now.inner_text() == ("The geometric and radiometric calibration, the geometric calibration (step 2 of 3), "
                                "33% done")
    now.locator("a").click()
    page.wait_for_selector(f"#calibration-run-{run['id']}")

    # the uploads complete it: the calibrations are listed, in force, and Start uses them
    ids = {}
    for kind, content in (("geometric", geometry_json(tmp_path)), ("radiometric", response_json(tmp_path))):
        status, body = server.api("POST", f"/rigs/{rig['id']}/calibrations?kind={kind}", json.loads(content),
                                  key=technician)
        assert status == 201, body
        ids[kind] = body["id"]
    page.wait_for_selector(f"#rig-calibrations tr#calibration-{ids['radiometric']}")
    page.wait_for_selector("#calibration-progress", state="detached")
    assert page.inner_text(f"#calibration-{ids['geometric']}").endswith("none yet")  # no measurement used it yet
    assert page.locator("#start-form button[type=submit]").is_enabled()
    assert page.inner_text("#start-calibration").startswith("Start would use the geometric calibration v1")
    assert "being calibrated" not in page.inner_text("#start-uses")
    status, ended = server.api("GET", f"/calibration-runs/{run['id']}")
    assert ended["state"] == "completed" and ended["calibrations"] == ids
    assert not console, console


def test_a_calibration_lists_the_measurements_that_used_it(page, server: Server, technician, lab, console):
    rig, geometric = lab["dome-processing"], lab["geometric_calibration"]
    sign_in_with_key(page, server, technician, f"/rigs/{rig}")
    row = page.locator(f"#rig-calibrations tr#calibration-{geometric}")
    row.locator(f"a[href='/calibrations/{geometric}']", has_text="1 measurement").wait_for()
    row.locator(f"a[href='/calibrations/{geometric}']", has_text="v1").click()
    page.wait_for_selector("#calibration-measurements")
    assert page.title() == "Calibration geometric v1 of dome-processing - paintlab"
    links = page.inner_text("#calibration-links")
    assert links.startswith("Of rig dome-processing, in force from") and f"computed by job #{lab['calibrate_job']}" \
        in links
    assert "cameras\t4" in page.inner_text("#calibration-summary")
    assert page.inner_text("#calibration-used-count") == "1 measurement; showing 1-1, newest first"
    used = page.locator("#calibration-measurements tbody tr")
    assert used.count() == 1 and "Processing panel" in used.inner_text() and "processing" in used.inner_text()
    # calibration -> the measurement -> its calibration on the rig -> back
    used.locator(f"a[href='/measurements/{lab['processing']}']").click()
    page.wait_for_selector("#measurement-calibration:not([hidden])")
    page.click(f"#measurement-calibration a[href='/rigs/{rig}#calibration-{geometric}']")
    page.wait_for_selector(f"#rig-calibrations tr#calibration-{geometric}")
    # the radiometric one, opened directly, lists the same measurement
    page.goto(f"{server.url}/calibrations/{lab['radiometric_calibration']}")
    page.wait_for_selector("#calibration-measurements")
    assert page.inner_text("main h1") == "Radiometric calibration v1"
    assert page.locator(f"#calibration-measurements a[href='/measurements/{lab['processing']}']").count() == 1
    assert not console, console


def test_a_calibration_that_failed_says_why_and_frees_start(page, server: Server, technician, console, tmp_path):
    status, rig = server.api("POST", "/rigs", {"name": "dome-failed-calibration", "daemon_host": "127.0.0.1",
                                               "daemon_port": free_port(), "simulated": True})
    assert status == 201, rig
    status, run = server.api("POST", f"/rigs/{rig['id']}/calibration-runs", {"stage": "the geometric calibration"},
                             key=technician)
    assert status == 201, run
    status, _ = server.api("PATCH", f"/calibration-runs/{run['id']}", {
        "state": "failed", "message": "`paintlab calibrate-geometry` exited with 1; see logs/calibration.log"},
        key=technician)
    assert status == 200
    sign_in_with_key(page, server, technician, f"/rigs/{rig['id']}")
    page.wait_for_selector("#calibration-run-ended")
    ended = page.inner_text("#calibration-run-ended")
    assert ended.startswith("The last calibration of this rig (the geometric and radiometric calibration, by theo, "
                            "started "), ended
    assert ('failed at' in ended and 'at "the geometric calibration": paintlab calibrate-geometry exited with 1; see '
            'logs/calibration.log. Nothing of it was stored; calibrate again.') in ended, ended
    assert page.locator("#calibration-run-ended code").inner_text() == "paintlab calibrate-geometry"
    assert page.locator("#calibration-progress").count() == 0
    assert "No calibration yet" in page.inner_text("main")
    assert page.locator("#start-form button[type=submit]").is_enabled()
    # a calibration stored after it (uploaded by hand, say) ends the notice
    status, body = server.api("POST", f"/rigs/{rig['id']}/calibrations?kind=geometric",
                              json.loads(geometry_json(tmp_path)), key=technician)
    assert status == 201, body
    page.reload()
    page.wait_for_selector(f"#rig-calibrations tr#calibration-{body['id']}")
    assert page.locator("#calibration-run-ended").count() == 0
    assert not console, console
