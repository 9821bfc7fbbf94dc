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
changes. Aggregation (:mod:`.aggregate`, the paper): background and
low-confidence points dropped, recentered, at most ``n_max`` kept; fewer than
``n_min`` → rejected ``too_few_points``. Artifact ``points.npy``: (n, 4)
float32 (x, y, z, conf).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from manifests.schemas import vec3
from stages import artifacts as art
from stages.base import ConfigValueError, Rejected, Stage, StageResult, check_config, option
from stages.reconstruct.backend import BACKENDS, Backend, Prediction, View, register_backend
from stages.reconstruct import depth, hull, mapanything, vggt  # noqa: F401  (they register themselves)
from stages.reconstruct.aggregate import aggregate
from stages.reconstruct.depth import predict_depth
from stages.reconstruct.hull import HULL_HALF_WIDTH, predict_hull
from stages.reconstruct.mapanything import mapanything_prediction
from stages.reconstruct.vggt import vggt_prediction

__all__ = ["ARTIFACT", "BACKENDS", "Backend", "FIELDS", "HULL_HALF_WIDTH", "Prediction", "ReconstructConfig", "STAGE",
           "View", "aggregate", "load_model", "load_views", "mapanything_prediction", "predict_depth", "predict_hull",
           "predict_model", "preflight", "register_backend", "run", "vggt_prediction"]

ARTIFACT = "points.npy"


@dataclass(frozen=True)
class ReconstructConfig:
    backend: str = option("hull", "Reconstructor: hull (weight-free), depth (renderer depth), mapanything or vggt.",
                          choices=BACKENDS)
    model: str = option("", "Local checkpoint folder or hub id for mapanything / vggt.")
    n_max: int = option(50_000, "Keep at most this many points (seeded subsample without replacement).")
    n_min: int = option(20_000, "Fewer points than this: rejected too_few_points.")
    conf_percentile: float = option(0.0, "Drop points below this percentile of the asset's confidences (0 keeps all).")
    depth_noise: float = option(0.0, "depth backend: Gaussian noise along the ray, normalized units.")
    hull_start_level: int = option(5, "hull: root grid is 2**level cells per side.")
    hull_max_level: int = option(9, "hull: finest level (2**level cells per side).")
    hull_min_agreement: float = option(1.0, "hull: a voxel is inside when this share of the views that see it agree.")
    device: str = option("auto", "Model device: auto (GPU when present), cpu or cuda.", significant=False)

    def __post_init__(self):
        check_config(self, "reconstruct", n_max=(1, None), n_min=(0, None), conf_percentile=(0.0, 100.0),
                     depth_noise=(0.0, None), hull_start_level=(1, 12), hull_max_level=(1, 12),
                     hull_min_agreement=(0.0, 1.0))
        if self.n_min > self.n_max:
            raise ConfigValueError(f"reconstruct.n_min = {self.n_min}: must be <= reconstruct.n_max = {self.n_max}")
        if self.hull_start_level > self.hull_max_level:
            raise ConfigValueError(f"reconstruct.hull_start_level = {self.hull_start_level}: must be <= "
                                   f"reconstruct.hull_max_level = {self.hull_max_level}")


FIELDS = [
    pa.field("backend", pa.string()),
    pa.field("model", pa.string()),
    pa.field("model_revision", pa.string()),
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
]


def load_model(backend: str, model: str, device: str):
    """Load a model backend's checkpoint from a local folder or hub id (lazy import)."""
    return BACKENDS[backend].load(model, device)


def predict_model(backend: str, model_obj, views: list[View], device: str = "cpu", load_images=None) -> Prediction:
    """Run a loaded model (or any object with the same interface) on the views.

    ``load_images(paths)`` is the package's own image loader
    (``mapanything.utils.image.load_images`` or
    ``vggt.utils.load_fn.load_and_preprocess_images``) unless given.
    """
    return BACKENDS[backend].infer(model_obj, views, device, load_images)


def load_views(inp) -> list[View]:
    """The asset's rendered views, in view order, from the ``views`` table."""
    views = []
    for v in sorted(inp.tables["views"], key=lambda r: r["view"]):
        img = art.read_image(inp.path("render", v["image"])) if v.get("image") else None  # render.outputs
        mask = art.read_mask(inp.path("render", v["mask"])) if v.get("mask") else None
        depth_map = art.read_depth(inp.path("render", v["depth"])) if v.get("depth") else None
        K = np.array(v["K"]).reshape(3, 3) if v.get("K") is not None else None
        c2w = np.array(v["c2w"]).reshape(4, 4) if v.get("c2w") is not None else None
        views.append(View(img, mask, depth_map, K, c2w))
    return views


def run(inp, cfg: ReconstructConfig, rng) -> StageResult:
    views = load_views(inp)
    if not views:
        raise Rejected("no_views", "the asset has no rendered views")
    backend = BACKENDS[cfg.backend]
    if any(v.mask is None for v in views):
        raise Rejected("no_masks", "every backend needs the views' masks: keep mask in render.outputs")
    if backend.load is not None and any(v.image is None for v in views):
        raise Rejected("no_images", f"the {cfg.backend} backend needs the views' images: keep rgb in render.outputs")
    if backend.needs_cameras and any(v.K is None or v.c2w is None for v in views):
        raise Rejected("no_cameras", f"the {cfg.backend} backend needs every view's camera "
                       "(a photo scene's cameras.json must name every image; without one the sfm stage "
                       "recovers them; or use mapanything or vggt)")
    if backend.needs_depth and any(v.depth is None for v in views):
        raise Rejected("no_depth", f"the {cfg.backend} backend needs rendered depth maps "
                       "(real photos have none: use hull or a model)")
    pred = backend.predict(views, cfg, rng)
    pts, counts = aggregate(pred, cfg, rng)
    cols = {"backend": cfg.backend, "model": cfg.model or None, "model_revision": pred.model_revision or None,
            "num_points": len(pts), "views_used": len(views), "hull_level": pred.level, **counts}
    if len(pts) < cfg.n_min:
        raise Rejected("too_few_points", f"{len(pts)} points < reconstruct.n_min={cfg.n_min}", cols)
    return StageResult(columns=cols, artifacts={ARTIFACT: art.writer(art.write_npy, pts)})


def preflight(cfg: ReconstructConfig) -> dict:
    """Fail before any asset when the backend is not installed or configured."""
    backend = BACKENDS[cfg.backend]
    if backend.preflight is not None:
        return backend.preflight(cfg)
    return {"backend": cfg.backend}


STAGE = Stage(
    name="reconstruct",
    version=1,
    needs="render",
    config=ReconstructConfig,
    fields=FIELDS,
    run=run,
    doc="Point cloud (x, y, z, conf) from the masked views: visual hull, depth, MapAnything or VGGT.",
    preflight=preflight,
    extra_requires=lambda cfg: [(f"reconstruct backend {cfg.backend!r}", BACKENDS[cfg.backend].requires,
                                 BACKENDS[cfg.backend].install)],
    accelerated=lambda cfg: BACKENDS[cfg.backend].load is not None,  # the model backends
)
