"""Peers side by side on the kits (issue 20): point-cloud-utils' Manifold, mesh2sdf + marching cubes, pymeshfix.

Each peer runs on each asset of each kit, in a child process with a bound on
its CPU time (``PEER_TIMEOUT``: a peer that hangs or crashes on one asset
costs that asset, not the run), and its output's volume is scored against the
same winding-number reference as volsurf's labels (the definition: libigl's
winding number of the oriented source, sheets aside, ``kits.reference_cv``
with the peer's output as control variate). None of the peers flags a doubt,
so an output more than ``PEER_WRONG`` off is a *silently* wrong label.

Seconds are CPU seconds of the call (the child's, all its threads), beside its
wall seconds: on shared cores the wall time of a ``nice``-d child measures the
other users' load more than the peer (a 17 CPU-second mesh2sdf call took
270-360 s of wall time at nice 10 and load 6 on two cores). The child runs its
OpenMP and BLAS pools with one thread (``CHILD_ENV``), as a dataset build runs
one asset per core; its CPU seconds are then the peer's own work, without
spinning threads fighting for two cores.

The peers are bench-only extras, not dependencies of volsurf::

    pip install -e '.[bench]'        # point-cloud-utils, mesh2sdf, pymeshfix

A peer whose package is missing is named, with that command, and left out of
the table (the others still run). Used by ``bench/geometry.py --kits --peers``.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import trimesh

#: A peer's volume within this of the definition counts as labelled right; past PEER_WRONG it is silently wrong.
PEER_RIGHT = 0.01
PEER_WRONG = 0.03
#: CPU seconds one peer may take on one asset (in its child process) before it is stopped and scored "no output".
PEER_TIMEOUT = 120.0
#: Wall seconds per CPU second of the bound before a child that does not run (blocked, or starved by the
#: load: a nice-10 child gets about 5% of a core beside five busy ones) is stopped too.
WALL_PER_CPU = 20.0
#: The child's environment on top of the bench's: one thread per OpenMP / BLAS pool.
CHILD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: The cells' format, in their cache key (2: CPU seconds and a CPU bound; 1 had wall seconds only).
CELL_VERSION = 2
#: Seconds the child process may take to start (spawn, imports) before the bench gives up.
START_TIMEOUT = 300.0
#: point-cloud-utils' make_mesh_watertight octree resolution (its documented default is 20,000).
PCU_RESOLUTION = 20_000
#: mesh2sdf recipe (its README's): the mesh scaled into [-0.8, 0.8], a 128^3 grid, level 2/size, fix=True.
MESH2SDF_SIZE = 128
MESH2SDF_SCALE = 0.8
INSTALL = "pip install -e '.[bench]'"
#: The peers' cells, kept as they are made (``_cell_key``).
CACHE = Path(__file__).resolve().parent.parent / "out" / "bench_peers.json"


def _pcu(v, f):
    import point_cloud_utils as pcu

    return pcu.make_mesh_watertight(
        np.asarray(v, np.float64), np.asarray(f, np.int32), resolution=PCU_RESOLUTION, seed=0
    )


def _mesh2sdf(v, f):
    import mesh2sdf

    lo, hi = v.min(axis=0), v.max(axis=0)
    center, half = (lo + hi) / 2, float((hi - lo).max()) / 2 or 1.0
    s = MESH2SDF_SCALE / half
    # the recipe keeps the mesh it returns: the largest component of |sdf| = level, in [-1, 1]
    _, m = mesh2sdf.compute((v - center) * s, f, MESH2SDF_SIZE, fix=True, level=2.0 / MESH2SDF_SIZE, return_mesh=True)
    return np.asarray(m.vertices) / s + center, np.asarray(m.faces)


def _pymeshfix(v, f):
    import pymeshfix

    # coincident vertices merged first (as our stages do): a GLB's per-face vertices make every
    # triangle its own component, all of which MeshFix drops as small
    m = trimesh.Trimesh(v, f, process=False)
    m.merge_vertices()
    return pymeshfix.clean_from_arrays(
        np.ascontiguousarray(m.vertices, np.float64), np.ascontiguousarray(m.faces, np.int32)
    )


#: name -> (the function, as "module:name" so the child imports it; the module it needs; its PyPI package)
PEERS = {
    "pcu Manifold": ("bench.peers:_pcu", "point_cloud_utils", "point-cloud-utils"),
    "mesh2sdf+MC": ("bench.peers:_mesh2sdf", "mesh2sdf", "mesh2sdf"),
    "pymeshfix": ("bench.peers:_pymeshfix", "pymeshfix", "pymeshfix"),
}


def missing() -> dict[str, str]:
    """{peer: the package to install} for each peer whose module does not import here."""
    return {name: pkg for name, (_, mod, pkg) in PEERS.items() if importlib.util.find_spec(mod) is None}


def _resolve(target: str):
    mod, _, name = target.partition(":")
    return getattr(importlib.import_module(mod), name)


def _serve(conn) -> None:
    """The child: run ("module:function", vertices, faces, CPU bound) requests until the pipe closes; reply
    (ok, (vertices, faces) or the reason, {"seconds": wall, "cpu_seconds": CPU}). Each call runs under
    RLIMIT_CPU at the child's CPU time so far plus the bound: past it the kernel stops the child (SIGXCPU)."""
    import resource

    conn.send("ready")
    while True:
        try:
            target, v, f, bound = conn.recv()
        except EOFError:
            return
        used = sum(resource.getrusage(resource.RUSAGE_SELF)[:2])
        resource.setrlimit(resource.RLIMIT_CPU, (int(np.ceil(used + bound)), resource.RLIM_INFINITY))
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            vv, ff = _resolve(target)(v, f)
            reply = (True, (np.asarray(vv, np.float64), np.asarray(ff, np.int64)))
        except Exception as exc:  # noqa: BLE001 - a peer that raises has no output; the reason is its row
            reply = (False, repr(exc)[:160])
        conn.send((*reply, {"seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}))


#: Held while a child starts: its environment is the parent's with CHILD_ENV, set for the moment of the spawn.
_SPAWN = threading.Lock()


class Bounded:
    """One child process (spawned: no threads forked mid-flight) that runs peers with a bound on their CPU
    seconds (and, for a child that does not run, ``WALL_PER_CPU`` times as many wall seconds); a peer that
    overruns or crashes the child is stopped and a fresh child serves the next call."""

    def __init__(self, timeout: float | None = None, wall: float | None = None):
        self.timeout = PEER_TIMEOUT if timeout is None else timeout
        self.wall = WALL_PER_CPU * self.timeout if wall is None else wall
        self._ctx = mp.get_context("spawn")
        self._proc = None

    def _start(self) -> None:
        self._conn, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=_serve, args=(child,), daemon=True)
        with _SPAWN:
            saved = {k: os.environ.get(k) for k in CHILD_ENV}
            os.environ.update(CHILD_ENV)
            try:
                self._proc.start()
            finally:
                for k, val in saved.items():
                    if val is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = val
        child.close()
        # the bound is the peer's alone: wait out the child's start (its imports) first
        if not self._conn.poll(START_TIMEOUT) or self._conn.recv() != "ready":
            self._stop()
            raise RuntimeError(f"the peers' child process did not start within {START_TIMEOUT:g} s")

    def _stop(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.join()
            self._conn.close()
            self._proc = None

    def call(self, target: str, v: np.ndarray, f: np.ndarray) -> tuple[bool, object, dict]:
        """``target`` ("module:function", taking and returning vertices and faces) on one mesh in the child:
        (ok, (vertices, faces) or the reason, {"seconds", "cpu_seconds"}), timed in the child (on a timeout or
        a crash, the wall seconds until it was noticed, and the bound as CPU seconds where it was the CPU's)."""
        if self._proc is None:
            self._start()
        t0 = time.perf_counter()
        self._conn.send((target, v, f, self.timeout))
        if not self._conn.poll(self.wall):
            self._stop()
            why = f"timeout: over {self.wall:g} wall s (at most {self.timeout:g} CPU s)"
            return False, why, {"seconds": time.perf_counter() - t0, "cpu_seconds": None}
        try:
            return self._conn.recv()
        except EOFError:  # the child died: its CPU bound (SIGXCPU), a segfault, the OOM killer
            self._proc.join()
            code = self._proc.exitcode
            self._stop()
            wall = time.perf_counter() - t0
            if code == -signal.SIGXCPU:
                return False, f"timeout: over {self.timeout:g} CPU s", {"seconds": wall, "cpu_seconds": self.timeout}
            return False, f"crashed (exit {code})", {"seconds": wall, "cpu_seconds": None}

    def close(self) -> None:
        self._stop()


def score(mesh: trimesh.Trimesh, vv: np.ndarray, ff: np.ndarray) -> dict:
    """A peer's output against the definition: its volume, the reference, |V / V_ref - 1|, watertight."""
    from bench.kits import reference_cv

    pm = trimesh.Trimesh(vv, ff, process=True)
    if not len(pm.faces):
        return {"error": "empty output"}
    # |volume|: marching cubes' and MeshFix's outputs may come out inside-out, a sign is not a label
    vol = abs(float(pm.volume))
    if not vol > 0:
        return {"error": "no volume"}
    r = reference_cv(mesh, pm)
    return {
        "volume": vol,
        "ref": r["cv_volume"],
        "ref_stderr": r["cv_stderr"],
        "watertight": bool(pm.is_watertight),
        "faces": len(pm.faces),
        "error_rel": abs(vol / r["cv_volume"] - 1.0) if r["cv_volume"] > 0 else float("inf"),
    }


def _cell_key(path: Path, name: str) -> str:
    """A peer's cell is kept (``CACHE``) under the asset's bytes, the peer, its package version, the recipe
    constants, the time bound and the cells' format."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version(PEERS[name][2])
    except PackageNotFoundError:
        ver = "?"
    h = hashlib.blake2b(path.read_bytes(), digest_size=8)
    h.update(f"{name} {ver} {PCU_RESOLUTION} {MESH2SDF_SIZE} {MESH2SDF_SCALE} {PEER_TIMEOUT} {CELL_VERSION}".encode())
    return h.hexdigest()


def _asset_row(kit: str, p: Path, names: list[str], runners: queue.Queue, cache: dict, lock) -> dict | None:
    """One asset's cells (kept ones from ``cache``, the others run on a free runner and kept as made); None
    for a file without triangles (not an asset for anyone)."""
    from bench.kits import load

    keys = {name: _cell_key(p, name) for name in names}
    row = {"kit": kit, "asset": p.name}
    mesh = None
    for name in names:
        with lock:
            kept = cache.get(keys[name])
        if kept is not None:
            row[name] = kept
            continue
        mesh = load(p) if mesh is None else mesh
        if mesh is None:
            return None
        v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        runner = runners.get()
        try:
            ok, payload, times = runner.call(PEERS[name][0], v, f)
        finally:
            runners.put(runner)
        row[name] = {**times, **(score(mesh, *payload) if ok else {"error": payload})}
        with lock:
            cache[keys[name]] = row[name]
            CACHE.parent.mkdir(exist_ok=True)
            CACHE.write_text(json.dumps(cache))
    return row


def _line(row: dict, names: list[str]) -> str:
    def cell(c: dict) -> str:
        cpu = c.get("cpu_seconds")
        return (
            f"{c.get('error_rel', float('nan')):7.2%} {cpu if cpu is not None else float('nan'):6.2f} CPU s "
            f"({c['seconds']:.1f} wall)" + ("" if "error" not in c else f" ({c['error'][:24]})")
        )

    return f"  {row['kit'] + '/' + row['asset']:60s} " + "  ".join(f"{n}: {cell(row[n])}" for n in names)


def peer_rows(kit_paths: dict[str, list[Path]], names: list[str], log=print, jobs: int = 1) -> list[dict]:
    """Each peer of ``names`` on each asset: its score against the definition and its seconds, on ``jobs``
    child processes at once (run round the kits; the rows come back in the kits' order whatever ``jobs``).
    Cells are kept in ``CACHE`` as they are made, so a stopped run goes on where it stopped."""
    try:
        cache = json.loads(CACHE.read_text()) if CACHE.exists() else {}
    except ValueError:
        cache = {}
    lock = threading.Lock()
    runners: queue.Queue = queue.Queue()
    pool = [Bounded() for _ in range(max(1, jobs))]
    for r in pool:
        runners.put(r)
    order = [(kit, p) for kit, paths in kit_paths.items() for p in paths]
    # run round the kits (the i-th asset of each, then the next): a run stopped part way has kept the first N
    # of every kit, which ``--peers-sample N`` then reports whole
    rank = {item: (i, k) for k, paths in enumerate(kit_paths.values()) for i, item in enumerate(paths)}
    todo = sorted(order, key=lambda item: rank[item[1]])

    def one(item):
        row = _asset_row(*item, names, runners, cache, lock)
        if row is not None:
            with lock:
                log(_line(row, names))
        return item, row

    ex = ThreadPoolExecutor(max_workers=len(pool))
    try:
        done = dict(ex.map(one, todo))
    finally:  # on an error (a child that does not start), the assets not begun are dropped, not run
        ex.shutdown(cancel_futures=True)
        for r in pool:
            r.close()
    return [done[item] for item in order if done[item] is not None]


def _counts(xs: list[dict]) -> tuple[int, int, int, float, float, float, float]:
    """(right, wrong, no output, CPU s median, max, wall s median, max) of one method's cells (a cell whose
    CPU seconds are unknown, a crash or a stall, is left out of the CPU figures)."""
    right = sum(x.get("error_rel", np.inf) <= PEER_RIGHT for x in xs)
    wrong = sum(x.get("error_rel", 0.0) > PEER_WRONG for x in xs)
    none = sum("error" in x for x in xs)
    cpu = [x["cpu_seconds"] for x in xs if x.get("cpu_seconds") is not None] or [float("nan")]
    wall = [x["seconds"] for x in xs]
    return right, wrong, none, *(float(g(t)) for t in (cpu, wall) for g in (np.median, np.max))


def _ours(row: dict, defaults: dict) -> dict:
    """volsurf's row as a peer cell: no output = rejected (flagged, not silent)."""
    from bench.kits import decide, label_error

    cpu = row.get("cpu_seconds")
    cell = {"seconds": sum((row.get("seconds") or {}).values()), "cpu_seconds": sum(cpu.values()) if cpu else None}
    if decide(row, defaults) != "ok":
        cell["error"] = row.get("reason") or row["outcome"]
    else:
        cell["error_rel"] = label_error(row) or 0.0
    return cell


def peer_table(prs: list[dict], ours: list[dict], defaults: dict, names: list[str], figs=None, log=print) -> None:
    """Per kit and pooled: right (within PEER_RIGHT), wrong (past PEER_WRONG), no output, median/max
    seconds (CPU, and wall), for each peer and for volsurf's own chain on the same assets."""
    keyed = {(r["kit"], r["asset"]): r for r in ours}
    methods = [*names, "volsurf"]
    cells: dict[str, dict[str, list[dict]]] = {}
    for p in prs:
        for kit in (p["kit"], "all kits"):
            per = cells.setdefault(kit, {m: [] for m in methods})
            for m in names:
                per[m].append(p[m])
            if (p["kit"], p["asset"]) in keyed:
                per["volsurf"].append(_ours(keyed[(p["kit"], p["asset"])], defaults))
    log(
        f"\npeers against the same winding-number reference ({len(prs)} assets, at most {PEER_TIMEOUT:g} CPU s "
        f"per peer per asset): right = within {PEER_RIGHT:.0%}, wrong = an output more than {PEER_WRONG:.0%} off "
        "(silent: no peer flags it), no output = raised, timed out, empty (volsurf: rejected, with its reason)"
    )
    head = " ".join(f"{h:>{w}s}" for h, w in (("n", 4), ("right", 6), ("wrong", 6), ("no out", 6)))
    head += " " + " ".join(f"{h:>{w}s}" for h, w in (("cpu med", 7), ("cpu max", 7), ("wall med", 8), ("max", 7)))
    log(f"  {'kit':30s} {'method':14s} {head}")
    for kit in sorted(cells, key=lambda k: (k == "all kits", k)):
        for m in methods:
            xs = cells[kit][m]
            if not xs:
                continue
            right, wrong, none, med, mx, wmed, wmx = _counts(xs)
            n = len(xs)
            log(
                f"  {kit:30s} {m:14s} {n:4d} {right / n:6.0%} {wrong / n:6.0%} {none / n:6.0%} {med:7.2f} {mx:7.2f} "
                f"{wmed:8.2f} {wmx:7.2f}"
            )
            if figs is not None:
                figs.add(
                    f"peers, {kit}: {m}",
                    f"right {right}/{n} ({right / n:.0%}), wrong {wrong} ({wrong / n:.0%}), no output {none} "
                    f"({none / n:.0%}); CPU s median {med:.3g}, max {mx:.3g}; wall s median {wmed:.3g}, max {wmx:.3g}",
                )
