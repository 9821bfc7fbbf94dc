"""Stage ``reconstruct``: a point cloud with per-point confidence from the masked views.

Backends are a registry (:mod:`stages.reconstruct.backend`), one module each:
``predict(views, cfg, rng) -> Prediction`` with points (n, 3), confidence (n,),
validity (n,) and the view each point came from (-1 when a point belongs to no
single view).

``depth`` (:mod:`.depth`)
    Back-projection of the renderer's depth maps with the recorded cameras:
    the geometric upper bound, for ablations and fast fixtures.
``hull`` (:mod:`.hull`)
    Weight-free visual hull carved from the masks and cameras, coarse to fine.
``mapanything`` / ``vggt`` (:mod:`.mapanything`, :mod:`.vggt`)
    The real models (not on PyPI), imported lazily, loaded from a local
    checkpoint folder or a hub id (``model``).

A new backend is a module that calls :func:`register_backend`; nothing here
changes.

**Samples** (the paper's view-subset protocol): for every count of
``view_counts`` (capped at the views the asset has) ``samples_per_count``
view sets are drawn from the asset's seed, distinct within a count, and each
gets its own cloud from those views alone (one row per sample in the
``samples`` table). Samples are numbered by decreasing view count, so sample
0 is the one with the most views; the ``reconstruct`` row's point columns
describe it. Aggregation (:mod:`.aggregate`, the paper): background and
low-confidence points dropped, recentred, at most ``n_max`` kept, scaled into
the cloud frame (``cloud_scale``); a sample with fewer than ``n_min`` points
is recorded ``too_few_points`` without a cloud, an asset with no sample left
is rejected ``too_few_points``. Artifacts ``points/NNN.npy`` (sample NNN):
(n, 4) float32 (x, y, z, conf).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from manifests.schemas import vec3
from stages import artifacts as art
from stages.base import ConfigValueError, Rejected, Stage, StageResult, check_config, option
from stages.reconstruct import depth, hull, mapanything, vggt  # noqa: F401  (they register themselves)
from stages.reconstruct.aggregate import CLOUD_SCALES, aggregate, conf_rule
from stages.reconstruct.backend import BACKENDS, Backend, Prediction, View, register_backend
from stages.reconstruct.depth import predict_depth
from stages.reconstruct.hull import HULL_HALF_WIDTH, predict_hull
from stages.reconstruct.mapanything import mapanything_prediction
from stages.reconstruct.models import DTYPES
from stages.reconstruct.vggt import vggt_prediction

__all__ = [
    "ARTIFACT",
    "BACKENDS",
    "FIELDS",
    "HULL_HALF_WIDTH",
    "SAMPLE_FIELDS",
    "STAGE",
    "Backend",
    "Prediction",
    "ReconstructConfig",
    "View",
    "aggregate",
    "draw_view_sets",
    "load_model",
    "load_views",
    "mapanything_prediction",
    "predict_depth",
    "predict_hull",
    "predict_model",
    "preflight",
    "register_backend",
    "run",
    "vggt_prediction",
]

ARTIFACT = art.POINTS_ARTIFACT
#: Attempts at drawing a view set not drawn before for the same count.
DRAW_ATTEMPTS = 1000
#: Cloud points (seeded subset) whose distance to the ground-truth surface is measured per sample.
SURFACE_ERROR_POINTS = 1000


@dataclass(frozen=True)
class ReconstructConfig:
    backend: str = option(
        "hull", "Reconstructor: hull (weight-free), depth (renderer depth), mapanything or vggt.", choices=BACKENDS
    )
    model: str = option("", "Local checkpoint folder or hub id for mapanything / vggt.")
    n_max: int = option(50_000, "Keep at most this many points (seeded subsample without replacement).")
    n_min: int = option(20_000, "Fewer points than this: rejected too_few_points.")
    view_counts: list = option(
        [40], "Views per sample, one or more counts (capped at the views rendered); the paper's N_img."
    )
    samples_per_count: int = option(1, "View sets drawn per count (distinct; all views make one set).")
    cloud_scale: str = option(
        "own_sphere",
        "Cloud frame: own_sphere (scaled so the cloud's own minimum sphere has "
        "diameter 1) or none (the backend's units).",
        choices=CLOUD_SCALES,
    )
    conf_min: float = option(
        -1.0, "Drop points with confidence below this; -1: the backend's default (hull 1e-6, depth 0.5)."
    )
    conf_percentile: float = option(
        -1.0,
        "Drop points below this percentile of the sample's confidences; -1: the backend's default (models 10, else 0).",
    )
    depth_noise: float = option(0.0, "depth backend: Gaussian noise along the ray, normalized units.")
    hull_start_level: int = option(5, "hull: root grid is 2**level cells per side.")
    hull_max_level: int = option(9, "hull: finest level (2**level cells per side).")
    hull_min_agreement: float = option(1.0, "hull: a voxel is inside when this share of the views that see it agree.")
    device: str = option("auto", "Model device: auto (GPU when present), cpu or cuda.", significant=False)
    # not significant, like device (whose default it follows); the row records it (model_dtype)
    dtype: str = option(
        "auto",
        "Model precision: auto (fp32 on CPU, bf16 autocast on a GPU, fp16 where bf16 is absent), fp32, bf16 or fp16.",
        significant=False,
        choices=DTYPES,
    )

    def __post_init__(self):
        # conf_min / conf_percentile = -1: the backend's default
        check_config(
            self,
            "reconstruct",
            n_max=(1, None),
            n_min=(0, None),
            conf_percentile=(-1.0, 100.0),
            conf_min=(-1.0, None),
            view_counts=(1, None),
            samples_per_count=(1, None),
            depth_noise=(0.0, None),
            hull_start_level=(1, 12),
            hull_max_level=(1, 12),
            hull_min_agreement=(0.0, 1.0),
        )
        if self.n_min > self.n_max:
            raise ConfigValueError(f"reconstruct.n_min = {self.n_min}: must be <= reconstruct.n_max = {self.n_max}")
        if self.hull_start_level > self.hull_max_level:
            raise ConfigValueError(
                f"reconstruct.hull_start_level = {self.hull_start_level}: must be <= "
                f"reconstruct.hull_max_level = {self.hull_max_level}"
            )


FIELDS = [
    pa.field("backend", pa.string()),
    pa.field("model", pa.string()),
    pa.field("model_revision", pa.string()),
    pa.field("model_dtype", pa.string()),
    pa.field("num_points", pa.int64()),
    pa.field("points_raw", pa.int64()),
    pa.field("dropped_background", pa.int64()),
    pa.field("dropped_invalid", pa.int64()),
    pa.field("dropped_low_conf", pa.int64()),
    pa.field("dropped_subsample", pa.int64()),
    pa.field("conf_threshold", pa.float64()),
    pa.field("centroid", vec3()),
    pa.field("views_used", pa.int32()),
    pa.field("hull_level", pa.int32()),
    pa.field("cloud_scale", pa.string()),
    pa.field("cloud_scale_factor", pa.float64()),
    pa.field("conf_min", pa.float64()),
    pa.field("conf_percentile", pa.float64()),
    pa.field("conf_mean", pa.float64()),
    pa.field("view_counts", pa.list_(pa.int32())),
    pa.field("samples", pa.int32()),
    pa.field("samples_ok", pa.int32()),
]

#: One row per sample (an asset and a set of its views), in ``manifests/samples/``.
SAMPLE_FIELDS = [
    pa.field("sample", pa.int32()),
    pa.field("n_views", pa.int32()),
    pa.field("views", pa.list_(pa.int32())),
    pa.field("points", pa.string()),
    pa.field("status", pa.string()),
    pa.field("num_points", pa.int64()),
    pa.field("points_raw", pa.int64()),
    pa.field("dropped_background", pa.int64()),
    pa.field("dropped_invalid", pa.int64()),
    pa.field("dropped_low_conf", pa.int64()),
    pa.field("dropped_subsample", pa.int64()),
    pa.field("conf_threshold", pa.float64()),
    pa.field("conf_mean", pa.float64()),
    pa.field("centroid", vec3()),
    pa.field("cloud_scale_factor", pa.float64()),
    pa.field("hull_level", pa.int32()),
    pa.field("surface_error_median", pa.float64()),
    pa.field("surface_error_p90", pa.float64()),
    pa.field("seconds", pa.float64()),
]
SAMPLE_OK, SAMPLE_TOO_FEW = "ok", "too_few_points"


def capped_counts(view_counts, available: int) -> list[int]:
    """The distinct positive counts, capped at ``available``, largest first (empty list: all views)."""
    counts = {min(int(c), available) for c in view_counts if int(c) > 0} if view_counts else {available}
    return sorted((c for c in counts if c > 0), reverse=True)


def draw_view_sets(views: list[int], view_counts, per_count: int, rng) -> list[list[int]]:
    """View sets of the samples, largest count first, from the asset's rng.

    Within a count the sets are distinct (at most C(n, count) of them; all
    views make a single set); each set is sorted.
    """
    n = len(views)
    out: list[list[int]] = []
    for c in capped_counts(view_counts, n):
        want = min(per_count, math.comb(n, c))
        seen: set[tuple] = set()
        for _ in range(want * DRAW_ATTEMPTS):
            if len(seen) == want:
                break
            s = tuple(views) if c == n else tuple(sorted(int(x) for x in rng.choice(views, size=c, replace=False)))
            if s not in seen:
                seen.add(s)
                out.append(list(s))
    return out


def load_model(backend: str, model: str, device: str):
    """Load a model backend's checkpoint from a local folder or hub id (lazy import)."""
    return BACKENDS[backend].load(model, device)


