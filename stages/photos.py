"""Helpers the photo-domain stages share (``segment``, ``sfm``, ``render``): a
scene's images, the mask each one uses and where it came from.

A photo scene reaches the stages as the ingest stage's copy of its folder
(``artifacts/ingest/<id>/source/``: ``images/``, optional ``masks/``,
``cameras.json``, ``prompt.txt`` and the mesh). User masks always win; an
image without one uses the ``segment`` stage's mask.
"""

from __future__ import annotations

from pathlib import Path

from stages import artifacts as art

#: The ingest stage's copy of the scene folder (``stages.ingest.SOURCE_DIR``).
SOURCE_DIR = art.SOURCE_DIR
#: The segment stage's per-image record (box, score, mask area).
SEGMENTS = art.SEGMENTS_FILE
SUFFIXES = (".png", ".jpg", ".jpeg")  # stages.sources.PHOTO_SUFFIXES
CAMERAS_FILE = art.CAMERAS_FILE
PROMPT_FILE = art.PROMPT_FILE
#: Reason code of an asset whose kept source copy was changed after ingest wrote it.
SOURCE_COPY_CHANGED = "source_copy_changed"


def photo_domain(domain) -> bool:
    """Whether a domain can hold photo scenes: a folder source (generators make meshes only)."""
    return not str(getattr(domain, "source", "") or "").startswith("generator:")


def is_photo(inp) -> bool:
    return inp.rows["ingest"].get("format") == "photos"


def scene_dir(inp) -> Path:
    """The ingest stage's copy of the photo scene (a folder on disk; extracted from a pack)."""
    return art.local_folder(inp.path("ingest", SOURCE_DIR))


def check_copy(inp) -> Path:
    """The ingest stage's copy of the asset's source (``source/``), its files checked against ingest's
    ``source_sha256.json`` (datasets ingested before the digests were recorded have none).

    Raises
    ------
    StageFailure
      ``source_copy_changed``: a file is missing or was changed after ingest wrote it.
    """
    from stages.base import StageFailure

    folder, digests = scene_dir(inp), inp.path("ingest", art.SOURCE_DIGESTS)
    if art.exists(digests):
        try:
            art.check_source_copy(folder, digests)
        except art.CopyChanged as exc:
            raise StageFailure(SOURCE_COPY_CHANGED, str(exc)) from exc
    return folder


def _stems(folder: Path) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in SUFFIXES}


def scene_images(scene: Path) -> list[tuple[Path, Path | None]]:
    """(image, user mask or None) per photo of a scene, in file-name order."""
    masks = _stems(scene / "masks")
    return [(p, masks.get(p.stem)) for p in _stems(scene / "images").values()]


def has_cameras(scene: Path) -> bool:
    return (scene / CAMERAS_FILE).is_file()


def segments(inp) -> dict:
    """The segment stage's per-image record ({} when it predicted nothing)."""
    if "segment" not in inp.artifact_dirs or not art.is_file(inp.path("segment", SEGMENTS)):
        return {}

    return art.read_json(inp.path("segment", SEGMENTS))


def view_masks(inp) -> list[tuple[Path, Path | None, str | None, dict]]:
    """Per image: (image, mask path or None, mask source, segment record).

    Mask source ``user`` (the scene's masks/), ``grounded_sam2`` (the segment
    stage's), or None when neither exists.
    """
    segs = segments(inp)
    seg_dir = art.local_folder(inp.path("segment")) if "segment" in inp.artifact_dirs else None
    out = []
    for img, user in scene_images(scene_dir(inp)):
        if user is not None:
            out.append((img, user, "user", {}))
        elif img.stem in segs and seg_dir is not None:
            seg = segs[img.stem]
            out.append((img, seg_dir / seg["mask"], seg.get("backend", "grounded_sam2"), seg))
        else:
            out.append((img, None, None, {}))
    return out


# ------------------------------------------------------------------ orientation
#: The EXIF tag of a photo's orientation (1: stored upright; 2-8: mirror and/or rotate to display).
EXIF_ORIENTATION = 0x0112


#: EXIF orientation -> the PIL transpose that shows the photo upright (as ``PIL.ImageOps.exif_transpose``).
TRANSPOSES = {2: 0, 3: 3, 4: 1, 5: 5, 6: 4, 7: 6, 8: 2}  # Image.Transpose values


def orientation(path: Path) -> int:
    """A photo's EXIF orientation (1 when it has none)."""
    from PIL import Image

    with Image.open(path) as im:  # not an artifact: source photo
        value = im.getexif().get(EXIF_ORIENTATION, 1)
    return int(value) if value in range(1, 9) else 1


