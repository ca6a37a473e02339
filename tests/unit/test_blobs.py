"""Blob stores: the same behaviour from the local and the S3 (moto server) backend."""

from __future__ import annotations

import hashlib
import itertools
import os
import random
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from schemas.blobs import BlobRef
from schemas.errors import NotFound
from storage import blobs
from storage.blobs import (
    BlobStore,
    CorruptBlob,
    FsspecBlobStore,
    InvalidBlobKey,
    LocalBlobStore,
    blob_store_from_url,
)

BUCKET = "meshrag-test-blobs"
_prefix_counter = itertools.count()


def _bytes(seed: int, n: int = 4096) -> bytes:
    return random.Random(seed).randbytes(n)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@dataclass
class Backend:
    """A store under test, plus a way to tamper with its raw objects behind its back."""

    name: str
    store: BlobStore
    overwrite_raw: Callable[[str, bytes], None]
    raw_exists: Callable[[str], bool]


@pytest.fixture(scope="module")
def moto_endpoint() -> Iterator[str]:
    """A real moto S3 server on loopback (port picked by the OS), for this module."""
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    try:
        yield f"http://{host}:{port}"
    finally:
        server.stop()


@pytest.fixture(scope="module")
def s3_client(moto_endpoint: str) -> Any:
    import boto3

    client = boto3.client(
        "s3",
        endpoint_url=moto_endpoint,
        region_name="us-east-1",
        aws_access_key_id="testing",
        aws_secret_access_key="testing",
    )
    client.create_bucket(Bucket=BUCKET)
    return client


@pytest.fixture
def s3_env(moto_endpoint: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Iterator[str]:
    """Fake credentials and the moto endpoint in the environment; nothing else leaks in."""
    for var in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_SECURITY_TOKEN", "AWS_ENDPOINT_URL"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "no-aws-config"))
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "no-aws-credentials"))
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    monkeypatch.setenv(blobs.ENDPOINT_ENV, moto_endpoint)
    yield moto_endpoint


def _sharded(key: str) -> str:
    """The documented layout, computed independently of the implementation."""
    return f"{key[:2]}/{key}"


@pytest.fixture(params=["local", "s3"])
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> Backend:
    if request.param == "local":
        root = tmp_path / "blobs"
        local = LocalBlobStore(root)

        def overwrite_local(key: str, data: bytes) -> None:
            (root / _sharded(key)).write_bytes(data)

        return Backend("local", local, overwrite_local, lambda k: (root / _sharded(k)).is_file())

    request.getfixturevalue("s3_env")
    client = request.getfixturevalue("s3_client")
    prefix = f"run{next(_prefix_counter)}/blobs"
    s3 = FsspecBlobStore(f"s3://{BUCKET}/{prefix}/")

    def overwrite_s3(key: str, data: bytes) -> None:
        client.put_object(Bucket=BUCKET, Key=f"{prefix}/{_sharded(key)}", Body=data)

    def raw_exists_s3(key: str) -> bool:
        resp = client.list_objects_v2(Bucket=BUCKET, Prefix=f"{prefix}/{_sharded(key)}")
        return resp.get("KeyCount", 0) > 0

    return Backend("s3", s3, overwrite_s3, raw_exists_s3)


# --- the protocol, against every backend -------------------------------------------------


def test_store_satisfies_protocol(backend: Backend) -> None:
    assert isinstance(backend.store, BlobStore)
    assert backend.store.url.startswith("file:///" if backend.name == "local" else "s3://")


def test_stored_lists_every_blob_with_when_it_was_last_written(backend: Backend) -> None:
    """What garbage collection walks: every key, once, with a write time near now (a put
    of the same bytes writes them again); nothing else in the store is listed."""
    store = backend.store
    assert list(store.stored()) == []
    before = time.time() - 5
    refs = [store.put(_bytes(n)) for n in (1, 2, 3)]
    listed = dict(store.stored())
    assert set(listed) == {r.key for r in refs}
    assert all(before < t < time.time() + 5 for t in listed.values())
    assert store.written_at(refs[0].key) == pytest.approx(listed[refs[0].key], abs=1.0)
    store.delete(refs[0].key)
    assert refs[0].key not in dict(store.stored())
    assert store.written_at(refs[0].key) is None


