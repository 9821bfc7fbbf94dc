"""Packs on a bucket: unique names, one listing per stage, and the garbage compaction removes.

On a local disk an asset's pack is ``artifacts/<stage>/<asset_id>.zip``, replaced by a rename. A bucket
has no rename, and an object written again under a name a reader is reading changes under it; so on a
bucket every pack gets a name of its own, never written twice (an exclusive upload, ``If-None-Match: *``):

    artifacts/<stage>/<asset_id>~<key[:16]>~<run_id>.zip

The row that commits the pack names it: its ``asset_id``, ``key`` and ``run_id`` (one row per asset and
stage in a run; two runs never share a run id, and a ``--force`` rerun keeps the key but not the run).
Packs written before this naming (``<asset_id>.zip``) read as before: a row whose own name is not listed
falls back to it.

Readers find a pack through the rows they read:

* :func:`bind` (called by :class:`pipeline.dataset.Dataset` on the rows it reads) lists the stage's
  folder once, **after** reading the rows (a pack is uploaded before its row is written, and LIST is
  consistent: every pack a row read names is in the listing), and remembers which pack each asset's row
  names. A path ``artifacts/<stage>/<asset_id>/<name>`` then resolves to that pack (:func:`resolve`).
* A *pack-addressed* folder ``artifacts/<stage>/<asset_id>~<key16>~<run_id>/`` (what a stage's worker
  gets for its upstream artifacts, :func:`row_folder`) names its pack by itself, with no binding.
* The listing's entries (size, ETag, time) stand for the HEAD a pack's open would make (:func:`entry`).

A pack no current row names (superseded by a rerun, or a killed writer's, uploaded before its row) is
garbage: :func:`collect` deletes it once it is older than ``LOCK_STALE_S`` **and** the asset's current
row was written more than ``LOCK_STALE_S`` ago, so a live writer's pack (no row yet) is kept, and a
reader that listed before a rerun keeps reading the old pack for that long after the rerun committed.
"""

from __future__ import annotations

import os
import threading
import time
from typing import NamedTuple

from manifests import remote

#: File name suffix of a pack.
PACK_SUFFIX = ".zip"
#: The folder of a domain holding ``<stage>/<pack>`` (a pack's grandparent).
ARTIFACTS_DIR = "artifacts"
#: Separates an asset id, its key's first characters and the run id in a pack's name on a bucket.
SEP = "~"
#: Characters of the key in a pack's name (64 bits: what a reader needs to tell two keys apart by eye;
#: the name is unique by the run id).
KEY_CHARS = 16

_lock = threading.Lock()
#: Held while a stage folder is listed or its manifest read for bindings: the threads of one command
#: (validate's) make each of those requests once between them.
_filling = threading.RLock()


class Listed(NamedTuple):
    """What a stage folder's listing says of one object (a tuple: about 200 bytes a pack, against s3fs's
    1 kB entries)."""

    size: int
    etag: str
    time: float  # its last write, seconds since the epoch


_listed: dict[str, dict[str, Listed]] = {}  # stage folder URL -> name -> what the listing said
_bound: dict[str, dict[str, str]] = {}  # stage folder URL -> asset id -> its current row's pack-addressed folder name
_pid = os.getpid()


def _fresh() -> None:
    """Forget what a parent process listed (a forked worker lists for itself)."""
    global _pid
    if os.getpid() != _pid:
        _listed.clear()
        _bound.clear()
        _pid = os.getpid()


def unique_stem(asset_id: str, key: str, run_id: str) -> str:
    """The pack-addressed folder name of an asset's pack on a bucket (the pack is this plus ``.zip``)."""
    return f"{asset_id}{SEP}{key[:KEY_CHARS]}{SEP}{run_id}"


def unique_pack(stage_root, asset_id: str, key: str, run_id: str):
    """Where the run ``run_id`` uploads the pack of ``asset_id`` under ``key``: a name nothing else has."""
    return stage_root / (unique_stem(asset_id, key, run_id) + PACK_SUFFIX)


def listing(stage_root, fresh: bool = False) -> dict[str, Listed]:
    """Name -> :class:`Listed` of the objects in a stage's folder on a bucket: one LIST (1,000 names a
    request) per process, again when ``fresh``."""
    _fresh()
    url = str(stage_root)
    with _lock:
        got = None if fresh else _listed.get(url)
    if got is not None:
        return got
    with _filling:
        with _lock:
            got = None if fresh else _listed.get(url)
        if got is None:
            got = {
                n: Listed(int(e.get("size") or 0), str(e.get("ETag") or ""), remote.entry_time(e))
                for n, e in remote.listing(stage_root).items()
            }
            with _lock:
                _listed[url] = got
    return got


def forget(stage_root) -> None:
    """Drop the stage folder's listing (this process wrote there; the next look lists again)."""
    with _lock:
        _listed.pop(str(stage_root), None)


def entry(pack) -> dict | None:
    """The listing's word on ``pack`` when its folder was listed and holds it, as the store's entry
    (``size``, ``ETag``, ``LastModified``: what :func:`manifests.remote.open_pack` takes), else None."""
    _fresh()
    with _lock:
        folder = _listed.get(str(pack.parent))
    got = None if folder is None else folder.get(pack.name)
    return None if got is None else {"size": got.size, "ETag": got.etag, "LastModified": got.time}


