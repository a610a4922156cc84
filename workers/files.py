"""Files between stages: directories as deterministic tars in the blob store, and back.

A stage's output lives in its job's output directory (derived from the job's key); what
later stages, other machines or the API need is put into the content-addressed blob
store (:class:`store.blobs.BlobStore`) and named by its SHA-256. The same directory
always makes the same tar (sorted names, no times or owners), so the same bundle has
the same hash however often it is made.
"""

from __future__ import annotations

import io
import shutil
import tarfile
import tempfile
from pathlib import Path

from store.blobs import CHUNK_BYTES, BlobStore, StoredBlob
from store.settings import get_settings


def blob_store() -> BlobStore:
    return BlobStore(get_settings().blob_path)


def _chunks(path: Path):
    with path.open("rb") as handle:
        while chunk := handle.read(CHUNK_BYTES):
            yield chunk


def put_file(blobs: BlobStore, path: str | Path) -> StoredBlob:
    return blobs.put(_chunks(Path(path)))


def put_directory(blobs: BlobStore, root: str | Path) -> StoredBlob:
    """Store ``root`` as a deterministic tar (entries relative to ``root``)."""
    root = Path(root)
    with tempfile.NamedTemporaryFile(suffix=".tar", dir=blobs.staging_dir, delete=False) as handle:
        tmp = Path(handle.name)
    try:
        with tarfile.open(tmp, "w", format=tarfile.PAX_FORMAT) as tar:
            for path in sorted(p for p in root.rglob("*") if p.is_file()):
                info = tarfile.TarInfo(path.relative_to(root).as_posix())
                info.size, info.mode, info.mtime = path.stat().st_size, 0o644, 0
                with path.open("rb") as data:
                    tar.addfile(info, data)
        return put_file(blobs, tmp)
    finally:
        tmp.unlink(missing_ok=True)


def get_directory(blobs: BlobStore, sha256: str, into: str | Path) -> Path:
    """Unpack the tar blob ``sha256`` into ``into`` (once: a complete earlier unpacking is reused)."""
    into = Path(into)
    marker = into / ".unpacked"
    if marker.is_file() and marker.read_text() == sha256:
        return into
    shutil.rmtree(into, ignore_errors=True)
    into.mkdir(parents=True)
    with blobs.open(sha256) as handle, tarfile.open(fileobj=handle, mode="r") as tar:
        tar.extractall(into, filter="data")
    marker.write_text(sha256)
    return into


def get_bytes(blobs: BlobStore, sha256: str) -> bytes:
    with blobs.open(sha256) as handle:
        return handle.read()


def put_bytes(blobs: BlobStore, data: bytes) -> StoredBlob:
    return blobs.put(io.BytesIO(data).getvalue())