def test_round_trip(backend: Backend) -> None:
    data = _bytes(1)
    ref = backend.store.put(data, media_type="model/gltf-binary")
    assert isinstance(ref, BlobRef)
    assert ref.key == _sha(data)
    assert ref.size == len(data)
    assert ref.media_type == "model/gltf-binary"
    assert backend.store.get(ref) == data
    assert backend.store.get(ref.key) == data
    assert backend.raw_exists(ref.key), "blob not stored under root/ab/<key>"


def test_default_media_type_and_empty_blob(backend: Backend) -> None:
    ref = backend.store.put(b"")
    assert ref.key == _sha(b"")
    assert ref.size == 0
    assert ref.media_type == "application/octet-stream"
    assert backend.store.get(ref) == b""


def test_same_bytes_same_key_and_put_is_idempotent(backend: Backend) -> None:
    data = _bytes(2)
    first = backend.store.put(data)
    second = backend.store.put(bytes(data))
    assert first.key == second.key
    assert first.size == second.size == len(data)
    assert backend.store.get(first) == data


def test_different_bytes_different_keys(backend: Backend) -> None:
    a, b = _bytes(3), _bytes(4)
    assert a != b
    ref_a, ref_b = backend.store.put(a), backend.store.put(b)
    assert ref_a.key != ref_b.key
    assert backend.store.get(ref_a) == a
    assert backend.store.get(ref_b) == b


def test_get_missing_raises_not_found_naming_key(backend: Backend) -> None:
    key = _sha(b"never stored")
    with pytest.raises(NotFound, match=key):
        backend.store.get(key)
    with pytest.raises(NotFound, match=key):
        backend.store.get(BlobRef(key=key, size=12))


def test_corruption_detected(backend: Backend) -> None:
    data = _bytes(5)
    ref = backend.store.put(data)
    tampered = bytearray(data)
    tampered[100] ^= 0xFF
    backend.overwrite_raw(ref.key, bytes(tampered))
    with pytest.raises(CorruptBlob, match=f"corrupt blob {ref.key}"):
        backend.store.get(ref)
    assert issubclass(CorruptBlob, ValueError)


def test_put_again_repairs_corrupt_copy(backend: Backend) -> None:
    data = _bytes(6)
    ref = backend.store.put(data)
    backend.overwrite_raw(ref.key, b"garbage")
    backend.store.put(data)
    assert backend.store.get(ref) == data


def test_exists_and_delete(backend: Backend) -> None:
    data, other = _bytes(7), _bytes(8)
    ref = backend.store.put(data)
    ref_other = backend.store.put(other)
    assert backend.store.exists(ref.key)
    backend.store.delete(ref.key)
    assert not backend.store.exists(ref.key)
    assert not backend.raw_exists(ref.key)
    with pytest.raises(NotFound, match=ref.key):
        backend.store.get(ref)
    # deleting one blob leaves the others, and deleting again is a no-op
    assert backend.store.get(ref_other) == other
    backend.store.delete(ref.key)
    assert not backend.store.exists(_sha(b"never stored"))


@pytest.mark.parametrize("bad", ["", "../../etc/passwd", "ABCDEF" + "0" * 58, "0" * 63])
def test_invalid_keys_rejected(backend: Backend, bad: str) -> None:
    with pytest.raises(InvalidBlobKey):
        backend.store.get(bad)
    with pytest.raises(InvalidBlobKey):
        backend.store.exists(bad)
    with pytest.raises(InvalidBlobKey):
        backend.store.delete(bad)


# --- local backend specifics -------------------------------------------------------------


