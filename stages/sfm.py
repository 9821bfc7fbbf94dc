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
    exhaustive_max: int = option(60, "Match every pair up to this many photos; above, each photo with its "
                                     "sfm.match_window next and its sfm.match_neighbours most similar (retrieval).")
    match_window: int = option(8, "Retrieval matching: photos next in file-name order each photo is matched with.")
    match_neighbours: int = option(12, "Retrieval matching: most similar photos (bag of visual words) each photo "
                                       "is matched with.")
    camera_model: str = option("auto", "Lens model: auto (SIMPLE_RADIAL, then principal point and OPENCV kept where "
                                       "they lower the reprojection error), or a fixed COLMAP model.",
                               choices=("auto", "SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"))
    opencv_min_images: int = option(40, "auto: OPENCV is tried where every camera has this many registered photos.")
    model_min_gain: float = option(0.03, "auto: a richer lens model is kept when it lowers the mean reprojection "
                                         "error by this share.")
    budget_base_s: float = option(60.0, "COLMAP's time budget per scene: this, plus sfm.budget_per_photo_s per "
                                        "photo; past it the scene is rejected sfm_timeout.", significant=False)
    budget_per_photo_s: float = option(3.5, "COLMAP's time budget per photo (see sfm.budget_base_s).",
                                       significant=False)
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


def _require():
    try:
        import pycolmap
    except ImportError as exc:
        raise Unavailable(f"sfm stage needs pycolmap ({exc}): {INSTALL}") from exc
    return pycolmap


def wants(inp) -> bool:
    return is_photo(inp) and not has_cameras(scene_dir(inp))


# ------------------------------------------------------------------ COLMAP
#: COLMAP camera models ``sfm.camera_model`` may name, and the OpenCV coefficients their extra parameters fill.
MODEL_COEFFS = {"SIMPLE_PINHOLE": (), "PINHOLE": (), "SIMPLE_RADIAL": (0,), "RADIAL": (0, 1),
                "OPENCV": (0, 1, 2, 3), "FULL_OPENCV": tuple(range(8))}
#: A principal point the refinement moves further than this share of the image size from the centre is not kept.
PP_MAX_OFFSET = 0.1
#: Photos with fewer SIFT keypoints than this are reported ``few_features``.
FEW_FEATURES = 100
#: Retrieval vocabulary: visual words, and descriptors per image used to build and describe with it.
VOCAB_WORDS = 256
VOCAB_DESCRIPTORS = 1500
VOCAB_ITERATIONS = 8


def _nearest(x: np.ndarray, words: np.ndarray) -> np.ndarray:
    """Index of the nearest word per row of ``x`` (squared distances as |x|^2 - 2 x.w + |w|^2)."""
    return np.argmin((words * words).sum(1)[None, :] - 2.0 * x @ words.T, axis=1)


def colmap_name(img: Path) -> str:
    """The name COLMAP sees a photo under: its own, or a PNG copy's for a photo turned by its EXIF orientation."""
    from stages.photos import orientation

    return img.name if orientation(img) == 1 else f"{img.name}.upright.png"


def _stage_images(images: list[Path], tmp: Path) -> tuple[Path, dict[str, str], dict[str, tuple[int, int]]]:
    """A folder COLMAP reads: the photos upright (EXIF orientation applied, a PNG copy of each turned one, a link
    to the others). Returns (folder, COLMAP name -> photo name, photo name -> upright (width, height))."""
    from PIL import Image, ImageOps

    folder = tmp / "images"
    folder.mkdir()
    names, sizes = {}, {}
    for img in images:
        name = colmap_name(img)
        if name != img.name:
            with Image.open(img) as im:
                up = ImageOps.exif_transpose(im).convert("RGB")
            up.save(folder / name, compress_level=1)
            sizes[img.name] = up.size
        else:
            (folder / name).symlink_to(img.resolve())
            with Image.open(img) as im:
                sizes[img.name] = im.size
        names[name] = img.name
    return folder, names, sizes