def read_photo(path: Path):
    """(H, W, 3) uint8 RGB of a photo as it is shown: its EXIF orientation applied.

    Every photo-domain stage reads images through here, so masks, cameras and
    views all live in the upright frame."""
    import numpy as np
    from PIL import Image, ImageOps

    with Image.open(path) as im:  # not an artifact: source photo
        return np.asarray(ImageOps.exif_transpose(im).convert("RGB"))


def read_photo_mask(path: Path, image: Path, shape: tuple[int, int]):
    """(H, W) bool mask of ``image`` in the upright frame of ``shape`` (the upright image's height and width).

    A mask with its own EXIF orientation is turned by it. A mask stored in the
    photo's stored frame (its size is the stored and not the upright size: a
    90° turn) gets the photo's orientation; other masks are taken as drawn on
    the upright photo."""
    import numpy as np
    from PIL import Image, ImageOps

    with Image.open(path) as im:  # not an artifact: source photo
        m = ImageOps.exif_transpose(im)
        turn = orientation(image)
        if (m.height, m.width) != tuple(shape) and (m.width, m.height) == tuple(shape) and turn != 1:
            m = m.transpose(TRANSPOSES[turn])
        return np.asarray(m.convert("L")) > 0


# ------------------------------------------------------------------ lens distortion
#: Coefficients of the OpenCV lens model, in OpenCV's order: k1 k2 p1 p2 k3 k4 k5 k6.
DISTORTION_COEFFS = 8


def distortion_coeffs(values) -> list[float] | None:
    """A ``distortion`` field (1 to 8 numbers, OpenCV order) as the 8 coefficients, None when absent or all zero."""
    if values is None:
        return None
    vals = [float(v) for v in values]
    if not 1 <= len(vals) <= DISTORTION_COEFFS:
        raise ValueError(
            f"distortion has {len(vals)} coefficients; give 1 to {DISTORTION_COEFFS} in OpenCV order "
            "(k1 k2 p1 p2 k3 k4 k5 k6)"
        )
    vals += [0.0] * (DISTORTION_COEFFS - len(vals))
    return vals if any(vals) else None


def distort(xy, coeffs):
    """Normalized pinhole coordinates (n, 2) through the OpenCV lens model (COLMAP's OPENCV / FULL_OPENCV)."""
    import numpy as np

    k1, k2, p1, p2, k3, k4, k5, k6 = coeffs
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], -1)


def undistort(image, mask, K, coeffs):
    """Resample a photo and its mask taken through ``K`` and a lens with ``coeffs`` into the pinhole camera ``K``.

    The output keeps the size and ``K`` (so ``K`` + ``c2w`` describe it
    exactly); each output pixel reads the photo where the lens put its ray
    (bilinear; outside the photo: black and not in the mask)."""
    import numpy as np
    from scipy import ndimage

    K = np.asarray(K, float).reshape(3, 3)
    h, w = mask.shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    xy = np.stack([(u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], -1)
    d = distort(xy, coeffs)
    src = np.stack([K[1, 1] * d[..., 1] + K[1, 2], K[0, 0] * d[..., 0] + K[0, 1] * d[..., 1] + K[0, 2]])
    out = np.empty_like(image)
    for c in range(image.shape[2]):
        out[..., c] = np.clip(
            ndimage.map_coordinates(image[..., c].astype(np.float32), src, order=1, cval=0.0) + 0.5, 0, 255
        ).astype(np.uint8)
    m = ndimage.map_coordinates(mask.astype(np.float32), src, order=1, cval=0.0) >= 0.5
    return out, m


def adopt_view(image: Path, mask: Path, cam: dict | None):
    """A photo and its mask as a view: upright (EXIF), undistorted when ``cam`` brings ``distortion``.

    Returns (image (H, W, 3) uint8, mask (H, W) bool, record) with record
    {"orientation": EXIF value, "undistorted": bool}. A mask of another size or a bad ``distortion`` field:
    rejected ``bad_photo``."""
    from stages.base import Rejected

    img = read_photo(image)
    m = read_photo_mask(mask, image, img.shape[:2])
    if m.shape != img.shape[:2]:
        raise Rejected(
            "bad_photo",
            f"mask {mask.name} is {m.shape[1]}x{m.shape[0]}, photo {image.name} "
            f"{img.shape[1]}x{img.shape[0]} (upright): give masks the photo's size",
        )
    try:
        coeffs = distortion_coeffs(cam.get("distortion")) if isinstance(cam, dict) and "K" in cam else None
    except (TypeError, ValueError) as exc:
        raise Rejected("bad_photo", f"cameras.json {image.name}: {exc}") from None
    if coeffs is not None:
        img, m = undistort(img, m, cam["K"], coeffs)
    return img, m, {"orientation": orientation(image), "undistorted": coeffs is not None}
