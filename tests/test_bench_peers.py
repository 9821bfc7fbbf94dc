"""bench/peers.py: each peer runs in a child process with a time bound, a missing peer is named, and a
peer's output is scored against the definition (issue 20, item 6)."""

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


def _crash(v, f):
    os.kill(os.getpid(), signal.SIGKILL)


def _raise(v, f):
    raise ValueError("cannot close this")


def _echo(v, f):
    return v + 1.0, f


def test_a_peer_that_hangs_or_crashes_costs_its_call_not_the_run():
    box = trimesh.creation.box()
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    run = peers.Bounded(timeout=BOUND)
    try:
        t0 = time.perf_counter()
        ok, why, dt = run.call(f"{HERE}:_hang", v, f)
        assert not ok and why.startswith("timeout") and BOUND <= dt < BOUND + SLACK
        assert time.perf_counter() - t0 < BOUND + SLACK + peers.START_TIMEOUT
        ok, why, _ = run.call(f"{HERE}:_crash", v, f)
        assert not ok and why.startswith("crashed"), why
        ok, why, _ = run.call(f"{HERE}:_raise", v, f)
        assert not ok and "cannot close this" in why
        ok, (vv, ff), dt = run.call(f"{HERE}:_echo", v, f)  # a fresh child serves the next call
        assert ok and np.array_equal(vv, v + 1.0) and np.array_equal(ff, f) and dt < BOUND
    finally:
        run.close()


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
