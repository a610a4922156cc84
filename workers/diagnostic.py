"""Diagnostic job kinds: a job that works slowly with progress, and one that fails.

They exercise the queue end to end (the worker-death, timeout and retry tests use them)
and let an operator check a deployment: ``diag.sleep`` with ``{"seconds": 5}``.
"""

from __future__ import annotations

import time

from workers.registry import job_kind


@job_kind("diag.sleep", timeout_s=600)
def sleep(context) -> dict:
    """Sleep ``seconds`` in ``steps`` steps, reporting progress; writes ``done.txt`` into its output directory."""
    seconds = float(context.payload.get("seconds", 1.0))
    steps = max(1, int(context.payload.get("steps", 10)))
    for n in range(steps):
        time.sleep(seconds / steps)
        context.progress((n + 1) / steps, f"step {n + 1} of {steps}")
    (context.output_dir / "done.txt").write_text(f"{context.worker} attempt {context.attempt}\n")
    return {"slept_s": seconds, "worker": context.worker, "attempt": context.attempt}


@job_kind("diag.fail", timeout_s=60)
def fail(context) -> dict:
    """Fail with the payload's ``message``."""
    raise RuntimeError(context.payload.get("message", "failed on purpose"))
