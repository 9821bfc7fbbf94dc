"""A manifest's or extra table's current rows in asset order, in one pass over its parts, a run of assets at
a time: for readers that visit every asset in id order (``volsurf card``) and must neither hold the table
nor read it again for each run of assets.

The rows are chosen as :func:`manifests.io.read_stage` and :meth:`pipeline.dataset.Dataset.current_table`
choose them (:func:`manifests.io.latest_per_asset`, :func:`manifests.io.current_table`: the same rows, in
the same order, sorted by asset), from the selection columns of every row; then gathered in the columns
asked for, a batch of a part at a time, and handed out in windows of :data:`WINDOW_ROWS` consecutive rows by
:mod:`manifests.compaction`'s passes (no part is written). Memory: the selection columns, one batch, one
window.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from manifests import compaction
from manifests import io as mio

#: Rows of a table held at once by a reader (a window): it holds one of each table it reads side by side
#: (the card: every stage's manifest and the views), so fewer than compaction's.
WINDOW_ROWS = 8192


def _chosen(folder, schema: pa.Schema, select, columns) -> tuple[list, pa.Table] | None:
    """(parts, the rows ``select`` keeps of their selection): :func:`manifests.io.read_raw`'s retries when a
    part vanishes between listing and reading (a compaction replaced it)."""
    for attempt in range(mio.READ_RETRIES):
        parts = mio.part_paths(folder)
        if not parts:
            return None
        try:
            return parts, select(compaction.selection(parts, schema, columns), len(parts))
        except mio.ManifestError:
            if attempt + 1 < mio.READ_RETRIES and any(not p.exists() for p in parts):
                time.sleep(mio.LOCK_POLL_S * attempt)
                continue
            raise
    return None  # not reached: the last attempt returns or raises


def windows(folder, schema: pa.Schema, select, columns, read: pa.Schema):
    """The rows ``select`` keeps (see :func:`manifests.compaction.rewrite`) of the parts of ``folder``, in
    the fields of ``read``, as tables of consecutive rows in ``select``'s order; nothing when it has no part."""
    got = _chosen(folder, schema, select, columns)
    if got is None:
        return
    parts, chosen = got
    chosen = chosen.select(["_part", "_row"])
    scratch = Path(tempfile.mkdtemp(prefix="volsurf-stream-"))
    try:
        yield from compaction._windows(parts, read, chosen, scratch, WINDOW_ROWS)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def stage_rows(stage_dir, schema: pa.Schema, columns=None) -> AssetCursor:
    """The logical manifest (:func:`manifests.io.read_stage`: one row per asset, its latest) in ``columns``
    (all when None), by asset."""
    read = schema if columns is None else mio.project(schema, ["asset_id", "finished_at", *columns])
    return AssetCursor(
        windows(stage_dir, schema, lambda sel, n: mio.latest_per_asset(sel), compaction.SELECT_MAIN, read)
    )


def table_rows(table_dir, schema: pa.Schema, keys: dict, natural: tuple, columns=None) -> AssetCursor:
    """An extra table's current rows (:meth:`pipeline.dataset.Dataset.current_table` with ``keys``) in
    ``columns`` and ``asset_id`` (all when None), by asset."""
    sel = [c for c in compaction.SELECT_TABLE if c != "run_id"] + list(natural)  # run_id picks nothing here
    read = schema if columns is None else mio.project(schema, [*sel, *columns])
    out = None if columns is None else list(dict.fromkeys(["asset_id", *columns]))
    rows = windows(table_dir, schema, lambda s, n: mio.current_table(s, keys, natural), sel, read)
    return AssetCursor(rows, out)


class AssetCursor:
    """Rows sorted by ``asset_id``, read window by window and handed out for runs of assets asked for in
    ascending id order (:meth:`take`)."""

    def __init__(self, windows, columns=None):
        self._it = iter(windows)
        self._buf: pa.Table | None = None
        self._columns = columns
        self._schema: pa.Schema | None = None

    def take(self, assets: list[str]) -> pa.Table | None:
        """The rows of ``assets`` (ascending ids, after those of the call before), sorted as read; rows of
        assets before the last one asked for and not among ``assets`` are passed over. None when the
        table has no row at all."""
        pieces = []
        while assets:
            if self._buf is None or self._buf.num_rows == 0:
                nxt = next(self._it, None)
                if nxt is None:
                    break
                self._buf, self._schema = nxt, nxt.schema
                continue
            k = pc.sum(pc.less_equal(self._buf.column("asset_id"), assets[-1])).as_py() or 0
            pieces.append(self._buf.slice(0, k))
            self._buf = self._buf.slice(k)
            if self._buf.num_rows:
                break
        if self._schema is None:
            return None
        t = pa.concat_tables(pieces) if pieces else self._schema.empty_table()
        t = t.filter(pc.is_in(t.column("asset_id"), value_set=pa.array(assets, pa.string())))
        return t if self._columns is None else t.select(self._columns)
