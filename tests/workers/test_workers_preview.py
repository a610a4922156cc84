"""After the record: a failing compression or preview fails its own job and never the completed measurement.

A measurement completed with its fitted model (rows made here, the FIT.json in the blob store),
then the stages as the record's hook submits them, run by a real ``paintlab worker``: the
compression of a difference BTF whose blob is not in the store fails, so the preview follows
without flakes, and the preview fails too where a directory stands in the way of its image.
Removing it and retrying the preview renders both environments. Seconds on either database
(the whole pipeline with both stages succeeding: test_workers_pipeline.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from sqlalchemy import select

from carpaint.colour_table import HalfDiffTable
from carpaint.fit import FitResult
from carpaint.render import envmap
from carpaint.virtual_paint import preset
from store.blobs import BlobStore
from store.db import utcnow
from store.fitted_models import FittedModelCreate, add_fitted_model
from store.models import Artifact, Job, Material, Measurement
from workers import pipeline, preview, queue
from workers.files import put_file


def _completed_measurement(sessions, blobs: BlobStore, tmp_path: Path) -> tuple[int, int, str]:
    paint = preset("silver-metallic")
    table = HalfDiffTable(np.linspace(0, np.pi / 2, 4), np.linspace(0, np.pi / 2, 3), np.ones((4, 3, 3)))
    FitResult(True, "ok", "test model", paint.base, paint.base.lobe_count, {}, table, {}, {}, {}, 0, "sr1",
              0).save(tmp_path / "fit.json")
    fit_sha256 = put_file(blobs, tmp_path / "fit.json").sha256
    with sessions() as session:
        material = Material(name="Silver metallic (preview)", tags=[])
        session.add(material)
        session.flush()
        model = add_fitted_model(session, material_id=material.id, created_by=None, data=FittedModelCreate(
            parameters=json.loads((tmp_path / "fit.json").read_text()), pipeline_version=pipeline.PIPELINE_VERSION))
        measurement = Measurement(material_id=material.id, state="completed", fitted_model_id=model.id,
                                  progress=1.0, finished_at=utcnow(), plan={})
        session.add(measurement)
        session.commit()
        return measurement.id, model.id, fit_sha256


def test_failed_compression_and_preview_leave_the_measurement_completed(env, sessions, start_worker, tmp_path):
    blobs = BlobStore(Path(env["PAINTLAB_DATA_DIR"]) / "blobs")
    measurement_id, model_id, fit_sha256 = _completed_measurement(sessions, blobs, tmp_path)
    with sessions() as session:
        measurement = session.get(Measurement, measurement_id)
        compress_job = queue.submit(session, "pipeline.compress", {
            "material_id": measurement.material_id, "measurement_id": measurement_id, "fitted_model_id": model_id,
            "fit_sha256": fit_sha256, "difference_sha256": "0" * 64, "pipeline": pipeline.PIPELINE_VERSION},
            measurement_id=measurement_id, material_id=measurement.material_id)
        preview_payload = {**preview.PREVIEW, "material_id": measurement.material_id,
                           "measurement_id": measurement_id, "fitted_model_id": model_id, "fit_sha256": fit_sha256,
                           "compressed_sha256": None, "pipeline": pipeline.PIPELINE_VERSION}
    key = queue.job_key("pipeline.preview", preview_payload)
    blocked = Path(env["PAINTLAB_DATA_DIR"]) / "jobs" / key[:2] / key / "preview-overcast.png"
    blocked.mkdir(parents=True)  # a directory where the image must go: cv2 cannot write it
    proc = start_worker(1, burst=True)
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, out
    with sessions() as session:
        jobs = {j.kind: j for j in pipeline.measurement_jobs(session, measurement_id)}
        assert set(jobs) == {"pipeline.compress", "pipeline.preview"}
        assert jobs["pipeline.compress"].id == compress_job.id and jobs["pipeline.compress"].state == "failed"
        failed = jobs["pipeline.preview"]
        assert (failed.state, failed.key, failed.parent_id) == ("failed", key, compress_job.id), failed.error
        assert "cannot write the image" in failed.error
        measurement = session.get(Measurement, measurement_id)
        assert (measurement.state, measurement.error, measurement.fitted_model_id) == ("completed", None, model_id)
        assert session.scalars(select(Artifact)).all() == []  # none of a preview that failed half way
        blocked.rmdir()
        assert queue.retry(session, failed.id).state == "queued"
        assert session.get(Measurement, measurement_id).state == "completed"
    proc = start_worker(1, burst=True)
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 0, out
    with sessions() as session:
        job = session.get(Job, failed.id)
        assert job.state == "succeeded", job.error
        assert session.get(Measurement, measurement_id).state == "completed"
        renders = session.scalars(select(Artifact).where(Artifact.kind == "render").order_by(Artifact.id)).all()
        assert sorted(a.metadata_["environment"] for a in renders) == sorted(envmap.ENVIRONMENTS)
        for artifact in renders:
            assert artifact.fitted_model_id == model_id and artifact.metadata_["flakes"] is False
            assert artifact.filename == f"preview-{artifact.metadata_['environment']}.png"
            image = cv2.imread(str(blobs.path_for(artifact.sha256)))
            assert image.shape == (128, 128, 3) and image.max() > 0
