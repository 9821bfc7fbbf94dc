"""The card's pictures: thumbnails with the mask outlined, point-cloud panels, and :class:`Pictures`, which
makes each one once (cached by the source's key) for the browser's pages."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from manifests import io as mio
from manifests.schemas import STATUS_OK
from stages import artifacts as art

#: Grid thumbnail size (width, height), pixels; JPEG quality.
THUMB_SIZE = (160, 120)
THUMB_QUALITY = 80
#: Mask outline colour on thumbnails (RGB) and its width, pixels.
OUTLINE_RGB = (255, 64, 160)
OUTLINE_PX = 1
#: Point-cloud projections: panel size, pixels, and the points drawn at most.
POINTS_PANEL = 160
POINTS_MAX = 20000
CACHE_FILE = ".cache.json"
#: Source meshes drawn per ``volsurf card`` at most (about 0.1-0.3 s each here); the rest are drawn
#: by the next run (pictures are kept), so a first card of a huge, mostly rejected folder stays quick.
GALLERY_MAX_PER_RUN = 1000


def _png(img, fmt="PNG", **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kw)
    return buf.getvalue()


#: Packed renders (``artifacts.layout = packed``): a page cannot open a pack's members, so the asset page
#: carries this many of its views (evenly spaced) inline, as JPEGs this wide, with their stored masks.
PACKED_VIEWS = 8
PACKED_VIEW_WIDTH = 384


def inline_views(root: Path, views: list[dict]) -> None:
    """Replace the views' ``../artifacts/...`` links of a packed asset by ``data:`` URIs (in place):
    :data:`PACKED_VIEWS` of them inline, the others' pictures None (their cameras stay)."""
    import base64

    from PIL import Image

    step = max(1, -(-len(views) // PACKED_VIEWS))
    keep = set(range(0, len(views), step))
    for i, v in enumerate(views):
        image, mask = v.get("image"), v.get("mask")
        v["image"] = v["mask"] = None
        if i not in keep or not image:
            continue
        img = Image.fromarray(art.read_image(root / image[3:]))
        img.thumbnail((PACKED_VIEW_WIDTH, PACKED_VIEW_WIDTH), Image.BILINEAR)
        jpeg = base64.b64encode(_png(img, "JPEG", quality=THUMB_QUALITY)).decode()
        v["image"] = "data:image/jpeg;base64," + jpeg
        if mask:
            v["mask"] = "data:image/png;base64," + base64.b64encode(art.read_artifact_bytes(root / mask[3:])).decode()


# ------------------------------------------------------------------ pictures
def outline(mask: np.ndarray, width: int = OUTLINE_PX) -> np.ndarray:
    """Boundary pixels of a bool mask (H, W): inside, with a neighbour outside."""
    from scipy import ndimage

    if not mask.any():
        return mask
    inner = ndimage.binary_erosion(mask, iterations=width, border_value=0)
    return mask & ~inner


def thumbnail(image_path: Path, mask_path: Path | None, size=THUMB_SIZE) -> bytes:
    """JPEG of a view shrunk into ``size`` with its mask outline drawn on it."""
    from PIL import Image

    img = Image.fromarray(art.read_image(image_path))
    img.thumbnail(size, Image.BILINEAR)
    arr = np.asarray(img).copy()
    if mask_path is not None and art.exists(mask_path):
        m = Image.fromarray(art.mask_array(art.read_mask(mask_path))).resize(img.size, Image.NEAREST)
        arr[outline(np.asarray(m) > 127)] = OUTLINE_RGB
    return _png(Image.fromarray(arr), "JPEG", quality=THUMB_QUALITY)


def points_image(points: np.ndarray, panel: int = POINTS_PANEL) -> bytes:
    """Three orthographic projections (top x-y, front x-z, side y-z) of an (n, 4) cloud
    (x, y, z, conf), nearer points drawn last, coloured by confidence (viridis, 0..1)."""
    import matplotlib
    from PIL import Image, ImageDraw

    pts = np.asarray(points, np.float64)
    if len(pts) > POINTS_MAX:
        pts = pts[np.linspace(0, len(pts) - 1, POINTS_MAX).astype(int)]
    xyz, conf = pts[:, :3], np.clip(pts[:, 3] if pts.shape[1] > 3 else np.ones(len(pts)), 0, 1)
    lut = (matplotlib.colormaps["viridis"](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    colors = lut[(conf * 255).astype(int)]
    out = np.full((panel + 14, 3 * panel, 3), 24, np.uint8)
    half = float(np.abs(xyz).max()) * 1.05 if len(xyz) else 1.0
    half = half or 1.0
    # (horizontal axis, vertical axis, depth axis toward the viewer)
    for k, (a, b, d) in enumerate(((0, 1, 2), (0, 2, 1), (1, 2, 0))):
        depth = xyz[:, d] if d != 1 else -xyz[:, d]
        order = np.argsort(depth)
        u = ((xyz[order, a] / half + 1) / 2 * (panel - 1)).astype(int)
        v = ((1 - (xyz[order, b] / half + 1) / 2) * (panel - 1)).astype(int)
        ok = (u >= 0) & (u < panel) & (v >= 0) & (v < panel)
        out[14 + v[ok], k * panel + u[ok]] = colors[order][ok]
    img = Image.fromarray(out)
    d = ImageDraw.Draw(img)
    for k, name in enumerate(("top (x, y)", "front (x, z)", "side (y, z)")):
        d.text((k * panel + 4, 1), name, fill=(220, 220, 220))
        if k:
            d.line([(k * panel, 0), (k * panel, panel + 14)], fill=(80, 80, 80))
    return _png(img)


# ------------------------------------------------------------------ rows


class Pictures:
    """Thumbnails, point-cloud images and gallery renders, each made once per stage key."""

    def __init__(self, ds, folder: Path):
        self.ds, self.folder = ds, folder
        self.cache_path = folder / CACHE_FILE
        try:
            self.cache = json.loads(self.cache_path.read_text())
        except (OSError, ValueError):
            self.cache = {}
        self.gallery_jobs: list[dict] = []
        self.gallery_deferred = 0
        self.problems: list[str] = []

    def _fresh(self, kind: str, asset_id: str, key: str, rel: str) -> bool:
        return self.cache.get(kind, {}).get(asset_id) == key and (self.folder / rel).exists()

    def _mark(self, kind: str, asset_id: str, key: str) -> None:
        self.cache.setdefault(kind, {})[asset_id] = key

    def thumb(self, asset_id: str, render_row: dict, views: list[dict]) -> str | None:
        rel = f"thumbs/{asset_id}.jpg"
        if not views:
            return None
        if not self._fresh("thumb", asset_id, render_row["key"], rel):
            v = views[0]
            root = self.ds.root
            try:
                data = thumbnail(root / v["image"], root / v["mask"] if v.get("mask") else None)
            except OSError as exc:
                self.problems.append(f"{asset_id}: no thumbnail ({exc})")
                return None
            mio.atomic_write_bytes(self.folder / rel, data)
            self._mark("thumb", asset_id, render_row["key"])
        return rel

    def points(self, asset_id: str, row: dict) -> str | None:
        rel = f"points/{asset_id}.png"
        arts = row.get("artifacts") or []
        if not arts:
            return None
        if not self._fresh("points", asset_id, row["key"], rel):
            try:
                pts = art.read_npy(self.ds.root / arts[0])
            except (OSError, ValueError) as exc:
                self.problems.append(f"{asset_id}: no point-cloud picture ({exc})")
                return None
            mio.atomic_write_bytes(self.folder / rel, points_image(pts))
            self._mark("points", asset_id, row["key"])
        return rel

    def gallery(self, asset_id: str, ingest_row: dict | None) -> str | None:
        """The source-mesh picture (queued: drawn by :meth:`render_gallery`)."""
        if not ingest_row or ingest_row["status"] != STATUS_OK:
            return None

        mesh = self.ds.asset_dir("ingest", asset_id) / art.MESH_ARTIFACT
        if not art.exists(mesh):
            return None
        rel = f"gallery/{asset_id}.png"
        if not self._fresh("gallery", asset_id, ingest_row["key"], rel):
            if len(self.gallery_jobs) >= GALLERY_MAX_PER_RUN:
                self.gallery_deferred += 1
                return None
            self.gallery_jobs.append(
                {"mesh": str(mesh), "out": str(self.folder / rel), "id": asset_id, "key": ingest_row["key"]}
            )
        return rel

    def render_gallery(self) -> dict:
        from pipeline.card.gallery import render_many

        if not self.gallery_jobs:
            return {"rendered": 0, "given_up": []}
        (self.folder / "gallery").mkdir(parents=True, exist_ok=True)
        res = render_many(self.gallery_jobs, self.folder)
        for job in self.gallery_jobs:
            if Path(job["out"]).exists():
                self._mark("gallery", job["id"], job["key"])
        return res

    def save(self) -> None:
        mio.atomic_write_json(self.cache_path, self.cache)
