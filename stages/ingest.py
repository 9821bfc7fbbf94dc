"""Stage ``ingest``: read a source mesh, merge its scene, record what it is.

Artifacts per asset:

* ``mesh.npz`` — the merged geometry used for measurement: ``vertices``
  (V, 3) float64 in source units with every scene-node transform applied
  and turned into the **+z-up frame** (``up_axis``; the rotation is in the row),
  ``faces`` (F, 3) int64; vertices are not merged or reordered. Generated
  assets with vertex colours add ``colors`` (V, 4) uint8.
* ``source/…`` — the source file and its sidecars, laid out as they are
  relative to one another below their deepest common folder (``source_file``
  names the mesh file in it), kept for textured rendering. Hard links where
  the file lies inside the source root and the file system allows, copies
  otherwise; nothing existing is overwritten.

The source boundary (see :mod:`stages.sources`) holds here too: a mesh is
parsed with a resolver that hands out only the sidecar files enumeration
found inside the source root, so a parser never opens anything else; a name
it asks for and is refused is recorded in ``warnings``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import trimesh

from manifests.schemas import vec3
from stages import artifacts as art
from stages.base import Rejected, Stage, StageFailure, StageResult, check_config, option, safe_name
from stages.generators import GENERATORS
from stages.sources import (  # noqa: F401  (PLACEHOLDER_TEXTURE_SIZE, texture_image: kept for callers)
    OUTSIDE_SOURCE,
    PLACEHOLDER_TEXTURE_SIZE,
    escape_path,
    generator_items,
    load_contained,
    scan_folder,
    texture_image,
)

MESH_ARTIFACT = art.MESH_ARTIFACT
SOURCE_DIR = art.SOURCE_DIR
UP_AXES = ("auto", "y", "z")
#: Formats whose specification fixes +y up (glTF 2.0, section 3.4).
Y_UP_FORMATS = (".glb", ".gltf")
#: x' = R x for each source up axis: +y up to +z up is +90 degrees about x (y -> z, z -> -y).
UP_ROTATIONS = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
}


@dataclass(frozen=True)
class IngestConfig:
    count: int = option(24, "Number of assets a generator source makes.", significant=False)
    families: dict = option(
        {}, "Family mixing weights of a generator with families (corals); empty: its defaults.", significant=False
    )
    max_faces: int = option(2_000_000, "Meshes with more faces are rejected as too_large.")
    follow_symlinks: bool = option(
        False,
        "Read mesh files and sidecars that are symlinks leading out of the source folder "
        "(default: such a mesh is rejected as outside_source, a sidecar dropped).",
        significant=False,
    )
    max_json_depth: int = option(64, "Deepest nesting of a .gltf's JSON accepted; deeper files are unreadable.")

    up_axis: str = option(
        "auto",
        "Source up axis, rotated to +z up before anything is measured: auto (glTF/GLB +y by "
        "their spec, generated assets z, other files default_up), y or z.",
        choices=UP_AXES,
    )
    default_up: str = option(
        "z", "Up axis auto assumes for OBJ/PLY/STL/OFF files (generic and human presets: y).", choices=("y", "z")
    )

    def __post_init__(self):
        check_config(self, "ingest", count=(0, None), max_faces=(1, None), max_json_depth=(1, 10_000))


FIELDS = [
    pa.field("source_path", pa.string()),
    pa.field("format", pa.string()),
    pa.field("file_bytes", pa.int64()),
    pa.field("duplicate_paths", pa.list_(pa.string())),
    pa.field("generator", pa.string()),
    pa.field("shape", pa.string()),
    pa.field("family", pa.string()),
    pa.field("params", pa.string()),
    pa.field("analytic_volume", pa.float64()),
    pa.field("analytic_area", pa.float64()),
    pa.field("color_base_hue", pa.float64()),
    pa.field("colors_hsv", pa.list_(pa.float64(), 9)),
    pa.field("colors_rgb", pa.list_(pa.float64(), 9)),
    pa.field("appearance", pa.string()),
    pa.field("geometries", pa.int32()),
    pa.field("vertices", pa.int64()),
    pa.field("faces", pa.int64()),
    pa.field("bodies", pa.int32()),
    pa.field("bbox_min", vec3()),
    pa.field("bbox_max", vec3()),
    pa.field("texture", pa.string()),
    pa.field("has_texture", pa.bool_()),
    pa.field("photos", pa.int32()),
    pa.field("source_file", pa.string()),
    pa.field("warnings", pa.list_(pa.string())),
    pa.field("up_axis", pa.string()),
    pa.field("up_rotation", pa.list_(pa.float64(), 9)),
]
#: Largest bound of coordinates accepted; beyond it areas and volumes overflow float64.
MAX_COORD = 1e100


def resolve_up(spec: dict, cfg: IngestConfig) -> str:
    """The source's up axis, ``y`` or ``z``, for a source item."""
    if cfg.up_axis != "auto":
        return cfg.up_axis
    if spec["kind"] == "generator":
        return "z"  # the generators build z-up
    return "y" if Path(spec["path"]).suffix.lower() in Y_UP_FORMATS else cfg.default_up


