"""The processing pipeline: capture -> calibration -> HDR and rectification per view -> bundle ->
extract and fit (with the colour table) -> difference BTF -> record; then, the measurement
completed, the compressed flake BTF -> previews (:mod:`workers.preview`).

Entry points (called by the API and by scheduled reprocessing):

- :func:`submit_measurement` (:mod:`workers.queue.measurements`): when a capture completes; returns the first
  job (``pipeline.calibrate``).
- :func:`refit`: re-run the fit stage on a material's latest bundle; a new FittedModel version.

Each stage is a job kind (:mod:`workers.stages`); the ``after`` hooks here submit the next
stage when one succeeds, fan the per-camera views out from ``pipeline.prepare`` and in
again to ``pipeline.bundle`` once every view has succeeded, and fail the measurement
with a report naming each failed view (``queue.retry`` of that view alone resumes it).
Because ``submit`` is keyed by inputs, two views ending at once both submit the same
reducer and get one job.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math

from sqlalchemy import select
from sqlalchemy.orm import Session

from store.db import utcnow
from store.enums import ENDED_MEASUREMENT_STATES, OPEN_STATES, ArtifactKind, JobState, MeasurementState
from store.fitted_models import FittedModelCreate, add_fitted_model
from store.measurements import set_state
from store.models import Artifact, FittedModel, Job, Material, Measurement
from store.settings import get_settings
from workers import queue
from workers.files import blob_store, get_bytes
from workers.queue.measurements import DEFAULT_RESOLUTION, PIPELINE_VERSION, submit_measurement
from workers.registry import get_kind

__all__ = ["DEFAULT_RESOLUTION", "PIPELINE_VERSION", "submit_measurement"]  # the queue's, named here too

log = logging.getLogger("paintlab.workers")

PROGRESS = {"pipeline.calibrate": 0.05, "pipeline.prepare": 0.15, "pipeline.view": 0.2, "pipeline.bundle": 0.7,
            "pipeline.fit": 0.75, "pipeline.difference": 0.9, "pipeline.record": 0.97}


# --------------------------------------------------------------------------- entry points
def refit(session: Session, material_id: int, *, options: dict | None = None, force: bool = False) -> Job:
    """Fit the material's latest bundle again (the fit stage, then difference and record: a new
    version). The same bundle, options and pipeline version return the earlier job unless ``force``."""
    material = session.get(Material, material_id)
    if material is None:
        raise queue.JobNotFound(f"there is no material {material_id}")
    bundle = session.scalar(select(Artifact).where(Artifact.material_id == material_id, Artifact.kind == "bundle")
                            .order_by(Artifact.id.desc()).limit(1))
    if bundle is None:
        raise queue.JobError(f"material {material_id} has no bundle to fit (no artifact of kind bundle)")
    payload = {"bundle_sha256": bundle.sha256, "options": dict(options or {}), "pipeline": PIPELINE_VERSION,
               "material_id": material_id, "measurement_id": None,
               "calibration": _bundle_calibration(session, bundle)}
    if force:
        payload["requested_at"] = utcnow().isoformat()
    return queue.submit(session, "pipeline.fit", payload, material_id=material_id)


def _bundle_calibration(session: Session, bundle: Artifact) -> dict:
    """The calibration behind a bundle, from the fitted model that recorded it (for the provenance)."""
    for row in session.scalars(select(FittedModel).where(FittedModel.material_id == bundle.material_id)
                               .order_by(FittedModel.version.desc())):
        inputs = {i["role"]: i["sha256"] for i in (row.provenance or {}).get("inputs", [])}
        if inputs.get("bundle") == bundle.sha256:
            return {k: v for k, v in inputs.items() if k in ("geometry", "response")}
    return {}


# --------------------------------------------------------------------------- measurement state
def _advance(session: Session, job: Job, stage: str, progress: float) -> Measurement | None:
    if job.measurement_id is None:
        return None
    measurement = session.get(Measurement, job.measurement_id)
    if measurement is not None and measurement.state not in ENDED_MEASUREMENT_STATES:
        set_state(session, measurement, MeasurementState.processing, stage=stage, progress=progress)
    return measurement


def _fail(session: Session, job: Job, report: str) -> None:
    if job.measurement_id is None:
        return
    measurement = session.get(Measurement, job.measurement_id)
    if measurement is not None and measurement.state != MeasurementState.failed:
        set_state(session, measurement, MeasurementState.failed, stage=job.kind, error=report)


def _stage_failed(session: Session, job: Job) -> bool:
    if job.state == JobState.succeeded:
        return False
    _fail(session, job, f"{job.kind} failed (job {job.id}): {job.error}; retry job {job.id} to run it again")
    return True


def _next(session: Session, job: Job, kind: str, payload: dict, *, parent: Job | None = None) -> Job:
    _advance(session, job, kind, PROGRESS[kind])
    return queue.submit(session, kind, payload, measurement_id=job.measurement_id, material_id=job.material_id,
                        parent_id=(parent or job).id)


# --------------------------------------------------------------------------- after hooks (chaining)
def after_calibrate(session: Session, job: Job) -> None:
    if _stage_failed(session, job):
        return
    p = job.payload
    _next(session, job, "pipeline.prepare", {
        "measurement_id": p["measurement_id"], "capture": p["capture"], "resolution": p["resolution"],
        "geometry_sha256": job.result["geometry_sha256"], "response_sha256": job.result["response_sha256"],
        "fit_options": p["fit_options"], "pipeline": p["pipeline"]})


def output_dir(job: Job):
    """A finished job's output directory (``JobContext.output_dir``)."""
    return get_settings().data_dir / "jobs" / job.key[:2] / job.key


