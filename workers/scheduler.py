"""Scheduled batch reprocessing: run a stage for every material a filter selects, and report what changed.

:func:`run_schedule` selects the materials, submits the stage's job for each (the ``fit``
stage: :func:`workers.pipeline.refit`, a new fitted-model version), waits for the jobs on
the workers, and writes the run's report: per material the version, pipeline version and
fit error before and after, and what changed. A job's key is its inputs, so a material
whose inputs were fitted already is reported unchanged, with no new version.

:func:`serve` is ``paintlab scheduler``: it claims due schedules and queued runs ("run
now" from the API) and runs them. Claims are conditional UPDATEs (a due schedule's
``next_run_at`` moves on only if it still has the value read; a queued run turns
``running`` only if it is still queued), so two schedulers never start the same run twice.
A waiting run writes its progress every ``HEARTBEAT_S``; a run left ``running`` by a
scheduler that died is failed by the next tick of any scheduler after ``STALE_RUN_S``.
It also prunes old live events (``PAINTLAB_EVENTS_RETENTION_DAYS``).
"""

from __future__ import annotations

import copy
import datetime as dt
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from store.cron import next_time
from store.db import utcnow
from store.enums import FINAL_STATES, JobState, ScheduleRunState
from store.event_settings import EventSettings
from store.events import prune_events, publish
from store.models import FittedModel, Job, Schedule, ScheduleRun
from store.schedules import CHANNEL, STAGE_NAMES, MaterialFilter, fit_error, latest_model, select_materials
from workers import pipeline  # light: the stages' science is loaded with the job kinds (workers.stages)

log = logging.getLogger("paintlab.scheduler")

DEFAULT_WAIT_S = 24 * 3600.0
PRUNE_EVERY_S = 3600.0
STALL_S = 30.0  # a chain whose jobs all ended this long ago without its final kind has stopped
HEARTBEAT_S = 10.0  # a waiting run writes its progress (and proves it is alive) this often
STALE_RUN_S = 600.0  # a running run silent this long lost its scheduler


class SchedulerError(ValueError):
    """A run that cannot start: unknown schedule or stage, a bad filter."""


# ------------------------------------------------------------------ stages


@dataclass(frozen=True)
class Stage:
    """A stage a schedule can re-run.

    ``submit(session, material_id) -> Job`` starts it (idempotent, commits). The stage may
    be a chain of jobs, each the parent of the next: it is done when a job of
    ``final_kind`` in that chain has succeeded (``None``: the submitted job itself).
    """

    name: str
    submit: Callable[[Session, int], Job]
    final_kind: str | None
    description: str


def _refit(session: Session, material_id: int) -> Job:
    return pipeline.refit(session, material_id)


STAGES: dict[str, Stage] = {
    # pipeline.fit -> pipeline.difference -> pipeline.record (which writes the new version)
    "fit": Stage("fit", _refit, "pipeline.record",
                 "re-fit the model to the material's latest bundle: a new fitted-model version"),
}
assert set(STAGES) == set(STAGE_NAMES), "server.schedules.schemas.STAGE_NAMES lists the stages of STAGES"


def get_stage(name: str) -> Stage:
    if name not in STAGES:
        raise SchedulerError(f"unknown stage {name!r}; valid stages: {', '.join(STAGES)}")
    return STAGES[name]


# ------------------------------------------------------------------ one run


def snapshot(model: FittedModel | None) -> dict[str, Any] | None:
    """What the report keeps of a material's latest model."""
    if model is None:
        return None
    return {"version": model.version, "fitted_model_id": model.id, "pipeline_version": model.pipeline_version,
            "fit_error": fit_error(model)}


def describe_change(before: dict | None, after: dict | None) -> str:
    """In words: the version, pipeline and fit error before and after."""
    if after is None:
        return "no fitted model"
    if before is None:
        error = f", fit error {after['fit_error']:.4g}" if after["fit_error"] is not None else ""
        return f"first version {after['version']} (pipeline {after['pipeline_version']}){error}"
    if after["version"] == before["version"]:
        return f"unchanged: still version {after['version']}"
    parts = [f"version {before['version']} -> {after['version']}"]
    if before["pipeline_version"] != after["pipeline_version"]:
        parts.append(f"pipeline {before['pipeline_version']} -> {after['pipeline_version']}")
    b, a = before["fit_error"], after["fit_error"]
    if b is not None and a is not None:
        relative = f" ({(a - b) / b * 100:+.1f}%)" if b > 0 else ""
        parts.append(f"fit error {b:.4g} -> {a:.4g}{relative}")
    return "; ".join(parts)


