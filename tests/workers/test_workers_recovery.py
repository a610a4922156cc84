"""A worker killed with SIGKILL mid-job: the job completes on another worker, in its one row.

Real processes on both backends: ``paintlab worker`` supervisors with the embedded
backend, and with RQ on the real Redis. The killed worker is the one the row names.
"""

from __future__ import annotations

import os
import signal

from sqlalchemy import func, select

from store.models import Event, Job
from workers import queue


def _running_on(sessions, job_id):
    with sessions() as session:
        job = session.get(Job, job_id)
        return job if job.state == "running" and job.progress >= 0.2 else None


def _killed_and_recovered(sessions, start_worker, wait_for, *, kill_group: bool):
    payload = {"seconds": 4.0, "steps": 20, "test": "kill"}
    with sessions() as session:
        job = queue.submit(session, "diag.sleep", payload)
    first = start_worker(1)
    running = wait_for(lambda: _running_on(sessions, job.id), 60, "the job to run and report progress")
    victim_pid = int(running.worker.rsplit(":", 1)[1])
    second = start_worker(1)
    if kill_group:  # the whole worker: supervisor and worker processes (as if the machine died)...
        os.killpg(first.pid, signal.SIGKILL)
    # ... and the process the row names: the embedded worker, or RQ's work horse (RQ puts it in a process
    # group of its own). Alone (kill_group False), the embedded worker's supervisor lives on.
    try:
        os.kill(victim_pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    first_progress = running.progress
    done = wait_for(lambda: _ended(sessions, job.id), 90, "the job to complete on another worker")
    assert done.state == "succeeded", done.error
    assert done.attempts == 2, done.log
    assert done.result["attempt"] == 2 and done.worker != running.worker
    assert f"requeued: worker {running.worker} silent since" in done.log
    with sessions() as session:
        assert session.scalar(select(func.count(Job.id)).where(Job.key == queue.job_key("diag.sleep", payload))) == 1
        assert session.scalar(select(func.count(Job.id))) == 1
        ends = [e for e in session.scalars(select(Event).where(Event.channel == "jobs"))
                if e.data["job_id"] == job.id and e.data["state"] == "succeeded"]
        assert len(ends) == 1
    assert first_progress < 1.0
    return second


def _ended(sessions, job_id):
    with sessions() as session:
        job = session.get(Job, job_id)
        return job if job.state in queue.FINAL_STATES else None


def test_embedded_worker_killed_mid_job(sessions, start_worker, wait_for):
    _killed_and_recovered(sessions, start_worker, wait_for, kill_group=False)


def test_embedded_whole_worker_killed_mid_job(sessions, start_worker, wait_for):
    _killed_and_recovered(sessions, start_worker, wait_for, kill_group=True)


def test_rq_worker_killed_mid_job(rq_env, sessions, start_worker, wait_for):
    second = _killed_and_recovered(sessions, start_worker, wait_for, kill_group=True)
    assert second.poll() is None  # the surviving RQ worker is still serving


def test_rq_runs_and_times_out_jobs(rq_env, sessions, start_worker, wait_for):
    with sessions() as session:
        ok = queue.submit(session, "diag.sleep", {"seconds": 0.2, "steps": 2})
        slow = queue.submit(session, "diag.sleep", {"seconds": 30, "steps": 30}, timeout_s=1)
        bad = queue.submit(session, "diag.fail", {"message": "no standards in view"})
    start_worker(2)
    for job in (ok, slow, bad):
        wait_for(lambda job=job: _ended(sessions, job.id), 60, f"job {job.id} to end")
    with sessions() as session:
        assert session.get(Job, ok.id).state == "succeeded"
        assert session.get(Job, ok.id).worker.startswith("rq:")
        assert session.get(Job, slow.id).error == "timed out after 1 s (the job's limit)"
        assert session.get(Job, bad.id).error == "RuntimeError: no standards in view"
