"""A material as one self-describing zip archive, and a search result as one archive of such folders.

Per material, in one folder (``material-<id>-v<version>/``, or ``material-<id>/`` without a model):

- ``material.json``: the material, as ``GET /materials/{id}`` names it;
- ``FIT.json``: the fitted-model version, as ``GET /materials/{id}/models/{v}`` answers it
  (its ``parameters`` are what ``paintlab fit`` wrote), and ``FIT.schema.json``, its JSON Schema;
- ``colour_table.csv``: the angular colour table chi of ``parameters.colour_table``, one row per node
  or point, when the model has one;
- ``flake-btf.tar``: the difference (flake) BTF artifact, when the pipeline stored one;
- ``provenance.json``: measurement, calibrations, jobs, inputs, artifacts, versions, the software;
- ``README.txt``: what each file is.

The archive is a function of what is stored (entries dated by the model's creation, no export
time in it): the same material and version give the same bytes, so :func:`etag` is a strong ETag.
The zip is written as it streams (data descriptors, ZIP64 for a large BTF); only one blob chunk
and one material's small files are in memory at a time.
"""

from __future__ import annotations

import csv
import datetime as dt
import hashlib
import io
import json
import zipfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from server.artifacts.schemas import ArtifactPublic
from server.materials.schemas import FittedModelPublic, MaterialPublic
from store.blobs import BlobStore
from store.models import Artifact, Calibration, FittedModel, Job, Material, Measurement

EXPORT_FORMAT = "paintlab-material-export"
EXPORT_VERSION = 1
MAX_BULK_EXPORT = 100  # materials in one bulk export: the archive streams, but its metadata is read per material
CHUNK_BYTES = 1 << 20
BTF_NAME = "flake-btf.tar"
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"


@dataclass(frozen=True)
class Blob:
    name: str
    sha256: str
    size_bytes: int


@dataclass(frozen=True)
class MaterialFolder:
    """One material's files: the small ones in full, the BTF by reference to its blob."""

    folder: str
    date: dt.datetime
    files: dict[str, bytes]
    blob: Blob | None = None
    index: dict[str, Any] = field(default_factory=dict)


def _json(value: Any) -> bytes:
    return (json.dumps(value, indent=2, ensure_ascii=False, sort_keys=False) + "\n").encode()


def fit_schema() -> dict[str, Any]:
    """The JSON Schema of FIT.json (the API's fitted-model version)."""
    return {"$schema": JSON_SCHEMA_DIALECT, **FittedModelPublic.model_json_schema()}


# ------------------------------------------------------------------ the colour table as CSV
def _rows_half_diff(table: dict) -> tuple[list[str], Iterator[list[float]]]:
    theta_h, theta_d, chi = table["theta_h_nodes_rad"], table["theta_d_nodes_rad"], table["chi"]
    if len(chi) != len(theta_h) or any(len(row) != len(theta_d) for row in chi):
        raise ValueError(f"chi is not {len(theta_h)} x {len(theta_d)} x 3")
    return (["theta_h_rad", "theta_d_rad", "chi_r", "chi_g", "chi_b"],
            ([h, d, *_rgb(chi[i][j])] for i, h in enumerate(theta_h) for j, d in enumerate(theta_d)))


def _rows_scattered(table: dict) -> tuple[list[str], Iterator[list[float]]]:
    points, chi = table["points_rad"], table["chi"]
    if len(points) != len(chi) or any(len(p) != 3 for p in points):
        raise ValueError("points_rad is not N x 3 with N the length of chi")
    return (["theta_h_rad", "theta_d_rad", "phi_d_rad", "chi_r", "chi_g", "chi_b"],
            ([*p, *_rgb(c)] for p, c in zip(points, chi, strict=True)))


def _rgb(value: Any) -> list[float]:
    if not isinstance(value, list) or len(value) != 3:
        raise ValueError(f"a chi entry is not [r, g, b]: {str(value)[:40]}")
    return value


COLOUR_TABLE_ROWS: dict[str, Callable[[dict], tuple[list[str], Iterator[list[float]]]]] = {
    "half-diff": _rows_half_diff, "scattered": _rows_scattered}


