"""Reading and writing stage manifests: Parquet parts written atomically.

A stage's manifest is the folder ``manifests/<stage>/`` holding files
``part-*.parquet``; together they are one Parquet dataset that pyarrow,
pandas, polars and DuckDB read with a glob. Parts are written to a hidden
temporary file in the same folder and renamed into place, so a reader never
sees a half-written part (names starting with ``.`` are skipped by pyarrow's
dataset discovery and by the ``part-*`` glob).

The logical manifest holds **one row per asset**: the most recently finished
one. Retries and re-runs append rows; compaction folds the parts back to
one row per asset under a lock, writing the merged part before deleting the
parts it replaces (:func:`manifests.compaction.compact`: a batch at a time,
never the whole table). A crash between those two steps leaves superseded rows on
disk, which :func:`read_stage` hides and the next compaction removes.

An extra table (``views``…) holds one row per natural key (asset and, say,
view) for the key of the asset's current row in its stage's manifest:
:func:`current_table` is what readers see and
:func:`manifests.compaction.compact_table` what is kept on disk, whatever reruns, ``--force``, kills between parts or
concurrent writers appended.

Concurrency: any number of processes may write parts to one folder at once
(parts have unique names and appear by rename); compactions of one folder
take turns under its lock (waiting up to ``LOCK_WAIT_S``); a reader that
finds a part gone between listing and reading (a compaction replaced it)
lists again. Runs on one domain folder register in ``locks/`` with
:func:`register_run`, which refuses a run whose assets overlap those of a
live run (shards of one ``--shard I/N`` split never overlap).
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from manifests import columns, remote
from manifests.atomic import (  # noqa: F401  (the atomic write lives there; its names are read from here too)
    TMP_PREFIX,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    fsync_dir,
    sweep_orphans,
    tmp_name,
)
from manifests.remote import as_path

PART_GLOB = "part-*.parquet"
LOCK_NAME = ".compact.lock"
#: A compaction lock older than this is taken to be left by a crash.
LOCK_STALE_S = 3600.0
#: How long a compaction waits for another process's compaction of the same folder (seconds).
LOCK_WAIT_S = 120.0
#: How often a waiting compaction looks at the lock again (seconds).
LOCK_POLL_S = 0.02
#: Listings a reader retries when a part vanishes between listing and reading.
READ_RETRIES = 20
RUN_LOCKS = "locks"


class ManifestError(Exception):
    """A manifest part cannot be read or does not match its schema."""


def part_paths(stage_dir: Path) -> list[Path]:
    """Committed part files of a manifest folder, in name order."""
    stage_dir = as_path(stage_dir)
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
    stage_dir = as_path(stage_dir)
    stage_dir.mkdir(parents=True, exist_ok=True)
    final = stage_dir / f"part-{tag}.parquet"
    if remote.is_remote(final):  # one exclusive PUT: seen whole or not at all, never over another part
        return _put_part(final, table)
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


def project(schema: pa.Schema | None, columns=None) -> pa.Schema | None:
    """``schema`` less the fields not in ``columns`` (all of them when ``columns`` is None)."""
    if schema is None or columns is None:
        return schema
    return pa.schema([f for f in schema if f.name in set(columns)])


def read_part(path: Path, columns=None, assets=None) -> pa.Table:
    """Read one part, turning any Parquet or I/O error into ManifestError. ``columns``: read only those
    of them the part has (the others are not decoded; :func:`conform` adds them as nulls). ``assets``
    (a pyarrow array of asset ids): only their rows, the part read :data:`SCAN_BATCH` rows at a time."""
    try:
        if columns is None and assets is None:
            return pq.read_table(remote.readable(path))
        with pq.ParquetFile(remote.readable(path)) as f:
            names = f.schema_arrow.names if columns is None else [c for c in columns if c in f.schema_arrow.names]
            if assets is None:
                return f.read(columns=names)
            cols = names if "asset_id" in names else [*names, "asset_id"]
            kept = [
                b.filter(pc.is_in(b.column("asset_id"), value_set=assets)).select(names)
                for b in f.iter_batches(batch_size=SCAN_BATCH, columns=cols)
            ]
            schema = f.schema_arrow
            return pa.Table.from_batches(kept, schema=pa.schema([schema.field(n) for n in names])).combine_chunks()
    except (OSError, pa.ArrowException) as exc:
        if columns is not None or assets is not None:
            read_part(path)  # the message a whole read gives (the same for every reader of a damaged part)
        raise ManifestError(f"{path}: unreadable manifest part ({exc})") from exc


#: Rows decoded at a time by :func:`read_part` with ``assets`` and by :mod:`manifests.scan`.
SCAN_BATCH = 4096


def read_raw(
    stage_dir: Path, schema: pa.Schema | None = None, columns=None, assets=None, paths_out: list | None = None
) -> pa.Table | None:
    """All rows of all parts, superseded ones included; None when empty. ``columns``: only those (and
    ``schema``'s fields of them), the others never read; ``assets``: only those assets' rows
    (:func:`read_part`). ``paths_out``: given the parts read (``_part`` indexes it) and a ``_row`` column
    (the row's number in its part), for a reader that reads more columns of the chosen rows part by part.

    A part deleted between listing and reading (another process's compaction
    committed its merged part first, then removed the ones it read) makes
    the read start over from a fresh listing, up to ``READ_RETRIES`` times.
    """
    for attempt in range(READ_RETRIES):
        paths = part_paths(stage_dir)
        tables = []
        try:
            for i, path in enumerate(paths):
                t = read_part(path, columns, assets)
                t = conform(t, project(schema, columns)) if schema is not None else t
                t = t.append_column("_part", pa.array([i] * t.num_rows, pa.int32()))
                if paths_out is not None:
                    t = t.append_column("_row", pa.array(range(t.num_rows), pa.int32()))
                tables.append(t)
        except ManifestError:
            if attempt + 1 < READ_RETRIES and any(not p.exists() for p in paths):
                time.sleep(LOCK_POLL_S * attempt)
                continue
            raise
        if not tables:
            return None
        if paths_out is not None:
            paths_out[:] = paths
        return pa.concat_tables(tables, promote_options="permissive")
    return None  # not reached: the last attempt returns or raises


def latest_per_key(table: pa.Table, key: tuple = ("asset_id",)) -> pa.Table:
    """Keep the most recently finished row of every distinct value of the ``key`` columns.

    Ties on ``finished_at`` go to the later part, then the later row. The
    result is sorted by ``key``.
    """
    n = table.num_rows
    if n == 0:
        return table
    cols = {f"k{j}": table.column(c) for j, c in enumerate(key)}
    order = pc.sort_indices(
        pa.table(
            {
                **cols,
                "t": table.column("finished_at"),
                "p": table.column("_part") if "_part" in table.column_names else pa.array([0] * n),
                "i": pa.array(range(n)),
            }
        ),
        sort_keys=[*((k, "ascending") for k in cols), ("t", "descending"), ("p", "descending"), ("i", "descending")],
    )
    # the key columns in that order pick the rows; the table is taken once, those rows only
    first = columns.first_of_runs([pc.take(table.column(c), order) for c in key])
    return table.take(pc.filter(order, first))


def latest_per_asset(table: pa.Table) -> pa.Table:
    """Keep the most recently finished row of every asset (see :func:`latest_per_key`)."""
    return latest_per_key(table, ("asset_id",))


def current_table(raw: pa.Table, keys: dict[str, str], natural_key: tuple = (), keep_runs=()) -> pa.Table:
    """The rows of an extra table that count: one per natural key, current key only.

    Parameters
    ----------
    raw : pyarrow.Table
      Rows as :func:`read_raw` returns them (``asset_id``, ``key``,
      ``run_id``, ``finished_at`` and the natural-key columns).
    keys : dict of str to str
      Asset id to the key of its current ok row in the stage's manifest.
    natural_key : tuple of str
      Columns that, with ``asset_id``, name one row (``("view",)``).
    keep_runs : collection of str
      Run ids whose rows are kept whatever their key (runs still writing:
      their main rows may not have landed yet).
    """
    ids = pa.array(list(keys), pa.string())
    wanted = pa.array(list(keys.values()), pa.string())
    current = pc.take(wanted, pc.index_in(raw.column("asset_id"), value_set=ids))  # null: no current row
    keep = pc.fill_null(pc.equal(current, raw.column("key")), False)
    if keep_runs:
        running = pc.is_in(raw.column("run_id"), value_set=pa.array(sorted(keep_runs), pa.string()))
        keep = pc.or_(keep, pc.fill_null(running, False))
    return latest_per_key(raw.filter(keep), ("asset_id", "key", *natural_key))


def read_stage(
    stage_dir: Path, schema: pa.Schema | None = None, columns=None, assets=None, paths_out: list | None = None
) -> pa.Table | None:
    """The logical manifest: one row per asset (its latest), sorted by id.

    Returns None when the stage has no parts yet. ``columns``: only those (``asset_id`` and
    ``finished_at``, which pick the latest row, are read too); ``assets``: only those assets' rows;
    ``paths_out``: :func:`read_raw`'s (the rows keep ``_part`` and ``_row``).
    """
    if columns is not None:
        columns = list(dict.fromkeys(["asset_id", "finished_at", *columns]))
    raw = read_raw(stage_dir, schema, columns, assets, paths_out)
    if raw is None:
        return None
    latest = latest_per_asset(raw)
    return latest if paths_out is not None else latest.drop_columns(["_part"])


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


def _take_lock(lock: Path, wait_s: float | None = None) -> bool:
    """Take the lock file ``lock``, waiting up to ``wait_s`` (default ``LOCK_WAIT_S``) for its holder."""
    deadline = time.monotonic() + (LOCK_WAIT_S if wait_s is None else wait_s)
    while True:
        info = {"pid": os.getpid(), "host": socket.gethostname(), "time": time.time()}
        try:
            remote.write_new(lock, json.dumps(info).encode())  # O_EXCL here, If-None-Match on a bucket
        except FileExistsError:
            if _lock_is_stale(lock):
                lock.unlink(missing_ok=True)
                continue
            if time.monotonic() >= deadline:
                return False
            time.sleep(LOCK_POLL_S)
            continue
        return True


#: The exclusive-create lock, for any writer that must be alone on one object (manifests.publish).
take_lock = _take_lock


# ------------------------------------------------------------------ run locks
def _run_lock_live(info: dict, path: Path) -> bool:
    """Whether the run a lock file describes is still running."""
    if info.get("host") == socket.gethostname():
        try:
            os.kill(int(info["pid"]), 0)
        except ProcessLookupError:
            return False
        except (PermissionError, KeyError, ValueError, TypeError):
            return True
        return True
    try:  # another host: alive while it keeps touching its lock
        return time.time() - path.stat().st_mtime < LOCK_STALE_S
    except OSError:
        return False


def shards_overlap(a, b) -> bool:
    """Whether two ``--shard`` splits (``None`` or ``(i, n)``) can hold a common asset."""
    if a is None or b is None:
        return True
    return tuple(a) == tuple(b) or a[1] != b[1]


class RunConflict(Exception):
    """Another live run is working on the same assets of a domain folder."""


def live_runs(root: Path, exclude: str | None = None) -> dict[str, dict]:
    """Run id to lock info of the runs registered in ``root/locks`` that are alive.

    Lock files of dead runs on this host are removed.
    """
    folder = as_path(root) / RUN_LOCKS
    out = {}
    if not folder.is_dir():
        return out
    for path in sorted(folder.glob("run-*.json")):
        try:
            info = json.loads(path.read_text())
        except (OSError, ValueError):
            continue  # half-written by a starting run, or just removed
        if info.get("run_id") == exclude:
            continue
        if _run_lock_live(info, path):
            out[info["run_id"]] = info
        elif info.get("host") == socket.gethostname():
            path.unlink(missing_ok=True)
    return out


def register_run(root: Path, run_id: str, shard) -> Path:
    """Register a run on a domain folder; refuse it when a live run overlaps it.

    Two runs overlap unless they are different shards of one ``I/N`` split.
    Of two overlapping runs the one that registered first (its lock's
    ``time``, then run id) goes on and the other gets :class:`RunConflict`;
    each checks after writing its own lock, so two runs started at once
    never both proceed.

    Returns
    -------
    path : Path
      The run's lock file; :func:`touch_run` keeps it fresh, :func:`release_run` removes it.
    """
    folder = as_path(root) / RUN_LOCKS
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"run-{run_id}.json"
    info = {
        "run_id": run_id,
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "time": time.time(),
        "shard": list(shard) if shard is not None else None,
    }
    atomic_write_json(path, info)
    me = (info["time"], run_id)
    for other, o in live_runs(root, exclude=run_id).items():
        if shards_overlap(shard, o.get("shard")) and (float(o.get("time", 0)), other) < me:
            path.unlink(missing_ok=True)
            where = "the whole folder" if o.get("shard") is None else f"shard {o['shard'][0]}/{o['shard'][1]}"
            raise RunConflict(
                f"run {other} (pid {o.get('pid')} on {o.get('host')}) is already working on {where} of {root}; "
                "wait for it to finish, or split the work with disjoint --shard I/N of one N"
            )
    return path


def touch_run(path: Path | None) -> None:
    """Mark a registered run alive (its lock's mtime), for readers on other hosts."""
    if path is not None:
        try:
            remote.touch(path)  # its mtime; on a bucket, the lock written again
        except OSError:
            pass


def release_run(path: Path | None) -> None:
    if path is not None:
        as_path(path).unlink(missing_ok=True)


def _put_part(final, table: pa.Table):
    """Write ``table`` as the object ``final`` with one exclusive PUT (a bucket's part commit)."""
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    remote.write_new(final, sink.getvalue().to_pybytes())
    return final
