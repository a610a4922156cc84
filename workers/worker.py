"""``paintlab worker``: a supervisor and N worker processes.

The supervisor starts the processes (embedded: each claims queued rows from the ``jobs``
table; RQ: each is an RQ worker on ``PAINTLAB_QUEUE_NAME``), restarts one that dies, runs
the reaper every heartbeat interval (at most every second), and every stale interval
resumes a pipeline whose worker died between two stages (:func:`workers.pipeline.resume_stalled`).

SIGTERM or Ctrl-C stops it gracefully: an embedded process puts the job it is running back
in the queue and exits; an RQ worker finishes its job (a warm shutdown). Whatever has not stopped after ``grace_s`` is
killed, and its job is requeued by a reaper once it goes stale.
"""

from __future__ import annotations

import logging
import multiprocessing
import signal
import time

from sqlalchemy import func, select

from store.enums import OPEN_STATES, JobState
from store.models import Job
from workers.config import worker_settings
from workers.execute import WorkerStopping, run_job, worker_name
from workers.pipeline import resume_stalled
from workers.queue.rq import resend_orphans, work
from workers.reaper import reap
from workers.registry import load_kinds
from workers.runtime import runtime

log = logging.getLogger("paintlab.workers")


class _Stop:
    requested = False
    running_job = False


def _stop_handler(signum, frame) -> None:
    _Stop.requested = True
    if _Stop.running_job:
        _Stop.running_job = False
        raise WorkerStopping()


def embedded_process(burst: bool) -> None:
    """One embedded worker: claim the oldest queued job, run it, repeat."""
    signal.signal(signal.SIGTERM, _stop_handler)
    signal.signal(signal.SIGINT, _stop_handler)
    load_kinds()
    settings = worker_settings()
    sessions, data_dir = runtime()
    name = worker_name("embedded")
    while not _Stop.requested:
        with sessions() as session:
            queued = select(Job.id).where(Job.state == JobState.queued).order_by(Job.id).limit(20)
            candidates = list(session.scalars(queued))
        ran = False
        for job_id in candidates:
            if _Stop.requested:
                break
            _Stop.running_job = True
            try:
                ran = run_job(sessions, job_id, worker=name, data_dir=data_dir)
            except WorkerStopping:
                return
            finally:
                _Stop.running_job = False
            if ran:
                break
        if ran:
            continue
        if burst:
            with sessions() as session:
                busy = session.scalar(select(func.count(Job.id)).where(Job.state.in_(OPEN_STATES)))
            if not busy:
                return
        time.sleep(settings.job_poll_s)


def rq_process(burst: bool) -> None:
    load_kinds()
    work(worker_settings(), burst=burst)


def supervise(processes: int = 1, *, burst: bool = False, grace_s: float = 30.0) -> int:
    """Run ``processes`` workers until SIGTERM / Ctrl-C (or, with ``burst``, until there is no work)."""
    settings = worker_settings()
    target = rq_process if settings.backend == "rq" else embedded_process
    context = multiprocessing.get_context("spawn")
    stop = {"requested": False}

    def request_stop(signum, frame):
        stop["requested"] = True

    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGTERM, signal.SIGINT)}
    children = []
    try:
        for _ in range(processes):
            child = context.Process(target=target, args=(burst,), daemon=False)
            child.start()
            children.append(child)
        sessions, _ = runtime()
        last_sweep = time.monotonic()
        while not stop["requested"]:
            try:
                reap(sessions)
                if time.monotonic() - last_sweep > settings.job_stale_s:
                    last_sweep = time.monotonic()
                    with sessions() as session:
                        resume_stalled(session, quiet_s=settings.job_stale_s)
                if settings.backend == "rq":
                    resend_orphans(sessions, settings)
            except Exception as error:  # the database or Redis away for a moment: try again next round
                log.warning("reaper: %s", error)
            for n, child in enumerate(children):
                if not child.is_alive() and not burst:
                    log.warning("worker process %s exited (%s); starting another", child.pid, child.exitcode)
                    children[n] = context.Process(target=target, args=(burst,), daemon=False)
                    children[n].start()
            if burst and not any(child.is_alive() for child in children):
                break
            time.sleep(min(settings.job_heartbeat_s, 1.0))
    finally:
        for child in children:
            if child.is_alive():
                child.terminate()  # SIGTERM: a graceful stop
        deadline = time.monotonic() + grace_s
        for child in children:
            child.join(max(0.0, deadline - time.monotonic()))
            if child.is_alive():
                child.kill()
                child.join()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0