def predict_model(
    backend: str, model_obj, views: list[View], device: str = "cpu", load_images=None, dtype: str = "fp32"
) -> Prediction:
    """Run a loaded model (or any object with the same interface) on the views.

    ``load_images(paths)`` is the package's own image loader
    (``mapanything.utils.image.load_images`` or
    ``vggt.utils.load_fn.load_and_preprocess_images``) unless given.
    """
    return BACKENDS[backend].infer(model_obj, views, device, load_images, dtype=dtype)


def load_views(inp, images: bool = True, depths: bool = True) -> list[View]:
    """The asset's rendered views, in view order, from the ``views`` table
    (``images`` / ``depths`` False: those are not read, for a backend that needs
    only masks and cameras; decoding them was a third of the hull backend's time)."""
    views = []
    for v in sorted(inp.tables["views"], key=lambda r: r["view"]):
        img = art.read_image(inp.path("render", v["image"])) if images and v.get("image") else None  # render.outputs
        mask = art.read_mask(inp.path("render", v["mask"])) if v.get("mask") else None
        depth_map = art.read_depth(inp.path("render", v["depth"])) if depths and v.get("depth") else None
        K = np.array(v["K"]).reshape(3, 3) if v.get("K") is not None else None
        c2w = np.array(v["c2w"]).reshape(4, 4) if v.get("c2w") is not None else None
        views.append(View(img, mask, depth_map, K, c2w))
    return views