def colour_table_csv(parameters: dict[str, Any]) -> tuple[bytes | None, str]:
    """(CSV of ``parameters.colour_table``, what it is) or (None, why there is none)."""
    table = parameters.get("colour_table")
    if not isinstance(table, dict):
        return None, "the model has no colour table"
    kind = table.get("kind")
    if kind not in COLOUR_TABLE_ROWS:
        return None, f"colour table of unknown kind {kind!r} (known: {', '.join(COLOUR_TABLE_ROWS)})"
    try:
        header, rows = COLOUR_TABLE_ROWS[kind](table)
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(rows)
    except (KeyError, TypeError, ValueError) as error:
        return None, f"the {kind} colour table is malformed ({error})"
    return out.getvalue().encode(), f"the {kind} colour table"


# ------------------------------------------------------------------ what goes into a folder
def _btf_artifact(session: Session, model: FittedModel) -> Artifact | None:
    """The difference (flake) BTF the record stage stored with ``model``: by the hash its provenance names,
    else by its file name."""
    sha = ((model.provenance or {}).get("options") or {}).get("difference_sha256")
    conditions = [(Artifact.fitted_model_id == model.id) & (Artifact.filename == "difference-btf.tar")]
    if isinstance(sha, str):
        conditions.append(Artifact.sha256 == sha)
    return session.scalar(select(Artifact).where(Artifact.material_id == model.material_id, or_(*conditions))
                          .order_by(Artifact.id).limit(1))


def _measurement(session: Session, model: FittedModel) -> Measurement | None:
    found = session.scalar(select(Measurement).where(Measurement.fitted_model_id == model.id)
                           .order_by(Measurement.id).limit(1))
    named = ((model.provenance or {}).get("options") or {}).get("measurement_id")
    if found is None and isinstance(named, int) and not isinstance(named, bool):
        found = session.get(Measurement, named)
    return found


def _jobs(session: Session, model: FittedModel, measurement: Measurement | None) -> list[Job]:
    """The jobs that made the model: the record job its provenance names and that job's parents, and every
    job of its measurement."""
    jobs: dict[int, Job] = {}
    key = ((model.provenance or {}).get("options") or {}).get("record_job")
    job = session.scalar(select(Job).where(Job.key == key)) if isinstance(key, str) else None
    while job is not None and job.id not in jobs:
        jobs[job.id] = job
        job = session.get(Job, job.parent_id) if job.parent_id is not None else None
    if measurement is not None:
        jobs.update((j.id, j) for j in session.scalars(select(Job).where(Job.measurement_id == measurement.id)))
    return [jobs[i] for i in sorted(jobs)]


def _iso(value: dt.datetime | None) -> str | None:
    return value.isoformat() if value is not None else None


def _provenance(session: Session, *, material: Material, model: FittedModel | None, btf: Artifact | None,
                software_version: str, colour_note: str) -> dict[str, Any]:
    measurement = _measurement(session, model) if model is not None else None
    inputs = (model.provenance or {}).get("inputs", []) if model is not None else []
    shas = [ref.get("sha256") for ref in inputs if ref.get("role") != "bundle"]
    calibrations = list(session.scalars(select(Calibration).where(Calibration.sha256.in_(shas))
                                        .order_by(Calibration.id))) if shas else []
    artifacts = list(session.scalars(select(Artifact).where(Artifact.material_id == material.id)
                                     .order_by(Artifact.id)))
    return {
        "format": EXPORT_FORMAT, "format_version": EXPORT_VERSION,
        "software": {"name": "paintlab", "version": software_version},
        "material_id": material.id,
        "fitted_model": None if model is None else {
            "id": model.id, "version": model.version, "pipeline_version": model.pipeline_version,
            "producer": (model.provenance or {}).get("producer"), "created_at": _iso(model.created_at),
            "parameters_sha256": model.parameters_sha256, "inputs_sha256": model.inputs_sha256,
            "fit_error": model.fit_error, "lobe_count": model.lobe_count},
        "inputs": inputs,
        "measurement": None if measurement is None else {
            "id": measurement.id, "rig_id": measurement.rig_id, "state": measurement.state,
            "plan": measurement.plan, "created_at": _iso(measurement.created_at),
            "started_at": _iso(measurement.started_at), "captured_at": _iso(measurement.captured_at),
            "finished_at": _iso(measurement.finished_at)},
        "calibrations": [{"id": c.id, "rig_id": c.rig_id, "kind": c.kind, "version": c.version,
                          "valid_from": _iso(c.valid_from), "sha256": c.sha256} for c in calibrations],
        "jobs": [{"id": j.id, "kind": j.kind, "state": j.state, "key": j.key, "parent_id": j.parent_id,
                  "attempts": j.attempts, "created_at": _iso(j.created_at), "finished_at": _iso(j.finished_at)}
                 for j in (_jobs(session, model, measurement) if model is not None else [])],
        "artifacts": [{**ArtifactPublic.from_row(a).model_dump(mode="json"),
                       "in_archive": BTF_NAME if btf is not None and a.id == btf.id else None} for a in artifacts],
        "colour_table": colour_note,
    }