def _retrieval_pairs(db, window: int, neighbours: int, seed: int) -> list[tuple[str, str]]:
    """Image pairs to match in a large scene: each photo with the ``window`` next in file-name order (a capture
    walks around the object) and with its ``neighbours`` most similar photos by a bag of visual words (tf-idf over
    a k-means vocabulary of the scene's own SIFT descriptors; it closes loops and joins passes)."""
    images = sorted(db.read_all_images(), key=lambda im: im.name)
    names = [im.name for im in images]
    n = len(images)
    pairs = {(names[i], names[j]) for i in range(n) for j in range(i + 1, min(n, i + 1 + window))}
    desc = [np.asarray(getattr(d, "data", d), np.float32)[:VOCAB_DESCRIPTORS]  # pycolmap 4: FeatureDescriptors
            for d in (db.read_descriptors(im.image_id) for im in images)]
    pool = np.concatenate([d for d in desc if len(d)])
    rng = np.random.default_rng(seed)
    words = pool[rng.choice(len(pool), min(len(pool), VOCAB_WORDS), replace=False)]
    sample = pool[rng.choice(len(pool), min(len(pool), 30 * VOCAB_WORDS), replace=False)]
    for _ in range(VOCAB_ITERATIONS):  # Lloyd's k-means on a sample, distances by matrix products
        label = _nearest(sample, words)
        for k in range(len(words)):
            members = sample[label == k]
            if len(members):
                words[k] = members.mean(0)
    hist = np.zeros((n, len(words)))
    for i, d in enumerate(desc):
        if len(d):
            np.add.at(hist[i], _nearest(d, words), 1.0)
    idf = np.log(n / np.maximum(1.0, (hist > 0).sum(0)))
    tfidf = hist * idf
    tfidf /= np.maximum(1e-12, np.linalg.norm(tfidf, axis=1, keepdims=True))
    sim = tfidf @ tfidf.T
    np.fill_diagonal(sim, -1)
    for i in range(n):
        for j in np.argsort(-sim[i])[:neighbours]:
            pairs.add((names[min(i, j)], names[max(i, j)]))
    return sorted(pairs)


def _causes(db_path: Path, rec, models: dict, names: dict[str, str], min_inliers: int) -> dict[str, str]:
    """Per photo COLMAP did not register in the kept model: why, from what COLMAP recorded.

    ``not_extracted`` (COLMAP could not read it), ``few_features (n keypoints)``, ``no_matches`` (no pair with
    ``min_inliers`` geometrically verified matches), ``other_model (k images)`` (registered in a second,
    disconnected model), ``not_registered (best pair n inliers)`` (matched, but the mapper found too few 2D-3D
    correspondences to place it)."""
    import pycolmap

    registered = {im.name for im in rec.images.values() if im.has_pose}
    elsewhere = {}
    for m in models.values():
        if m is rec:
            continue
        for im in m.images.values():
            if im.has_pose:
                elsewhere[im.name] = m.num_reg_images()
    db = pycolmap.Database.open(str(db_path))
    try:
        by_id = {im.image_id: im.name for im in db.read_all_images()}
        keypoints = {name: db.num_keypoints_for_image(i) for i, name in by_id.items()}
        best = dict.fromkeys(by_id.values(), 0)
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, g in zip(pair_ids, geoms):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            k = len(g.inlier_matches)
            for i in (a, b):
                best[by_id[i]] = max(best[by_id[i]], k)
    finally:
        db.close()
    out = {}
    for cname, name in names.items():
        if cname in registered:
            continue
        if cname not in keypoints:
            out[name] = "not_extracted"
        elif keypoints[cname] < FEW_FEATURES:
            out[name] = f"few_features ({keypoints[cname]} keypoints)"
        elif best[cname] < min_inliers:
            out[name] = f"no_matches (best pair {best[cname]} verified matches)"
        elif cname in elsewhere:
            out[name] = f"other_model ({elsewhere[cname]} images)"
        else:
            out[name] = f"not_registered (best pair {best[cname]} verified matches)"
    return out


