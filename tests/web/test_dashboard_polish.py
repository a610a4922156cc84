"""The polish a daily tool needs: the event log in sentences with their time, filterable; sizes in binary units;
backticks of messages shown as code; page titles that name the page; a visible focus on every control.

The measurement's events, a failed job and a material's artifacts are written to the server's database as the rig
monitor, the workers and the pipeline leave them, so nothing runs: seconds.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from browser_harness import ROOT, Server, console_errors
from test_dashboard import sign_in_with_key

pytestmark = pytest.mark.timeout(120)

STEP, FAULTED = "00000-loop0-fq2-iso50-l000", "00001-loop0-fq2-iso50-l001"
JOB_ERROR = "the database is behind the server: run `paintlab db upgrade` first"

RECORDS = """
import datetime as dt, json, sys
from store.db import make_engine, session_factory
from store.events import publish
from store.models import Artifact, Job, Measurement
from store.settings import get_settings
material, step, faulted, job_error = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
now = dt.datetime.now(dt.UTC)
engine = make_engine(get_settings().database_url)
with session_factory(engine)() as session:
    m = Measurement(material_id=material, plan={"name": "measurement"}, state="aborted", progress=0.5,
                    error="aborted by the operator", started_at=now, finished_at=now)
    session.add(m)
    session.flush()
    job = Job(key=f"fit-{m.id}", kind="pipeline.fit", state="failed", progress=0.4, attempts=1, max_attempts=1,
              measurement_id=m.id, material_id=material, error=job_error, finished_at=now)
    session.add(job)
    session.flush()
    channel = f"measurement:{m.id}"
    for event in ({"measurement_id": m.id, "state": "capturing", "stage": "capture", "progress": 0.0, "error": None},
                  {"event": "state", "state": "running", "done": 0, "total": 2},
                  {"event": "progress", "step": 0, "key": step, "loop": 0, "light": 0, "frames": 4, "done": 1,
                   "total": 2},
                  {"event": "fault", "step": 1, "key": faulted, "problem": "frame 2 is black"},
                  {"event": "state", "state": "aborted", "message": "aborted by the operator"}):
        publish(session, channel, "measurement", {**event, "measurement_id": m.id})
    publish(session, channel, "job", {"job_id": job.id, "kind": "pipeline.fit", "state": "failed", "progress": 0.4,
                                      "message": job_error, "measurement_id": m.id})
    for name, size in (("bundle.tar", 22190 * 1024), ("FIT.json", 1536)):
        session.add(Artifact(material_id=material, kind="bundle" if name.endswith(".tar") else "fit-json",
                             sha256="0" * 64, size_bytes=size, media_type="application/octet-stream",
                             filename=name))
    session.commit()
    print(json.dumps({"measurement": m.id, "job": job.id}))
