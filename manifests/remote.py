"""Output roots on object storage: ``--out s3://bucket/prefix`` (and ``gs://``) through fsspec.

An output root is a local :class:`pathlib.Path` or an :class:`ObjectPath`: the small part of pathlib that
volsurf uses (``/``, ``name``, ``parent``, ``exists``, ``glob``, ``read_bytes``, ``write_bytes``, ``unlink``,
``stat``...), on an fsspec file system. An ``ObjectPath`` has no ``__fspath__``: code that would hand it
to ``open`` or ``os`` fails loudly (``TypeError``) instead of writing a local file named ``s3:``.
``file://`` roots are local paths (:func:`as_root`): the local code, with its renames, runs on them.

What a bucket gives in place of ``rename`` (docs/storage.md, "Object storage"): one ``PUT`` is atomic
(an object is seen whole or not at all), every object volsurf writes has a unique name or is a whole
replacement of one object (a pack, a run record), and a manifest part is the commit: a pack with no
row naming its key is not done. Exclusive creation (:func:`write_new`: ``If-None-Match: *`` on S3, a
generation precondition on GCS) makes locks and guards part names against a collision.

Credentials and endpoints are the store's own: the AWS variables (``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION``, ``AWS_ENDPOINT_URL_S3`` for an S3-compatible
server) or ``~/.aws``; ``GOOGLE_APPLICATION_CREDENTIALS`` for GCS. :data:`OPTIONS_ENV` adds fsspec
options as JSON.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import types
import uuid
from pathlib import Path

#: URL schemes an output root may have: fsspec protocol -> (the module it needs, the install line).
SCHEMES = {
    "s3": ("s3fs", "pip install 'volsurf[s3]'"),
    "gs": ("gcsfs", "pip install gcsfs"),
}
#: Environment variable holding extra fsspec options for a scheme, as JSON: ``{"s3": {"anon": false}}``.
OPTIONS_ENV = "VOLSURF_STORAGE_OPTIONS"
#: Bytes an artifact pack is read in from a bucket (one request per block; a member is one range).
READ_BLOCK = 1 << 20
#: Bytes read from a pack's end when it is opened on a bucket, in one ranged GET: the end record, the
#: central directory (7.3 kB with `.key` for a corals render pack of 121 members) and ``.key`` (the last member) lie
#: there, so a done-check is one request; a longer index is read on, by :data:`READ_BLOCK`.
PACK_TAIL = 1 << 15
#: The folder, in a machine's temp folder, where packs bound for a bucket are written before their upload.
STAGING_DIR = "volsurf-staging"
#: What to check when a process cannot write a bucket: the store's own credential and endpoint settings.
CREDENTIALS_FIX = (
    "check the bucket exists and the credentials (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, AWS_ENDPOINT_URL_S3 "
    "for an S3-compatible server; GOOGLE_APPLICATION_CREDENTIALS for gs://) can write it"
)

_filesystems: dict = {}  # (pid, protocol) -> fsspec file system


class StorageError(ValueError):
    """An output root that cannot be used: an unsupported scheme, or the store's package missing."""


def url_protocol(url: str) -> str | None:
    """The scheme of ``url`` (``s3``, ``gs``, ``file``), or None for a plain path."""
    head, sep, _ = url.partition("://")
    return head.lower() if sep and head.isalnum() and len(head) > 1 else None


def filesystem(protocol: str, what: str = "output", flag: str = "--out"):
    """The fsspec file system of ``protocol`` for this process (listings never cached: another process
    or host writes parts and locks while this one reads). ``what`` and ``flag`` name the setting in
    errors (``source``, ``--source``).

    Raises
    ------
    StorageError
      The scheme is not supported, or its package is not installed (the message has the install line).
    """
    key = (os.getpid(), protocol)
    fs = _filesystems.get(key)
    if fs is not None:
        return fs
    if protocol not in SCHEMES:
        raise StorageError(
            f"{protocol}:// is not a supported {what}: use a local folder, file://, "
            + ", ".join(f"{s}://" for s in SCHEMES)
        )
    module, install = SCHEMES[protocol]
    try:
        import fsspec

        __import__(module)
    except ImportError:
        raise StorageError(f"{flag} {protocol}://... needs {module}: {install}") from None
    try:
        extra = json.loads(os.environ.get(OPTIONS_ENV) or "{}").get(protocol, {})
    except (ValueError, AttributeError):
        raise StorageError(f"${OPTIONS_ENV} is not a JSON object of scheme -> fsspec options") from None
    fs = fsspec.filesystem(protocol, use_listings_cache=False, skip_instance_cache=True, **extra)
    _filesystems[key] = fs
    return fs


