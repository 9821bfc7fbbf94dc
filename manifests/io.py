"""Reading and writing stage manifests: Parquet parts written atomically.

A stage's manifest is the folder ``manifests/<stage>/`` holding files
``part-*.parquet``; together they are one Parquet dataset that pyarrow,
pandas, polars and DuckDB read with a glob. Parts are written to a hidden
temporary file in the same folder and renamed into place, so a reader never
sees a half-written part (names starting with ``.`` are skipped by pyarrow's
dataset discovery and by the ``part-*`` glob).

The logical manifest holds **one row per asset**: the most recently finished
one. Retries and re-runs append rows; :func:`compact` folds the parts back to
one row per asset under a lock, writing the merged part before deleting the
parts it replaces. A crash between those two steps leaves superseded rows on
disk, which :func:`read_stage` hides and the next compaction removes.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import time
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

PART_GLOB = "part-*.parquet"
TMP_PREFIX = ".tmp-"
LOCK_NAME = ".compact.lock"
#: A compaction lock older than this is taken to be left by a crash.
LOCK_STALE_S = 3600.0


class ManifestError(Exception):
    """A manifest part cannot be read or does not match its schema."""


def tmp_name(name: str) -> str:
    """Hidden temporary name for ``name``, owned by this host and process.

    The owner is encoded so :func:`sweep_orphans` can tell a crashed
    writer's leftovers from a live writer's work in progress.
    """
    return f"{TMP_PREFIX}{socket.gethostname()}~{os.getpid()}~{uuid.uuid4().hex[:8]}~{name}"


def _owner_dead(name: str) -> bool:
    parts = name[len(TMP_PREFIX):].split("~")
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
    folder = Path(folder)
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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / tmp_name(path.name)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def part_paths(stage_dir: Path) -> list[Path]:
    """Committed part files of a manifest folder, in name order."""
    stage_dir = Path(stage_dir)
    if not stage_dir.is_dir():
        return []
    return sorted(stage_dir.glob(PART_GLOB))


def write_part(stage_dir: Path, table: pa.Table, tag: str) -> Path:
    """Write ``table`` as a new part of the manifest in ``stage_dir``.

    Parameters
    ----------
    stage_dir : Path
      The manifest folder ``manifests/<stage>``.
    table : pyarrow.Table
      Rows to add.
    tag : str
      Unique within the folder's lifetime (run id and a sequence number).

    Returns
    -------
    path : Path
      The committed part.
    """
    stage_dir = Path(stage_dir)
    stage_dir.mkdir(parents=True, exist_ok=True)
    final = stage_dir / f"part-{tag}.parquet"
    tmp = stage_dir / tmp_name(final.name)
    pq.write_table(table, tmp)
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, final)
    fsync_dir(stage_dir)
    return final


def conform(table: pa.Table, schema: pa.Schema) -> pa.Table:
    """Cast ``table`` to ``schema``: missing columns become nulls, extras go."""
    cols = []
    for field in schema:
        if field.name in table.column_names:
            cols.append(table.column(field.name).cast(field.type))
        else:
            cols.append(pa.nulls(table.num_rows, field.type))
    return pa.Table.from_arrays(cols, schema=schema)


def read_part(path: Path) -> pa.Table:
    """Read one part, turning any Parquet or I/O error into ManifestError."""
    try:
        return pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise ManifestError(f"{path}: unreadable manifest part ({exc})") from exc


def read_raw(stage_dir: Path, schema: pa.Schema | None = None) -> pa.Table | None:
    """All rows of all parts, superseded ones included; None when empty."""
    tables = []
    for i, path in enumerate(part_paths(stage_dir)):
        t = read_part(path)
        t = conform(t, schema) if schema is not None else t
        tables.append(t.append_column("_part", pa.array([i] * t.num_rows, pa.int32())))
    if not tables:
        return None
    return pa.concat_tables(tables, promote_options="permissive")


def latest_per_asset(table: pa.Table) -> pa.Table:
    """Keep the most recently finished row of every asset.

    Ties on ``finished_at`` go to the later part, then the later row.
    """
    n = table.num_rows
    order = pc.sort_indices(
        pa.table(
            {
                "a": table.column("asset_id"),
                "t": table.column("finished_at"),
                "p": table.column("_part") if "_part" in table.column_names else pa.array([0] * n),
                "i": pa.array(range(n)),
            }
        ),
        sort_keys=[("a", "ascending"), ("t", "descending"), ("p", "descending"), ("i", "descending")],
    )
    table = table.take(order)
    ids = table.column("asset_id").to_pylist()
    keep = [i for i in range(len(ids)) if i == 0 or ids[i] != ids[i - 1]]
    return table.take(pa.array(keep, pa.int64()))


def read_stage(stage_dir: Path, schema: pa.Schema | None = None) -> pa.Table | None:
    """The logical manifest: one row per asset (its latest), sorted by id.

    Returns None when the stage has no parts yet.
    """
    raw = read_raw(stage_dir, schema)
    if raw is None:
        return None
    return latest_per_asset(raw).drop_columns(["_part"])


def _lock_is_stale(lock: Path) -> bool:
    try:
        info = json.loads(lock.read_text())
    except (OSError, ValueError):
        return True
    if time.time() - float(info.get("time", 0)) > LOCK_STALE_S:
        return True
    if info.get("host") == socket.gethostname():
        try:
            os.kill(int(info["pid"]), 0)
        except ProcessLookupError:
            return True
        except (PermissionError, KeyError, ValueError):
            return False
    return False


def _take_lock(lock: Path) -> bool:
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if _lock_is_stale(lock):
                lock.unlink(missing_ok=True)
                continue
            return False
        with os.fdopen(fd, "w") as fh:
            json.dump({"pid": os.getpid(), "host": socket.gethostname(), "time": time.time()}, fh)
        return True
    return False


def _rewrite(folder: Path, schema: pa.Schema, tag: str, select) -> bool:
    """Under the folder's lock, replace all parts by ``select(merged table)``.

    The new part is committed before any part it replaces is deleted, so a
    crash at any point leaves either the old parts or the new one (plus,
    at worst, superseded parts that readers hide and the next run removes).
    Returns False when the lock is held, there is nothing to read, or
    ``select`` returns None (nothing to change).
    """
    folder = Path(folder)
    if not part_paths(folder):
        return False
    lock = folder / LOCK_NAME
    if not _take_lock(lock):
        return False
    try:
        parts = part_paths(folder)
        tables = [conform(read_part(p), schema) for p in parts]
        merged = pa.concat_tables(
            [t.append_column("_part", pa.array([i] * t.num_rows, pa.int32())) for i, t in enumerate(tables)]
        )
        out = select(merged, len(parts))
        if out is None:
            return False
        new = write_part(folder, out.drop_columns(["_part"]), tag)
        for p in parts:
            if p != new:
                p.unlink(missing_ok=True)
        fsync_dir(folder)
        return True
    finally:
        lock.unlink(missing_ok=True)


def compact(stage_dir: Path, schema: pa.Schema, tag: str) -> bool:
    """Fold all parts into one holding the latest row per asset.

    Skipped (returns False) when another process holds the lock or there is
    nothing to fold.
    """
    if len(part_paths(stage_dir)) <= 1:
        return False
    return _rewrite(stage_dir, schema, tag, lambda merged, nparts: latest_per_asset(merged))


def compact_table(table_dir: Path, schema: pa.Schema, keys: dict[str, str], tag: str) -> bool:
    """Keep only the rows of an extra table whose (asset_id, key) is current.

    ``keys`` maps asset id to the key of its current ok row in the stage's
    main manifest; rows of other keys (superseded runs, a crash between the
    two writes) are dropped. Same crash safety and lock as :func:`compact`.
    """

    def select(merged, nparts):
        ids = merged.column("asset_id").to_pylist()
        ks = merged.column("key").to_pylist()
        keep = [i for i, (a, k) in enumerate(zip(ids, ks)) if keys.get(a) == k]
        if nparts == 1 and len(keep) == merged.num_rows:
            return None
        return merged.take(pa.array(keep, pa.int64()))

    return _rewrite(table_dir, schema, tag, select)
