"""Compaction with bounded memory (:mod:`manifests.compaction`): what it reads of a manifest folder, how
much of it it holds at once, and that it folds to exactly the table a whole-table read and selection gives
(the rows, columns and row order), on random folders with duplicates, ties, superseded keys and live runs,
on local disk and on a bucket."""

from __future__ import annotations

import datetime as dt
import random

import pyarrow as pa
from helpers import spy_part_reads

from manifests import compaction
from manifests import io as mio

SCHEMA = pa.schema(
    [
        ("asset_id", pa.string()),
        ("key", pa.string()),
        ("run_id", pa.string()),
        ("finished_at", pa.timestamp("us", tz="UTC")),
        ("view", pa.int32()),
        ("value", pa.float64()),
        ("artifacts", pa.list_(pa.string())),
    ]
)
NATURAL = ("view",)
#: Random folders the property check folds, each way.
TRIALS = 16
T0 = dt.datetime(2026, 12, 1, tzinfo=dt.UTC)


def _random_folder(rng: random.Random, folder) -> dict[str, str]:
    """Write 1-4 random parts (some without the ``value`` column: conformed to nulls) to ``folder``; returns
    the current key of some assets (the others have none: their rows all go)."""
    assets = [f"a{i}" for i in range(rng.randint(1, 6))]
    for p in range(rng.randint(1, 4)):
        rows = []
        for _ in range(rng.randint(0, 12)):
            a = rng.choice(assets)
            rows.append(
                {
                    "asset_id": a,
                    "key": f"{a}-k{rng.randint(0, 2)}",
                    "run_id": f"run{rng.randint(0, 2)}",
                    "finished_at": T0 + dt.timedelta(seconds=rng.randint(0, 3)),  # ties, across and within parts
                    "view": rng.randint(0, 2),
                    "value": rng.random(),
                    "artifacts": [f"artifacts/x/{a}/{rng.randint(0, 99)}.png"],
                }
            )
        t = pa.Table.from_pylist(rows, schema=SCHEMA)
        if rng.random() < 0.3:
            t = t.drop_columns(["value"])
        mio.write_part(folder, t, f"{p:03d}")
    return {a: f"{a}-k{rng.randint(0, 2)}" for a in assets if rng.random() < 0.8}


def _whole_table_fold(folder, select):
    """What compaction wrote before it streamed: every part read whole, conformed, concatenated, selected."""
    tables = [mio.conform(mio.read_part(p), SCHEMA) for p in mio.part_paths(folder)]
    merged = pa.concat_tables(
        [t.append_column("_part", pa.array([i] * t.num_rows, pa.int32())) for i, t in enumerate(tables)]
    )
    return select(merged, len(tables)).drop_columns(["_part"])


def _check_random_folders(monkeypatch, make_folder, trials: int) -> None:

    rng = random.Random(26)
    for trial in range(trials):
        windowed = trial % 2 == 1  # every other folder through the spill files, windows of 3 rows
        monkeypatch.setattr(compaction, "SPILL_ROWS", 3 if windowed else compaction.SPILL_ROWS)
        monkeypatch.setattr(mio, "SCAN_BATCH", rng.choice([1, 2, 5, 4096]))
        for table in (False, True):
            folder = make_folder(f"{trial}-{table}")
            keys = _random_folder(rng, folder)
            keep = {f"run{rng.randint(0, 2)}"} if rng.random() < 0.4 else set()
            if table:
                expected = _whole_table_fold(
                    folder, lambda m, n, keys=keys, keep=keep: mio.current_table(m, keys, NATURAL, keep)
                )
                folded = compaction.compact_table(folder, SCHEMA, keys, "zz", NATURAL, keep)
            else:
                expected = _whole_table_fold(folder, lambda m, n: mio.latest_per_asset(m))
                folded = compaction.compact(folder, SCHEMA, "zz")
            parts = mio.part_paths(folder)
            if not folded:  # one part: left as it is (a table's: when every row of it stays)
                assert len(parts) == 1 and (not table or mio.read_part(parts[0]).num_rows == expected.num_rows)
                continue
            assert [p.name for p in parts] == ["part-zz.parquet"]
            got = mio.read_part(parts[0])
            assert got.schema == SCHEMA
            assert got.to_pylist() == expected.to_pylist(), f"trial {trial}, table={table}"


def test_compaction_folds_what_a_whole_table_read_folds(tmp_path, monkeypatch):
    """On random folders (duplicates, ties on ``finished_at`` across and within parts, superseded keys,
    assets with no current key, live runs kept, parts missing a column), both folds give the same rows,
    columns and row order as selecting from the whole table, with the output in one window or in many."""
    _check_random_folders(monkeypatch, lambda name: tmp_path / name, TRIALS)


def test_compaction_folds_on_a_bucket_as_on_disk(bucket, monkeypatch):
    """The same on a bucket: the new part is uploaded whole (exclusively), then the old parts go."""
    from manifests import remote

    _check_random_folders(monkeypatch, lambda name: remote.as_root(bucket) / "m" / name, 2)


def test_compaction_reads_selection_columns_then_a_batch_at_a_time(tmp_path, monkeypatch):
    """Compaction reads every row in the selection columns only, then each part a batch at a time, and holds
    at most one window of the output: never a part or the table whole (at 100k assets the views table's
    4M rows passed 8 GB that way)."""
    rng = random.Random(7)
    for p in range(5):
        rows = [
            {
                "asset_id": f"a{rng.randint(0, 9)}",
                "key": "k",
                "run_id": "r",
                "finished_at": T0 + dt.timedelta(seconds=p),
                "view": rng.randint(0, 3),
                "value": 1.0,
                "artifacts": ["x"],
            }
            for _ in range(10)
        ]
        mio.write_part(tmp_path / "m", pa.Table.from_pylist(rows, schema=SCHEMA), f"{p}")
        mio.write_part(tmp_path / "t", pa.Table.from_pylist(rows, schema=SCHEMA), f"{p}")
    keys = {f"a{i}": "k" for i in range(10)}
    expected_m = _whole_table_fold(tmp_path / "m", lambda m, n: mio.latest_per_asset(m))
    expected_t = _whole_table_fold(tmp_path / "t", lambda m, n: mio.current_table(m, keys, NATURAL))

    real_read_part = mio.read_part
    selection = {"asset_id", "key", "run_id", "finished_at", *NATURAL}  # what picks the rows that stay
    sizes = spy_part_reads(
        monkeypatch, "compaction", lambda columns: columns is not None and set(columns) <= selection, 3
    )

    monkeypatch.setattr(compaction, "SPILL_ROWS", 4)
    real_windows = compaction._windows
    windows: list[int] = []

    def spy_windows(*a):
        for w in real_windows(*a):
            windows.append(w.num_rows)
            yield w

    monkeypatch.setattr(compaction, "_windows", spy_windows)
    assert compaction.compact(tmp_path / "m", SCHEMA, "zz")
    assert compaction.compact_table(tmp_path / "t", SCHEMA, keys, "zz", NATURAL)
    assert sizes and max(sizes) <= 3
    assert windows and max(windows) <= 4 and sum(windows) == expected_m.num_rows + expected_t.num_rows
    monkeypatch.setattr(mio, "read_part", real_read_part)
    assert mio.read_stage(tmp_path / "m", SCHEMA).to_pylist() == expected_m.to_pylist()
    assert mio.read_part(mio.part_paths(tmp_path / "t")[0]).to_pylist() == expected_t.to_pylist()
    assert not [p.name for p in (tmp_path / "m").iterdir() if p.name.startswith(mio.TMP_PREFIX)]
