"""Stopping, cancelling and giving up: SIGTERM puts the running job back, cancel stops a running
job, a job whose worker dies on every attempt fails saying so; and the command's clear errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from sqlalchemy import select

from store.models import Job
from workers import queue


def _job(sessions, job_id) -> Job:
    with sessions() as session:
        return session.get(Job, job_id)


def test_sigterm_puts_the_running_job_back_and_another_worker_finishes_it(sessions, start_worker, wait_for):
    with sessions() as session:
        job = queue.submit(session, "diag.sleep", {"seconds": 3.0, "steps": 30, "test": "sigterm"})
    worker = start_worker(1)
    wait_for(lambda: _job(sessions, job.id).progress >= 0.1, 60, "the job to make progress")
    began = time.monotonic()
    os.killpg(worker.pid, signal.SIGTERM)
    out, _ = worker.communicate(timeout=20)
    assert worker.returncode == 0, out
    assert time.monotonic() - began < 10  # it did not wait for the job to finish
    row = _job(sessions, job.id)
    assert (row.state, row.attempts, row.worker) == ("queued", 0, None)
    assert "the worker stopped; the job goes back to the queue" in row.log
    start_worker(1, burst=True).communicate(timeout=60)
    row = _job(sessions, job.id)
    assert (row.state, row.attempts) == ("succeeded", 1)


def test_cancel_stops_a_running_job(sessions, start_worker, wait_for):
    with sessions() as session:
        job = queue.submit(session, "diag.sleep", {"seconds": 30.0, "steps": 300, "test": "cancel"})
    start_worker(1)
    wait_for(lambda: _job(sessions, job.id).state == "running", 60, "the job to start")
    with sessions() as session:
        queue.cancel(session, job.id)
    time.sleep(1.5)  # several progress reports later
    row = _job(sessions, job.id)
    assert row.state == "cancelled" and row.error == "cancelled on request" and row.progress < 0.2
    with sessions() as session:
        follow = queue.submit(session, "diag.sleep", {"seconds": 0.1, "steps": 1, "test": "after cancel"})
    wait_for(lambda: _job(sessions, follow.id).state == "succeeded", 30, "the worker to take the next job")


def test_a_job_whose_worker_dies_on_every_attempt_fails_saying_so(sessions, start_worker, wait_for):
    with sessions() as session:
        job = queue.submit(session, "diag.sleep", {"seconds": 30.0, "steps": 300, "test": "doomed"}, max_attempts=1)
    worker = start_worker(1)
    running = wait_for(lambda: (j := _job(sessions, job.id)).state == "running" and j, 60, "the job to start")
    os.killpg(worker.pid, signal.SIGKILL)
    start_worker(1)  # its reaper finds the silent job
    row = wait_for(lambda: (j := _job(sessions, job.id)).state == "failed" and j, 30, "the job to fail")
    assert row.error.startswith(f"lost its worker on all 1 attempts (last: worker {running.worker} silent since")
    with sessions() as session:
        assert len(session.scalars(select(Job)).all()) == 1


def test_the_worker_command_explains_what_is_wrong(env, tmp_path):
    paintlab = str(Path(sys.executable).with_name("paintlab"))

    def run(*args, **extra):
        return subprocess.run([paintlab, "worker", *args], env={**os.environ, **env, **extra}, capture_output=True,
                              text=True, timeout=60)

    result = run(PAINTLAB_DATABASE_URL=f"sqlite:///{tmp_path / 'none.db'}")
    assert result.returncode == 2
    assert "there is no database at" in result.stderr and "paintlab db upgrade" in result.stderr
    result = run(PAINTLAB_REDIS_URL="redis://127.0.0.1:1/0")
    assert result.returncode == 2 and "cannot reach Redis at PAINTLAB_REDIS_URL" in result.stderr
    assert "Traceback" not in result.stderr
    result = run("--processes", "0")
    assert result.returncode == 2 and "--processes must be at least 1" in result.stderr