engine.dispose()
"""


@pytest.fixture(scope="module")
def technician(server: Server) -> str:
    return server.key("polly", "technician")


@pytest.fixture(scope="module")
def records(server: Server) -> dict[str, int]:
    status, body = server.api("POST", "/materials", {"name": "Polished panel"})
    assert status == 201, body
    done = subprocess.run([sys.executable, "-c", RECORDS, str(body["id"]), STEP, FAULTED, JOB_ERROR],
                          env=server.env, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    return {"material": body["id"], **json.loads(done.stdout)}


@pytest.fixture
def console(page) -> list[str]:
    return console_errors(page)


def visible_lines(page) -> list[str]:
    return page.locator("#measurement-log li:not([hidden])").all_inner_texts()


def test_the_event_log_reads_as_sentences_with_times_and_filters(page, server: Server, technician, records, console):
    sign_in_with_key(page, server, technician, f"/measurements/{records['measurement']}")
    page.wait_for_function("() => document.querySelectorAll('#measurement-log li').length === 6")
    lines = visible_lines(page)
    assert not [line for line in lines if "{" in line or '"' in line], lines  # no raw JSON
    stamps = page.locator("#measurement-log li time")
    assert stamps.count() == 6 and all(stamps.nth(i).inner_text() for i in range(6))
    assert all(stamps.nth(i).get_attribute("datetime").startswith("20") for i in range(6))
    expected = [f"Job #{records['job']} (pipeline.fit) failed: the database is behind the server: run paintlab db "
                "upgrade first.",
                "The rig aborted the capture: aborted by the operator.",
                f"Fault at step {FAULTED}: frame 2 is black.",
                f"Step {STEP} (loop 0, light 0) captured: 4 frames; 1 of 2 steps done.",
                "The rig is capturing.",
                "The measurement is capturing (stage capture)."]
    for line, sentence in zip(lines, expected, strict=True):
        assert line.endswith(sentence), (line, sentence)  # newest first, each after its time
    assert page.locator("#measurement-log li code", has_text="paintlab db upgrade").count() == 1

    page.select_option("#log-kind", "fault")
    assert [line.endswith("frame 2 is black.") for line in visible_lines(page)] == [True]
    page.select_option("#log-kind", "")
    page.fill("#log-search", "captured")
    assert len(visible_lines(page)) == 1 and "4 frames" in visible_lines(page)[0]
    page.fill("#log-search", "no such words")
    assert visible_lines(page) == []
    assert page.title() == f"Measurement #{records['measurement']} - paintlab"
    assert not console, console


def test_sizes_and_messages_read_well(page, server: Server, technician, records, console):
    sign_in_with_key(page, server, technician, f"/materials/{records['material']}")
    page.wait_for_selector("#artifact-table")
    sizes = {row.locator("td").nth(1).inner_text(): row.locator("td").nth(3).inner_text()
             for row in page.locator("#artifact-table tbody tr").all()}
    assert sizes == {"bundle.tar": "21.7 MiB", "FIT.json": "1.50 KiB"}
    assert page.title() == "Material Polished panel - paintlab"

    page.goto(f"{server.url}/jobs/{records['job']}")
    page.wait_for_selector("#job-status")
    error = page.locator(".notice.error", has_text="database is behind")
    assert "`" not in error.inner_text() and error.locator("code").inner_text() == "paintlab db upgrade"
    assert page.title() == f"Job #{records['job']}: pipeline.fit - paintlab"
    page.goto(f"{server.url}/jobs?state=failed")
    row = page.locator("#job-table tbody tr", has_text=f"#{records['job']}")
    assert "`" not in row.inner_text() and row.locator("code").count() == 1
    assert not console, console


def test_page_titles_name_the_page(page, server: Server, technician, records, console):
    page.goto(f"{server.url}/login")
    page.wait_for_selector("#key-form")
    assert page.title() == "Sign in - paintlab"
    sign_in_with_key(page, server, technician, "/rigs")
    pages = (("/rigs", "Rigs"), ("/jobs", "Jobs"), ("/materials", "Materials"), ("/nowhere", "No such page"))
    for path, title in pages:
        page.goto(f"{server.url}{path}")
        page.wait_for_selector("main h1")
        page.wait_for_function("(t) => document.title === t", arg=f"{title} - paintlab")
    page.click("header a[href='/jobs']")  # a move within the application renames the tab too
    page.wait_for_function("() => document.title === 'Jobs - paintlab'")
    assert not console, console


def test_every_control_shows_its_focus(page, server: Server, technician, records, console):
    sign_in_with_key(page, server, technician, f"/measurements/{records['measurement']}")
    page.reload()  # Tab from the top of the document (the sign-in left its starting point in the page)
    page.wait_for_selector("#log-search")
    seen = set()
    for _ in range(40):  # Tab through the page: the bar's links, the page's links and controls
        page.keyboard.press("Tab")
        focused = page.evaluate("""() => {
            const el = document.activeElement;
            if (!el || el === document.body) return null;
            const style = getComputedStyle(el);
            return {tag: el.tagName.toLowerCase(), id: el.id, outline: style.outlineStyle, width: style.outlineWidth};
        }""")
        if focused is None:
            break
        assert focused["outline"] != "none" and focused["width"] == "3px", focused
        seen.add(focused["tag"])
    assert {"a", "button", "select", "input"} <= seen, seen  # the bar's links and Sign out; the log's filter
    assert not console, console


def test_the_keyboard_steps_through_the_job_filter(page, server: Server, technician, records, console):
    """Arrow keys change a select at each press: the list is filtered in place, and the select keeps the focus."""
    sign_in_with_key(page, server, technician, "/jobs")
    page.wait_for_selector("#job-table")
    page.focus("#job-state")
    page.keyboard.press("ArrowDown")
    page.keyboard.press("ArrowDown")
    page.wait_for_url(f"{server.url}/jobs?state=running")
    assert page.evaluate("() => document.activeElement?.id") == "job-state"
    page.wait_for_selector("#job-list .notice")  # no job runs
    assert page.inner_text("#job-list") == "No running job."
    page.keyboard.press("ArrowUp")
    page.wait_for_url(f"{server.url}/jobs?state=failed")
    page.locator("#job-table tbody tr", has_text=f"#{records['job']}").wait_for()
    assert page.evaluate("() => document.activeElement?.id") == "job-state"
    page.go_back()  # the filter replaced the address: back leaves the jobs page
    page.wait_for_function("() => location.pathname !== '/jobs'")
    assert not console, console
