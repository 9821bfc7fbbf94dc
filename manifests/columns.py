"""Vectorized helpers over manifest columns (pyarrow), for readers that must not turn a table's rows into
Python: runs of equal keys in a sorted column."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc


def first_of_runs(columns: list) -> pa.Array:
    """Whether each row is the first of a run of rows equal in every one of ``columns`` (a null equals a
    null), as a boolean mask: the rows a Python comparison of the key tuples keeps, none turned into Python."""
    n = len(columns[0])
    if n <= 1:
        return pa.array([True] * n)
    differs = None
    for col in columns:
        col = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
        a, b = col.slice(1), col.slice(0, n - 1)
        d = pc.or_(pc.fill_null(pc.not_equal(a, b), False), pc.xor(pc.is_null(a), pc.is_null(b)))
        differs = d if differs is None else pc.or_(differs, d)
    return pa.concat_arrays([pa.array([True]), differs])


def runs(column) -> list[tuple[str, int, int]]:
    """(value, start, length) of each run of equal values of a string column sorted by it (an asset's rows
    of a table sorted by asset)."""
    col = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if len(col) == 0:
        return []
    enc = col.dictionary_encode()
    codes = enc.indices.to_numpy()
    starts = [0, *(np.flatnonzero(np.diff(codes)) + 1).tolist()]
    names = enc.dictionary.to_pylist()
    ends = [*starts[1:], len(codes)]
    return [(names[codes[a]], a, b - a) for a, b in zip(starts, ends, strict=True)]


class ByAsset:
    """The rows of a table sorted by ``asset_id`` (a current extra table), by asset, turned into Python
    only when asked for, one asset at a time."""

    def __init__(self, table: pa.Table | None):
        self.table = table
        found = [] if table is None else runs(table.column("asset_id"))
        self.span = {asset: (start, n) for asset, start, n in found}

    def count(self, asset_id: str) -> int:
        return self.span.get(asset_id, (0, 0))[1]

    def rows(self, asset_id: str) -> list[dict]:
        if asset_id not in self.span:
            return []
        start, n = self.span[asset_id]
        return self.table.slice(start, n).to_pylist()