def _gt_surface(inp):
    """The normalized ground-truth surface as libigl's AABB tree (with its vertices
    and faces), or None when the asset has no ground truth upstream."""
    import igl

    try:
        v, f = art.read_mesh(inp.artifact("watertight", art.WATERTIGHT_ARTIFACT))
        norm = inp.rows["normalize"]
    except (KeyError, FileNotFoundError):
        return None
    v = np.ascontiguousarray((v - np.asarray(norm["center"])) * float(norm["scale"]), np.float64)
    f = np.ascontiguousarray(f, np.int64)
    tree = igl.AABB()
    tree.init(v, f)
    return tree, v, f


def surface_error(gt, pts: np.ndarray, counts: dict) -> tuple[float | None, float | None]:
    """(median, 90th percentile) exact distance of ``SURFACE_ERROR_POINTS`` cloud points,
    mapped back to the normalized frame, to the ground-truth surface: few-view clouds
    are coarse, and this says how much. (It was the nearest of 200k surface samples,
    exact to their spacing and a fifth of the hull backend's time on corals.)"""
    if gt is None or len(pts) == 0:
        return None, None
    tree, v, f = gt
    rng = np.random.default_rng(0)
    sub = pts[rng.choice(len(pts), size=min(SURFACE_ERROR_POINTS, len(pts)), replace=False), :3].astype(np.float64)
    d2, _, _ = tree.squared_distance(v, f, sub / counts["cloud_scale_factor"] + np.asarray(counts["centroid"]))
    d = np.sqrt(np.asarray(d2))
    return float(np.median(d)), float(np.percentile(d, 90))


