"""Redis restarted under the RQ backend: a private ``redis-server`` (no persistence), stopped and
started again while jobs run and while jobs are submitted. Nothing is lost: the running job
ends on its worker (the record is in the database), a job submitted while Redis was down
stays queued and is re-sent once Redis answers, and the workers reconnect."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time

import pytest

from paintlab.net import free_port
from store.models import Job
from workers import queue
from workers.config import worker_settings


class PrivateRedis:
    def __init__(self, port: int, directory):
        self.port, self.directory, self.proc = port, directory, None

    def start(self) -> None:
        self.proc = subprocess.Popen(["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no", "--dir", str(self.directory)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        end = time.monotonic() + 10
        while time.monotonic() < end:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not start")

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()


@pytest.fixture
def private_redis(env, tmp_path, monkeypatch):
    if shutil.which("redis-server") is None:
        if os.environ.get("CI"):
            pytest.fail("redis-server is required under CI")
        pytest.skip("redis-server is not installed")
    redis = PrivateRedis(free_port(), tmp_path)
    redis.start()
    url = f"redis://127.0.0.1:{redis.port}/0"
    monkeypatch.setenv("PAINTLAB_REDIS_URL", url)
    worker_settings.cache_clear()
    env["PAINTLAB_REDIS_URL"] = url
    yield redis
    if redis.proc.poll() is None:
        redis.kill()


def _job(sessions, job_id) -> Job:
    with sessions() as session:
        return session.get(Job, job_id)


def test_nothing_is_lost_when_redis_restarts(private_redis, sessions, start_worker, wait_for):
    with sessions() as session:
        running = queue.submit(session, "diag.sleep", {"seconds": 3.0, "steps": 15, "test": "redis running"})
    start_worker(1)
    wait_for(lambda: _job(sessions, running.id).state == "running", 60, "the job to start")
    private_redis.kill()
    with sessions() as session:  # submitted while Redis is down: recorded, not lost
        waiting = queue.submit(session, "diag.sleep", {"seconds": 0.2, "steps": 2, "test": "redis down"})
        assert waiting.state == "queued"
    done = wait_for(lambda: (j := _job(sessions, running.id)).state in queue.FINAL_STATES and j, 60,
                    "the running job to end without Redis")
    assert done.state == "succeeded" and done.attempts == 1
    private_redis.start()  # empty: the message of the waiting job is nowhere
    finished = wait_for(lambda: (j := _job(sessions, waiting.id)).state in queue.FINAL_STATES and j, 90,
                        "the job submitted while Redis was down to be re-sent and run")
    assert finished.state == "succeeded" and finished.worker.startswith("rq:")