def _files_under(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else []


def test_local_layout_is_sharded(tmp_path: Path) -> None:
    store = LocalBlobStore(tmp_path / "blobs")
    data = _bytes(9)
    ref = store.put(data)
    expected = tmp_path / "blobs" / ref.key[:2] / ref.key
    assert _files_under(tmp_path / "blobs") == [expected]
    assert expected.read_bytes() == data
    assert store.url == (tmp_path / "blobs").resolve().as_uri()


def test_local_crash_before_rename_leaves_no_blob_and_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "blobs"
    store = LocalBlobStore(root)
    kept = store.put(_bytes(10))
    data = _bytes(11)
    key = _sha(data)

    def crash(src: Any, dst: Any) -> None:
        raise OSError("simulated crash during rename")

    monkeypatch.setattr(blobs.os, "replace", crash)
    with pytest.raises(OSError, match="simulated crash"):
        store.put(data)
    monkeypatch.undo()

    assert not store.exists(key)
    with pytest.raises(NotFound, match=key):
        store.get(key)
    assert _files_under(root) == [store.path_for(kept.key)], "temp file left behind"
    assert store.put(data).key == key  # and a retry succeeds
    assert store.get(key) == data


@pytest.mark.parametrize("syncfs", [True, False], ids=["syncfs", "fsync-fallback"])
def test_local_write_is_flushed_before_rename_and_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, syncfs: bool
) -> None:
    """Data reaches the disk before any rename, and the renames before put returns."""
    calls: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace
    tmp_dirs: list[Path] = []
    items = [(_bytes(12), "a/b"), (_bytes(13), "c/d"), (_bytes(14), "e/f")]

    def spy_fsync(fd: int) -> None:
        calls.append("flush")
        real_fsync(fd)

    def spy_syncfs(fd: int) -> int:
        calls.append("flush")
        real_fsync(fd)
        return 0

    def spy_replace(src: Any, dst: Any) -> None:
        calls.append("replace")
        src_path, dst_path = Path(src), Path(dst)
        tmp_dirs.append(src_path.parent)
        assert src_path.parent == dst_path.parent, "temp file must be in the blob's directory"
        assert src_path.read_bytes() in {d for d, _ in items}, "temp file incomplete"
        real_replace(src, dst)

    store = LocalBlobStore(tmp_path / "blobs")
    monkeypatch.setattr(blobs, "_SYNCFS", spy_syncfs if syncfs else False)
    monkeypatch.setattr(blobs.os, "fsync", spy_fsync)
    monkeypatch.setattr(blobs.os, "replace", spy_replace)
    refs = blobs.put_many(store, items)
    monkeypatch.undo()

    first, last = calls.index("replace"), len(calls) - 1 - calls[::-1].index("replace")
    assert calls.count("replace") == 3
    assert "flush" in calls[:first], f"no flush before the renames: {calls}"
    assert "flush" in calls[last:], f"no flush after the renames: {calls}"
    if syncfs:  # one flush for the data, one for the directory entries
        assert calls.count("flush") == 2, calls
    assert tmp_dirs == [store.path_for(r.key).parent for r in refs]
    assert [store.get(r) for r in refs] == [d for d, _ in items]
    assert [r.media_type for r in refs] == ["a/b", "c/d", "e/f"]


def test_local_put_many_failure_leaves_no_temp_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "blobs"
    store = LocalBlobStore(root)
    real_replace = os.replace
    renamed: list[str] = []

    def second_fails(src: Any, dst: Any) -> None:
        if renamed:
            raise OSError("simulated full disk")
        renamed.append(str(dst))
        real_replace(src, dst)

    monkeypatch.setattr(blobs.os, "replace", second_fails)
    with pytest.raises(OSError, match="full disk"):
        store.put_many([(_bytes(20), "x/y"), (_bytes(21), "x/y"), (_bytes(22), "x/y")])
    monkeypatch.undo()
    # the first blob is whole under its key; the others left nothing, not even temp files
    assert _files_under(root) == [Path(renamed[0])]
    assert store.get(_sha(_bytes(20))) == _bytes(20)


