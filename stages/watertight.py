"""Stage ``watertight``: a verified closed mesh for ground-truth volume and area.

Tiers, tried in ``watertight.tiers`` order; the first whose output verifies
wins:

``closed``
    After merging coincident vertices, every body is watertight, consistently
    wound and outward (inward-facing bodies inside a solid are cavities) and
    manifold3d accepts it: used as is, volume unchanged to machine precision.
``repair``
    Per body: drop degenerate and duplicate faces, fix winding, fan-fill small
    or planar holes, flip inverted bodies. Small open fragments (debris,
    under ``debris_area_share`` of the area) are dropped; other open bodies
    fail the tier.
``remesh``
    The solid of the bodies still open, by the generalized winding number
    (``watertight.remesh_sign = "winding"``, ``stages.geometry.winding``):
    each open part is oriented, faces are classified by the winding number
    on their two sides (bounding, sheet, internal), sheets follow
    ``watertight.sheets`` (``drop``: no volume, recorded as ``sheet_area``;
    ``reject``; with ``drop``, an asset whose sheets carry more than
    ``watertight.max_sheet_share`` of the area is rejected ``sheets``), and
    marching cubes of the ``w > 1/2`` region, its level on the bounding
    faces, is united with the closed bodies. ``remesh_sign =
    "parity"`` is the earlier ray-parity vote (``stages.geometry.remesh``),
    kept for comparison.
``manifoldplus``
    A user-installed ManifoldPlus binary (the paper's tool), under the
    runner's per-asset timeout. Opt-in.

Overlapping solids are united (manifold3d) so shared volume counts once.
Cavities: ``keep`` (material volume, default) or ``fill`` (exterior only, as
ManifoldPlus does). Every output is verified: watertight and winding
consistent (trimesh), a valid manifold (manifold3d), positive volume.

Artifact ``watertight.npz``: ``vertices`` (V, 3) float64 in source units,
``faces`` (F, 3) int64, outward winding.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from stages import artifacts as art
from stages.base import ConfigValueError, Rejected, Stage, StageFailure, StageResult, check_config, option
from stages.geometry import inside, repair, winding
from stages.geometry.tiers import (  # noqa: F401  (tiers and their constants: re-exported for tests and bench)
    DISTANCE_SAMPLES,
    FLAT_REL,
    LOST_SHARE,
    SPECK_SHARE,
    TIER_FUNCS,
    NoSolid,
    TierFailed,
    is_flat,
    joined,
    surface_distance,
    tier_closed,
    tier_manifoldplus,
    tier_remesh,
    tier_repair,
    verify,
)
from stages.lazy import lazy

trimesh = lazy("trimesh")

ARTIFACT = art.WATERTIGHT_ARTIFACT
TIERS = ("closed", "repair", "remesh", "manifoldplus")
#: With ``watertight.sheets = "reject"``, sheets over this share of the area reject the asset.
SHEET_REJECT_SHARE = 0.01
#: Tiers whose output is checked against the definition (the winding-number solid of the oriented
#: source, sheets aside): ``closed`` is the definition itself.
DEFINITION_CHECKED = ("repair", "remesh")
#: Standard errors of the check allowed before its difference counts.
DEFINITION_SIGMAS = 3.0
#: Seed of the check's own generator.
DEFINITION_SEED = 20
#: Points of the check's first stage (of ``watertight.definition_points``): an output these already place
#: within the error bar, their DEFINITION_SIGMAS standard errors included, passes on them (the bound on
#: the check's work where the answer is clear; 0.7 of the repair tier's 0.9 CPU s went to the 50k points).
DEFINITION_FIRST_POINTS = 10_000


@dataclass(frozen=True)
class WatertightConfig:
    tiers: tuple = option(
        ("closed", "repair", "remesh"), "Tiers to try, in order (closed, repair, remesh, manifoldplus)."
    )
    cavities: str = option(
        "keep",
        "Inner shells: 'keep' (material volume) or 'fill' (exterior volume, like ManifoldPlus).",
        choices=("keep", "fill"),
    )
    debris_area_share: float = option(
        0.01, "Open fragments with less than this share of the total area are dropped as debris."
    )
    remesh_resolution: int = option(96, "Remesh grid cells along the longest side.")
    remesh_max_resolution: int = option(192, "Finest remesh grid, for thin parts (the bound on a remesh's work).")
    remesh_min_cells_across: float = option(
        4.0, "Refine the remesh grid until the mean thickness spans this many cells."
    )
    max_surface_distance: float = option(
        0.01,
        "Distance (share of the diagonal) past which input surface outside the output counts as lost, and past "
        "which the output's median distance to the input fails it.",
    )
    remesh_sign: str = option(
        "winding",
        "Inside/outside of the remesh tier: 'winding' (generalized winding number "
        "> 1/2) or 'parity' (the earlier ray-parity vote).",
        choices=("winding", "parity"),
    )
    sheets: str = option(
        "drop",
        "Faces that bound no volume (winding number below 1/2 on both sides): "
        "'drop' (no volume, area recorded) or 'reject'.",
        choices=("drop", "reject"),
    )
    max_definition_error: float = option(
        0.005,
        "A repair or remesh output farther than this (relative, beyond 3 standard errors) from the definition's "
        "Monte-Carlo volume fails: repair falls to the next tier, remesh is refined.",
    )
    definition_points: int = option(50_000, "Monte-Carlo points of the check against the definition.")
    remesh_refine_resolution: int = option(
        384, "Finest grid a refinement may reach (the bound on the work of refining a remesh that misses the solid)."
    )
    max_sheet_share: float = option(
        0.2,
        "Reject 'sheets' when single-sided sheets carry more than this share of the source area (the solid is "
        "then a minor part of what the images show); default chosen leave-one-kit-out (docs/geometry.md).",
    )
    manifoldplus_bin: str = option("manifold", "ManifoldPlus executable (tier 'manifoldplus').", significant=False)
    manifoldplus_depth: int = option(8, "ManifoldPlus octree depth.")
    ray_backend: str = option(
        "auto",
        "Ray backend for remeshing: auto, embree or triangle.",
        significant=False,
        choices=("auto", "embree", "triangle"),
    )

    def __post_init__(self):
        check_config(
            self,
            "watertight",
            debris_area_share=(0.0, 1.0),
            remesh_resolution=(8, 4096),
            remesh_max_resolution=(8, 4096),
            remesh_min_cells_across=(0.0, None),
            max_surface_distance=(0.0, 1.0),
            max_sheet_share=(0.0, 1.0),
            max_definition_error=(0.0, 1.0),
            definition_points=(100, 100_000_000),
            remesh_refine_resolution=(8, 4096),
            manifoldplus_depth=(1, 16),
        )
        unknown = [t for t in self.tiers if t not in TIERS]
        if unknown or not self.tiers:
            raise ConfigValueError(f"watertight.tiers = {list(self.tiers)!r}: each must be one of {', '.join(TIERS)}")
        if self.remesh_max_resolution < self.remesh_resolution:
            raise ConfigValueError(
                f"watertight.remesh_max_resolution = {self.remesh_max_resolution}: must be >= "
                f"watertight.remesh_resolution = {self.remesh_resolution}"
            )


FIELDS = [
    pa.field("tier", pa.string()),
    pa.field("solid_method", pa.string()),
    pa.field("tiers_tried", pa.list_(pa.string())),
    pa.field("cavity_policy", pa.string()),
    pa.field("bodies_in", pa.int32()),
    pa.field("bodies_out", pa.int32()),
    pa.field("cavities", pa.int32()),
    pa.field("overlapping", pa.bool_()),
    pa.field("debris_dropped", pa.int32()),
    pa.field("holes_filled", pa.int32()),
    pa.field("parts_flipped", pa.int32()),
    pa.field("sheet_area", pa.float64()),
    pa.field("sheet_area_share", pa.float64()),
    pa.field("internal_area", pa.float64()),
    pa.field("source_winding_consistent", pa.bool_()),
    pa.field("volume_in", pa.float64()),
    pa.field("area_in", pa.float64()),
    pa.field("volume_out", pa.float64()),
    pa.field("area_out", pa.float64()),
    pa.field("faces_out", pa.int64()),
    pa.field("surface_distance_src", pa.float64()),
    pa.field("surface_distance_max_src", pa.float64()),
    pa.field("remesh_resolution", pa.int32()),
    pa.field("refinements", pa.int32()),
    pa.field("surface_lost_share", pa.float64()),
    pa.field("definition_volume", pa.float64()),
    pa.field("definition_stderr", pa.float64()),
    pa.field("tier_seconds", pa.float64()),
]


def _attempt(name, v, f, cfg, rng, src, diag, fill=True):
    """One tier on the source: (output, info, problem or "", distances, TierFailed or None)."""
    try:
        out, info = tier_remesh(v, f, cfg, rng, fill=fill) if name == "remesh" else TIER_FUNCS[name](v, f, cfg, rng)
    except TierFailed as exc:
        return None, None, "", None, exc
    problem = verify(out)
    dist = None
    if not problem:
        # sheets bound nothing: only the faces that should bound the solid can be lost
        check = info.pop("check_surface", None)
        if check is None or len(check.faces) == 0:
            check = src
        dist = surface_distance(check, out, rng, cfg.max_surface_distance * diag)
        lost, stray = dist[2], dist[3]
        if lost > LOST_SHARE:
            problem = (
                f"misses {lost:.1%} of the input surface (farther than "
                "watertight.max_surface_distance, outside the output)"
            )
        elif stray > cfg.max_surface_distance * diag:
            problem = f"strays from the input (median output-to-input distance {stray / diag:.2%} of the diagonal)"
    return out, info, problem, dist, None


def _refined(cfg):
    """The remesh settings one refinement finer (twice the cells), or None past
    ``watertight.remesh_refine_resolution`` (the bound on the work)."""
    from dataclasses import replace

    if cfg.remesh_max_resolution >= cfg.remesh_refine_resolution:
        return None
    return replace(
        cfg,
        remesh_resolution=min(2 * cfg.remesh_resolution, cfg.remesh_refine_resolution),
        remesh_max_resolution=min(2 * cfg.remesh_max_resolution, cfg.remesh_refine_resolution),
    )


def definition_check(
    v, f, out: trimesh.Trimesh, info: dict, defs: dict, n: int, max_error: float | None = None, used: dict | None = None
) -> tuple[float, float]:
    """The definition's volume with ``out`` as control variate, and its standard error (source units).

    The definition is the solid where the generalized winding number of the
    oriented source, sheets set aside, exceeds 1/2 (``winding.oriented_source``);
    ``n`` uniform points over the union of the two boxes, from a generator of
    its own (``DEFINITION_SEED``: the stage's stream is not moved), decided by
    ``inside.points_inside`` (libigl's decision, by ray counts where the caps allow). The remesh
    tier's row says whether any part was flipped or any face is a sheet; after
    the repair tier the whole definition is applied. ``defs`` caches the oriented
    source per such choice.

    Sequential (``max_error``, the relative error bar): the first
    ``DEFINITION_FIRST_POINTS`` of the ``n`` points decide when their
    difference plus DEFINITION_SIGMAS standard errors is within the bar; the
    standard error returned is then theirs (``used["points"]``: how many). Any
    other outcome, a failure included, comes from all ``n`` points.
    """
    if "sheet_area" in info:
        key = (bool(info.get("sheet_area")), info.get("parts_flipped") != 0)
    else:
        key = (True, True)
    if key not in defs:
        defs[key] = winding.oriented_source(v, f, sheets=key[0], orient=key[1])[0]
    osrc = defs[key]
    gen = np.random.default_rng(DEFINITION_SEED)
    vo = float(out.volume)
    first = min(n, DEFINITION_FIRST_POINTS)

    def enough(dv: float, dse: float) -> bool:
        # the first points already bound the difference inside the error bar, upper side included (a
        # stricter test than the full sample's, which allows DEFINITION_SIGMAS standard errors past it)
        # (dse is at least one point's share of the box: monte_carlo_volume's floor for an early stop)
        return abs(dv - vo) + DEFINITION_SIGMAS * dse <= max_error * vo

    return winding.monte_carlo_volume(
        osrc.vertices,
        osrc.faces,
        n,
        gen,
        reference=out,
        inside=inside.points_inside,
        first=first if max_error is not None else None,
        enough=enough,
        used=used,
    )


def run(inp, cfg: WatertightConfig, rng) -> StageResult:
    v, f = art.read_mesh(inp.artifact("ingest", art.MESH_ARTIFACT))
    for t in cfg.tiers:
        if t not in TIERS:
            raise StageFailure("bad_config", f"unknown watertight tier {t!r}; known: {TIERS}")
    src = trimesh.Trimesh(v, f, process=False)
    cols = {
        "cavity_policy": cfg.cavities,
        "bodies_in": inp.rows["ingest"].get("bodies"),
        "area_in": float(src.area),
        "source_winding_consistent": None,
    }
    probe, _, _ = repair.cleaned(v, f)
    cols["source_winding_consistent"] = bool(probe.is_winding_consistent)
    if probe.is_watertight and probe.is_winding_consistent:
        cols["volume_in"] = float(probe.volume)
    tried, reasons = [], []
    out = info = dist = None
    no_solid = False
    diag = float(np.linalg.norm(src.extents)) or 1.0
    defs: dict = {}
    refinements = 0
    for name in cfg.tiers:
        tried.append(name)
        t0 = time.perf_counter()
        tcfg, fill = cfg, True
        while True:
            out, info, problem, dist, failed = _attempt(name, v, f, tcfg, rng, src, diag, fill)
            if failed is not None:
                reasons.append(f"{name}: {failed}")
                no_solid = no_solid or isinstance(failed, NoSolid)
                break
            if problem.startswith(("misses", "strays")) and name == "remesh" and _refined(tcfg) is not None:
                # surface lost or strayed: parts thinner than the cells fell between them; finer cells
                tcfg = _refined(tcfg)
                refinements += 1
                continue
            if problem.startswith("misses") and name == "remesh":
                # finest grid and still surface the solid does not bound: the label stands if the
                # volume is the definition's (checked below); the missed area goes to the row
                info["surface_lost_share"] = dist[2]
                problem = ""
            if not problem and name in DEFINITION_CHECKED:
                used: dict = {}
                dv, dse = definition_check(
                    v, f, out, info, defs, tcfg.definition_points, cfg.max_definition_error, used
                )
                info["definition"] = (dv, dse)
                gap = abs(dv - float(out.volume)) - DEFINITION_SIGMAS * dse
                if gap > cfg.max_definition_error * float(out.volume) and "surface_lost_share" in info:
                    vo_ = float(out.volume)
                    problem = (  # lost surface and a volume off the definition: nothing left to refine
                        f"misses {info['surface_lost_share']:.1%} of the input surface at the finest grid and "
                        f"differs from the winding-number solid by {(dv - vo_) / vo_:+.2%}"
                    )
                elif gap > cfg.max_definition_error * float(out.volume):
                    if name == "remesh" and fill and info.get("fan_filled"):
                        # a fan over a hole made a solid the winding number does not see (a sheet's
                        # whole rim, a warped loop): the next method leaves every hole to the field
                        fill = False
                        refinements += 1
                        continue
                    finer = _refined(tcfg) if name == "remesh" else None
                    if finer is not None:  # the grid failed to represent the solid: refine within the bound
                        tcfg = finer
                        refinements += 1
                        continue
                    if name != "remesh":  # a closing that is not the definition's solid: the next tier
                        vo_ = float(out.volume)
                        problem = (
                            f"differs from the winding-number solid by {(dv - vo_) / vo_:+.2%} "
                            f"(+- {dse / vo_:.2%}, watertight.max_definition_error = "
                            f"{cfg.max_definition_error:.1%})"
                        )
            break
        if failed is not None:
            continue
        if problem:
            reasons.append(f"{name}: output {problem}")
            out = None
            continue
        cols["tier_seconds"] = time.perf_counter() - t0
        break
    cols["refinements"] = refinements
    cols["tiers_tried"] = tried
    if out is None:
        if is_flat(probe):
            raise Rejected("flat", "zero-volume sheet: " + "; ".join(reasons), cols)
        if no_solid:
            raise Rejected("no_solid", "; ".join(reasons), cols)
        raise Rejected("watertight_failed", "; ".join(reasons), cols)
    sheet_area = info.get("sheet_area", 0.0)
    cols.update(
        solid_method=info.get("solid_method", "surface" if tried[-1] in ("closed", "repair") else tried[-1]),
        parts_flipped=info.get("parts_flipped", 0),
        sheet_area=sheet_area,
        sheet_area_share=sheet_area / cols["area_in"] if cols["area_in"] > 0 else 0.0,
        internal_area=info.get("internal_area", 0.0),
    )
    if cfg.sheets == "reject" and cols["sheet_area_share"] > SHEET_REJECT_SHARE:
        raise Rejected(
            "sheets",
            f"{cols['sheet_area_share']:.1%} of the area is single-sided sheets that bound "
            "no volume (watertight.sheets = 'reject')",
            cols,
        )
    if cols["sheet_area_share"] > cfg.max_sheet_share:
        raise Rejected(
            "sheets",
            f"sheet_area_share {cols['sheet_area_share']:.1%}: single-sided sheets carry more of the surface "
            f"than watertight.max_sheet_share = {cfg.max_sheet_share:.0%}, so the solid is a minor part of what "
            "the images show (raise watertight.max_sheet_share to label it anyway)",
            cols,
        )
    if is_flat(out):
        raise Rejected("flat", f"mean thickness 2V/A below {FLAT_REL} of the diagonal", cols)
    mean_d, max_d = dist[0], dist[1]
    cols.update(
        tier=tried[-1],
        bodies_out=int(out.body_count),
        cavities=info.get("cavities", 0),
        overlapping=info.get("overlapping", False),
        debris_dropped=info.get("debris_dropped", 0),
        holes_filled=info.get("holes_filled", 0),
        volume_out=float(out.volume),
        area_out=float(out.area),
        faces_out=len(out.faces),
        surface_distance_src=mean_d,
        surface_distance_max_src=max_d,
        remesh_resolution=info.get("remesh_resolution"),
        surface_lost_share=info.get("surface_lost_share", dist[2]),
        definition_volume=info["definition"][0] if "definition" in info else None,
        definition_stderr=info["definition"][1] if "definition" in info else None,
    )
    vo = np.asarray(out.vertices, np.float64)
    fo = np.asarray(out.faces, np.int64)
    return StageResult(columns=cols, artifacts={ARTIFACT: art.writer(art.write_mesh, vo, fo)})


STAGE = Stage(
    name="watertight",
    version=2,
    needs="ingest",
    config=WatertightConfig,
    fields=FIELDS,
    run=run,
    doc="Make a verified closed mesh for ground truth (tiers: closed, repair, remesh by winding number; "
    "optional ManifoldPlus).",
)