def camera_distortion(camera) -> tuple[np.ndarray, list[float] | None]:
    """A COLMAP camera as (K ours (3, 3), OpenCV distortion coefficients (8) or None for a pinhole)."""
    name = camera.model.name
    if name not in MODEL_COEFFS:
        raise ValueError(f"COLMAP camera model {name} has no OpenCV equivalent here")
    K = np.array(camera.calibration_matrix(), float)
    K[0, 2] -= 0.5  # COLMAP: the top-left pixel's centre is (0.5, 0.5); ours: (0, 0)
    K[1, 2] -= 0.5
    extra = [float(camera.params[i]) for i in camera.extra_params_idxs()]
    coeffs = [0.0] * 8
    for slot, value in zip(MODEL_COEFFS[name], extra):
        coeffs[slot] = value
    return K, (coeffs if any(coeffs) else None)


def _bundle(rec, focal: bool, principal: bool, extra: bool, threads: int) -> float:
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length, ba.refine_principal_point, ba.refine_extra_params = focal, principal, extra
    ba.print_summary = False
    try:
        ba.ceres.solver_options.num_threads = threads
    except AttributeError:
        pass
    pycolmap.bundle_adjustment(rec, ba)
    return float(rec.compute_mean_reprojection_error())


def _pp_ok(rec) -> bool:
    return all(abs(c.principal_point_x - c.width / 2) <= PP_MAX_OFFSET * c.width
               and abs(c.principal_point_y - c.height / 2) <= PP_MAX_OFFSET * c.height for c in rec.cameras.values())


def choose_model(rec, cfg: SfmConfig) -> tuple[object, list[dict]]:
    """The lens model by measurement: from the mapper's model (``sfm.camera_model``), bundle adjustment tries the
    principal point refined, then OPENCV (k1 k2 p1 p2) where every camera has ``sfm.opencv_min_images`` photos;
    a trial is kept when it lowers the mean reprojection error by ``sfm.model_min_gain`` (and the principal point
    stays within ``PP_MAX_OFFSET`` of the centre). Returns (reconstruction, trials [{model, principal_point,
    error_px, kept}])."""
    import pycolmap

    base_model = next(iter(rec.cameras.values())).model.name
    err = _bundle(rec, True, False, True, cfg.threads)
    trials = [{"model": base_model, "principal_point": False, "error_px": err, "kept": True}]
    if cfg.camera_model != "auto":
        return rec, trials
    pp = False
    trial = pycolmap.Reconstruction(rec)
    e = _bundle(trial, True, True, True, cfg.threads)
    keep = e <= err * (1 - cfg.model_min_gain) and _pp_ok(trial)
    trials.append({"model": base_model, "principal_point": True, "error_px": e, "kept": keep})
    if keep:
        rec, err, pp = trial, e, True
    per_camera = {}
    for im in rec.images.values():
        if im.has_pose:
            per_camera[im.camera_id] = per_camera.get(im.camera_id, 0) + 1
    if min(per_camera.values()) >= cfg.opencv_min_images:
        trial = pycolmap.Reconstruction(rec)
        for cid, cam in trial.cameras.items():
            K, coeffs = camera_distortion(cam)
            k = coeffs or [0.0] * 8
            new = pycolmap.Camera.create_from_model_name(cid, "OPENCV", float(K[0, 0]), cam.width, cam.height)
            new.params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, k[0], k[1], k[2], k[3]]
            trial.cameras[cid] = new
        e = _bundle(trial, True, pp, True, cfg.threads)
        keep = e <= err * (1 - cfg.model_min_gain) and _pp_ok(trial)
        trials.append({"model": "OPENCV", "principal_point": pp, "error_px": e, "kept": keep})
        if keep:
            rec, err = trial, e
    return rec, trials


def budget_s(cfg: SfmConfig, n: int) -> float:
    """Seconds the stage gives COLMAP for ``n`` photos (``sfm.budget_base_s`` + ``sfm.budget_per_photo_s`` * n)."""
    return cfg.budget_base_s + cfg.budget_per_photo_s * n