def _resolve(session: Session, target, stage: str | None) -> tuple[int | None, str, dict[str, Any]]:
    """(schedule id, stage, filter) of a schedule (row or id) or a one-off filter."""
    if isinstance(target, Schedule | int) and not isinstance(target, bool):
        schedule_id = target.id if isinstance(target, Schedule) else target
        schedule = session.get(Schedule, schedule_id)
        if schedule is None:
            raise SchedulerError(f"no schedule with id {schedule_id}")
        return schedule.id, stage or schedule.stage, dict(schedule.filter or {})
    spec = target if isinstance(target, MaterialFilter) else MaterialFilter.model_validate(target or {})
    return None, stage or "fit", spec.as_json()


def _publish_run(session: Session, run: ScheduleRun, **extra: Any) -> None:
    publish(session, CHANNEL, "run", {"run_id": run.id, "schedule_id": run.schedule_id, "state": run.state,
                                      **extra})


def run_schedule(session_factory: sessionmaker[Session], schedule_or_filter: Schedule | int | dict | MaterialFilter,
                 *, stage: str | None = None, run_id: int | None = None, wait_s: float = DEFAULT_WAIT_S,
                 poll_s: float = 0.5, stop: threading.Event | None = None) -> ScheduleRun:
    """Run a schedule (or a one-off filter, with ``stage``) now, wait for its jobs, and return the finished run.

    ``run_id``: a run row already claimed by :func:`claim_queued_runs` (else a new row is
    made). The run ends ``succeeded`` (every matched material re-ran or was already current),
    ``partial`` (some failed), or ``failed`` (all failed, or the run itself could not go on:
    its report's ``error`` says why). Jobs still unfinished after ``wait_s``, or when
    ``stop`` is set, are reported failed here; they go on on the workers.
    """
    with session_factory() as session:
        if run_id is None:
            schedule_id, stage_name, filter_json = _resolve(session, schedule_or_filter, stage)
            get_stage(stage_name)
            run = ScheduleRun(schedule_id=schedule_id, stage=stage_name, filter=filter_json,
                              state=ScheduleRunState.running, report={}, started_at=utcnow())
            session.add(run)
            session.flush()
        else:
            run = session.get(ScheduleRun, run_id)
            if run is None:
                raise SchedulerError(f"no schedule run with id {run_id}")
        _publish_run(session, run)
        session.commit()
        try:
            materials = _start_jobs(session, run)
            _wait(session, run, materials, wait_s=wait_s, poll_s=poll_s, stop=stop)
            _finish(session, run, materials)
        except Exception as error:  # noqa: BLE001 - the run records why it failed, then the caller sees it
            session.rollback()
            log.exception("schedule run %s failed", run.id)
            run.state, run.finished_at = ScheduleRunState.failed, utcnow()
            run.report = {**(run.report or {}), "error": f"{type(error).__name__}: {error}"}
            _publish_run(session, run, error=str(error))
            session.commit()
        return run


def _start_jobs(session: Session, run: ScheduleRun) -> list[dict[str, Any]]:
    stage = get_stage(run.stage)
    entries = []
    for material in select_materials(session, filter=run.filter or {}):
        before = snapshot(latest_model(session, material_id=material.id))
        entry: dict[str, Any] = {"material_id": material.id, "name": material.name, "job_id": None,
                                 "job_state": None, "jobs": [], "before": before, "after": None,
                                 "outcome": "skipped", "change": "", "error": None}
        try:
            job = stage.submit(session, material.id)
        except ValueError as error:  # the queue's JobError: nothing to re-run from, or refused
            session.rollback()
            entry["error"] = str(error)
            entry["change"] = f"skipped: {error}"
        else:
            entry["job_id"], entry["job_state"] = job.id, job.state
        entries.append(entry)
    run.report = _progress_report(entries, utcnow())
    _publish_run(session, run, matched=len(entries))
    session.commit()
    return entries


def _chain(session: Session, root_id: int) -> list[Job]:
    """The job ``root_id`` and every job descended from it (through ``parent_id``), oldest first."""
    jobs = list(session.scalars(select(Job).where(Job.id == root_id)))
    frontier = [root_id]
    while frontier:
        children = list(session.scalars(select(Job).where(Job.parent_id.in_(frontier)).order_by(Job.id)))
        jobs += children
        frontier = [job.id for job in children]
    return jobs


