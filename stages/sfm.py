"""Stage ``sfm``: cameras for photo scenes that come without ``cameras.json``.

Structure from motion with COLMAP through ``pycolmap`` (CPU), every photo
accounted for (``docs/photos.md``):

- photos are seen upright (EXIF orientation applied: a PNG copy of each
  turned photo) and features are extracted with one camera per distinct
  upright image size, so portrait and landscape photos of one phone both
  register;
- matching is exhaustive up to ``sfm.exhaustive_max`` photos; above, each
  photo is matched with the ``sfm.match_window`` next in file-name order and
  its ``sfm.match_neighbours`` most similar by a bag of visual words built
  from the scene's own descriptors (retrieval), so pairs grow as n, not n²;
- incremental mapping keeps the model with the most registered photos, all
  within a time budget that follows the photo count (``sfm_timeout``);
- the lens model is chosen by measurement (:func:`choose_model`):
  ``SIMPLE_RADIAL``, then the principal point refined, then ``OPENCV``, each
  kept when bundle adjustment lowers the reprojection error enough;
- each photo that did not register gets the cause COLMAP's database and
  models give (:func:`_causes`), in the row and in ``sfm_failed``'s message.

Mesh assets step over the stage (``applies_to``: no row); scenes with
``cameras.json`` pass through (``camera_source = "user"``).

Our camera convention (``K`` + ``c2w``) has no distortion: ``cameras.json``
carries the lens as OpenCV coefficients (``distortion``) and the ``render``
stage resamples each photo and its mask to the pinhole ``K``
(``stages.photos.adopt_view``), so ``K`` + ``c2w`` describe the views exactly.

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

Artifact ``cameras.json``: per image file name ``K`` (9, the upright photo),
``c2w`` (16) in the views frame, ``c2w_sfm`` (16) in COLMAP's frame,
``orientation`` (EXIF), ``distortion`` (8 OpenCV coefficients; absent for a
pinhole), or ``null`` when not registered.
"""

from __future__ import annotations

import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests.schemas import vec3
from stages import artifacts as art
from stages.base import Rejected, Stage, StageResult, option
from stages.geometry.colmap import (  # noqa: F401  (the COLMAP helpers: re-exported for tests and bench)
    INSTALL,
    _require,
    budget_s,
    camera_distortion,
    choose_model,
    colmap,
    colmap_name,
)
from stages.photos import check_copy, has_cameras, is_photo, photo_domain, scene_dir, view_masks

ARTIFACT = art.CAMERAS_FILE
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
    exhaustive_max: int = option(
        60,
        "Match every pair up to this many photos; above, each photo with its "
        "sfm.match_window next and its sfm.match_neighbours most similar (retrieval).",
    )
    match_window: int = option(8, "Retrieval matching: photos next in file-name order each photo is matched with.")
    match_neighbours: int = option(
        12, "Retrieval matching: most similar photos (bag of visual words) each photo is matched with."
    )
    camera_model: str = option(
        "auto",
        "Lens model: auto (SIMPLE_RADIAL, then principal point and OPENCV kept where "
        "they lower the reprojection error), or a fixed COLMAP model.",
        choices=("auto", "SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"),
    )
    opencv_min_images: int = option(40, "auto: OPENCV is tried where every camera has this many registered photos.")
    model_min_gain: float = option(
        0.03, "auto: a richer lens model is kept when it lowers the mean reprojection error by this share."
    )
    budget_base_s: float = option(
        60.0,
        "COLMAP's time budget per scene: this, plus sfm.budget_per_photo_s per "
        "photo; past it the scene is rejected sfm_timeout.",
        significant=False,
    )
    budget_per_photo_s: float = option(
        3.5, "COLMAP's time budget per photo (see sfm.budget_base_s).", significant=False
    )
    use_masks: bool = option(
        False,
        "Extract features inside the masks only (turntable captures; the default keeps "
        "the static background, which helps hand-held scenes register).",
    )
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
    pa.field("unregistered", pa.int32()),
    pa.field("unregistered_photos", pa.list_(pa.string())),
    pa.field("photos_rotated", pa.int32()),
    pa.field("cameras", pa.int32()),
    pa.field("camera_model", pa.string()),
    pa.field("principal_point_refined", pa.bool_()),
    pa.field("camera_params", pa.list_(pa.list_(pa.float64()))),
    pa.field("model_trials", pa.list_(pa.string())),
    pa.field("matching", pa.string()),
    pa.field("sfm_budget_s", pa.float64()),
]


def wants(inp) -> bool:
    return is_photo(inp) and not has_cameras(scene_dir(inp))


# ------------------------------------------------------------------ frame
def _inside(points: np.ndarray, views: list) -> tuple[np.ndarray, np.ndarray]:
    """Per point: views that see it, and of those, views whose mask holds it (views: (K, c2w, mask) or
    (K, c2w, mask, OpenCV distortion coefficients or None) each)."""
    from stages.geometry import cameras
    from stages.photos import distort

    seen = np.zeros(len(points), np.int32)
    inside = np.zeros(len(points), np.int32)
    for view in views:
        K, c2w, mask = view[:3]
        uv, z = cameras.project(points, K, c2w)
        if len(view) > 3 and view[3] is not None:
            f, c = np.array([K[0, 0], K[1, 1]]), np.array([K[0, 2], K[1, 2]])
            uv = distort((uv - c) / f, view[3]) * f + c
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
#: Advice per cause of an unregistered photo, for ``sfm_failed``'s message.
ADVICE = {
    "not_extracted": "COLMAP could not read those photos (check the files)",
    "few_features": "those photos show too little texture (light, focus, or a textured surface under the object)",
    "no_matches": "those photos overlap no other photo enough (take photos between them)",
    "other_model": "the photos fall into disconnected groups (take photos that join the passes)",
    "not_registered": "those photos matched but could not be placed (more overlap between neighbouring photos)",
}


