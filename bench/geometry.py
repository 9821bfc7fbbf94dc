"""Seconds per asset for watertight, normalize and metrics.

Runs the stage functions in this process on the shared meshes (when
../shared/meshes exists), a ~100k-face and a ~300k-face mesh, and prints a
table. Baselines run in the same command:

* min sphere: ``trimesh.nsphere.minimum_nsphere`` on the same kept vertices
  (ratio of seconds and of radius);
* cross-check: the pure-numpy ray backend against Embree;
* watertight: a ManifoldPlus binary (``manifold`` on PATH, or
  $MANIFOLDPLUS) on the same meshes, with its volume error, when present.

    python bench/geometry.py [--quick]
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from stages import metrics, normalize, watertight  # noqa: E402
from stages.base import AssetInput, Rejected  # noqa: E402
from stages.geometry.raycast import has_embree, ray_volume  # noqa: E402
from stages import artifacts as art  # noqa: E402
from stages.ingest import MESH_ARTIFACT  # noqa: E402

SHARED = ROOT.parent / "shared" / "meshes"
SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")


def load(path: Path) -> trimesh.Trimesh | None:
    scene = trimesh.load(path, force="scene", process=False)
    meshes = [g for g in scene.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
    return trimesh.util.concatenate(meshes) if meshes else None


def synthetic() -> dict[str, trimesh.Trimesh]:
    big = trimesh.creation.icosphere(subdivisions=7)  # 327,680 faces
    big.apply_transform(np.diag([1.0, 0.7, 0.5, 1.0]))
    mid = trimesh.creation.torus(1.0, 0.3, major_sections=400, minor_sections=125)  # 100,000 faces
    return {"torus_100k (synthetic)": mid, "ellipsoid_327k (synthetic)": big}


def chain(mesh: trimesh.Trimesh, tmp: Path) -> dict:
    """Time each stage function on one mesh; returns seconds and outcome."""
    rng = np.random.default_rng(0)
    d = {"ingest": tmp / "ingest"}
    d["ingest"].mkdir(parents=True)
    art.write_mesh(d["ingest"] / MESH_ARTIFACT, np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    rows, out = {"ingest": {"bodies": None}}, {"faces": len(mesh.faces)}
    for name, mod, cfg in (("watertight", watertight, watertight.WatertightConfig()),
                           ("normalize", normalize, normalize.NormalizeConfig()),
                           ("metrics", metrics, metrics.MetricsConfig())):
        t0 = time.perf_counter()
        try:
            res = mod.run(AssetInput("b", dict(rows), dict(d)), cfg, rng)
        except Rejected as exc:
            out[name] = time.perf_counter() - t0
            out["outcome"] = f"{name}: {exc.reason}"
            out["err"] = exc.message
            out.update({f"{name}_cols": exc.columns})
            return out
        out[name] = time.perf_counter() - t0
        d[name] = tmp / name
        d[name].mkdir()
        for fname, writer in res.artifacts.items():
            writer(d[name] / fname)
        rows[name] = res.columns
        out[f"{name}_cols"] = res.columns
    out["outcome"] = "ok"
    return out


def manifoldplus(mesh: trimesh.Trimesh, exe: str) -> tuple[float, float | None]:
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.obj", Path(tmp) / "out.obj"
        mesh.export(src)
        t0 = time.perf_counter()
        subprocess.run([exe, "--input", str(src), "--output", str(dst), "--depth", "8"], capture_output=True, timeout=600)
        dt = time.perf_counter() - t0
        if not dst.exists():
            return dt, None
        return dt, float(trimesh.load(dst, force="mesh").volume)


def sphere_baseline(mesh: trimesh.Trimesh) -> tuple[float, float, float, float]:
    """(ours s, trimesh s, our radius, trimesh radius) on the same vertices."""
    from stages.geometry.sphere import minimum_sphere

    v = np.unique(np.asarray(mesh.vertices), axis=0)
    t0 = time.perf_counter()
    _, r, _ = minimum_sphere(v)
    ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        _, rt = trimesh.nsphere.minimum_nsphere(v)
    except Exception:  # trimesh raises on exactly planar input
        rt = float("nan")
    return ours, time.perf_counter() - t0, r, float(rt)


def main() -> None:
    quick = "--quick" in sys.argv
    meshes: dict[str, trimesh.Trimesh] = {}
    if SHARED.is_dir():
        for p in sorted(SHARED.rglob("*")):
            if p.suffix.lower() in SUFFIXES:
                m = load(p)
                if m is not None:
                    meshes[p.relative_to(SHARED).as_posix()] = m
    else:
        print(f"(no {SHARED}: synthetic meshes only)")
    meshes.update(synthetic())
    exe = os.environ.get("MANIFOLDPLUS") or shutil.which("manifold")
    print(f"ray backend: {'embree' if has_embree() else 'triangle'}; ManifoldPlus: {exe or 'not on PATH (side-by-side skipped)'}")
    print(f"{'mesh':44s} {'faces':>7s} {'tier':>8s} {'wt s':>6s} {'norm s':>6s} {'met s':>6s} {'n+m s':>6s}  outcome")
    totals = {"watertight": [], "nm": []}
    mp_rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, mesh) in enumerate(meshes.items()):
            r = chain(mesh, Path(tmp) / str(i))
            tier = (r.get("watertight_cols") or {}).get("tier") or "-"
            nm = r.get("normalize", 0) + r.get("metrics", 0)
            totals["watertight"].append(r["watertight"])
            if "metrics" in r:
                totals["nm"].append(nm)
            print(f"{name[:44]:44s} {r['faces']:7d} {tier:>8s} {r['watertight']:6.2f} {r.get('normalize', 0):6.2f} "
                  f"{r.get('metrics', 0):6.2f} {nm:6.2f}  {r['outcome']}")
            if exe and not quick:
                wt = r.get("watertight_cols") or {}
                dt, vol = manifoldplus(mesh, exe)
                mp_rows.append((name, r["watertight"], dt, wt.get("volume_out"), vol))
    print(f"\nmedian seconds: watertight {np.median(totals['watertight']):.3f}, normalize+metrics {np.median(totals['nm']):.3f}")
    if mp_rows:
        print("\nManifoldPlus side by side (volume ratio to ours)")
        for name, ours, dt, v_ours, v_mp in mp_rows:
            ratio = (v_mp / v_ours) if (v_mp and v_ours) else float("nan")
            print(f"  {name[:44]:44s} ours {ours:6.2f}s  ManifoldPlus {dt:6.2f}s  speedup x{dt / max(ours, 1e-9):6.1f}  V_mp/V_ours {ratio:.4f}")
    print("\nbaselines in this command")
    for name in ("generic/ods_penguin.obj", "human/ods_human_man_smpl.obj", "torus_100k (synthetic)"):
        if name in meshes:
            ours, theirs, r, rt = sphere_baseline(meshes[name])
            print(f"  min sphere {name[:34]:34s} ours {ours:.3f}s r={r:.6f} | trimesh.nsphere {theirs:.3f}s r={rt:.6f} "
                  f"(x{theirs / max(ours, 1e-9):.1f} slower, radius {rt / r - 1:+.3%})")
    if has_embree():
        m = meshes["torus_100k (synthetic)"]
        t0 = time.perf_counter()
        ray_volume(m, backend="embree")
        te = time.perf_counter() - t0
        t0 = time.perf_counter()
        ray_volume(m, backend="triangle")
        tt = time.perf_counter() - t0
        print(f"  ray cross-check 100k faces: embree {te:.2f}s vs numpy triangle backend {tt:.2f}s (x{tt / te:.1f})")


if __name__ == "__main__":
    main()
