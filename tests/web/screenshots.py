"""Screenshots of the dashboard's pages for docs/dashboard.md, taken from a real ``paintlab serve`` by Chromium.

    .venv/bin/python tests/web/screenshots.py [OUT_DIR]     (default docs/images)

It starts the server on a temporary data directory (``browser_harness.start_server``),
renders and fits two paints (green-blue pearl, twice: automatic K and one lobe; silver
metallic) and stores them through the API, writes a rig, a measurement half-way through
its processing with its events, and a failed job to the database as the rig monitor and
the workers leave them, announces a calibration under way on a second rig (as ``paintlab
demo`` does), then signs in with a key and photographs each page at 1000 x 720
CSS pixels. About 30 s. ``tests/web/test_dashboard_screenshots.py`` runs the same into a
temporary folder and checks every image is there, small, and named in the doc.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# run as a script, Python puts this folder (tests/web) first on sys.path: the harness beside it imports
from browser_harness import (
    CHROMIUM,
    CHROMIUM_ARGS,
    ROOT,
    Fitted,
    Server,
    console_errors,
    fitted,
    start_server,
    stop_server,
)
from playwright.sync_api import sync_playwright

from carpaint import bundle, colour_table, recolour, synth
from carpaint.fit import FitOptions
from carpaint.virtual_paint import preset
from paintlab.net import free_port

VIEWPORT = {"width": 1000, "height": 720}
MAX_BYTES = 150 * 1024

RECORDS = """
import datetime as dt, json, sys
from store.db import make_engine, session_factory
from store.events import publish
from store.models import Job, Measurement
from store.settings import get_settings
material, rig = int(sys.argv[1]), int(sys.argv[2])
now = dt.datetime.now(dt.UTC)
engine = make_engine(get_settings().database_url)
with session_factory(engine)() as session:
    m = Measurement(material_id=material, rig_id=rig, plan={"name": "measurement"}, state="processing",
                    progress=0.45, started_at=now - dt.timedelta(minutes=9), captured_at=now,
                    manifest={"steps_completed": 4, "steps_planned": 4})
    session.add(m)
    session.flush()
    def job(kind, state, progress=1.0, parent=None, error=None):
        row = Job(key=f"{kind}-{m.id}-{session.info.setdefault('n', 0)}", kind=kind, state=state, progress=progress,
                  attempts=1 if state != "queued" else 0, max_attempts=3, measurement_id=m.id, material_id=material,
                  parent_id=parent, error=error, started_at=now, finished_at=now if state in ("succeeded", "failed")
                  else None)
        session.info["n"] += 1
        session.add(row)
        session.flush()
        return row
    prepare = job("pipeline.prepare", "succeeded")
    for state, progress in (("succeeded", 1.0), ("succeeded", 1.0), ("running", 0.6), ("queued", 0.0)):
        job("pipeline.view", state, progress, parent=prepare.id)
    failed = job("diag.fail", "failed", 0.3, error="the blob store is full: free space or set `PAINTLAB_BLOB_DIR`")
    channel = f"measurement:{m.id}"
    publish(session, channel, "measurement", {"measurement_id": m.id, "state": "capturing", "stage": "capture",
                                              "progress": 0.0, "error": None})
    publish(session, channel, "measurement", {"measurement_id": m.id, "event": "state", "state": "running",
                                              "done": 0, "total": 4})
    for step in range(4):
        publish(session, channel, "measurement", {
            "measurement_id": m.id, "event": "progress", "step": step, "key": f"{step:05d}-loop0-fq2-iso50-l{step:03d}",
            "loop": 0, "light": step, "frames": 4, "done": step + 1, "total": 4})
    publish(session, channel, "measurement", {"measurement_id": m.id, "state": "processing", "stage": "views",
                                              "progress": 0.45, "error": None})
    session.commit()
    print(json.dumps({"measurement": m.id, "failed_job": failed.id}))