# --- blob_store_from_url -----------------------------------------------------------------


def test_from_url_file_scheme(tmp_path: Path) -> None:
    store = blob_store_from_url((tmp_path / "b").as_uri())
    assert isinstance(store, LocalBlobStore)
    assert store.root == (tmp_path / "b").resolve()
    assert store.url == (tmp_path / "b").resolve().as_uri()
    ref = store.put(b"hello")
    assert (tmp_path / "b" / _sharded(ref.key)).read_bytes() == b"hello"


def test_from_url_plain_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = blob_store_from_url(str(tmp_path / "plain"))
    assert isinstance(store, LocalBlobStore)
    assert store.root == (tmp_path / "plain").resolve()
    monkeypatch.chdir(tmp_path)
    relative = blob_store_from_url("rel/blobs")
    assert isinstance(relative, LocalBlobStore)
    assert relative.root == (tmp_path / "rel" / "blobs").resolve()


def test_from_url_s3_honours_endpoint_env(s3_env: str, s3_client: Any) -> None:
    store = blob_store_from_url(f"s3://{BUCKET}/from-url")
    assert isinstance(store, FsspecBlobStore)
    assert store.url == f"s3://{BUCKET}/from-url"
    assert store.storage_options["client_kwargs"]["endpoint_url"] == s3_env
    ref = store.put(b"via url", media_type="text/plain")
    head = s3_client.head_object(Bucket=BUCKET, Key=f"from-url/{_sharded(ref.key)}")
    assert head["ContentLength"] == len(b"via url")
    assert head["ContentType"] == "text/plain"
    assert store.get(ref) == b"via url"


