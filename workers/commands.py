"""The body of ``paintlab worker`` (``workers.cli`` registers it by name, so that the other ``paintlab`` commands
do not load the queue to start)."""

from __future__ import annotations

from redis.exceptions import RedisError
from sqlalchemy.exc import SQLAlchemyError

from store.db import SchemaError, check_schema, make_engine
from store.settings import SettingsError, get_settings
from workers.cli import WorkerCommandError
from workers.config import worker_settings
from workers.queue.rq import connection
from workers.worker import supervise


def worker(args) -> int:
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
        try:
            connection(queue.redis_url).ping()
        except RedisError as error:
            raise WorkerCommandError(f"cannot reach Redis at PAINTLAB_REDIS_URL: {error}") from None
    where = f"RQ queue {queue.queue_name!r}" if queue.backend == "rq" else "the jobs table (embedded)"
    print(f"paintlab worker: {args.processes} process(es) on {where}"
          f"{', until no work is left' if args.burst else '; Ctrl-C stops'}", flush=True)
    return supervise(args.processes, burst=args.burst, grace_s=args.grace)
