"""One file written whole: a fsynced temporary renamed into place on a local disk, one request on a bucket.

Temporaries carry their writer's host and process id (:func:`tmp_name`), so the next run sweeps what a
killed writer left (:func:`sweep_orphans`) and never a live one's work. On an object store
(:class:`manifests.remote.ObjectPath`) a ``PUT`` is atomic by itself: nothing is written under a
temporary name there, and nothing half-written is ever seen.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import uuid
from pathlib import Path

from manifests import remote

TMP_PREFIX = ".tmp-"


def tmp_name(name: str) -> str:
    """Hidden temporary name for ``name``, owned by this host and process.

    The owner is encoded so :func:`sweep_orphans` can tell a crashed
    writer's leftovers from a live writer's work in progress.
    """
    return f"{TMP_PREFIX}{socket.gethostname()}~{os.getpid()}~{uuid.uuid4().hex[:8]}~{name}"


def _owner_dead(name: str) -> bool:
    parts = name[len(TMP_PREFIX) :].split("~")
    if len(parts) < 4 or parts[0] != socket.gethostname():
        return False
    try:
        os.kill(int(parts[1]), 0)
    except ProcessLookupError:
        return True
    except (PermissionError, ValueError):
        return False
    return False


def sweep_orphans(folder: Path) -> list[Path]:
    """Delete temporaries in ``folder`` whose writing process has died.

    Returns the removed paths. Temporaries of live processes (another shard
    on this host) and of other hosts are left alone.
    """
    removed = []
    folder = remote.as_path(folder)
    if remote.is_remote(folder):  # nothing is written under a temporary name on a bucket
        return removed
    if not folder.is_dir():
        return removed
    for entry in folder.iterdir():
        if entry.name.startswith(TMP_PREFIX) and _owner_dead(entry.name):
            if entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)
            removed.append(entry)
    return removed


def fsync_dir(path: Path) -> None:
    """Flush a directory entry (a rename) to disk, where the OS allows it."""
    if remote.is_remote(path):  # a bucket has no folder entries
        return
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a fsynced temporary file and a rename (the one atomic write;
    :mod:`stages.artifacts` writes through it)."""
    path = remote.as_path(path)
    if remote.is_remote(path):  # one PUT: the old object or the new one, never a part of it
        path.write_bytes(data)
        return
    replace_with(path, data, fsync=True)
    fsync_dir(path.parent)


def replace_with(path: Path, data: bytes, fsync: bool) -> None:
    """Put ``data`` at the local ``path`` by a temporary file beside it and a rename (the file fsynced
    first when ``fsync``; a batch of writes fsyncs its files later, ``stages.artifacts.batch_sync``)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / tmp_name(path.name)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            if fsync:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")
