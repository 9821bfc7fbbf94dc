"""pymeshlab against volsurf's own tiers (issue 11, item 5).

1. MeshLab's hole closing (``meshing_close_holes``) in place of the repair
   tier's fan fill: on every shared and game mesh that is open, does it give
   a closed, consistently wound mesh, and is its volume the one the current
   tiers label (closed, repair or winding remesh)?
2. Screened Poisson (``generate_surface_reconstruction_screened_poisson``,
   depth 8) as a ``scan`` tier for single-surface scans with open bottoms
   (the shared coral scan, the truck): volume against the winding-number
   solid's Monte-Carlo estimate, and seconds.

    python bench/pymeshlab_study.py [--json PATH]       (needs: pip install pymeshlab)
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import geometry as B  # noqa: E402
from report import Figures, json_path  # noqa: E402

from stages.geometry import repair, winding  # noqa: E402


def close_holes(mesh: trimesh.Trimesh):
    import pymeshlab as ml

    ms = ml.MeshSet()
    ms.add_mesh(ml.Mesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int32)))
    t0 = time.perf_counter()
    ms.meshing_merge_close_vertices()
    ms.meshing_remove_duplicate_faces()
    try:
        ms.meshing_close_holes(maxholesize=100_000, selfintersection=False)
    except Exception as exc:  # noqa: BLE001 - MeshLab refuses non-manifold input
        return None, time.perf_counter() - t0, type(exc).__name__
    dt = time.perf_counter() - t0
    m = ms.current_mesh()
    return trimesh.Trimesh(m.vertex_matrix(), m.face_matrix(), process=True), dt, ""


def poisson(mesh: trimesh.Trimesh, depth: int = 8):
    import pymeshlab as ml

    ms = ml.MeshSet()
    t0 = time.perf_counter()
    pts, fid = trimesh.sample.sample_surface(mesh, 100_000, seed=0)
    ms.add_mesh(ml.Mesh(vertex_matrix=pts, v_normals_matrix=mesh.face_normals[fid]))
    ms.generate_surface_reconstruction_screened_poisson(depth=depth, preclean=True)
    m = ms.current_mesh()
    return trimesh.Trimesh(m.vertex_matrix(), m.face_matrix(), process=True), time.perf_counter() - t0


def main() -> None:
    out = json_path()
    figs = Figures("bench/pymeshlab_study.py", "pymeshlab against our watertight tiers")
    meshes = {}
    for p in sorted(B.SHARED.rglob("*")):
        if p.suffix.lower() in B.SUFFIXES:
            m = B.load(p)
            if m is not None:
                meshes[p.relative_to(B.SHARED).as_posix()] = m
    print("1. meshing_close_holes vs the current tiers, open meshes only")
    print(f"{'mesh':44s} {'closed?':>8s} {'V_ml/V_ours':>11s} {'ml s':>6s} {'ours s':>6s} ours")
    stats = {"open": 0, "ml_closed": 0, "ml_within_1pct": 0, "ours_ok": 0}
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, mesh) in enumerate(meshes.items()):
            probe, _, _ = repair.cleaned(mesh.vertices, mesh.faces)
            if probe.is_watertight:
                continue
            stats["open"] += 1
            r = B.chain(mesh, Path(tmp) / str(i))
            ok = r["outcome"] == "ok"
            stats["ours_ok"] += ok
            v_ours = (r.get("metrics_cols") or {}).get("volume_raw")
            out, dt, err = close_holes(mesh)
            closed = out is not None and out.is_watertight and out.is_winding_consistent
            stats["ml_closed"] += closed
            ratio = abs(out.volume) / v_ours if closed and v_ours else float("nan")
            stats["ml_within_1pct"] += bool(np.isfinite(ratio) and abs(ratio - 1) < 0.01)
            print(
                f"{name[:44]:44s} {('yes' if closed else 'no ' + err)[:8]:>8s} {ratio:11.4f} {dt:6.2f} "
                f"{r['watertight']:6.2f} {r['outcome']}"
            )
    print(
        f"open meshes {stats['open']}: MeshLab closed {stats['ml_closed']}, of which volume within 1% of "
        f"ours {stats['ml_within_1pct']}; ours labelled {stats['ours_ok']}"
    )
    figs.add("open meshes", stats["open"])
    figs.add("closed by MeshLab meshing_close_holes", stats["ml_closed"])
    figs.add("of those, volume within 1% of ours", stats["ml_within_1pct"])
    figs.add("labelled by our tiers", stats["ours_ok"])
    print("\n2. screened Poisson (depth 8) as a scan tier vs the winding-number solid")
    rng = np.random.default_rng(0)
    for name in ("coral/hab_mcap_montipora_capitata.ply", "generic/igl_truck.obj"):
        mesh = meshes[name]
        out, dt = poisson(mesh)
        osrc, _ = winding.oriented_source(mesh.vertices, mesh.faces)
        v, se = winding.monte_carlo_volume(osrc.vertices, osrc.faces, 1_000_000, rng)
        with tempfile.TemporaryDirectory() as tmp:
            r = B.chain(mesh, Path(tmp))
        vo = (r.get("watertight_cols") or {}).get("volume_out")
        print(
            f"  {name}: Poisson V={out.volume:.6g} watertight={out.is_watertight} in {dt:.2f}s | winding tier "
            f"V={vo} in {r['watertight']:.2f}s | Monte-Carlo w>1/2 V={v:.6g} ± {se:.2g}"
        )
        figs.add(f"{name}: screened Poisson watertight", bool(out.is_watertight))
        figs.add(f"{name}: screened Poisson V / Monte Carlo", float(out.volume / v), "x")
        figs.add(f"{name}: screened Poisson", dt, "s")
        figs.add(f"{name}: winding tier V / Monte Carlo", float(vo / v) if vo else "-", "x")
        figs.add(f"{name}: winding tier", r["watertight"], "s")
    figs.write(out)


if __name__ == "__main__":
    main()
