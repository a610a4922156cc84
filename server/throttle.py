"""Login throttling: failed passwords slow the next try down, per account and client, with backoff.

Three counters of recent failures (a 15-minute window), each with its own threshold and
ceiling, so that guessing is slow while no anonymous client can lock someone else out for
long:

- one client guessing one account: after 5 failures, each further try waits 2, 4, 8 ...
  seconds, up to 5 minutes;
- one client guessing any accounts: after 20 failures, the same backoff for that client;
- one account guessed from anywhere: after 50 failures, a backoff of at most 1 minute
  (a distributed guess is slowed; the owner is kept out for a minute at worst, and an API
  key is never affected).

While a wait is running the password is not checked at all: the answer is 429 with
``Retry-After``, whatever the password (no oracle, no hashing cost). A successful login
clears its own (account, client) counter. The counters live in the process (a server run
with ``--processes N`` has N sets: the limits are then N times looser).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

WINDOW_S = 15 * 60.0


@dataclass(frozen=True)
class Rule:
    threshold: int  # failures in the window before the backoff starts
    ceiling_s: float  # the longest wait


PAIR = Rule(threshold=5, ceiling_s=300.0)
CLIENT = Rule(threshold=20, ceiling_s=300.0)
ACCOUNT = Rule(threshold=50, ceiling_s=60.0)


class LoginThrottle:
    def __init__(self, *, clock=time.monotonic):
        self._clock = clock
        self._lock = threading.Lock()
        self._failures: dict[tuple, list[float]] = {}  # key -> times of recent failures
        self._until: dict[tuple, float] = {}  # key -> no try before this

    def _keys(self, name: str, client: str) -> list[tuple[tuple, Rule]]:
        return [(("pair", name.lower(), client), PAIR), (("client", client), CLIENT), (("account", name.lower()),
                                                                                        ACCOUNT)]

    def wait_s(self, name: str, client: str) -> float:
        """Seconds until this client may try this account again (0: now)."""
        now = self._clock()
        with self._lock:
            return max([self._until.get(key, 0.0) - now for key, _ in self._keys(name, client)] + [0.0])

    def failed(self, name: str, client: str) -> None:
        now = self._clock()
        with self._lock:
            for key, rule in self._keys(name, client):
                times = [t for t in self._failures.get(key, []) if now - t < WINDOW_S] + [now]
                self._failures[key] = times
                beyond = len(times) - rule.threshold
                if beyond > 0:
                    self._until[key] = now + min(rule.ceiling_s, 2.0 ** min(beyond, 30))
            if len(self._failures) > 100_000:  # bounded memory under a flood of names
                self._forget_old(now)

    def succeeded(self, name: str, client: str) -> None:
        key = ("pair", name.lower(), client)
        with self._lock:
            self._failures.pop(key, None)
            self._until.pop(key, None)

    def _forget_old(self, now: float) -> None:
        for key in [k for k, times in self._failures.items() if now - times[-1] >= WINDOW_S]:
            self._failures.pop(key, None)
            self._until.pop(key, None)


def retry_after(seconds: float) -> str:
    return str(max(1, math.ceil(seconds)))
