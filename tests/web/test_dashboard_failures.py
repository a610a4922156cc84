"""Failures explain themselves on the dashboard: a failed measurement's cause and next step, a job refused for its
data offers no retry, a material links to its failed measurement and jobs.

The failed measurements and jobs are written to the server's database as the rig monitor and the workers leave
them (a capture the rig gave up on, with a fault event; a fit refused for noise), so no capture runs: seconds.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from browser_harness import ROOT, Server
from test_dashboard import sign_in_with_key

pytestmark = pytest.mark.timeout(120)

RIG_ERROR = "internal error: expected 14 input registers, got 0"
FIT_ERROR = ("the fit failed (noise): the data do not depend on direction: the model explains 3% of their spread "
             "about a constant while samples at one direction spread by 41%; this is noise or inconsistent geometry, "
             "not a paint")

FAILURES = """
import datetime as dt, json, sys
from store.db import make_engine, session_factory
from store.events import publish
from store.models import Job, Measurement
from store.settings import get_settings
capture_material, fit_material, rig_error, fit_error = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
now = dt.datetime.now(dt.UTC)
engine = make_engine(get_settings().database_url)
with session_factory(engine)() as session:
    # the rig gave up a quarter of the way: failed, never captured, one step's fault on the way
    capture = Measurement(material_id=capture_material, plan={"name": "measurement"}, state="failed", progress=0.25,
                          error=rig_error, started_at=now, finished_at=now)
    # captured, then the fit refused the data
    fit = Measurement(material_id=fit_material, plan={"name": "measurement"}, state="failed", progress=1.0,
                      error="processing failed: pipeline.fit", started_at=now, captured_at=now, finished_at=now)
    session.add_all([capture, fit])
    session.flush()
    publish(session, f"measurement:{capture.id}", "measurement",
            {"event": "fault", "key": "loop0-light3", "step": 3, "problem": "frame 2 is black",
             "measurement_id": capture.id})
    merge = Job(key=f"merge-{fit.id}", kind="pipeline.merge", state="succeeded", progress=1.0, attempts=1,
                measurement_id=fit.id, material_id=fit_material, finished_at=now)
    refused = Job(key=f"fit-{fit.id}", kind="pipeline.fit", state="failed", progress=0.4, attempts=1,
                  measurement_id=fit.id, material_id=fit_material, error=fit_error, finished_at=now)
    session.add_all([merge, refused])
    session.commit()
    print(json.dumps({"capture": capture.id, "fit": fit.id, "merge_job": merge.id, "fit_job": refused.id}))
engine.dispose()
"""


@pytest.fixture(scope="module")
def technician(server: Server) -> str:
    return server.key("tess", "technician")


@pytest.fixture(scope="module")
def failures(server: Server) -> dict[str, int]:
    ids = {}
    for name in ("Capture failed panel", "Fit refused panel"):
        status, body = server.api("POST", "/materials", {"name": name})
        assert status == 201, body
        ids[name] = body["id"]
    done = subprocess.run([sys.executable, "-c", FAILURES, str(ids["Capture failed panel"]),
                           str(ids["Fit refused panel"]), RIG_ERROR, FIT_ERROR], env=server.env, capture_output=True,
                          text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    return {**ids, **json.loads(done.stdout)}


def test_a_failed_capture_shows_its_cause_faults_and_resume(page, server: Server, technician, failures):
    sign_in_with_key(page, server, technician, f"/measurements/{failures['capture']}")
    page.wait_for_selector("#measurement-failure:not([hidden])")
    assert "capture stopped on the rig at 25%" in page.inner_text("#failure-stage")
    assert RIG_ERROR in page.inner_text("#failure-cause")
    page.wait_for_function("() => /1 fault/.test(document.querySelector('#failure-faults')?.textContent)")
    assert "frame 2 is black" in page.inner_text("#measurement-faults")
    assert page.inner_text("#failure-next").startswith("What to do next: Resume")
    assert page.locator("#measurement-resume").count() == 1 and page.locator("#measurement-rerun").count() == 0


def test_a_measurement_whose_fit_was_refused_says_why_and_offers_no_retry(page, server: Server, technician,
                                                                          failures):
    sign_in_with_key(page, server, technician, f"/measurements/{failures['fit']}")
    page.wait_for_selector("#measurement-failure:not([hidden])")
    assert "processing failed in the pipeline.fit job" in page.inner_text("#failure-stage")
    assert "does not depend on direction" in page.inner_text("#failure-cause")
    assert "A retry fails the same way" in page.inner_text("#failure-next")
    assert page.locator("#measurement-resume").count() == 0  # it failed in processing: the journal cannot help
    rows = page.locator("#measurement-job-table tbody tr")
    merge = rows.filter(has_text="pipeline.merge").locator("td").all_inner_texts()
    fit = rows.filter(has_text="pipeline.fit").locator("td").all_inner_texts()
    assert merge[4] == "" and fit[4] == "1/3"  # attempts only where they tell something

    page.goto(f"{server.url}/jobs/{failures['fit_job']}")
    page.wait_for_selector("#job-failure")
    assert "The fit was refused" in page.inner_text("#job-failure-why")
    assert "re-capture" in page.inner_text("#job-failure-next")
    assert page.locator("button.job-retry").count() == 0

    page.goto(f"{server.url}/jobs/{failures['merge_job']}")
    page.wait_for_selector("#job-status")
    assert "attempt" not in page.inner_text("#job-status") and page.locator("#job-failure").count() == 0


def test_a_material_links_to_its_failed_measurement_and_jobs(page, server: Server, technician, failures):
    sign_in_with_key(page, server, technician, f"/materials/{failures['Fit refused panel']}")
    page.wait_for_selector("#material-failed-measurement")
    text = page.inner_text("#material-failed-measurement")
    assert f"Measurement #{failures['fit']} failed" in text and "What to do next" in text
    assert page.locator(f"#material-failed-measurement a[href='/jobs/{failures['fit_job']}']").count() == 1
    page.click(f"#material-failed-measurement a[href='/measurements/{failures['fit']}']")
    page.wait_for_selector("#measurement-failure:not([hidden])")
