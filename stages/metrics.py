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
surfaces (filled holes, floors) included. The output area farther than
``closing_distance`` from the source is set aside as closing, and the rest
is compared with the source area less its sheets and internal faces.

Uncertainty (relative, columns ``volume_uncertainty`` and
``area_uncertainty``): 0 for the ``closed`` tier (the input's own solid is
the definition). Otherwise the volume's is the Monte-Carlo check against the
definition, ``(|V_gwn - V| + 2 se) / V`` (after the ``repair`` tier too, beside
the rays), and the area's is the on-source excess ``max(0, A (1 - closing) -
A_bounding) / A`` (a sheet doubled into a slab, a bumpy remesh), plus the
bounding surface the output missed (``watertight.surface_lost_share``), plus two
standard errors of the sampled closing share. The former
``area_mismatch`` rejection is retired: that excess is the area's stated
uncertainty, which the export can filter
(``export.max_label_uncertainty``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from manifests.schemas import vec3
from stages import artifacts as art
from stages.base import Rejected, Stage, StageResult, check_config, option
from stages.geometry import inside, winding, winding_grid
from stages.geometry.raycast import ray_volume
from stages.lazy import lazy

trimesh = lazy("trimesh")

#: An axis with more than this share of invalid rays is left out of the median.
MAX_INVALID_SHARE = 0.5
#: Mean thickness 2V/A (normalized units) under which a mesh is flagged thin.
THIN_SHELL_THICKNESS = 0.02
#: Standard errors of the Monte-Carlo check added to its measured difference in the stated uncertainty.
UNCERTAINTY_SIGMAS = 2.0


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
    gwn_points: int = option(
        50_000,
        "Points of the Monte-Carlo winding-number check against the definition (every tier but closed, "
        "or no ray estimate).",
    )
    closing_distance: float = option(
        0.01,
        "Output surface farther than this (normalized units) from the source "
        "is closing surface, left out of the area check (area_uncertainty).",
    )
    area_samples: int = option(20_000, "Output surface points sampled to measure its closing share.")
    max_volume_uncertainty: float = option(
        0.01,
        "Reject crosscheck_mismatch when volume_uncertainty exceeds this: the mesh still misses the definition "
        "after the watertight stage's refinements (1%: the label tolerance itself, not tuned).",
    )

    def __post_init__(self):
        check_config(
            self, "metrics", max_rel_diff=(0.0, None), ray_grid=(2, 10_000), max_volume_uncertainty=(0.0, None)
        )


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
    pa.field("volume_uncertainty", pa.float64()),
    pa.field("area_uncertainty", pa.float64()),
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
    ok = [v for v, b in zip(values, invalid, strict=False) if b <= MAX_INVALID_SHARE]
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
    checked = wt.get("solid_method") == "winding" or wt.get("tier") == "repair"
    if checked and wt.get("definition_volume") is not None:
        # the watertight stage checked its output against the definition: the same estimate, normalized
        vg, se = wt["definition_volume"] * scale**3, wt["definition_stderr"] * scale**3
        cols.update(volume_gwn=vg, volume_gwn_stderr=se)
        if wt.get("solid_method") == "winding" or vray is None or naxes < 2:
            cols.update(ray_method="gwn", volume_ray=vg)
            vray = vg
    elif checked or vray is None or naxes < 2:
        ref = trimesh.Trimesh(vn, f, process=False)
        # the watertight row says whether any open part was flipped or any face is a sheet (the remesh
        # tier measured both; after the repair tier the whole definition is applied)
        rep = wt.get("tier") == "repair"
        osrc, _ = winding.oriented_source(
            src.vertices,
            src.faces,
            sheets=rep or bool(wt.get("sheet_area")),
            orient=rep or wt.get("parts_flipped") != 0,
        )
        vg, se = winding.monte_carlo_volume(
            osrc.vertices, osrc.faces, cfg.gwn_points, rng, reference=ref, inside=inside.points_inside
        )
        cols.update(volume_gwn=vg, volume_gwn_stderr=se)
        if wt.get("solid_method") == "winding" or vray is None or naxes < 2:
            cols.update(ray_method="gwn", volume_ray=vg)
            vray = vg
    if vray is None:
        raise Rejected(
            "crosscheck_undefined", f"{3 - naxes} of 3 axes have most rays through holes ({method} count)", cols
        )
    # area: closing surface (far from the source) aside, the rest against the source's bounding faces
    pts, _ = trimesh.sample.sample_surface(
        trimesh.Trimesh(vn, f, process=False), cfg.area_samples, seed=int(rng.integers(1 << 31))
    )
    d = winding_grid.point_distance(pts, src.vertices, src.faces)
    closing = float(np.mean(d > cfg.closing_distance))
    s2 = scale**2
    bounding = cols["area_source"] - ((wt.get("sheet_area") or 0.0) + (wt.get("internal_area") or 0.0)) * s2
    cols.update(
        area_closing_share=closing,
        area_source_bounding=bounding,
        area_on_source_ratio=area * (1.0 - closing) / bounding if bounding > 0 else None,
    )
    closed = wt.get("tier") == "closed"
    # the stated uncertainty (relative): the closed tier is the definition itself (the input's own solid,
    # united); otherwise the check against the definition, its difference plus its sampling error
    if closed:
        cols["volume_uncertainty"] = 0.0
    elif cols.get("volume_gwn") is not None:
        gap = abs(cols["volume_gwn"] - volume)
        cols["volume_uncertainty"] = (gap + UNCERTAINTY_SIGMAS * cols["volume_gwn_stderr"]) / volume
    else:
        cols["volume_uncertainty"] = abs(vray - volume) / volume
    # area: the output surface on the source in excess of the source faces it stands for, plus the sampling
    # error of the closing share (the closing surface itself has no independent reference)
    if closed or bounding <= 0:
        cols["area_uncertainty"] = 0.0 if closed else None
    else:
        # only an excess counts: faces of the source inside the solid (united parts) are rightly not on it;
        # bounding surface the output missed (watertight.surface_lost_share) is a deficit it did not label
        lost = (wt.get("surface_lost_share") or 0.0) * bounding
        cols["area_uncertainty"] = (max(0.0, area * (1.0 - closing) - bounding) + lost) / area + UNCERTAINTY_SIGMAS * (
            math.sqrt(max(closing * (1.0 - closing), 1.0 / cfg.area_samples) / cfg.area_samples)
        )
    cols["volume_rel_diff"] = abs(vray - volume) / volume
    if cols["volume_rel_diff"] > cfg.max_rel_diff:
        raise Rejected(
            "crosscheck_mismatch",
            f"{cols['ray_method']} estimate {vray:.6g} vs watertight {volume:.6g} "
            f"({cols['volume_rel_diff']:.2%} > {cfg.max_rel_diff:.0%})",
            cols,
        )
    if cols["volume_uncertainty"] > cfg.max_volume_uncertainty:
        raise Rejected(
            "crosscheck_mismatch",
            f"volume_uncertainty {cols['volume_uncertainty']:.2%} > metrics.max_volume_uncertainty "
            f"{cfg.max_volume_uncertainty:.0%}: the watertight mesh misses the winding-number solid "
            f"({cols.get('ray_method')} estimate {vray:.6g} vs {volume:.6g}) after its refinements",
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
