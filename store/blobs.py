"""Content-addressed blob store in a local directory.

Layout under the root::

    sha256/ab/cd/abcd...   committed blobs, named by the SHA-256 of their bytes, read-only
    staging/<random>.part  blobs being written

A write goes to a staging file, is fsynced, re-read and its hash checked, then renamed
into place (atomic on one file system) and the directory fsynced. Only then does the
caller write the database record, so a crash at any point leaves either no blob, or a
complete blob with no record (harmless: it is found again by hash, and a collector can
remove unreferenced ones) - never a record pointing at half a file. Stale staging files
of crashed writers are removed when a store is opened.
"""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import re
import secrets
import time
from collections.abc import AsyncIterable, Iterable
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("paintlab.store.blobs")

SHA256_RE = re.compile(r"^[0-9a-f]{64}$")
CHUNK_BYTES = 1 << 20
STALE_STAGING_S = 24 * 3600.0


class BlobError(Exception):
    """A blob could not be stored or read; the message says why."""


class BlobStoreFull(BlobError):
    """The disk under the blob store is full (ENOSPC / EDQUOT)."""


class BlobTooLarge(BlobError):
    """The blob is larger than the store accepts."""


class BlobHashMismatch(BlobError):
    """The bytes do not hash to what the writer was told to expect, or changed on disk."""


@dataclass(frozen=True, slots=True)
class StoredBlob:
    sha256: str
    size_bytes: int
    path: Path
    existed: bool  # True when identical content was already stored


class BlobWriter:
    """Writes one blob into staging; :meth:`commit` verifies and moves it into place, :meth:`abort` removes it.

    Use as a context manager: leaving it without a commit (an exception, a cancelled
    request) aborts.
    """

    def __init__(self, store: BlobStore, *, expected_sha256: str | None = None, max_bytes: int | None = None):
        if expected_sha256 is not None and not SHA256_RE.match(expected_sha256):
            raise ValueError(f"expected_sha256 must be 64 lower-case hex digits, got {expected_sha256!r}")
        self.store = store
        self.expected_sha256 = expected_sha256
        self.max_bytes = max_bytes
        self.size_bytes = 0
        self._hash = hashlib.sha256()
        self.staging_path = store.staging_dir / f"{secrets.token_hex(16)}.part"
        try:
            self._fd: int | None = os.open(self.staging_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except OSError as error:
            raise _storage_error(error, store.root) from error

    def write(self, data: bytes) -> None:
        if self._fd is None:
            raise BlobError("write after commit or abort")
        if self.max_bytes is not None and self.size_bytes + len(data) > self.max_bytes:
            self.abort()
            raise BlobTooLarge(f"blob exceeds the limit of {self.max_bytes} bytes")
        view = memoryview(data)
        try:
            while view:
                written = os.write(self._fd, view)
                view = view[written:]
        except OSError as error:
            self.abort()
            raise _storage_error(error, self.store.root) from error
        self._hash.update(data)
        self.size_bytes += len(data)

    def commit(self) -> StoredBlob:
        """fsync, re-read and verify, rename into place. Returns the stored blob."""
        if self._fd is None:
            raise BlobError("commit after commit or abort")
        digest = self._hash.hexdigest()
        try:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = None
            if self.expected_sha256 is not None and digest != self.expected_sha256:
                raise BlobHashMismatch(f"content hashes to sha256 {digest}, not the expected {self.expected_sha256}")
            on_disk = _file_sha256(self.staging_path)
            if on_disk != digest:
                raise BlobHashMismatch(f"staged blob changed on disk (sha256 {on_disk}, received {digest})")
            final = self.store.path_for(digest)
            existed = final.exists()
            if existed:
                self.staging_path.unlink()
            else:
                final.parent.mkdir(parents=True, exist_ok=True)
                os.chmod(self.staging_path, 0o444)
                os.replace(self.staging_path, final)
                _fsync_dir(final.parent)
        except OSError as error:
            self.abort()
            raise _storage_error(error, self.store.root) from error
        except BlobError:
            self.abort()
            raise
        return StoredBlob(sha256=digest, size_bytes=self.size_bytes, path=final, existed=existed)

    def abort(self) -> None:
        """Close and remove the staging file (idempotent)."""
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass
            self._fd = None
        try:
            self.staging_path.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self) -> BlobWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._fd is not None or exc_type is not None:
            self.abort()


