"""Manifests: documented columns, atomic parts, outside readers, compaction."""

from __future__ import annotations

import re
from pathlib import Path

import pyarrow as pa
import pytest

from manifests import compaction
from manifests import io as mio
from manifests.schemas import COMMON_NAMES
from pipeline.registry import STAGES

REPO = Path(__file__).resolve().parent.parent


def documented_columns() -> dict[str, set[str]]:
    """Column names in manifests/README.md, by section (`## stage`)."""
    text = (REPO / "manifests" / "README.md").read_text()
    out, section = {}, None
    for line in text.splitlines():
        m = re.match(r"^##+\s+`?([\w ]+?)`?\s*(\(|$)", line)
        if m:
            section = m.group(1).strip()
            out.setdefault(section, set())
        m = re.match(r"^\|\s*`(\w+)`\s*\|", line)
        if m and section:
            out[section].add(m.group(1))
    return out


def test_every_manifest_column_is_documented():
    docs = documented_columns()
    assert set(COMMON_NAMES) <= docs.get("Common columns", set())
    from manifests.schemas import TABLE_NAMES

    for st in STAGES:
        missing = {f.name for f in st.fields} - docs.get(st.name, set())
        assert not missing, f"manifests/README.md section '{st.name}' lacks {sorted(missing)}"
        for table, fields in st.tables.items():
            missing = ({f.name for f in fields} | set(TABLE_NAMES)) - docs.get(table, set())
            assert not missing, f"manifests/README.md section '{table}' lacks {sorted(missing)}"


def _table(ids, t0=0):
    import datetime as dt

    schema = STAGES[0].schema
    rows = [
        {
            "asset_id": a,
            "status": "ok",
            "key": f"k{a}{t0}",
            "stage_version": 1,
            "config_hash": "c",
            "seed": 1,
            "run_id": "r",
            "finished_at": dt.datetime(2026, 1, 1, 0, 0, t0, tzinfo=dt.UTC),
        }
        for a in ids
    ]
    return pa.Table.from_pylist(rows, schema=schema), schema


def test_compaction_keeps_latest_row_per_asset(tmp_path):
    t1, schema = _table(["a", "b"], 1)
    t2, _ = _table(["b", "c"], 2)
    mio.write_part(tmp_path, t1, "1")
    mio.write_part(tmp_path, t2, "2")
    assert mio.read_raw(tmp_path, schema).num_rows == 4
    logical = mio.read_stage(tmp_path, schema).to_pylist()
    assert [(r["asset_id"], r["key"]) for r in logical] == [("a", "ka1"), ("b", "kb2"), ("c", "kc2")]
    assert compaction.compact(tmp_path, schema, "3")
    assert len(mio.part_paths(tmp_path)) == 1
    assert mio.read_stage(tmp_path, schema).to_pylist() == logical


def test_compaction_skips_when_locked(tmp_path, monkeypatch):
    import json
    import os
    import socket
    import time

    t1, schema = _table(["a"], 1)
    mio.write_part(tmp_path, t1, "1")
    mio.write_part(tmp_path, t1, "2")
    monkeypatch.setattr(mio, "LOCK_WAIT_S", 0.5)  # a live holder: wait briefly, then skip
    (tmp_path / mio.LOCK_NAME).write_text(
        json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "time": time.time()})
    )
    assert not compaction.compact(tmp_path, schema, "3")
    # a lock left by a dead process is broken
    (tmp_path / mio.LOCK_NAME).write_text(
        json.dumps({"pid": 2**22 + 12345, "host": socket.gethostname(), "time": time.time()})
    )
    assert compaction.compact(tmp_path, schema, "3")


def test_orphans_of_dead_writers_are_swept(tmp_path):
    live = tmp_path / mio.tmp_name("x")
    live.mkdir()
    dead = tmp_path / live.name.replace(f"~{os_pid()}~", "~4194999~")
    dead.mkdir()
    removed = mio.sweep_orphans(tmp_path)
    assert removed == [dead] and live.exists()


def os_pid():
    import os

    return os.getpid()


@pytest.mark.parametrize("reader", ["pyarrow", "pandas", "polars", "duckdb"])
def test_outside_readers_read_the_manifest_by_glob(tmp_path, reader):
    from typer.testing import CliRunner

    from pipeline.cli import app

    res = CliRunner().invoke(
        app, ["ingest", "--domain", "primitives", "--out", str(tmp_path), "-q", "-w", "0", "--set", "ingest.count=3"]
    )
    assert res.exit_code == 0, res.output
    glob = str(tmp_path / "primitives" / "manifests" / "ingest" / "part-*.parquet")
    if reader == "pyarrow":
        import pyarrow.dataset as ds

        n = ds.dataset(str(tmp_path / "primitives" / "manifests" / "ingest"), format="parquet").count_rows()
    elif reader == "pandas":
        pd = pytest.importorskip("pandas")
        n = len(pd.read_parquet(str(tmp_path / "primitives" / "manifests" / "ingest")))
    elif reader == "polars":
        pl = pytest.importorskip("polars")
        n = pl.read_parquet(glob).height
    else:
        duckdb = pytest.importorskip("duckdb")
        n = duckdb.sql(f"select count(*) from read_parquet('{glob}')").fetchall()[0][0]
    assert n == 3
