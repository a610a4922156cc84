"""The pipeline's job kinds: thin wrappers over ``carpaint``, chained by their ``after`` hooks.

    pipeline.calibrate   the rig's calibration in force, or calibrate from the session's captures
    pipeline.prepare     plan the views, the exposure factors of every light (one pass)
    pipeline.view        one camera: linearise, HDR merge, white balance, rectify (one job per view)
    pipeline.bundle      the reducer: every view's images into the bundle (blob, tar)
    pipeline.fit         extract S_d / S_s, fit f_CT and the colour table (fit JSON, blob)
    pipeline.difference  the difference (flake) BTF, BTF - f_hom per texel (blob, tar)
    pipeline.record      the FittedModel version with provenance, the artifacts, the measurement completed

Each job's payload holds its inputs by content hash, so its key, and its output
directory, follow from them: the same inputs never make a second job or a second copy.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
from sqlalchemy import select

from carpaint import bundle as bundle_io
from carpaint import extract, geometric, radiometric
from carpaint.difference import difference_bundle
from carpaint.fit import FitOptions, fit_samples
from carpaint.fit.result import FitResult
from carpaint.frame import half_diff
from carpaint.process import ProcessPlan, assemble_bundle, exposure_factors, plan_processing, process_view
from carpaint.raw_capture import RawCapture
from store.calibrations import CalibrationKind, add_calibration, in_force
from store.db import utcnow
from store.fit_file import save_fit
from store.models import Calibration, Measurement, Rig
from workers.files import blob_store, get_bytes, get_directory, put_directory, put_file
from workers.pipeline import (
    PIPELINE_VERSION,
    after_bundle,
    after_calibrate,
    after_difference,
    after_fit,
    after_prepare,
    after_record,
    after_view,
    record_fit,
)
from workers.registry import job_kind


def _session_root(capture: Path) -> Path:
    """The session directory of a capture path: the path itself if it holds ``measurement/``, else its parent."""
    return capture if (capture / "measurement").is_dir() else capture.parent


def _measurement_capture(capture: Path) -> Path:
    return capture / "measurement" if (capture / "measurement").is_dir() else capture


def _load_calibration(blobs, geometry_sha256: str, response_sha256: str, where: Path):
    where.mkdir(parents=True, exist_ok=True)
    (where / "geometry.json").write_bytes(get_bytes(blobs, geometry_sha256))
    (where / "response.json").write_bytes(get_bytes(blobs, response_sha256))
    return (geometric.DomeCalibration.load(where / "geometry.json"),
            radiometric.load_responses(where / "response.json"))


@job_kind("pipeline.calibrate", timeout_s=3600, after=after_calibrate)
def calibrate(context) -> dict:
    """The geometric and radiometric calibration for a measurement: the rig's in force at the
    capture's date, else calibrated from the session's LED-board and exposure-series captures
    (and stored as the rig's next calibration versions)."""
    blobs = blob_store()
    payload = context.payload
    capture = Path(payload["capture"])
    root = _session_root(capture)
    found: dict[str, dict] = {}
    with context.sessions() as session:
        measurement = session.get(Measurement, payload["measurement_id"])
        at = (measurement.captured_at or measurement.created_at) if measurement is not None else utcnow()
        if payload.get("rig_id") is not None:
            for kind in CalibrationKind:
                row = in_force(session, rig_id=payload["rig_id"], kind=kind, at=at)
                if row is not None:
                    found[kind.value] = {"sha256": row.sha256, "calibration_id": row.id, "version": row.version,
                                         "source": "rig"}
    out = context.output_dir
    if "geometric" not in found:
        boards = sorted(root.glob("led-board-*"), key=lambda p: int(p.name.rsplit("-", 1)[1])
                        if p.name.rsplit("-", 1)[1].isdigit() else 1 << 30)
        if not boards:
            raise ValueError(f"no geometric calibration in force for the rig, and the session {root} has no "
                             f"LED board captures (led-board-*/) to calibrate from")
        context.progress(0.05, f"geometric calibration from {len(boards)} board captures")
        calibration = geometric.calibrate_from_captures(
            [RawCapture(p).require("led-board") for p in boards],
            progress=lambda stage, done, total: context.progress(0.05 + 0.7 * done / max(total, 1), stage))
        calibration.save(out / "geometry.json")
        found["geometric"] = {"path": out / "geometry.json", "source": "session",
                              "failed": dict(calibration.failed)}
    if "radiometric" not in found:
        series = root / "exposure-series"
        if not series.is_dir():
            raise ValueError(f"no radiometric calibration in force for the rig, and the session {root} has no "
                             f"exposure-series capture to calibrate from")
        context.progress(0.8, "response curves from the exposure series")
        curves = radiometric.calibrate_responses(RawCapture(series).require("exposure-series"))
        radiometric.save_responses(out / "response.json", curves)
        found["radiometric"] = {"path": out / "response.json", "source": "session"}
    result = {}
    with context.sessions() as session:
        rig = session.get(Rig, payload["rig_id"]) if payload.get("rig_id") is not None else None
        for kind in CalibrationKind:
            entry = found[kind.value]
            if "path" in entry:
                content = Path(entry.pop("path")).read_bytes()
                if rig is not None:
                    row = _existing_calibration(session, rig.id, kind.value, content)
                    if row is None:
                        row = add_calibration(session, blobs=blobs, rig=rig, kind=kind, content=content,
                                              valid_from=utcnow(), job_id=context.job_id)
                    entry.update(sha256=row.sha256, calibration_id=row.id, version=row.version)
                else:
                    entry.update(sha256=blobs.put(content).sha256, calibration_id=None, version=None)
            result[kind.value] = entry
    return {"geometry_sha256": result["geometric"]["sha256"], "response_sha256": result["radiometric"]["sha256"],
            "calibrations": result}


def _existing_calibration(session, rig_id: int, kind: str, content: bytes):
    sha = hashlib.sha256(content).hexdigest()
    return session.scalar(select(Calibration).where(Calibration.rig_id == rig_id, Calibration.kind == kind,
                                                    Calibration.sha256 == sha).order_by(Calibration.version.desc())
                          .limit(1))


@job_kind("pipeline.prepare", timeout_s=1800, after=after_prepare)
def prepare(context) -> dict:
    """Which cameras and lights can be processed, and every light's exposure factors."""
    p = context.payload
    out = context.output_dir
    geometry, responses = _load_calibration(blob_store(), p["geometry_sha256"], p["response_sha256"],
                                            out / "calibration")
    capture = RawCapture(_measurement_capture(Path(p["capture"])))
    plan = plan_processing(capture, geometry, responses, resolution=tuple(p["resolution"]))
    factors = exposure_factors(capture, plan, responses,
                               progress=lambda stage, done, total: context.progress(done / total, stage))
    (out / "plan.json").write_text(json.dumps(plan.to_json()))
    (out / "factors.json").write_text(json.dumps(factors, allow_nan=True))
    return {"cameras": plan.usable, "lights": len(plan.lights), "skipped": plan.skipped[:50]}


@job_kind("pipeline.view", timeout_s=1800, after=after_view)
def view(context) -> dict:
    """One camera's images under every light, rectified (``<light>.npy`` in the output directory)."""
    p = context.payload
    prepared = Path(p["prepare_dir"])
    plan = ProcessPlan.from_json(json.loads((prepared / "plan.json").read_text()))
    factors = json.loads((prepared / "factors.json").read_text())
    out = context.output_dir
    geometry, responses = _load_calibration(blob_store(), p["geometry_sha256"], p["response_sha256"],
                                            out / "calibration")
    capture = RawCapture(_measurement_capture(Path(p["capture"])))
    summary = process_view(capture, plan, geometry, responses, factors, p["camera"], out / "images",
                           progress=lambda stage, done, total: context.progress(done / total, stage))
    (out / "summary.json").write_text(json.dumps(summary, allow_nan=True))
    return {"camera": p["camera"], "images": len(summary["images"]), "skipped": summary["skipped"][:20],
            "dir": str(out)}


@job_kind("pipeline.bundle", timeout_s=1800, after=after_bundle)
def bundle(context) -> dict:
    """The reducer: the views' images into one bundle, stored as a tar blob."""
    p = context.payload
    blobs = blob_store()
    prepared = Path(p["prepare_dir"])
    plan = ProcessPlan.from_json(json.loads((prepared / "plan.json").read_text()))
    factors = json.loads((prepared / "factors.json").read_text())
    out = context.output_dir
    geometry, responses = _load_calibration(blobs, p["geometry_sha256"], p["response_sha256"], out / "calibration")
    views = []
    for directory in p["view_dirs"]:
        summary = json.loads((Path(directory) / "summary.json").read_text())
        views.append((summary, Path(directory) / "images"))
    target = out / "bundle"
    report = assemble_bundle(plan, geometry, responses, factors, views, target, capture_root=p["capture"],
                             metadata={"calibration": {"geometry_sha256": p["geometry_sha256"],
                                                       "response_sha256": p["response_sha256"]},
                                       "pipeline_version": PIPELINE_VERSION})
    (target / "calibration").mkdir(exist_ok=True)
    for name in ("geometry.json", "response.json"):
        (target / "calibration" / name).write_bytes((out / "calibration" / name).read_bytes())
    (target / "calibration" / "process-report.json").write_text(json.dumps(report.to_json(), indent=1))
    context.progress(0.9, f"bundle of {report.images} images; storing it")
    stored = put_directory(blobs, target)
    return {"bundle_sha256": stored.sha256, "size_bytes": stored.size_bytes, "images": report.images,
            "cameras": len(report.cameras), "lights": len(report.lights),
            "dynamic_range_db": report.dynamic_range_db, "warnings": report.warnings[:20]}


@job_kind("pipeline.fit", timeout_s=3600, after=after_fit)
def fit(context) -> dict:
    """Extract the samples of a bundle and fit the car-paint model (f_CT and the colour table)."""
    p = context.payload
    blobs = blob_store()
    out = context.output_dir
    root = get_directory(blobs, p["bundle_sha256"], out / "bundle")
    t0 = time.perf_counter()
    samples = extract.extract(bundle_io.open_bundle(root),
                              progress=lambda done, total: context.progress(0.4 * done / total, "extract"))
    t1 = time.perf_counter()
    context.progress(0.4, f"fitting {samples.diffuse.size} S_d and {samples.gloss.size} S_s samples")
    result = fit_samples(samples, FitOptions(**p.get("options", {})), progress=context.log)
    t2 = time.perf_counter()
    if not result.success:
        raise ValueError(f"the fit failed ({result.status}): {result.message}")
    save_fit(result, out / "fit.json")  # checked against FIT.json's schema first
    stored = put_file(blobs, out / "fit.json")
    (out / "samples.json").write_text(json.dumps(plot_samples(samples, result)))
    return {"fit_sha256": stored.sha256, "lobe_count": result.lobe_count, "residuals": result.residuals,
            "fit_error": result.lobe_errors.get(result.lobe_count), "samples_path": str(out / "samples.json"),
            "colour_table": result.colour.kind, "colour_errors": result.colour_errors,
            "sample_counts": result.sample_counts, "warnings": list(result.warnings),
            "seconds": {"extract": t1 - t0, "fit": t2 - t1}}


PLOT_SAMPLES = {"S_d": 400, "S_s": 200}  # samples kept for the dashboard's plots, per set


def plot_samples(samples, result) -> dict:
    """A subsample of S_d and S_s with the model's value at each: theta_h, theta_d, the measured
    intensity and the model's (the dashboard plots samples against model along theta_h)."""
    rng = np.random.default_rng(0)
    out = {"theta_h_rad": [], "theta_d_rad": [], "intensity": [], "model": [], "set": []}
    for name, subset in (("S_d", samples.diffuse), ("S_s", samples.gloss)):
        if subset.size == 0:
            continue
        pick = np.sort(rng.choice(subset.size, size=min(subset.size, PLOT_SAMPLES[name]), replace=False))
        wi, wo = subset.wi[pick], subset.wo[pick]
        theta_h, theta_d = half_diff(wi, wo)
        model = result.f_hom(wi, wo).mean(axis=-1)
        out["theta_h_rad"] += np.round(theta_h, 5).tolist()
        out["theta_d_rad"] += np.round(theta_d, 5).tolist()
        out["intensity"] += [float(f"{v:.5g}") for v in subset.intensity[pick]]
        out["model"] += [float(f"{v:.5g}") for v in model]
        out["set"] += [name] * len(pick)
    return out


@job_kind("pipeline.difference", timeout_s=1800, after=after_difference)
def difference(context) -> dict:
    """The difference (flake) BTF: measured BTF minus f_hom per texel, RGB, signed (DESIGN.md, step 6)."""
    p = context.payload
    blobs = blob_store()
    out = context.output_dir
    source = bundle_io.open_bundle(get_directory(blobs, p["bundle_sha256"], out / "bundle"))
    fitted = FitResult.from_json(json.loads(get_bytes(blobs, p["fit_sha256"])))
    summary = difference_bundle(source, fitted.f_hom, out / "difference",
                                metadata={"bundle_sha256": p["bundle_sha256"], "fit_sha256": p["fit_sha256"]},
                                progress=lambda done, total: context.progress(0.9 * done / total, "difference BTF"))
    stored = put_directory(blobs, out / "difference")
    return {"difference_sha256": stored.sha256, "size_bytes": stored.size_bytes, "images": summary.images,
            "rms": summary.rms, "relative_rms": summary.relative_rms}


@job_kind("pipeline.record", timeout_s=600, after=after_record)
def record(context) -> dict:
    """The new FittedModel version with its provenance, the artifacts, and the measurement completed."""
    with context.sessions() as session:
        return record_fit(session, context.payload, job_id=context.job_id, job_key=context.key)
