"""``paintlab worker [--processes N] [--burst]``: run the queue's workers (``docs/workers.md``)."""

from __future__ import annotations


class WorkerCommandError(Exception):
    """A user-facing failure of a worker command: printed as one line, exit status 2."""


USER_ERRORS = (WorkerCommandError,)


def _worker(args) -> int:
    from sqlalchemy.exc import SQLAlchemyError

    from store.db import SchemaError, check_schema, make_engine
    from store.settings import SettingsError, get_settings
    from workers.config import worker_settings
    from workers.worker import supervise

    if args.processes < 1:
        raise WorkerCommandError(f"--processes must be at least 1, got {args.processes}")
    try:
        settings = get_settings()
    except SettingsError as error:
        raise WorkerCommandError(str(error)) from None
    engine = make_engine(settings.database_url, connect_timeout_s=settings.db_connect_timeout_s)
    try:
        check_schema(engine)
    except SchemaError as error:
        raise WorkerCommandError(str(error)) from None
    except SQLAlchemyError as error:
        reason = (str(getattr(error, "orig", None) or error).strip().splitlines() or ["failed"])[0]
        raise WorkerCommandError(f"cannot reach the database: {reason}") from None
    finally:
        engine.dispose()
    queue = worker_settings()
    if queue.backend == "rq":
        from redis.exceptions import RedisError

        from workers.queue.rq import connection

        try:
            connection(queue.redis_url).ping()
        except RedisError as error:
            raise WorkerCommandError(f"cannot reach Redis at PAINTLAB_REDIS_URL: {error}") from None
    where = f"RQ queue {queue.queue_name!r}" if queue.backend == "rq" else "the jobs table (embedded)"
    print(f"paintlab worker: {args.processes} process(es) on {where}"
          f"{', until no work is left' if args.burst else '; Ctrl-C stops'}", flush=True)
    return supervise(args.processes, burst=args.burst, grace_s=args.grace)


def add_commands(sub) -> None:
    p = sub.add_parser("worker", help="run job workers (RQ with PAINTLAB_REDIS_URL, else embedded)")
    p.add_argument("--processes", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--burst", action="store_true", help="exit once no job is queued or running")
    p.add_argument("--grace", type=float, default=30.0, help="seconds a stopping worker may take before it is killed")
    p.set_defaults(run=_worker)