class ObjectPath:
    """A path on an object store: ``<protocol>://<bucket>/<key>``, with the pathlib subset volsurf uses.

    A "folder" is a key prefix: :meth:`mkdir` does nothing, :meth:`is_dir` is true when an object lies
    under it.
    """

    __slots__ = ("url",)

    def __init__(self, url: str):
        proto = url_protocol(str(url))
        if proto is None:
            raise StorageError(f"{url!r} is not a URL (<scheme>://<bucket>/<prefix>)")
        bucket_and_key = str(url)[len(proto) + 3 :].strip("/")
        if not bucket_and_key or any(p in ("", ".", "..") for p in bucket_and_key.split("/")):
            raise StorageError(f"{url!r}: expected {proto}://<bucket>/<prefix> with no empty, . or .. parts")
        self.url = f"{proto}://{bucket_and_key}"

    # ---------------------------------------------------------------- names
    @property
    def protocol(self) -> str:
        return self.url.split("://", 1)[0]

    @property
    def path(self) -> str:
        """The key fsspec takes: ``<bucket>/<key>``."""
        return self.url.split("://", 1)[1]

    @property
    def fs(self):
        return filesystem(self.protocol)

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[-1]

    @property
    def suffix(self) -> str:
        name = self.name
        i = name.rfind(".")
        return name[i:] if 0 < i < len(name) - 1 else ""

    @property
    def stem(self) -> str:
        return self.name[: len(self.name) - len(self.suffix)]

    @property
    def parent(self) -> ObjectPath:
        head = self.path.rsplit("/", 1)[0] if "/" in self.path else self.path
        return ObjectPath(f"{self.protocol}://{head}")

    @property
    def parts(self) -> tuple[str, ...]:
        return (f"{self.protocol}://", *self.path.split("/"))

    def __truediv__(self, other) -> ObjectPath:
        rel = str(other).replace(os.sep, "/").strip("/")
        return ObjectPath(f"{self.url}/{rel}") if rel else self

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"ObjectPath({self.url!r})"

    def __eq__(self, other) -> bool:
        return isinstance(other, ObjectPath) and other.url == self.url

    def __lt__(self, other) -> bool:
        return self.url < other.url

    def __hash__(self) -> int:
        return hash(self.url)

    def absolute(self) -> ObjectPath:
        return self

    resolve = absolute

    def relative_to(self, other) -> Path:
        base = str(other).rstrip("/") + "/"
        if not self.url.startswith(base):
            raise ValueError(f"{self.url} is not under {other}")
        return Path(self.url[len(base) :])

    # ---------------------------------------------------------------- reads
    def exists(self) -> bool:
        return self.fs.exists(self.path)

    def is_file(self) -> bool:
        return self.fs.isfile(self.path)

    def is_dir(self) -> bool:
        return self.fs.isdir(self.path)

    def stat(self):
        """``st_size``, ``st_mtime`` (the object's last write), ``st_mtime_ns`` and ``etag`` (what changes
        when the object is written again) of the object."""
        try:
            info = self.fs.info(self.path)
        except FileNotFoundError:
            raise FileNotFoundError(f"{self.url}: no such object") from None
        mtime = info.get("LastModified") or info.get("mtime") or info.get("updated")
        t = mtime.timestamp() if hasattr(mtime, "timestamp") else float(mtime or 0)
        etag = info.get("ETag") or info.get("etag") or info.get("generation") or ""
        return types.SimpleNamespace(
            st_size=int(info.get("size") or 0), st_mtime=t, st_mtime_ns=int(t * 1e9), st_ino=0, etag=str(etag)
        )

    def iterdir(self):
        try:
            found = self.fs.ls(self.path, detail=False)
        except FileNotFoundError:
            return iter(())
        return iter(sorted(ObjectPath(f"{self.protocol}://{p}") for p in found if p.strip("/") != self.path))

    def glob(self, pattern: str):
        return iter(sorted(ObjectPath(f"{self.protocol}://{p}") for p in self.fs.glob(f"{self.path}/{pattern}")))

    def read_bytes(self) -> bytes:
        try:
            return self.fs.cat_file(self.path)
        except FileNotFoundError:
            raise FileNotFoundError(f"{self.url}: no such object") from None

    def read_text(self, encoding: str = "utf-8") -> str:
        return self.read_bytes().decode(encoding)

    def open(self, mode: str = "rb", **kw):
        return self.fs.open(self.path, mode, **kw)

    # ---------------------------------------------------------------- writes
    def write_bytes(self, data: bytes) -> int:
        """Write the whole object in one request: readers see the old object or this one, never a part."""
        self.fs.pipe_file(self.path, bytes(data))
        return len(data)

    def write_text(self, text: str, encoding: str = "utf-8") -> int:
        return self.write_bytes(text.encode(encoding))

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        """Nothing: a bucket has no folders, a prefix exists while an object lies under it."""

    def unlink(self, missing_ok: bool = False) -> None:
        try:
            self.fs.rm_file(self.path)
        except FileNotFoundError:
            if not missing_ok:
                raise


