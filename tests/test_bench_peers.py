"""bench/peers.py: each peer runs in a child process with a bound on its CPU seconds (and a wall bound for a
child that does not run), timed in CPU and wall seconds with one OpenMP thread, a missing peer is named, a
peer's output is scored against the definition, and the rows come back in order on several jobs (issue 20,
item 6)."""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import peers

HERE = Path(__file__).stem
#: The bound used below (s), and the slack a loaded machine may add before the hang is noticed.
BOUND = 2.0
SLACK = 5.0


def _hang(v, f):
    time.sleep(600)


def _spin(v, f):
    while True:
        pass


def _busy(v, f, cpu: float = 0.3):
    c0 = time.process_time()
    while time.process_time() - c0 < cpu:
        pass
    return v, f


def _nap(v, f):
    time.sleep(0.5)
    return v, f


def _threads(v, f):
    raise ValueError(f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")


def _same(v, f):
    return v, f


def _crash(v, f):
    os.kill(os.getpid(), signal.SIGKILL)


def _raise(v, f):
    raise ValueError("cannot close this")


def _echo(v, f):
    return v + 1.0, f


def test_a_peer_that_hangs_or_crashes_costs_its_call_not_the_run():
    box = trimesh.creation.box()
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    run = peers.Bounded(timeout=BOUND, wall=BOUND)
    try:
        t0 = time.perf_counter()
        ok, why, t = run.call(f"{HERE}:_hang", v, f)  # asleep: no CPU, stopped by the wall bound
        assert not ok and why.startswith("timeout") and "wall" in why and BOUND <= t["seconds"] < BOUND + SLACK
        assert time.perf_counter() - t0 < BOUND + SLACK + peers.START_TIMEOUT
        ok, why, _ = run.call(f"{HERE}:_crash", v, f)
        assert not ok and why.startswith("crashed"), why
        ok, why, _ = run.call(f"{HERE}:_raise", v, f)
        assert not ok and "cannot close this" in why
        ok, (vv, ff), t = run.call(f"{HERE}:_echo", v, f)  # a fresh child serves the next call
        assert ok and np.array_equal(vv, v + 1.0) and np.array_equal(ff, f) and t["seconds"] < BOUND
    finally:
        run.close()


def test_the_bound_is_on_cpu_seconds_and_a_call_is_timed_in_both():
    """A spinning peer is stopped by the kernel at its CPU bound (the wall bound is far off); a peer that
    sleeps half a second costs wall seconds, not CPU seconds; one that spins 0.3 CPU s costs them."""
    box = trimesh.creation.box()
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    run = peers.Bounded(timeout=1.0, wall=120.0)
    try:
        ok, why, t = run.call(f"{HERE}:_spin", v, f)
        assert not ok and why == "timeout: over 1 CPU s" and t["cpu_seconds"] == 1.0, why
        ok, _, t = run.call(f"{HERE}:_nap", v, f)
        assert ok and t["seconds"] >= 0.5 and t["cpu_seconds"] < 0.2, t
        ok, _, t = run.call(f"{HERE}:_busy", v, f)
        assert ok and t["cpu_seconds"] >= 0.3, t
        ok, _, t = run.call(f"{HERE}:_busy", v, f)  # the bound is per call, not the child's total
        assert ok, t
    finally:
        run.close()


def test_the_child_runs_one_openmp_thread_and_the_parent_keeps_its_environment(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    run = peers.Bounded()
    try:
        ok, why, _ = run.call(f"{HERE}:_threads", np.zeros((3, 3)), np.array([[0, 1, 2]]))
    finally:
        run.close()
    assert not ok and "OMP_NUM_THREADS=1" in why, why
    assert os.environ["OMP_NUM_THREADS"] == "7"


def test_rows_on_two_jobs_come_back_in_order_and_are_kept(tmp_path, monkeypatch):
    """Boxes of four sizes in two kits, an identity peer: run round the kits, the rows in the kits' order on
    one job or two, each exact; a run again takes every cell from the cache (no child is started)."""
    monkeypatch.setattr(peers, "CACHE", tmp_path / "cells.json")
    monkeypatch.setitem(peers.PEERS, "same", (f"{HERE}:_same", "numpy", "volsurf-no-such-package"))
    kits = {}
    for k, sizes in (("a", (1.0, 2.0)), ("b", (3.0, 4.0))):
        (tmp_path / k).mkdir()
        kits[k] = []
        for s in sizes:
            p = tmp_path / k / f"box{s:g}.glb"
            trimesh.creation.box(extents=(s, 1.0, 1.0)).export(p)
            kits[k].append(p)
    lines = []
    rows = peers.peer_rows(kits, ["same"], log=lines.append, jobs=1)
    # run round the kits, so that a stopped run has kept the first N of each
    assert [ln.split()[0] for ln in lines] == ["a/box1.glb", "b/box3.glb", "a/box2.glb", "b/box4.glb"]
    assert [(r["kit"], r["asset"]) for r in rows] == [(k, p.name) for k, ps in kits.items() for p in ps]
    monkeypatch.setattr(peers, "CACHE", tmp_path / "cells2.json")
    rows = peers.peer_rows(kits, ["same"], log=lambda _: None, jobs=2)
    assert [(r["kit"], r["asset"]) for r in rows] == [(k, p.name) for k, ps in kits.items() for p in ps]
    assert all(r["same"]["error_rel"] < 1e-9 and r["same"]["cpu_seconds"] is not None for r in rows)
    assert [r["same"]["volume"] for r in rows] == pytest.approx([1.0, 2.0, 3.0, 4.0])

    def no_child(self, *a):
        raise AssertionError("a kept cell was run again")

    monkeypatch.setattr(peers.Bounded, "call", no_child)
    again = peers.peer_rows(kits, ["same"], log=lambda _: None, jobs=2)
    assert [r["same"]["seconds"] for r in again] == [r["same"]["seconds"] for r in rows]


def test_a_missing_peer_is_named_with_its_package(monkeypatch):
    monkeypatch.setitem(peers.PEERS, "nope", ("nope:run", "volsurf_no_such_module", "volsurf-no-such-package"))
    assert peers.missing()["nope"] == "volsurf-no-such-package"


def test_a_peer_output_is_scored_against_the_definition():
    """A box scored as itself is right; scaled by 1.05 in x it is 5% off (wrong)."""
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    exact = peers.score(box, np.asarray(box.vertices), np.asarray(box.faces))
    assert exact["watertight"] and exact["error_rel"] <= 1e-9 and exact["volume"] == pytest.approx(6.0)
    big = np.asarray(box.vertices) * [1.05, 1.0, 1.0]
    off = peers.score(box, big, np.asarray(box.faces))
    assert off["error_rel"] == pytest.approx(0.05, abs=3 * off["ref_stderr"] / off["ref"] + 1e-3)
    assert off["error_rel"] > peers.PEER_WRONG


def test_pymeshfix_closes_a_holed_box():
    pytest.importorskip("pymeshfix", reason="bench-only extra: pip install -e '.[bench]'")
    box = trimesh.creation.box().subdivide()
    keep = np.ones(len(box.faces), bool)
    keep[0] = False
    ok, (vv, ff), _ = peers.Bounded().call(peers.PEERS["pymeshfix"][0], box.vertices, box.faces[keep])
    assert ok
    s = peers.score(box, vv, ff)
    assert s["watertight"] and s["error_rel"] < peers.PEER_RIGHT
