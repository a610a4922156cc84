"""``paintlab scheduler`` (the process that runs due schedules) and ``paintlab reprocess`` (one run, now).

Heavy imports happen inside the commands, so the other ``paintlab`` commands start as fast as before.
"""

from __future__ import annotations

import sys


class ScheduleCommandError(Exception):
    """A user-facing failure of a schedule command: printed as one line, exit status 2."""


USER_ERRORS = (ScheduleCommandError,)


def _sessions():
    from server.cli import _engine_checked, _settings
    from store.db import session_factory

    engine = _engine_checked(_settings())
    return engine, session_factory(engine)


def _scheduler(args) -> int:
    import logging
    import signal
    import threading

    from workers.scheduler import serve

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
    from server.schedules.schemas import ScheduleRunPublic

    public = ScheduleRunPublic.from_row(run)
    lines = [f"run {public.id}: stage {public.stage}, filter {public.filter or 'all materials'}: {public.state}"]
    for m in public.materials:
        job = f" (job {m.job_id} {m.job_state})" if m.job_id is not None else ""
        lines.append(f"  material {m.material_id} {m.name!r}: {m.outcome}{job}: {m.change}")
    if public.error:
        lines.append(f"  error: {public.error}")
    lines.append("  " + ", ".join(f"{k} {v}" for k, v in public.summary.items()))
    return "\n".join(lines)


def _reprocess(args) -> int:
    import json

    from pydantic import ValidationError

    from server.schedules.schemas import STAGE_NAMES, MaterialFilter
    from workers.scheduler import SchedulerError, run_schedule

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
        from server.schedules.schemas import ScheduleRunPublic

        print(ScheduleRunPublic.from_row(run).model_dump_json(indent=2))
    else:
        print(format_report(run))
    sys.stdout.flush()
    return 0 if run.state == "succeeded" else 1


def add_commands(sub) -> None:
    p = sub.add_parser("scheduler", help="run due schedules (scheduled batch reprocessing) and queued runs")
    p.add_argument("--poll", type=float, default=5.0, help="seconds between looks for due schedules (default 5)")
    p.add_argument("--once", action="store_true", help="one look: run what is due, then exit")
    p.set_defaults(run=_scheduler)
    p = sub.add_parser("reprocess", help="re-run a stage now for every material a filter selects; print the report")
    p.add_argument("--stage", default="fit", help="the stage to re-run (default fit)")
    p.add_argument("--filter", help='materials, as JSON: e.g. \'{"pipeline_version_below": "0.2.0"}\', '
                                    '\'{"tags": ["metallic"], "paint_code": "LY7W"}\' (default: all)')
    p.add_argument("--wait", type=float, default=24 * 3600.0, help="seconds to wait for the jobs (default 1 day)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(run=_reprocess)
