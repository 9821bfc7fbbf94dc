"""Stage ``ingest``: read a source mesh, merge its scene, record what it is.

Artifacts per asset:

* ``mesh.npz`` — the merged geometry used for measurement: ``vertices``
  (V, 3) float64 in source units with every scene-node transform applied
  and turned into the **+z-up frame** (``up_axis``; the rotation is in the row),
  ``faces`` (F, 3) int64; vertices are not merged or reordered. Generated
  assets with vertex colours add ``colors`` (V, 4) uint8.
* ``source/…`` — the source file and its sidecars, laid out as they are
  relative to one another below their deepest common folder (``source_file``
  names the mesh file in it), kept for textured rendering. Always a copy of
  the bytes this stage read and parsed, never a link: an edit of the source
  after ingest cannot change what render sees. Two names that sanitize alike
  get a ``~N`` suffix (and a warning), never one file over the other.
* ``source_sha256.json`` — each kept file's SHA-256 (render checks the copy against it).
* ``source_names.json`` — each kept file's name in the source (relative, as the mesh and its MTL refer
  to it) -> its name in ``source/``: render resolves every reference through it, so a renamed file
  (``~N``, percent-encoded) is still the one drawn.

The source boundary (see :mod:`stages.sources`) holds here too: a mesh is
parsed with a resolver that hands out only the sidecar files enumeration
found inside the source root, so a parser never opens anything else; a name
it asks for and is refused is recorded in ``warnings``. Each file is re-checked
when it is read (:mod:`stages.sources.checked`): a file that changed, moved or
became a link since the scan fails the asset with reason ``source_changed``.
A texture whose header declares more than ``max_texture_pixels`` pixels, or
that does not decode, is left out with a warning (the asset is untextured),
never decoded or replaced.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests.schemas import vec3
from stages import artifacts as art
from stages import convert
from stages.base import Rejected, Stage, StageFailure, StageResult, check_config, option, safe_name
from stages.generators import GENERATORS
from stages.lazy import lazy
from stages.sources import (  # noqa: F401  (PLACEHOLDER_TEXTURE_SIZE, texture_image: kept for callers)
    OUTSIDE_SOURCE,
    PLACEHOLDER_TEXTURE_SIZE,
    escape_path,
    generator_items,
    load_contained,
    scan_folder,
    texture_image,
)
from stages.sources.bucket import local_copy, scan_source
from stages.sources.checked import CheckedFiles
from stages.sources.sidecars import shown_name
from stages.sources.textures import texture_problem

trimesh = lazy("trimesh")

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
    convert_timeout_s: float = option(
        300.0,
        "Wall-clock limit of one conversion to GLB (FBX, .blend, DAE, 3DS, USD); past it the row is convert_timeout.",
        significant=False,
    )
    convert_memory_mb: int = option(
        4096,
        "Memory cap of one conversion's process in MiB (never above runner.memory_mb); past it the row is "
        "convert_failed. 0: the worker's cap only.",
        significant=False,
    )
    max_texture_pixels: int = option(
        268_435_456,
        "Largest texture (width x height, from its header, before decoding) read; a larger one is left out "
        "with a warning (16384 x 16384 by default).",
    )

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
        check_config(
            self,
            "ingest",
            count=(0, None),
            max_faces=(1, None),
            max_json_depth=(1, 10_000),
            convert_timeout_s=(1e-3, None),
            convert_memory_mb=(0, None),
            max_texture_pixels=(1, None),
        )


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
    pa.field("up_axis", pa.string()),
    pa.field("up_rotation", pa.list_(pa.float64(), 9)),
    pa.field("converted_from", pa.string()),
    pa.field("converter", pa.string()),
]
#: Largest bound of coordinates accepted; beyond it areas and volumes overflow float64.
MAX_COORD = 1e100


def resolve_up(spec: dict, cfg: IngestConfig) -> str:
    """The source's up axis, ``y`` or ``z``, for a source item."""
    if cfg.up_axis != "auto":
        return cfg.up_axis
    if spec["kind"] == "generator":
        return "z"  # the generators build z-up
    if spec.get("convert"):
        return "y"  # converted to GLB: +y up like any glTF
    return "y" if Path(spec["path"]).suffix.lower() in Y_UP_FORMATS else cfg.default_up


def enumerate_source(source: str, cfg: IngestConfig, seed: int, census=None, exclude=(), cache=None):
    """Source items for a domain's ``source`` setting.

    ``generator:<name>`` makes ``cfg.count`` generated assets; anything else is a folder of meshes or a
    bucket prefix (``s3://``, ``gs://``; :mod:`stages.sources.bucket`, through the scan ``cache`` when
    given), every entry counted in ``census`` when given, never looking into ``exclude`` (the dataset's
    own folders, when they lie in the source).
    """
    if source.startswith("generator:"):
        return generator_items(source.split(":", 1)[1], cfg.count, seed, dict(cfg.families))
    return scan_source(source, cfg.follow_symlinks, census, exclude, cache)