def run(inp, cfg: ReconstructConfig, rng) -> StageResult:
    table = inp.tables["views"]
    if not table:
        raise Rejected("no_views", "the asset has no rendered views")
    if cfg.samples_per_count < 1:
        raise Rejected("bad_config", "reconstruct.samples_per_count must be >= 1")
    backend = BACKENDS[cfg.backend]
    if any(not v.get("mask") for v in table):
        raise Rejected("no_masks", "every backend needs the views' masks: keep mask in render.outputs")
    images = backend.load is not None or backend.needs_images
    if images and any(not v.get("image") for v in table):
        raise Rejected("no_images", f"the {cfg.backend} backend needs the views' images: keep rgb in render.outputs")
    if backend.needs_depth and any(not v.get("depth") for v in table):
        raise Rejected(
            "no_depth",
            f"the {cfg.backend} backend needs rendered depth maps (real photos have none: use hull or a model)",
        )
    views = load_views(inp, images=images, depths=backend.needs_depth)
    if backend.needs_cameras and any(v.K is None or v.c2w is None for v in views):
        raise Rejected(
            "no_cameras",
            f"the {cfg.backend} backend needs every view's camera "
            "(a photo scene's cameras.json must name every image; without one the sfm stage "
            "recovers them; or use mapanything or vggt)",
        )
    ids = sorted(int(v["view"]) for v in inp.tables["views"])
    pos = {vid: i for i, vid in enumerate(ids)}
    sets = draw_view_sets(ids, cfg.view_counts, cfg.samples_per_count, rng)
    cmin, pct = conf_rule(cfg)
    artifacts, rows, first = {}, [], None
    gt = _gt_surface(inp) if backend.needs_cameras else None  # camera backends work in the normalized frame
    for k, vset in enumerate(sets):
        t0 = time.perf_counter()
        pred = backend.predict([views[pos[v]] for v in vset], cfg, rng)
        pts, counts = aggregate(pred, cfg, rng)
        ok = len(pts) >= cfg.n_min
        err = surface_error(gt, pts, counts)
        name = f"points/{k:03d}.npy"
        if ok:
            artifacts[name] = art.writer(art.write_npy, pts)
        row = {
            "sample": k,
            "n_views": len(vset),
            "views": vset,
            "points": name if ok else None,
            "status": SAMPLE_OK if ok else SAMPLE_TOO_FEW,
            "num_points": len(pts),
            "hull_level": pred.level,
            "surface_error_median": err[0],
            "surface_error_p90": err[1],
            "seconds": time.perf_counter() - t0,
            **counts,
        }
        rows.append(row)
        if first is None:
            first = (pred, counts, len(pts), len(vset))
    pred, counts, npts, nviews = first
    n_ok = sum(r["status"] == SAMPLE_OK for r in rows)
    cols = {
        "backend": cfg.backend,
        "model": cfg.model or None,
        "model_revision": pred.model_revision or None,
        "model_dtype": pred.dtype or None,
        "num_points": npts,
        "views_used": nviews,
        "hull_level": pred.level,
        **counts,
        "cloud_scale": cfg.cloud_scale,
        "conf_min": cmin,
        "conf_percentile": pct,
        "view_counts": capped_counts(cfg.view_counts, len(ids)),
        "samples": len(rows),
        "samples_ok": n_ok,
    }
    if n_ok == 0:
        raise Rejected(
            "too_few_points",
            f"no sample reached reconstruct.n_min={cfg.n_min} points (sample 0: {npts} from {nviews} views)",
            cols,
        )
    return StageResult(columns=cols, artifacts=artifacts, tables={"samples": rows})


def preflight(cfg: ReconstructConfig) -> dict:
    """Fail before any asset when the backend is not installed or configured."""
    backend = BACKENDS[cfg.backend]
    if backend.preflight is not None:
        return backend.preflight(cfg)
    return {"backend": cfg.backend}


STAGE = Stage(
    name="reconstruct",
    version=2,
    needs="render",
    config=ReconstructConfig,
    fields=FIELDS,
    run=run,
    doc="Point clouds (x, y, z, conf), one per view-subset sample: visual hull, depth, MapAnything or VGGT.",
    preflight=preflight,
    extra_requires=lambda cfg: [
        (f"reconstruct backend {cfg.backend!r}", BACKENDS[cfg.backend].requires, BACKENDS[cfg.backend].install)
    ],
    accelerated=lambda cfg: BACKENDS[cfg.backend].load is not None,  # the model backends
    tables={"samples": SAMPLE_FIELDS},
    path_columns=("points",),
)
