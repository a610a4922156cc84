"""The job interface on SQLite and PostgreSQL: idempotent and race-free submit, retry, cancel,
and real embedded worker processes running jobs, failing them and timing them out."""

from __future__ import annotations

import threading

import pytest
from sqlalchemy import func, select

from store.models import Event, Job
from workers import queue


def test_same_inputs_give_the_same_row(sessions):
    with sessions() as session:
        first = queue.submit(session, "diag.sleep", {"seconds": 0.1, "tag": "a"})
        again = queue.submit(session, "diag.sleep", {"tag": "a", "seconds": 0.1})  # key order does not matter
        other = queue.submit(session, "diag.sleep", {"seconds": 0.2, "tag": "a"})
        assert again.id == first.id and other.id != first.id
        assert first.key == queue.job_key("diag.sleep", {"seconds": 0.1, "tag": "a"})
        assert first.state == "queued" and first.timeout_s == 600 and first.max_attempts == 3
        assert session.scalar(select(func.count(Job.id))) == 2
        events = session.scalars(select(Event).where(Event.channel == "jobs").order_by(Event.id)).all()
        assert [e.data["job_id"] for e in events] == [first.id, other.id]  # queued once each, not per submit


def test_concurrent_submits_make_one_row(sessions):
    ids, errors = [], []
    barrier = threading.Barrier(8)

    def submit():
        try:
            with sessions() as session:
                barrier.wait()
                ids.append(queue.submit(session, "diag.sleep", {"seconds": 1, "race": True}).id)
        except Exception as error:  # reported below, with the others
            errors.append(error)

    threads = [threading.Thread(target=submit) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(set(ids)) == 1 and len(ids) == 8
    with sessions() as session:
        assert session.scalar(select(func.count(Job.id))) == 1


def test_refusals_are_clear(sessions):
    with sessions() as session:
        with pytest.raises(queue.JobError, match="unknown job kind 'nope'"):
            queue.submit(session, "nope", {})
        with pytest.raises(queue.JobError, match="plain JSON"):
            queue.submit(session, "diag.sleep", {"when": object()})
        job = queue.submit(session, "diag.sleep", {"seconds": 1})
        with pytest.raises(queue.JobError, match="only a failed or cancelled job can be retried"):
            queue.retry(session, job.id)
        with pytest.raises(queue.JobNotFound, match="there is no job 999999"):
            queue.cancel(session, 999999)
        assert queue.cancel(session, job.id).state == "cancelled"
        with pytest.raises(queue.JobError, match="already cancelled"):
            queue.cancel(session, job.id)


def test_embedded_workers_run_fail_and_time_out_jobs(sessions, start_worker):
    with sessions() as session:
        ok = [queue.submit(session, "diag.sleep", {"seconds": 0.3, "steps": 3, "n": n}) for n in range(4)]
        bad = queue.submit(session, "diag.fail", {"message": "the flash misfired"})
        slow = queue.submit(session, "diag.sleep", {"seconds": 30, "steps": 30}, timeout_s=1)
    proc = start_worker(2, burst=True)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    with sessions() as session:
        jobs = {j.id: j for j in session.scalars(select(Job))}
        for job in ok:
            row = jobs[job.id]
            assert (row.state, row.progress, row.attempts) == ("succeeded", 1.0, 1), row.error
            assert row.result["worker"].startswith("embedded:") and row.finished_at >= row.started_at
            assert "step 3 of 3" in row.log
        assert len({jobs[j.id].worker for j in ok}) >= 1
        assert jobs[bad.id].state == "failed" and jobs[bad.id].error == "RuntimeError: the flash misfired"
        assert "Traceback" in jobs[bad.id].log
        assert jobs[slow.id].state == "failed"
        assert jobs[slow.id].error == "timed out after 1 s (the job's limit)"
        assert jobs[slow.id].progress < 0.2
        progress = session.scalars(select(Event).where(Event.channel == "jobs")).all()
        states = [e.data["state"] for e in progress if e.data["job_id"] == ok[0].id]
        assert states[0] == "queued" and states[-1] == "succeeded" and "running" in states
        # Retry runs the failed job again in its own row.
        assert queue.retry(session, bad.id).state == "queued"
    proc = start_worker(1, burst=True)
    proc.communicate(timeout=60)
    with sessions() as session:
        row = session.get(Job, bad.id)
        assert row.state == "failed" and row.attempts == 1 and "retried (was: RuntimeError" in row.log
        assert session.scalar(select(func.count(Job.id))) == 6


def test_a_job_of_a_kind_no_worker_knows_fails_saying_so(sessions, start_worker):
    from store.models import Job as JobRow

    with sessions() as session:  # as a newer version of paintlab might leave it in the table
        row = JobRow(key="f" * 64, kind="pipeline.future", state="queued", payload={}, log="")
        session.add(row)
        session.commit()
    proc = start_worker(1, burst=True)
    proc.communicate(timeout=60)
    with sessions() as session:
        job = session.get(Job, row.id)
        assert job.state == "failed" and job.error.startswith("unknown job kind 'pipeline.future' (known: diag.fail")


def test_an_rq_message_queued_under_the_old_entry_point_still_runs(rq_env, sessions, start_worker, wait_for,
                                                                   monkeypatch):
    """A message names its function by dotted path: one queued before workers/queue/ existed names
    workers.rq_backend.perform. Submitted without a message of its own, the job runs from that one alone."""
    from rq.job import Job as RQJob

    from workers.config import worker_settings
    from workers.queue import backends, rq

    monkeypatch.setitem(backends.BACKENDS, "rq", backends.Embedded())  # the row only; the old message below
    with sessions() as session:
        job = queue.submit(session, "diag.sleep", {"seconds": 0.1, "old": "entry point"})
    settings = worker_settings()
    old = rq.queue(settings).enqueue("workers.rq_backend.perform", job.id, job_id=f"{rq.MESSAGE_PREFIX}{job.id}-old")
    start_worker(1, burst=True)

    def ended():
        with sessions() as session:
            row = session.get(Job, job.id)
            return row if row.state in queue.FINAL_STATES else None

    assert wait_for(ended, 60, "the job to run from the old message").state == "succeeded"
    assert RQJob.fetch(old.id, connection=rq.connection(settings.redis_url)).get_status() == "finished"
