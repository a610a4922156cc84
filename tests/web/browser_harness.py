"""The browser tests' harness: a real ``paintlab serve`` on a free port, Chromium's launch, real fitted models.

The server is the production command in a process of its own, on a temporary data
directory migrated with ``paintlab db upgrade``, serving the dashboard's real build
(``web/dist``, made by ``scripts/setup.sh``). Users and keys come from the CLI
(``paintlab user create``, ``paintlab apikey create``). Playwright never downloads a
browser: it launches ``/usr/bin/chromium`` (``PAINTLAB_TEST_CHROMIUM`` overrides).

Without a build or without Chromium the tests skip, except under CI (``CI`` set), where
they fail: CI's set-up makes both. The fixtures are in ``conftest.py``; this module has a
name of its own so that tests import it unambiguously.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest

from paintlab.net import free_port

ROOT = Path(__file__).resolve().parents[2]
DIST = ROOT / "web" / "dist"
CHROMIUM = Path(os.environ.get("PAINTLAB_TEST_CHROMIUM", "/usr/bin/chromium"))
# WebGL2 (the colour editor's live preview) through SwiftShader, Chromium's CPU renderer: named, since Chromium
# is retiring its silent fallback to it.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
PASSWORD = "correct horse battery"
STARTUP_S = 30


def missing(what: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"{what} (CI's set-up, scripts/setup.sh, should have made it)")
    pytest.skip(what)


EXPECTED_CONSOLE = re.compile(r"/api/v1/(me|rigs/\d+/status)$")


def console_errors(page) -> list[str]:
    """Collect the page's console errors (each with its URL), but for two answers the dashboard expects and
    shows: who is signed in before anyone is (401 from /me), and the status of a rig daemon that is not there
    (503/504, shown as "unreachable")."""
    errors: list[str] = []
    page.on("console", lambda m: errors.append(f"{m.text} ({m.location.get('url')})")
            if m.type == "error" and not EXPECTED_CONSOLE.search(m.location.get("url") or "") else None)
    return errors


def paintlab(*args: str, env: dict[str, str], stdin: str | None = None) -> subprocess.CompletedProcess:
    """Run a ``paintlab`` command; fails the test with its output if it fails."""
    done = subprocess.run([sys.executable, "-m", "paintlab.cli", *args], env=env, input=stdin, capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    if done.returncode != 0:
        pytest.fail(f"paintlab {' '.join(args)} failed ({done.returncode}): {done.stderr.strip() or done.stdout}")
    return done


@dataclass
class Server:
    """A running ``paintlab serve``: its URL, environment, and an admin API key for setting up test data."""

    url: str
    env: dict[str, str]
    admin_key: str
    process: subprocess.Popen

    def api(self, method: str, path: str, body: object | None = None, *, key: str | None = None) -> tuple[int, dict]:
        """One API call as the admin (or ``key``): (status, JSON body)."""
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(f"{self.url}/api/v1{path}", data=data, method=method,
                                         headers={"X-API-Key": key or self.admin_key,
                                                  "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(request, timeout=30) as response:
                raw = response.read()
                return response.status, json.loads(raw) if raw else {}
        except urllib.error.HTTPError as error:
            return error.code, json.loads(error.read() or b"{}")

    def has_route(self, method: str, path: str) -> bool:
        """Whether this server has the route (its OpenAPI lists it): endpoints others write may not be there yet."""
        with urllib.request.urlopen(f"{self.url}/openapi.json", timeout=10) as response:
            paths = json.loads(response.read())["paths"]
        return method.lower() in paths.get(f"/api/v1{path}", {})

    def key(self, name: str, role: str) -> str:
        """A new API key of a new (or existing) user of that role."""
        return paintlab("apikey", "create", "--name", name, "--role", role, env=self.env).stdout.strip()

    def user(self, name: str, role: str, password: str = PASSWORD) -> bool:
        """A user who logs in with a password; False where this server has no ``paintlab user create`` yet."""
        probe = subprocess.run([sys.executable, "-m", "paintlab.cli", "user", "create", "--help"], env=self.env,
                               capture_output=True, text=True, timeout=60, cwd=ROOT)
        if probe.returncode != 0:
            return False
        paintlab("user", "create", name, "--role", role, "--password-stdin", env=self.env, stdin=password + "\n")
        return True


def _wait_healthy(url: str, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + STARTUP_S
    while time.monotonic() < deadline:
        if process.poll() is not None:
            out = process.stdout.read() if process.stdout and not process.stdout.closed else ""
            pytest.fail(f"paintlab serve exited with status {process.returncode}: {out[-2000:]}")
        try:
            with urllib.request.urlopen(f"{url}/api/v1/health", timeout=2) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.2)
    pytest.fail(f"paintlab serve did not answer {url}/api/v1/health within {STARTUP_S} s")


def start_server(data_dir: Path, **extra_env: str) -> Server:
    if not (DIST / "index.html").is_file():
        missing(f"the dashboard is not built ({DIST}/index.html missing): run `bash scripts/setup.sh`, or "
                 f"`cd web && npm ci && npm run build`")
    port = free_port()
    env = {**os.environ, "PAINTLAB_DATA_DIR": str(data_dir), "PAINTLAB_ENVIRONMENT": "development",
           "PAINTLAB_WEB_DIST": str(DIST), **extra_env}
    for name in ("PAINTLAB_DATABASE_URL", "PAINTLAB_BLOB_DIR"):
        env.pop(name, None)  # everything embedded under the temporary data directory
    paintlab("db", "upgrade", env=env)
    admin_key = paintlab("apikey", "create", "--name", "test-admin", "--role", "admin", env=env).stdout.strip()
    process = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "serve", "--host", "127.0.0.1", "--port",
                                str(port)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               cwd=ROOT)
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_healthy(url, process)
    except BaseException:
        process.kill()
        process.wait(timeout=10)
        raise
    return Server(url, env, admin_key, process)


def stop_server(server: Server) -> None:
    server.process.terminate()
    try:
        server.process.wait(timeout=15)
    except subprocess.TimeoutExpired:
        server.process.kill()
        server.process.wait(timeout=5)
    if server.process.stdout:
        server.process.stdout.close()


# Fitted models, from real fits of rendered bundles (tests/conftest.py make_bundle), as the pipeline stores them.

DIAGNOSTIC_SAMPLES = {"S_d": 1500, "S_s": 500}  # at most this many of each set go into the diagnostics


def diagnostic_samples(samples, result, *, seed: int = 0) -> dict[str, list]:
    """``diagnostics["samples"]`` as the dashboard plots it: a subsample of S_d and S_s with the model beside each.

    For each sample: theta_h and theta_d (radians, carpaint.frame.half_diff), its intensity
    (R + G + B) / 3 and the fitted f_CT there (both 1/sr), and its set.
    """
    import numpy as np

    from carpaint.frame import half_diff

    rng = np.random.default_rng(seed)
    out: dict[str, list] = {"theta_h_rad": [], "theta_d_rad": [], "intensity": [], "model": [], "set": []}
    for name, sample_set in (("S_d", samples.diffuse), ("S_s", samples.gloss)):
        keep = rng.permutation(sample_set.size)[:DIAGNOSTIC_SAMPLES[name]]
        wi, wo = sample_set.wi[keep], sample_set.wo[keep]
        theta_h, theta_d = half_diff(wi, wo)
        values = [theta_h, theta_d, sample_set.rgb[keep].mean(axis=-1), result.brdf(wi, wo)]
        ok = np.all([np.isfinite(v) for v in values], axis=0)
        for field, value in zip(("theta_h_rad", "theta_d_rad", "intensity", "model"), values, strict=True):
            out[field].extend(float(v) for v in value[ok])
        out["set"].extend([name] * int(ok.sum()))
    return out


@dataclass(frozen=True)
class Fitted:
    """A real fit of a rendered bundle: ``paintlab fit``'s JSON, the model body the API takes, and the fit."""

    preset: str
    fit_json: dict
    model_body: dict
    success: bool


