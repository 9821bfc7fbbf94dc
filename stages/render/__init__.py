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

The package, by job: ``renderer`` (VTK drawing and the self-test), ``views`` (per-view flags), ``adopt``
(photo scenes become views); here the config, presets, sampling and the stage itself.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from stages import artifacts as art
from stages.base import ConfigValueError, Rejected, Stage, StageResult, check_config, option
from stages.geometry import cameras
from stages.photos import check_copy
from stages.render import exposure as expo
from stages.render.adopt import FRAME_MESH, FRAME_SFM, adopt_photos
from stages.render.renderer import (
    INSTALL_HINT,
    NEUTRAL_COLOR,
    SELFTEST_TIMEOUT_S,
    Renderer,
    pieces_from_source,
    preflight,
    up_rotation,
)
from stages.render.views import DEFAULT_MIN_COVERAGE, SATURATED_VIEW_SHARE, mask_qa, view_flags

__all__ = [
    "FRAME_MESH",
    "FRAME_SFM",
    "INSTALL_HINT",
    "NEUTRAL_COLOR",
    "SELFTEST_TIMEOUT_S",
    "adopt_photos",
    "mask_qa",
]

#: What ``render.outputs`` can name (each view's RGB image, mask and depth map).
OUTPUTS = ("rgb", "mask", "depth")
#: Views whose mask covers less than this share of the image are "empty".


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
    exposure: str = option(
        "paper",
        "paper: the lights as drawn from the ranges above; auto: the ambient and every light scaled per asset "
        "(never up) so the 99th percentile of object luminance sits at 0.95 (render.exposure module).",
        choices=expo.EXPOSURES,
    )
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
    pa.field("exposure", pa.string()),
    pa.field("exposure_scale", pa.float64()),
    pa.field("exposure_p99", pa.float64()),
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
    pa.field("exposure_scale", pa.float64()),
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


def load_pieces(inp) -> list:
    """The asset's renderable pieces: the textured source, else the ingest mesh."""
    ing = inp.rows["ingest"]
    src_dir = inp.path("ingest", art.SOURCE_DIR)
    if art.exists(src_dir) and ing.get("source_path") and ing.get("format") != "generated":
        # the copy on disk (a pack's members extracted: a loader opens textures by name), checked against
        # ingest's digests: source_copy_changed when a kept file is not the one ingest wrote
        src_dir = check_copy(inp)
        main = src_dir / (ing.get("source_file") or Path(ing["source_path"]).name)
        names = inp.path("ingest", art.SOURCE_NAMES)  # references resolved through it (renamed copies)
        names = art.read_json(names) if art.exists(names) else None  # ingested before it was recorded: by name
        R = up_rotation(ing)  # the source file is in its own frame; ingest measured it +z up
        return [(v @ R.T, f, mat, n @ R.T) for v, f, mat, n in pieces_from_source(main, src_dir, names)]
    import trimesh

    v, f = art.read_mesh(inp.artifact("ingest", art.MESH_ARTIFACT))
    colors = art.read_mesh_colors(inp.artifact("ingest", art.MESH_ARTIFACT))
    colors = colors[:, :3] if colors is not None else None
    mat = {"kind": "vertex_color", "colors": colors} if colors is not None else {"kind": "neutral"}
    return [(v, f, mat, np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals))]


def normalized_pieces(inp) -> list:
    norm = inp.rows["normalize"]
    c, s = np.asarray(norm["center"], float), float(norm["scale"])
    return [((v - c) * s, f, mat, nrm) for v, f, mat, nrm in load_pieces(inp)]


def run(inp, cfg: RenderConfig, rng) -> StageResult:
    if inp.rows["ingest"].get("format") == "photos":
        return adopt_photos(inp, cfg)
    cams = sample_cameras(cfg, rng)
    light = sample_lighting(cfg, rng)
    pieces = normalized_pieces(inp)
    if not pieces:
        raise Rejected("no_faces", "nothing to render")
    scale, p99 = expo.choose(cfg.exposure, Renderer, pieces, light, cams, cfg)
    r = Renderer(pieces, expo.scaled(light, scale), cfg.width, cfg.height, cfg.opacity)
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
                    "exposure_scale": scale,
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
        "exposure": cfg.exposure,
        "exposure_scale": scale,
        "exposure_p99": p99,
        "backend": backend,
        "seconds_per_view": (time.perf_counter() - t0) / max(len(cams), 1),
        "mask_source": "render",
        "camera_source": "render",
        "frame": FRAME_MESH,
    }
    if bad > cfg.max_bad_view_share * len(cams):
        raise Rejected("bad_views", f"{bad} of {len(cams)} views empty, clipped or black ({json.dumps(counts)})", cols)
    return StageResult(columns=cols, artifacts=artifacts, tables={"views": rows})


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
