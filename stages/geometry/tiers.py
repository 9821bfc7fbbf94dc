"""The watertighting tiers: closed (as is), repair (small holes filled), remesh (the generalized-winding-number
solid, marching cubes) and ManifoldPlus; each turns (vertices, faces) into one closed mesh or raises
:class:`TierFailed` with the reason. The ``watertight`` stage (:mod:`stages.watertight`) tries them in order
and checks what they give against the definition."""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from stages.base import StageFailure
from stages.geometry import repair, winding, winding_grid
from stages.geometry.remesh import remesh
from stages.lazy import lazy

trimesh = lazy("trimesh")

#: Mean thickness 2V/A below this share of the bounding-box diagonal: a
#: zero-volume sheet, rejected ``flat``.
FLAT_REL = 1e-4
#: Remeshed bodies below this share of the largest body's volume are marching-cubes specks, dropped.
SPECK_SHARE = 1e-4
#: A tier's output fails when more than this share of the input surface is
#: far from it and outside it.
LOST_SHARE = 0.01
#: Surface points sampled each way for the two-sided input/output distance.
DISTANCE_SAMPLES = 20_000


class TierFailed(Exception):
    """A tier could not produce a verified mesh; the next one is tried."""


def verify(mesh: trimesh.Trimesh) -> str:
    """Empty string when ``mesh`` is a valid closed solid, else why not."""
    if len(mesh.faces) == 0:
        return "no faces"
    if not mesh.is_watertight:
        return "not watertight"
    if not mesh.is_winding_consistent:
        return "winding not consistent"
    if repair.to_manifold(mesh) is None:
        return "not a valid manifold (manifold3d)"
    if not mesh.volume > 0:
        return "volume not positive"
    return ""


def is_flat(mesh: trimesh.Trimesh) -> bool:
    diag = float(np.linalg.norm(mesh.extents))
    return 2.0 * abs(float(mesh.volume)) / max(float(mesh.area), 1e-300) < FLAT_REL * diag


def _finish(asm: repair.Assembly, cfg, extra_solids=()) -> tuple[trimesh.Trimesh, dict]:
    solids = [b.mesh for b in asm.solids] + list(extra_solids)
    cavities = [b.mesh for b in asm.cavities] if cfg.cavities == "keep" else []
    out, overlapping, err = repair.combine(solids, cavities)
    if out is None:
        raise TierFailed(err)
    return out, {"overlapping": overlapping, "cavities": len(asm.cavities), "holes_filled": asm.holes_filled}


def tier_closed(v, f, cfg, rng):
    if not repair.cleaned(v, f)[0].is_watertight:  # an open body: no need to split (0.3 s on 300k faces)
        raise TierFailed("open bodies (edges with one face)")
    asm = repair.assemble(v, f, repair=False)
    if asm.open or asm.duplicate_removed:
        raise TierFailed(f"{len(asm.open)} open or inverted bodies, {asm.duplicate_removed} duplicate faces")
    return _finish(asm, cfg)


def tier_repair(v, f, cfg, rng):
    asm = repair.assemble(v, f, repair=True, debris_area_share=cfg.debris_area_share)
    if asm.open:
        raise TierFailed(f"{len(asm.open)} bodies still open after light repair")
    out, info = _finish(asm, cfg)
    return out, {**info, "debris_dropped": asm.debris_dropped}


class NoSolid(TierFailed):
    """The input bounds no volume at all (no point has winding number above 1/2)."""


def tier_remesh(v, f, cfg, rng, fill: bool = True):
    if cfg.remesh_sign == "parity":
        return _remesh_parity(v, f, cfg, rng)
    # no debris dropped: small open parts are classified like the rest (a
    # decal is a sheet, a small open box still bounds its volume); ``fill``
    # False: no hole fan-filled, every open part left to the winding field
    asm = repair.assemble(v, f, repair=True, debris_area_share=0.0, fill=fill)
    closed = [b.mesh for b in asm.solids] + ([b.mesh for b in asm.cavities] if cfg.cavities == "keep" else [])
    info = {
        "solid_method": "winding",
        "debris_dropped": asm.debris_dropped,
        "parts_flipped": 0,
        "sheet_area": 0.0,
        "internal_area": 0.0,
        "fan_filled": bool(asm.holes_filled),
    }
    if not asm.open:
        out, base = _finish(asm, cfg)
        return out, {**base, **info}
    parts = [b.mesh for b in asm.open]
    bounds = np.array([b.bounds for b in parts + closed])
    diag = float(np.linalg.norm(bounds[:, 1].max(axis=0) - bounds[:, 0].min(axis=0))) or 1.0
    eps = winding.OFFSET_REL * diag
    part_sides: list = []
    info["parts_flipped"] = winding.orient_parts(parts, eps, part_sides)
    soup = joined(parts)
    # the open parts' winding numbers at their face samples (one unflipped part: as orient_parts
    # measured them), then the closed parts' added
    own = part_sides[0] if len(parts) == 1 and part_sides[0] is not None else winding.side_winding(soup, eps)
    if closed:
        allc = joined(closed)
        back, front = winding.face_samples(soup, eps)
        extra_w = winding.gwn(allc.vertices, allc.faces, np.concatenate([back.reshape(-1, 3), front.reshape(-1, 3)]))
        extra_w = extra_w.reshape(2, len(soup.faces), -1)
        sides = (own[0] + extra_w[0], own[1] + extra_w[1])
    else:
        sides = own
    # sheets bound no volume: they leave the field, and the surface the output must not lose
    kept, cls = winding.without_sheets(soup, eps, sides=sides)
    info["sheet_area"] = float(soup.area_faces[cls == winding.SHEET].sum())
    info["internal_area"] = float(soup.area_faces[cls == winding.INTERNAL].sum())
    info["check_surface"] = joined(closed + ([kept] if len(kept.faces) else []))
    extra, res = [], None
    if len(kept.faces):
        if (cls == winding.SHEET).any():
            soup = kept
            own = winding.side_winding(soup, eps)
        bounding = winding.classify_faces(*own) == winding.BOUNDARY
        m, rinfo = winding_grid.winding_remesh(
            soup,
            bounding,
            cfg.remesh_resolution,
            cfg.remesh_max_resolution,
            cfg.remesh_min_cells_across,
            seed=int(rng.integers(1 << 31)),
            backend=cfg.ray_backend,
        )
        res = rinfo["resolution"]
        if m is not None:
            extra = _closed_bodies(m)
    if not extra and not asm.solids:
        raise NoSolid("no point has winding number above 1/2: the input bounds no volume (a sheet or a soup of sheets)")
    out, base = _finish(asm, cfg, extra)
    return out, {**base, **info, "remesh_resolution": res}


