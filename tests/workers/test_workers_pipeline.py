"""The pipeline end to end on a small simulated session (40 cameras at 96 x 72, every third light),
through real ``paintlab worker`` processes: calibration from the session's captures, one job per
view and a reducer, fit, difference BTF, and the record (a FittedModel version, artifacts, the
measurement completed), then the compressed flake BTF and the previews (after the measurement
completed). Then a view that fails, the measurement's report, and its retry alone.

The end-to-end test runs on SQLite with the embedded backend, the failing view on PostgreSQL
with RQ on the real Redis (the production pair). Each runs once: the pipeline is slow, and
the queue tests already cover every database with every backend.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from sqlalchemy import func, select

from carpaint import bundle, compress, geometric, process, radiometric
from carpaint.raw_capture import RawCapture
from carpaint.render import envmap
from rig_driver.sim.session import simulate_session
from store.blobs import BlobStore
from store.models import Artifact, Calibration, Event, FittedModel, Job, Material, Measurement, Rig
from workers import pipeline, queue
from workers.files import get_directory

CAMERAS = 40  # the fewest dome positions with mirror pairs inside the sample (the gloss needs them)
FRAME = (96, 72)
LIGHTS = list(range(0, CAMERAS, 3))
RESOLUTION = [16, 16]


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("session")
    simulate_session(root, cameras=CAMERAS, frame_size=FRAME, texture_resolution=32, seed=3, lights=LIGHTS, poses=4)
    return root


def _backend(env) -> str:
    return "sqlite" if env["PAINTLAB_DATABASE_URL"].startswith("sqlite") else "postgresql"


def _measurement(sessions, capture: Path) -> tuple[int, int, int]:
    with sessions() as session:
        material = Material(name="Silver metallic (simulated)", paint_code="SIM1", tags=[])
        rig = Rig(name="simulated dome", daemon_host="127.0.0.1", daemon_port=7700, simulated=True)
        session.add_all([material, rig])
        session.flush()
        measurement = Measurement(material_id=material.id, rig_id=rig.id, state="processing",
                                  capture_path=str(capture), plan={"resolution": RESOLUTION})
        session.add(measurement)
        session.commit()
        return material.id, rig.id, measurement.id


def _run_until_idle(start_worker, processes: int = 2, timeout_s: float = 240) -> str:
    proc = start_worker(processes, burst=True)
    out, _ = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, out
    return out


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _assert_compressed_and_previews(session, blobs: BlobStore, jobs: list[Job], measurement: Measurement,
                                    tmp_path: Path) -> None:
    """The stages after the record: they started once the measurement was completed, and stored the
    compressed flake BTF (meeting the default budget) and a preview under each environment, with flakes."""
    compress_job = next(j for j in jobs if j.kind == "pipeline.compress")
    preview_job = next(j for j in jobs if j.kind == "pipeline.preview")
    record = next(j for j in jobs if j.kind == "pipeline.record")
    assert (compress_job.parent_id, preview_job.parent_id) == (record.id, compress_job.id)
    assert measurement.finished_at <= record.finished_at <= compress_job.created_at <= compress_job.started_at
    events = session.scalars(select(Event).where(Event.channel == f"measurement:{measurement.id}")
                             .order_by(Event.id)).all()
    completed = next(e.id for e in events if e.type == "measurement" and e.data.get("state") == "completed")
    after_record = {"pipeline.compress", "pipeline.preview"}
    later = {e.data["kind"] for e in events if e.type == "job" and e.id > completed}
    assert after_record <= later <= after_record | {"pipeline.record"}  # the record's own end comes just after
    assert not any(e.type == "job" and e.data["kind"] in after_record and e.id < completed for e in events)
    model_id = measurement.fitted_model_id
    rows = session.scalars(select(Artifact).where(Artifact.fitted_model_id == model_id,
                                                  Artifact.kind.in_(("compressed-btf", "render")))
                           .order_by(Artifact.id)).all()
    compressed = next(a for a in rows if a.kind == "compressed-btf")
    meta = compressed.metadata_
    assert meta["budget"] == compress.DEFAULT_BUDGET.to_json() and 0 < meta["relative_rms"] <= 0.05
    assert meta["layout"] == compress.DEFAULT_LAYOUT and meta["patch_texels"] == RESOLUTION
    assert 0 < meta["model_bytes"] and compressed.size_bytes > 0 and meta["views"] >= 30
    model = compress.open_compressed(get_directory(blobs, compressed.sha256, tmp_path / "compressed"))
    assert int(model.components.sum()) > 0 and model.shape[2:4] == tuple(RESOLUTION)
    renders = {a.metadata_["environment"]: a for a in rows if a.kind == "render"}
    assert set(renders) == set(envmap.ENVIRONMENTS)
    for environment, artifact in renders.items():
        assert (artifact.media_type, artifact.filename) == ("image/png", f"preview-{environment}.png")
        assert artifact.metadata_["flakes"] is True and artifact.metadata_["scene"] == "sphere"
        image = cv2.imread(str(blobs.path_for(artifact.sha256)))
        assert image.shape == (128, 128, 3) and image.max() > 0
    assert renders["sunny"].sha256 != renders["overcast"].sha256


def test_measurement_to_fitted_model_with_one_job_per_view(env, sessions, start_worker, session_dir, tmp_path):
    if _backend(env) != "sqlite":
        pytest.skip("the end-to-end pipeline runs once, on SQLite, embedded (the failing-view test: PostgreSQL, RQ)")
    material_id, rig_id, measurement_id = _measurement(sessions, session_dir)
    with sessions() as session:
        first = pipeline.submit_measurement(session, measurement_id)
        assert pipeline.submit_measurement(session, measurement_id).id == first.id
    _run_until_idle(start_worker)
    blobs = BlobStore(Path(env["PAINTLAB_DATA_DIR"]) / "blobs")
    with sessions() as session:
        measurement = session.get(Measurement, measurement_id)
        jobs = pipeline.measurement_jobs(session, measurement_id)
        assert measurement.state == "completed", measurement.error
        assert [j.state for j in jobs] == ["succeeded"] * len(jobs), [(j.kind, j.error) for j in jobs]
        kinds = [j.kind for j in jobs]
        prepare = next(j for j in jobs if j.kind == "pipeline.prepare")
        views = [j for j in jobs if j.kind == "pipeline.view"]
        assert len(views) == len(prepare.result["cameras"]) >= 30  # at 96 x 72 a few cameras miss the board
        left_out = {f"c{n:03d}" for n in range(CAMERAS)} - set(prepare.result["cameras"])
        assert all(any(line.startswith(f"{cam}: ") for line in prepare.result["skipped"]) for cam in left_out)
        assert {v.payload["camera"] for v in views} == set(prepare.result["cameras"])
        assert all(v.parent_id == prepare.id for v in views)
        assert kinds.count("pipeline.bundle") == kinds.count("pipeline.record") == 1
        # The calibration came from the session and is now the rig's, version 1 of each kind.
        calibrations = session.scalars(select(Calibration).where(Calibration.rig_id == rig_id)).all()
        assert sorted((c.kind, c.version) for c in calibrations) == [("geometric", 1), ("radiometric", 1)]
        assert all(c.job_id == first.id for c in calibrations)
        # The record: version 1, linked, with provenance and its artifacts in the blob store.
        model = session.get(FittedModel, measurement.fitted_model_id)
        assert (model.material_id, model.version, model.pipeline_version) == (material_id, 1, "1")
        inputs = {i["role"]: i["sha256"] for i in model.provenance["inputs"]}
        geometry = next(c for c in calibrations if c.kind == "geometric")
        assert inputs["geometry"] == geometry.sha256 and set(inputs) == {"bundle", "geometry", "response"}
        assert model.parameters["format"] == "paintlab-fit" and model.parameters["success"] is True
        diagnostics = model.diagnostics
        assert 0 < diagnostics["fit_error"] < 0.5 and diagnostics["lobes"] == model.parameters["lobe_count"]
        plotted = diagnostics["samples"]
        assert len(plotted["theta_h_rad"]) == len(plotted["model"]) == len(plotted["intensity"]) > 100
        assert {"S_d", "S_s"} <= set(plotted["set"])
        assert diagnostics["difference_btf"]["images"] > 0 and 0 < diagnostics["difference_btf"]["relative_rms"] < 1
        artifacts = {a.kind: a for a in session.scalars(select(Artifact).where(Artifact.material_id == material_id))}
        assert set(artifacts) == {"bundle", "fit-json", "other", "compressed-btf", "render"}
        assert artifacts["bundle"].sha256 == inputs["bundle"]
        for artifact in artifacts.values():
            assert _sha(blobs.path_for(artifact.sha256)) == artifact.sha256
        _assert_compressed_and_previews(session, blobs, jobs, measurement, tmp_path)
        assert json.loads(blobs.path_for(artifacts["fit-json"].sha256).read_bytes())["success"] is True
        states = [e.data.get("state") for e in session.scalars(select(Event).where(
            Event.channel == f"measurement:{measurement_id}", Event.type == "measurement").order_by(Event.id))]
        assert states[-1] == "completed" and "processing" in states
        job_count = session.scalar(select(func.count(Job.id)))
        # The fanned-out bundle equals the one-pass processing of the same capture and calibration.
        calibration_dir = tmp_path / "calibration"
        calibration_dir.mkdir()
        (calibration_dir / "g.json").write_bytes(blobs.path_for(geometry.sha256).read_bytes())
        response = next(c for c in calibrations if c.kind == "radiometric")
        (calibration_dir / "r.json").write_bytes(blobs.path_for(response.sha256).read_bytes())
        direct = tmp_path / "direct"
        process.process_capture(RawCapture(session_dir / "measurement"),
                                geometric.DomeCalibration.load(calibration_dir / "g.json"),
                                radiometric.load_responses(calibration_dir / "r.json"), direct,
                                resolution=tuple(RESOLUTION))
        fanned = bundle.open_bundle(get_directory(blobs, inputs["bundle"], tmp_path / "fanned"))
        one_pass = bundle.open_bundle(direct)
        assert [(r.camera, r.light) for r in fanned.images] == [(r.camera, r.light) for r in one_pass.images]
        for (_, a), (_, b) in zip(fanned.iter_images(), one_pass.iter_images(), strict=True):
            np.testing.assert_array_equal(a, b)
        # Submitting again changes nothing; a refit makes version 2; the same refit again does not.
        assert pipeline.submit_measurement(session, measurement_id).id == first.id
        assert session.scalar(select(func.count(Job.id))) == job_count
        refit = pipeline.refit(session, material_id)
    _run_until_idle(start_worker, 1)
    with sessions() as session:
        assert session.get(Job, refit.id).state == "succeeded"
        versions = session.scalars(select(FittedModel.version).where(FittedModel.material_id == material_id)
                                   .order_by(FittedModel.version)).all()
        assert versions == [1, 2]
        # the refit's version has its own compressed flake BTF and previews
        second = session.scalar(select(FittedModel).where(FittedModel.material_id == material_id,
                                                          FittedModel.version == 2))
        followed = session.scalars(select(Job).where(Job.material_id == material_id, Job.measurement_id.is_(None),
                                                     Job.kind.in_(("pipeline.compress", "pipeline.preview")))).all()
        assert sorted((j.kind, j.state, j.payload["fitted_model_id"]) for j in followed) == [
            ("pipeline.compress", "succeeded", second.id), ("pipeline.preview", "succeeded", second.id)]
        # (the same fit and difference BTF as version 1's: the record keeps those rows, on version 1)
        assert sorted(a.kind for a in session.scalars(select(Artifact).where(Artifact.fitted_model_id == second.id))
                      ) == ["compressed-btf", "render", "render"]
        assert pipeline.refit(session, material_id).id == refit.id
        assert session.get(Measurement, measurement_id).fitted_model_id == measurement.fitted_model_id


def test_a_failing_view_fails_the_measurement_and_is_retried_alone(rq_env, sessions, start_worker, session_dir,
                                                                    tmp_path):
    env = rq_env
    if _backend(env) != "postgresql":
        pytest.skip("the failing-view pipeline runs once, on PostgreSQL with RQ (the end-to-end test: SQLite, "
                    "embedded)")
    material_id, rig_id, measurement_id = _measurement(sessions, session_dir)
    # The rig's calibration in force (made here with carpaint directly), so the keys of the jobs
    # to come are known in advance: outputs are addressed by inputs.
    boards = sorted(session_dir.glob("led-board-*"))
    geometry_path, response_path = tmp_path / "geometry.json", tmp_path / "response.json"
    geometric.calibrate_from_captures([RawCapture(p) for p in boards]).save(geometry_path)
    radiometric.save_responses(response_path, radiometric.calibrate_responses(RawCapture(session_dir /
                                                                                         "exposure-series")))
    blobs = BlobStore(Path(env["PAINTLAB_DATA_DIR"]) / "blobs")
    with sessions() as session:
        from store.calibrations import CalibrationKind, add_calibration
        from store.db import utcnow

        rig = session.get(Rig, rig_id)
        for kind, path in ((CalibrationKind.geometric, geometry_path), (CalibrationKind.radiometric, response_path)):
            add_calibration(session, blobs=blobs, rig=rig, kind=kind, content=path.read_bytes(),
                            valid_from=utcnow().replace(year=2020))
        first = pipeline.submit_measurement(session, measurement_id)
    prepare_payload = {"measurement_id": measurement_id, "capture": str(session_dir), "resolution": RESOLUTION,
                       "geometry_sha256": _sha(geometry_path), "response_sha256": _sha(response_path),
                       "fit_options": {}, "pipeline": pipeline.PIPELINE_VERSION}
    prepare_key = queue.job_key("pipeline.prepare", prepare_payload)
    victim = "c005"
    view = {"measurement_id": measurement_id, "camera": victim, "capture": str(session_dir),
            "geometry_sha256": _sha(geometry_path), "response_sha256": _sha(response_path),
            "resolution": RESOLUTION, "pipeline": pipeline.PIPELINE_VERSION,
            "prepare_dir": str(Path(env["PAINTLAB_DATA_DIR"]) / "jobs" / prepare_key[:2] / prepare_key)}
    view_key = queue.job_key("pipeline.view", view)
    blocked = Path(env["PAINTLAB_DATA_DIR"]) / "jobs" / view_key[:2] / view_key / "images"
    blocked.parent.mkdir(parents=True)
    blocked.write_text("a file where the view's image directory must go: the view cannot write its images\n")
    _run_until_idle(start_worker)
    with sessions() as session:
        measurement = session.get(Measurement, measurement_id)
        jobs = pipeline.measurement_jobs(session, measurement_id)
        failed = [j for j in jobs if j.state == "failed"]
        assert measurement.state == "failed"
        assert [j.payload.get("camera") for j in failed] == [victim] and failed[0].key == view_key
        assert f"1 of {sum(j.kind == 'pipeline.view' for j in jobs)} views failed: {victim} (job {failed[0].id})" \
            in measurement.error
        assert f"Retry the failed view job(s) ({failed[0].id})" in measurement.error
        assert "File exists" in failed[0].error or "Not a directory" in failed[0].error
        assert not any(j.kind == "pipeline.bundle" for j in jobs)
        assert session.get(Job, first.id).result["calibrations"]["geometric"]["source"] == "rig"
        succeeded_views = {j.id: j.finished_at for j in jobs if j.kind == "pipeline.view" and j.state == "succeeded"}
        blocked.unlink()
        assert queue.retry(session, failed[0].id).state == "queued"
        assert session.get(Measurement, measurement_id).state == "processing"
    _run_until_idle(start_worker)
    with sessions() as session:
        measurement = session.get(Measurement, measurement_id)
        assert measurement.state == "completed", measurement.error
        jobs = pipeline.measurement_jobs(session, measurement_id)
        assert session.get(Job, failed[0].id).state == "succeeded"
        assert {j.id: j.finished_at for j in jobs if j.id in succeeded_views} == succeeded_views  # not re-run
        assert session.scalar(select(func.count(FittedModel.id)).where(FittedModel.material_id == material_id)) == 1
    shutil.rmtree(Path(env["PAINTLAB_DATA_DIR"]) / "jobs", ignore_errors=True)