def test_fsspec_store_at_bucket_root_and_explicit_options_win(
    s3_env: str, s3_client: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    options: dict[str, Any] = {"client_kwargs": {"endpoint_url": s3_env}}
    monkeypatch.setenv(blobs.ENDPOINT_ENV, "http://127.0.0.1:9")  # would fail if used
    store = FsspecBlobStore(f"s3://{BUCKET}", storage_options=options)
    assert options == {"client_kwargs": {"endpoint_url": s3_env}}  # caller's dict untouched
    ref = store.put(b"at root")
    s3_client.head_object(Bucket=BUCKET, Key=_sharded(ref.key))
    assert store.get(ref.key) == b"at root"


@pytest.mark.parametrize(
    "url", ["ftp://x", "http://example.invalid/blobs", "gs://bucket/prefix", "memory://x"]
)
def test_from_url_unknown_scheme(url: str) -> None:
    with pytest.raises(ValueError, match="unsupported blob store URL") as exc:
        blob_store_from_url(url)
    message = str(exc.value)
    assert url in message
    assert "file://" in message
    assert "s3://" in message


@pytest.mark.parametrize("url", ["", "   ", "s3://", "s3:///prefix", "file://otherhost/x"])
def test_from_url_malformed(url: str) -> None:
    with pytest.raises(ValueError):
        blob_store_from_url(url)


def test_a_job_runs_end_to_end_on_s3_blobs(
    s3_env: str, s3_client: Any, home: Path, chair_ply: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Embedded mode with MESHRAG_BLOB_URL=s3://…: prompt, parts, GLB and manifest in S3."""
    from schemas import GenerateRequest, JobState
    from worker.client import Client
    from worker.config import Settings

    monkeypatch.setenv("MESHRAG_BLOB_URL", f"s3://{BUCKET}/jobs")
    client = Client(Settings.from_env())
    assert isinstance(client.rt.blobs, FsspecBlobStore)
    prompt = client.upload_prompt(chair_ply)
    st = client.wait(client.submit(GenerateRequest(prompt=prompt)), timeout=120)
    assert st.state is JobState.succeeded, st.error
    assert st.result is not None and st.result.parts > 1
    listed = s3_client.list_objects_v2(Bucket=BUCKET, Prefix="jobs/")
    keys = {obj["Key"].rsplit("/", 1)[-1] for obj in listed.get("Contents", [])}
    assert {prompt.blob.key, st.result.mesh.key, st.result.manifest.key} <= keys
    manifest = client.manifest(st.result.asset_id)
    assert {p.mesh.key for p in manifest.parts} <= keys


def test_an_unreachable_s3_store_is_a_named_transient_error(
    s3_env: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Nothing listens on the endpoint: put and get say the store is unavailable (a
    ConnectionError, which tasks retry), naming it; a missing blob is still NotFound."""
    import socket

    from storage.blobs import BlobStoreUnavailable
    from worker.tasks import transient_errors

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed once the block ends: connections are refused
    options: dict[str, Any] = {
        "client_kwargs": {"endpoint_url": f"http://127.0.0.1:{port}"},
        "config_kwargs": {"connect_timeout": 1, "retries": {"max_attempts": 1}},
    }
    down = FsspecBlobStore(f"s3://{BUCKET}/down", storage_options=options)
    with pytest.raises(BlobStoreUnavailable, match=rf"blob store s3://{BUCKET}/down unavailable"):
        down.put(b"data")
    with pytest.raises(BlobStoreUnavailable) as info:
        down.get("0" * 64)
    assert isinstance(info.value, transient_errors())
    up = FsspecBlobStore(f"s3://{BUCKET}/up")
    with pytest.raises(NotFound):
        up.get("0" * 64)


def test_s3_credential_errors_are_named_not_retried(monkeypatch: pytest.MonkeyPatch) -> None:
    """No credentials (botocore's NoCredentialsError), a refusal (s3fs turns AccessDenied
    into PermissionError) or a key the store does not know: BlobStoreDenied naming the
    store and what to set, not a traceback and not a transient error (tasks would retry
    it for nothing)."""
    from botocore.exceptions import ClientError, NoCredentialsError

    from storage.blobs import BlobStoreDenied
    from worker.tasks import transient_errors

    class RefusingFs:
        def pipe_file(self, *_: Any, **__: Any) -> None:
            raise NoCredentialsError()

        def cat_file(self, *_: Any) -> bytes:
            raise PermissionError("Access Denied")

        def invalidate_cache(self, *_: Any) -> None:
            pass

        def exists(self, *_: Any) -> bool:
            error = {"Error": {"Code": "InvalidAccessKeyId", "Message": "unknown key"}}
            raise ClientError(error, "HeadObject")  # type: ignore[arg-type]

    store = FsspecBlobStore(f"s3://{BUCKET}/refusing")
    monkeypatch.setattr(store, "fs", RefusingFs())
    with pytest.raises(BlobStoreDenied, match=rf"blob store s3://{BUCKET}/refusing refused put"):
        store.put(b"data")
    with pytest.raises(BlobStoreDenied, match="AWS_ACCESS_KEY_ID") as info:
        store.get("0" * 64)
    assert not isinstance(info.value, transient_errors())
    with pytest.raises(BlobStoreDenied, match="InvalidAccessKeyId"):
        store.exists("0" * 64)


def test_a_missing_bucket_is_named_not_a_missing_blob(s3_env: str, s3_client: Any) -> None:
    """s3fs says FileNotFoundError for a bucket that does not exist as for a key: the
    store tells them apart (a web backend answered 404 "blob not found", or a bare
    FileNotFoundError on upload)."""
    from storage.blobs import BlobStoreMissing
    from worker.tasks import transient_errors

    store = blob_store_from_url("s3://no-such-bucket-meshrag/p")
    with pytest.raises(BlobStoreMissing, match="the bucket 'no-such-bucket-meshrag' does not"):
        store.put(b"data")
    with pytest.raises(BlobStoreMissing, match="point MESHRAG_BLOB_URL at one") as info:
        store.get("0" * 64)
    assert not isinstance(info.value, transient_errors())
    with pytest.raises(NotFound, match="not found in s3://"):  # a missing key stays NotFound
        blob_store_from_url(f"s3://{BUCKET}/p").get("0" * 64)