def is_url(text: str) -> bool:
    """Whether ``text`` names an object-store location (``s3://...``, ``gs://...``), not a local path."""
    proto = url_protocol(str(text))
    return proto is not None and proto != "file"


def is_remote(path) -> bool:
    """Whether ``path`` lies on an object store."""
    return isinstance(path, ObjectPath)


def as_path(path):
    """``path`` as a :class:`~pathlib.Path` or an :class:`ObjectPath` (what ``Path(path)`` is for a local one)."""
    return path if isinstance(path, ObjectPath) else Path(path)


def as_root(out):
    """An output root from a ``--out`` value: a local folder, ``file://<path>`` (local), or an
    :class:`ObjectPath` for ``s3://`` / ``gs://`` (its file system checked now: a missing package is
    a :class:`StorageError` naming the install line before any work)."""
    if isinstance(out, (ObjectPath, Path)):
        return out
    text = str(out)
    proto = url_protocol(text)
    if proto is None:
        return Path(text)
    if proto == "file":
        return Path(text[len("file://") :] or "/")
    root = ObjectPath(text)
    filesystem(root.protocol)
    return root


def write_new(path, data: bytes) -> None:
    """Create ``path`` holding ``data`` only if nothing is there (a lock, a part name that must be new).

    Local: ``O_CREAT | O_EXCL``. A bucket: a conditional write (``If-None-Match: *`` on S3), one request,
    so two writers racing for one name get one success and one ``FileExistsError``.

    Raises
    ------
    FileExistsError
      Something is at ``path`` already.
    """
    if isinstance(path, ObjectPath):
        path.fs.pipe_file(path.path, bytes(data), mode="create")
        return
    fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def touch(path) -> None:
    """Mark ``path`` as written now (its mtime; on a bucket, the object written again)."""
    if isinstance(path, ObjectPath):
        path.write_bytes(path.read_bytes())
    else:
        os.utime(path)


def readable(path):
    """What pyarrow's readers take for ``path``: the local path, or the object's bytes in a buffer."""
    if isinstance(path, ObjectPath):
        import pyarrow as pa

        return pa.BufferReader(path.read_bytes())
    return path


def upload(local: Path, dest: ObjectPath, exclusive: bool = False) -> None:
    """Copy the local file ``local`` to the object ``dest`` (one object, seen whole or not at all: S3's
    multipart upload is visible only once completed). ``exclusive``: only if nothing is at ``dest``
    (``If-None-Match: *``, as :func:`write_new`; a pack's unique name), else ``FileExistsError``."""
    if exclusive:
        dest.fs.put_file(str(local), dest.path, mode="create")
    else:
        dest.fs.put_file(str(local), dest.path)


def listing(folder: ObjectPath) -> dict[str, dict]:
    """Name -> the store's entry (``size``, ``ETag``, ``LastModified``...) of every object directly under
    ``folder``: one LIST request per 1,000 objects, in place of a HEAD per object."""
    try:
        entries = folder.fs.ls(folder.path, detail=True)
    except FileNotFoundError:
        return {}
    return {e["name"].rstrip("/").rsplit("/", 1)[-1]: e for e in entries if e.get("type") != "directory"}


def entry_time(entry: dict) -> float:
    """The last-write time (seconds since the epoch) of a :func:`listing` entry."""
    t = entry.get("LastModified") or entry.get("mtime") or entry.get("updated")
    return t.timestamp() if hasattr(t, "timestamp") else float(t or 0)


