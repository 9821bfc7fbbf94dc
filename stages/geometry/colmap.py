"""COLMAP through ``pycolmap`` for a photo scene: photos staged upright, features with one camera per image
size, exhaustive or retrieval matching, incremental mapping in a time budget, the lens model chosen by
measurement, and the cause of every photo that did not register. The ``sfm`` stage (:mod:`stages.sfm`)
turns its result into views."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from stages.base import Unavailable

#: COLMAP camera models ``sfm.camera_model`` may name, and the OpenCV coefficients their extra parameters fill.
MODEL_COEFFS = {
    "SIMPLE_PINHOLE": (),
    "PINHOLE": (),
    "SIMPLE_RADIAL": (0,),
    "RADIAL": (0, 1),
    "OPENCV": (0, 1, 2, 3),
    "FULL_OPENCV": tuple(range(8)),
}
#: A principal point the refinement moves further than this share of the image size from the centre is not kept.
PP_MAX_OFFSET = 0.1
#: Photos with fewer SIFT keypoints than this are reported ``few_features``.
FEW_FEATURES = 100
#: Retrieval vocabulary: visual words, and descriptors per image used to build and describe with it.
VOCAB_WORDS = 256
VOCAB_DESCRIPTORS = 1500
VOCAB_ITERATIONS = 8


INSTALL = "pip install pycolmap (or the photos extra: pip install 'volsurf[photos]')"


def _require():
    try:
        import pycolmap
    except ImportError as exc:
        raise Unavailable(f"sfm stage needs pycolmap ({exc}): {INSTALL}") from exc
    return pycolmap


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
            with Image.open(img) as im:  # not an artifact: source photo
                up = ImageOps.exif_transpose(im).convert("RGB")
            up.save(folder / name, compress_level=1)
            sizes[img.name] = up.size
        else:
            (folder / name).symlink_to(img.resolve())
            with Image.open(img) as im:  # not an artifact: source photo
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
    desc = [
        np.asarray(getattr(d, "data", d), np.float32)[:VOCAB_DESCRIPTORS]  # pycolmap 4: FeatureDescriptors
        for d in (db.read_descriptors(im.image_id) for im in images)
    ]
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
        for pid, g in zip(pair_ids, geoms, strict=False):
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
    for slot, value in zip(MODEL_COEFFS[name], extra, strict=False):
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
    return all(
        abs(c.principal_point_x - c.width / 2) <= PP_MAX_OFFSET * c.width
        and abs(c.principal_point_y - c.height / 2) <= PP_MAX_OFFSET * c.height
        for c in rec.cameras.values()
    )


def choose_model(rec, cfg) -> tuple[object, list[dict]]:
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


def budget_s(cfg, n: int) -> float:
    """Seconds the stage gives COLMAP for ``n`` photos (``sfm.budget_base_s`` + ``sfm.budget_per_photo_s`` * n)."""
    return cfg.budget_base_s + cfg.budget_per_photo_s * n


def colmap(image_dir: Path, names: list[str], cfg, seed: int, mask_dir: Path | None = None) -> dict:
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
            for _size, group in sorted(groups.items()):  # one camera per distinct (upright) image size
                reader = pycolmap.ImageReaderOptions()
                reader.camera_model = model
                if mask_dir is not None:
                    reader.mask_path = str(mask_dir)
                pycolmap.extract_features(
                    db,
                    folder,
                    image_names=sorted(group),
                    camera_mode=pycolmap.CameraMode.SINGLE,
                    reader_options=reader,
                    extraction_options=ext,
                    device=pycolmap.Device.cpu,
                    cancellation_token=token,
                )
            timings["extract_s"], timings["extract_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
            t0, c0 = time.perf_counter(), time.process_time()
            match = pycolmap.FeatureMatchingOptions()
            match.num_threads, match.use_gpu = cfg.threads, False
            if len(names) <= cfg.exhaustive_max:
                matching = "exhaustive"
                pycolmap.match_exhaustive(
                    db, matching_options=match, device=pycolmap.Device.cpu, cancellation_token=token
                )
            else:
                matching = f"retrieval (window {cfg.match_window}, {cfg.match_neighbours} neighbours)"
                d = pycolmap.Database.open(str(db))
                try:
                    pairs = _retrieval_pairs(d, cfg.match_window, cfg.match_neighbours, int(seed) % (2**31))
                finally:
                    d.close()
                pair_file = Path(tmp) / "pairs.txt"
                pair_lines = "".join(f"{a} {b}\n" for a, b in pairs)
                pair_file.write_text(pair_lines)  # not an artifact: COLMAP's scratch pair list
                imported = pycolmap.ImportedPairingOptions()
                imported.match_list_path = pair_file
                pycolmap.match_image_pairs(
                    db,
                    matching_options=match,
                    pairing_options=imported,
                    device=pycolmap.Device.cpu,
                    cancellation_token=token,
                )
                matching += f": {len(pairs)} pairs"
            timings["match_s"], timings["match_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
            t0, c0 = time.perf_counter(), time.process_time()
            opts = pycolmap.IncrementalPipelineOptions()
            opts.num_threads, opts.random_seed = cfg.threads, int(seed) % (2**31)
            (Path(tmp) / "sparse").mkdir()
            models = pycolmap.incremental_mapping(
                db, folder, Path(tmp) / "sparse", options=opts, cancellation_token=token
            )
            timings["map_s"], timings["map_cpu_s"] = time.perf_counter() - t0, time.process_time() - c0
            if token.is_cancelled:
                raise TimeoutError
            if not models:
                unreg = _causes(db, pycolmap.Reconstruction(), {}, cnames, opts.min_num_matches)
                return {
                    "cameras": {},
                    "points": np.zeros((0, 3)),
                    "error": None,
                    "models": 0,
                    "unregistered": unreg,
                    "cameras_model": [],
                    "trials": [],
                    "matching": matching,
                    "timings": timings,
                }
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
    described = [
        {
            "camera": int(cid),
            "model": c.model.name,
            "params": [float(x) for x in c.params],
            "width": int(c.width),
            "height": int(c.height),
            "images": per_camera.get(cid, 0),
        }
        for cid, c in sorted(rec.cameras.items())
    ]
    pts = np.array([p.xyz for p in rec.points3D.values()], float).reshape(-1, 3)
    error = float(rec.compute_mean_reprojection_error())
    return {
        "cameras": cams,
        "points": pts,
        "error": error,
        "models": len(models),
        "unregistered": unreg,
        "cameras_model": described,
        "trials": trials,
        "matching": matching,
        "timings": timings,
    }