def _image_suffixes() -> set[str]:
    from PIL import Image

    return set(Image.registered_extensions())


class _Reader:
    """What the parser reads: each file checked against the scan (``source_changed``), each texture's
    header checked against the pixel budget and decoded once before the parser sees it."""

    def __init__(self, root: Path, spec: dict, cfg: IngestConfig, warnings: list):
        self.root, self.cfg, self.warnings = root, cfg, warnings
        self.files = CheckedFiles(str(root), spec.get("scanned") or {}, cfg.follow_symlinks)
        self.checked = "scanned" in spec
        self.data: dict[str, bytes] = {}
        self.changed: list[StageFailure] = []
        self.dropped: set[str] = set()
        self.images = _image_suffixes()
        self.digests: dict[str, str] = {}

    def rel(self, path) -> str:
        return os.path.relpath(os.fspath(path), self.root)

    def raw(self, rel: str) -> bytes:
        if rel in self.data:
            return self.data[rel]
        if not self.checked:  # an item made by hand (tests, plugins): a plain read
            return (self.root / rel).read_bytes()
        try:
            return self.files.read(rel)
        except StageFailure as exc:  # parsers swallow errors of sidecar reads: keep it to raise after
            self.changed.append(exc)
            raise

    def __call__(self, path) -> bytes:
        rel = self.rel(path)
        if rel in self.dropped:
            raise FileNotFoundError(f"{rel!r} was left out")
        data = self.raw(rel)
        if os.path.splitext(rel)[1].lower() in self.images:
            problem = texture_problem(data, self.cfg.max_texture_pixels)
            if problem is not None:
                self.dropped.add(rel)
                self.warnings.append(f"texture {shown_name(rel)}: {problem}; left out (the asset is untextured)")
                raise FileNotFoundError(f"{rel!r}: {problem}")
        self.data[rel] = data
        return data

    def staged(self, rel: str) -> bytes | None:
        """The checked bytes of ``rel`` for a converter's staging folder; None for a texture left out.
        (Not kept in memory: the kept copy is a second checked read of the same file.)"""
        if os.path.splitext(rel)[1].lower() not in self.images:
            return self.raw(rel)
        try:
            return self(self.root / rel)
        except FileNotFoundError:
            if rel in self.dropped:
                return None
            raise

    def keep(self, out: Path, rel: str, name: str) -> None:
        """Write the kept copy of ``rel`` as ``source/<name>``: the bytes parsed, else a checked read now."""
        data = self.data.pop(rel, None)
        data = self.raw(rel) if data is None else data
        art.write_bytes(out, data)
        self.digests[name] = hashlib.sha256(data).hexdigest()

    def write_digests(self, out: Path, names: list[str]) -> None:
        """``source_sha256.json``, written after every kept file (artifacts are written in name order)."""
        if sorted(self.digests) != sorted(names):
            raise RuntimeError(f"{art.SOURCE_DIGESTS} written before the files it lists")
        art.write_json(out, dict(sorted(self.digests.items())))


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


def _free_name(name: str, taken) -> str:
    """``name``, or ``stem~N.ext`` with the smallest N that is not in ``taken``."""
    if name not in taken:
        return name
    stem, ext = os.path.splitext(name)
    n = 2
    while f"{stem}~{n}{ext}" in taken:
        n += 1
    return f"{stem}~{n}{ext}"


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


