"""Per-kit yield, reasons and label error; leave-one-kit-out threshold choice (issue 20).

A *kit* is a folder of the shared meshes: ``gameassets/`` and each
subfolder of ``objaverse_like/``. Every asset runs watertight -> normalize ->
metrics once, with the rejections that a threshold decides *measured but not
applied* (the thresholds are set wide open), so every threshold can then be
swept offline on the recorded rows. Each ok label is compared with the
definition's own Monte-Carlo estimate: 2M uniform points over the bounding
box, libigl's winding number of the ingest mesh, oriented and less its
sheets (``winding.oriented_source``), with its standard error.

Leave-one-kit-out: for each kit, a threshold is chosen on the *other* kits
(the most permissive value whose ok labels all lie within 1% of the
reference), and the yield that value gives on the held-out kit is reported.

Used by ``bench/geometry.py --kits``; ``rows()`` is cached in ``out/`` keyed
by the code's content, so a re-run only re-sweeps.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.steps import timed  # noqa: E402
from stages import artifacts as art  # noqa: E402
from stages import metrics, normalize, watertight  # noqa: E402
from stages.base import AssetInput, Rejected  # noqa: E402
from stages.geometry import winding  # noqa: E402
from stages.ingest import MESH_ARTIFACT  # noqa: E402

#: The shared meshes: ../shared/meshes beside the repository, or $VOLSURF_SHARED_MESHES.
SHARED = Path(os.environ.get("VOLSURF_SHARED_MESHES", ROOT.parent / "shared" / "meshes"))
KIT_ROOTS = ("gameassets", "objaverse_like")
SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
#: Monte-Carlo points of the reference (the issue's 2M), in chunks.
MC_POINTS = 2_000_000
MC_CHUNK = 250_000
#: Points of the control-variate reference computed for every ok asset (fast; the 2M plain one is --mc2m).
CV_POINTS = 50_000
#: A label that moves by more than this when the sheets stay in the winding field rests on how they are
#: set aside (the issue's decoration set moved 10.4%; sub-percent shifts are the sheets' own near field).
FRAGILE_TOL = 0.05
#: Relative round-off allowed on top of a stated uncertainty (a closed tier's 0 is exact to this).
ROUNDOFF = 1e-9
#: The label-error bound of the acceptance: an ok label more than this off the reference is wrong.
LABEL_TOL = 0.01
CACHE = ROOT / "out" / "bench_kits.json"
#: The rows' own format, in their cache key (2: CPU seconds per stage beside the wall seconds; 3: steps in CPU s).
ROWS_VERSION = 3
#: The references, keyed by the asset's bytes and REFERENCE_VERSION (bump it when
#: ``winding.oriented_source`` or the sheet classification changes).
REFERENCE_VERSION = 2  # 2: the definition ends at its own box (sheets aside), not the box with them
REF_CACHE = ROOT / "out" / "bench_kits_reference.json"


def kits(shared: Path = SHARED) -> dict[str, list[Path]]:
    """{kit: asset paths}: a kit root's own files form one kit, each subfolder another."""
    out: dict[str, list[Path]] = {}
    for root in KIT_ROOTS:
        base = shared / root
        if not base.is_dir():
            continue
        own = sorted(p for p in base.iterdir() if p.is_file() and p.suffix.lower() in SUFFIXES)
        if own:
            out[root] = own
        for sub in sorted(p for p in base.iterdir() if p.is_dir()):
            files = sorted(p for p in sub.rglob("*") if p.suffix.lower() in SUFFIXES)
            if files:
                out[f"{root}/{sub.name}"] = files
    return out


