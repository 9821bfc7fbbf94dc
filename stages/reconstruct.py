"""Stage ``reconstruct``: a point cloud with per-point confidence from the masked views.

Backends, one interface: ``predict(views) -> Prediction`` with points
(n, 3), confidence (n,), validity (n,) and the view each point came from
(-1 when a point belongs to no single view).

``depth``
    Back-projection of the renderer's depth maps with the recorded cameras:
    the geometric upper bound, for ablations and fast fixtures. Optional
    Gaussian noise along the viewing ray (``depth_noise``, normalized
    units). Confidence 1.
``hull``
    Weight-free visual hull carved from the masks and cameras, coarse to
    fine: voxels inside every view's mask are kept, the surface layer is
    split into 8 and tested again, until the surface holds ``n_min`` points
    (or ``hull_max_level``). Points are surface voxel centers; confidence is
    the share of the views that see the point and agree it is inside.
``mapanything`` / ``vggt``
    The real models (not on PyPI), imported lazily, loaded from a local
    checkpoint folder or a hub id (``model``). Their outputs are converted by
    :func:`mapanything_prediction` and :func:`vggt_prediction`.

Aggregation (the paper): background points dropped, points below the
``conf_percentile`` of the asset's confidences dropped, recentered at the
centroid, at most ``n_max`` kept (seeded subsample without replacement);
fewer than ``n_min`` → rejected ``too_few_points``. Artifact ``points.npy``:
(n, 4) float32 (x, y, z, conf).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests.schemas import vec3
from stages.base import Rejected, Stage, StageResult, Unavailable, option
from stages.geometry import cameras

ARTIFACT = "points.npy"
BACKENDS = ("hull", "depth", "mapanything", "vggt")
INSTALL = {
    "mapanything": "pip install 'mapanything @ git+https://github.com/facebookresearch/map-anything'",
    "vggt": "pip install 'vggt @ git+https://github.com/facebookresearch/vggt'",
}
#: Half-width of the hull's root box, normalized units (the object lies in
#: the unit-diameter sphere; a little slack for outlier-dropped vertices).
HULL_HALF_WIDTH = 0.55


@dataclass(frozen=True)
class ReconstructConfig:
    backend: str = option("hull", "Reconstructor: hull (weight-free), depth (renderer depth), mapanything or vggt.", choices=BACKENDS)
    model: str = option("", "Local checkpoint folder or hub id for mapanything / vggt.")
    n_max: int = option(50_000, "Keep at most this many points (seeded subsample without replacement).")
    n_min: int = option(20_000, "Fewer points than this: rejected too_few_points.")
    conf_percentile: float = option(0.0, "Drop points below this percentile of the asset's confidences (0 keeps all).")
    depth_noise: float = option(0.0, "depth backend: Gaussian noise along the ray, normalized units.")
    hull_start_level: int = option(5, "hull: root grid is 2**level cells per side.")
    hull_max_level: int = option(9, "hull: finest level (2**level cells per side).")
    hull_min_agreement: float = option(1.0, "hull: a voxel is inside when this share of the views that see it agree.")
    device: str = option("auto", "Model device: auto (GPU when present), cpu or cuda.", significant=False)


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


@dataclass
class View:
    """One masked view: image (H, W, 3) uint8 composited on black, mask (H, W) bool,
    depth (H, W) float32 or None, K (3, 3), c2w (4, 4)."""

    image: np.ndarray
    mask: np.ndarray
    depth: np.ndarray | None
    K: np.ndarray
    c2w: np.ndarray


@dataclass
class Prediction:
    """A backend's output: world points with confidence and validity.

    Attributes
    ----------
    points : (n, 3) float
    conf : (n,) float
    valid : (n,) bool
      False for points the model marks invalid (masked-out pixels that a
      model fills with zeros, say).
    background : (n,) bool
      True for points on background pixels of our masks.
    view : (n,) int
    """

    points: np.ndarray
    conf: np.ndarray
    valid: np.ndarray
    background: np.ndarray
    view: np.ndarray
    model_revision: str = ""
    level: int | None = None


# ------------------------------------------------------------------ backends
def predict_depth(views: list[View], noise: float, rng) -> Prediction:
    pts, view = [], []
    for i, v in enumerate(views):
        d = v.depth.astype(np.float64).copy()
        if noise > 0:
            d[d > 0] += rng.normal(scale=noise, size=int((d > 0).sum()))
            d[d <= 0] = 0.0
        p = cameras.backproject(np.where(v.mask, d, 0.0), v.K, v.c2w)
        pts.append(p)
        view.append(np.full(len(p), i))
    p = np.concatenate(pts) if pts else np.zeros((0, 3))
    n = len(p)
    return Prediction(p, np.ones(n), np.ones(n, bool), np.zeros(n, bool), np.concatenate(view) if view else np.zeros(0, int))


def _votes(points: np.ndarray, views: list[View]) -> tuple[np.ndarray, np.ndarray]:
    """Per point: views whose image it falls in, and of those, whose mask holds it."""
    seen = np.zeros(len(points), np.int32)
    inside = np.zeros(len(points), np.int32)
    for v in views:
        uv, z = cameras.project(points, v.K, v.c2w)
        u, w = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        h, wd = v.mask.shape
        ok = (z > 0) & (u >= 0) & (u < wd) & (w >= 0) & (w < h)
        seen += ok
        hit = np.zeros(len(points), bool)
        hit[ok] = v.mask[w[ok], u[ok]]
        inside += hit
    return seen, inside


def _member(keys_sorted: np.ndarray, q: np.ndarray) -> np.ndarray:
    if len(keys_sorted) == 0:
        return np.zeros(len(q), bool)
    pos = np.clip(np.searchsorted(keys_sorted, q), 0, len(keys_sorted) - 1)
    return keys_sorted[pos] == q


def predict_hull(views: list[View], cfg: ReconstructConfig) -> Prediction:
    level = cfg.hull_start_level
    n = 2**level
    h = 2 * HULL_HALF_WIDTH / n
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)
    interior: list[tuple[int, np.ndarray]] = []  # (level, sorted keys of inside cells not refined)

    def lin(a, size):
        return (a[:, 0].astype(np.int64) * size + a[:, 1]) * size + a[:, 2]

    while True:
        centers = -HULL_HALF_WIDTH + (idx + 0.5) * h
        seen, inside = _votes(centers, views)
        agree = np.where(seen > 0, inside / np.maximum(seen, 1), 0.0)
        occ_idx = idx[(seen > 0) & (agree >= cfg.hull_min_agreement - 1e-12)]
        keys = np.sort(lin(occ_idx, n))
        # surface: an occupied cell with a face neighbour that is neither
        # occupied at this level nor inside a coarser cell left unrefined
        surf = np.zeros(len(occ_idx), bool)
        for dx in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
            nb = occ_idx + np.array(dx)
            inb = ((nb >= 0) & (nb < n)).all(axis=1)
            filled = np.zeros(len(nb), bool)
            filled[inb] = _member(keys, lin(nb[inb], n))
            for lev, ikeys in interior:
                shift = level - lev
                anc = nb[inb] >> shift
                filled[inb] |= _member(ikeys, lin(anc, 2**lev))
            surf |= ~filled
        surf_idx = occ_idx[surf]
        if len(surf_idx) >= cfg.n_min or level >= cfg.hull_max_level or len(surf_idx) == 0:
            pts = -HULL_HALF_WIDTH + (surf_idx + 0.5) * h
            s, i = _votes(pts, views)
            conf = np.where(s > 0, i / np.maximum(s, 1), 0.0)
            m = len(pts)
            return Prediction(pts, conf, np.ones(m, bool), np.zeros(m, bool), np.full(m, -1), level=level)
        interior.append((level, np.sort(lin(occ_idx[~surf], n))))
        # refine the surface layer only: the hull's inside needs no points
        child = np.array([(a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        idx = (surf_idx[:, None, :] * 2 + child[None]).reshape(-1, 3)
        level += 1
        n *= 2
        h /= 2


def _numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x)


def _resize_mask(mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    if mask.shape == shape:
        return mask
    return np.asarray(Image.fromarray(mask.astype(np.uint8) * 255).resize((shape[1], shape[0]), Image.NEAREST)) > 0


def mapanything_prediction(outputs: list[dict], views: list[View]) -> Prediction:
    """Convert MapAnything's ``infer`` output (one dict per view).

    Per view: ``pts3d`` (B, H, W, 3) world points, ``conf`` (B, H, W),
    ``mask`` (B, H, W, 1). Masked pixels come back as zeros, not dropped:
    select with the model's mask (validity) and with our mask resized to the
    model's resolution (background).
    """
    pts, conf, valid, bg, vid = [], [], [], [], []
    for i, (out, v) in enumerate(zip(outputs, views)):
        p = _numpy(out["pts3d"])[0]
        c = _numpy(out["conf"])[0]
        m = _numpy(out["mask"])[0].reshape(p.shape[:2]) > 0.5 if "mask" in out else np.ones(p.shape[:2], bool)
        ours = _resize_mask(v.mask, p.shape[:2])
        pts.append(p.reshape(-1, 3))
        conf.append(c.reshape(-1))
        valid.append(m.reshape(-1))
        bg.append(~ours.reshape(-1))
        vid.append(np.full(p.shape[0] * p.shape[1], i))
    return Prediction(np.concatenate(pts), np.concatenate(conf), np.concatenate(valid), np.concatenate(bg), np.concatenate(vid))


def vggt_prediction(pred: dict, views: list[View]) -> Prediction:
    """Convert VGGT's forward output.

    ``world_points`` (B, S, H, W, 3) and ``world_points_conf`` (B, S, H, W),
    in the first camera's frame. All pixels are predicted; background is
    removed with our masks at VGGT's resolution.
    """
    wp = _numpy(pred["world_points"])[0]
    wc = _numpy(pred["world_points_conf"])[0]
    pts, conf, bg, vid = [], [], [], []
    for i, v in enumerate(views):
        ours = _resize_mask(v.mask, wp.shape[1:3])
        pts.append(wp[i].reshape(-1, 3))
        conf.append(wc[i].reshape(-1))
        bg.append(~ours.reshape(-1))
        vid.append(np.full(wp.shape[1] * wp.shape[2], i))
    p = np.concatenate(pts)
    return Prediction(p, np.concatenate(conf), np.isfinite(p).all(axis=1), np.concatenate(bg), np.concatenate(vid))


def load_model(backend: str, model: str, device: str):
    """Load MapAnything or VGGT from a local folder or hub id (lazy import)."""
    import os

    if not model:
        raise Unavailable(f"reconstruct.backend={backend} needs reconstruct.model: a local checkpoint folder or a hub id")
    if Path(model).exists():
        # a local checkpoint: never reach for the network (MapAnything otherwise
        # fetches DINOv2 code through torch hub and stalls offline)
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        import torch

        if backend == "mapanything":
            from mapanything.models import MapAnything as cls
        else:
            from vggt.models.vggt import VGGT as cls
    except ImportError as exc:
        raise Unavailable(f"reconstruct backend {backend!r} is not installed ({exc}): {INSTALL[backend]}") from exc
    dev = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    return cls.from_pretrained(model).to(dev).eval(), dev


def predict_model(backend: str, model_obj, views: list[View], device: str = "cpu", load_images=None) -> Prediction:
    """Run a loaded model (or any object with the same interface) on the views.

    ``load_images(paths)`` is the package's own image loader
    (``mapanything.utils.image.load_images`` or
    ``vggt.utils.load_fn.load_and_preprocess_images``) unless given.
    """
    import tempfile

    from PIL import Image

    with tempfile.TemporaryDirectory(prefix="volsurf-recon-") as tmp:
        paths = []
        for i, v in enumerate(views):
            # masked RGB composited on black, as RGB: VGGT composites RGBA onto white
            p = Path(tmp) / f"{i:03d}.png"
            Image.fromarray(np.where(v.mask[..., None], v.image, 0).astype(np.uint8)).save(p)
            paths.append(str(p))
        if backend == "mapanything":
            if load_images is None:
                from mapanything.utils.image import load_images
            out = model_obj.infer(load_images(paths), apply_mask=True, mask_edges=True, apply_confidence_mask=False)
            return mapanything_prediction(out, views)
        import torch

        if load_images is None:
            from vggt.utils.load_fn import load_and_preprocess_images as load_images
        with torch.no_grad():
            pred = model_obj(load_images(paths).to(device))
        return vggt_prediction(pred, views)


# ------------------------------------------------------------------ aggregation
def aggregate(pred: Prediction, cfg: ReconstructConfig, rng) -> tuple[np.ndarray, dict]:
    """Filter, recenter and subsample; returns (n, 4) float32 and the counts."""
    counts = {"points_raw": len(pred.points)}
    keep = ~pred.background
    counts["dropped_background"] = int((~keep).sum())
    ok = keep & pred.valid & np.isfinite(pred.points).all(axis=1)
    counts["dropped_invalid"] = int((keep & ~ok).sum())
    thr = None
    if cfg.conf_percentile > 0 and ok.any():
        thr = float(np.percentile(pred.conf[ok], cfg.conf_percentile))
        low = ok & (pred.conf < thr)
    else:
        low = np.zeros(len(ok), bool)
    counts["dropped_low_conf"] = int(low.sum())
    counts["conf_threshold"] = thr
    sel = ok & ~low
    pts, conf = pred.points[sel], pred.conf[sel]
    centroid = pts.mean(axis=0) if len(pts) else np.zeros(3)
    counts["centroid"] = centroid.tolist()
    if len(pts) > cfg.n_max:
        pick = np.sort(rng.choice(len(pts), size=cfg.n_max, replace=False))
        counts["dropped_subsample"] = len(pts) - cfg.n_max
        pts, conf = pts[pick], conf[pick]
    else:
        counts["dropped_subsample"] = 0
    out = np.concatenate([pts - centroid, conf[:, None]], axis=1).astype(np.float32)
    return out, counts


def load_views(inp) -> list[View]:
    from PIL import Image

    root = Path(inp.artifact_dirs["render"]).parent.parent.parent  # the domain folder
    views = []
    for v in sorted(inp.rows["views"], key=lambda r: r["view"]):
        img = np.asarray(Image.open(root / v["image"]).convert("RGB"))
        mask = np.asarray(Image.open(root / v["mask"])) > 0
        depth = np.load(root / v["depth"]) if v.get("depth") else None
        K = np.array(v["K"]).reshape(3, 3) if v.get("K") is not None else None
        c2w = np.array(v["c2w"]).reshape(4, 4) if v.get("c2w") is not None else None
        views.append(View(img, mask, depth, K, c2w))
    return views


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def run(inp, cfg: ReconstructConfig, rng) -> StageResult:
    views = load_views(inp)
    if not views:
        raise Rejected("no_views", "the asset has no rendered views")
    revision = ""
    if cfg.backend in ("hull", "depth") and any(v.K is None or v.c2w is None for v in views):
        raise Rejected("no_cameras", f"the {cfg.backend} backend needs every view's camera (photos without cameras.json: use mapanything or vggt)")
    if cfg.backend == "depth" and any(v.depth is None for v in views):
        raise Rejected("no_depth", "the depth backend needs rendered depth maps (real photos have none: use hull or a model)")
    if cfg.backend == "depth":
        pred = predict_depth(views, cfg.depth_noise, rng)
    elif cfg.backend == "hull":
        pred = predict_hull(views, cfg)
    else:
        model, dev = load_model(cfg.backend, cfg.model, cfg.device)
        pred = predict_model(cfg.backend, model, views, dev)
        revision = str(getattr(getattr(model, "config", None), "_commit_hash", "") or "")
    pts, counts = aggregate(pred, cfg, rng)
    cols = {"backend": cfg.backend, "model": cfg.model or None, "model_revision": revision or pred.model_revision or None,
            "num_points": len(pts), "views_used": len(views), "hull_level": pred.level, **counts}
    if len(pts) < cfg.n_min:
        raise Rejected("too_few_points", f"{len(pts)} points < reconstruct.n_min={cfg.n_min}", cols)
    data = _npy_bytes(pts)
    return StageResult(columns=cols, artifacts={ARTIFACT: lambda path: path.write_bytes(data)})


def preflight(cfg: ReconstructConfig) -> dict:
    """Fail before any asset when a model backend is not installed or configured."""
    if cfg.backend in ("mapanything", "vggt"):
        _, dev = load_model(cfg.backend, cfg.model, cfg.device)
        return {"backend": cfg.backend, "model": cfg.model, "device": dev}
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
)
