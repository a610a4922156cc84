"""Calibrations: files written by paintlab's own writers uploaded as versions per rig and kind, the one in
force at a date, old versions kept, downloads byte for byte, bad files refused with the reason."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from carpaint.geometric import CameraModel, DomeCalibration
from carpaint.radiometric import ResponseCurve, save_responses


@pytest.fixture
def rig_id(api) -> int:
    return api.client.post("/api/v1/rigs", json={"name": "dome-1", "daemon_host": "127.0.0.1", "daemon_port": 7020},
                           headers=api.as_admin()).json()["id"]


def geometry_json(tmp_path, rms_px=(0.2, 0.3, 0.9)) -> bytes:
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    cameras = {f"c{n:03d}": CameraModel(f"c{n:03d}", K, np.zeros(5), np.eye(3), np.array([0, 0, 0.64 + n]),
                                        (640, 480), rms, 8, "poor" if rms > 0.5 else "ok")
               for n, rms in enumerate(rms_px)}
    calibration = DomeCalibration(cameras, {"c099": "board seen in 2 poses"}, K, np.zeros(5), (640, 480))
    return calibration.save(tmp_path / "geometry.json").read_bytes()


def response_json(tmp_path, noise_dn=(1.5, 2.5)) -> bytes:
    ramp = np.linspace(0, 1, 4096)
    curves = {f"c{n:03d}": ResponseCurve(f"c{n:03d}", "debevec", np.stack([ramp] * 3), 4000 + n, noise)
              for n, noise in enumerate(noise_dn)}
    save_responses(tmp_path / "response.json", curves)
    return (tmp_path / "response.json").read_bytes()


def upload(api, rig_id, kind, content, valid_from=None, role="technician"):
    query = f"kind={kind}" + (f"&valid_from={valid_from}" if valid_from else "")
    return api.client.post(f"/api/v1/rigs/{rig_id}/calibrations?{query}", content=content,
                           headers=api.headers(role, **{"Content-Type": "application/json"}))


def test_an_upload_is_stored_summarised_and_downloadable(api, rig_id, tmp_path):
    content = geometry_json(tmp_path)
    response = upload(api, rig_id, "geometric", content, "2025-12-01T08:00:00Z")
    assert response.status_code == 201, response.text
    row = response.json()
    assert response.headers["Location"] == f"/api/v1/calibrations/{row['id']}"
    assert (row["rig_id"], row["kind"], row["version"]) == (rig_id, "geometric", 1)
    assert row["valid_from"] == "2025-12-01T08:00:00Z" and row["sha256"] == hashlib.sha256(content).hexdigest()
    assert row["summary"] == {"format": "paintlab-geometry", "version": 1, "cameras": 3, "failed_cameras": ["c099"],
                              "flagged_cameras": ["c002"], "median_reprojection_rms_px": 0.3,
                              "max_reprojection_rms_px": 0.9, "image_size": [640, 480]}
    assert api.client.get(f"/api/v1/calibrations/{row['id']}", headers=api.headers("viewer")).json() == row
    download = api.client.get(f"/api/v1/calibrations/{row['id']}/content", headers=api.headers("viewer"))
    assert download.status_code == 200 and download.content == content
    assert download.headers["ETag"] == f'"{row["sha256"]}"'

    radiometric = upload(api, rig_id, "radiometric", response_json(tmp_path)).json()
    assert radiometric["version"] == 1  # versions count per kind
    assert radiometric["summary"] == {"format": "paintlab-response", "version": 1, "cameras": 2, "method": "debevec",
                                      "max_noise_dn": 2.5, "min_saturation_dn": 4000}


def test_the_calibration_in_force_is_the_latest_valid_from_not_after_the_date(api, rig_id, tmp_path):
    dates = ["2025-12-01T00:00:00Z", "2025-12-10T00:00:00Z", "2025-12-05T00:00:00Z"]  # v3 is back-dated
    rows = [upload(api, rig_id, "geometric", geometry_json(tmp_path, rms_px=(0.1 * (n + 1),)), d).json()
            for n, d in enumerate(dates)]
    assert [r["version"] for r in rows] == [1, 2, 3]

    def in_force(at: str | None, kind="geometric"):
        return api.client.get(f"/api/v1/rigs/{rig_id}/calibrations/in-force", headers=api.headers("viewer"),
                              params={"kind": kind, **({"at": at} if at else {})})

    assert in_force("2025-12-01T00:00:00Z").json()["version"] == 1  # valid_from itself is included
    assert in_force("2025-12-04T23:59:59Z").json()["version"] == 1
    assert in_force("2025-12-07T12:00:00").json()["version"] == 3  # no offset: UTC
    assert in_force("2025-12-07T12:00:00+01:00").json()["version"] == 3
    assert in_force("2025-12-10T00:00:00Z").json()["version"] == 2
    assert in_force(None).json()["version"] == 2  # now
    before = in_force("2025-11-30T00:00:00Z")
    assert before.status_code == 404 and "no geometric calibration in force" in before.json()["error"]["message"]
    assert in_force(None, kind="radiometric").status_code == 404
    assert in_force(None, kind="thermal").status_code == 422
    assert in_force("0001-01-01T00:00:00+01:00").status_code == 422  # before year 1 in UTC

    listed = api.client.get(f"/api/v1/rigs/{rig_id}/calibrations?kind=geometric", headers=api.headers("viewer"))
    assert [r["version"] for r in listed.json()["items"]] == [1, 2, 3]  # old versions are kept
    assert listed.json()["total"] == 3
    newest = api.client.get(f"/api/v1/rigs/{rig_id}/calibrations?kind=geometric&limit=1&offset=2",
                            headers=api.headers("viewer")).json()
    assert [r["version"] for r in newest["items"]] == [3] and (newest["total"], newest["limit"]) == (3, 1)
    assert api.client.get(f"/api/v1/rigs/{rig_id}/calibrations?kind=radiometric",
                          headers=api.headers("viewer")).json() == {"items": [], "total": 0, "limit": 50, "offset": 0}


@pytest.mark.parametrize("kind, content, message", [
    ("geometric", b"{not json", "not JSON"),
    ("geometric", b"[1, 2]", "a paintlab-geometry file"),
    ("radiometric", b'{"format": "paintlab-geometry", "version": 1, "cameras": []}', "paintlab-response"),
    ("geometric", b'{"format": "paintlab-geometry", "version": 7, "cameras": []}', "version 7 is not supported"),
    ("geometric", b'{"format": "paintlab-geometry", "version": 1, "cameras": {}}', "'cameras' must be a list"),
    ("radiometric", b'{"format": "paintlab-response", "version": 1, "cameras": []}', "'cameras' must be an object"),
    ("geometric", b'{"format": "paintlab-geometry", "version": 1, "cameras": [{"id": "c0", "rms_px": NaN}]}',
     "NaN is not a JSON number"),
    ("geometric", b'{"format": "paintlab-geometry", "version": 1, "cameras": [{"id": "c0", "rms_px": 1e999}]}',
     "not a finite number"),
])
def test_bad_files_are_refused_with_the_reason_and_nothing_is_stored(api, rig_id, kind, content, message):
    response = upload(api, rig_id, kind, content)
    assert response.status_code == 422 and message in response.json()["error"]["message"], response.text
    assert api.client.get(f"/api/v1/rigs/{rig_id}/calibrations", headers=api.headers("viewer")).json()["total"] == 0


def test_uploads_need_rig_control_and_a_real_rig(api, rig_id, tmp_path):
    content = response_json(tmp_path)
    assert upload(api, rig_id, "radiometric", content, role="viewer").status_code == 403
    assert upload(api, rig_id, "radiometric", content, role="designer").status_code == 403
    assert upload(api, 999999, "radiometric", content).status_code == 404
    assert api.client.get("/api/v1/calibrations/999999", headers=api.headers("viewer")).status_code == 404
