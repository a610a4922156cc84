"""A real rig daemon for the server's tests: ``paintlab rig sim`` and ``paintlab rig daemon`` as processes.

The simulated controller serves Modbus TCP, the virtual cameras write frames into a
spool, and the daemon listens for JSON lines on a free port, exactly as in production
(``docs/rig-daemon.md``). ``RigProcesses.freeze()`` / ``thaw()`` stop and continue the
daemon (SIGSTOP / SIGCONT): its socket stays open but nothing answers, which is what a
hung daemon looks like from the server.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from paintlab.net import free_port


def paintlab(*args: str) -> list[str]:
    return [sys.executable, "-m", "paintlab.cli", *args]


def _wait_for_line(proc: subprocess.Popen, needle: str, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if needle in line:
            return
        if not line and proc.poll() is not None:
            raise RuntimeError(f"{proc.args[3:5]} exited with status {proc.returncode} before saying {needle!r}")
    raise RuntimeError(f"{proc.args[3:5]} did not say {needle!r} within {timeout_s} s")


@dataclass
class RigProcesses:
    host: str
    port: int
    captures: Path
    sim: subprocess.Popen
    daemon: subprocess.Popen
    daemon_args: list[str] = field(default_factory=list)
    frozen: bool = field(default=False)

    def kill_daemon(self) -> None:
        """kill -9 the daemon (mid-capture, it leaves the journal as a crash does)."""
        self.daemon.kill()
        self.daemon.wait(timeout=10)
        self.daemon.stdout.close()

    def restart_daemon(self) -> None:
        self.daemon = _start_daemon(self.daemon_args)

    def freeze(self) -> None:
        os.kill(self.daemon.pid, signal.SIGSTOP)
        self.frozen = True

    def thaw(self) -> None:
        os.kill(self.daemon.pid, signal.SIGCONT)
        self.frozen = False

    def freeze_controller(self) -> None:
        """SIGSTOP the simulated dome: its Modbus socket stays open, nothing answers (a lost link)."""
        os.kill(self.sim.pid, signal.SIGSTOP)

    def thaw_controller(self) -> None:
        os.kill(self.sim.pid, signal.SIGCONT)

    def stop(self) -> None:
        self.thaw_controller()
        if self.frozen:
            self.thaw()
        for proc in (self.daemon, self.sim):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in (self.daemon, self.sim):
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
            if proc.stdout:
                proc.stdout.close()


def start_rig(tmp: Path, *, cameras: int = 4, timing_scale: float = 0.05,
              daemon_options: tuple[str, ...] = ()) -> RigProcesses:
    """A simulated dome and its daemon; ``stop()`` them when done."""
    modbus_port, daemon_port = free_port(), free_port()
    spool, captures = tmp / "spool", tmp / "captures"
    sim = subprocess.Popen(paintlab("rig", "sim", "--tcp", f"127.0.0.1:{modbus_port}", "--spool", str(spool),
                                    "--cameras", str(cameras), "--frame", "24x18", "--timing-scale", str(timing_scale)),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    daemon = None
    try:
        _wait_for_line(sim, "simulated dome")
        daemon_args = paintlab("rig", "daemon", "--controller", f"tcp://127.0.0.1:{modbus_port}", "--spool",
                               str(spool), "--cameras", str(cameras), "--captures", str(captures), "--listen",
                               f"127.0.0.1:{daemon_port}", *daemon_options)
        daemon = _start_daemon(daemon_args)
    except BaseException:
        for proc in (daemon, sim):
            if proc is not None:
                proc.kill()
                proc.wait(timeout=5)
        raise
    return RigProcesses("127.0.0.1", daemon_port, captures, sim, daemon, daemon_args)


def _start_daemon(args: list[str]) -> subprocess.Popen:
    daemon = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        _wait_for_line(daemon, "rig daemon listening")
    except BaseException:
        daemon.kill()
        daemon.wait(timeout=5)
        raise
    return daemon


class InProcessRig:
    """The simulated dome and a :class:`rig_driver.daemon.RigDaemon` in a thread of this process, on real sockets.

    For tests that must reach into the controller (``rig.call(rig.controller.trip, Interlock.DOOR_OPEN)``).
    """

    def __init__(self, tmp: Path, *, cameras: int = 4, timing_scale: float = 0.3):
        import asyncio
        import threading

        from simdome import running_dome

        from rig_driver.daemon import RigDaemon

        self.loop = asyncio.new_event_loop()
        self.host, self.port = "127.0.0.1", free_port()
        self.controller = None
        ready, self._stop = threading.Event(), None

        async def main():
            self._stop = asyncio.Event()
            async with running_dome(tmp, cameras=cameras, timing_scale=timing_scale) as dome:
                daemon = RigDaemon(dome.client, dome.cameras, tmp / "captures")
                server = await daemon.serve(self.host, self.port)
                self.controller = dome.controller
                ready.set()
                await self._stop.wait()
                if daemon.engine is not None:
                    daemon.engine.abort()
                    if daemon.run_task:
                        await daemon.run_task
                server.close()

        self.thread = threading.Thread(target=self.loop.run_until_complete, args=(main(),), daemon=True)
        self.thread.start()
        # The simulator starts its render processes first (forkserver children that import the science
        # stack and build the camera array): once 30 s were not enough late in the whole suite.
        if not ready.wait(90):
            raise RuntimeError("the in-process rig daemon did not start within 90 s")

    def call(self, fn, *args) -> None:
        self.loop.call_soon_threadsafe(fn, *args)

    def stop(self) -> None:
        self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(30)
