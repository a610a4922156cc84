"""What a running job sees: its inputs, a database session, its output directory, progress and log.

Every write a job makes to its row is conditional on still owning it (the state is
``running``, the worker and the attempt are this one): a job that was cancelled, or
whose worker was presumed dead and whose work was handed to another, finds out at its
next progress report (:class:`JobLost`) and can never overwrite the new owner's record.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import update
from sqlalchemy.orm import Session, sessionmaker

from store.db import utcnow
from store.enums import JobState
from store.models import Job
from workers.events import job_event


class JobLost(Exception):
    """The job was cancelled, or handed to another worker, while this one ran it."""


@dataclass
class JobContext:
    """Passed to a job function. ``payload`` is the job's inputs; ``output_dir`` derives from its key."""

    job_id: int
    kind: str
    key: str
    payload: dict
    attempt: int
    worker: str
    measurement_id: int | None
    material_id: int | None
    sessions: sessionmaker[Session]
    data_dir: Path
    progress_interval_s: float = 0.5
    _last_write: float = field(default=0.0, repr=False)
    _log: list[str] = field(default_factory=list, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def output_dir(self) -> Path:
        """``<data_dir>/jobs/<key[:2]>/<key>``: the same inputs always write to the same place."""
        path = self.data_dir / "jobs" / self.key[:2] / self.key
        path.mkdir(parents=True, exist_ok=True)
        return path

    def owned(self):
        return (Job.id == self.job_id, Job.state == JobState.running, Job.worker == self.worker,
                Job.attempts == self.attempt)

    def log(self, message: str) -> None:
        """Append a line to the job's log (written with the next progress report or at the end)."""
        with self._lock:
            self._log.append(f"[{utcnow():%H:%M:%S}] {message}")

    def take_log(self) -> str:
        with self._lock:
            lines, self._log = self._log, []
        return "".join(line + "\n" for line in lines)

    def progress(self, fraction: float, message: str | None = None) -> None:
        """Report progress in [0, 1]: the row and an event, at most every ``progress_interval_s``
        (always for 1.0). Raises :class:`JobLost` when the job is no longer this worker's."""
        now = time.monotonic()
        fraction = min(max(float(fraction), 0.0), 1.0)
        if fraction < 1.0 and now - self._last_write < self.progress_interval_s:
            return
        self._last_write = now
        if message:
            self.log(message)
        with self.sessions() as session:
            values = {"progress": fraction, "heartbeat_at": utcnow()}
            text = self.take_log()
            if text:
                values["log"] = Job.log + text
            if session.execute(update(Job).where(*self.owned()).values(**values)).rowcount != 1:
                session.rollback()
                raise JobLost(f"job {self.job_id} was cancelled or handed to another worker")
            job = session.get(Job, self.job_id)
            job_event(session, job, message=message, state=JobState.running, progress=fraction)
            session.commit()

    def check(self) -> None:
        """Raise :class:`JobLost` if the job is no longer this worker's (for loops with no progress to report)."""
        with self.sessions() as session:
            if session.execute(update(Job).where(*self.owned()).values(heartbeat_at=utcnow())).rowcount != 1:
                session.rollback()
                raise JobLost(f"job {self.job_id} was cancelled or handed to another worker")
            session.commit()


class Heartbeat(threading.Thread):
    """Beats ``heartbeat_at`` every ``interval_s`` while the job runs; notes when the job is lost."""

    def __init__(self, context: JobContext, interval_s: float):
        super().__init__(name=f"heartbeat-{context.job_id}", daemon=True)
        self.context, self.interval_s = context, interval_s
        self.stopped = threading.Event()
        self.lost = False

    def run(self) -> None:
        while not self.stopped.wait(self.interval_s):
            try:
                self.context.check()
            except JobLost:
                self.lost = True
                return
            except Exception:  # a database hiccup: the next beat tries again; the reaper is patient
                continue

    def stop(self) -> None:
        self.stopped.set()
