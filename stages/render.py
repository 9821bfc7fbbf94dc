"""Stage ``render``: off-screen multi-view images with exact cameras, masks and depth.

The textured source of every asset that passed ``metrics`` is placed in the
normalized frame (x' = (x - center) * scale: min-sphere center at the
origin, diameter 1 — the "extent" camera distances multiply) and rendered
with PyVista/VTK off-screen on a black background. One render per view; the
colour buffer and the z-buffer are read from that same frame (VTK's
``vtkWindowToImageFilter`` with re-rendering off, and the window's z-buffer):
the mask comes from the z-buffer (dark texels are not background) and depth
is the distance along the optical axis in normalized units (0 = background).

Cameras and conventions: ``stages.geometry.cameras`` (OpenCV, c2w). Per view
a row in the ``views`` manifest; per asset a ``render`` row with the lights,
shading and quality counts.

Artifacts per asset, each chosen by ``render.outputs``: ``images/NNN.png``
(RGB), ``masks/NNN.png`` (1-bit, 1 = object), ``depth/NNN.png`` (16-bit,
normalized units through the row's ``depth_offset`` and ``depth_step``, 0
off-object), all written and read through :mod:`stages.artifacts`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from stages import artifacts as art
from stages.base import ConfigValueError, Rejected, Stage, StageResult, Unavailable, check_config, option
from stages.geometry import cameras
from stages.ingest import MESH_ARTIFACT, SOURCE_DIR  # artifact-name constants only
from stages.sources import load_contained, texture_image

INSTALL_HINT = (
    "no working off-screen OpenGL for VTK. VTK's wheels render through EGL or OSMesa: install Mesa's EGL and "
    "software driver (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri; Fedora: dnf install mesa-libEGL "
    "mesa-dri-drivers) or OSMesa (apt-get install libosmesa6), or on a GPU box the NVIDIA driver with its EGL library"
)
NEUTRAL_COLOR = (0.7, 0.7, 0.7)
#: What ``render.outputs`` can name (each view's RGB image, mask and depth map).
OUTPUTS = ("rgb", "mask", "depth")
#: Views whose mask covers less than this share of the image are "empty".
DEFAULT_MIN_COVERAGE = 0.002
#: A view is "saturated" when more than this share of its mask's pixels is
#: white (255 in all channels): flagged and counted, never fixed or rejected.
SATURATED_VIEW_SHARE = 0.05


@dataclass(frozen=True)
class RenderConfig:
    preset: str = option(
        "generic",
        "Protocol preset the values below came from: generic, corals or human.",
        choices=("generic", "corals", "human"),
    )
    width: int = option(682, "Image width, pixels.")
    height: int = option(512, "Image height, pixels.")
    views: int = option(40, "Views per object.")
    azimuth_range: tuple = option((0.0, 360.0), "Camera azimuth range, degrees (uniform).")
    max_elevation_deg: float = option(84.0, "Cameras stay below this |elevation| (area-uniform on the band).")
    min_elevation_deg: float = option(-84.0, "Lowest camera elevation, degrees.")
    distance_range: tuple = option(
        (3.0, 3.7), "Camera distance to the focal point, multiples of the extent (diameter 1)."
    )
    distance_bias: float = option(1.5, "Distance = lo + (hi - lo) * u**bias, u uniform: > 1 favours closer views.")
    focal_jitter: float = option(0.03, "Focal point offset, uniform per axis in +-this, multiples of the extent.")
    fov_range: tuple = option((24.0, 28.0), "Vertical field of view range, degrees (uniform).")
    up: tuple = option((0.0, 0.0, 1.0), "Camera up vector.")
    image_shift: float = option(
        0.0, "Random image translation, up to this share of width/height, black-padded (corals)."
    )
    lights_range: tuple = option((25, 35), "Number of scene lights (inclusive range), at evenly spaced azimuths.")
    light_elevation_range: tuple = option((-80.0, 80.0), "Light elevations, degrees (uniform).")
    light_intensity_range: tuple = option((0.13, 0.16), "Light intensity range.")
    ambient_range: tuple = option((0.15, 0.30), "Ambient coefficient range.")
    diffuse_range: tuple = option((0.5, 0.7), "Diffuse coefficient range.")
    specular_range: tuple = option((0.15, 0.3), "Specular coefficient range.")
    specular_power_range: tuple = option((5.0, 10.0), "Specular power range.")
    opacity: float = option(1.0, "Surface opacity.")
    min_coverage: float = option(
        DEFAULT_MIN_COVERAGE, "A view whose mask covers less than this share of the image is empty."
    )
    saturated_flag_share: float = option(
        SATURATED_VIEW_SHARE,
        "A view with more than this share of its mask's pixels at 255 in all channels counts as "
        "saturated (views_saturated; flagged, not rejected).",
    )
    max_mask_border_share: float = option(0.5, "Photos: masks holding more of the border than this share get QA flags.")
    max_bad_view_share: float = option(
        0.1, "Reject the asset when more than this share of views is empty, clipped or black."
    )
    png_compression: int = option(
        3, "PNG compression level 0-9 of images and masks (3: as fast as 1, 6% smaller).", significant=False
    )
    outputs: tuple = option(OUTPUTS, "What is written per view: any of rgb, mask, depth (flags and cameras always).")

    def __post_init__(self):
        unknown = sorted(set(self.outputs) - set(OUTPUTS))
        if unknown:
            raise ConfigValueError(
                f"render.outputs {list(self.outputs)}: unknown {unknown}; choose from {list(OUTPUTS)}"
            )
        check_config(
            self,
            "render",
            ordered=(
                "azimuth_range",
                "distance_range",
                "fov_range",
                "lights_range",
                "light_elevation_range",
                "light_intensity_range",
                "ambient_range",
                "diffuse_range",
                "specular_range",
                "specular_power_range",
            ),
            width=(16, 16384),
            height=(16, 16384),
            views=(1, 100_000),
            max_elevation_deg=(-90.0, 90.0),
            min_elevation_deg=(-90.0, 90.0),
            distance_range=(1e-6, None),
            distance_bias=(1e-6, None),
            focal_jitter=(0.0, None),
            fov_range=(1.0, 179.0),
            lights_range=(0, 1000),
            image_shift=(0.0, 0.5),
            light_intensity_range=(0.0, None),
            opacity=(0.0, 1.0),
            min_coverage=(0.0, 1.0),
            max_bad_view_share=(0.0, 1.0),
            png_compression=(0, 9),
            up=(None, None),
        )
        if self.min_elevation_deg > self.max_elevation_deg:
            raise ConfigValueError(
                f"render.min_elevation_deg = {self.min_elevation_deg}: must be <= "
                f"render.max_elevation_deg = {self.max_elevation_deg}"
            )
        if len(self.up) != 3 or not any(self.up):
            raise ConfigValueError(f"render.up = {self.up!r}: must be a non-zero 3-vector")


PRESETS = {
    "generic": {},
    "human": {
        "preset": "human",
        "ambient_range": [0.22, 0.33],
        "diffuse_range": [0.5, 0.7],
        "specular_range": [0.16, 0.3],
        "specular_power_range": [5.0, 10.0],
    },
    "corals": {
        "preset": "corals",
        "width": 1024,
        "height": 768,
        "fov_range": [22.0, 40.0],
        "image_shift": 0.03,
        "lights_range": [32, 32],
        "light_elevation_range": [10.0, 80.0],
        "light_intensity_range": [0.18, 0.18],
        "ambient_range": [0.2, 0.2],
        "diffuse_range": [0.9, 0.9],
        "specular_range": [0.4, 0.4],
        "specular_power_range": [5.0, 10.0],
        "opacity": 1.0,
    },
}

FIELDS = [
    pa.field("preset", pa.string()),
    pa.field("views", pa.int32()),
    pa.field("views_bad", pa.int32()),
    pa.field("views_empty", pa.int32()),
    pa.field("views_clipped", pa.int32()),
    pa.field("views_black", pa.int32()),
    pa.field("views_saturated", pa.int32()),
    pa.field("width", pa.int32()),
    pa.field("height", pa.int32()),
    pa.field("material", pa.string()),
    pa.field("lights", pa.int32()),
    pa.field("light_azimuth_deg", pa.list_(pa.float64())),
    pa.field("light_elevation_deg", pa.list_(pa.float64())),
    pa.field("light_intensity", pa.list_(pa.float64())),
    pa.field("ambient", pa.float64()),
    pa.field("diffuse", pa.float64()),
    pa.field("specular", pa.float64()),
    pa.field("specular_power", pa.float64()),
    pa.field("opacity", pa.float64()),
    pa.field("backend", pa.string()),
    pa.field("seconds_per_view", pa.float64()),
    pa.field("mask_source", pa.string()),
    pa.field("camera_source", pa.string()),
    pa.field("frame", pa.string()),
    pa.field("views_unregistered", pa.int32()),
    pa.field("views_mask_qa", pa.int32()),
    pa.field("views_rotated", pa.int32()),
    pa.field("views_undistorted", pa.int32()),
]

VIEW_FIELDS = [
    pa.field("view", pa.int32()),
    pa.field("image", pa.string()),
    pa.field("mask", pa.string()),
    pa.field("depth", pa.string()),
    pa.field("depth_offset", pa.float64()),
    pa.field("depth_step", pa.float64()),
    pa.field("K", pa.list_(pa.float64(), 9)),
    pa.field("c2w", pa.list_(pa.float64(), 16)),
    pa.field("position", pa.list_(pa.float64(), 3)),
    pa.field("quaternion", pa.list_(pa.float64(), 4)),
    pa.field("distance", pa.float64()),
    pa.field("azimuth_deg", pa.float64()),
    pa.field("elevation_deg", pa.float64()),
    pa.field("jitter", pa.list_(pa.float64(), 3)),
    pa.field("fov_deg", pa.float64()),
    pa.field("width", pa.int32()),
    pa.field("height", pa.int32()),
    pa.field("shift_px", pa.list_(pa.int32(), 2)),
    pa.field("coverage", pa.float64()),
    pa.field("empty", pa.bool_()),
    pa.field("clipped", pa.bool_()),
    pa.field("black", pa.bool_()),
    pa.field("saturated_share", pa.float64()),
    pa.field("black_share", pa.float64()),
    pa.field("saturated", pa.bool_()),
    pa.field("mask_source", pa.string()),
    pa.field("mask_area", pa.int64()),
    pa.field("mask_border_share", pa.float64()),
    pa.field("mask_qa", pa.string()),
    pa.field("box_score", pa.float64()),
]


# ------------------------------------------------------------------ sampling
def sample_cameras(cfg: RenderConfig, rng) -> list[dict]:
    """Every view's camera, from the asset's rng (deterministic per seed)."""
    az, el = cameras.sample_directions(cfg.views, cfg.max_elevation_deg, rng, cfg.min_elevation_deg)
    lo, hi = cfg.azimuth_range
    az = lo + (az / 360.0) * (hi - lo)
    u = rng.uniform(size=cfg.views)
    dist = cfg.distance_range[0] + (cfg.distance_range[1] - cfg.distance_range[0]) * u**cfg.distance_bias
    jit = rng.uniform(-cfg.focal_jitter, cfg.focal_jitter, size=(cfg.views, 3))
    fov = rng.uniform(cfg.fov_range[0], cfg.fov_range[1], size=cfg.views)
    sx = np.round(rng.uniform(-cfg.image_shift, cfg.image_shift, size=cfg.views) * cfg.width).astype(int)
    sy = np.round(rng.uniform(-cfg.image_shift, cfg.image_shift, size=cfg.views) * cfg.height).astype(int)
    out = []
    up = np.asarray(cfg.up, float)
    for i in range(cfg.views):
        focal = jit[i]
        pos = focal + dist[i] * cameras.direction(az[i], el[i])
        c2w = cameras.look_at(pos, focal, up)
        K = cameras.intrinsics(cfg.width, cfg.height, fov[i], (int(sx[i]), int(sy[i])))
        out.append(
            dict(
                view=i,
                position=pos,
                focal=focal,
                c2w=c2w,
                K=K,
                distance=float(dist[i]),
                azimuth_deg=float(az[i]),
                elevation_deg=float(el[i]),
                jitter=focal,
                fov_deg=float(fov[i]),
                shift=(int(sx[i]), int(sy[i])),
            )
        )
    return out


def sample_lighting(cfg: RenderConfig, rng) -> dict:
    """The asset's lights (evenly spaced azimuths, random elevations) and shading."""
    n = int(rng.integers(cfg.lights_range[0], cfg.lights_range[1] + 1))
    offset = rng.uniform(0, 360.0 / n)
    u = lambda r: float(rng.uniform(r[0], r[1]))  # noqa: E731
    return {
        "azimuth": [offset + k * 360.0 / n for k in range(n)],
        "elevation": rng.uniform(*cfg.light_elevation_range, size=n).tolist(),
        "intensity": rng.uniform(*cfg.light_intensity_range, size=n).tolist(),
        "ambient": u(cfg.ambient_range),
        "diffuse": u(cfg.diffuse_range),
        "specular": u(cfg.specular_range),
        "specular_power": u(cfg.specular_power_range),
    }