def failure_message(reg: int, n: int, cfg: SfmConfig, causes: dict[str, str]) -> str:
    """``sfm_failed``'s message: the registered count, the causes COLMAP gave by count, the fix for the main one."""
    counts: dict[str, int] = {}
    for cause in causes.values():
        key = cause.split(" ", 1)[0]
        counts[key] = counts.get(key, 0) + 1
    ranked = sorted(counts.items(), key=lambda kv: -kv[1])
    parts = ", ".join(f"{k} {v}" for k, v in ranked) or "no cause recorded"
    advice = ADVICE.get(ranked[0][0], "") if ranked else ""
    return (
        f"{reg} of {n} images registered (< sfm.min_registered_share={cfg.min_registered_share}); unregistered: "
        f"{parts}: {advice}; or give the scene cameras.json"
    )


def run(inp, cfg: SfmConfig, rng) -> StageResult:

    if not is_photo(inp):
        return StageResult(columns={"camera_source": "render"})
    if has_cameras(check_copy(inp)):  # ingest's copy, checked against its hashes (source_copy_changed)
        return StageResult(columns={"camera_source": "user"})
    from stages.photos import orientation, read_photo_mask

    pycolmap = _require()
    per_image = view_masks(inp)
    images = [img for img, mask, _, _ in per_image if mask is not None]
    rotated = sum(orientation(p) != 1 for p in images)
    cols = {
        "camera_source": "sfm",
        "images": len(images),
        "photos_rotated": rotated,
        "colmap_version": str(getattr(pycolmap, "__version__", "")),
        "sfm_budget_s": budget_s(cfg, len(images)),
    }
    if len(images) < 2:
        raise Rejected(
            "sfm_failed", f"{len(images)} masked images: structure from motion needs several", {**cols, "registered": 0}
        )
    from PIL import Image, ImageOps

    masks = {}
    for img, m, _, _ in per_image:
        if m is not None:
            with Image.open(img) as im:  # not an artifact: source photo
                size = ImageOps.exif_transpose(im).size
            masks[img.name] = read_photo_mask(m, img, (size[1], size[0]))
    image_dir = images[0].parent
    seed = int(rng.integers(0, 2**31 - 1))
    with tempfile.TemporaryDirectory(prefix="volsurf-sfm-masks-") as tmp:
        mask_dir = None
        if cfg.use_masks:
            mask_dir = Path(tmp)
            for img in images:
                art.write_mask(mask_dir / f"{colmap_name(img)}.png", masks[img.name])
        try:
            res = colmap(image_dir, [p.name for p in images], cfg, seed, mask_dir)
        except TimeoutError:
            raise Rejected(
                "sfm_timeout",
                f"COLMAP used its budget of {budget_s(cfg, len(images)):.0f} s for "
                f"{len(images)} photos: raise sfm.budget_per_photo_s (and runner.timeout_s), or lower "
                "sfm.max_features / sfm.exhaustive_max",
                {**cols, "registered": 0},
            ) from None
    reg = len(res["cameras"])
    unreg = res["unregistered"]
    cams_model = res["cameras_model"]
    kept = [t for t in res["trials"] if t["kept"]]
    cols.update(
        registered=reg,
        registered_share=reg / len(images),
        reprojection_error_px=res["error"],
        points3d=len(res["points"]),
        models=res["models"],
        unregistered=len(unreg),
        unregistered_photos=[f"{n}: {c}" for n, c in sorted(unreg.items())],
        cameras=len(cams_model),
        camera_model=cams_model[0]["model"] if cams_model else None,
        principal_point_refined=bool(kept and kept[-1]["principal_point"]),
        camera_params=[c["params"] for c in cams_model],
        model_trials=[
            f"{t['model']}{' +pp' if t['principal_point'] else ''}: {t['error_px']:.3f} px"
            f"{' (kept)' if t['kept'] else ''}"
            for t in res["trials"]
        ],
        matching=res["matching"],
    )
    if reg < cfg.min_registered_share * len(images) or reg < 2:
        raise Rejected("sfm_failed", failure_message(reg, len(images), cfg, unreg), cols)
    if unreg:
        warnings.warn(
            f"sfm: {len(unreg)} of {len(images)} photos not registered, left out of the views: "
            + "; ".join(f"{n}: {c}" for n, c in sorted(unreg.items())),
            stacklevel=1,
        )
    views = [(K, c2w, masks[name], coeffs) for name, (K, c2w, coeffs) in res["cameras"].items()]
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
        K, c2w, coeffs = cam
        out[img.name] = {
            "K": K.ravel().tolist(),
            "c2w": to_views_frame(c2w, centre, scale).ravel().tolist(),
            "c2w_sfm": c2w.ravel().tolist(),
            "orientation": orientation(img),
        }
        if coeffs is not None:
            out[img.name]["distortion"] = coeffs
    return StageResult(columns=cols, artifacts={ARTIFACT: art.writer(art.write_json, out)})


def preflight(cfg: SfmConfig) -> dict:
    pycolmap = _require()
    return {"pycolmap": str(getattr(pycolmap, "__version__", ""))}


STAGE = Stage(
    name="sfm",
    version=2,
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
