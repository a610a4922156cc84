"""The stages after the record: the compressed flake BTF and the preview renders of a fitted model.

    pipeline.compress  the material's difference (flake) BTF on a patch, compressed with the default
                       scheme and budget (:data:`carpaint.compress.DEFAULT_BUDGET`): a ``compressed-btf``
                       artifact (a tar of the Zarr store) with its size and the budget it met in its metadata
    pipeline.preview   the fitted model, with those flakes when the compression succeeded, on a sphere
                       under each shipped environment map (:data:`PREVIEW`): ``render`` artifacts (PNG)

``pipeline.record``'s hook submits ``pipeline.compress`` once the measurement is completed; the
compression's hook submits the preview whether or not it succeeded (without flakes if not).
Neither ever changes the measurement: a failed compression or preview is its own job's failure,
retried as any job. A refit's record submits them again for the new version.
"""

from __future__ import annotations

import json

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from carpaint import bundle as bundle_io
from carpaint import compress, flake_btf
from carpaint.fit.result import FitResult
from carpaint.render import envmap, material
from store.enums import ArtifactKind
from store.models import Artifact, Job
from workers import queue
from workers.files import blob_store, get_bytes, get_directory, put_directory, put_file
from workers.queue.measurements import PIPELINE_VERSION
from workers.registry import job_kind

# The preview: small and few samples, a few seconds a render on one core (docs/workers.md).
PREVIEW = {"scene": "sphere", "size": [128, 128], "spp": 8, "seed": 0, "environments": sorted(envmap.ENVIRONMENTS)}
FLAKE_PATCH = flake_btf.DEFAULT_PATCH  # texels a side, or the bundle's resolution where smaller


# --------------------------------------------------------------------------- chaining
def _scheme() -> dict:
    """The compression's settings: the defaults of :mod:`carpaint.compress` (a change of them is a new
    ``PIPELINE_VERSION``, which the jobs' keys hold)."""
    return {"budget": compress.DEFAULT_BUDGET.to_json(), "layout": compress.DEFAULT_LAYOUT,
            "group_size": compress.DEFAULT_GROUP_SIZE, "side": FLAKE_PATCH}


def after_compress(session: Session, job: Job) -> None:
    """The preview, with the flakes if the compression succeeded, without them if it failed (and again,
    with them, when a retried compression succeeds)."""
    if job.state not in ("succeeded", "failed"):  # cancelled: nothing follows
        return
    p = job.payload
    compressed = job.result["compressed_sha256"] if job.state == "succeeded" else None
    queue.submit(session, "pipeline.preview", {
        **PREVIEW, "material_id": p["material_id"], "measurement_id": p["measurement_id"],
        "fitted_model_id": p["fitted_model_id"], "fit_sha256": p["fit_sha256"], "compressed_sha256": compressed,
        "pipeline": PIPELINE_VERSION}, measurement_id=job.measurement_id, material_id=p["material_id"],
        parent_id=job.id)


# --------------------------------------------------------------------------- artifacts
def add_artifact(session: Session, *, material_id: int, fitted_model_id: int, kind: ArtifactKind, sha256: str,
                 size_bytes: int, media_type: str, filename: str, metadata: dict) -> Artifact:
    """The artifact of a model version (once: the same content, kind and version is the same row)."""
    row = session.scalar(select(Artifact).where(Artifact.material_id == material_id, Artifact.sha256 == sha256,
                                                Artifact.kind == kind.value,
                                                Artifact.fitted_model_id == fitted_model_id).limit(1))
    if row is None:
        row = Artifact(material_id=material_id, fitted_model_id=fitted_model_id, kind=kind.value, sha256=sha256,
                       size_bytes=size_bytes, media_type=media_type, filename=filename, metadata_=metadata)
        session.add(row)
        session.commit()
    return row


def _no_f_hom(wi: np.ndarray, wo: np.ndarray) -> np.ndarray:
    """The difference bundle already has f_hom subtracted."""
    return np.zeros(np.broadcast_shapes(wi.shape, wo.shape)[:-1] + (3,))