# ------------------------------------------------------------------ geometry
def _pieces_from_source(path: Path, folder: Path | None = None):
    """(vertices, faces, material dict) per textured geometry of a source file.

    The parser reads only files inside ``folder`` (the asset's copy of its
    source; default: the file's own folder).
    """
    folder = Path(path).parent if folder is None else Path(folder)
    import trimesh

    scene, _ = load_contained(path, [p for p in folder.rglob("*") if p.is_file() and not p.is_symlink()])
    out = []
    for g in scene.dump(concatenate=False):
        if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
            continue
        mat = {"kind": "neutral"}
        vis = g.visual
        if vis.kind == "texture" and vis.uv is not None and len(vis.uv) == len(g.vertices):
            m = vis.material
            img = texture_image(m)
            if img is not None:
                mat = {"kind": "image", "uv": np.asarray(vis.uv, float), "image": np.asarray(img.convert("RGB"))}
            else:
                color = getattr(m, "baseColorFactor", None)
                if color is None:
                    color = getattr(m, "diffuse", None)
                if color is not None:
                    c = np.asarray(color, float)[:3]
                    mat = {"kind": "color", "color": tuple((c / 255.0 if c.max() > 1 else c).tolist())}
        elif vis.kind == "vertex":
            mat = {"kind": "vertex_color", "colors": np.asarray(vis.vertex_colors)[:, :3]}
        elif vis.kind == "face":
            fc = np.asarray(vis.face_colors)[:, :3]
            if len(np.unique(fc, axis=0)) > 1:
                mat = {"kind": "face_color", "colors": fc}
        out.append((np.asarray(g.vertices, float), np.asarray(g.faces), mat, np.asarray(g.vertex_normals)))
    return out