def fitted(make_bundle, preset: str, *, options=None, **bundle_args) -> Fitted:
    return fit_bundle(make_bundle(preset, **bundle_args), preset, options=options)


def fit_bundle(bundle, preset: str, *, options=None) -> Fitted:
    """Fit ``bundle`` with ``options`` (a ``FitOptions``; the defaults without) as the pipeline's fit stage does."""
    import hashlib

    from carpaint import extract
    from carpaint.fit import FitOptions, fit_samples

    samples = extract.extract(bundle)
    result = fit_samples(samples, options or FitOptions())
    fit_json = json.loads(json.dumps(result.to_json()))  # what `paintlab fit` writes
    diagnostics = {key: fit_json[key] for key in ("success", "status", "message", "lobe_errors", "colour_errors",
                                                  "residuals", "sample_counts", "warnings")}
    if result.success:
        diagnostics["samples"] = diagnostic_samples(samples, result)
    manifest = Path(bundle.root) / "manifest.json"
    body = {"parameters": fit_json, "diagnostics": diagnostics, "pipeline_version": "0.1.0",
            "provenance": {"inputs": [{"role": "bundle", "sha256": hashlib.sha256(manifest.read_bytes()).hexdigest()}],
                           "options": {"method": result.method}, "producer": "paintlab fit (tests/web)"}}
    return Fitted(preset, fit_json, body, result.success)


