"""Running the app under uvicorn until Ctrl-C or SIGTERM, then stopping cleanly.

uvicorn (0.29 and later) shuts down gracefully on a signal and then raises the signal
again, so that Ctrl-C ends in a KeyboardInterrupt traceback from the lifespan task. The
lab's processes (``paintlab serve``, ``paintlab demo``) want the graceful part only: stop
accepting, finish the open requests, run the shutdown, return.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import uvicorn
from fastapi import FastAPI

from server.app import create_app

if TYPE_CHECKING:
    from store.settings import Settings

log = logging.getLogger("paintlab.server")


class Server(uvicorn.Server):
    """uvicorn's server, quiet about the signal that stopped it. A second Ctrl-C still forces the
    exit (open connections are not waited for); the lifespan task it cancels is then expected,
    and its CancelledError traceback, which uvicorn logs as an error, is left out."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        with super().capture_signals():
            yield
            self._captured_signals.clear()  # handled: shut down and return; do not raise it again

    def run(self, sockets: list[socket.socket] | None = None) -> None:
        quiet = _QuietForcedExit(self)
        logger = logging.getLogger("uvicorn.error")
        logger.addFilter(quiet)  # for the whole run: the lifespan task is cancelled as the loop closes
        try:
            super().run(sockets=sockets)
        finally:
            logger.removeFilter(quiet)


class _QuietForcedExit(logging.Filter):
    def __init__(self, server: uvicorn.Server):
        super().__init__()
        self.server = server

    def filter(self, record: logging.LogRecord) -> bool:
        return not (self.server.force_exit and "CancelledError" in record.getMessage())


def serve(app: FastAPI, *, host: str, port: int, log_level: str = "warning") -> None:
    """Serve ``app`` until Ctrl-C or SIGTERM; returns after a graceful shutdown."""
    Server(uvicorn.Config(app, host=host, port=port, log_level=log_level)).run()


STARTUP_GRACE_S = 10.0  # a server process that fails (not killed) this soon after its start fails the server


class ServerProcessFailed(RuntimeError):
    """A server process of :func:`serve_processes` ended right after its start (it would again)."""


def _worker(sock: socket.socket, log_level: str, parent: int) -> None:
    """One server process of :func:`serve_processes`: the app from the ``PAINTLAB_*`` environment."""
    os.setpgrp()  # a Ctrl-C at the terminal goes to the parent alone, which stops each child once

    def follow_parent() -> None:  # the parent killed outright: stop too, rather than serve on alone
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=follow_parent, name="follow-parent", daemon=True).start()
    config = uvicorn.Config(create_app(), log_level=log_level)
    Server(config).run(sockets=[sock])


def serve_processes(settings: Settings, *, processes: int, log_level: str = "warning",
                    on_ready: Callable[[], None] | None = None) -> None:
    """Serve the app from ``processes`` processes sharing one listening socket (the kernel spreads
    connections over them), each with its own event loop, thread pool and database pool: on a
    machine with several cores this is what lifts the request rate above one interpreter's.

    The parent binds the socket, starts the processes (the app built in each from the same
    ``PAINTLAB_*`` settings; a development secret is handed down, so a browser session made by
    one process is good in all), restarts one that dies, and on Ctrl-C or SIGTERM stops them all
    gracefully. The rig monitor runs in one of them (the one holding
    :class:`server.rig_monitor.MonitorLock`).
    """
    os.environ["PAINTLAB_SECRET_KEY"] = settings.secret_key.get_secret_value()
    # IPPROTO_TCP named: asyncio sets TCP_NODELAY only on sockets whose proto says TCP, and without it
    # Nagle's algorithm holds a response's body behind its headers until the client's delayed ACK (40 ms).
    sock = socket.socket(socket.AF_INET6 if ":" in settings.host else socket.AF_INET, socket.SOCK_STREAM,
                         socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((settings.host, settings.port))
    sock.listen(2048)
    sock.set_inheritable(True)
    context = multiprocessing.get_context("spawn")  # a clean interpreter: no pooled connections or threads copied
    stopping = threading.Event()

    def stop(signum, frame) -> None:
        stopping.set()

    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    children: list[tuple[multiprocessing.process.BaseProcess, float]] = []

    def start() -> tuple[multiprocessing.process.BaseProcess, float]:
        child = context.Process(target=_worker, args=(sock, log_level, os.getpid()), daemon=False)
        child.start()
        return child, time.monotonic()

    try:
        children = [start() for _ in range(processes)]
        if on_ready is not None:
            on_ready()
        while not stopping.wait(0.5):
            for index, (child, started) in enumerate(children):
                if child.is_alive() or stopping.is_set():
                    continue
                if child.exitcode > 0 and time.monotonic() - started < STARTUP_GRACE_S:  # not killed: it failed
                    raise ServerProcessFailed(f"a server process ended {time.monotonic() - started:.0f} s after it "
                                              f"started (exit {child.exitcode}); see its messages above")
                log.warning("server process %s ended (exit %s); starting another", child.pid, child.exitcode)
                children[index] = start()
    finally:
        for child, _ in children:
            if child.is_alive():
                os.kill(child.pid, signal.SIGTERM)  # each finishes its open requests and shuts down
        deadline = time.monotonic() + 30
        for child, _ in children:
            child.join(max(0.1, deadline - time.monotonic()))
            if child.is_alive():
                child.kill()
                child.join()
        sock.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