def _chain_state(stage: Stage, jobs: list[Job], *, now: dt.datetime) -> tuple[str, str | None]:
    """("succeeded" | "failed" | "running", error) of a stage's chain of jobs."""
    for job in jobs:
        if job.state in (JobState.failed, JobState.cancelled):
            return JobState.failed, f"{job.kind} job {job.id} {job.state}: {job.error}"
    final_kind = stage.final_kind or jobs[0].kind
    if any(job.kind == final_kind and job.state == JobState.succeeded for job in jobs):
        return JobState.succeeded, None
    if jobs and all(job.state in FINAL_STATES for job in jobs):
        # each job submits the next when it ends; a chain that ends short of its final kind has stopped
        last = max(jobs, key=lambda job: job.finished_at or now)
        if (now - (last.finished_at or now)).total_seconds() > STALL_S:
            return JobState.failed, f"the chain stopped after {last.kind} job {last.id}: no {final_kind} job followed"
    return JobState.running, None


def _wait(session: Session, run: ScheduleRun, entries: list[dict[str, Any]], *, wait_s: float, poll_s: float,
          stop: threading.Event | None) -> None:
    stage = get_stage(run.stage)
    deadline = time.monotonic() + wait_s
    pending = [e for e in entries if e["job_id"] is not None]
    last_beat = time.monotonic()
    while pending:
        session.expire_all()
        now = utcnow()
        for entry in list(pending):
            jobs = _chain(session, entry["job_id"])
            entry["jobs"] = [{"id": job.id, "kind": job.kind, "state": job.state} for job in jobs]
            entry["job_state"], entry["error"] = _chain_state(stage, jobs, now=now)
            if entry["job_state"] != JobState.running:
                pending.remove(entry)
        if time.monotonic() - last_beat >= HEARTBEAT_S:  # progress for readers of the run, and a heartbeat
            run.report = _progress_report(entries, now)
            session.commit()
            last_beat = time.monotonic()
        else:
            session.rollback()  # end the read transaction: the workers' commits show on the next poll
        if not pending or time.monotonic() > deadline or (stop is not None and stop.is_set()):
            return
        time.sleep(poll_s)


def _progress_report(entries: list[dict[str, Any]], now: dt.datetime) -> dict[str, Any]:
    """A running run's report: its materials so far and the time, its heartbeat. A copy of the
    entries, so that the JSON column sees a new value when they change in place."""
    return {"materials": copy.deepcopy(entries), "summary": {"matched": len(entries)},
            "heartbeat_at": now.isoformat()}


def _finish(session: Session, run: ScheduleRun, entries: list[dict[str, Any]]) -> None:
    counts = {"matched": len(entries), "refitted": 0, "unchanged": 0, "failed": 0, "skipped": 0}
    for entry in entries:
        if entry["job_id"] is None:
            entry["after"] = entry["before"]
            counts["skipped"] += 1
            continue
        entry["after"] = snapshot(latest_model(session, material_id=entry["material_id"]))
        if entry["job_state"] == JobState.succeeded:
            changed = entry["after"] is not None and (entry["before"] is None
                                                      or entry["after"]["version"] != entry["before"]["version"])
            entry["outcome"] = "refitted" if changed else "unchanged"
            entry["change"] = describe_change(entry["before"], entry["after"])
            if not changed:
                entry["change"] += f" (job {entry['job_id']} had run on these inputs already)"
        else:
            entry["outcome"] = "failed"
            if entry["job_state"] == JobState.running:
                entry["error"] = f"job {entry['job_id']} had not finished when the run stopped waiting"
            entry["change"] = f"failed: {entry['error']}"
        counts[entry["outcome"]] += 1
    failed = counts["failed"]
    run.state = (ScheduleRunState.succeeded if failed == 0
                 else ScheduleRunState.failed if failed == len(entries) else ScheduleRunState.partial)
    run.report = {"materials": entries, "summary": counts}
    run.finished_at = utcnow()
    _publish_run(session, run, summary=counts)
    session.commit()


# ------------------------------------------------------------------ the scheduler process


def due_schedules(session: Session, *, now: dt.datetime) -> list[tuple[int, dt.datetime]]:
    """(id, next_run_at) of the enabled schedules due at ``now``."""
    rows = session.execute(select(Schedule.id, Schedule.next_run_at)
                           .where(Schedule.enabled.is_(True), Schedule.next_run_at <= now)
                           .order_by(Schedule.next_run_at)).all()
    session.rollback()
    return [(row.id, row.next_run_at) for row in rows]