def load(path: Path) -> trimesh.Trimesh | None:
    """The ingest stage's merge: every triangle geometry in world frame, concatenated."""
    scene = trimesh.load(path, force="scene", process=False)
    meshes = [g for g in scene.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
    return trimesh.util.concatenate(meshes) if meshes else None


def open_configs():
    """The stage configs with every threshold-decided rejection measured but not applied."""
    return (
        watertight.WatertightConfig(**_open_wt()),
        normalize.NormalizeConfig(),
        metrics.MetricsConfig(**_open_metrics()),
    )


def _open_wt() -> dict:
    names = {f for f in watertight.WatertightConfig.__dataclass_fields__}
    return {"max_sheet_share": 1.0} if "max_sheet_share" in names else {}


def _open_metrics() -> dict:
    names = {f for f in metrics.MetricsConfig.__dataclass_fields__}
    return {n: 1e9 for n in ("max_rel_diff", "max_volume_uncertainty") if n in names}


def chain(mesh: trimesh.Trimesh, tmp: Path, cfgs=None, seed: int = 0) -> dict:
    """watertight -> normalize -> metrics on ``mesh``: seconds per stage (wall, and CPU: this process, all its
    threads), outcome, the rows."""
    rng = np.random.default_rng(seed)
    d = {"ingest": tmp / "ingest"}
    d["ingest"].mkdir(parents=True, exist_ok=True)
    art.write_mesh(d["ingest"] / MESH_ARTIFACT, np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))
    rows: dict = {"ingest": {"bodies": None}}
    cfgs = cfgs or (watertight.WatertightConfig(), normalize.NormalizeConfig(), metrics.MetricsConfig())
    out: dict = {"faces": len(mesh.faces), "outcome": "ok", "seconds": {}, "cpu_seconds": {}, "steps": {}}
    with timed(out["steps"]):  # the reference below is not the stages' time
        _chain_stages(cfgs, rng, d, tmp, rows, out)
    if out["outcome"] == "ok":
        v, f = art.read_mesh(d["watertight"] / watertight.ARTIFACT)
        out.update(reference_cv(mesh, trimesh.Trimesh(v, f, process=False)))
    return out


def _chain_stages(cfgs, rng, d: dict, tmp: Path, rows: dict, out: dict) -> None:
    for name, mod, cfg in (
        ("watertight", watertight, cfgs[0]),
        ("normalize", normalize, cfgs[1]),
        ("metrics", metrics, cfgs[2]),
    ):
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            res = mod.run(AssetInput("b", dict(rows), dict(d)), cfg, rng)
        except Rejected as exc:
            out["seconds"][name] = time.perf_counter() - t0
            out["cpu_seconds"][name] = time.process_time() - c0
            out["outcome"] = f"{name}: {exc.reason}"
            out["reason"] = exc.reason
            out["message"] = exc.message
            out[name] = _plain(exc.columns)
            return
        out["seconds"][name] = time.perf_counter() - t0
        out["cpu_seconds"][name] = time.process_time() - c0
        d[name] = tmp / name
        d[name].mkdir(exist_ok=True)
        for fname, writer in res.artifacts.items():
            writer(d[name] / fname)
        rows[name] = res.columns
        out[name] = _plain(res.columns)


def reference_cv(mesh: trimesh.Trimesh, out: trimesh.Trimesh, n: int = CV_POINTS, seed: int = 3) -> dict:
    """The definition's volume with the output as control variate: the output's
    volume plus the sampled difference of the two indicators (``n`` uniform
    points over the union of the boxes), so its standard error is that of the
    (small) region where they disagree; at the same points, the difference with
    the source's sheets kept (how much the label depends on setting them aside)."""
    osrc, _ = winding.oriented_source(mesh.vertices, mesh.faces, sheets=True)
    full, _ = winding.oriented_source(mesh.vertices, mesh.faces, sheets=False)
    lo = np.minimum(full.bounds[0], out.bounds[0])
    hi = np.maximum(full.bounds[1], out.bounds[1])
    box = float(np.prod(hi - lo))
    q = np.random.default_rng(seed).uniform(lo, hi, size=(n, 3))
    w_out = winding.gwn(out.vertices, out.faces, q) > winding.INSIDE
    x = _solid(osrc, q).astype(float) - w_out
    res = {"cv_volume": float(out.volume) + box * float(x.mean()), "cv_stderr": box * float(x.std(ddof=1)) / np.sqrt(n)}
    if len(full.faces) != len(osrc.faces):
        y = _solid(full, q).astype(float) - w_out
        res["cv_volume_with_sheets"] = float(out.volume) + box * float(y.mean())
    else:
        res["cv_volume_with_sheets"] = res["cv_volume"]
    return res


def _solid(mesh: trimesh.Trimesh, q: np.ndarray) -> np.ndarray:
    """w > 1/2 at ``q``, and inside the mesh's own bounding box: the definition ends there (the stage's
    check and grid clip the same way; w can exceed 1/2 past the box, before the mouth of open parts)."""
    return (winding.gwn(mesh.vertices, mesh.faces, q) > winding.INSIDE) & (
        (q >= mesh.vertices.min(axis=0)) & (q <= mesh.vertices.max(axis=0))
    ).all(axis=1)