def up_rotation(ingest_row: dict) -> np.ndarray:
    """R (3, 3) that ingest turned the source +z up with (its ``up_rotation``; identity when absent)."""
    r = ingest_row.get("up_rotation")
    return np.eye(3) if r is None else np.asarray(r, float).reshape(3, 3)


def load_pieces(inp) -> list:
    """The asset's renderable pieces: the textured source, else the ingest mesh."""
    ing = inp.rows["ingest"]
    src_dir = inp.path("ingest", SOURCE_DIR)
    if src_dir.is_dir() and ing.get("source_path") and ing.get("format") != "generated":
        main = src_dir / (ing.get("source_file") or Path(ing["source_path"]).name)
        R = up_rotation(ing)  # the source file is in its own frame; ingest measured it +z up
        return [(v @ R.T, f, mat, n @ R.T) for v, f, mat, n in _pieces_from_source(main, src_dir)]
    import trimesh

    v, f = art.read_mesh(inp.artifact("ingest", MESH_ARTIFACT))
    colors = art.read_mesh_colors(inp.artifact("ingest", MESH_ARTIFACT))
    colors = colors[:, :3] if colors is not None else None
    mat = {"kind": "vertex_color", "colors": colors} if colors is not None else {"kind": "neutral"}
    return [(v, f, mat, np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals))]


