"""Seconds per asset for watertight, normalize and metrics; yield.

Runs the stage functions in this process on the shared meshes (when
../shared/meshes exists: the game assets and the rest apart), a ~100k-face
and two ~300k-face meshes (one closed, one cut open), and prints a table.
Baselines run in the same command:

* tiers: the remesh tier's winding-number solid (the default) against the
  earlier ray-parity vote (``watertight.remesh_sign = "parity"``), same
  stages otherwise: yield, median and max seconds per asset per group;

* min sphere: ``trimesh.nsphere.minimum_nsphere`` on the same kept vertices
  (ratio of seconds and of radius);
* cross-check: the pure-numpy ray backend against Embree;
* watertight: a ManifoldPlus binary (``manifold`` on PATH, or
  $MANIFOLDPLUS) on the same meshes, with its volume error, when present.

    python bench/geometry.py [--quick] [--acceptance] [--json PATH]
    python bench/geometry.py --kits [--mc2m] [--cached]
        [--peers [--peers-sample N] [--peers-timeout S] [--peers-jobs J]]

``--kits`` (issue 20): per kit (``gameassets/`` and each folder of
``objaverse_like/``) the yield, reasons, label error against the
definition's Monte-Carlo volume, calibration of ``volume_uncertainty`` and
seconds, then the leave-one-kit-out table of every threshold and the list of
still-rejected assets with the measured property behind each reason
(``bench/kits.py``). ``--mc2m`` adds the plain 2M-point reference per ok
asset (slow: minutes per kit); ``--cached`` re-reports the last run's rows
whatever the code; ``--peers`` runs point-cloud-utils' Manifold, mesh2sdf +
marching cubes and pymeshfix on every asset of every kit (``--peers-sample N``:
the first N of each), each in a child process with a per-asset bound on its
CPU seconds (``--peers-timeout S``, default ``peers.PEER_TIMEOUT``), on J child
processes at once (``--peers-jobs J``, default 1; the CPU seconds do not
depend on J), scored per kit and pooled against the same winding-number reference
(``bench/peers.py``; bench-only extras: ``pip install -e '.[bench]'``; a
peer whose package is missing is named and left out).

``--acceptance``: each game asset labelled ok against the issue's plain
Monte-Carlo estimate (2M uniform points over the bounding box, libigl's
winding number of the ingest mesh as authored).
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

from report import Figures, json_path  # noqa: E402

from stages import artifacts as art  # noqa: E402
from stages import metrics, normalize, watertight  # noqa: E402
from stages.base import AssetInput, Rejected  # noqa: E402
from stages.geometry.raycast import has_embree, ray_volume  # noqa: E402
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
    cut = big.copy()  # a non-planar cut along two planes: only the remesh tier closes it
    c = cut.triangles_center
    cut.update_faces(~((c[:, 0] > 0.5) & (c[:, 2] > 0.25)))
    cut.remove_unreferenced_vertices()
    return {"torus_100k (synthetic)": mid, "ellipsoid_327k (synthetic)": big, "ellipsoid_327k_cut (synthetic)": cut}


def chain(mesh: trimesh.Trimesh, tmp: Path, wt_cfg=None) -> dict:
    """Time each stage function on one mesh; returns seconds and outcome."""
    rng = np.random.default_rng(0)
    d = {"ingest": tmp / "ingest"}
    d["ingest"].mkdir(parents=True)
    art.write_mesh(d["ingest"] / MESH_ARTIFACT, np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    rows, out = {"ingest": {"bodies": None}}, {"faces": len(mesh.faces)}
    for name, mod, cfg in (
        ("watertight", watertight, wt_cfg or watertight.WatertightConfig()),
        ("normalize", normalize, normalize.NormalizeConfig()),
        ("metrics", metrics, metrics.MetricsConfig()),
    ):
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
        subprocess.run(
            [exe, "--input", str(src), "--output", str(dst), "--depth", "8"], capture_output=True, timeout=600
        )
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
    except Exception:  # noqa: BLE001 - trimesh raises on exactly planar input
        rt = float("nan")
    return ours, time.perf_counter() - t0, r, float(rt)


def group(name: str) -> str:
    if name.endswith("(synthetic)"):
        return "synthetic"
    return "gameassets" if name.startswith("gameassets/") else "shared"


def acceptance(meshes: dict, tmp: Path, n: int = 2_000_000) -> float:
    """The issue's check in full: plain Monte Carlo, 2M points, libigl on the ingest mesh."""
    from stages.geometry.winding import gwn

    print(
        f"\nacceptance: ok game assets vs plain Monte Carlo ({n:,} points, libigl; the mesh de-duplicated and "
        "oriented per body by trimesh)"
    )
    rng = np.random.default_rng(2)
    worst = 0.0
    for i, (name, mesh) in enumerate(meshes.items()):
        if group(name) != "gameassets":
            continue
        r = chain(mesh, tmp / f"acc{i}")
        if r["outcome"] != "ok":
            print(f"  {name[:44]:44s} {r['outcome']}: {r.get('err', '')[:100]}")
            continue
        mesh = mesh.copy()
        mesh.merge_vertices()
        mesh.update_faces(mesh.unique_faces())
        bodies = list(mesh.split(only_watertight=False, repair=False))
        for b in bodies:
            trimesh.repair.fix_normals(b, multibody=False)
        mesh = trimesh.util.concatenate(bodies)
        if r["watertight_cols"].get("sheet_area"):  # sheets bound no volume by definition (the flag), as in the test
            from stages.geometry.winding import OFFSET_REL, without_sheets

            mesh, _ = without_sheets(mesh, OFFSET_REL * float(np.linalg.norm(mesh.extents)))
        lo, hi = mesh.bounds
        t0 = time.perf_counter()
        inside = np.concatenate(
            [gwn(mesh.vertices, mesh.faces, rng.uniform(lo, hi, size=(n // 8, 3))) > 0.5 for _ in range(8)]
        )
        p = inside.mean()
        box = float(np.prod(hi - lo))
        est, se = box * p, box * np.sqrt(p * (1 - p) / n)
        v = r["metrics_cols"]["volume_raw"]
        worst = max(worst, abs(v / est - 1))
        print(f"  {name[:44]:44s} V={v:.6g} MC={est:.6g}±{se:.2g} ({v / est - 1:+.3%}) {time.perf_counter() - t0:.1f}s")
    print(f"  largest |V/MC - 1|: {worst:.3%}")
    return worst


def kits_main() -> None:
    from bench import kits as K
    from stages.metrics import MetricsConfig

    found = K.kits()
    if not found:
        print(f"(no kits under {K.SHARED}: set VOLSURF_SHARED_MESHES)")
        return
    defaults = {
        "max_sheet_share": watertight.WatertightConfig().max_sheet_share,
        "max_rel_diff": MetricsConfig().max_rel_diff,
        "max_volume_uncertainty": MetricsConfig().max_volume_uncertainty,
    }
    print(f"kits: {', '.join(f'{k} ({len(v)})' for k, v in found.items())}")
    t0 = time.perf_counter()
    rs = K.rows(found, with_reference="--mc2m" in sys.argv, any_key="--cached" in sys.argv)
    print(f"rows in {time.perf_counter() - t0:.0f} s (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    K.report(rs, defaults)
    K.rejected(rs, defaults)
    figs = Figures("bench/geometry.py --kits", "Geometry per kit: yield, label error, seconds")
    figs.note(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores at the end")
    steps_table(rs, figs)
    for kit in [*found, None]:
        xs = [r for r in rs if kit is None or r.get("kit") == kit]
        label = kit or "all kits"
        cpu = [K.cpu(r) for r in xs if r.get("seconds")]
        secs = [sum(r["seconds"].values()) for r in xs if r.get("seconds")]
        ok = sum(K.decide(r, defaults) == "ok" for r in xs)
        figs.add(f"{label}: yield", f"{ok}/{len(xs)}")
        if cpu:
            figs.add(f"{label}: median CPU s per asset (watertight + normalize + metrics)", float(np.median(cpu)), "s")
            figs.add(f"{label}: max CPU s per asset", float(np.max(cpu)), "s")
            figs.add(f"{label}: median wall s per asset (loaded machine)", float(np.median(secs)), "s")
            figs.add(f"{label}: max wall s per asset (loaded machine)", float(np.max(secs)), "s")
    open_mesh(figs)
    if "--peers" in sys.argv:
        figs = peers_main(found, rs, defaults, figs)
    figs.write(json_path())


#: The 300k-face open mesh of the speed acceptance: the generated ellipsoid cut open along two planes
#: (``synthetic()``; only the remesh tier closes it).
OPEN_MESH = "ellipsoid_327k_cut (synthetic)"


def open_mesh(figs) -> None:
    """The issue's 300k-face open mesh through watertight + normalize + metrics at the shipped settings
    (``kits.chain``): CPU seconds per stage, outcome, label, its stated uncertainty and the control-variate
    reference."""
    from bench import kits as K

    mesh = synthetic()[OPEN_MESH]
    with tempfile.TemporaryDirectory() as tmp:
        r = K.chain(mesh, Path(tmp))
    m = r.get("metrics") or {}
    cpu = K.cpu(r)
    err = abs(m["volume_raw"] / r["cv_volume"] - 1.0) if m.get("volume_raw") and r.get("cv_volume") else None
    print(
        f"\n300k-face open mesh ({OPEN_MESH}, {r['faces']:,} faces, open: {not mesh.is_watertight}): "
        f"{r['outcome']}, {cpu:.2f} CPU s ({', '.join(f'{k} {v:.2f}' for k, v in r['cpu_seconds'].items())}; "
        f"wall {sum(r['seconds'].values()):.2f} s)"
        + ("" if err is None else f", V {m['volume_raw']:.6g}, u {m['volume_uncertainty']:.3%}, error {err:.3%}")
    )
    figs.add(f"300k-face open mesh ({OPEN_MESH}, {r['faces']} faces): outcome", r["outcome"])
    figs.add(f"300k-face open mesh ({OPEN_MESH}): CPU s (watertight + normalize + metrics)", cpu, "s")
    figs.add(f"300k-face open mesh ({OPEN_MESH}): wall s (loaded machine)", sum(r["seconds"].values()), "s")
    if err is not None:
        figs.add(f"300k-face open mesh ({OPEN_MESH}): |V / V_ref - 1| (50k control variate)", f"{err:.3%}")


def peers_main(found: dict, rs: list[dict], defaults: dict, figs):
    """``--peers [--peers-sample N]``: the peers on every asset of every kit (the first N by name with
    ``--peers-sample``), beside volsurf's rows ``rs``; the figures go to ``--json`` with the kits'."""
    from bench import peers as P

    n = int(sys.argv[sys.argv.index("--peers-sample") + 1]) if "--peers-sample" in sys.argv else None
    if "--peers-timeout" in sys.argv:  # CPU seconds one peer may take on one asset
        P.PEER_TIMEOUT = float(sys.argv[sys.argv.index("--peers-timeout") + 1])
    jobs = int(sys.argv[sys.argv.index("--peers-jobs") + 1]) if "--peers-jobs" in sys.argv else 1
    sample = {k: v[:n] for k, v in found.items()} if n is not None else found
    gone = P.missing()
    for name, pkg in gone.items():
        print(f"peer {name!r} left out: its package {pkg} is not installed ({P.INSTALL}, or pip install {pkg})")
    names = [m for m in P.PEERS if m not in gone]
    out = Figures("bench/geometry.py", "Geometry per kit, peers side by side (watertight, normalize, metrics)")
    out.figures, out.notes = figs.figures, figs.notes
    if gone:
        out.note("peers left out (not installed): " + ", ".join(gone))
    print(f"\npeers ({', '.join(names) or 'none installed'}) on {sum(len(v) for v in sample.values())} assets")
    t0 = time.perf_counter()
    prs = P.peer_rows(sample, names, jobs=jobs)
    print(f"peers in {time.perf_counter() - t0:.0f} s on {jobs} job(s) (load average {os.getloadavg()[0]:.1f})")
    P.peer_table(prs, rs, defaults, names, out)
    out.note(
        f"peers: right = within {P.PEER_RIGHT:.0%} of the winding-number reference, wrong = an output more than "
        f"{P.PEER_WRONG:.0%} off (silent), no output = raised, timed out (over {P.PEER_TIMEOUT:g} CPU s) or "
        "empty; volsurf's no output = rejected with a reason; seconds: CPU seconds (all threads) and wall seconds "
        "of a peer's own call (in a child with one OpenMP/BLAS thread), of volsurf's watertight + normalize + "
        f"metrics (in the bench's process); {jobs} peer job(s); load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores at the end"
    )
    return out


def steps_table(rs: list[dict], figs) -> None:
    """Seconds per step (``bench/steps.py``, inclusive) summed over the assets, and the slowest assets' steps."""
    tot: dict[str, float] = {}
    for r in rs:
        for k, v in (r.get("steps") or {}).items():
            tot[k] = tot.get(k, 0.0) + v
    if not tot:
        return
    from bench.kits import cpu

    allsec = sum(cpu(r) for r in rs if r.get("seconds"))
    print(f"\nCPU seconds per step over all assets (inclusive; total watertight + normalize + metrics {allsec:.0f} s)")
    for k, v in sorted(tot.items(), key=lambda x: -x[1]):
        print(f"  {k:28s} {v:8.1f} s")
        figs.add(f"step {k}: CPU seconds over all assets", v, "s")
    print("slowest assets, their largest steps (CPU s)")
    for r in sorted(rs, key=lambda r: -cpu(r))[:8]:
        top = sorted((r.get("steps") or {}).items(), key=lambda x: -x[1])[:4]
        steps = ", ".join(f"{k} {v:.1f}" for k, v in top)
        print(f"  {r.get('kit', '')}/{r.get('asset', '')}: {cpu(r):.1f} s; {steps}")


def main() -> None:
    if "--kits" in sys.argv:
        kits_main()
        return
    quick = "--quick" in sys.argv
    out = json_path()
    figs = Figures("bench/geometry.py", "Geometry: watertight, normalize, metrics")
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
    print(
        f"ray backend: {'embree' if has_embree() else 'triangle'}; ManifoldPlus: "
        f"{exe or 'not on PATH (side-by-side skipped)'}"
    )
    old_cfg = watertight.WatertightConfig(remesh_sign="parity")
    print(
        f"{'mesh':44s} {'faces':>7s} | old (parity remesh): {'tier':>7s} {'wt s':>6s} {'all s':>6s} outcome"
        f" | new (winding remesh): {'tier':>7s} {'wt s':>6s} {'n+m s':>6s} {'all s':>6s} outcome"
    )
    per = {}
    totals = {"watertight": [], "nm": []}
    mp_rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, mesh) in enumerate(meshes.items()):
            o = chain(mesh, Path(tmp) / f"o{i}", old_cfg)
            r = chain(mesh, Path(tmp) / str(i))
            row = per.setdefault(group(name), {"old": [], "new": []})
            for key, x in (("old", o), ("new", r)):
                x["total"] = x["watertight"] + x.get("normalize", 0) + x.get("metrics", 0)
                row[key].append(x)
            tier = (r.get("watertight_cols") or {}).get("tier") or "-"
            otier = (o.get("watertight_cols") or {}).get("tier") or "-"
            nm = r.get("normalize", 0) + r.get("metrics", 0)
            totals["watertight"].append(r["watertight"])
            if "metrics" in r:
                totals["nm"].append(nm)
            print(
                f"{name[:44]:44s} {r['faces']:7d} | {otier:>7s} {o['watertight']:6.2f} {o['total']:6.2f} "
                f"{o['outcome'][:28]:28s} | {tier:>7s} {r['watertight']:6.2f} {nm:6.2f} {r['total']:6.2f} "
                f"{r['outcome']}"
            )
            if exe and not quick:
                wt = r.get("watertight_cols") or {}
                dt, vol = manifoldplus(mesh, exe)
                mp_rows.append((name, r["watertight"], dt, wt.get("volume_out"), vol))
        print("\nper group: yield (metrics ok), median and max seconds per asset (watertight + normalize + metrics)")
        for g, row in per.items():
            line = [f"  {g:10s} ({len(row['new'])} meshes)"]
            for key in ("old", "new"):
                xs = row[key]
                ok = sum(x["outcome"] == "ok" for x in xs)
                t = np.array([x["total"] for x in xs])
                w = np.array([x["watertight"] for x in xs])
                line.append(
                    f"{key}: yield {ok}/{len(xs)} ({ok / len(xs):.0%}), median {np.median(t):.2f} s, "
                    f"max {t.max():.2f} s (watertight median {np.median(w):.2f} s, max {w.max():.2f} s)"
                )
                label = f"{g} ({len(xs)} meshes), {'parity' if key == 'old' else 'winding'} remesh"
                figs.add(f"{label}: yield", f"{ok}/{len(xs)}")
                figs.add(f"{label}: median s per asset (watertight + normalize + metrics)", float(np.median(t)), "s")
                figs.add(f"{label}: max s per asset", float(t.max()), "s")
            print(" | ".join(line))
        if "--acceptance" in sys.argv:
            figs.add(
                "acceptance: largest |V / plain Monte Carlo - 1| of the ok game assets",
                f"{acceptance(meshes, Path(tmp)):.3%}",
            )
    print(
        f"\nmedian seconds: watertight {np.median(totals['watertight']):.3f}, normalize+metrics "
        f"{np.median(totals['nm']):.3f}"
    )
    figs.add("all meshes: median watertight", float(np.median(totals["watertight"])), "s")
    figs.add("all meshes: median normalize + metrics", float(np.median(totals["nm"])), "s")
    if mp_rows:
        print("\nManifoldPlus side by side (volume ratio to ours)")
        for name, ours, dt, v_ours, v_mp in mp_rows:
            ratio = (v_mp / v_ours) if (v_mp and v_ours) else float("nan")
            print(
                f"  {name[:44]:44s} ours {ours:6.2f}s  ManifoldPlus {dt:6.2f}s  speedup "
                f"x{dt / max(ours, 1e-9):6.1f}  V_mp/V_ours {ratio:.4f}"
            )
    print("\nbaselines in this command")
    for name in ("generic/ods_penguin.obj", "human/ods_human_man_smpl.obj", "torus_100k (synthetic)"):
        if name in meshes:
            ours, theirs, r, rt = sphere_baseline(meshes[name])
            print(
                f"  min sphere {name[:34]:34s} ours {ours:.3f}s r={r:.6f} | trimesh.nsphere {theirs:.3f}s r={rt:.6f} "
                f"(x{theirs / max(ours, 1e-9):.1f} slower, radius {rt / r - 1:+.3%})"
            )
            figs.add(f"min sphere {name}: ours", ours, "s")
            figs.add(f"min sphere {name}: trimesh.nsphere (baseline)", theirs, "s")
            figs.add(f"min sphere {name}: trimesh radius / ours - 1", f"{rt / r - 1:+.3%}")
    if has_embree():
        m = meshes["torus_100k (synthetic)"]
        t0 = time.perf_counter()
        ray_volume(m, backend="embree")
        te = time.perf_counter() - t0
        t0 = time.perf_counter()
        ray_volume(m, backend="triangle")
        tt = time.perf_counter() - t0
        print(f"  ray cross-check 100k faces: embree {te:.2f}s vs numpy triangle backend {tt:.2f}s (x{tt / te:.1f})")
        figs.add("ray cross-check 100k faces: Embree", te, "s")
        figs.add("ray cross-check 100k faces: numpy triangle backend (baseline)", tt, "s")
    figs.write(out)


if __name__ == "__main__":
    main()