# --------------------------------------------------------------------------- the stages
@job_kind("pipeline.compress", timeout_s=1800, after=after_compress)
def compress_flakes(context) -> dict:
    """The difference BTF's patch as a flake BTF store, compressed to the budget; a compressed-btf artifact."""
    p = context.payload
    scheme = _scheme()
    blobs = blob_store()
    out = context.output_dir
    source = bundle_io.open_bundle(get_directory(blobs, p["difference_sha256"], out / "difference"))
    side = min(scheme["side"], *source.resolution)
    btf = flake_btf.difference_from_bundle(
        source, _no_f_hom, out / "flake-btf.zarr", side=side,
        metadata={"difference_sha256": p["difference_sha256"], "fit_sha256": p["fit_sha256"]},
        progress=lambda done, total: context.progress(0.3 * done / total, "flake BTF patch"))
    report = compress.compress(btf, out / "compressed.zarr", budget=compress.Budget(**scheme["budget"]),
                               layout_name=scheme["layout"], group_size=scheme["group_size"],
                               progress=lambda stage, done, total: context.progress(0.3 + 0.6 * done / total, stage))
    stored = put_directory(blobs, out / "compressed.zarr")
    views, lights, height, width, _ = btf.shape
    metadata = {"format": compress.FORMAT, "budget": report.budget, "relative_rms": report.relative_rms,
                "rms_per_sr": report.rms, "model_bytes": report.size_bytes,
                "model_with_mip_bytes": report.size_with_mip_bytes, "components": int(report.components.sum()),
                "layout": report.layout, "group_size": report.group_size, "method": report.method,
                "views": views, "lights": lights, "patch_texels": [height, width]}
    with context.sessions() as session:
        row = add_artifact(session, material_id=p["material_id"], fitted_model_id=p["fitted_model_id"],
                           kind=ArtifactKind.compressed_btf, sha256=stored.sha256, size_bytes=stored.size_bytes,
                           media_type="application/x-tar", filename="flake-btf-compressed.tar", metadata=metadata)
        artifact_id = row.id
    return {"compressed_sha256": stored.sha256, "artifact_id": artifact_id, "seconds": report.seconds, **metadata}


@job_kind("pipeline.preview", timeout_s=900)
def preview(context) -> dict:
    """The fitted model on the preview scene under each environment map: PNG render artifacts."""
    p = context.payload
    blobs = blob_store()
    out = context.output_dir
    fit = FitResult.from_json(json.loads(get_bytes(blobs, p["fit_sha256"])))
    flakes = (get_directory(blobs, p["compressed_sha256"], out / "flakes") if p["compressed_sha256"] is not None
              else None)
    environments = p["environments"]
    images = []
    for n, environment in enumerate(environments):
        def progress(done: int, total: int, n: int = n, environment: str = environment) -> None:
            context.progress((n + done / total) / len(environments), f"{p['scene']} under {environment}")

        render = material.render_material(fit, flakes_path=flakes, scene=p["scene"], environment=environment,
                                          size=tuple(p["size"]), spp=p["spp"], seed=p["seed"], progress=progress)
        png = out / f"preview-{environment}.png"
        material.save(render, png)
        images.append((environment, png, put_file(blobs, png), render))
    artifacts = {}
    with context.sessions() as session:
        for environment, png, stored, render in images:
            row = add_artifact(
                session, material_id=p["material_id"], fitted_model_id=p["fitted_model_id"],
                kind=ArtifactKind.render, sha256=stored.sha256, size_bytes=stored.size_bytes, media_type="image/png",
                filename=png.name, metadata={"preview": True, "scene": p["scene"], "environment": environment,
                                             "size": p["size"], "spp": p["spp"], "flakes": flakes is not None,
                                             "exposure": render.exposure, "seconds": render.seconds})
            artifacts[environment] = row.id
    return {"artifacts": artifacts, "flakes": flakes is not None,
            "seconds": {environment: render.seconds for environment, _, _, render in images}}
