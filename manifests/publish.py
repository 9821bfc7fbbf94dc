"""A finished local folder published on object storage as one unit: what renaming a folder into place is
on a local disk (``export/hf``, ``export/webdataset`` and ``card`` with ``--out s3://…``; docs/storage.md,
"Object storage").

::

    <dest>/CURRENT                  the commit, written last: {"version", "previous", "files": {name: bytes}}
    <dest>/v-<time>-<random>/...    one version: the folder's files, one object each
    <dest>/.publish.lock            held while a version is uploaded, committed and the old ones removed

:func:`publish`, under the lock (an exclusive create, taken over from a dead or stale holder as the
compaction lock is): every file goes under a new version prefix that no reader knows yet, then one PUT of
``CURRENT`` names it (the commit), then every version but this one and the one before it is deleted.
So a reader that goes through :func:`current` reads one whole version, never a mix or a part; a reader
that read ``CURRENT`` before a publish keeps its version until the publish after that one; a killed
publisher leaves a version no ``CURRENT`` names, which the next publish deletes.

The local folder is built in this machine's temp folder (:func:`staging`) under a temporary name
(:func:`manifests.atomic.tmp_name`): a killed builder's folder is swept by the next build of the same
output (:func:`manifests.atomic.sweep_orphans`), as the runner's pack staging is.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import uuid
from pathlib import Path

from manifests import atomic, remote
from manifests import io as mio

#: The commit object of a published folder: the version readers read.
POINTER = "CURRENT"
#: How a version's prefix starts (then its UTC time and a random tag: unique, in time order).
VERSION_PREFIX = "v-"
#: The lock one publisher of a destination holds at a time.
LOCK = ".publish.lock"


class PublishError(RuntimeError):
    """A folder could not be published: another live publisher held the destination too long."""


def staging(root, what: str) -> Path:
    """This machine's scratch folder for the folders built for ``root`` (an output on a bucket) before they
    are published: ``$TMPDIR/volsurf-staging/<hash of root>/<what>`` (:func:`manifests.remote.staging`, where
    the packs bound for the bucket are staged too), its killed builders' leftovers swept."""
    folder = remote.staging(root, what)
    folder.mkdir(parents=True, exist_ok=True)
    atomic.sweep_orphans(folder)
    return folder


def new_version() -> str:
    """A version name no other publisher takes: ``v-<UTC time>-<random>``, sorting in time order."""
    return f"{VERSION_PREFIX}{dt.datetime.now(dt.UTC):%Y%m%dT%H%M%S%fZ}-{uuid.uuid4().hex[:8]}"


def pointer(dest) -> dict | None:
    """What ``dest/CURRENT`` holds, or None where nothing was published."""
    try:
        return json.loads((remote.as_path(dest) / POINTER).read_bytes())
    except FileNotFoundError:
        return None


def current(dest):
    """The prefix of the version ``dest/CURRENT`` names (an :class:`~manifests.remote.ObjectPath`), or None."""
    info = pointer(dest)
    return None if info is None else remote.as_path(dest) / info["version"]


def _files(folder: Path) -> dict[str, int]:
    out = {}
    for dirpath, _, filenames in os.walk(folder):
        for f in filenames:
            p = Path(dirpath) / f
            out[p.relative_to(folder).as_posix()] = p.stat().st_size
    return dict(sorted(out.items()))


def download(dest, local: Path) -> bool:
    """Copy the current version under ``dest`` into the local folder ``local``; False where there is none."""
    info = pointer(dest)
    if info is None:
        return False
    src = remote.as_path(dest) / info["version"]
    for rel in info["files"]:
        target = local / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        src.fs.get_file((src / rel).path, str(target))
    return True


def publish(local: Path, dest, version: str | None = None) -> remote.ObjectPath:
    """Publish the finished local folder ``local`` at ``dest`` (a prefix on a bucket); returns the version's
    prefix. ``version`` is :func:`new_version` unless given (a caller that writes the final location into
    the folder's own files picks it first).

    Raises
    ------
    PublishError
      Another live publisher held ``dest`` for longer than ``manifests.io.LOCK_WAIT_S``.
    """
    dest = remote.as_path(dest)
    version = version or new_version()
    lock = dest / LOCK
    if not mio.take_lock(lock):
        raise PublishError(
            f"{dest}: another process has been publishing there for over {mio.LOCK_WAIT_S:.0f} s "
            f"(its lock {lock}); run again when it is done"
        )
    try:
        files = _files(local)
        target = dest / version
        for rel in files:  # a prefix no reader knows of yet: nothing read is ever written
            remote.upload(local / rel, target / rel)
        old = pointer(dest)
        info = {"version": version, "previous": old["version"] if old else None, "files": files}
        (dest / POINTER).write_bytes(json.dumps(info, indent=1).encode())  # the commit: one PUT
        keep = {version, info["previous"]}
        for p in dest.iterdir():  # a killed publisher's version, and the ones before the previous
            if p.name.startswith(VERSION_PREFIX) and p.name not in keep:
                p.fs.rm(p.path, recursive=True)
    finally:
        lock.unlink(missing_ok=True)
    return target
