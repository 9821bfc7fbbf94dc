"""Stage ``sfm``: cameras for photo scenes that come without ``cameras.json``.

Structure from motion with COLMAP through ``pycolmap`` (CPU): SIFT feature
extraction (one shared pinhole camera), exhaustive matching for small
scenes (sequential above ``sfm.exhaustive_max`` images), incremental mapping;
the model with the most registered images is kept. No lens distortion is
modelled (our camera convention has none). Mesh assets step over the stage
(``applies_to``: no row); scenes with ``cameras.json`` pass through
(``camera_source = "user"``).

Frames. COLMAP's world frame has an arbitrary origin, rotation and scale.
Its cameras are converted to our convention (OpenCV, ``K`` with the
top-left pixel's centre at (0, 0) — COLMAP puts it at (0.5, 0.5) — and
camera-to-world ``c2w``) and then moved into the *views frame* of the scene:
the masks' visual hull, carved coarsely in the SfM frame, is centred at the
origin and scaled to diameter 1 (its exact minimum bounding sphere), so the
``hull`` reconstructor's box holds it. ``sfm_scale`` (views-frame units per
SfM unit) and ``sfm_center`` record that map; nothing relates it to the
mesh's units, and no label uses it (labels come from the ground-truth mesh,
in its own normalized frame).

Rejection ``sfm_failed`` (with the registered count) when fewer than
``sfm.min_registered_share`` of the images register, or the masks carve
nothing. Images that do not register get no camera and are left out of the
views (``render`` counts them).

Artifact ``cameras.json``: per image file name ``K`` (9), ``c2w`` (16) in the
views frame, ``c2w_sfm`` (16) in COLMAP's frame, or ``null`` when not
registered.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests.schemas import vec3
from stages import artifacts as art
from stages.base import Rejected, Stage, StageResult, Unavailable, option
from stages.photos import has_cameras, is_photo, photo_domain, scene_dir, view_masks

ARTIFACT = art.CAMERAS_FILE
INSTALL = "pip install pycolmap (or the photos extra: pip install 'volsurf[photos]')"
#: A sparse point is on the object when it falls inside the mask in this share of the views that see it.
OBJECT_POINT_AGREEMENT = 0.9
#: Cells per side of the coarse carve that sets the views frame.
CARVE_CELLS = 48
#: A carved cell must be seen by this share of the views (cells few views see are not carved by the rest).
CARVE_MIN_SEEN = 0.5


@dataclass(frozen=True)
class SfmConfig:
    backend: str = option("colmap", "Camera recovery: colmap (pycolmap, incremental SfM).", choices=("colmap",))
    max_image_size: int = option(1600, "Images are downscaled for feature extraction to this longest side, pixels.")
    max_features: int = option(8192, "SIFT features per image at most.")
    exhaustive_max: int = option(200, "Match every pair up to this many images; sequential matching above.")
    use_masks: bool = option(False, "Extract features inside the masks only (turntable captures; the default keeps "
                                    "the static background, which helps hand-held scenes register).")
    min_registered_share: float = option(0.8, "Fewer registered images than this share: rejected sfm_failed.")
    threads: int = option(2, "COLMAP threads per asset.", significant=False)


FIELDS = [
    pa.field("camera_source", pa.string()),
    pa.field("images", pa.int32()),
    pa.field("registered", pa.int32()),
    pa.field("registered_share", pa.float64()),
    pa.field("reprojection_error_px", pa.float64()),
    pa.field("points3d", pa.int64()),
    pa.field("object_points", pa.int64()),
    pa.field("models", pa.int32()),
    pa.field("sfm_scale", pa.float64()),
    pa.field("sfm_center", vec3()),
    pa.field("colmap_version", pa.string()),
]


def _require():
    try:
        import pycolmap
    except ImportError as exc:
        raise Unavailable(f"sfm stage needs pycolmap ({exc}): {INSTALL}") from exc
    return pycolmap


def wants(inp) -> bool:
    return is_photo(inp) and not has_cameras(scene_dir(inp))


# ------------------------------------------------------------------ COLMAP
def colmap(image_dir: Path, names: list[str], cfg: SfmConfig, seed: int, mask_dir: Path | None = None) -> dict:
    """Run COLMAP on ``names`` in ``image_dir``.

    Returns {"cameras": {name: (K (3, 3) ours, c2w (4, 4) SfM frame)},
    "points": (n, 3), "error": mean reprojection error px, "models": count}.
    """
    pycolmap = _require()
    pycolmap.set_random_seed(int(seed) % (2**31))
    with tempfile.TemporaryDirectory(prefix="volsurf-sfm-") as tmp:
        db = Path(tmp) / "database.db"
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_PINHOLE"
        if mask_dir is not None:
            reader.mask_path = str(mask_dir)
        ext = pycolmap.FeatureExtractionOptions()
        ext.num_threads, ext.use_gpu, ext.max_image_size = cfg.threads, False, cfg.max_image_size
        ext.sift.max_num_features = cfg.max_features
        pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu)
        match = pycolmap.FeatureMatchingOptions()
        match.num_threads, match.use_gpu = cfg.threads, False
        if len(names) <= cfg.exhaustive_max:
            pycolmap.match_exhaustive(db, matching_options=match, device=pycolmap.Device.cpu)
        else:
            pycolmap.match_sequential(db, matching_options=match, device=pycolmap.Device.cpu)
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads, opts.random_seed = cfg.threads, int(seed) % (2**31)
        (Path(tmp) / "sparse").mkdir()
        models = pycolmap.incremental_mapping(db, image_dir, Path(tmp) / "sparse", options=opts)
    if not models:
        return {"cameras": {}, "points": np.zeros((0, 3)), "error": None, "models": 0}
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    cams = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        K = np.array(image.camera.calibration_matrix(), float)
        K[0, 2] -= 0.5  # COLMAP: the top-left pixel's centre is (0.5, 0.5); ours: (0, 0)
        K[1, 2] -= 0.5
        w2c = np.eye(4)
        w2c[:3] = np.array(image.cam_from_world().matrix(), float)
        cams[image.name] = (K, np.linalg.inv(w2c))
    pts = np.array([p.xyz for p in rec.points3D.values()], float).reshape(-1, 3)
    error = float(rec.compute_mean_reprojection_error())
    return {"cameras": cams, "points": pts, "error": error, "models": len(models)}


# ------------------------------------------------------------------ frame
def _inside(points: np.ndarray, views: list) -> tuple[np.ndarray, np.ndarray]:
    """Per point: views that see it, and of those, views whose mask holds it (views: (K, c2w, mask) each)."""
    from stages.geometry import cameras

    seen = np.zeros(len(points), np.int32)
    inside = np.zeros(len(points), np.int32)
    for K, c2w, mask in views:
        uv, z = cameras.project(points, K, c2w)
        u, v = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        h, w = mask.shape
        ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        seen += ok
        hit = np.zeros(len(points), bool)
        hit[ok] = mask[v[ok], u[ok]]
        inside += hit
    return seen, inside


def views_frame(points: np.ndarray, views: list) -> tuple[np.ndarray, float, int]:
    """(centre, scale, object points) mapping the SfM frame to the views frame, x' = (x - centre) * scale.

    The sparse points the masks agree on give a first centre and radius; the
    masks are carved on a ``CARVE_CELLS``-cube grid twice that radius around
    it; the carved cells' exact minimum bounding sphere sets centre and scale
    (diameter 1).
    """
    from stages.geometry.sphere import minimum_sphere

    if len(points) == 0:
        raise Rejected("sfm_failed", "COLMAP triangulated no points")
    seen, inside = _inside(points, views)
    obj = points[(seen > 0) & (inside >= OBJECT_POINT_AGREEMENT * seen)]
    if len(obj) < 4:
        obj = points
    c0 = np.median(obj, axis=0)
    r0 = float(np.percentile(np.linalg.norm(obj - c0, axis=1), 98)) or 1.0
    half = 2.0 * r0
    h = 2 * half / CARVE_CELLS
    idx = np.stack(np.meshgrid(*[np.arange(CARVE_CELLS)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centres = c0 - half + (idx + 0.5) * h
    s, i = _inside(centres, views)
    occ = centres[(s >= max(1, CARVE_MIN_SEEN * len(views))) & (i == s)]
    if len(occ) == 0:
        raise Rejected("sfm_failed", "the masks carve nothing with the recovered cameras", {"object_points": len(obj)})
    signs = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)])
    corners = (occ[:, None, :] + h / 2 * signs).reshape(-1, 3)
    centre, radius, _ = minimum_sphere(corners)
    return np.asarray(centre, float), 1.0 / (2.0 * float(radius)), len(obj)


def to_views_frame(c2w: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    out = np.array(c2w, float)
    out[:3, 3] = (out[:3, 3] - centre) * scale
    return out


# ------------------------------------------------------------------ stage
def run(inp, cfg: SfmConfig, rng) -> StageResult:

    if not is_photo(inp):
        return StageResult(columns={"camera_source": "render"})
    if has_cameras(scene_dir(inp)):
        return StageResult(columns={"camera_source": "user"})
    pycolmap = _require()
    per_image = view_masks(inp)
    images = [img for img, mask, _, _ in per_image if mask is not None]
    masks = {img.name: art.read_mask(m) for img, m, _, _ in per_image if m is not None}
    cols = {"camera_source": "sfm", "images": len(images), "colmap_version": str(getattr(pycolmap, "__version__", ""))}
    if len(images) < 2:
        raise Rejected("sfm_failed", f"{len(images)} masked images: structure from motion needs several",
                       {**cols, "registered": 0})
    image_dir = images[0].parent
    seed = int(rng.integers(0, 2**31 - 1))
    with tempfile.TemporaryDirectory(prefix="volsurf-sfm-masks-") as tmp:
        mask_dir = None
        if cfg.use_masks:
            mask_dir = Path(tmp)
            for name, m in masks.items():
                art.write_mask(mask_dir / f"{name}.png", m)
        res = colmap(image_dir, [p.name for p in images], cfg, seed, mask_dir)
    reg = len(res["cameras"])
    cols.update(registered=reg, registered_share=reg / len(images), reprojection_error_px=res["error"],
                points3d=len(res["points"]), models=res["models"])
    if reg < cfg.min_registered_share * len(images) or reg < 2:
        raise Rejected("sfm_failed", f"{reg} of {len(images)} images registered (< sfm.min_registered_share="
                       f"{cfg.min_registered_share}): give the scene cameras.json, or more overlapping, "
                       "textured photos",
                       cols)
    views = [(K, c2w, masks[name]) for name, (K, c2w) in res["cameras"].items()]
    try:
        centre, scale, n_obj = views_frame(res["points"], views)
    except Rejected as exc:
        raise Rejected(exc.reason, exc.message, {**cols, **exc.columns}) from None
    cols.update(object_points=n_obj, sfm_scale=scale, sfm_center=centre.tolist())
    out = {}
    for img in images:
        cam = res["cameras"].get(img.name)
        if cam is None:
            out[img.name] = None
            continue
        K, c2w = cam
        out[img.name] = {"K": K.ravel().tolist(), "c2w": to_views_frame(c2w, centre, scale).ravel().tolist(),
                         "c2w_sfm": c2w.ravel().tolist()}
    return StageResult(columns=cols, artifacts={ARTIFACT: art.writer(art.write_json, out)})


def preflight(cfg: SfmConfig) -> dict:
    pycolmap = _require()
    return {"pycolmap": str(getattr(pycolmap, "__version__", ""))}


STAGE = Stage(
    name="sfm",
    version=1,
    needs="segment",
    config=SfmConfig,
    fields=FIELDS,
    run=run,
    doc="Cameras for photo scenes without cameras.json: COLMAP structure from motion (pycolmap, CPU).",
    preflight=preflight,
    optional=True,
    wants=wants,
    applies=photo_domain,
    applies_to=is_photo,
)