def _convert(root: Path, spec: dict, cfg: IngestConfig, cols: dict, read) -> bytes:
    """The item's file converted to GLB (a child process, capped; see :mod:`stages.convert`), its files
    staged through ``read`` (the checked reader: the converter never opens a source file itself)."""
    want = spec["convert"]
    found = convert.converter_for(Path(spec["path"]).suffix.lower())
    cols["converted_from"] = Path(spec["path"]).suffix.lower().lstrip(".")
    cols["converter"] = f"{want['converter']} {want['version']}"
    if found is None or (found[0].name, found[1]) != (want["converter"], want["version"]):
        have = f"{found[0].name} {found[1]}" if found else "none"
        raise StageFailure(
            convert.CONVERT_FAILED, f"scanned for {cols['converter']}, this worker has {have}: install the same", cols
        )
    try:
        glb, report = convert.convert(
            root, [spec["path"], *spec["sidecars"]], found[0], cfg.convert_timeout_s, cfg.convert_memory_mb, read
        )
    except StageFailure as exc:
        exc.columns = {**cols, **exc.columns}
        raise
    cols["warnings"] += [str(w)[:500] for w in report.get("warnings", [])][:64]
    return glb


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
        warnings = list(spec.get("warnings") or [])
        cols["warnings"] = warnings
        if spec.get("refused"):
            reason = spec.get("refused_reason", OUTSIDE_SOURCE)
            raise Rejected(reason, f"{shown_name(spec['path'])} is {spec['refused']}", cols)
        if spec.get("error"):
            raise StageFailure("unreadable", spec["error"], cols)
        if spec.get("unsupported"):
            raise Rejected(convert.UNSUPPORTED, spec["unsupported"], cols)
        if spec["kind"] == "photos":
            cols["photos"] = len(spec["photos"])
            if not spec["photos"]:
                raise Rejected("no_photos", "images/ holds no .png/.jpg photo", cols)
            if not spec["has_mesh"]:
                raise Rejected(
                    "no_ground_truth_mesh", "a photo scene needs its ground truth as mesh.<obj|ply|stl|off|glb>", cols
                )
        root, spec = local_copy(spec, cols)  # a bucket's objects downloaded into the task's scratch, checked
        path, refused = root / spec["path"], []
        reader = _Reader(root, spec, cfg, warnings)
        allowed, glb, tmp, parse_with = [root / p for p in spec["sidecars"]], None, None, reader
        if spec.get("convert"):  # parse the GLB the converter made, with no sidecar (its images are inside)
            glb, allowed = _convert(root, spec, cfg, cols, reader.staged), []
            tmp = tempfile.TemporaryDirectory(prefix="volsurf-converted-")
            path = Path(tmp.name) / "converted.glb"
            path.write_bytes(glb)  # not an artifact: the converter's GLB, in a temporary folder
            parse_with = None  # our own file, outside the source: a plain read
        try:
            try:
                scene, _ = load_contained(path, allowed, cfg.max_json_depth, refused, parse_with)
            finally:
                warnings += [f"{shown_name(name)}: not a sidecar inside the source root, not read" for name in refused]
                if tmp is not None:
                    tmp.cleanup()
            if reader.changed:
                raise reader.changed[0]
        except (StageFailure, Rejected) as exc:
            err = reader.changed[0] if reader.changed else exc
            err.columns = {**cols, **err.columns}
            raise err from None
        except Exception as exc:  # parsers raise anything; the row keeps it
            if reader.changed:
                raise StageFailure(reader.changed[0].reason, reader.changed[0].message, cols) from exc
            raise StageFailure("unreadable", f"{type(exc).__name__}: {exc}"[:2000], cols) from exc
        if len(scene.geometry) == 0:
            raise Rejected("empty", "the file holds no geometry", cols)
        for g in scene.geometry.values():  # decode images now: a broken one is left out, never invented
            material = getattr(getattr(g, "visual", None), "material", None)
            img = texture_image(material)
            if img is None:
                continue
            try:
                img.load()
            except Exception as exc:  # noqa: BLE001 - PIL raises OSError, SyntaxError, ValueError...
                warnings.append(f"a texture cannot be decoded ({type(exc).__name__}: {str(exc)[:200]}); left out")
                for attr in ("baseColorTexture", "image"):
                    if getattr(material, attr, None) is not None:
                        setattr(material, attr, None)
        try:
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
        names: dict[str, str] = {}  # the name a file has in the source (and in the files that refer to it) -> kept
        for rel in files:
            if rel in reader.dropped:
                continue  # a texture left out is not kept either: render must not decode it
            wanted = safe_name(f"{SOURCE_DIR}/{os.path.relpath(rel, base or '.')}")
            name = _free_name(wanted, artifacts)
            if name != wanted:
                warnings.append(f"{shown_name(rel)} is kept as {shown_name(name)}: its sanitized name was taken")
            artifacts[name] = art.writer(reader.keep, rel, name[len(SOURCE_DIR) + 1 :])
            names[os.path.relpath(rel, base or ".")] = name[len(SOURCE_DIR) + 1 :]  # as the files name it
            if rel == spec["path"]:
                cols["source_file"] = name[len(SOURCE_DIR) + 1 :]
        if spec.get("convert"):  # render reads the GLB; the original stays beside it
            cols["source_file"] += convert.CONVERTED_SUFFIX
            name = safe_name(f"{SOURCE_DIR}/{cols['source_file']}")
            artifacts[name] = art.writer(art.write_bytes, glb)
            reader.digests[name[len(SOURCE_DIR) + 1 :]] = hashlib.sha256(glb).hexdigest()
        kept = [n[len(SOURCE_DIR) + 1 :] for n in artifacts if n.startswith(SOURCE_DIR + "/")]
        artifacts[art.SOURCE_DIGESTS] = art.writer(reader.write_digests, kept)
        artifacts[art.SOURCE_NAMES] = art.writer(art.write_json, names)  # render resolves references through it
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
