"""Live events over a real uvicorn server on a free port: replay from Last-Event-ID, channel filtering,
live delivery, keep-alive, disconnects, 50 clients on one poller, shutdown, auth; the bus and pruning."""

from __future__ import annotations

import datetime as dt
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import live_server as live_servers
import pytest
from sqlalchemy import func, select, update

from paintlab.net import free_port
from server import auth
from server.app import create_app
from store import db
from store.event_settings import EventSettings
from store.events import EventError, parse_channels, prune_events, publish
from store.models import Event

REPO = Path(__file__).resolve().parents[2]
URL = "/api/v1/events"


@dataclass
class Sse:
    id: str | None = None
    event: str | None = None
    data: dict | None = None
    comments: list[str] = field(default_factory=list)


class SseReader:
    """Reads an SSE stream on a thread and hands parsed events (and comment-only blocks) to a queue."""

    def __init__(self, client: httpx.Client, url: str, **kwargs):
        self.items: queue.Queue[Sse | BaseException | None] = queue.Queue()
        self._stream = client.stream("GET", url, **kwargs)
        self.response = self._stream.__enter__()
        self._thread = threading.Thread(target=self._read, daemon=True)
        if self.response.status_code == 200:
            self._thread.start()

    def _read(self) -> None:
        current = Sse()
        try:
            for line in self.response.iter_lines():
                if line == "":
                    self.items.put(current)
                    current = Sse()
                elif line.startswith(":"):
                    current.comments.append(line[1:].strip())
                else:
                    name, _, value = line.partition(":")
                    value = value.removeprefix(" ")
                    if name == "data":
                        current.data = json.loads(value)
                    elif name in ("id", "event"):
                        setattr(current, name, value)
            self.items.put(None)  # the server ended the stream
        except BaseException as error:  # noqa: BLE001 - handed to the test
            self.items.put(error)

    def next(self, timeout_s: float = 5.0, *, events_only: bool = True) -> Sse | None:
        deadline = time.monotonic() + timeout_s
        while True:
            item = self.items.get(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(item, BaseException):
                raise item
            if item is None or not events_only or item.id is not None or item.event is not None:
                return item

    def events(self, n: int, timeout_s: float = 5.0) -> list[Sse]:
        return [self.next(timeout_s) for _ in range(n)]

    def assert_quiet(self, wait_s: float = 0.5) -> None:
        try:
            item = self.next(wait_s)
        except queue.Empty:
            return
        raise AssertionError(f"unexpected event {item}")

    def close(self) -> None:
        self._stream.__exit__(None, None, None)


@dataclass
class Live:
    url: str
    app: object
    keys: dict[str, str]
    engine: object

    def headers(self, role: str = "viewer", **extra: str) -> dict[str, str]:
        return {"X-API-Key": self.keys[role], **extra}

    def open(self, channels: str, role: str = "viewer", **kwargs) -> SseReader:
        params = {"channels": channels, **kwargs.pop("params", {})}
        reader = SseReader(self.client, f"{self.url}{URL}", params=params,
                           headers=self.headers(role, **kwargs.pop("headers", {})), **kwargs)
        self.readers.append(reader)
        return reader

    def publish(self, channel: str, type: str = "state", **data) -> int:
        with db.session_scope(self.engine) as session:
            return publish(session, channel, type, data).id

    @property
    def hub(self):
        return self.app.state.events


@pytest.fixture
def live(api, settings, engine) -> Iterator[Live]:
    """The app under uvicorn on a thread, on a free port; quick polls and keep-alives."""
    app = create_app(settings, engine=engine)
    app.state.event_settings = EventSettings(poll_s=0.05, keepalive_s=0.4, gap_timeout_s=3)
    live_server = live_servers.start(app)
    state = Live(url=live_server.url, app=app, keys=api.keys, engine=engine)
    state.readers = []
    with httpx.Client(timeout=httpx.Timeout(10.0)) as client:
        state.client = client
        yield state
        app.state.events.shutdown_threadsafe()  # as a signal would: streams end, uvicorn can stop
        live_server.stop()
        for reader in state.readers:
            reader.close()
    assert not live_server.thread.is_alive(), "uvicorn did not stop with streams open"


def _wait(predicate, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.02)


def _without_time(data: dict) -> dict:
    """An event's data less its ``at`` (the publish time, checked by its own test)."""
    return {k: v for k, v in data.items() if k != "at"}


# ------------------------------------------------------------------ replay and live delivery


def test_replay_from_last_event_id_header_then_live(live):
    ids = [live.publish("rig:1", "state", step=i) for i in range(5)]
    live.publish("rig:2", "state", step=99)  # another rig: not ours
    job = live.publish("jobs", "job", job_id=7, state="running")
    reader = live.open("rig:1,jobs", headers={"Last-Event-ID": str(ids[1])})
    assert reader.response.headers["content-type"].startswith("text/event-stream")
    replay = reader.events(4)
    assert [int(e.id) for e in replay] == [ids[2], ids[3], ids[4], job]
    assert [e.data.get("step") for e in replay[:3]] == [2, 3, 4]
    assert replay[3].event == "job" and _without_time(replay[3].data) == {"channel": "jobs", "job_id": 7,
                                                                         "state": "running"}
    assert replay[0].event == "state" and replay[0].data["channel"] == "rig:1"
    live.publish("rig:2", "state", step=100)
    new = live.publish("rig:1", "progress", fraction=0.5)
    event = reader.next()
    assert (int(event.id), event.event, _without_time(event.data)) == (new, "progress", {"channel": "rig:1",
                                                                                         "fraction": 0.5})
    reader.assert_quiet()


def test_each_event_carries_the_time_it_was_published(live):
    before = dt.datetime.now(dt.UTC)
    replayed = live.publish("rig:3", "state", step=1)
    reader = live.open("rig:3", params={"last_event_id": replayed - 1})
    live_one = live.publish("rig:3", "state", step=2)
    events = [reader.next(), reader.next()]
    after = dt.datetime.now(dt.UTC)
    assert [int(e.id) for e in events] == [replayed, live_one]
    for event in events:  # a replayed event keeps its own time, not the time it was sent again
        at = dt.datetime.fromisoformat(event.data["at"])
        assert at.utcoffset() == dt.timedelta(0) and before - dt.timedelta(seconds=1) <= at <= after


def test_replay_from_query_parameter_for_a_first_connect(live):
    first = live.publish("measurement:5", "state", state="capturing")
    second = live.publish("measurement:5", "state", state="processing")
    reader = live.open("measurement:5", params={"last_event_id": first})
    assert int(reader.next().id) == second
    reader.assert_quiet()


def test_without_last_event_id_only_new_events_arrive(live):
    live.publish("jobs", "job", job_id=1)
    reader = live.open("jobs")
    first = reader.next(events_only=False)
    assert first.comments and first.comments[0].startswith("streaming jobs")  # the stream is open
    reader.assert_quiet()
    new = live.publish("jobs", "job", job_id=2)
    assert int(reader.next().id) == new


def test_channel_wildcard_and_filtering(live):
    reader = live.open("rig:*")
    reader.next(events_only=False)
    live.publish("measurement:1", "state")
    a = live.publish("rig:1", "state")
    live.publish("jobs", "job")
    b = live.publish("rig:22", "state")
    assert [int(e.id) for e in reader.events(2)] == [a, b]
    reader.assert_quiet()


def test_keep_alive_comments_on_an_idle_stream(live):
    reader = live.open("rig:1")
    reader.next(events_only=False)  # the opening comment
    idle = reader.next(3, events_only=False)
    assert idle.id is None and idle.comments == ["keep-alive"]


def test_each_client_gets_events_once_across_replay_and_live(live):
    ids = [live.publish("jobs", "job", n=i) for i in range(3)]
    reader = live.open("jobs", params={"last_event_id": 0})
    more = [live.publish("jobs", "job", n=i) for i in range(3, 6)]
    got = [int(e.id) for e in reader.events(6)]
    assert got == ids + more
    reader.assert_quiet()


@pytest.mark.parametrize("backend", ["postgresql"], indirect=True)
def test_an_event_that_commits_late_still_arrives(live):
    """PostgreSQL hands out ids at insert and shows rows at commit: a slow transaction's event is not lost."""
    reader = live.open("rig:1")
    reader.next(events_only=False)
    slow = db.session_factory(live.engine)()
    try:
        late = publish(slow, "rig:1", "state", {"order": "first-inserted"})  # id taken, not committed
        early = live.publish("rig:1", "state", order="second-inserted")
        assert early > late.id
        assert int(reader.next().id) == early
        slow.commit()
        event = reader.next()
        assert int(event.id) == late.id and event.data["order"] == "first-inserted"
    finally:
        slow.close()


# ------------------------------------------------------------------ connections


def test_disconnect_removes_the_subscriber_and_stops_the_poller(live):
    reader = live.open("rig:1")
    reader.next(events_only=False)
    assert live.hub.subscriber_count == 1 and live.hub.polling
    reader.close()
    _wait(lambda: live.hub.subscriber_count == 0)
    _wait(lambda: not live.hub.polling)
    again = live.open("rig:1")  # the poller starts again for the next client
    again.next(events_only=False)
    new = live.publish("rig:1", "state")
    assert int(again.next().id) == new


def test_fifty_clients_share_one_poller(live):
    readers = [live.open("jobs" if i % 2 else "rig:1") for i in range(50)]
    for reader in readers:
        reader.next(events_only=False)
    assert live.hub.subscriber_count == 50
    job, rig = live.publish("jobs", "job"), live.publish("rig:1", "state")
    for i, reader in enumerate(readers):
        assert int(reader.next(10).id) == (job if i % 2 else rig)
    for reader in readers:
        reader.close()
    _wait(lambda: live.hub.subscriber_count == 0)


def test_streams_end_when_the_server_shuts_down(live):
    reader = live.open("rig:1")
    reader.next(events_only=False)
    live.hub.shutdown_threadsafe()
    assert reader.next(5, events_only=False) is None  # the server ended the stream
    response = live.client.get(f"{live.url}{URL}", params={"channels": "rig:1"}, headers=live.headers())
    assert response.status_code == 503 and "shutting down" in response.json()["error"]["message"]


def test_paintlab_serve_stops_on_sigterm_with_streams_open(api, settings, tmp_path):
    port = free_port()
    env = {**os.environ, "PAINTLAB_DATABASE_URL": settings.database_url, "PAINTLAB_DATA_DIR": str(tmp_path),
           "PAINTLAB_PORT": str(port), "PAINTLAB_ENVIRONMENT": "test"}
    process = subprocess.Popen([sys.executable, "-m", "paintlab.cli", "serve"], cwd=REPO, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while True:
            try:
                if httpx.get(f"{url}/api/v1/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline and process.poll() is None, process.stdout.read() if \
                process.poll() is not None else "server did not come up"
            time.sleep(0.1)
        with httpx.Client(timeout=10) as client:
            readers = [SseReader(client, f"{url}{URL}", params={"channels": "jobs"},
                                 headers={"X-API-Key": api.keys["viewer"]}) for _ in range(3)]
            for reader in readers:
                reader.next(events_only=False)
            started = time.monotonic()
            process.send_signal(signal.SIGTERM)
            for reader in readers:
                assert reader.next(8, events_only=False) is None
            # uvicorn re-raises the signal once it has shut down cleanly, so the status is -SIGTERM
            assert process.wait(10) in (0, -signal.SIGTERM)
            assert time.monotonic() - started < 15
            output = process.stdout.read()
            assert "Traceback" not in output and "graceful shutdown exceeded" not in output, output
            for reader in readers:
                reader.close()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


# ------------------------------------------------------------------ auth and validation


def test_a_credential_is_required(live):
    response = live.client.get(f"{live.url}{URL}", params={"channels": "rig:1"})
    assert response.status_code == 401 and response.json()["error"]["code"] == "unauthenticated"
    response = live.client.get(f"{live.url}{URL}", params={"channels": "rig:1"},
                               headers={"X-API-Key": "pl_00000000_nope"})
    assert response.status_code == 401


def test_the_scope_materials_read_is_required(live):
    with db.session_scope(live.engine) as session:
        user = auth.get_or_create_user(session, name="runner", role="technician")
        key = auth.create_api_key(session, owner=user, name="jobs only", scopes=["jobs:run"])[1]
    response = live.client.get(f"{live.url}{URL}", params={"channels": "rig:1"}, headers={"X-API-Key": key})
    assert response.status_code == 403 and "materials:read" in response.json()["error"]["message"]
    bearer = live.open("rig:1", headers={"Authorization": f"Bearer {live.keys['designer']}"})
    assert bearer.response.status_code == 200


@pytest.mark.parametrize(("params", "headers", "needle"), [
    ({"channels": "Rig:1"}, {}, "bad channel"),
    ({"channels": "bogus"}, {}, "bad channel 'bogus': one of rig:<id>"),  # a stream that would never deliver
    ({"channels": "materials:1"}, {}, "bad channel 'materials:1'"),
    ({"channels": "rig:abc"}, {}, "takes a number"),
    ({"channels": "rig:1,jobs:3"}, {}, "jobs has no key"),
    ({"channels": ",,"}, {}, "at least one channel"),
    ({"channels": ",".join(f"rig:{i}" for i in range(21))}, {}, "at most 20"),
    ({"channels": "rig:1"}, {"Last-Event-ID": "abc"}, "Last-Event-ID"),
    ({"channels": "rig:1", "last_event_id": "-1"}, {}, "last_event_id"),
    ({}, {}, "channels"),
])
def test_bad_requests_are_json_422(live, params, headers, needle):
    response = live.client.get(f"{live.url}{URL}", params=params, headers=live.headers(**headers))
    assert response.status_code == 422, response.text
    assert needle in response.json()["error"]["message"]


# ------------------------------------------------------------------ the bus


def test_publish_validates_channel_type_and_payload(engine):
    with db.session_scope(engine) as session:
        for channel in ("Rig:1", "rig:*", "", "rig:1:2", "x" * 40):
            with pytest.raises(EventError, match="bad channel"):
                publish(session, channel, "state", {})
        with pytest.raises(EventError, match="bad event type"):
            publish(session, "rig:1", "two words", {})
        with pytest.raises(EventError, match="finite"):
            publish(session, "rig:1", "state", {"x": float("nan")})
        with pytest.raises(EventError, match="JSON"):
            publish(session, "rig:1", "state", {"x": object()})
        row = publish(session, "rig:1", "state", {"x": 1})
        assert row.id is not None and row.created_at.tzinfo is not None
    assert parse_channels(" jobs, rig:1,jobs ") == ("jobs", "rig:1")


def test_prune_deletes_old_events_but_keeps_the_newest(engine):
    with db.session_scope(engine) as session:
        ids = [publish(session, "jobs", "job", {"n": i}).id for i in range(4)]
    old = db.utcnow() - dt.timedelta(days=8)
    with engine.begin() as connection:
        connection.execute(update(Event).where(Event.id.in_(ids[:3])).values(created_at=old))
    with db.session_scope(engine) as session:
        assert prune_events(session, older_than=dt.timedelta(days=7)) == 3
        assert list(session.scalars(select(Event.id))) == [ids[3]]
        # everything old: the newest stays, so ids never restart
        session.execute(update(Event).values(created_at=old))
        assert prune_events(session, older_than=dt.timedelta(days=7)) == 0
        assert session.scalar(select(func.count(Event.id))) == 1
        assert publish(session, "jobs", "job", {}).id > ids[3]


def test_without_the_lifespan_the_stream_is_a_clear_503(api, settings, engine):
    from fastapi.testclient import TestClient

    client = TestClient(create_app(settings, engine=engine))  # not entered: no lifespan, no hub
    response = client.get(URL, params={"channels": "jobs"}, headers={"X-API-Key": api.keys["viewer"]})
    assert response.status_code == 503 and "not running" in response.json()["error"]["message"]
