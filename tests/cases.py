"""Synthetic meshes with known answers for the geometry stages.

Each case is (vertices, faces, expected volume or None, expected rejection
reason or None); expected values are the exact values of the intact
tessellation (or of the ideal shape where the test says so).
"""

from __future__ import annotations

import math

import numpy as np
import trimesh


def _sphere(r=1.0, center=(0, 0, 0), sub=5):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    m.apply_translation(center)
    return m


def _drop(mesh, keep):
    m = mesh.copy()
    m.update_faces(keep)
    m.remove_unreferenced_vertices()
    return m


def lens_volume(r: float, d: float) -> float:
    """Volume shared by two spheres of radius r whose centers are d apart."""
    return math.pi * (4 * r + d) * (2 * r - d) ** 2 / 12


def cases(seed: int = 0) -> dict:
    """name -> dict(mesh=Trimesh, volume=float|None, reason=str|None, cavities=str)."""
    rng = np.random.default_rng(seed)
    s = _sphere()
    out = {}
    out["sphere"] = dict(mesh=s, volume=s.volume)
    t = trimesh.creation.torus(1.0, 0.35, major_sections=128, minor_sections=64)
    out["torus"] = dict(mesh=t, volume=t.volume)
    b = trimesh.creation.box([1.0, 0.7, 0.4])
    out["box"] = dict(mesh=b, volume=b.volume)
    for pct in (1, 5):
        keep = rng.uniform(size=len(s.faces)) > pct / 100
        out[f"sphere_holes_{pct}pct"] = dict(mesh=_drop(s, keep), volume=s.volume)
    # remove a cap holding 3% of the area: the faces above the plane z = 1 - 0.06
    z = s.triangles_center[:, 2]
    out["sphere_cap_removed"] = dict(mesh=_drop(s, z < 1 - 0.06), volume=s.volume)
    tb = trimesh.creation.box([1.0, 1.0, 1.0])
    out["box_open_top"] = dict(mesh=_drop(tb, tb.face_normals[:, 2] < 0.5), volume=1.0)
    cyl = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=128)
    out["cup_open_top"] = dict(mesh=_drop(cyl, cyl.face_normals[:, 2] < 0.5), volume=cyl.volume)
    f = s.faces.copy()
    dup = f[rng.choice(len(f), len(f) // 20, replace=False)]
    f = np.concatenate([f, dup])
    flip = rng.uniform(size=len(f)) < 0.2
    f[flip] = f[flip][:, ::-1]
    out["sphere_dup_flipped"] = dict(mesh=trimesh.Trimesh(s.vertices, f, process=False), volume=s.volume)
    tris = rng.uniform(-0.02, 0.02, size=(20, 3, 3)) + rng.uniform(3, 5, size=(20, 1, 3))
    debris = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(60).reshape(-1, 3), process=False)
    out["sphere_debris"] = dict(mesh=trimesh.util.concatenate([s, debris]), volume=s.volume)
    soup = trimesh.Trimesh(
        s.vertices[s.faces].reshape(-1, 3), np.arange(3 * len(s.faces)).reshape(-1, 3), process=False
    )
    out["sphere_soup"] = dict(mesh=soup, volume=s.volume)
    inner = _sphere(0.5)
    inner.invert()
    shell = trimesh.util.concatenate([s, inner])
    out["hollow_keep"] = dict(mesh=shell, volume=s.volume + inner.volume, cavities="keep")
    out["hollow_fill"] = dict(mesh=shell, volume=s.volume, cavities="fill")
    plate = trimesh.creation.box([1.0, 1.0, 0.02])
    out["thin_plate"] = dict(mesh=plate, volume=0.02)
    two = trimesh.util.concatenate([s, _sphere(0.6, (3, 0, 0))])
    out["two_bodies"] = dict(mesh=two, volume=s.volume + _sphere(0.6).volume)
    a, c = _sphere(), _sphere(1.0, (1.0, 0, 0))
    ideal = 2 * (4 / 3) * math.pi - lens_volume(1.0, 1.0)
    out["overlapping"] = dict(mesh=trimesh.util.concatenate([a, c]), volume=ideal * s.volume / (4 / 3 * math.pi))
    sheet = trimesh.creation.box([1.0, 1.0, 1.0])
    sheet = _drop(sheet, sheet.face_normals[:, 2] > 0.5)
    out["open_sheet"] = dict(mesh=sheet, volume=None, reason="flat")
    return out
