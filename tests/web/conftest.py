"""Fixtures of the browser tests: the server, Chromium, a fresh page per test, real fits (``browser_harness``)."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from browser_harness import (
    CHROMIUM,
    CHROMIUM_ARGS,
    Fitted,
    Server,
    fit_bundle,
    fitted,
    missing,
    start_server,
    stop_server,
)

from carpaint.fit import FitOptions


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[Server]:
    running = start_server(tmp_path_factory.mktemp("paintlab-data"), PAINTLAB_RIG_MONITOR="true")
    yield running
    stop_server(running)


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    """Chromium for one test file. Module-scoped, not session-scoped: Playwright's sync API keeps
    an asyncio loop marked running in this thread until it stops, and a later file's
    ``asyncio.run`` (the rig's tests) would then fail in the same process."""
    if not CHROMIUM.is_file():
        missing(f"no Chromium at {CHROMIUM}: scripts/setup.sh installs Debian's chromium (as root)")
    os.environ.setdefault("PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD", "1")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is a test dependency: pip install -e "
                                                                 "'.[test]'")
    playwright = sync_api.sync_playwright().start()
    chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
    yield chromium
    chromium.close()
    playwright.stop()


@pytest.fixture
def page(browser) -> Iterator[object]:
    """A fresh browser context per test (no cookies, no sessionStorage); page errors and CSP violations fail it."""
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    context.set_default_timeout(15_000)
    tab = context.new_page()
    errors: list[str] = []
    tab.on("pageerror", lambda error: errors.append(str(error)))
    # The server's Content-Security-Policy (server/limits.py): anything of the dashboard it blocks fails the test.
    tab.on("console", lambda message: errors.append(message.text)
           if message.type == "error" and "Content Security Policy" in message.text else None)
    yield tab
    context.close()
    if errors:
        pytest.fail(f"the page threw: {errors}")


@pytest.fixture(scope="session")
def pearl_fit(make_bundle) -> Fitted:
    """A successful fit: green-blue-pearl, 40 cameras, 24 x 24 (K = 2, a half-diff colour table)."""
    return fitted(make_bundle, "green-blue-pearl", resolution=24)


@pytest.fixture(scope="session")
def one_lobe_pearl(make_bundle) -> Fitted:
    """The pearl re-fitted with a single lobe (FitOptions(lobes=1)): a second version that differs from the first."""
    return fitted(make_bundle, "green-blue-pearl", resolution=24, options=FitOptions(lobes=1))


@pytest.fixture(scope="session")
def silver_fit(make_bundle) -> Fitted:
    """A silver metallic (its colour-table points lie close together)."""
    return fitted(make_bundle, "silver-metallic", resolution=24)


@pytest.fixture(scope="session")
def failed_fit(tmp_path_factory) -> Fitted:
    """A failed fit: a bundle of pure noise, which no paint explains ("noise"). (A sparse dome
    fits since issue 11: its gloss lobe then comes from edge highlights or near-specular samples.)"""
    import numpy as np

    from carpaint import bundle as bundle_io
    from carpaint import synth

    dome = synth.dome(20)
    rng = np.random.default_rng(3)
    writer = bundle_io.BundleWriter(tmp_path_factory.mktemp("noise"), size_m=synth.SAMPLE_SIZE_M, resolution=(24, 24),
                                    camera_ids=dome.camera_ids, cameras_m=dome.cameras_m,
                                    light_ids=dome.light_ids, lights_m=dome.lights_m)
    for camera in dome.camera_ids:
        for light in dome.light_ids:
            writer.add(camera, light, rng.random((24, 24, 3)))
    return fit_bundle(bundle_io.open_bundle(writer.close()), "green-blue-pearl")