# ------------------------------------------------------------------ rendering
class Renderer:
    """One off-screen window reused for every view of an asset.

    Parameters
    ----------
    pieces : list
      (vertices (n, 3) in the normalized frame, faces, material, normals).
    lighting : dict
      From :func:`sample_lighting`.
    """

    def __init__(self, pieces, lighting: dict, width: int, height: int, opacity: float = 1.0):
        import pyvista as pv

        self.w, self.h = width, height
        self.pl = pv.Plotter(off_screen=True, window_size=(width, height), lighting="none")
        # no multisampling: a resolved multisample z-buffer takes its depth from a
        # sample off the pixel centre, which shifted masks by ~0.3 px against K
        self.pl.ren_win.SetMultiSamples(0)
        self.pl.set_background("black")
        self.kinds = set()
        for v, f, mat, normals in pieces:
            faces = np.hstack([np.full((len(f), 1), 3), f]).astype(np.int64).ravel()
            poly = pv.PolyData(np.ascontiguousarray(v), faces)
            poly.point_data["Normals"] = normals
            poly.point_data.active_normals = normals
            kw = dict(
                ambient=lighting["ambient"],
                diffuse=lighting["diffuse"],
                specular=lighting["specular"],
                specular_power=lighting["specular_power"],
                opacity=opacity,
                lighting=True,
            )
            kind = mat["kind"]
            if kind == "image":
                poly.active_texture_coordinates = mat["uv"]
                self.pl.add_mesh(poly, texture=pv.Texture(mat["image"]), **kw)
            elif kind in ("vertex_color", "face_color"):
                cols = np.asarray(mat["colors"], np.uint8)
                if kind == "vertex_color":
                    poly.point_data["rgb"] = cols
                else:
                    poly.cell_data["rgb"] = cols
                self.pl.add_mesh(poly, scalars="rgb", rgb=True, **kw)
            else:
                self.pl.add_mesh(poly, color=mat.get("color", NEUTRAL_COLOR), **kw)
            self.kinds.add(kind)
        for az, el, inten in zip(lighting["azimuth"], lighting["elevation"], lighting["intensity"]):
            d = cameras.direction(az, el)
            self.pl.add_light(
                pv.Light(position=tuple(d * 10.0), focal_point=(0, 0, 0), intensity=inten, light_type="scene light")
            )
        self.pl.render()
        self.backend = type(self.pl.ren_win).__name__
        import vtk

        self._w2i = vtk.vtkWindowToImageFilter()
        self._w2i.SetInput(self.pl.ren_win)
        self._w2i.SetInputBufferTypeToRGB()
        self._w2i.ReadFrontBufferOff()
        self._w2i.ShouldRerenderOff()
        self._z = vtk.vtkFloatArray()

    @property
    def material(self) -> str:
        for k in ("image", "vertex_color", "face_color", "color"):
            if k in self.kinds:
                return k
        return "neutral"

    def render(self, cam: dict, extent: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, mask (H, W) bool, depth (H, W) float32) of one view.

        ``extent``: the scene fits in a ball of this diameter around the focal
        point (1 in the normalized frame); it sets the clipping range.
        """
        from vtk.util.numpy_support import vtk_to_numpy

        c = self.pl.camera
        c.position = tuple(cam["position"])
        c.focal_point = tuple(cam["focal"])
        c.up = tuple(-cam["c2w"][:3, 1])  # OpenCV y is down
        c.view_angle = cam["fov_deg"]
        near = max(cam["distance"] - extent, 1e-3 * extent)
        far = cam["distance"] + extent
        c.clipping_range = (near, far)
        self.pl.ren_win.Render()
        self._w2i.Modified()
        self._w2i.Update()
        rgb = vtk_to_numpy(self._w2i.GetOutput().GetPointData().GetScalars()).reshape(self.h, self.w, -1)[::-1, :, :3]
        self.pl.ren_win.GetZbufferData(0, 0, self.w - 1, self.h - 1, self._z)
        zb = vtk_to_numpy(self._z).reshape(self.h, self.w)[::-1]
        n, f = c.clipping_range
        mask = zb < 1.0
        zn = 2.0 * zb.astype(np.float64) - 1.0
        depth = np.where(mask, 2.0 * n * f / ((f + n) - zn * (f - n)), 0.0).astype(np.float32)
        rgb = np.ascontiguousarray(rgb)
        sx, sy = cam["shift"]
        if sx or sy:
            rgb, mask, depth = (_shift(a, sx, sy) for a in (rgb, mask, depth))
        return rgb, mask, depth

    def close(self) -> None:
        self.pl.close()


def _shift(a: np.ndarray, sx: int, sy: int) -> np.ndarray:
    """Translate an image by (sx right, sy down) pixels, padding with zeros."""
    out = np.zeros_like(a)
    h, w = a.shape[:2]
    ys, yd = (slice(0, h - sy), slice(sy, h)) if sy >= 0 else (slice(-sy, h), slice(0, h + sy))
    xs, xd = (slice(0, w - sx), slice(sx, w)) if sx >= 0 else (slice(-sx, w), slice(0, w + sx))
    out[yd, xd] = a[ys, xs]
    return out


def view_flags(
    rgb: np.ndarray, mask: np.ndarray, min_coverage: float, saturated_flag_share: float = SATURATED_VIEW_SHARE
) -> dict:
    """Quality flags of one view: rgb (H, W, 3) uint8, mask (H, W) bool.

    ``saturated_share`` / ``black_share``: share of the mask's pixels at 255
    (resp. 0) in all channels (0 for an empty mask); ``saturated`` when the
    first is above ``saturated_flag_share``.
    """
    n = int(np.count_nonzero(mask))
    cov = n / mask.size
    border = bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    every, some = r & g & b, r | g | b  # 255 in every channel / above 0 in some (20x faster than rgb[mask])
    sat = float(np.count_nonzero(mask & (every == 255)) / n) if n else 0.0
    blk = float(np.count_nonzero(mask & (some == 0)) / n) if n else 0.0
    return {
        "coverage": cov,
        "empty": cov < min_coverage,
        "clipped": border,
        "black": not some.any(),
        "saturated_share": sat,
        "black_share": blk,
        "saturated": sat > saturated_flag_share,
    }


def normalized_pieces(inp) -> list:
    norm = inp.rows["normalize"]
    c, s = np.asarray(norm["center"], float), float(norm["scale"])
    return [((v - c) * s, f, mat, nrm) for v, f, mat, nrm in load_pieces(inp)]


def mask_qa(mask: np.ndarray, min_coverage: float, max_border_share: float) -> tuple[float, str | None]:
    """(share of the image border inside the mask, QA flag): ``empty`` below
    ``min_coverage``, ``border`` when the mask holds most of the border (a
    segmenter that took the background), else None."""
    border = np.concatenate([mask[0], mask[-1], mask[1:-1, 0], mask[1:-1, -1]])
    share = float(border.mean()) if border.size else 0.0
    if mask.mean() < min_coverage:
        return share, "empty"
    return share, "border" if share > max_border_share else None


#: Frames the cameras of the views live in (the ``render`` row's ``frame``).
FRAME_MESH = "mesh_normalized"
FRAME_SFM = "sfm_views"


def adopt_photos(inp, cfg: RenderConfig) -> StageResult:
    """Real photos (the food domain) are not rendered: their images and masks
    (the user's, else the segment stage's) become the views. Cameras from
    ``cameras.json`` are moved into the ground-truth mesh's normalized frame
    (position (p - center) * scale; K unchanged); cameras the sfm stage
    recovered are already in the scene's views frame (``stages.sfm``).
    Images without a camera (not registered by SfM) are left out."""
    from stages.photos import adopt_view, has_cameras, scene_dir, view_masks

    src = scene_dir(inp)
    norm = inp.rows["normalize"]
    c, s = np.asarray(norm["center"], float), float(norm["scale"])
    R = up_rotation(inp.rows["ingest"])
    if has_cameras(src):
        cams, frame, camera_source = art.read_json(src / "cameras.json"), FRAME_MESH, "user"
    elif "sfm" in inp.artifact_dirs and inp.path("sfm", "cameras.json").is_file():
        cams, frame, camera_source = art.read_json(inp.path("sfm", "cameras.json")), FRAME_SFM, "sfm"
    else:
        cams, frame, camera_source = {}, None, None
    artifacts, rows, bad, unregistered, sources, turned = {}, [], 0, 0, set(), {"rotated": 0, "undistorted": 0}
    for i, (img_path, mask_path, mask_source, seg) in enumerate(view_masks(inp)):
        if mask_path is None:
            continue
        cam = cams.get(img_path.name) if isinstance(cams, dict) else None
        if frame == FRAME_SFM and cam is None:
            unregistered += 1
            continue
        img, mask, photo = adopt_view(img_path, mask_path, cam)  # upright (EXIF); undistorted to pinhole K
        turned["rotated"] += photo["orientation"] != 1
        turned["undistorted"] += photo["undistorted"]
        name = f"{i:03d}"
        artifacts[f"images/{name}.png"] = art.encoded(art.encode_png(img, cfg.png_compression))
        artifacts[f"masks/{name}.png"] = art.encoded(art.encode_mask(mask, cfg.png_compression))
        K = c2w = pos = quat = None
        if isinstance(cam, dict) and "K" in cam and "c2w" in cam:
            M = np.array(cam["c2w"], float).reshape(4, 4)
            if frame == FRAME_MESH:
                M[:3] = R @ M[:3]  # into the +z-up frame the mesh was measured in
                M[:3, 3] = (M[:3, 3] - c) * s
            K, c2w, pos = list(map(float, cam["K"])), M.ravel().tolist(), M[:3, 3].tolist()
            quat = cameras.quaternion(M[:3, :3]).tolist()
        flags = view_flags(img, mask, cfg.min_coverage, cfg.saturated_flag_share)
        border, qa = mask_qa(mask, cfg.min_coverage, cfg.max_mask_border_share)
        bad += flags["empty"] or flags["black"]
        sources.add(mask_source)
        rows.append(
            {
                "view": i,
                "image": f"images/{name}.png",
                "mask": f"masks/{name}.png",
                "depth": None,
                "K": K,
                "c2w": c2w,
                "position": pos,
                "quaternion": quat,
                "width": img.shape[1],
                "height": img.shape[0],
                "shift_px": [0, 0],
                **flags,
                "mask_source": mask_source,
                "mask_area": int(mask.sum()),
                "mask_border_share": border,
                "mask_qa": qa,
                "box_score": seg.get("box_score"),
            }
        )
    cols = {
        "preset": "photos",
        "views": len(rows),
        "views_bad": bad,
        "views_empty": sum(r["empty"] for r in rows),
        "views_clipped": sum(r["clipped"] for r in rows),
        "views_black": sum(r["black"] for r in rows),
        "views_saturated": sum(r["saturated"] for r in rows),
        "width": rows[0]["width"] if rows else None,
        "height": rows[0]["height"] if rows else None,
        "material": "photo",
        "backend": "photos",
        "mask_source": sources.pop() if len(sources) == 1 else "mixed",
        "camera_source": camera_source,
        "frame": frame,
        "views_unregistered": unregistered,
        "views_mask_qa": sum(r["mask_qa"] is not None for r in rows),
        "views_rotated": turned["rotated"],
        "views_undistorted": turned["undistorted"],
    }
    if not rows:
        raise Rejected("no_photos", "no image has both a mask (masks/ or a segment.model) and a camera", cols)
    if bad > cfg.max_bad_view_share * len(rows):
        raise Rejected("bad_views", f"{bad} of {len(rows)} photos have an empty mask or are black", cols)
    return StageResult(columns=cols, artifacts=artifacts, tables={"views": rows})


def run(inp, cfg: RenderConfig, rng) -> StageResult:
    if inp.rows["ingest"].get("format") == "photos":
        return adopt_photos(inp, cfg)
    cams = sample_cameras(cfg, rng)
    light = sample_lighting(cfg, rng)
    pieces = normalized_pieces(inp)
    if not pieces:
        raise Rejected("no_faces", "nothing to render")
    r = Renderer(pieces, light, cfg.width, cfg.height, cfg.opacity)
    artifacts, rows = {}, []
    counts = {"empty": 0, "clipped": 0, "black": 0}
    saturated = 0
    bad = 0
    t0 = time.perf_counter()
    try:
        for cam in cams:
            rgb, mask, depth = r.render(cam)
            flags = view_flags(rgb, mask, cfg.min_coverage, cfg.saturated_flag_share)
            for k in counts:
                counts[k] += flags[k]
            saturated += flags["saturated"]
            bad += flags["empty"] or flags["clipped"] or flags["black"]
            name = f"{cam['view']:03d}"
            paths = {"image": None, "mask": None, "depth": None, "depth_offset": None, "depth_step": None}
            if "rgb" in cfg.outputs:
                paths["image"] = f"images/{name}.png"
                artifacts[paths["image"]] = art.encoded(art.encode_png(rgb, cfg.png_compression))
            if "mask" in cfg.outputs:
                paths["mask"] = f"masks/{name}.png"
                artifacts[paths["mask"]] = art.encoded(art.encode_mask(mask, cfg.png_compression))
            if "depth" in cfg.outputs:
                data, paths["depth_offset"], paths["depth_step"] = art.encode_depth(depth)
                paths["depth"] = f"depth/{name}{art.DEPTH_SUFFIX}"
                artifacts[paths["depth"]] = art.encoded(data)
            rows.append(
                {
                    "view": cam["view"],
                    **paths,
                    "K": cam["K"].ravel().tolist(),
                    "c2w": cam["c2w"].ravel().tolist(),
                    "position": list(map(float, cam["position"])),
                    "quaternion": cameras.quaternion(cam["c2w"][:3, :3]).tolist(),
                    "distance": cam["distance"],
                    "azimuth_deg": cam["azimuth_deg"],
                    "elevation_deg": cam["elevation_deg"],
                    "jitter": list(map(float, cam["jitter"])),
                    "fov_deg": cam["fov_deg"],
                    "width": cfg.width,
                    "height": cfg.height,
                    "shift_px": list(cam["shift"]),
                    **flags,
                    "mask_source": "render",
                    "mask_area": int(mask.sum()),
                }
            )
    finally:
        material, backend = r.material, r.backend
        r.close()
    cols = {
        "preset": cfg.preset,
        "views": len(cams),
        "views_bad": bad,
        "views_empty": counts["empty"],
        "views_clipped": counts["clipped"],
        "views_black": counts["black"],
        "views_saturated": saturated,
        "width": cfg.width,
        "height": cfg.height,
        "material": material,
        "lights": len(light["azimuth"]),
        "light_azimuth_deg": light["azimuth"],
        "light_elevation_deg": light["elevation"],
        "light_intensity": light["intensity"],
        "ambient": light["ambient"],
        "diffuse": light["diffuse"],
        "specular": light["specular"],
        "specular_power": light["specular_power"],
        "opacity": cfg.opacity,
        "backend": backend,
        "seconds_per_view": (time.perf_counter() - t0) / max(len(cams), 1),
        "mask_source": "render",
        "camera_source": "render",
        "frame": FRAME_MESH,
    }
    if bad > cfg.max_bad_view_share * len(cams):
        raise Rejected("bad_views", f"{bad} of {len(cams)} views empty, clipped or black ({json.dumps(counts)})", cols)
    return StageResult(columns=cols, artifacts=artifacts, tables={"views": rows})


def _selftest() -> dict:
    """Render a tiny sphere here; returns the backend, raises when nothing is drawn."""
    import pyvista as pv
    import vtk

    sphere = pv.Sphere(radius=0.5)
    r = Renderer(
        [
            (
                np.asarray(sphere.points, float),
                sphere.faces.reshape(-1, 4)[:, 1:],
                {"kind": "neutral"},
                np.asarray(sphere.point_normals),
            )
        ],
        {
            "azimuth": [0.0],
            "elevation": [45.0],
            "intensity": [1.0],
            "ambient": 0.2,
            "diffuse": 0.8,
            "specular": 0.0,
            "specular_power": 1.0,
        },
        32,
        24,
    )
    pos = np.array([3.0, 0.0, 0.0])
    cam = dict(
        position=pos,
        focal=np.zeros(3),
        c2w=cameras.look_at(pos, np.zeros(3), np.array([0, 0, 1.0])),
        fov_deg=30.0,
        distance=3.0,
        shift=(0, 0),
    )
    rgb, mask, _ = r.render(cam)
    backend = r.backend
    r.close()
    if not mask.any() or rgb.max() == 0:
        raise RuntimeError(f"the self-test scene rendered empty with {backend}")
    return {"backend": backend, "vtk": vtk.vtkVersion.GetVTKVersion()}


#: Seconds the start-up self-test may take.
SELFTEST_TIMEOUT_S = 120


def preflight(cfg: RenderConfig) -> dict:
    """Start-up self-test in a child process (a missing GL backend can crash
    VTK outright); fails with what to install when no backend works."""
    import subprocess
    import sys

    code = "import json; from stages.render import _selftest; print('VOLSURF_SELFTEST ' + json.dumps(_selftest()))"
    root = str(Path(__file__).resolve().parents[1])  # the checkout, for the child process
    try:
        proc = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=SELFTEST_TIMEOUT_S, cwd=root
        )
    except subprocess.TimeoutExpired as exc:
        raise Unavailable(f"render self-test hung for {SELFTEST_TIMEOUT_S} s: {INSTALL_HINT}") from exc
    for line in proc.stdout.splitlines():
        if line.startswith("VOLSURF_SELFTEST "):
            return json.loads(line.split(" ", 1)[1])
    tail = "\n".join((proc.stderr or "").strip().splitlines()[-5:])
    raise Unavailable(f"render self-test failed (exit code {proc.returncode}): {INSTALL_HINT}\n{tail}")


STAGE = Stage(
    name="render",
    version=1,
    needs="sfm",
    config=RenderConfig,
    fields=FIELDS,
    run=run,
    doc="Off-screen multi-view renders (RGB, mask, depth) with exact OpenCV cameras.",
    tables={"views": VIEW_FIELDS},
    table_keys={"views": ("view",)},
    path_columns=("image", "mask", "depth"),
    presets=PRESETS,
    preflight=preflight,
    requires=("pyvista", "vtk"),
    install="pip install pyvista vtk",
)
