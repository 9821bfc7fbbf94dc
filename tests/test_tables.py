"""Idempotent tables and concurrent runs on one output folder.

Every table compacts to one row per natural key (asset, or asset and view)
for the asset's current key, whatever reruns, ``--force``, a kill between the
table part and the main part, or concurrent writers did; ``validate`` names
the table of a duplicate. Runs use the probe stage (its ``probe_views`` table
stands in for ``views``) so they take a fraction of a second.
"""

from __future__ import annotations

import datetime as dt
import multiprocessing as mp
import shutil
import traceback

import pyarrow as pa
import pytest
from helpers import glob_rows, runner, stable

from manifests import compaction
from manifests import io as mio
from manifests.schemas import table_schema
from pipeline.report import validate

#: Pairs of concurrent shard runs the acceptance asks for.
SHARD_TRIALS = 20
TABLE = "probe_views"


def view_keys(rows):
    return sorted((r["asset_id"], r["view"]) for r in rows)


def check_one_row_per_natural_key(r, count, views=3):
    main = glob_rows(r.manifest_dir("probe"))
    assert len(main) == len({x["asset_id"] for x in main}) == count
    table = glob_rows(r.table_dir(TABLE))
    assert len(table) == len(set(view_keys(table))) == count * views
    keys = {x["asset_id"]: x["key"] for x in main}
    assert all(t["key"] == keys[t["asset_id"]] for t in table)
    assert validate(r) == []


def test_force_reruns_keep_one_row_per_view(probe_preset, tmp_path):
    preset = probe_preset(count=3)
    runner(preset, tmp_path / "out", workers=0).run(["ingest", "probe"])
    for _ in range(2):
        r = runner(preset, tmp_path / "out", workers=0, force=True)
        r.run(["probe"])
        assert r.results["probe"].counts["ok"] == 3
    check_one_row_per_natural_key(r, 3)
    assert len(r.table_rows("probe", TABLE)) == 9


def test_kill_between_table_part_and_main_part(probe_preset, tmp_path):
    """A --force rerun killed after its table part and before its main part leaves
    every view twice with the current key; readers see it once, the next run compacts."""
    preset = probe_preset(count=3)
    r = runner(preset, tmp_path / "out", workers=0)
    r.run(["ingest", "probe"])
    now = dt.datetime.now(dt.UTC)
    again = [{**row, "run_id": "killed", "finished_at": now} for row in r.table_rows("probe", TABLE)]
    schema = table_schema(r.by_name["probe"].tables[TABLE])
    mio.write_part(r.table_dir(TABLE), pa.Table.from_pylist(again, schema=schema), "killed-00001")
    assert len(glob_rows(r.table_dir(TABLE))) == 18
    assert len(r.table_rows("probe", TABLE)) == 9  # what a reader (export, features) sees
    problems = validate(r)
    assert problems and all(p.startswith(f"table {TABLE}: ") for p in problems), problems
    r2 = runner(preset, tmp_path / "out", workers=0)
    r2.run(["ingest", "probe"])
    assert sum(r2.results["probe"].counts.values()) == 0
    check_one_row_per_natural_key(r2, 3)


def test_stale_rows_after_a_config_change_are_dropped(probe_preset, tmp_path):
    preset = probe_preset(count=2)
    runner(preset, tmp_path / "out", workers=0).run(["ingest", "probe"])
    r = runner(preset, tmp_path / "out", ["probe.views=2"], workers=0)
    r.run(["probe"])
    check_one_row_per_natural_key(r, 2, views=2)


def test_planted_duplicates_fail_validate_naming_the_table(probe_preset, tmp_path):
    preset = probe_preset(count=2)
    r = runner(preset, tmp_path / "out", workers=0)
    r.run(["ingest", "probe"])
    assert validate(r) == []
    part = mio.part_paths(r.table_dir(TABLE))[0]
    shutil.copy(part, part.with_name("part-planted.parquet"))
    problems = validate(r)
    assert any(p.startswith(f"table {TABLE}: ") and "view 0 has 2 rows on disk" in p for p in problems), problems
    part.with_name("part-planted.parquet").unlink()
    main = mio.part_paths(r.manifest_dir("probe"))[0]
    shutil.copy(main, main.with_name("part-planted.parquet"))
    assert any(p.startswith("probe: asset ") and "2 rows on disk" in p for p in validate(r))


# ------------------------------------------------------------------ concurrency
def _run_child(preset, out, shard, conn):
    try:
        runner(preset, out, workers=0, shard=shard).run(["ingest", "probe"])
        conn.send(("ok", ""))
    except mio.RunConflict as exc:
        conn.send(("conflict", str(exc)))
    except BaseException:  # noqa: BLE001 - the child reports whatever it met to the test
        conn.send(("error", traceback.format_exc()))


def _together(preset, out, shards):
    """Run one child per shard at once; their (status, detail) in shard order."""
    ctx = mp.get_context("fork")
    pipes, procs = [], []
    for shard in shards:
        a, b = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_run_child, args=(preset, out, shard, b))
        pipes.append(a)
        procs.append(p)
    for p in procs:
        p.start()
    results = [a.recv() for a in pipes]
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    return results


@pytest.fixture
def single(probe_preset, tmp_path):
    preset = probe_preset(count=8, runner="flush_rows = 1\n")
    r = runner(preset, tmp_path / "single", workers=0)
    r.run(["ingest", "probe"])
    return preset, {
        name: stable(glob_rows(d))
        for name, d in (
            ("ingest", r.manifest_dir("ingest")),
            ("probe", r.manifest_dir("probe")),
            (TABLE, r.table_dir(TABLE)),
        )
    }