README = """\
paintlab material export (format {format} {version}), written by paintlab {software}.

Material {material_id}: {name}
{model_line}

Files in this folder:

  README.txt        this file.
  material.json     the material: name, paint code, manufacturer, tags, notes, creation time
                    (as GET /api/v1/materials/{material_id} names it).
{fit_lines}  provenance.json   where the model came from: the measurement (rig, plan, capture times), the
                    calibrations in force (geometric, radiometric: id, version, SHA-256), the jobs that
                    made it (fit, difference BTF, record), the inputs by SHA-256, every artifact of the
                    material (each downloadable at its download_url), the pipeline and software versions.

Every file is UTF-8. Angles are in radians; the colour table chi is RGB / mean(RGB), unitless.
The archive holds no export time: the same material and version give the same archive.
"""

FIT_LINES = """\
  FIT.json          fitted-model version {version}: parameters (the file `paintlab fit` writes;
                    `paintlab eval` reads it), diagnostics, pipeline version, provenance with its hashes
                    (as GET /api/v1/materials/{material_id}/models/{version} answers). Its fields are
                    those of POST /api/v1/materials/{{id}}/models, so it can be stored again elsewhere.
  FIT.schema.json   the JSON Schema (2020-12) of FIT.json.
"""
COLOUR_LINES = """\
  colour_table.csv  {note}: one row per grid node (theta_h_rad, theta_d_rad) or measured point
                    (theta_h_rad, theta_d_rad, phi_d_rad), then chi_r, chi_g, chi_b.
"""
NO_COLOUR_LINE = "  (no colour_table.csv: {note}.)\n"
BTF_LINES = """\
  flake-btf.tar     the difference (flake) BTF: measured BTF minus the fitted homogeneous model per
                    texel, signed (artifact {artifact_id}, SHA-256 {sha256}, {size_bytes} bytes).
"""
NO_BTF_LINE = "  (no flake-btf.tar: no difference BTF is stored for this version.)\n"
MISSING_BTF_LINE = "  (no flake-btf.tar: the content of its artifact {artifact_id} is missing from the blob store.)\n"


def find_model(session: Session, *, material_id: int, version: int | None) -> FittedModel | None:
    """The fitted-model ``version`` of a material (``None``: none), or ``None`` if it has no such version."""
    if version is None:
        return None
    return session.scalar(select(FittedModel).where(FittedModel.material_id == material_id,
                                                    FittedModel.version == version))


def material_folder(session: Session, blobs: BlobStore, *, material: Material, model: FittedModel | None,
                    software_version: str) -> MaterialFolder:
    """The files of one material's export with the fitted-model version ``model`` (none if ``None``).
    A BTF whose blob is missing from the store is left out, and its README says so."""
    latest = session.scalar(select(FittedModel.version).where(FittedModel.material_id == material.id)
                            .order_by(FittedModel.version.desc()).limit(1))
    btf = _btf_artifact(session, model) if model is not None else None
    missing = btf is not None and not blobs.exists(btf.sha256)
    colour, colour_note = colour_table_csv(model.parameters or {}) if model is not None \
        else (None, "the material has no fitted model")
    files: dict[str, bytes] = {}
    text = {"format": EXPORT_FORMAT, "version": EXPORT_VERSION, "software": software_version,
            "material_id": material.id, "name": material.name}
    if model is None:
        model_line, fit_lines = "No fitted model yet: only the material and its provenance.", ""
    else:
        model_line = (f"Fitted-model version {model.version} of {latest}, pipeline {model.pipeline_version}, "
                      f"stored {model.created_at.isoformat()}.")
        fit_lines = FIT_LINES.format(version=model.version, material_id=material.id)
        fit_lines += COLOUR_LINES.format(note=colour_note) if colour is not None \
            else NO_COLOUR_LINE.format(note=colour_note)
        fit_lines += NO_BTF_LINE if btf is None else MISSING_BTF_LINE.format(artifact_id=btf.id) if missing \
            else BTF_LINES.format(artifact_id=btf.id, sha256=btf.sha256, size_bytes=btf.size_bytes)
    if missing:
        btf = None
    files["README.txt"] = README.format(**text, model_line=model_line, fit_lines=fit_lines).encode()
    files["material.json"] = _json(MaterialPublic.from_row(material, latest).model_dump(mode="json"))
    if model is not None:
        files["FIT.json"] = FittedModelPublic.from_row(model).model_dump_json(indent=2).encode() + b"\n"
        files["FIT.schema.json"] = _json(fit_schema())
        if colour is not None:
            files["colour_table.csv"] = colour
    files["provenance.json"] = _json(_provenance(session, material=material, model=model, btf=btf,
                                                 software_version=software_version, colour_note=colour_note))
    folder = f"material-{material.id}" + (f"-v{model.version}" if model is not None else "")
    return MaterialFolder(folder=folder, date=model.created_at if model is not None else material.created_at,
                          files=files, blob=Blob(BTF_NAME, btf.sha256, btf.size_bytes) if btf is not None else None,
                          index={"material_id": material.id, "name": material.name,
                                 "version": model.version if model is not None else None, "folder": folder})


