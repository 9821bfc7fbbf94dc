"""Compaction with bounded memory: fold a manifest folder's parts into one without holding its table.

:func:`compact` and :func:`compact_table` (``Runner.commit``) go through :func:`rewrite`, under the
folder's lock, in three passes:

1. **Select.** Every part is read in the selection columns only (``asset_id``, ``finished_at`` and, for an
   extra table, ``key``, ``run_id`` and the natural key), each row tagged with its part and row number;
   the caller's ``select`` (:func:`manifests.io.latest_per_asset`, :func:`manifests.io.current_table`: the
   same rows and tie-breaks as a whole read) says which rows stay and in what order (sorted by key).
2. **Gather.** Each part that holds a surviving row is read again, every column, a batch of
   :data:`manifests.io.SCAN_BATCH` rows at a time; the surviving rows of a batch go to the window of the
   output they fall in (:data:`SPILL_ROWS` consecutive output rows), kept in memory when the output is one
   window, else held until a window's worth is read and then appended to their windows' spill files
   (Arrow IPC, compressed) in a scratch folder.
3. **Write.** The windows in order, each sorted by output position, are appended to the new part by an
   incremental Parquet writer: the rows, columns and row order a whole-table compaction writes.

Memory: the selection columns of every row, about two windows; never a whole table.

Publication is :func:`manifests.io.write_part`'s: locally the part is written under a temporary name
beside the others, fsynced and renamed into place; on a bucket it is written to a local temporary file
and uploaded exclusively (``If-None-Match: *``: seen whole or not at all, never over another part). The
parts it replaces are deleted only after that, so a crash leaves the old parts, or the new one with
superseded ones readers hide. A killed compaction's temporary part and spill folder carry a dead
process's :func:`manifests.atomic.tmp_name` and are swept by the next run (locally), or lie in the
machine's temp folder (a bucket).
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from manifests import io as mio
from manifests import remote, scan

#: Output rows per window (held in memory at once while the new part is written).
SPILL_ROWS = 65536
#: Spill files open at once at most: windows grow past :data:`SPILL_ROWS` rather than exceed this.
MAX_SPILLS = 256
#: Compression of the spill files.
SPILL_CODEC = "zstd"
RANK = "_rank"


#: The columns compaction reads of every row to choose the ones kept (:mod:`manifests.compaction`): of a
#: stage's manifest, and of an extra table (with its natural key's).
SELECT_MAIN = ("asset_id", "finished_at")
SELECT_TABLE = ("asset_id", "key", "run_id", "finished_at")


def compact(stage_dir: Path, schema: pa.Schema, tag: str) -> bool:
    """Fold all parts into one holding the latest row per asset.

    Skipped (returns False) when another live process holds the lock past
    ``manifests.io.LOCK_WAIT_S`` or there is nothing to fold.
    """
    if len(mio.part_paths(stage_dir)) <= 1:
        return False
    return rewrite(stage_dir, schema, tag, lambda sel, nparts: mio.latest_per_asset(sel), SELECT_MAIN)


def compact_table(table_dir: Path, schema: pa.Schema, keys, tag: str, natural_key: tuple = (), keep_runs=()) -> bool:
    """Fold an extra table to one row per natural key for each asset's current key.

    ``keys`` maps asset id to the key of its current ok row in the stage's
    main manifest, or is a function returning that map (called under the
    table's lock, so rows a concurrent writer committed before are seen).
    Rows of other keys (superseded runs, a crash between the two writes) are
    dropped unless their run is in ``keep_runs`` (live runs: their main rows
    may still be on the way); of several rows with one (asset, key, natural
    key), the latest stays. Same crash safety and lock as :func:`compact`.
    """

    def select(sel, nparts):
        current = keys() if callable(keys) else keys
        out = mio.current_table(sel, current, natural_key, keep_runs)
        if nparts == 1 and out.num_rows == sel.num_rows:
            return None
        return out

    picks = SELECT_TABLE if keep_runs else tuple(c for c in SELECT_TABLE if c != "run_id")  # run_id: for keep_runs only
    return rewrite(table_dir, schema, tag, select, [*picks, *natural_key])


def rewrite(folder, schema: pa.Schema, tag: str, select, columns) -> bool:
    """Under the folder's lock, replace all parts by the rows ``select`` keeps.

    ``select(selection, nparts)`` gets every row in ``columns`` (and ``_part``, ``_row``: where it is)
    and returns the rows to keep, in output order, with their ``_part`` and ``_row`` (or None: nothing to
    change). Returns False when the lock is held, there is nothing to read, or ``select`` returns None.
    """
    folder = remote.as_path(folder)
    if not mio.part_paths(folder):
        return False
    lock = folder / mio.LOCK_NAME
    if not mio._take_lock(lock):
        return False
    try:
        # under the lock no part is deleted by anyone else, so this listing holds
        parts = mio.part_paths(folder)
        if not parts:
            return False
        chosen = select(selection(parts, schema, columns), len(parts))
        if chosen is None:
            return False
        chosen = chosen.select(["_part", "_row"])  # where each kept row is: all the rest needs of pass 1
        new = write_chosen(folder, parts, schema, chosen, tag)
        for p in parts:
            if p != new:
                p.unlink(missing_ok=True)
        mio.fsync_dir(folder)
        return True
    finally:
        lock.unlink(missing_ok=True)


def selection(parts: list, schema: pa.Schema, columns) -> pa.Table:
    """Every row of ``parts`` in ``columns`` (conformed to ``schema``'s fields of them), with ``_part`` (its
    part's index) and ``_row`` (its row's number in the part): pass 1, no other column decoded."""
    sel = mio.project(schema, columns)
    tables = []
    for i, path in enumerate(parts):
        t = mio.conform(mio.read_part(path, list(columns)), sel)
        n = t.num_rows
        t = t.append_column("_part", pa.array(np.full(n, i, np.int32)))
        tables.append(t.append_column("_row", pa.array(np.arange(n, dtype=np.int32))))
    return pa.concat_tables(tables)


def write_chosen(folder, parts: list, schema: pa.Schema, chosen: pa.Table, tag: str):
    """Write the rows ``chosen`` names (``_part``, ``_row``, in output order) as the new part
    ``part-<tag>.parquet`` of ``folder``, a batch and a window at a time, published as
    :func:`manifests.io.write_part` publishes; returns its path."""
    final = folder / f"part-{tag}.parquet"
    bucket = remote.is_remote(final)
    scratch = Path(tempfile.mkdtemp(prefix="volsurf-compact-")) if bucket else folder / mio.tmp_name("compact")
    scratch.mkdir(parents=True, exist_ok=True)
    tmp = scratch / final.name if bucket else folder / mio.tmp_name(final.name)
    try:
        with pq.ParquetWriter(str(tmp), schema) as writer:
            for window in _windows(parts, schema, chosen, scratch):
                writer.write_table(window)
        if bucket:  # one exclusive upload: seen whole or not at all, never over another part
            remote.upload(tmp, final, exclusive=True)
            return final
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        mio.fsync_dir(folder)
        return final
    finally:
        if not bucket:
            tmp.unlink(missing_ok=True)  # gone by the rename, unless this raised first
        shutil.rmtree(scratch, ignore_errors=True)


def _windows(parts: list, schema: pa.Schema, chosen: pa.Table, scratch: Path, rows: int | None = None):
    """The chosen rows, every column, as tables of consecutive output rows in output order (pass 2 and 3):
    ``rows`` (default :data:`SPILL_ROWS`) a window, or more where that would take over :data:`MAX_SPILLS`."""
    n = chosen.num_rows
    if n == 0:
        return
    size = max(rows or SPILL_ROWS, math.ceil(n / MAX_SPILLS))
    count = math.ceil(n / size)
    held: list[tuple[np.ndarray, pa.Table]] = []
    spills: dict[int, pa.ipc.RecordBatchFileWriter] = {}
    with_rank = schema.append(pa.field(RANK, pa.int64()))
    options = pa.ipc.IpcWriteOptions(compression=SPILL_CODEC)

    def spill():  # the rows held so far (about a window's), each to its window's file: few, large batches
        ranks = np.concatenate([r for r, _ in held])
        rows = pa.concat_tables([t for _, t in held]).append_column(RANK, pa.array(ranks))
        held.clear()
        win = ranks // size
        order = np.argsort(win, kind="stable")
        win, rows = win[order], rows.take(pa.array(order))
        cuts = np.flatnonzero(np.diff(win)) + 1
        for lo, hi in zip([0, *cuts], [*cuts, len(win)], strict=True):
            w = int(win[lo])
            if w not in spills:
                spills[w] = pa.ipc.new_file(str(scratch / f"window-{w:06d}.arrow"), with_rank, options=options)
            spills[w].write_table(rows.slice(lo, hi - lo))

    try:
        kept = 0
        for ranks, rows in _gather(parts, schema, chosen):
            held.append((ranks, rows))
            kept += len(ranks)
            if count > 1 and kept >= size:
                spill()
                kept = 0
        if count > 1 and held:
            spill()
    finally:
        for s in spills.values():
            s.close()
    if count == 1:
        ranks = np.concatenate([r for r, _ in held])
        table = pa.concat_tables([t for _, t in held])
        held.clear()
        yield table.take(pa.array(np.argsort(ranks, kind="stable")))
        return
    for w in range(count):
        path = scratch / f"window-{w:06d}.arrow"
        with pa.memory_map(str(path)) as src:
            t = pa.ipc.open_file(src).read_all()
        t = t.take(pc.sort_indices(t.column(RANK))).drop_columns([RANK])
        path.unlink()
        yield t


def _gather(parts: list, schema: pa.Schema, chosen: pa.Table):
    """(output positions, rows in every column) of the chosen rows, a batch of a part at a time: only the
    parts that hold a chosen row are read, each once."""
    part_of = chosen.column("_part").to_numpy()
    row_of = chosen.column("_row").to_numpy()
    order = np.lexsort((row_of, part_of))
    part_of, row_of, rank_of = part_of[order], row_of[order], order.astype(np.int64)
    bounds = np.searchsorted(part_of, np.arange(len(parts) + 1))
    for i, path in enumerate(parts):
        rows, ranks = row_of[bounds[i] : bounds[i + 1]], rank_of[bounds[i] : bounds[i + 1]]
        if len(rows) == 0:
            continue
        off = 0
        for batch in scan.part_batches(path, schema.names):
            lo, hi = np.searchsorted(rows, [off, off + batch.num_rows])
            if hi > lo:
                picked = pa.Table.from_batches([batch]).take(pa.array(rows[lo:hi] - off))
                yield ranks[lo:hi], mio.conform(picked, schema)
            off += batch.num_rows
