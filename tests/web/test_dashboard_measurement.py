"""End to end in the browser: log in, start a measurement on the simulated dome, watch it complete, open the material.

Everything is real and in processes of its own, as ``paintlab demo`` runs it: the simulated
dome and its rig daemon, local workers running the pipeline, the server with the rig monitor.
The demo is started with ``--no-measurement``: it registers and calibrates the dome, and the
technician - this test, in Chromium - does the rest on the dashboard.

Then the material's preview images load (the pipeline's stages after the record).

Slow (minutes: calibrating the dome, the capture, then the processing); a subset of the
lights (every third) keeps it short. ``PAINTLAB_TEST_E2E_LIGHTS`` overrides it (``all``
for every light).
"""

from __future__ import annotations

import os
import re

import pytest
from browser_harness import start_demo

LOOPS = 4  # the measurement plan's exposure loops (rig_driver/plan.py)
CAMERAS = 40  # the demo's dome
CALIBRATED_WITHIN_MS = 600_000
COMPLETED_WITHIN_MS = 1_500_000
# every third light, as the pipeline's own end-to-end test (tests/workers/test_workers_pipeline.py): enough mirror
# highlights on the sample for the gloss fit
LIGHTS = os.environ.get("PAINTLAB_TEST_E2E_LIGHTS") or ",".join(str(i) for i in range(0, CAMERAS, 3))

pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]


def test_start_a_simulated_measurement_watch_it_complete_and_open_the_material(page, tmp_path):
    demo = start_demo(tmp_path / "demo")
    try:
        page.goto(f"{demo.url}/rigs")
        page.wait_for_url(re.compile(r"/login"))
        page.fill("#login-name", "demo")
        page.fill("#login-password", demo.password)
        page.click("#login-form button")
        page.wait_for_url(f"{demo.url}/rigs")
        page.click("#rig-table a")
        page.wait_for_url(re.compile(r"/rigs/\d+$"))
        rig_url = page.url

        # the demo uploads the dome's calibration; the rig page shows both kinds once they are in force
        page.wait_for_function("""() => {
            const t = document.querySelector('#rig-calibrations');
            if (t && /geometric/.test(t.textContent) && /radiometric/.test(t.textContent)) return true;
            if (!window.__reloading) { window.__reloading = true; setTimeout(() => location.reload(), 3000); }
            return false;
        }""", timeout=CALIBRATED_WITHIN_MS, polling=1000)
        assert page.url == rig_url

        page.fill("#start-material", "End-to-end silver, panel 1")
        page.fill("#start-paint-code", "E2E-1")
        if LIGHTS != "all":
            page.fill("#start-lights", LIGHTS)
        page.click("#start-form button")
        page.wait_for_url(re.compile(r"/measurements/\d+$"))
        measurement_id = int(page.url.rsplit("/", 1)[1])

        page.wait_for_selector("#progress-grid td.done", timeout=120_000)  # progress arrives live
        assert page.inner_text("#measurement-live") == "following live"

        page.click("#measurement-pause")  # takes effect at the next step boundary; the rig's event says so
        page.wait_for_selector("#measurement-state.state-paused", timeout=60_000)
        assert page.locator("#measurement-resume").count() == 1 and page.locator("#measurement-pause").count() == 0
        steps = page.locator("#progress-grid td.done").count()
        page.wait_for_timeout(2000)
        assert page.locator("#progress-grid td.done").count() == steps  # paused: no step captured
        page.click("#measurement-resume")
        page.wait_for_selector("#measurement-state.state-capturing, #measurement-state.state-processing",
                               timeout=60_000)
        page.wait_for_function("""() => {
            const s = document.querySelector('#measurement-state');
            return s && /state-(completed|failed|aborted)/.test(s.className);
        }""", timeout=COMPLETED_WITHIN_MS, polling=1000)
        state = page.inner_text("#measurement-state")
        lights = CAMERAS if LIGHTS == "all" else len(LIGHTS.split(","))
        assert page.locator("#progress-grid td.done").count() == LOOPS * lights  # every step seen live
        if page.locator("#progress-grid td.fault").count():  # a fault retried: listed with its problem
            assert page.locator("#measurement-faults li").count() > 0
        jobs = page.locator("#measurement-job-table tbody tr")
        assert jobs.count() > 0
        assert state.startswith("completed"), f"the measurement did not complete: {state}; jobs: " \
                                              f"{jobs.all_inner_texts()}"
        after_record = ("pipeline.compress", "pipeline.preview")  # they start once it is completed
        assert all("succeeded" in row for row in jobs.all_inner_texts() if not any(k in row for k in after_record))

        page.click("#measurement-material")
        page.wait_for_url(re.compile(r"/materials/\d+$"))
        page.wait_for_selector("#plots")
        assert page.inner_text("#material-name") == "End-to-end silver, panel 1"
        assert page.inner_text("#quality-status").startswith("Fit succeeded")
        assert page.locator("#plot-theta-h path.model-curve").count() == 3
        assert page.locator("#plot-triangle g.chi-points circle").count() > 0
        assert page.locator("#lobe-table tbody tr").count() >= 1
        assert page.locator("#artifact-table tbody tr").count() > 0  # the pipeline's bundle, fit and more
        assert "version 1 of 1" in page.inner_text("#material-head")
        # the previews come a few seconds after the measurement completed: reload until both images decode
        page.wait_for_function("""() => {
            const images = [...document.querySelectorAll('#previews img')];
            if (images.length === 2 && images.every((i) => i.complete && i.naturalWidth > 0)) return true;
            if (!images.length && !window.__reloading) {
                window.__reloading = true; setTimeout(() => location.reload(), 3000);
            }
            return false;
        }""", timeout=300_000, polling=1000)
        assert page.locator("#compressed-table tbody tr").count() == 1
        measurement = page.request.get(f"{demo.url}/api/v1/measurements/{measurement_id}").json()  # the cookie's
        assert measurement["state"] == "completed" and measurement["fitted_model_id"] is not None
    finally:
        demo.stop()
