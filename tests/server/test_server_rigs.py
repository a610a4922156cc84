"""Rigs: admins create and change them, readers list them; the status asks the real daemon, with a deadline."""

from __future__ import annotations

import socket
import threading
import time

import pytest
from rig_processes import InProcessRig

from paintlab.net import free_port
from rig_driver.registers import Interlock

DOME = {"name": "dome-1", "daemon_host": "127.0.0.1", "daemon_port": 7020, "simulated": True, "notes": "demo"}


def test_admins_create_change_and_delete_rigs_readers_see_them(api):
    created = api.client.post("/api/v1/rigs", json=DOME, headers=api.as_admin())
    assert created.status_code == 201
    rig = created.json()
    assert created.headers["Location"] == f"/api/v1/rigs/{rig['id']}"
    assert {k: rig[k] for k in DOME} == DOME
    assert api.client.post("/api/v1/rigs", json=DOME, headers=api.headers("technician")).status_code == 403
    assert api.client.get("/api/v1/rigs", headers=api.headers("viewer")).json() == {
        "items": [rig], "total": 1, "limit": 50, "offset": 0}
    assert api.client.get(f"/api/v1/rigs/{rig['id']}", headers=api.headers("technician")).json() == rig

    duplicate = api.client.post("/api/v1/rigs", json=DOME, headers=api.as_admin())
    assert duplicate.status_code == 409 and "exists already" in duplicate.json()["error"]["message"]
    changed = api.client.patch(f"/api/v1/rigs/{rig['id']}", json={"daemon_port": 7021}, headers=api.as_admin())
    assert changed.status_code == 200 and changed.json()["daemon_port"] == 7021 and changed.json()["name"] == "dome-1"
    assert api.client.patch(f"/api/v1/rigs/{rig['id']}", json={"daemon_port": 7022},
                            headers=api.headers("technician")).status_code == 403
    assert api.client.patch(f"/api/v1/rigs/{rig['id']}", json={"name": None},
                            headers=api.as_admin()).status_code == 422

    assert api.client.delete(f"/api/v1/rigs/{rig['id']}", headers=api.headers("technician")).status_code == 403
    assert api.client.delete(f"/api/v1/rigs/{rig['id']}", headers=api.as_admin()).status_code == 204
    assert api.client.get(f"/api/v1/rigs/{rig['id']}", headers=api.as_admin()).status_code == 404


@pytest.mark.parametrize("body, field", [({**DOME, "daemon_port": 0}, "daemon_port"),
                                         ({**DOME, "daemon_host": "tcp://x:1"}, "daemon_host"),
                                         ({**DOME, "name": ""}, "name"),
                                         ({**DOME, "colour": "red"}, "colour")])
def test_bad_rig_bodies_are_refused(api, body, field):
    response = api.client.post("/api/v1/rigs", json=body, headers=api.as_admin())
    assert response.status_code == 422 and field in response.json()["error"]["message"]


def test_a_rig_with_history_cannot_be_deleted(api, sample_materials):
    rig = api.client.post("/api/v1/rigs", json={**DOME, "daemon_port": free_port()}, headers=api.as_admin()).json()
    material = api.client.post("/api/v1/materials", json=sample_materials["red"], headers=api.as_admin()).json()
    api.client.post("/api/v1/measurements", json={"material_id": material["id"], "rig_id": rig["id"]},
                    headers=api.headers("technician"))  # fails (nothing listens) but is kept
    refused = api.client.delete(f"/api/v1/rigs/{rig['id']}", headers=api.as_admin())
    assert refused.status_code == 409 and "kept" in refused.json()["error"]["message"]


def test_status_reports_the_daemon_state_and_its_interlocks(api, tmp_path, sample_materials):
    rig_daemon = InProcessRig(tmp_path, cameras=4, timing_scale=0.3)
    try:
        rig = api.client.post("/api/v1/rigs", json={**DOME, "daemon_port": rig_daemon.port},
                              headers=api.as_admin()).json()
        idle = api.client.get(f"/api/v1/rigs/{rig['id']}/status", headers=api.headers("viewer"))
        assert idle.status_code == 200
        assert idle.json() == {"rig_id": rig["id"], "daemon": f"127.0.0.1:{rig_daemon.port}", "state": "idle",
                               "done": None, "total": None, "interlocks": [], "message": None,
                               "last_event": {"event": "state", "state": "idle"}, "last_report": None}
        material = api.client.post("/api/v1/materials", json=sample_materials["red"], headers=api.as_admin()).json()
        assert api.client.post("/api/v1/measurements", json={"material_id": material["id"], "rig_id": rig["id"]},
                               headers=api.headers("technician")).status_code == 201
        rig_daemon.call(rig_daemon.controller.trip, Interlock.DOOR_OPEN)
        deadline = time.monotonic() + 20
        while (status := api.client.get(f"/api/v1/rigs/{rig['id']}/status",
                                        headers=api.headers("viewer")).json())["state"] != "suspended":
            assert time.monotonic() < deadline, status
            time.sleep(0.05)
        assert status["interlocks"] == ["DOOR_OPEN"] and status["last_event"]["reason"] == "DOOR_OPEN"
        rig_daemon.call(rig_daemon.controller.clear, Interlock.DOOR_OPEN)
        while (status := api.client.get(f"/api/v1/rigs/{rig['id']}/status",
                                        headers=api.headers("viewer")).json())["state"] == "suspended":
            assert time.monotonic() < deadline, status
            time.sleep(0.05)
        assert status["interlocks"] == []
    finally:
        rig_daemon.stop()


def test_status_of_a_daemon_that_is_down_is_a_clear_503(api):
    port = free_port()
    rig = api.client.post("/api/v1/rigs", json={**DOME, "daemon_port": port}, headers=api.as_admin()).json()
    response = api.client.get(f"/api/v1/rigs/{rig['id']}/status", headers=api.headers("viewer"))
    assert response.status_code == 503 and response.headers["Retry-After"] == "5"
    assert response.json()["error"]["code"] == "rig_unreachable"
    assert response.json()["error"]["message"].startswith(f"the rig daemon at 127.0.0.1:{port} does not answer")


def test_status_of_a_daemon_that_never_replies_is_a_504_within_the_deadline(api):
    listener = socket.create_server(("127.0.0.1", 0))  # accepts connections, never says a word
    accepted: list[socket.socket] = []
    threading.Thread(target=lambda: accepted.append(listener.accept()[0]), daemon=True).start()
    try:
        port = listener.getsockname()[1]
        rig = api.client.post("/api/v1/rigs", json={**DOME, "daemon_port": port}, headers=api.as_admin()).json()
        began = time.monotonic()
        response = api.client.get(f"/api/v1/rigs/{rig['id']}/status", headers=api.headers("viewer"))
        assert time.monotonic() - began < api.settings.rig_timeout_s + 2
        assert response.status_code == 504 and response.json()["error"]["code"] == "rig_timeout"
        assert f"the rig daemon at 127.0.0.1:{port} does not answer" in response.json()["error"]["message"]
    finally:
        for conn in accepted:
            conn.close()
        listener.close()
