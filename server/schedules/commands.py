"""The bodies of ``paintlab scheduler`` and ``paintlab reprocess`` (``server.schedules.cli`` registers them by name,
so that the other ``paintlab`` commands do not load the server and the queue to start)."""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading

from pydantic import ValidationError

from server.commands import checked_engine, checked_settings
from server.schedules.cli import ScheduleCommandError
from server.schedules.schemas import STAGE_NAMES, MaterialFilter, ScheduleRunPublic
from store.db import session_factory
from store.enums import ScheduleRunState
from workers.scheduler import SchedulerError, run_schedule, serve


def _sessions():
    engine = checked_engine(checked_settings())
    return engine, session_factory(engine)


def scheduler(args) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    engine, sessions = _sessions()
    stop = threading.Event()

    def _stop(signum, frame) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    print(f"paintlab scheduler: due schedules every {args.poll:g} s"
          f"{', once' if args.once else '; Ctrl-C stops'}", flush=True)
    try:
        return serve(sessions, poll_s=args.poll, once=args.once, stop=stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        engine.dispose()


def format_report(run) -> str:
    """A run's report as lines of text: one per material, then the summary."""
    public = ScheduleRunPublic.from_row(run)
    lines = [f"run {public.id}: stage {public.stage}, filter {public.filter or 'all materials'}: {public.state}"]
    for m in public.materials:
        job = f" (job {m.job_id} {m.job_state})" if m.job_id is not None else ""
        lines.append(f"  material {m.material_id} {m.name!r}: {m.outcome}{job}: {m.change}")
    if public.error:
        lines.append(f"  error: {public.error}")
    lines.append("  " + ", ".join(f"{k} {v}" for k, v in public.summary.items()))
    return "\n".join(lines)


def reprocess(args) -> int:
    try:
        spec = MaterialFilter.model_validate(json.loads(args.filter) if args.filter else {})
    except json.JSONDecodeError as error:
        raise ScheduleCommandError(f"--filter is not JSON: {error}") from None
    except ValidationError as error:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'filter'}: {e['msg']}" for e in error.errors())
        raise ScheduleCommandError(f"--filter: {problems} (keys: {', '.join(MaterialFilter.model_fields)})") \
            from None
    if args.stage not in STAGE_NAMES:
        raise ScheduleCommandError(f"unknown stage {args.stage!r}; valid stages: {', '.join(STAGE_NAMES)}")
    engine, sessions = _sessions()
    try:
        run = run_schedule(sessions, spec, stage=args.stage, wait_s=args.wait)
    except SchedulerError as error:
        raise ScheduleCommandError(str(error)) from None
    finally:
        engine.dispose()
    if args.json:
        print(ScheduleRunPublic.from_row(run).model_dump_json(indent=2))
    else:
        print(format_report(run))
    sys.stdout.flush()
    return 0 if run.state == ScheduleRunState.succeeded else 1