def _tables(r):
    return {
        name: stable(glob_rows(d))
        for name, d in (
            ("ingest", r.manifest_dir("ingest")),
            ("probe", r.manifest_dir("probe")),
            (TABLE, r.table_dir(TABLE)),
        )
    }


def _strip(rows_by_table):
    # the union of two shard runs differs from one run only in run ids and timings
    return {
        k: [{c: v for c, v in r.items() if c not in ("run_id",)} for r in rows] for k, rows in rows_by_table.items()
    }


@pytest.mark.long
def test_two_concurrent_shards_twenty_times(single, tmp_path):
    preset, expected = single
    for trial in range(SHARD_TRIALS):
        out = tmp_path / f"trial{trial}"
        results = _together(preset, out, [(0, 2), (1, 2)])
        assert [s for s, _ in results] == ["ok", "ok"], results
        r = runner(preset, out, workers=0)
        assert validate(r) == [], trial
        assert _strip(_tables(r)) == _strip(expected), trial
        assert not list(out.rglob(".tmp-*")) and not list((r.root / "locks").iterdir())


def test_two_unsharded_runs_at_once_one_refused_or_waits(single, tmp_path):
    preset, expected = single
    for trial in range(3):
        out = tmp_path / f"trial{trial}"
        results = _together(preset, out, [None, None])
        assert "ok" in [s for s, _ in results], results
        for status, detail in results:
            assert status in ("ok", "conflict"), detail
            if status == "conflict":
                assert "already working on the whole folder" in detail and "--shard" in detail
        r = runner(preset, out, workers=0)
        assert validate(r) == []
        assert _strip(_tables(r)) == _strip(expected)


def test_overlapping_shards_are_refused(probe_preset, tmp_path):
    preset = probe_preset(count=2)
    r = runner(preset, tmp_path / "out", workers=0, shard=(0, 2))
    held = mio.register_run(r.root, "20000101T000000Z-aaaaaa", (0, 3))  # a live run (this process) of another split
    try:
        with pytest.raises(mio.RunConflict, match="shard 0/3"):
            r.run(["ingest"])
        assert not (r.root / "manifests").exists()
    finally:
        mio.release_run(held)
    r.run(["ingest"])  # once it is gone, the run goes ahead


def _compact_loop(folder, schema, rounds):
    for i in range(rounds):
        rows = [{"asset_id": f"a{j}", "finished_at": i * 1.0} for j in range(4)]
        mio.write_part(folder, pa.Table.from_pylist(rows, schema=schema), f"w{i:05d}")
        compaction.compact(folder, schema, f"w{i:05d}c")


def test_readers_survive_parts_deleted_between_listing_and_reading(tmp_path):
    schema = pa.schema([pa.field("asset_id", pa.string()), pa.field("finished_at", pa.float64())])
    folder = tmp_path / "m"
    _compact_loop(folder, schema, 1)
    p = mp.get_context("fork").Process(target=_compact_loop, args=(folder, schema, 300))
    p.start()
    reads = 0
    while p.is_alive():
        t = mio.read_stage(folder, schema)
        assert t.num_rows == 4  # one row per asset, never an error or a gap
        reads += 1
    p.join()
    assert p.exitcode == 0 and reads > 10


def test_worker_log_folders_of_dead_runs_are_swept(probe_preset, tmp_path):
    import os
    import subprocess
    import tempfile
    from pathlib import Path

    from pipeline.executors import WORKER_DIR_PREFIX

    dead = subprocess.Popen(["true"])
    dead.wait()
    left = Path(tempfile.mkdtemp(prefix=f"{WORKER_DIR_PREFIX}{dead.pid}-"))
    runner(probe_preset(count=1), tmp_path / "out", workers=1).run(["ingest"])
    assert not left.exists()
    assert not list(Path(tempfile.gettempdir()).glob(f"{WORKER_DIR_PREFIX}{os.getpid()}-*"))


def test_cli_refuses_a_run_overlapping_a_live_one(probe_preset, tmp_path):
    from typer.testing import CliRunner

    from pipeline.cli import app

    out = tmp_path / "out"
    held = mio.register_run(out / "primitives", "20000101T000000Z-bbbbbb", None)
    try:
        res = CliRunner().invoke(
            app, ["ingest", "--domain", "primitives", "--out", str(out), "-q", "--set", "ingest.count=1"]
        )
    finally:
        mio.release_run(held)
    assert res.exit_code == 2 and "already working on the whole folder" in res.output, res.output


def test_render_force_keeps_one_views_row_per_view(tmp_path):
    """The real views table: re-rendering with --force, twice, then export."""
    from pipeline.config import load_domain
    from pipeline.export import export
    from pipeline.registry import STAGES
    from pipeline.runner import Runner, RunOptions

    sets = (
        "ingest.count=1",
        "render.views=2",
        "render.width=64",
        "render.height=48",
        "reconstruct.backend=depth",
        "reconstruct.n_min=10",
    )
    cfg = load_domain("primitives", STAGES, sets)
    names = [s.name for s in STAGES]
    first = Runner(cfg, tmp_path / "out", options=RunOptions(workers=0, quiet=True))
    first.run(names[: names.index("reconstruct") + 1])
    for _ in range(2):
        r = Runner(cfg, tmp_path / "out", options=RunOptions(workers=0, quiet=True, force=True))
        r.run(["render"])
        assert r.results["render"].counts["ok"] == 1
    views = glob_rows(r.table_dir("views"))
    assert sorted(v["view"] for v in views) == [0, 1]
    assert validate(r) == []
    table, _ = export(r, cfg.export)
    assert table.column("num_views").to_pylist() == [2]
    assert [v["view"] for v in table.column("views").to_pylist()[0]] == [0, 1]