def _in_stage(path) -> bool:
    """Whether ``path`` lies directly in a stage's folder ``artifacts/<stage>/`` (where packs are)."""
    return path.parent.parent.name == ARTIFACTS_DIR


def exists(pack) -> bool:
    """Whether the pack object is there: from the folder's listing when it holds it, else one HEAD (none
    for a name that is not in a stage's folder: no pack is anywhere else)."""
    if not _in_stage(pack):
        return False
    return entry(pack) is not None or pack.is_file()


def row_folder(stage_root, asset_id: str, key: str, run_id: str | None):
    """The folder whose pack holds a row's artifacts: the row's own pack-addressed folder when its pack is
    listed, else the folder of the name written before unique names (``<asset_id>``)."""
    if run_id:
        stem = unique_stem(asset_id, key, run_id)
        if stem + PACK_SUFFIX in listing(stage_root):
            return stage_root / stem
    return stage_root / asset_id


def listed_own(folder, asset_id: str, key: str, run_id: str | None = None) -> bool:
    """Whether the pack an asset folder resolves to (:func:`resolve`) is a uniquely named pack of this
    asset and ``key`` (and ``run_id``, when given) that its stage's listing holds. Such a pack was
    uploaded whole and exclusively, before the row naming it, and is never overwritten: its ``.key`` and
    members are that row's, so a done-check needs no read of it."""
    pack = resolve(folder)
    parts = pack.name[: -len(PACK_SUFFIX)].split(SEP)
    if len(parts) != 3 or parts[0] != asset_id or parts[1] != key[:KEY_CHARS]:
        return False
    return run_id in (None, parts[2]) and entry(pack) is not None


def bind(stage_root, rows) -> None:
    """Remember, for the paths ``<stage_root>/<asset_id>/...`` this process reads, the pack each row names.

    ``rows``: (asset_id, key, run_id) of the stage's current rows, just read. The folder is listed now,
    after the rows (so the listing holds every pack they name)."""
    names = listing(stage_root, fresh=True)
    bound = {}
    for asset_id, key, run_id in rows:
        if run_id and key:
            stem = unique_stem(asset_id, key, run_id)
            if stem + PACK_SUFFIX in names:
                bound[asset_id] = stem
    with _lock:
        _bound[str(stage_root)] = bound


def resolve(folder):
    """The pack of an asset folder on a bucket: by its own name when pack-addressed, else the pack the
    asset's bound row names (:func:`bind`; a process that read no rows of the stage, a trainer reading
    ``dataset.parquet``'s paths, reads the stage's manifest once for it: :func:`bind_from_manifest`),
    else ``<asset_id>.zip`` (the name before unique names)."""
    _fresh()
    if SEP not in folder.name and _in_stage(folder):
        with _lock:
            bound = _bound.get(str(folder.parent))
        if bound is None:
            with _filling:
                with _lock:
                    bound = _bound.get(str(folder.parent))
                if bound is None:
                    bound = bind_from_manifest(folder.parent)
        stem = bound.get(folder.name)
        if stem is not None:
            return folder.parent / (stem + PACK_SUFFIX)
    return folder.parent / (folder.name + PACK_SUFFIX)


def bind_from_manifest(stage_root) -> dict[str, str]:
    """:func:`bind` from the stage's manifest (``<domain>/manifests/<stage>``, three columns), for a process
    that reads paths without rows; returns the binding."""
    from manifests import io as mio

    try:
        table = mio.read_stage(stage_root.parent.parent / "manifests" / stage_root.name, None, ["key", "run_id"])
    except (OSError, ValueError, KeyError, mio.ManifestError):
        table = None
    if table is None or not {"key", "run_id"} <= set(table.column_names):
        rows = []
    else:
        rows = zip(*(table.column(c).to_pylist() for c in ("asset_id", "key", "run_id")), strict=True)
    bind(stage_root, rows)
    with _lock:
        return _bound[str(stage_root)]


def collect(stage_root, rows: dict[str, tuple], stale_s: float, now: float | None = None) -> list:
    """Delete the packs of a stage's folder on a bucket that no current row names and that have been
    garbage long enough (see the module): older than ``stale_s`` and, when the asset has a current row,
    that row written more than ``stale_s`` ago. ``rows``: asset id -> (key, run_id, the row's time in
    seconds since the epoch, or None) of every current row. Returns the deleted packs."""
    now = time.time() if now is None else now
    names = listing(stage_root, fresh=True)
    keep = {row_folder(stage_root, a, k, r).name + PACK_SUFFIX for a, (k, r, _) in rows.items()}
    gone = []
    for name, ent in sorted(names.items()):
        if not name.endswith(PACK_SUFFIX) or name in keep or now - ent.time <= stale_s:
            continue
        asset_id = name[: -len(PACK_SUFFIX)].split(SEP, 1)[0]
        row_time = rows.get(asset_id, (None, None, None))[2]
        if row_time is not None and now - row_time <= stale_s:
            continue  # superseded less than stale_s ago: a reader of the older rows may be reading it
        pack = stage_root / name
        pack.unlink(missing_ok=True)
        gone.append(pack)
    if gone:
        forget(stage_root)
    return gone
