"""Job kinds: the functions a worker runs, by name.

A kind is registered with :func:`job_kind`; its function takes a :class:`workers.context.JobContext`
and returns a JSON object (the job's ``result``). ``after`` runs in the worker once the job
has ended (succeeded or failed, with the session and the row): the pipeline uses it to fan
in and to advance to the next stage.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

# Modules whose import registers kinds; every worker process imports them all.
KIND_MODULES = ("workers.diagnostic", "workers.stages", "workers.preview")


@dataclass(frozen=True)
class JobKind:
    name: str
    run: Callable
    timeout_s: int
    after: Callable | None = None


KINDS: dict[str, JobKind] = {}


def job_kind(name: str, *, timeout_s: int = 3600, after: Callable | None = None) -> Callable:
    """Register the decorated function as the job kind ``name`` (at most 32 characters)."""
    if len(name) > 32:
        raise ValueError(f"job kind {name!r} is longer than 32 characters")

    def register(function: Callable) -> Callable:
        KINDS[name] = JobKind(name, function, timeout_s, after)
        return function

    return register


def load_kinds() -> dict[str, JobKind]:
    for module in KIND_MODULES:
        importlib.import_module(module)
    return KINDS


def get_kind(name: str) -> JobKind:
    kinds = KINDS if name in KINDS else load_kinds()
    if name not in kinds:
        raise KeyError(f"unknown job kind {name!r} (known: {', '.join(sorted(kinds))})")
    return kinds[name]