def view_payload(prepare_job: Job, camera: str) -> dict:
    """The inputs of the view job of ``camera`` under a prepare job (its key follows from them)."""
    p = prepare_job.payload
    return {"measurement_id": p["measurement_id"], "camera": camera, "capture": p["capture"],
            "geometry_sha256": p["geometry_sha256"], "response_sha256": p["response_sha256"],
            "resolution": p["resolution"], "prepare_dir": str(output_dir(prepare_job)), "pipeline": p["pipeline"]}


def after_prepare(session: Session, job: Job) -> None:
    if _stage_failed(session, job):
        return
    _advance(session, job, "pipeline.view", PROGRESS["pipeline.view"])
    for camera in job.result["cameras"]:
        queue.submit(session, "pipeline.view", view_payload(job, camera), measurement_id=job.measurement_id,
                     material_id=job.material_id, parent_id=job.id)
    if not job.result["cameras"]:
        _fail(session, job, "no camera to process")


def after_view(session: Session, job: Job) -> None:
    """Fan in: once every view of the prepare job has ended, the reducer, or the failure report."""
    prepare = session.get(Job, job.parent_id)
    views = list(session.scalars(select(Job).where(Job.parent_id == prepare.id, Job.kind == "pipeline.view")
                                 .order_by(Job.id)))
    done = [v for v in views if v.state == JobState.succeeded]
    ended = [v for v in views if v.state in queue.FINAL_STATES]
    expected = len(prepare.result["cameras"])
    if len(ended) < expected:
        span = PROGRESS["pipeline.bundle"] - PROGRESS["pipeline.view"]
        _advance(session, job, f"views {len(done)} of {expected}", PROGRESS["pipeline.view"] + span * len(done)
                 / expected)
        return
    failed = [v for v in views if v.state != JobState.succeeded]
    if failed:
        lines = [f"{v.payload['camera']} (job {v.id}): {v.error}" for v in failed]
        _fail(session, job, f"{len(failed)} of {expected} views failed: " + "; ".join(lines)
              + f". Retry the failed view job(s) ({', '.join(str(v.id) for v in failed)}) to resume.")
        return
    p = prepare.payload
    _next(session, job, "pipeline.bundle", {
        "measurement_id": p["measurement_id"], "capture": p["capture"], "prepare_dir": str(output_dir(prepare)),
        "geometry_sha256": p["geometry_sha256"], "response_sha256": p["response_sha256"],
        "view_dirs": [v.result["dir"] for v in sorted(done, key=lambda v: v.payload["camera"])],
        "fit_options": p["fit_options"], "pipeline": p["pipeline"]}, parent=prepare)