def joined(meshes: list) -> trimesh.Trimesh:
    """One mesh of several (the mesh itself when there is one: no copy of a large mesh, its caches kept)."""
    return meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)


def _closed_bodies(m) -> list:
    """The closed, positive bodies of a marching-cubes output, less specks below
    ``SPECK_SHARE`` of the largest body's volume."""
    bodies = [p for p in repair.split_bodies(m) if p.is_watertight and p.volume > 0]
    if not bodies:
        return []
    keep = max(p.volume for p in bodies) * SPECK_SHARE
    return [p for p in bodies if p.volume >= keep]


def _remesh_parity(v, f, cfg, rng):
    asm = repair.assemble(v, f, repair=True, debris_area_share=cfg.debris_area_share)
    extra, res = [], None
    if asm.open:
        soup = trimesh.util.concatenate([b.mesh for b in asm.open])
        try:
            m, rinfo = remesh(
                soup,
                cfg.remesh_resolution,
                cfg.remesh_max_resolution,
                cfg.remesh_min_cells_across,
                seed=int(rng.integers(1 << 31)),
                backend=cfg.ray_backend,
            )
        except ValueError as exc:
            raise TierFailed(str(exc)) from exc
        res = rinfo["resolution"]
        extra = _closed_bodies(m)
        if not extra:
            raise TierFailed("remesh produced no closed body")
    out, info = _finish(asm, cfg, extra)
    return out, {**info, "debris_dropped": asm.debris_dropped, "remesh_resolution": res, "solid_method": "parity"}


def tier_manifoldplus(v, f, cfg, rng):
    exe = shutil.which(cfg.manifoldplus_bin)
    if exe is None:
        raise StageFailure(
            "manifoldplus_missing",
            f"ManifoldPlus binary {cfg.manifoldplus_bin!r} not on PATH: build it from "
            "https://github.com/hjwdzh/ManifoldPlus and set watertight.manifoldplus_bin, or drop 'manifoldplus' "
            "from watertight.tiers",
        )
    with tempfile.TemporaryDirectory(prefix="volsurf-mp-") as tmp:
        src, dst = Path(tmp) / "in.obj", Path(tmp) / "out.obj"
        trimesh.Trimesh(v, f, process=False).export(src)
        proc = subprocess.run(
            [exe, "--input", str(src), "--output", str(dst), "--depth", str(cfg.manifoldplus_depth)],
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0 or not dst.exists():
            raise TierFailed(f"ManifoldPlus exit {proc.returncode}: {proc.stderr[-1500:]}")
        out = trimesh.load(dst, force="mesh", process=True)
    if out.volume < 0:
        out.invert()
    return out, {}


TIER_FUNCS = {"closed": tier_closed, "repair": tier_repair, "remesh": tier_remesh, "manifoldplus": tier_manifoldplus}


def surface_distance(a: trimesh.Trimesh, b: trimesh.Trimesh, rng, tol: float, n: int = DISTANCE_SAMPLES):
    """Sampled distances between input ``a`` and output ``b``.

    Returns (mean two-sided, max two-sided, lost share, median b-to-a).
    ``lost share`` is the share of input samples farther than ``tol`` from
    the output *and outside it*: input surface that the output dropped.
    Input surface inside the output (the shared walls of united parts, a
    filled cavity) is not lost. A filled hole is far from the input, so the
    output-to-input side is judged by its median.
    """
    from scipy.spatial import cKDTree

    seed = int(rng.integers(1 << 31))
    pa_, _ = trimesh.sample.sample_surface(a, n, seed=seed)
    pb, _ = trimesh.sample.sample_surface(b, n, seed=seed + 1)
    da = cKDTree(np.concatenate([pb, b.vertices])).query(pa_)[0]
    db = cKDTree(np.concatenate([pa_, a.vertices])).query(pb)[0]
    far = np.flatnonzero(da > tol)
    lost = 0.0
    if len(far):
        # sample-to-sample distance overestimates; measure the candidates exactly
        exact = winding_grid.point_distance(pa_[far], b.vertices, b.faces)  # libigl's AABB tree
        far = far[exact > tol]
        if len(far):
            # outside by the winding number: trimesh's ray-based contains() was
            # wrong for up to a quarter of such points on united game assets
            lost = float((winding.gwn(b.vertices, b.faces, pa_[far]) <= winding.INSIDE).sum() / len(pa_))
    d = np.concatenate([da, db])
    return float(d.mean()), float(d.max()), lost, float(np.median(db))