def etag(folder: MaterialFolder) -> str:
    """A strong ETag of a single-material archive: a hash of every file it holds (the BTF by its SHA-256)."""
    digest = hashlib.sha256(f"{EXPORT_FORMAT}/{EXPORT_VERSION}/{folder.folder}".encode())
    for name, data in folder.files.items():
        digest.update(f"\0{name}\0{len(data)}\0".encode())
        digest.update(data)
    if folder.blob is not None:
        digest.update(f"\0{folder.blob.name}\0{folder.blob.sha256}".encode())
    return f'"{digest.hexdigest()[:32]}"'


# ------------------------------------------------------------------ the zip, as it streams
class _Chunks:
    """A write-only file that keeps what is written until taken (zipfile sees it cannot seek and writes
    data descriptors)."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def write(self, data: bytes) -> int:
        self._parts.append(bytes(data))
        return len(data)

    def flush(self) -> None:
        pass

    def take(self) -> bytes:
        data = b"".join(self._parts)
        self._parts.clear()
        return data


def _info(name: str, date: dt.datetime, compress: int) -> zipfile.ZipInfo:
    stamp = max(date.astimezone(dt.UTC), dt.datetime(1980, 1, 1, tzinfo=dt.UTC))
    info = zipfile.ZipInfo(name, date_time=stamp.timetuple()[:6])
    info.compress_type = compress
    info.external_attr = 0o644 << 16
    return info


def stream_zip(folders: Iterable[MaterialFolder], blobs: BlobStore, *,
               top: dict[str, bytes] | None = None, top_date: dt.datetime | None = None) -> Iterator[bytes]:
    """The zip of ``folders`` (each a directory of it; ``top`` files at its root), in chunks as written."""
    sink = _Chunks()
    with zipfile.ZipFile(sink, "w") as archive:
        for name, data in (top or {}).items():
            archive.writestr(_info(name, top_date or dt.datetime.now(dt.UTC), zipfile.ZIP_DEFLATED), data)
        for folder in folders:
            for name, data in folder.files.items():
                archive.writestr(_info(f"{folder.folder}/{name}", folder.date, zipfile.ZIP_DEFLATED), data)
                yield sink.take()
            if folder.blob is not None:
                info = _info(f"{folder.folder}/{folder.blob.name}", folder.date, zipfile.ZIP_STORED)
                with blobs.open(folder.blob.sha256) as source, \
                        archive.open(info, "w", force_zip64=folder.blob.size_bytes >= zipfile.ZIP64_LIMIT) as out:
                    while chunk := source.read(CHUNK_BYTES):
                        out.write(chunk)
                        yield sink.take()
    yield sink.take()


def bulk_readme(*, count: int, software_version: str, query: str) -> bytes:
    return (f"paintlab materials export (format {EXPORT_FORMAT} {EXPORT_VERSION}), written by paintlab "
            f"{software_version}.\n\n{count} materials matched the search `{query or '(no filters)'}`, in its "
            f"order. Each has its own folder (material-<id>-v<version>/, or material-<id>/ without a fitted "
            f"model) with its own README.txt saying what its files are; index.json lists the folders.\n"
            f"An export holds at most {MAX_BULK_EXPORT} materials.\n").encode()


def bulk_index(folders: list[dict[str, Any]]) -> bytes:
    return _json({"format": EXPORT_FORMAT, "format_version": EXPORT_VERSION, "materials": folders})