def enumerate_source(source: str, cfg: IngestConfig, seed: int):
    """Source items for a domain's ``source`` setting.

    ``generator:<name>`` makes ``cfg.count`` generated assets; anything
    else is a folder of meshes.
    """
    if source.startswith("generator:"):
        return generator_items(source.split(":", 1)[1], cfg.count, seed, dict(cfg.families))
    return scan_folder(Path(source), cfg.follow_symlinks)


def _texture_kind(geometries) -> str:
    """'image' when a real texture image is loaded, else 'vertex_color' or 'none'."""
    kind = "none"
    for g in geometries:
        visual = getattr(g, "visual", None)
        if visual is None:
            continue
        if visual.kind == "texture":
            if texture_image(visual.material) is not None:
                return "image"
        elif visual.kind == "vertex" and kind == "none":
            kind = "vertex_color"
    return kind


def _merged(scene: trimesh.Scene):
    """Concatenate every triangle geometry of ``scene`` in world frame."""
    meshes = [g for g in scene.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
    if not meshes:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), []
    verts, faces, offset = [], [], 0
    for m in meshes:
        verts.append(np.asarray(m.vertices, dtype=np.float64))
        faces.append(np.asarray(m.faces, dtype=np.int64) + offset)
        offset += len(m.vertices)
    return np.concatenate(verts), np.concatenate(faces), meshes


