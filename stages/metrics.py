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
(through holes) is left out of the median; with fewer than two axes left the
asset is rejected ``crosscheck_undefined``. Above ``max_rel_diff`` it is
rejected ``crosscheck_mismatch``. Rays do not check area, so a watertight
area far above the source's is rejected ``area_mismatch``.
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
from stages.geometry.raycast import ray_volume
from stages.ingest import MESH_ARTIFACT  # artifact-name constants only
from stages.watertight import ARTIFACT as WATERTIGHT_ARTIFACT

#: An axis with more than this share of invalid rays is left out of the median.
MAX_INVALID_SHARE = 0.5
#: Mean thickness 2V/A (normalized units) under which a mesh is flagged thin.
THIN_SHELL_THICKNESS = 0.02


@dataclass(frozen=True)
class MetricsConfig:
    max_rel_diff: float = option(0.03, "Reject crosscheck_mismatch when |V_ray - V| / V exceeds this (the paper's 3%).")
    ray_grid: int = option(150, "Rays per side of each axis's grid (100-200 suffice).")
    ray_backend: str = option("auto", "Ray backend: auto (Embree when installed), embree or triangle.", significant=False, choices=("auto", "embree", "triangle"))
    max_area_gain: float = option(0.10, "Reject area_mismatch when the watertight area exceeds the source's by more than this share.")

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
    pa.field("area_source", pa.float64()),
    pa.field("area_ratio", pa.float64()),
    pa.field("sphericity", pa.float64()),
    pa.field("thin_shell", pa.bool_()),
    pa.field("bodies", pa.int32()),
    pa.field("overlapping", pa.bool_()),
    pa.field("source_winding_consistent", pa.bool_()),
    pa.field("watertight_tier", pa.string()),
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
    v, f = art.read_mesh(inp.artifact("watertight", WATERTIGHT_ARTIFACT))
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
        "surface_distance": None if wt.get("surface_distance_src") is None else wt["surface_distance_src"] * scale,
        "ray_grid": cfg.ray_grid,
    }
    sv, sf = art.read_mesh(inp.artifact("ingest", MESH_ARTIFACT))
    src = trimesh.Trimesh((sv - center) * scale, sf, process=False)
    cols["area_source"] = surface_area(src.vertices, src.faces)
    cols["area_ratio"] = area / cols["area_source"] if cols["area_source"] > 0 else None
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
    if vray is None or naxes < 2:
        raise Rejected("crosscheck_undefined", f"{3 - naxes} of 3 axes have most rays through holes ({method} count)", cols)
    cols["volume_rel_diff"] = abs(vray - volume) / volume
    if cols["volume_rel_diff"] > cfg.max_rel_diff:
        raise Rejected("crosscheck_mismatch", f"ray-cast {vray:.6g} vs watertight {volume:.6g} ({cols['volume_rel_diff']:.2%} > {cfg.max_rel_diff:.0%})", cols)
    if cols["area_ratio"] is not None and cols["area_ratio"] > 1.0 + cfg.max_area_gain:
        raise Rejected("area_mismatch", f"watertight area {area:.6g} is {cols['area_ratio']:.3f}x the source's", cols)
    return StageResult(columns=cols)


STAGE = Stage(
    name="metrics",
    version=1,
    needs="normalize",
    config=MetricsConfig,
    fields=FIELDS,
    run=run,
    doc="Normalized signed volume and area, with a ray-cast cross-check on the original mesh.",
)