def cpu(row: dict) -> float:
    """CPU seconds of watertight + normalize + metrics (this process, all threads): the speed figure; the wall
    seconds of rows cached before CPU seconds were recorded."""
    return float(sum((row.get("cpu_seconds") or row.get("seconds") or {}).values()))


def _plain(cols: dict) -> dict:
    out = {}
    for k, v in cols.items():
        if isinstance(v, (np.floating, np.integer, np.bool_)):
            v = v.item()
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        if isinstance(v, (int, float, str, bool, list, tuple)) or v is None:
            out[k] = v
    return out


def reference(mesh: trimesh.Trimesh, n: int = MC_POINTS, seed: int = 2) -> dict:
    """The definition's volume by plain Monte Carlo: ``n`` uniform points over
    the bounding box, the winding number of the oriented source less its
    sheets (and, at the same points, with its sheets kept: how much the label
    depends on setting them aside)."""
    osrc, _ = winding.oriented_source(mesh.vertices, mesh.faces, sheets=True)
    full, _ = winding.oriented_source(mesh.vertices, mesh.faces, sheets=False)
    lo, hi = full.bounds
    box = float(np.prod(hi - lo))
    rng = np.random.default_rng(seed)
    k_def = k_all = 0
    t0 = time.perf_counter()
    for a in range(0, n, MC_CHUNK):
        q = rng.uniform(lo, hi, size=(min(MC_CHUNK, n - a), 3))
        k_def += int(_solid(osrc, q).sum())
        if len(osrc.faces) != len(full.faces):
            k_all += int(_solid(full, q).sum())
    if len(osrc.faces) == len(full.faces):
        k_all = k_def
    p, pa_ = k_def / n, k_all / n
    return {
        "mc_volume": box * p,
        "mc_stderr": box * float(np.sqrt(max(p * (1 - p), 1.0 / n) / n)),
        "mc_volume_with_sheets": box * pa_,
        "mc_seconds": time.perf_counter() - t0,
    }


def _code_key() -> str:
    h = hashlib.blake2b(digest_size=8)
    for p in sorted((ROOT / "stages").rglob("*.py")):
        h.update(p.read_bytes())
    h.update(f"{CV_POINTS} {ROWS_VERSION}".encode())
    return h.hexdigest()


def _ref_key(path: Path) -> str:
    h = hashlib.blake2b(path.read_bytes(), digest_size=8)
    h.update(f"{MC_POINTS} {REFERENCE_VERSION}".encode())
    return h.hexdigest()


def rows(
    kit_paths: dict[str, list[Path]], with_reference: bool = False, log=print, any_key: bool = False
) -> list[dict]:
    """One row per asset (open thresholds, reference volume), cached by the code's content (``any_key``:
    the cached rows whatever the code)."""
    key = _code_key()
    cache = {}
    if CACHE.exists():
        try:
            cache = json.loads(CACHE.read_text())
        except ValueError:
            cache = {}
    if any_key and cache.get("rows"):
        key = cache["key"]
    if cache.get("key") != key:
        cache = {"key": key, "rows": {}}
    refs = json.loads(REF_CACHE.read_text()) if REF_CACHE.exists() else {}
    out = []
    cfgs = open_configs()
    with tempfile.TemporaryDirectory() as tmp:
        for kit, paths in kit_paths.items():
            for i, p in enumerate(paths):
                name = f"{kit}/{p.name}"
                row = cache["rows"].get(name)
                rkey = _ref_key(p)
                ref_ = refs.get(rkey)
                if row is None or (with_reference and ref_ is None):
                    mesh = load(p)
                    if row is None:
                        if mesh is None:
                            row = {
                                "outcome": "ingest: no_triangles",
                                "reason": "no_triangles",
                                "faces": 0,
                                "seconds": {},
                            }
                        else:
                            row = chain(mesh, Path(tmp) / f"{kit.replace('/', '_')}{i}", cfgs)
                        row.update(kit=kit, asset=p.name)
                        cache["rows"][name] = row
                    if with_reference and ref_ is None and mesh is not None and row["outcome"] == "ok":
                        ref_ = refs[rkey] = reference(mesh)
                    CACHE.parent.mkdir(exist_ok=True)
                    CACHE.write_text(json.dumps(cache))
                    REF_CACHE.write_text(json.dumps(refs))
                    log(f"  {name[:60]:60s} {row['outcome']:34s} {sum(row['seconds'].values()):6.2f}s")
                out.append({**row, **((ref_ or {}) if with_reference else {})})
    return out