def count_bodies(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Connected components of the face graph after merging equal vertices."""
    if len(faces) == 0:
        return 0
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.merge_vertices()
    return int(mesh.body_count)


def npz_writer(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None):
    """A writer of a ``mesh.npz`` (kept for callers; it is :func:`stages.artifacts.write_mesh`)."""
    return art.writer(art.write_mesh, vertices, faces, colors)


#: Reads a ``mesh.npz`` (kept for callers; it is :func:`stages.artifacts.read_mesh`).
load_mesh_npz = art.read_mesh


def run(inp, cfg: IngestConfig, rng) -> StageResult:
    spec = inp.source
    artifacts = {}
    cols: dict = {}
    colors = None
    if spec["kind"] == "generator":
        gen = GENERATORS[spec["generator"]]
        params = spec["params"]
        mesh = gen.build(params)
        vol, area = gen.analytic(params)
        cols.update(
            generator=spec["generator"],
            shape=params.get("shape") or params.get("family"),
            family=params.get("family"),
            params=json.dumps(params, sort_keys=True),
            analytic_volume=vol,
            analytic_area=area,
        )
        if hasattr(gen, "row_columns"):
            cols.update(gen.row_columns(mesh))
        geometries = [mesh]
        vertices = np.asarray(mesh.vertices, np.float64)
        faces = np.asarray(mesh.faces, np.int64)
        if mesh.visual.kind == "vertex":
            colors = np.asarray(mesh.visual.vertex_colors, np.uint8)
    else:
        root = Path(spec["root"])
        path = root / spec["path"]
        warnings = list(spec.get("warnings") or [])
        cols["warnings"] = warnings
        if spec.get("refused"):
            raise Rejected(OUTSIDE_SOURCE, f"{escape_path(spec['path'])} is {spec['refused']}", cols)
        if spec.get("error"):
            raise StageFailure("unreadable", spec["error"], cols)
        if spec["kind"] == "photos":
            cols["photos"] = len(spec["photos"])
            if not spec["photos"]:
                raise Rejected("no_photos", "images/ holds no .png/.jpg photo", cols)
            if not spec["has_mesh"]:
                raise Rejected(
                    "no_ground_truth_mesh", "a photo scene needs its ground truth as mesh.<obj|ply|stl|off|glb>", cols
                )
        refused: list[str] = []
        try:
            try:
                scene, _ = load_contained(path, [root / p for p in spec["sidecars"]], cfg.max_json_depth, refused)
            finally:
                warnings += [f"{name!r}: not a sidecar inside the source root, not read" for name in refused]
        except (StageFailure, Rejected) as exc:
            exc.columns = {**cols, **exc.columns}
            raise
        except Exception as exc:  # parsers raise anything; the row keeps it
            raise StageFailure("unreadable", f"{type(exc).__name__}: {exc}"[:2000], cols) from exc
        if len(scene.geometry) == 0:
            raise Rejected("empty", "the file holds no geometry", cols)
        try:  # decode images now: a truncated or broken image is this file's failure, not render's
            for g in scene.geometry.values():
                img = texture_image(getattr(getattr(g, "visual", None), "material", None))
                if img is not None:
                    img.load()
            vertices, faces, geometries = _merged(scene)
        except Exception as exc:  # PIL and trimesh raise OSError, SyntaxError, ValueError...
            raise StageFailure("unreadable", f"{type(exc).__name__}: {exc}"[:2000], cols) from exc
        if not geometries:
            kinds = sorted({type(g).__name__ for g in scene.geometry.values()})
            raise Rejected("no_faces", f"no triangle geometry (found {', '.join(kinds)})", cols)
        files = [spec["path"], *spec["sidecars"]]
        base = (
            os.path.commonpath([os.path.dirname(f) or "." for f in files])
            if len(files) > 1
            else os.path.dirname(spec["path"])
        )
        for rel in files:
            name = safe_name(f"{SOURCE_DIR}/{os.path.relpath(rel, base or '.')}")
            artifacts[name] = art.writer(art.write_link, root / rel, str(root))
        cols["source_file"] = safe_name(os.path.relpath(spec["path"], base or "."))
    up = resolve_up(spec, cfg)
    R = UP_ROTATIONS[up]
    cols["up_axis"], cols["up_rotation"] = up, R.ravel().tolist()
    if up != "z":
        vertices = vertices @ R.T
    cols["geometries"] = len(geometries)
    cols["vertices"] = len(vertices)
    cols["faces"] = len(faces)
    if len(faces) == 0:
        raise Rejected("empty", "no faces", cols)
    if not np.isfinite(vertices).all():
        raise Rejected("non_finite", f"{int((~np.isfinite(vertices)).any(axis=1).sum())} vertices are NaN or inf", cols)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise Rejected("bad_faces", f"face indices outside 0..{len(vertices) - 1}", cols)
    used = vertices[np.unique(faces)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    cols["bbox_min"], cols["bbox_max"] = lo.tolist(), hi.tolist()
    if max(np.abs(lo).max(), np.abs(hi).max()) > MAX_COORD:
        raise Rejected("coordinates_out_of_range", f"coordinates beyond +-{MAX_COORD:g}: areas would overflow", cols)
    extent = hi - lo
    if np.count_nonzero(extent > 0) < 2:
        raise Rejected("degenerate", f"bounding box extents {extent.tolist()}: no area", cols)
    if len(faces) > cfg.max_faces:
        raise Rejected("too_large", f"{len(faces)} faces > ingest.max_faces={cfg.max_faces}", cols)
    cols["bodies"] = count_bodies(vertices, faces)
    cols["texture"] = _texture_kind(geometries)
    cols["has_texture"] = cols["texture"] == "image"
    artifacts[MESH_ARTIFACT] = npz_writer(vertices, faces, colors)
    return StageResult(columns=cols, artifacts=artifacts)


STAGE = Stage(
    name="ingest",
    version=2,
    needs=None,
    config=IngestConfig,
    fields=FIELDS,
    run=run,
    doc="Read meshes from a folder or a generator, merge scenes, record provenance.",
)
