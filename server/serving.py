"""Running the app under uvicorn until Ctrl-C or SIGTERM, then stopping cleanly.

uvicorn (0.29 and later) shuts down gracefully on a signal and then raises the signal
again, so that Ctrl-C ends in a KeyboardInterrupt traceback from the lifespan task. The
lab's processes (``paintlab serve``, ``paintlab demo``) want the graceful part only: stop
accepting, finish the open requests, run the shutdown, return.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import uvicorn
from fastapi import FastAPI


class Server(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        with super().capture_signals():
            yield
            self._captured_signals.clear()  # handled: shut down and return; do not raise it again


def serve(app: FastAPI, *, host: str, port: int, log_level: str = "warning") -> None:
    """Serve ``app`` until Ctrl-C or SIGTERM; returns after a graceful shutdown."""
    Server(uvicorn.Config(app, host=host, port=port, log_level=log_level)).run()