# ---- thresholds, swept offline on the rows -------------------------------------------------------------


def ref(row: dict) -> tuple[float, float] | None:
    """(reference volume, its standard error): the 2M-point plain Monte Carlo where computed, else the
    control-variate one."""
    if row.get("mc_volume"):
        return row["mc_volume"], row["mc_stderr"]
    if row.get("cv_volume"):
        return row["cv_volume"], row["cv_stderr"]
    return None


def label_error(row: dict) -> float | None:
    """|V / V_ref - 1| of a row that reached metrics (None without a reference)."""
    m = row.get("metrics") or {}
    r = ref(row)
    if r is None or not m.get("volume_raw"):
        return None
    return abs(m["volume_raw"] / r[0] - 1.0)


def sheet_dependence(row: dict) -> float:
    """|V_def / V_with_sheets - 1|: how much the label moves when the sheets are kept in the field."""
    if not row.get("cv_volume_with_sheets") or not row.get("cv_volume"):
        return 0.0
    return abs(row["cv_volume"] / row["cv_volume_with_sheets"] - 1.0)


def decide(row: dict, th: dict) -> str:
    """The outcome of a row under thresholds ``th`` (the open run's outcome when it was rejected)."""
    if row["outcome"] != "ok":
        return row.get("reason") or row["outcome"]
    wt, m = row.get("watertight") or {}, row.get("metrics") or {}
    if "max_sheet_share" in th and (wt.get("sheet_area_share") or 0.0) > th["max_sheet_share"]:
        return "sheets"
    if "max_rel_diff" in th and (m.get("volume_rel_diff") or 0.0) > th["max_rel_diff"]:
        return "crosscheck_mismatch"
    if "max_volume_uncertainty" in th and (m.get("volume_uncertainty") or 0.0) > th["max_volume_uncertainty"]:
        return "crosscheck_mismatch"
    return "ok"


def is_bad(row: dict) -> bool:
    """An ok label that is wrong (more than LABEL_TOL off the reference) or fragile (moves by more than
    FRAGILE_TOL when the sheets stay in the field: it rests on how they are set aside)."""
    return (label_error(row) or 0.0) > LABEL_TOL or sheet_dependence(row) > FRAGILE_TOL


def score(rs: list[dict], th: dict) -> tuple[float, int, int]:
    """(yield, ok labels, ok labels that are wrong or fragile: ``is_bad``)."""
    ok = [r for r in rs if decide(r, th) == "ok"]
    bad = sum(is_bad(r) for r in ok)
    return (len(ok) / len(rs) if rs else 0.0), len(ok), bad


def choose(rs: list[dict], fixed: dict) -> dict:
    """The thresholds of SWEEPS, jointly over their grids (ascending: strictest first): the fewest wrong
    or fragile labels (``is_bad``) first, then the highest yield; ties go to the more permissive values."""
    import itertools

    names = list(SWEEPS)
    best, best_key = None, None
    for combo in itertools.product(*(SWEEPS[n][0] for n in names)):
        th = {**fixed, **dict(zip(names, combo, strict=False))}
        y, _, bad = score(rs, th)
        key = (-bad, round(y, 12))
        if best_key is None or key >= best_key:
            best, best_key = th, key
    return best


#: Thresholds swept by leave-one-kit-out, with their grids and the shipped default's config path.
SWEEPS = {
    "max_sheet_share": (
        [0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0],
        "watertight.max_sheet_share",
    ),
    "max_rel_diff": ([0.005, 0.01, 0.02, 0.03, 0.05, 0.1, 1e9], "metrics.max_rel_diff"),
}