def after_bundle(session: Session, job: Job) -> None:
    if _stage_failed(session, job):
        return
    p = job.payload
    _next(session, job, "pipeline.fit", {
        "bundle_sha256": job.result["bundle_sha256"], "options": p["fit_options"], "pipeline": p["pipeline"],
        "material_id": job.material_id, "measurement_id": p["measurement_id"],
        "calibration": {"geometry": p["geometry_sha256"], "response": p["response_sha256"]}})


def after_fit(session: Session, job: Job) -> None:
    if _stage_failed(session, job):
        return
    p = job.payload
    _next(session, job, "pipeline.difference", {
        "bundle_sha256": p["bundle_sha256"], "fit_sha256": job.result["fit_sha256"], "pipeline": p["pipeline"],
        "material_id": p["material_id"], "measurement_id": p["measurement_id"], "calibration": p["calibration"],
        "options": p["options"], **({"requested_at": p["requested_at"]} if "requested_at" in p else {})})


def after_difference(session: Session, job: Job) -> None:
    if _stage_failed(session, job):
        return
    fit_job = session.get(Job, job.parent_id)
    _next(session, job, "pipeline.record", {**job.payload, "difference_sha256": job.result["difference_sha256"],
                                            "fit_job_id": fit_job.id})


def after_record(session: Session, job: Job) -> None:
    """The measurement is completed; the compressed flake BTF and the previews follow (workers/preview.py)."""
    if _stage_failed(session, job):
        return
    p = job.payload
    queue.submit(session, "pipeline.compress", {
        "material_id": p["material_id"], "measurement_id": p.get("measurement_id"),
        "fitted_model_id": job.result["fitted_model_id"], "fit_sha256": p["fit_sha256"],
        "difference_sha256": p["difference_sha256"], "pipeline": PIPELINE_VERSION},
        measurement_id=job.measurement_id, material_id=job.material_id, parent_id=job.id)


# --------------------------------------------------------------------------- the record stage
def record_fit(session: Session, payload: dict, *, job_id: int, job_key: str) -> dict:
    """Store the fit as the material's next FittedModel version (once per record job, however often
    it runs), with artifacts for the bundle, the fit JSON and the difference BTF; complete the measurement."""
    material = session.get(Material, payload["material_id"])
    if material is None:
        raise ValueError(f"material {payload['material_id']} no longer exists")
    blobs = blob_store()
    fit_job = session.get(Job, payload["fit_job_id"])
    fitted = json.loads(get_bytes(blobs, payload["fit_sha256"]))
    existing = next((m for m in session.scalars(select(FittedModel).where(FittedModel.material_id == material.id))
                     if (m.provenance or {}).get("options", {}).get("record_job") == job_key), None)
    if existing is None:
        inputs = [{"role": "bundle", "sha256": payload["bundle_sha256"]}]
        inputs += [{"role": role, "sha256": sha} for role, sha in sorted(payload["calibration"].items())]
        residuals = fit_job.result["residuals"]
        diagnostics = {"fit_error": fit_job.result.get("fit_error"), "residuals": residuals,
                       "relative_rms": residuals.get("S_d"), "lobes": fitted["lobe_count"],
                       "lobe_errors": fitted["lobe_errors"],
                       "colour_table": fitted["colour_table"]["kind"] if fitted.get("colour_table") else None,
                       "colour_errors": fitted["colour_errors"], "sample_counts": fitted["sample_counts"],
                       "warnings": fitted["warnings"], "fit_status": fitted["status"],
                       "samples": _read_json(fit_job.result.get("samples_path")),
                       "difference_btf": _difference_summary(session, job_id)}
        data = FittedModelCreate(parameters=finite_json(fitted), diagnostics=finite_json(diagnostics),
                                 pipeline_version=PIPELINE_VERSION,
                                 provenance={"inputs": inputs, "producer": f"paintlab pipeline {PIPELINE_VERSION}",
                                             "options": {"fit": payload.get("options", {}), "record_job": job_key,
                                                         "fit_sha256": payload["fit_sha256"],
                                                         "difference_sha256": payload["difference_sha256"],
                                                         "measurement_id": payload.get("measurement_id")}})
        existing = add_fitted_model(session, material_id=material.id, data=data, created_by=None)
    model = existing
    wanted = [(ArtifactKind.bundle, payload["bundle_sha256"], "application/x-tar", "bundle.tar", None),
              (ArtifactKind.fit_json, payload["fit_sha256"], "application/json", "fit.json", model.id),
              (ArtifactKind.other, payload["difference_sha256"], "application/x-tar", "difference-btf.tar", model.id)]
    artifacts = {}
    for kind, sha, media, filename, model_id in wanted:
        row = session.scalar(select(Artifact).where(Artifact.material_id == material.id, Artifact.sha256 == sha,
                                                    Artifact.kind == kind.value).limit(1))
        if row is None:
            row = Artifact(material_id=material.id, fitted_model_id=model_id, kind=kind.value, sha256=sha,
                           size_bytes=blobs.path_for(sha).stat().st_size, media_type=media, filename=filename)
            session.add(row)
            session.commit()
        artifacts[filename] = row.id
    if payload.get("measurement_id") is not None:
        measurement = session.get(Measurement, payload["measurement_id"])
        if measurement is not None:
            measurement.fitted_model_id = model.id
            set_state(session, measurement, MeasurementState.completed, stage="record", progress=1.0)
    session.commit()
    return {"fitted_model_id": model.id, "version": model.version, "artifacts": artifacts,
            "recorded_at": utcnow().isoformat(), "job_id": job_id}


