"""The runner: identity, skipping, isolation, atomicity, resume after kill -9."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import glob_rows, runner, stable, write_key

from pipeline.report import validate

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def test_second_run_does_no_work(probe_preset, tmp_path):
    preset = probe_preset(count=5)
    r1 = runner(preset, tmp_path / "out", workers=0)
    r1.run(["ingest", "probe"])
    assert r1.results["ingest"].counts["ok"] == 5
    assert r1.results["probe"].counts["ok"] == 5
    r2 = runner(preset, tmp_path / "out", workers=0)
    r2.run(["ingest", "probe"])
    for stage in ("ingest", "probe"):
        assert sum(r2.results[stage].counts.values()) == 0
        assert r2.results[stage].skipped == 5
    # compaction leaves one row per asset on disk
    assert len(glob_rows(r2.manifest_dir("probe"))) == 5
    assert validate(r2) == []


def test_config_change_rekeys_that_stage_and_downstream_only(probe_preset, tmp_path):
    preset = probe_preset(count=4)
    out = tmp_path / "out"
    r1 = runner(preset, out, workers=0)
    r1.run(["ingest", "probe"])
    before = {s: {r["asset_id"]: r["key"] for r in glob_rows(r1.manifest_dir(s))} for s in ("ingest", "probe")}
    # a probe field: probe re-runs, ingest does not
    r2 = runner(preset, out, ["probe.factor=2.0"], workers=0)
    r2.run(["ingest", "probe"])
    assert sum(r2.results["ingest"].counts.values()) == 0
    assert r2.results["probe"].counts["ok"] == 4
    after = {s: {r["asset_id"]: r["key"] for r in glob_rows(r2.manifest_dir(s))} for s in ("ingest", "probe")}
    assert after["ingest"] == before["ingest"]
    assert all(after["probe"][a] != before["probe"][a] for a in before["probe"])
    # an ingest field re-keys ingest and, through the parent key, probe
    r3 = runner(preset, out, ["probe.factor=2.0", "ingest.max_faces=1000000"], workers=0)
    r3.run(["ingest", "probe"])
    assert r3.results["ingest"].counts["ok"] == 4
    assert r3.results["probe"].counts["ok"] == 4
    # a non-significant field changes nothing
    r4 = runner(preset, out, ["probe.factor=2.0", "ingest.max_faces=1000000", "probe.sleep_s=0.01"], workers=0)
    r4.run(["ingest", "probe"])
    assert sum(r4.results["probe"].counts.values()) == 0


def test_force_reruns_and_keeps_one_row(probe_preset, tmp_path):
    preset = probe_preset(count=3)
    r1 = runner(preset, tmp_path / "out", workers=0)
    r1.run(["ingest", "probe"])
    r2 = runner(preset, tmp_path / "out", workers=0, force=True)
    r2.run(["probe"])
    assert r2.results["probe"].counts["ok"] == 3
    rows = glob_rows(r2.manifest_dir("probe"))
    assert len(rows) == 3 and {r["run_id"] for r in rows} == {r2.run_id}


def test_seeds_are_per_asset_and_recorded(probe_preset, tmp_path):
    preset = probe_preset(count=4)
    a = runner(preset, tmp_path / "a", workers=0)
    a.run(["ingest", "probe"])
    b = runner(preset, tmp_path / "b", workers=2)
    b.run(["ingest", "probe"])
    ra, rb = stable(glob_rows(a.manifest_dir("probe"))), stable(glob_rows(b.manifest_dir("probe")))
    assert ra == rb  # same seeds and draws whatever the executor
    assert len({r["seed"] for r in ra}) == 4
    assert len({r["draw"] for r in ra}) == 4


def test_bad_assets_fail_in_isolation(probe_preset, tmp_path):
    # index 1 hangs, 2 allocates without bound, 3 aborts its process, 4 raises, 5 is rejected
    preset = probe_preset(
        count=8,
        probe="hang = [1]\nhog = [2]\ncrash = [3]\nraise_ = [4]\nreject = [5]\n",
    )
    # ingest first without the tight limits: on a loaded machine a worker's imports alone can take seconds
    runner(preset, tmp_path / "out", workers=2).run(["ingest"])
    r = runner(preset, tmp_path / "out", ["runner.timeout_s=3.0", "runner.memory_mb=600"], workers=2)
    t0 = time.monotonic()
    r.run(["ingest", "probe"])
    assert time.monotonic() - t0 < 60
    ingest = {row["asset_id"]: int(row["source_path"].split(":")[1]) for row in glob_rows(r.manifest_dir("ingest"))}
    rows = {ingest[row["asset_id"]]: row for row in glob_rows(r.manifest_dir("probe"))}
    assert len(rows) == 8
    assert (rows[1]["status"], rows[1]["reason"]) == ("failed", "timeout")
    assert (rows[2]["status"], rows[2]["reason"]) == ("failed", "out_of_memory")
    assert (rows[3]["status"], rows[3]["reason"]) == ("failed", "worker_crashed")
    assert "SIGABRT" in rows[3]["error"]
    assert (rows[4]["status"], rows[4]["reason"]) == ("failed", "exception")
    assert "ValueError: probe asked to raise" in rows[4]["error"]
    assert (rows[5]["status"], rows[5]["reason"]) == ("rejected", "probe_reject")
    for i in (0, 6, 7):
        assert rows[i]["status"] == "ok"
        assert rows[i]["peak_rss_mb"] > 0 and rows[i]["duration_s"] >= 0
    assert validate(r) == []
    # failed rows are retried on the next run; rejected ones are done
    r2 = runner(
        preset, tmp_path / "out", ["probe.hang=[]", "probe.hog=[]", "probe.crash=[]", "probe.raise_=[]"], workers=2
    )
    r2.run(["probe"])
    assert r2.results["probe"].counts["ok"] == 4
    assert r2.results["probe"].skipped == 4


def test_fail_fast_stops_and_keeps_finished_rows(probe_preset, tmp_path):
    from pipeline.runner import FailFast

    preset = probe_preset(count=6, probe="raise_ = [2]\n")
    r = runner(preset, tmp_path / "out", workers=0, fail_fast=True)
    with pytest.raises(FailFast, match="exception"):
        r.run(["ingest", "probe"])
    rows = glob_rows(r.manifest_dir("probe"))
    assert any(row["status"] == "failed" for row in rows)
    assert validate(r) == []


def test_shards_partition_the_assets(probe_preset, tmp_path):
    preset = probe_preset(count=10)
    ids = []
    for i in range(3):
        r = runner(preset, tmp_path / "out", workers=0, shard=(i, 3))
        r.run(["ingest"])
        ids += [row["asset_id"] for row in glob_rows(r.manifest_dir("ingest")) if row["run_id"] == r.run_id]
    assert len(ids) == len(set(ids)) == 10


def test_limit(probe_preset, tmp_path):
    r = runner(probe_preset(count=10), tmp_path / "out", workers=0, limit=3)
    r.run(["ingest", "probe"])
    assert r.results["ingest"].counts["ok"] == 3
    assert r.results["probe"].inputs == 3


def _parts(folder: Path) -> int:
    return len(list(folder.glob("part-*.parquet"))) if folder.is_dir() else 0


def test_kill_9_then_rerun_matches_uninterrupted_run(probe_preset, tmp_path):
    preset = probe_preset(count=12, runner="flush_rows = 1\n", probe="sleep_s = 0.3\n")
    script = HERE / "run_probe.py"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    clean = tmp_path / "clean"
    subprocess.run([sys.executable, str(script), str(preset), str(clean), "1"], check=True, env=env, timeout=300)

    crashed = tmp_path / "crashed"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(preset), str(crashed), "1"], env=env, start_new_session=True
    )
    probe_dir = crashed / "probe_domain" / "manifests" / "probe"
    deadline = time.monotonic() + 120
    while _parts(probe_dir) < 3 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "run finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    killed_rows = glob_rows(probe_dir)
    assert 3 <= len(killed_rows) < 12
    subprocess.run([sys.executable, str(script), str(preset), str(crashed), "1"], check=True, env=env, timeout=300)

    for stage in ("ingest", "probe"):
        a = glob_rows(clean / "probe_domain" / "manifests" / stage)
        b = glob_rows(crashed / "probe_domain" / "manifests" / stage)
        assert len(b) == len({r["asset_id"] for r in b}) == 12
        assert stable(a) == stable(b)
    leftovers = [p for p in crashed.rglob("*") if p.name.startswith(".tmp-")]
    assert leftovers == []
    assert validate(runner(preset, crashed)) == []


def test_interrupted_artifact_swap_is_not_done(probe_preset, tmp_path):
    """An artifact folder (or pack) whose .key belongs to another run is not trusted."""
    preset = probe_preset(count=2)
    r = runner(preset, tmp_path / "out", workers=0)
    r.run(["ingest", "probe"])
    row = glob_rows(r.manifest_dir("probe"))[0]
    write_key(r.asset_dir("probe", row["asset_id"]), "someotherkey")  # the folder's .key, or the pack's
    assert any("does not match" in p for p in validate(r))
    r2 = runner(preset, tmp_path / "out", workers=0)
    r2.run(["ingest", "probe"])
    assert r2.results["probe"].counts["ok"] == 1
    assert validate(r2) == []


def test_plan_submits_the_longest_upstream_assets_first(probe_preset, tmp_path):
    # a stage's last asset should not start late behind a queue of small ones: the plan orders
    # its tasks by the assets' seconds in the upstream stages, longest first (index-aligned)
    r = runner(probe_preset(count=5), tmp_path / "out", workers=0)
    r.run(["ingest"])
    items = r.inputs("probe")
    secs = [0.1, 3.0, 1.0, 2.0, 0.5]
    for item, s in zip(items, secs, strict=False):
        item.inp.rows["ingest"]["duration_s"] = s
    r.inputs = lambda stage: items
    plan = r.plan("probe")
    got = [i.inp.rows["ingest"]["duration_s"] for i in plan.todo]
    assert got == sorted(secs, reverse=True)
    assert [t.inp.asset_id for t in plan.tasks] == [i.asset_id for i in plan.todo]
    assert [t.task_id for t in plan.tasks] == list(range(5))


def test_workers_size_native_threads_to_their_cpu_share(monkeypatch):
    # N workers on N cores, each running libigl on every core, would fight over the CPUs; a
    # user's own setting wins
    from pipeline.executors import THREAD_VARS, share_threads

    for var in THREAD_VARS:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    share_threads(3)
    assert os.environ["IGL_NUM_THREADS"] == "3" and os.environ["OMP_NUM_THREADS"] == "7"


def test_a_crashed_writers_leftover_in_an_extra_table_is_swept(probe_preset, tmp_path):
    """A run killed while writing a part of a stage's extra table (``probe_views``) leaves a temporary that
    the next run of that stage removes, as it does in the stage's own manifest and artifact folders."""
    import socket

    from manifests import io as mio

    preset = probe_preset(count=2)
    r = runner(preset, tmp_path / "out", workers=0)
    r.run(["ingest", "probe"])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid that no longer runs
    views = r.table_dir("probe_views")
    leftover = views / f"{mio.TMP_PREFIX}{socket.gethostname()}~{dead.pid}~deadbeef~part-x.parquet"
    leftover.write_bytes(b"half a part")
    r2 = runner(preset, tmp_path / "out", workers=0, force=True)
    r2.run(["probe"])
    assert not leftover.exists()
    assert validate(r2) == []
