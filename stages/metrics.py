"""Stage ``metrics``: ground-truth volume and area, with a ray-cast cross-check.

On the normalized watertight mesh (x' = (x - center) * scale): signed volume
(sum over triangles of v0 . (v1 x v2) / 6, outward winding) and area (sum of
triangle areas); raw values divide by scale**3 and scale**2.

Cross-check: the ray-cast volume of the *original* ingest mesh (holes,
flips, overlaps and all), normalized the same way, along its three
principal axes (``stages.geometry.raycast``). Both parity and winding
counts are recorded; the one compared is ``winding`` when the source's
winding is consistent (it handles overlapping parts) and ``parity``
otherwise (it ignores flipped faces). An axis whose rays are mostly invalid
(through holes) is left out of the median. Where the watertight solid is the
generalized winding number's (``solid_method = winding``), or where fewer
than two axes are left, the compared estimate is ``gwn`` instead: a
Monte-Carlo estimate of the volume where the winding number of the
(oriented) source exceeds 1/2, with libigl directly (no grid, no marching
cubes), sampled as the watertight volume plus the sampled difference of the
two indicators so its standard error is small. Above ``max_rel_diff`` the
asset is rejected ``crosscheck_mismatch``; ``crosscheck_undefined`` remains
for a source with no ray estimate and no winding-number estimate.

Area: the label is the area of the closed solid's boundary, closing
surfaces (filled holes, floors) included. Rays do not check area; what can
go wrong is output surface *on* the source that is larger than the source
faces it stands for (a sheet doubled into a slab, a bumpy remesh). So the
output area farther than ``closing_distance`` from the source is set aside
as closing, and the rest is compared with the source area less its sheets
and internal faces: above ``1 + max_area_gain`` the asset is rejected
``area_mismatch``. United parts (internal faces removed) and closed floors
are never rejected by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import trimesh

from manifests.schemas import vec3
from stages import artifacts as art
from stages.base import Rejected, Stage, StageResult, check_config, option
from stages.geometry import winding
from stages.geometry.raycast import ray_volume

#: An axis with more than this share of invalid rays is left out of the median.
MAX_INVALID_SHARE = 0.5
#: Mean thickness 2V/A (normalized units) under which a mesh is flagged thin.
THIN_SHELL_THICKNESS = 0.02


@dataclass(frozen=True)
class MetricsConfig:
    max_rel_diff: float = option(0.03, "Reject crosscheck_mismatch when |V_ray - V| / V exceeds this (the paper's 3%).")
    ray_grid: int = option(150, "Rays per side of each axis's grid (100-200 suffice).")
    ray_backend: str = option(
        "auto",
        "Ray backend: auto (Embree when installed), embree or triangle.",
        significant=False,
        choices=("auto", "embree", "triangle"),
    )
    max_area_gain: float = option(
        0.10,
        "Reject area_mismatch when the watertight area on the source exceeds "
        "the source's bounding faces by more than this share.",
    )
    gwn_points: int = option(
        50_000, "Points of the Monte-Carlo winding-number cross-check (solid_method winding, or no ray estimate)."
    )
    closing_distance: float = option(
        0.01,
        "Output surface farther than this (normalized units) from the source "
        "is closing surface, left out of area_mismatch.",
    )
    area_samples: int = option(20_000, "Output surface points sampled to measure its closing share.")

    def __post_init__(self):
        check_config(self, "metrics", max_rel_diff=(0.0, None), ray_grid=(2, 10_000), max_area_gain=(0.0, None))


FIELDS = [
    pa.field("volume", pa.float64()),
    pa.field("area", pa.float64()),
    pa.field("volume_raw", pa.float64()),
    pa.field("area_raw", pa.float64()),
    pa.field("volume_ray", pa.float64()),
    pa.field("volume_rel_diff", pa.float64()),
    pa.field("ray_method", pa.string()),
    pa.field("ray_backend", pa.string()),
    pa.field("ray_grid", pa.int32()),
    pa.field("volume_ray_axes", vec3()),
    pa.field("volume_ray_parity", pa.float64()),
    pa.field("volume_ray_winding", pa.float64()),
    pa.field("volume_ray_parity_axes", vec3()),
    pa.field("volume_ray_winding_axes", vec3()),
    pa.field("ray_invalid_share", vec3()),
    pa.field("volume_gwn", pa.float64()),
    pa.field("volume_gwn_stderr", pa.float64()),
    pa.field("area_source", pa.float64()),
    pa.field("area_ratio", pa.float64()),
    pa.field("area_closing_share", pa.float64()),
    pa.field("area_source_bounding", pa.float64()),
    pa.field("area_on_source_ratio", pa.float64()),
    pa.field("sphericity", pa.float64()),
    pa.field("thin_shell", pa.bool_()),
    pa.field("bodies", pa.int32()),
    pa.field("overlapping", pa.bool_()),
    pa.field("source_winding_consistent", pa.bool_()),
    pa.field("watertight_tier", pa.string()),
    pa.field("solid_method", pa.string()),
    pa.field("surface_distance", pa.float64()),
]


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Sum of v0 . (v1 x v2) / 6 over triangles (positive for outward winding)."""
    t = vertices[faces]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Exact sum of triangle areas."""
    t = vertices[faces]
    return float(np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum() / 2.0)


def _median_valid(values: list[float], invalid: list[float]) -> tuple[float | None, int]:
    ok = [v for v, b in zip(values, invalid) if b <= MAX_INVALID_SHARE]
    return (float(np.median(ok)) if ok else None), len(ok)


def run(inp, cfg: MetricsConfig, rng) -> StageResult:
    norm = inp.rows["normalize"]
    wt = inp.rows["watertight"]
    center, scale = np.asarray(norm["center"], np.float64), float(norm["scale"])
    v, f = art.read_mesh(inp.artifact("watertight", art.WATERTIGHT_ARTIFACT))
    vn = (v - center) * scale
    volume, area = signed_volume(vn, f), surface_area(vn, f)
    cols = {
        "volume": volume,
        "area": area,
        "volume_raw": volume / scale**3,
        "area_raw": area / scale**2,
        "sphericity": 36.0 * math.pi * volume**2 / area**3 if area > 0 else None,
        "thin_shell": bool(2.0 * volume / area < THIN_SHELL_THICKNESS) if area > 0 else None,
        "bodies": wt.get("bodies_out"),
        "overlapping": wt.get("overlapping"),
        "source_winding_consistent": wt.get("source_winding_consistent"),
        "watertight_tier": wt.get("tier"),
        "solid_method": wt.get("solid_method"),
        "surface_distance": None if wt.get("surface_distance_src") is None else wt["surface_distance_src"] * scale,
        "ray_grid": cfg.ray_grid,
    }
    sv, sf = art.read_mesh(inp.artifact("ingest", art.MESH_ARTIFACT))
    src = trimesh.Trimesh((sv - center) * scale, sf, process=False)
    cols["area_source"] = surface_area(src.vertices, src.faces)
    cols["area_ratio"] = area / cols["area_source"] if cols["area_source"] > 0 else None
    vray, naxes = None, 0
    if wt.get("solid_method") != "winding":
        # a winding-number solid closes an open source, whose rays a count cannot judge: its
        # cross-check is the Monte-Carlo estimate below (no rays cast: 0.5 s on 300k faces)
        axes, backend = ray_volume(src, n=cfg.ray_grid, backend=cfg.ray_backend)
        par = [a.parity for a in axes]
        win = [a.winding for a in axes]
        method = "winding" if wt.get("source_winding_consistent") else "parity"
        chosen = win if method == "winding" else par
        invalid = [a.invalid_winding if method == "winding" else a.invalid_parity for a in axes]
        vray, naxes = _median_valid(chosen, invalid)
        cols.update(
            ray_method=method,
            ray_backend=backend,
            volume_ray_axes=chosen,
            volume_ray_parity_axes=par,
            volume_ray_winding_axes=win,
            volume_ray_parity=_median_valid(par, [a.invalid_parity for a in axes])[0],
            volume_ray_winding=_median_valid(win, [a.invalid_winding for a in axes])[0],
            ray_invalid_share=invalid,
            volume_ray=vray,
        )
    if wt.get("solid_method") == "winding" or vray is None or naxes < 2:
        ref = trimesh.Trimesh(vn, f, process=False)
        # the watertight row says whether any open part was flipped or any face is a sheet
        osrc, _ = winding.oriented_source(
            src.vertices, src.faces, sheets=bool(wt.get("sheet_area")), orient=wt.get("parts_flipped") != 0
        )
        vg, se = winding.monte_carlo_volume(osrc.vertices, osrc.faces, cfg.gwn_points, rng, reference=ref)
        cols.update(volume_gwn=vg, volume_gwn_stderr=se, ray_method="gwn", volume_ray=vg)
        vray = vg
    if vray is None:
        raise Rejected(
            "crosscheck_undefined", f"{3 - naxes} of 3 axes have most rays through holes ({method} count)", cols
        )
    cols["volume_rel_diff"] = abs(vray - volume) / volume
    if cols["volume_rel_diff"] > cfg.max_rel_diff:
        raise Rejected(
            "crosscheck_mismatch",
            f"{cols['ray_method']} estimate {vray:.6g} vs watertight {volume:.6g} "
            f"({cols['volume_rel_diff']:.2%} > {cfg.max_rel_diff:.0%})",
            cols,
        )
    # area: closing surface (far from the source) aside, the rest against the source's bounding faces
    pts, _ = trimesh.sample.sample_surface(
        trimesh.Trimesh(vn, f, process=False), cfg.area_samples, seed=int(rng.integers(1 << 31))
    )
    d = winding.point_distance(pts, src.vertices, src.faces)
    closing = float(np.mean(d > cfg.closing_distance))
    s2 = scale**2
    bounding = cols["area_source"] - ((wt.get("sheet_area") or 0.0) + (wt.get("internal_area") or 0.0)) * s2
    cols.update(
        area_closing_share=closing,
        area_source_bounding=bounding,
        area_on_source_ratio=area * (1.0 - closing) / bounding if bounding > 0 else None,
    )
    if cols["area_on_source_ratio"] is not None and cols["area_on_source_ratio"] > 1.0 + cfg.max_area_gain:
        raise Rejected(
            "area_mismatch",
            f"watertight area on the source {area * (1 - closing):.6g} is "
            f"{cols['area_on_source_ratio']:.3f}x the source's bounding faces",
            cols,
        )
    return StageResult(columns=cols)


STAGE = Stage(
    name="metrics",
    version=2,
    needs="normalize",
    config=MetricsConfig,
    fields=FIELDS,
    run=run,
    doc="Normalized signed volume and area, with a ray-cast cross-check on the original mesh.",
)
