"""Peers side by side on the kits (issue 20): point-cloud-utils' Manifold, mesh2sdf + marching cubes, pymeshfix.

Each peer runs on each asset of each kit, in a child process with a time
bound (``PEER_TIMEOUT``: a peer that hangs or crashes on one asset costs
that asset, not the run), and its output's volume is scored against the same
winding-number reference as volsurf's labels (the definition: libigl's
winding number of the oriented source, sheets aside, ``kits.reference_cv``
with the peer's output as control variate). None of the peers flags a doubt,
so an output more than ``PEER_WRONG`` off is a *silently* wrong label.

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
import time
from pathlib import Path

import numpy as np
import trimesh

#: A peer's volume within this of the definition counts as labelled right; past PEER_WRONG it is silently wrong.
PEER_RIGHT = 0.01
PEER_WRONG = 0.03
#: Seconds one peer may take on one asset (in its child process) before it is stopped and scored "no output".
PEER_TIMEOUT = 120.0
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
    """The child: run ("module:function", vertices, faces) requests until the pipe closes; reply
    (ok, (vertices, faces) or the reason, seconds)."""
    conn.send("ready")
    while True:
        try:
            target, v, f = conn.recv()
        except EOFError:
            return
        t0 = time.perf_counter()
        try:
            vv, ff = _resolve(target)(v, f)
            conn.send((True, (np.asarray(vv, np.float64), np.asarray(ff, np.int64)), time.perf_counter() - t0))
        except Exception as exc:  # noqa: BLE001 - a peer that raises has no output; the reason is its row
            conn.send((False, repr(exc)[:160], time.perf_counter() - t0))


class Bounded:
    """One child process (spawned: no threads forked mid-flight) that runs peers with a time bound; a
    peer that overruns or crashes the child is stopped and a fresh child serves the next call."""

    def __init__(self, timeout: float | None = None):
        self.timeout = PEER_TIMEOUT if timeout is None else timeout
        self._ctx = mp.get_context("spawn")
        self._proc = None

    def _start(self) -> None:
        self._conn, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=_serve, args=(child,), daemon=True)
        self._proc.start()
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

    def call(self, target: str, v: np.ndarray, f: np.ndarray) -> tuple[bool, object, float]:
        """``target`` ("module:function", taking and returning vertices and faces) on one mesh in the child:
        (ok, (vertices, faces) or the reason, seconds); seconds are the call's own, timed in the child (on
        a timeout or a crash, the wall time until it was noticed)."""
        if self._proc is None:
            self._start()
        t0 = time.perf_counter()
        self._conn.send((target, v, f))
        if not self._conn.poll(self.timeout):
            self._stop()
            return False, f"timeout: over {self.timeout:g} s", time.perf_counter() - t0
        try:
            return self._conn.recv()
        except EOFError:  # the child died (a segfault, the OOM killer)
            code = self._proc.exitcode if self._proc is not None else None
            self._stop()
            return False, f"crashed (exit {code})", time.perf_counter() - t0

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
    constants and the time bound."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version(PEERS[name][2])
    except PackageNotFoundError:
        ver = "?"
    h = hashlib.blake2b(path.read_bytes(), digest_size=8)
    h.update(f"{name} {ver} {PCU_RESOLUTION} {MESH2SDF_SIZE} {MESH2SDF_SCALE} {PEER_TIMEOUT}".encode())
    return h.hexdigest()


def peer_rows(kit_paths: dict[str, list[Path]], names: list[str], log=print) -> list[dict]:
    """Each peer of ``names`` on each asset: its score against the definition and its seconds. Cells are
    kept in ``CACHE`` as they are made, so a stopped run goes on where it stopped."""
    from bench.kits import load

    cache = json.loads(CACHE.read_text()) if CACHE.exists() else {}
    out = []
    runner = Bounded()
    try:
        for kit, paths in kit_paths.items():
            for p in paths:
                keys = {name: _cell_key(p, name) for name in names}
                mesh = None
                row = {"kit": kit, "asset": p.name}
                for name in names:
                    if keys[name] in cache:
                        row[name] = cache[keys[name]]
                        continue
                    mesh = load(p) if mesh is None else mesh
                    if mesh is None:
                        break
                    v, f = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
                    ok, payload, dt = runner.call(PEERS[name][0], v, f)
                    row[name] = cache[keys[name]] = {
                        "seconds": dt,
                        **(score(mesh, *payload) if ok else {"error": payload}),
                    }
                    CACHE.parent.mkdir(exist_ok=True)
                    CACHE.write_text(json.dumps(cache))
                if any(name not in row for name in names):  # no triangles: not an asset for anyone
                    continue
                out.append(row)
                log(
                    f"  {kit + '/' + p.name:60s} "
                    + "  ".join(
                        f"{n}: {row[n].get('error_rel', float('nan')):7.2%} {row[n]['seconds']:6.2f}s"
                        + ("" if "error" not in row[n] else f" ({row[n]['error'][:24]})")
                        for n in names
                    )
                )
    finally:
        runner.close()
    return out


def _counts(xs: list[dict]) -> tuple[int, int, int, float, float]:
    """(right, wrong, no output, median s, max s) of one method's cells."""
    right = sum(x.get("error_rel", np.inf) <= PEER_RIGHT for x in xs)
    wrong = sum(x.get("error_rel", 0.0) > PEER_WRONG for x in xs)
    none = sum("error" in x for x in xs)
    t = [x["seconds"] for x in xs]
    return right, wrong, none, float(np.median(t)), float(np.max(t))


def _ours(row: dict, defaults: dict) -> dict:
    """volsurf's row as a peer cell: no output = rejected (flagged, not silent)."""
    from bench.kits import decide, label_error

    cell = {"seconds": sum((row.get("seconds") or {}).values())}
    if decide(row, defaults) != "ok":
        cell["error"] = row.get("reason") or row["outcome"]
    else:
        cell["error_rel"] = label_error(row) or 0.0
    return cell


def peer_table(prs: list[dict], ours: list[dict], defaults: dict, names: list[str], figs=None, log=print) -> None:
    """Per kit and pooled: right (within PEER_RIGHT), wrong (past PEER_WRONG), no output, median/max
    seconds, for each peer and for volsurf's own chain on the same assets."""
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
        f"\npeers against the same winding-number reference ({len(prs)} assets, at most {PEER_TIMEOUT:g} s per "
        f"peer per asset): right = within {PEER_RIGHT:.0%}, wrong = an output more than {PEER_WRONG:.0%} off "
        "(silent: no peer flags it), no output = raised, timed out, empty (volsurf: rejected, with its reason)"
    )
    head = f"{'n':>4s} {'right':>6s} {'wrong':>6s} {'no out':>6s} {'s med':>7s} {'s max':>7s}"
    log(f"  {'kit':30s} {'method':14s} {head}")
    for kit in sorted(cells, key=lambda k: (k == "all kits", k)):
        for m in methods:
            xs = cells[kit][m]
            if not xs:
                continue
            right, wrong, none, med, mx = _counts(xs)
            n = len(xs)
            log(f"  {kit:30s} {m:14s} {n:4d} {right / n:6.0%} {wrong / n:6.0%} {none / n:6.0%} {med:7.2f} {mx:7.2f}")
            if figs is not None:
                figs.add(
                    f"peers, {kit}: {m}",
                    f"right {right}/{n} ({right / n:.0%}), wrong {wrong} ({wrong / n:.0%}), no output {none} "
                    f"({none / n:.0%}); s median {med:.3g}, max {mx:.3g}",
                )