class BlobStore:
    """A directory of immutable blobs addressed by SHA-256."""

    def __init__(self, root: str | os.PathLike[str], *, stale_staging_s: float = STALE_STAGING_S):
        self.root = Path(root)
        self.staging_dir = self.root / "staging"
        try:
            (self.root / "sha256").mkdir(parents=True, exist_ok=True)
            self.staging_dir.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise _storage_error(error, self.root) from error
        self.remove_stale_staging(older_than_s=stale_staging_s)

    def path_for(self, sha256: str) -> Path:
        if not SHA256_RE.match(sha256):
            raise ValueError(f"sha256 must be 64 lower-case hex digits, got {sha256!r}")
        return self.root / "sha256" / sha256[:2] / sha256[2:4] / sha256

    def exists(self, sha256: str) -> bool:
        return self.path_for(sha256).is_file()

    def open(self, sha256: str):
        """A binary file object of a committed blob; :class:`BlobError` if it is missing."""
        try:
            return self.path_for(sha256).open("rb")
        except FileNotFoundError:
            raise BlobError(f"blob {sha256} is missing from the store at {self.root}") from None

    def writer(self, *, expected_sha256: str | None = None, max_bytes: int | None = None) -> BlobWriter:
        return BlobWriter(self, expected_sha256=expected_sha256, max_bytes=max_bytes)

    def put(self, chunks: Iterable[bytes] | bytes, *, expected_sha256: str | None = None,
            max_bytes: int | None = None) -> StoredBlob:
        """Store ``chunks`` (an iterable of bytes, or bytes) and return the committed blob."""
        if isinstance(chunks, bytes | bytearray | memoryview):
            chunks = [bytes(chunks)]
        with self.writer(expected_sha256=expected_sha256, max_bytes=max_bytes) as writer:
            for chunk in chunks:
                writer.write(chunk)
            return writer.commit()

    async def put_async(self, chunks: AsyncIterable[bytes], *, expected_sha256: str | None = None,
                        max_bytes: int | None = None) -> StoredBlob:
        """:meth:`put` for an async stream (a request body); file I/O runs in worker threads."""
        from anyio import to_thread

        writer = await to_thread.run_sync(lambda: self.writer(expected_sha256=expected_sha256, max_bytes=max_bytes))
        with writer:
            async for chunk in chunks:
                if chunk:
                    await to_thread.run_sync(writer.write, chunk)
            return await to_thread.run_sync(writer.commit)

    def remove_stale_staging(self, *, older_than_s: float = STALE_STAGING_S) -> int:
        """Remove staging files older than ``older_than_s`` (left by crashed writers). Returns how many."""
        cutoff = time.time() - older_than_s
        removed = 0
        for path in self.staging_dir.glob("*.part"):
            try:
                if path.stat().st_mtime <= cutoff:
                    path.unlink()
                    removed += 1
            except FileNotFoundError:
                pass
        if removed:
            log.info("removed %d stale staging file(s) from %s", removed, self.staging_dir)
        return removed


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        while chunk := file.read(CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _storage_error(error: OSError, root: Path) -> BlobError:
    if error.errno in (errno.ENOSPC, errno.EDQUOT):
        return BlobStoreFull(f"no space left in the blob store at {root}; nothing was stored "
                             f"(free disk space or set PAINTLAB_BLOB_DIR to a larger disk)")
    return BlobError(f"blob store at {root}: {error.strerror or error}")
