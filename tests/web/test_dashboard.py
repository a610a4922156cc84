"""The dashboard in a real browser against a real server: sign-in, materials, a fitted material's plots, rigs, jobs.

Every page is the production build (``web/dist``) served by ``paintlab serve``; the data
come through the REST API from real fits (``conftest.py``). Pages for endpoints that a
server lacks must say so ("not available on this server") rather than break.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from browser_harness import PASSWORD, Server, compress_and_preview, failing_job, free_port

from carpaint.difference import difference_bundle
from carpaint.fit import FitResult

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def keys(server: Server) -> dict[str, str]:
    """An API key per role that the tests sign in with (made once: each is a `paintlab apikey create`)."""
    return {"technician": server.key("tina", "technician"), "viewer": server.key("vera", "viewer")}


def sign_in_with_key(page, server: Server, key: str, path: str = "/materials") -> None:
    page.goto(f"{server.url}{path}")
    page.wait_for_url(re.compile(r"/login\?next="))
    page.fill("#login-key", key)
    page.click("#key-form button")
    page.wait_for_url(f"{server.url}{path}")


@pytest.fixture(scope="module")
def catalogue(server: Server, pearl_fit, failed_fit) -> dict[str, int]:
    """Materials in the server: two fitted (one successfully, one failed), four not (yet)."""
    ids = {}
    for name, code, tags in [("Green-blue pearl, panel 1", "GBP1", ["pearl", "green"]),
                             ("Failed pearl", "GBP2", ["pearl"]),
                             ("Silver metallic 7", "LY7W", ["metallic", "silver"]),
                             ("Dark blue metallic", "DB55", ["metallic", "blue"]),
                             ("Solid white", "W001", ["solid"]),
                             ("Preview sphere", "PRV1", [])]:  # fitted by `previewed`
        status, body = server.api("POST", "/materials", {"name": name, "paint_code": code, "tags": tags,
                                                         "manufacturer": "Reflex Coatings"})
        assert status == 201, body
        ids[name] = body["id"]
    for name, fit in (("Green-blue pearl, panel 1", pearl_fit), ("Failed pearl", failed_fit)):
        status, body = server.api("POST", f"/materials/{ids[name]}/models", fit.model_body)
        assert status == 201, body
    return ids


def test_signed_out_visitor_goes_to_login_and_a_wrong_key_is_refused(page, server: Server):
    page.goto(f"{server.url}/materials?q=pearl")
    page.wait_for_url(re.compile(r"/login\?next=%2Fmaterials%3Fq%3Dpearl"))
    page.fill("#login-key", "pl_00000000_notakey")
    page.click("#key-form button")
    page.wait_for_selector("#login-message .notice.error")
    assert "not valid" in page.inner_text("#login-message")
    assert "/login" in page.url


def test_key_sign_in_lists_and_searches_materials(page, server: Server, keys, catalogue):
    sign_in_with_key(page, server, keys["technician"])
    assert page.inner_text("#whoami") == "tina (technician)"
    page.wait_for_selector("#material-table")
    assert page.inner_text("#material-count").startswith(f"{len(catalogue)} materials")
    assert page.locator("#material-table tbody tr").count() == len(catalogue)

    page.fill("#search-q", "metallic")
    page.click("#material-search button")
    page.wait_for_url(re.compile(r"/materials\?q=metallic$"))
    page.wait_for_selector("#material-count")
    names = page.locator("#material-table tbody tr td:first-child").all_inner_texts()
    assert sorted(names) == ["Dark blue metallic", "Silver metallic 7"]

    page.fill("#search-q", "")
    page.fill("#search-tag", "pearl")
    page.click("#material-search button")
    page.wait_for_url(re.compile(r"/materials\?tag=pearl$"))
    page.wait_for_function("() => document.querySelector('#material-count')?.textContent.startsWith('2 materials')")
    assert sorted(page.locator("#material-table tbody tr td:first-child").all_inner_texts()) == [
        "Failed pearl", "Green-blue pearl, panel 1"]

    page.fill("#search-tag", "")
    page.fill("#search-paint-code", "nothing-like-this")
    page.click("#material-search button")
    page.wait_for_selector("#material-results .notice")
    assert "No material matches" in page.inner_text("#material-results")

    page.reload()  # a deep link: the server answers index.html, the router draws the page (key kept in the tab)
    page.wait_for_selector("#material-results .notice")
    assert page.input_value("#search-paint-code") == "nothing-like-this"


def test_material_page_shows_quality_report_and_plots(page, server: Server, keys, catalogue, pearl_fit):
    fit = pearl_fit.fit_json
    assert pearl_fit.success, fit["message"]
    sign_in_with_key(page, server, keys["viewer"], "/materials")
    page.click("text=Green-blue pearl, panel 1")
    page.wait_for_url(f"{server.url}/materials/{catalogue['Green-blue pearl, panel 1']}")
    page.wait_for_selector("#plots")

    assert page.inner_text("#material-name") == "Green-blue pearl, panel 1"
    status = page.inner_text("#quality-status")
    # the message's `code` spans are shown as code, not as backticks
    assert status.startswith("Fit succeeded (ok)") and fit["message"].replace("`", "") in status
    assert page.locator("#quality-status code").count() == fit["message"].count("`") // 2
    for warning in fit["warnings"]:
        assert warning.replace("`", "") in page.inner_text("#quality-warnings")
    lobes = page.locator("#lobe-table tbody tr")
    assert lobes.count() == fit["lobe_count"] == len(fit["brdf"]["lobes"])
    for row, lobe in zip(lobes.all(), fit["brdf"]["lobes"], strict=True):
        ks, m, f0 = (float(text) for text in row.locator("td").all_inner_texts()[1:])
        assert ks == pytest.approx(lobe["ks"], rel=1e-3) and m == pytest.approx(lobe["m"], rel=1e-3)
        assert f0 == pytest.approx(lobe["F0"], rel=1e-3)
    report = page.inner_text("#quality")
    for k, error in fit["lobe_errors"].items():
        assert f"{k}: {100 * error:.2f}%" in report

    # samples against the model along theta_h: one curve per theta_d, every plotted sample in range drawn
    samples = pearl_fit.model_body["diagnostics"]["samples"]
    assert page.locator("#plot-theta-h path.model-curve").count() == 3
    drawn = page.locator("#plot-theta-h g.samples circle").count()
    in_range = sum(1 for t in samples["theta_h_rad"] if t <= 85 * 3.141592653589793 / 180)
    assert 0.9 * in_range <= drawn <= in_range
    assert page.locator("#plot-residuals g.residuals circle").count() == drawn
    # the held-out error per K, the chosen K highlighted
    assert page.locator("#plot-lobes rect.bar").count() == len(fit["lobe_errors"])
    # the colour table: one point per chi node in the triangle and in the chromaticity plot
    table = fit["colour_table"]
    nodes = len(table["theta_h_nodes_rad"]) * len(table["theta_d_nodes_rad"])
    assert page.locator("#plot-triangle g.chi-points circle").count() == nodes
    assert page.locator("#plot-chromaticity g.chi-points circle").count() == nodes
    assert page.locator("#diagnostics .notice").count() == 0  # nothing the plots need is missing
    box = page.locator("#plot-theta-h").bounding_box()
    assert box["width"] > 300 and box["height"] > 150


def test_material_page_of_a_failed_fit_says_why(page, server: Server, keys, catalogue, failed_fit):
    fit = failed_fit.fit_json
    assert not failed_fit.success, "this bundle was chosen to fail: see conftest.failed_fit"
    sign_in_with_key(page, server, keys["viewer"], f"/materials/{catalogue['Failed pearl']}")
    page.wait_for_selector("#quality-status")
    assert page.inner_text("#quality-status") == f"Fit FAILED ({fit['status']}): {fit['message']}"
    notes = page.inner_text("#diagnostics")
    assert "no fitted BRDF" in notes and "no samples" in notes
    assert page.locator("#plot-theta-h").count() == 0


def test_material_that_is_not_there(page, server: Server, keys, catalogue):
    sign_in_with_key(page, server, keys["viewer"], "/materials/999999")
    page.wait_for_selector(".notice.error")
    assert "no material with id 999999" in page.inner_text("main")


def test_password_sign_in_and_sign_out(page, server: Server, catalogue):
    if not server.has_route("post", "/login") or not server.user("paula", "technician"):
        pytest.skip("this server has no password login yet (POST /api/v1/login, paintlab user create)")
    page.goto(f"{server.url}/materials")
    page.wait_for_url(re.compile(r"/login"))
    page.fill("#login-name", "paula")
    page.fill("#login-password", "wrong password")
    page.click("#login-form button")
    page.wait_for_selector("#login-message .notice.error")
    assert "wrong user name or password" in page.inner_text("#login-message")

    page.fill("#login-password", PASSWORD)
    page.click("#login-form button")
    page.wait_for_url(f"{server.url}/materials")
    assert page.inner_text("#whoami") == "paula (technician)"
    page.wait_for_selector("#material-table")
    assert page.evaluate("sessionStorage.length") == 0  # the cookie carries the session, not a stored key

    page.click("#sign-out")
    page.wait_for_url(re.compile(r"/login"))
    page.goto(f"{server.url}/materials")
    page.wait_for_url(re.compile(r"/login\?next="))  # the cookie is gone


def test_rig_page_shows_an_unreachable_daemon(page, server: Server, keys):
    if not server.has_route("post", "/rigs"):
        pytest.skip("this server has no rigs API yet (POST /api/v1/rigs)")
    status, rig = server.api("POST", "/rigs", {"name": "dome-nowhere", "daemon_host": "127.0.0.1",
                                               "daemon_port": free_port(), "simulated": True})
    assert status == 201, rig
    sign_in_with_key(page, server, keys["technician"], "/rigs")
    page.wait_for_selector("#rig-table")
    row = page.locator("#rig-table tr", has_text="dome-nowhere")
    row.locator(".state-unreachable").wait_for()
    row.locator("a").click()
    page.wait_for_url(f"{server.url}/rigs/{rig['id']}")
    page.wait_for_selector("#rig-status .state-unreachable")
    assert page.locator("#start-form").count() == 1  # a technician may start measurements


def in_process_rig(tmp_path):
    """tests/server/rig_processes.py's simulated dome and daemon in this process (its controller can be reached)."""
    import importlib.util
    import sys

    path = Path(__file__).resolve().parents[1] / "server" / "rig_processes.py"
    spec = importlib.util.spec_from_file_location("web_rig_processes", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look themselves up there
    spec.loader.exec_module(module)
    return module.InProcessRig(tmp_path, cameras=4, timing_scale=0.3)


def test_an_interlock_suspends_the_measurement_on_the_page(page, server: Server, keys, tmp_path):
    if not server.has_route("post", "/measurements"):
        pytest.skip("this server has no measurements API yet (POST /api/v1/measurements)")
    from rig_driver.registers import Interlock

    rig_daemon = in_process_rig(tmp_path)
    try:
        status, rig = server.api("POST", "/rigs", {"name": "dome-door", "daemon_host": "127.0.0.1",
                                                   "daemon_port": rig_daemon.port, "simulated": True})
        assert status == 201, rig
        sign_in_with_key(page, server, keys["technician"], f"/rigs/{rig['id']}")
        page.wait_for_selector("#rig-status .state-idle")
        # The door is open when the capture starts: the engine suspends before its first step (a
        # door opened mid-capture suspends at a step boundary, a race this test would lose on a
        # slow machine, where the 16 steps can end before the page has drawn the first).
        rig_daemon.call(rig_daemon.controller.trip, Interlock.DOOR_OPEN)
        page.fill("#start-material", "Door test panel")
        page.click("#start-form button")
        page.wait_for_url(re.compile(r"/measurements/\d+$"))
        page.wait_for_selector("#measurement-interlock .notice.error", timeout=30_000)
        assert "Suspended: DOOR_OPEN" in page.inner_text("#measurement-interlock")
        rig_daemon.call(rig_daemon.controller.clear, Interlock.DOOR_OPEN)
        page.wait_for_function("() => !document.querySelector('#measurement-interlock .notice')", timeout=30_000)
        page.wait_for_selector("#progress-grid td.done", timeout=60_000)  # and the capture goes on
        assert page.inner_text("#measurement-state").startswith(("capturing", "processing", "failed"))
    finally:
        rig_daemon.stop()


def test_jobs_page_shows_a_failure_its_log_and_retries_it(page, server: Server, keys):
    if not server.has_route("post", "/jobs/{job_id}/retry"):
        pytest.skip("this server has no jobs API yet (GET /api/v1/jobs, POST /api/v1/jobs/{id}/retry)")
    job_id, worker = failing_job(server, "the bundle has no valid pixels")
    sign_in_with_key(page, server, keys["technician"], "/jobs")
    assert worker.wait(timeout=120) == 0, worker.stdout.read()
    worker.stdout.close()
    page.select_option("#job-state", "failed")
    page.wait_for_url(f"{server.url}/jobs?state=failed")
    row = page.locator("#job-table tbody tr", has_text=f"#{job_id}")
    row.wait_for()
    assert "diag.fail" in row.inner_text() and "the bundle has no valid pixels" in row.inner_text()

    row.locator("a", has_text=f"#{job_id}").click()
    page.wait_for_url(f"{server.url}/jobs/{job_id}")
    assert page.inner_text("#job-status").startswith("failed")
    assert "RuntimeError: the bundle has no valid pixels" in page.inner_text("#job-log")
    page.click("button.job-retry")
    page.wait_for_function("() => document.querySelector('#job-status')?.textContent.startsWith('queued')")
    status, job = server.api("GET", f"/jobs/{job_id}")
    assert status == 200 and job["state"] == "queued"
    assert page.locator("button.job-retry").count() == 0 and page.locator("button.job-cancel").count() == 1

    page.click("button.job-cancel")
    page.wait_for_function("() => document.querySelector('#job-status')?.textContent.startsWith('cancelled')")
    assert server.api("GET", f"/jobs/{job_id}")[1]["state"] == "cancelled"

    viewer = page.context.browser.new_page()  # a context of its own: no key of the technician's
    try:
        sign_in_with_key(viewer, server, keys["viewer"], "/jobs?state=cancelled")
        viewer.locator("#job-table tbody tr", has_text=f"#{job_id}").wait_for()
        assert viewer.locator("button.job-retry").count() == 0  # jobs:run is the technician's
    finally:
        viewer.context.close()


def test_jobs_page_lists_or_says_unavailable(page, server: Server, keys):
    sign_in_with_key(page, server, keys["technician"], "/jobs")
    page.wait_for_selector("#job-list .notice, #job-table")
    text = page.inner_text("#job-list")
    if server.has_route("get", "/jobs"):
        assert "No job yet" in text or page.locator("#job-table").count() == 1
    else:
        assert "not available on this server" in text


def test_api_docs_render_without_internet(page, server: Server):
    """/docs on a lab PC without internet: Swagger UI comes from the build (web/scripts/docs-assets.mjs)."""
    outside = []

    def only_this_server(route):
        if route.request.url.startswith(server.url):
            route.continue_()
        else:
            outside.append(route.request.url)
            route.abort()

    page.route("**/*", only_this_server)
    page.goto(f"{server.url}/docs")
    page.wait_for_selector(".opblock", timeout=30_000)
    assert page.locator(".opblock").count() > 20
    assert "paintlab" in page.inner_text(".info")
    assert outside == []


@pytest.fixture(scope="module")
def previewed(server: Server, catalogue, pearl_fit, make_bundle, tmp_path_factory) -> dict:
    """A material whose pipeline ran to the end: the pearl's fit stored as a version, then its difference BTF
    (carpaint.difference, as the pipeline's difference stage makes it) compressed and the fit previewed by the
    pipeline's own stages in a real worker (pipeline.compress, pipeline.preview)."""
    material_id = catalogue["Preview sphere"]
    status, model = server.api("POST", f"/materials/{material_id}/models", pearl_fit.model_body)
    assert status == 201, model
    root = tmp_path_factory.mktemp("previewed")
    (root / "fit.json").write_text(json.dumps(pearl_fit.fit_json))
    difference_bundle(make_bundle("green-blue-pearl", resolution=24), FitResult.from_json(pearl_fit.fit_json).f_hom,
                      root / "difference")
    compress_and_preview(server, material_id, model["id"], root / "fit.json", root / "difference")
    status, artifacts = server.api("GET", f"/materials/{material_id}/artifacts")
    assert status == 200, artifacts
    return {"id": material_id, "artifacts": artifacts["items"]}


def test_material_page_shows_the_previews_and_the_compressed_flake_btf(page, server: Server, keys, previewed):
    renders = {a["metadata"]["environment"]: a for a in previewed["artifacts"] if a["kind"] == "render"}
    compressed = next(a for a in previewed["artifacts"] if a["kind"] == "compressed-btf")
    assert set(renders) == {"sunny", "overcast"} and all(a["metadata"]["flakes"] for a in renders.values())
    sign_in_with_key(page, server, keys["viewer"], f"/materials/{previewed['id']}")
    page.wait_for_selector("#previews")
    # both images fetched with the key and decoded
    page.wait_for_function("""() => {
        const images = [...document.querySelectorAll('#previews img')];
        return images.length === 2 && images.every((i) => i.complete && i.naturalWidth > 0);
    }""")
    sizes = page.eval_on_selector_all("#previews img", "images => images.map((i) => [i.dataset.environment, "
                                                       "i.naturalWidth, i.naturalHeight])")
    assert sorted(sizes) == [["overcast", 128, 128], ["sunny", 128, 128]]
    assert "with flakes" in page.inner_text("#previews")
    row = page.inner_text("#compressed-table tbody tr")
    assert compressed["filename"] in row and "RMS error at most 5.0% of the BTF's" in row
    assert f"{100 * compressed['metadata']['relative_rms']:.2f}% relative RMS" in row
    # downloadable through the artifact route, with the credential
    with page.expect_download() as download:
        page.click("#compressed-table button")
    assert download.value.suggested_filename == compressed["filename"]
    assert Path(download.value.path()).stat().st_size == compressed["size_bytes"]