SUBMIT_FAILING_JOB = """
import sys
from store.db import make_engine, session_factory
from store.settings import get_settings
from workers import queue
engine = make_engine(get_settings().database_url)
with session_factory(engine)() as session:
    job = queue.submit(session, "diag.fail", {"message": sys.argv[1]}, max_attempts=1)
    print(job.id)
engine.dispose()
"""


def failing_job(server: Server, message: str) -> tuple[int, subprocess.Popen]:
    """Queue a ``diag.fail`` job (workers/diagnostic.py) and start ``paintlab worker --burst`` to run it.

    Returns the job's id and the worker process: once it exits, the job has failed with ``message``.
    """
    done = subprocess.run([sys.executable, "-c", SUBMIT_FAILING_JOB, message], env=server.env, capture_output=True,
                          text=True, timeout=60, cwd=ROOT)
    if done.returncode != 0:
        pytest.fail(f"queueing a diag.fail job failed: {done.stderr.strip()[-2000:]}")
    worker = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "worker", "--burst"], env=server.env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    return int(done.stdout.strip()), worker


SUBMIT_COMPRESSION = """
import sys
from store.db import make_engine, session_factory
from store.settings import get_settings
from workers import queue
from workers.files import blob_store, put_directory, put_file
from workers.queue.measurements import PIPELINE_VERSION
material_id, model_id, fit_path, difference_dir = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3], sys.argv[4]
blobs = blob_store()
payload = {"material_id": material_id, "measurement_id": None, "fitted_model_id": model_id,
           "fit_sha256": put_file(blobs, fit_path).sha256,
           "difference_sha256": put_directory(blobs, difference_dir).sha256, "pipeline": PIPELINE_VERSION}
engine = make_engine(get_settings().database_url)
with session_factory(engine)() as session:
    print(queue.submit(session, "pipeline.compress", payload, material_id=material_id).id)
engine.dispose()
"""


def compress_and_preview(server: Server, material_id: int, model_id: int, fit_path: Path, difference_dir: Path
                         ) -> None:
    """Run the pipeline's stages after the record on a stored model: ``pipeline.compress`` of the
    difference BTF bundle at ``difference_dir`` (as ``pipeline.record``'s hook submits it), then its
    preview, by ``paintlab worker --burst`` on the server's database and blob store."""
    done = subprocess.run([sys.executable, "-c", SUBMIT_COMPRESSION, str(material_id), str(model_id), str(fit_path),
                           str(difference_dir)], env=server.env, capture_output=True, text=True, timeout=120,
                          cwd=ROOT)
    if done.returncode != 0:
        pytest.fail(f"queueing a pipeline.compress job failed: {done.stderr.strip()[-2000:]}")
    worker = subprocess.run([sys.executable, "-m", "paintlab.cli", "worker", "--burst"], env=server.env,
                            capture_output=True, text=True, timeout=300, cwd=ROOT)
    if worker.returncode != 0:
        pytest.fail(f"paintlab worker --burst failed: {(worker.stdout + worker.stderr)[-2000:]}")


@dataclass
class Demo:
    """A running ``paintlab demo --no-measurement``: the lab on loopback with a calibrated simulated dome."""

    url: str
    password: str
    process: subprocess.Popen
    data_dir: Path
    lines: list[str]

    def follow(self) -> None:
        """Keep reading what the demo prints (a full pipe would stall it); ``lines`` has it all."""
        def read() -> None:
            for line in self.process.stdout:
                self.lines.append(line)

        threading.Thread(target=read, name="demo-output", daemon=True).start()

    def output(self) -> str:
        return "".join(self.lines)[-4000:]

    def stop(self) -> None:
        self.process.send_signal(signal.SIGINT)
        try:
            self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=10)


def start_demo(data_dir: Path, *, cameras: int = 40, workers: int = 2) -> Demo:
    """``paintlab demo --no-measurement`` on a free port; returns once it has printed its login."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PAINTLAB_")}
    process = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "demo", "--no-measurement", "--port", str(port),
                                "--data-dir", str(data_dir), "--cameras", str(cameras), "--workers", str(workers)],
                               env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    deadline = time.monotonic() + STARTUP_S
    seen = []
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        seen.append(line)
        found = re.search(r"log in as '([^']+)' with password '([^']+)'", line)
        if found:
            demo = Demo(f"http://127.0.0.1:{port}", found.group(2), process, data_dir, seen)
            demo.follow()
            try:
                _wait_healthy(demo.url, process)  # the login is printed just before the server starts
            except BaseException:
                demo.stop()
                raise
            return demo
        if not line and process.poll() is not None:
            break
    process.kill()
    process.wait(timeout=10)
    pytest.fail(f"paintlab demo did not print its login within {STARTUP_S} s: {''.join(seen)[-3000:]}")