def claim_schedule(session: Session, *, schedule_id: int, seen_next_run_at: dt.datetime,
                   now: dt.datetime) -> bool:
    """Move a due schedule's ``next_run_at`` on, if no one else has: True for the one scheduler that did."""
    schedule = session.get(Schedule, schedule_id)
    if schedule is None:
        return False
    following = next_time(schedule.cron, now=now)
    session.rollback()
    result = session.execute(update(Schedule)
                             .where(Schedule.id == schedule_id, Schedule.next_run_at == seen_next_run_at,
                                    Schedule.enabled.is_(True))
                             .values(next_run_at=following, last_run_at=now))
    session.commit()
    return result.rowcount == 1


def claim_queued_runs(session: Session) -> list[int]:
    """The queued runs ("run now") this scheduler claimed, each turned ``running``."""
    claimed = []
    for run_id in list(session.scalars(select(ScheduleRun.id).where(ScheduleRun.state == ScheduleRunState.queued)
                                       .order_by(ScheduleRun.id))):
        result = session.execute(update(ScheduleRun)
                                 .where(ScheduleRun.id == run_id, ScheduleRun.state == ScheduleRunState.queued)
                                 .values(state=ScheduleRunState.running, started_at=utcnow()))
        session.commit()
        if result.rowcount == 1:
            claimed.append(run_id)
    return claimed


def recover_stale_runs(session: Session, *, now: dt.datetime, stale_s: float = STALE_RUN_S) -> list[int]:
    """Fail the runs whose scheduler stopped (no heartbeat for ``stale_s``); their jobs go on on the workers."""
    failed = []
    for run in list(session.scalars(select(ScheduleRun).where(ScheduleRun.state == ScheduleRunState.running))):
        beat = (run.report or {}).get("heartbeat_at")
        last = dt.datetime.fromisoformat(beat) if beat else run.started_at
        if (now - last).total_seconds() <= stale_s:
            continue
        run.state, run.finished_at = ScheduleRunState.failed, now
        run.report = {**(run.report or {}), "error": f"the scheduler running it stopped: no heartbeat since "
                                                     f"{last.isoformat()}; its jobs go on on the workers"}
        _publish_run(session, run, error=run.report["error"])
        session.commit()
        failed.append(run.id)
    session.rollback()
    return failed


def tick(session_factory: sessionmaker[Session], *, now: dt.datetime | None = None,
         stop: threading.Event | None = None, wait_s: float = DEFAULT_WAIT_S) -> list[ScheduleRun]:
    """One pass of the scheduler: run what it claims (queued runs first, then due schedules)."""
    now = now or utcnow()
    runs = []
    with session_factory() as session:
        for run_id in recover_stale_runs(session, now=now):
            log.warning("schedule run %s had lost its scheduler: failed", run_id)
        queued = claim_queued_runs(session)
        due = [schedule_id for schedule_id, seen in due_schedules(session, now=now)
               if claim_schedule(session, schedule_id=schedule_id, seen_next_run_at=seen, now=now)]
    for run_id in queued:
        runs.append(run_schedule(session_factory, None, run_id=run_id, stop=stop, wait_s=wait_s))
    for schedule_id in due:
        if stop is not None and stop.is_set():
            break
        log.info("schedule %s is due: running it", schedule_id)
        runs.append(run_schedule(session_factory, schedule_id, stop=stop, wait_s=wait_s))
    return runs


def serve(session_factory: sessionmaker[Session], *, poll_s: float = 5.0, once: bool = False,
          stop: threading.Event | None = None, events: EventSettings | None = None) -> int:
    """``paintlab scheduler``: tick every ``poll_s`` until ``stop`` is set (or once); prune old events hourly."""
    stop = stop or threading.Event()
    retention = dt.timedelta(days=(events or EventSettings()).retention_days)
    last_prune = -float("inf")
    while not stop.is_set():
        tick(session_factory, stop=stop)
        if time.monotonic() - last_prune > PRUNE_EVERY_S:
            with session_factory() as session:
                pruned = prune_events(session, older_than=retention)
            if pruned:
                log.info("pruned %d events older than %s", pruned, retention)
            last_prune = time.monotonic()
        if once:
            break
        stop.wait(poll_s)
    return 0