def abort_stale_uploads(root: ObjectPath, older_than_s: float, now: float | None = None) -> list[str]:
    """Abort the incomplete multipart uploads under the prefix ``root`` idle for more than ``older_than_s``:
    started and last given a part that long ago (a writer killed mid-upload leaves one: invisible to every
    reader, but its parts are stored and billed until aborted). A younger one, or one still receiving
    parts, may be a live writer's and is left alone. One LIST of the uploads per 1,000, and one of the
    parts of each upload started longer ago than that. Returns the keys of the aborted uploads. S3 only
    (GCS's resumable uploads expire by themselves after a week)."""
    if root.protocol != "s3":
        return []
    import time

    bucket, _, prefix = root.path.partition("/")
    prefix = prefix.rstrip("/") + "/" if prefix else ""
    now = time.time() if now is None else now
    aborted, marker = [], {}
    while True:
        out = root.fs.call_s3("list_multipart_uploads", Bucket=bucket, Prefix=prefix, **marker)
        for up in out.get("Uploads") or []:
            which = {"Bucket": bucket, "Key": up["Key"], "UploadId": up["UploadId"]}
            if now - entry_time({"LastModified": up["Initiated"]}) <= older_than_s:
                continue
            parts = root.fs.call_s3("list_parts", **which).get("Parts") or []  # its first 1,000 parts
            if parts and now - max(entry_time(p) for p in parts) <= older_than_s:
                continue  # a part came lately: a live writer
            root.fs.call_s3("abort_multipart_upload", **which)
            aborted.append(up["Key"])
        if not out.get("IsTruncated"):
            return aborted
        marker = {"KeyMarker": out["NextKeyMarker"], "UploadIdMarker": out["NextUploadIdMarker"]}


def staging(root, stage: str) -> Path:
    """This machine's folder for the packs of ``stage`` on their way to the bucket output ``root`` (a
    domain root): ``$TMPDIR/volsurf-staging/<hash of root>/<stage>``, one per output and stage, so the
    temporaries a killed writer left there are swept by the next writer on this machine."""
    tag = hashlib.sha256(str(root).encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / STAGING_DIR / tag / stage


def probe(root) -> None:
    """Prove the prefix ``root`` writable, readable and clean-able from this process: one probe object
    (a unique name) written, read back and deleted with this process's credentials and endpoint.

    Raises
    ------
    Exception
      Whatever the store raised (a missing credential is botocore's own error, not an ``OSError``), or
      ``OSError`` when the object read back is not what was written.
    """
    name = root / f".probe-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    token = uuid.uuid4().hex.encode()
    name.write_bytes(token)
    try:
        if name.read_bytes() != token:
            raise OSError(f"{name}: the probe object read back differs from what was written")
    finally:
        name.unlink(missing_ok=True)


def open_pack(path: ObjectPath, entry: dict | None = None):
    """A seekable reader of the pack ``path`` on a bucket, fetched in :data:`READ_BLOCK` ranges: zipfile
    reads the end record and the central directory, then only the member asked for. s3fs pins every
    range to the ETag it opened (``If-Match``): a pack replaced meanwhile fails to read, never mixes.

    ``entry``: the pack's :func:`listing` entry, which stands for the HEAD s3fs makes on opening (size
    and ETag; the ranges pinned to that ETag all the same). The last :data:`PACK_TAIL` bytes are read
    at once, in one ranged GET: the end record, the central directory and the last member (``.key``)
    of a pack lie there, so opening a pack and reading its key and index is one request."""
    if entry is not None and path.protocol == "s3" and entry.get("ETag"):
        fh = path.fs.open(path.path, "rb", block_size=READ_BLOCK, cache_type="readahead", size=int(entry["size"]))
        fh.details = {**entry, "name": path.path}
        fh.read_kw = {**getattr(fh, "_request_payer_kw", {}), "IfMatch": entry["ETag"]}
    else:
        fh = path.fs.open(path.path, "rb", block_size=READ_BLOCK, cache_type="readahead")
    if fh.size:
        fh.seek(max(0, fh.size - PACK_TAIL))
        fh.read(PACK_TAIL)  # the readahead cache keeps this range: zipfile's reads there cost nothing
        fh.seek(0)
    return fh
