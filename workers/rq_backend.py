"""The old dotted path of RQ's entry point: messages queued before workers/queue/ name ``workers.rq_backend.perform``.

Kept so that they still run; new messages name :func:`workers.queue.rq_entry.perform`.
"""

from __future__ import annotations

from workers.queue.rq_entry import perform

__all__ = ["perform"]
