"""The content-addressed blob store: staging, verification, crashes and a full disk leave nothing half-written."""

from __future__ import annotations

import errno
import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from store.blobs import BlobError, BlobHashMismatch, BlobStore, BlobStoreFull, BlobTooLarge

DATA = os.urandom(300_000)
SHA = hashlib.sha256(DATA).hexdigest()


def committed(store: BlobStore) -> list[Path]:
    return [p for p in (store.root / "sha256").rglob("*") if p.is_file()]


def staged(store: BlobStore) -> list[Path]:
    return list(store.staging_dir.iterdir())


def chunks(data: bytes, size: int = 65536):
    for start in range(0, len(data), size):
        yield data[start:start + size]


def test_put_is_addressed_by_content_and_read_back(tmp_path):
    store = BlobStore(tmp_path)
    blob = store.put(chunks(DATA))
    assert (blob.sha256, blob.size_bytes, blob.existed) == (SHA, len(DATA), False)
    assert blob.path == tmp_path / "sha256" / SHA[:2] / SHA[2:4] / SHA
    with store.open(SHA) as file:
        assert file.read() == DATA
    assert oct(blob.path.stat().st_mode & 0o777) == oct(0o444)
    assert staged(store) == []


def test_identical_content_is_stored_once(tmp_path):
    store = BlobStore(tmp_path)
    first, second = store.put(DATA), store.put(chunks(DATA, 1000))
    assert second.existed and second.path == first.path
    assert len(committed(store)) == 1 and staged(store) == []


def test_expected_hash_is_checked_and_a_mismatch_stores_nothing(tmp_path):
    store = BlobStore(tmp_path)
    with pytest.raises(BlobHashMismatch, match="not the expected"):
        store.put(DATA, expected_sha256="0" * 64)
    assert committed(store) == [] and staged(store) == []
    assert store.put(DATA, expected_sha256=SHA).sha256 == SHA


def test_a_failure_mid_write_leaves_no_blob(tmp_path):
    store = BlobStore(tmp_path)

    def broken():
        yield DATA[:100_000]
        raise RuntimeError("simulated crash of the producer")

    with pytest.raises(RuntimeError, match="simulated crash"):
        store.put(broken())
    assert committed(store) == [] and staged(store) == []


def test_bytes_changed_on_disk_before_commit_are_caught(tmp_path):
    store = BlobStore(tmp_path)
    writer = store.writer()
    writer.write(DATA)
    with open(writer.staging_path, "r+b") as file:  # a bit flip between write and commit
        file.write(b"\x00")
    with pytest.raises(BlobHashMismatch, match="changed on disk"):
        writer.commit()
    assert committed(store) == [] and staged(store) == []


def test_size_limit(tmp_path):
    store = BlobStore(tmp_path)
    with pytest.raises(BlobTooLarge, match="limit of 1000 bytes"):
        store.put(chunks(DATA, 600), max_bytes=1000)
    assert committed(store) == [] and staged(store) == []


def test_disk_full_is_a_clear_error_and_leaves_no_partial_blob(tmp_path, monkeypatch):
    store = BlobStore(tmp_path)
    real_write = os.write
    written = {"bytes": 0}

    def filling_disk(fd, data):
        if "/staging/" not in os.readlink(f"/proc/self/fd/{fd}"):
            return real_write(fd, data)
        if written["bytes"] + len(data) > 150_000:
            raise OSError(errno.ENOSPC, "No space left on device")
        written["bytes"] += len(data)
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", filling_disk)
    with pytest.raises(BlobStoreFull, match="no space left in the blob store") as caught:
        store.put(chunks(DATA))
    assert "nothing was stored" in str(caught.value)
    assert committed(store) == [] and staged(store) == []


def test_other_os_errors_are_blob_errors(tmp_path, monkeypatch):
    store = BlobStore(tmp_path)
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(errno.EIO, "Input/output error")))
    with pytest.raises(BlobError, match="Input/output error"):
        store.put(DATA)
    assert committed(store) == [] and staged(store) == []


def test_bad_hashes_cannot_name_paths(tmp_path):
    store = BlobStore(tmp_path)
    for bad in ("../../etc/passwd", "A" * 64, "a" * 63):
        with pytest.raises(ValueError, match="64 lower-case hex"):
            store.path_for(bad)
    with pytest.raises(BlobError, match="missing"):
        store.open("b" * 64)


def test_a_killed_writer_leaves_no_blob_and_its_staging_file_is_cleaned(tmp_path):
    """SIGKILL a process half-way through a blob: nothing committed; the next store removes the leftover."""
    script = textwrap.dedent(f"""
        import sys, time
        from store.blobs import BlobStore
        store = BlobStore({str(tmp_path)!r})
        writer = store.writer()
        writer.write(b"x" * 100_000)
        print(writer.staging_path, flush=True)
        time.sleep(60)
        writer.write(b"y" * 100_000)
        writer.commit()
    """)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                               cwd=Path(__file__).resolve().parents[2])
    try:
        staging_path = Path(process.stdout.readline().strip())
        assert staging_path.exists()
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    store = BlobStore(tmp_path, stale_staging_s=3600)
    assert committed(store) == [] and staged(store) == [staging_path]  # a recent leftover may be a live writer
    old = time.time() - 7200
    os.utime(staging_path, (old, old))
    store = BlobStore(tmp_path, stale_staging_s=3600)
    assert committed(store) == [] and staged(store) == []


async def _agen(data: bytes):
    for part in chunks(data):
        yield part


def test_async_put_streams_a_request_body(tmp_path):
    import anyio

    store = BlobStore(tmp_path)
    blob = anyio.run(lambda: store.put_async(_agen(DATA)))
    assert blob.sha256 == SHA and store.exists(SHA) and staged(store) == []
