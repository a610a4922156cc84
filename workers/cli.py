"""``paintlab worker [--processes N] [--burst]``: run the queue's workers (``docs/workers.md``).

Only the parser is here: the handler is named as ``"workers.commands:worker"`` and loaded when it runs
(:func:`paintlab.cli.load_handler`), so the other ``paintlab`` commands do not load the queue.
"""

from __future__ import annotations


class WorkerCommandError(Exception):
    """A user-facing failure of a worker command: printed as one line, exit status 2."""


USER_ERRORS = (WorkerCommandError,)


def add_commands(sub) -> None:
    p = sub.add_parser("worker", help="run job workers (RQ with PAINTLAB_REDIS_URL, else embedded)")
    p.add_argument("--processes", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--burst", action="store_true", help="exit once no job is queued or running")
    p.add_argument("--grace", type=float, default=30.0, help="seconds a stopping worker may take before it is killed")
    p.set_defaults(run="workers.commands:worker")