def finite_json(value):
    """``value`` with NaN and infinities as None (JSON columns on PostgreSQL refuse them)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_json(v) for v in value]
    return value


def _difference_summary(session: Session, record_job_id: int) -> dict | None:
    record = session.get(Job, record_job_id)
    difference = session.get(Job, record.parent_id) if record is not None and record.parent_id else None
    if difference is None or difference.kind != "pipeline.difference" or not difference.result:
        return None
    return {k: difference.result.get(k) for k in ("difference_sha256", "images", "rms", "relative_rms")}


def _read_json(path: str | None):
    from pathlib import Path

    try:
        return json.loads(Path(path).read_text()) if path else None
    except (OSError, ValueError):
        return None


def measurement_jobs(session: Session, measurement_id: int) -> list[Job]:
    """Every job of a measurement, oldest first (the API's job list of a measurement)."""
    return list(session.scalars(select(Job).where(Job.measurement_id == measurement_id).order_by(Job.id)))


# --------------------------------------------------------------------------- resuming a stalled pipeline
def resume_stalled(session: Session, *, quiet_s: float) -> list[int]:
    """Measurements still ``processing`` with no job queued or running for ``quiet_s``: a worker
    died between finishing a stage and submitting the next. Replaying the ``after`` hooks of the
    ended jobs (each kind's, from the registry) submits what is missing, or fails the measurement
    with its report (submits are keyed by inputs, so nothing is doubled).
    Returns the measurements resumed."""
    cutoff = utcnow() - dt.timedelta(seconds=quiet_s)
    resumed = []
    processing = select(Measurement).where(Measurement.state == MeasurementState.processing)
    for measurement in list(session.scalars(processing)):
        jobs = measurement_jobs(session, measurement.id)
        finished = [job.finished_at for job in jobs if job.finished_at is not None]
        if any(job.state in OPEN_STATES for job in jobs) or not finished or max(finished) > cutoff:
            continue
        for job in jobs:
            if job.kind.startswith("pipeline.") and job.state in (JobState.succeeded, JobState.failed):
                hook = get_kind(job.kind).after
                if hook is not None:
                    hook(session, job)
        new = len(measurement_jobs(session, measurement.id)) - len(jobs)
        session.refresh(measurement)
        if new or measurement.state != MeasurementState.processing:
            log.warning("measurement %s had stalled; resumed (%d new job(s))", measurement.id, new)
            resumed.append(measurement.id)
    return resumed