def colmap(image_dir: Path, names: list[str], cfg: SfmConfig, seed: int, mask_dir: Path | None = None) -> dict:
    """Run COLMAP on ``names`` in ``image_dir``.

    Returns {"cameras": {name: (K (3, 3) ours, c2w (4, 4) SfM frame, distortion (8) or None)},
    "points": (n, 3), "error": mean reprojection error px, "models": count, "unregistered": {name: cause},
    "cameras_model": [{camera, model, params, width, height, images}], "trials": [...], "matching": str,
    "timings": {step: s}}."""
    import threading
    import time

    pycolmap = _require()
    pycolmap.set_random_seed(int(seed) % (2**31))
    try:
        pycolmap.logging.minloglevel = 1  # warnings and errors only: they reach the row's ``warnings``
    except AttributeError:
        pass
    token = pycolmap.CancellationToken()
    timer = threading.Timer(budget_s(cfg, len(names)), token.cancel)
    timer.daemon = True
    timer.start()
    timings = {}
    try:
        with tempfile.TemporaryDirectory(prefix="volsurf-sfm-") as tmp:
            t0, c0 = time.perf_counter(), time.process_time()
            folder, cnames, sizes = _stage_images([image_dir / n for n in names], Path(tmp))
            db = Path(tmp) / "database.db"
            ext = pycolmap.FeatureExtractionOptions()
            ext.num_threads, ext.use_gpu, ext.max_image_size = cfg.threads, False, cfg.max_image_size
            ext.sift.max_num_features = cfg.max_features
            groups: dict[tuple[int, int], list[str]] = {}
            for cname, name in cnames.items():
                groups.setdefault(sizes[name], []).append(cname)
            model = "SIMPLE_RADIAL" if cfg.camera_model == "auto" else cfg.camera_model
            for size, group in sorted(groups.items()):  # one camera per distinct (upright) image size
                reader = pycolmap.ImageReaderOptions()
                reader.camera_model = model
                if mask_dir is not None:
                    reader.mask_path = str(mask_dir)
                pycolmap.extract_features(db, folder, image_names=sorted(group), camera_mode=pycolmap.CameraMode.SINGLE,
                                          reader_options=reader, extraction_options=ext, device=pycolmap.Device.cpu,
                                          cancellation_token=token)
            timings["extract_s"], timings["extract_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
            t0, c0 = time.perf_counter(), time.process_time()
            match = pycolmap.FeatureMatchingOptions()
            match.num_threads, match.use_gpu = cfg.threads, False
            if len(names) <= cfg.exhaustive_max:
                matching = "exhaustive"
                pycolmap.match_exhaustive(db, matching_options=match, device=pycolmap.Device.cpu,
                                          cancellation_token=token)
            else:
                matching = f"retrieval (window {cfg.match_window}, {cfg.match_neighbours} neighbours)"
                d = pycolmap.Database.open(str(db))
                try:
                    pairs = _retrieval_pairs(d, cfg.match_window, cfg.match_neighbours, int(seed) % (2**31))
                finally:
                    d.close()
                pair_file = Path(tmp) / "pairs.txt"
                pair_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
                imported = pycolmap.ImportedPairingOptions()
                imported.match_list_path = pair_file
                pycolmap.match_image_pairs(db, matching_options=match, pairing_options=imported,
                                           device=pycolmap.Device.cpu, cancellation_token=token)
                matching += f": {len(pairs)} pairs"
            timings["match_s"], timings["match_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
            t0, c0 = time.perf_counter(), time.process_time()
            opts = pycolmap.IncrementalPipelineOptions()
            opts.num_threads, opts.random_seed = cfg.threads, int(seed) % (2**31)
            (Path(tmp) / "sparse").mkdir()
            models = pycolmap.incremental_mapping(db, folder, Path(tmp) / "sparse", options=opts,
                                                  cancellation_token=token)
            timings["map_s"], timings["map_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
            if token.is_cancelled:
                raise TimeoutError
            if not models:
                unreg = _causes(db, pycolmap.Reconstruction(), {}, cnames, opts.min_num_matches)
                return {"cameras": {}, "points": np.zeros((0, 3)), "error": None, "models": 0,
                        "unregistered": unreg, "cameras_model": [], "trials": [], "matching": matching,
                        "timings": timings}
            rec = max(models.values(), key=lambda r: r.num_reg_images())
            unreg = _causes(db, rec, models, cnames, opts.min_num_matches)
    except InterruptedError as exc:  # pycolmap raises this when the token cancels a step
        raise TimeoutError(str(exc)) from exc
    finally:
        timer.cancel()
    t0, c0 = time.perf_counter(), time.process_time()
    rec, trials = choose_model(rec, cfg)
    timings["model_s"], timings["model_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
    cams, per_camera = {}, {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        K, coeffs = camera_distortion(image.camera)
        w2c = np.eye(4)
        w2c[:3] = np.array(image.cam_from_world().matrix(), float)
        cams[cnames[image.name]] = (K, np.linalg.inv(w2c), coeffs)
        per_camera[image.camera_id] = per_camera.get(image.camera_id, 0) + 1
    described = [{"camera": int(cid), "model": c.model.name, "params": [float(x) for x in c.params],
                  "width": int(c.width), "height": int(c.height), "images": per_camera.get(cid, 0)}
                 for cid, c in sorted(rec.cameras.items())]
    pts = np.array([p.xyz for p in rec.points3D.values()], float).reshape(-1, 3)
    error = float(rec.compute_mean_reprojection_error())
    return {"cameras": cams, "points": pts, "error": error, "models": len(models), "unregistered": unreg,
            "cameras_model": described, "trials": trials, "matching": matching, "timings": timings}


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
    return (f"{reg} of {n} images registered (< sfm.min_registered_share={cfg.min_registered_share}); unregistered: "
            f"{parts}: {advice}; or give the scene cameras.json")


def run(inp, cfg: SfmConfig, rng) -> StageResult:

    if not is_photo(inp):
        return StageResult(columns={"camera_source": "render"})
    if has_cameras(scene_dir(inp)):
        return StageResult(columns={"camera_source": "user"})
    from stages.photos import orientation, read_photo_mask

    pycolmap = _require()
    per_image = view_masks(inp)
    images = [img for img, mask, _, _ in per_image if mask is not None]
    rotated = sum(orientation(p) != 1 for p in images)
    cols = {"camera_source": "sfm", "images": len(images), "photos_rotated": rotated,
            "colmap_version": str(getattr(pycolmap, "__version__", "")), "sfm_budget_s": budget_s(cfg, len(images))}
    if len(images) < 2:
        raise Rejected("sfm_failed", f"{len(images)} masked images: structure from motion needs several",
                       {**cols, "registered": 0})
    from PIL import Image, ImageOps

    masks = {}
    for img, m, _, _ in per_image:
        if m is not None:
            with Image.open(img) as im:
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
            raise Rejected("sfm_timeout", f"COLMAP used its budget of {budget_s(cfg, len(images)):.0f} s for "
                           f"{len(images)} photos: raise sfm.budget_per_photo_s (and runner.timeout_s), or lower "
                           "sfm.max_features / sfm.exhaustive_max", {**cols, "registered": 0}) from None
    reg = len(res["cameras"])
    unreg = res["unregistered"]
    cams_model = res["cameras_model"]
    kept = [t for t in res["trials"] if t["kept"]]
    cols.update(registered=reg, registered_share=reg / len(images), reprojection_error_px=res["error"],
                points3d=len(res["points"]), models=res["models"], unregistered=len(unreg),
                unregistered_photos=[f"{n}: {c}" for n, c in sorted(unreg.items())], cameras=len(cams_model),
                camera_model=cams_model[0]["model"] if cams_model else None,
                principal_point_refined=bool(kept and kept[-1]["principal_point"]),
                camera_params=[c["params"] for c in cams_model],
                model_trials=[f"{t['model']}{' +pp' if t['principal_point'] else ''}: {t['error_px']:.3f} px"
                              f"{' (kept)' if t['kept'] else ''}" for t in res["trials"]],
                matching=res["matching"])
    if reg < cfg.min_registered_share * len(images) or reg < 2:
        raise Rejected("sfm_failed", failure_message(reg, len(images), cfg, unreg), cols)
    if unreg:
        warnings.warn(f"sfm: {len(unreg)} of {len(images)} photos not registered, left out of the views: "
                      + "; ".join(f"{n}: {c}" for n, c in sorted(unreg.items())), stacklevel=1)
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
        out[img.name] = {"K": K.ravel().tolist(), "c2w": to_views_frame(c2w, centre, scale).ravel().tolist(),
                         "c2w_sfm": c2w.ravel().tolist(), "orientation": orientation(img)}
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