engine.dispose()
"""


@dataclass(frozen=True)
class Lab:
    """What the screenshots show: ids of the records made."""

    rig: int
    pearl: int
    silver: int
    measurement: int
    failed_job: int
    calibrating_rig: int
    variant: int


def build_lab(server: Server, pearl: Fitted, one_lobe_pearl: Fitted, silver: Fitted) -> Lab:
    """Materials with their fitted versions, a rig, a measurement in processing and a failed job."""
    ids = {}
    for name, code, tags, fits in (("Green-blue pearl, panel 1", "GB4P", ["pearl"], (pearl, one_lobe_pearl)),
                                   ("Silver metallic, panel 3", "LY7W", ["metallic", "silver"], (silver,)),
                                   ("Red solid, panel 2", "R12S", ["solid"], ())):
        status, body = server.api("POST", "/materials", {"name": name, "paint_code": code, "tags": tags,
                                                         "manufacturer": "Reflex Coatings"})
        assert status == 201, body
        ids[name] = body["id"]
        for fit in fits:
            status, model = server.api("POST", f"/materials/{body['id']}/models", fit.model_body)
            assert status == 201, model
    status, rig = server.api("POST", "/rigs", {"name": "dome-1", "daemon_host": "127.0.0.1",
                                               "daemon_port": free_port(), "simulated": True})
    assert status == 201, rig
    done = subprocess.run([sys.executable, "-c", RECORDS, str(ids["Green-blue pearl, panel 1"]), str(rig["id"])],
                          env=server.env, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    records = json.loads(done.stdout)
    # a second dome calibrated by a client of its own (as paintlab demo does), at its second step
    status, calibrating = server.api("POST", "/rigs", {"name": "dome-2", "daemon_host": "127.0.0.1",
                                                       "daemon_port": free_port(), "simulated": True})
    assert status == 201, calibrating
    status, run = server.api("POST", f"/rigs/{calibrating['id']}/calibration-runs",
                             {"stage": "the geometric calibration (step 2 of 3)", "progress": 0.33})
    assert status == 201, run
    pearl_id = ids["Green-blue pearl, panel 1"]
    status, variant = server.api("POST", f"/materials/{pearl_id}/variants", {
        "name": "Pearl, warmer", "edit": {"chromaticity_map": {"control_points": warmer(one_lobe_pearl)}},
        "flakes_from": {"material_id": ids["Silver metallic, panel 3"], "version": 1}})
    assert status == 201, variant
    return Lab(rig=rig["id"], pearl=pearl_id, silver=ids["Silver metallic, panel 3"],
               measurement=records["measurement"], failed_job=records["failed_job"],
               calibrating_rig=calibrating["id"], variant=variant["id"])


def warmer(fit: Fitted) -> list[dict]:
    """Three control points around a fit's colour-table entries, their targets moved towards red."""
    rg = recolour.chromaticity(colour_table.from_json(fit.fit_json["colour_table"]).values.reshape(-1, 3))
    centre, spread = rg.mean(axis=0), max(float(np.abs(rg - rg.mean(axis=0)).max()), 0.01)
    sources = centre + spread * np.array([[0.0, 0.6], [-0.5, -0.3], [0.5, -0.3]])
    targets = sources + spread * np.array([[0.5, -0.2], [0.3, -0.1], [0.2, 0.0]])
    return [{"source": s.tolist(), "target": t.tolist()} for s, t in zip(sources, targets, strict=True)]


# (file name, path, what to wait for, element to scroll to or None): each page once
def shots(lab: Lab) -> list[tuple[str, str, str, str | None]]:
    return [
        ("dashboard-rigs.png", "/rigs", "#rig-table", None),
        ("dashboard-rig-calibrating.png", f"/rigs/{lab.calibrating_rig}", "#calibration-progress", None),
        ("dashboard-measurement.png", f"/measurements/{lab.measurement}", "#measurement-log li", None),
        ("dashboard-jobs.png", "/jobs", "#job-table", None),
        ("dashboard-job.png", f"/jobs/{lab.failed_job}", "#job-status", None),
        ("dashboard-materials.png", "/materials", "#material-table svg.swatch", None),
        ("dashboard-material.png", f"/materials/{lab.pearl}", "#plot-triangle", None),
        ("dashboard-material-plots.png", f"/materials/{lab.silver}", "#plot-triangle", "#diagnostics"),
        ("dashboard-compare.png", f"/compare?a={lab.pearl}:2&b={lab.pearl}:1", "#plot-compare-triangle",
         "#compare-plots"),
        ("dashboard-editor.png", f"/materials/{lab.pearl}/edit?variant={lab.variant}", "#delta-e-table",
         "#editor-title"),
    ]


def take(browser, server: Server, key: str, lab: Lab, out: Path) -> list[Path]:
    """Sign in with ``key`` and write each page's screenshot under ``out``; returns the files."""
    out.mkdir(parents=True, exist_ok=True)
    context = browser.new_context(viewport=VIEWPORT, device_scale_factor=1)
    page = context.new_page()
    errors = console_errors(page)  # but for the answers the pages expect (an unreachable rig daemon's)
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(f"{server.url}/login")
    page.fill("#login-key", key)
    page.click("#key-form button")
    page.wait_for_selector("#whoami")
    written = []
    for name, path, ready, scroll in shots(lab):
        page.goto(f"{server.url}{path}")
        page.wait_for_selector(ready)
        page.wait_for_timeout(700)  # the rest of the page's answers (its live streams never go idle)
        if scroll:
            page.locator(scroll).scroll_into_view_if_needed()
            page.eval_on_selector(scroll, "el => window.scrollTo(0, el.getBoundingClientRect().top + scrollY - 8)")
        page.mouse.move(0, 0)
        target = out / name
        page.screenshot(path=str(target), type="png", animations="disabled", caret="hide")
        written.append(target)
    context.close()
    if errors:
        raise RuntimeError(f"the pages logged errors: {errors}")
    return written


def main(argv: list[str]) -> int:
    out = Path(argv[1]) if len(argv) > 1 else ROOT / "docs" / "images"
    os.environ.setdefault("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    with tempfile.TemporaryDirectory(prefix="paintlab-shots-") as tmp:
        cache = {}

        def make_bundle(name: str, *, resolution: int = 24) -> bundle.Bundle:
            if name not in cache:
                root = Path(tmp) / name
                synth.synthesize(preset(name), root, geometry=synth.dome(40), resolution=(resolution, resolution),
                                 noise=0.0, flakes=True, seed=1)
                cache[name] = bundle.open_bundle(root)
            return cache[name]

        fits = (fitted(make_bundle, "green-blue-pearl"),
                fitted(make_bundle, "green-blue-pearl", options=FitOptions(lobes=1)),
                fitted(make_bundle, "silver-metallic"))
        server = start_server(Path(tmp) / "data")
        try:
            lab = build_lab(server, *fits)
            key = server.key("tina", "technician")
            with sync_playwright() as playwright:
                browser = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
                for path in take(browser, server, key, lab, out):
                    size = path.stat().st_size
                    print(f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}: {size / 1024:.0f} KiB"
                          + ("  (over 150 KiB)" if size > MAX_BYTES else ""))
                browser.close()
        finally:
            stop_server(server)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