def loko(rs: list[dict], defaults: dict) -> tuple[list[tuple], dict]:
    """Leave-one-kit-out: per kit, each threshold chosen on the other kits (the others at their defaults).

    Returns (rows: kit, assets, chosen thresholds, held-out yield, yield at the defaults) and the
    thresholds chosen on all kits together."""
    names = sorted({r["kit"] for r in rs})
    table = []
    for k in names:
        train = [r for r in rs if r["kit"] != k]
        test = [r for r in rs if r["kit"] == k]
        th = choose(train, defaults)
        y, _ok, bad = score(test, th)
        yd, _, badd = score(test, defaults)
        table.append((k, len(test), {n: th[n] for n in SWEEPS}, y, bad, yd, badd))
    th_all = choose(rs, defaults)
    return table, th_all


def report(rs: list[dict], defaults: dict, log=print) -> None:
    """Per kit: yield, reasons, label error; then the leave-one-kit-out table."""
    from collections import Counter

    log(f"\nper kit at the shipped defaults {defaults} (label error: |V/V_MC - 1|, 2M-point reference)")
    log(
        f"  {'kit':32s} {'n':>3s} {'ok':>4s} {'yield':>6s} {'err med':>8s} {'err max':>8s} {'>1%':>4s}"
        f" {'frag':>4s} {'cal':>5s} {'CPU s med':>9s} {'max':>6s}  reasons"
    )
    for k in sorted({r["kit"] for r in rs}):
        xs = [r for r in rs if r["kit"] == k]
        outs = [decide(r, defaults) for r in xs]
        ok = [r for r, o in zip(xs, outs, strict=False) if o == "ok"]
        errs = [e for e in (label_error(r) for r in ok) if e is not None]
        cal = [calibrated(r) for r in ok]
        cal = [c for c in cal if c is not None]
        secs = [cpu(r) for r in xs if r["seconds"]]
        reasons = Counter(o for o in outs if o != "ok")
        log(
            f"  {k:32s} {len(xs):3d} {len(ok):4d} {len(ok) / len(xs):6.0%} "
            f"{np.median(errs) if errs else float('nan'):8.3%} {max(errs) if errs else float('nan'):8.3%} "
            f"{sum(e > LABEL_TOL for e in errs):4d} {sum(sheet_dependence(r) > FRAGILE_TOL for r in ok):4d} "
            f"{np.mean(cal) if cal else float('nan'):5.0%} "
            f"{np.median(secs):9.2f} {max(secs):6.2f}  {dict(reasons)}"
        )
    table, th_all = loko(rs, defaults)
    log(
        "\nleave-one-kit-out: thresholds chosen on the other kits (fewest wrong or fragile ok labels, then "
        "the highest yield)"
    )
    log(
        f"  {'held-out kit':32s} {'n':>3s} {'chosen':40s} {'yield':>6s} {'>1%':>4s} | at defaults {'yield':>6s} "
        f"{'>1%':>4s}"
    )
    for k, n, th, y, bad, yd, badd in table:
        ths = ", ".join(f"{a}={b:g}" for a, b in th.items())
        log(f"  {k:32s} {n:3d} {ths:40s} {y:6.0%} {bad:4d} |             {yd:6.0%} {badd:4d}")
    log(f"  chosen on all kits together: {', '.join(f'{a}={th_all[a]:g}' for a in SWEEPS)}")


def calibrated(row: dict) -> bool | None:
    """The label's error against the reference within its stated uncertainty (plus the reference's
    two standard errors); None without a reference or an uncertainty."""
    m = row.get("metrics") or {}
    u = m.get("volume_uncertainty")
    r = ref(row)
    if u is None or r is None:
        return None
    err = abs(m["volume_raw"] - r[0])
    return bool(err <= (u + ROUNDOFF) * abs(m["volume_raw"]) + 2.0 * r[1])


def rejected(rs: list[dict], defaults: dict, log=print) -> None:
    """Every asset not ok at the defaults, with its reason and the measured property behind it."""
    log("\nstill rejected at the defaults, with the measured property")
    for r in rs:
        o = decide(r, defaults)
        if o == "ok":
            continue
        wt, m = r.get("watertight") or {}, r.get("metrics") or {}
        prop = {
            "sheets": f"sheet_area_share {wt.get('sheet_area_share', float('nan')):.3f}",
            "crosscheck_mismatch": f"volume_rel_diff {m.get('volume_rel_diff', float('nan')):.4f}, "
            f"volume_uncertainty {m.get('volume_uncertainty', float('nan')):.4f}",
        }.get(o, (r.get("message") or "")[:150])
        log(f"  {r['kit'] + '/' + r['asset']:70s} {o:22s} {prop}")
