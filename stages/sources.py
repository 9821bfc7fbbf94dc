"""Where assets come from: a folder of mesh files or a named generator.

Each source yields :class:`SourceItem` objects whose ``asset_id`` is known
before any mesh is parsed, so the runner can tell what is already done:

* a file's id is the SHA-256 of its bytes and its sidecar files' names and
  bytes (MTL and textures of an OBJ, buffers and images of a GLTF), so
  identical files become one asset wherever they sit;
* a generated asset's id hashes the generator, its version, its
  parameters and the domain seed.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from stages.base import canonical_hash

#: Mesh formats the ingest stage reads (lower-case suffixes).
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
ID_HEX = 20
_CHUNK = 1 << 20


class SourceError(Exception):
    """The source cannot be enumerated (missing folder, unknown generator)."""


@dataclass
class SourceItem:
    """One asset to ingest.

    Attributes
    ----------
    asset_id : str
      Content hash (``ID_HEX`` hex digits).
    spec : dict
      Picklable description the ingest stage works from.
    columns : dict
      Provenance columns recorded on the row whatever its status.
    duplicates : list of str
      Other source paths with identical content (folded into this asset).
    """

    asset_id: str
    spec: dict
    columns: dict
    duplicates: list = field(default_factory=list)


#: trimesh substitutes a texture of this size when an OBJ's image is missing.
PLACEHOLDER_TEXTURE_SIZE = (2, 2)


def texture_image(material):
    """The material's real base-colour image (PIL), or None.

    trimesh puts a 2x2 placeholder in when an OBJ's texture file is missing;
    that is not a texture.
    """
    img = getattr(material, "baseColorTexture", None)
    if img is None:
        img = getattr(material, "image", None)
    if img is None or tuple(img.size) == PLACEHOLDER_TEXTURE_SIZE:
        return None
    return img


def _hash_file(h, path: Path) -> None:
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)


def _obj_sidecars(path: Path) -> list[Path]:
    """MTL files an OBJ names and the texture files those MTLs name."""
    out: list[Path] = []
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return out
    for m in re.finditer(r"^\s*mtllib\s+(.+?)\s*$", text, flags=re.M):
        mtl = path.parent / m.group(1)
        if not mtl.is_file():
            continue
        out.append(mtl)
        for line in mtl.read_text(errors="replace").splitlines():
            tokens = line.split()
            if len(tokens) >= 2 and (tokens[0].lower().startswith("map_") or tokens[0].lower() in ("bump", "disp", "decal", "norm", "refl")):
                tex = mtl.parent / tokens[-1]
                if tex.is_file():
                    out.append(tex)
    return out


def _gltf_sidecars(path: Path) -> list[Path]:
    """Buffers and images a .gltf file names by relative URI."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    out = []
    for entry in doc.get("buffers", []) + doc.get("images", []):
        uri = entry.get("uri")
        if uri and not uri.startswith("data:"):
            p = path.parent / uri
            if p.is_file():
                out.append(p)
    return out


def sidecars(path: Path) -> list[Path]:
    """Support files a mesh file needs, deduplicated, in a stable order."""
    suffix = path.suffix.lower()
    found = _obj_sidecars(path) if suffix == ".obj" else _gltf_sidecars(path) if suffix == ".gltf" else []
    seen, out = set(), []
    for p in found:
        r = p.resolve()
        if r not in seen and r != path.resolve():
            seen.add(r)
            out.append(p)
    return sorted(out, key=lambda p: os.path.relpath(p, path.parent))


def file_asset_id(path: Path, extra: list[Path]) -> str:
    """Content id of a mesh file and its sidecars (names relative to it)."""
    h = hashlib.sha256()
    _hash_file(h, path)
    for p in extra:
        h.update(b"\0" + os.path.relpath(p, path.parent).encode("utf-8") + b"\0")
        _hash_file(h, p)
    return h.hexdigest()[:ID_HEX]


def scan_folder(root: Path) -> list[SourceItem]:
    """Every mesh file under ``root`` (recursive), one item per content.

    Files are visited in sorted path order; a file whose content id was
    already seen is listed in the first item's ``duplicates``.
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        raise SourceError(f"source folder not found: {root} (pass --source PATH to a folder of meshes)")
    items: dict[str, SourceItem] = {}
    scenes = photo_scenes(root)
    for scene in scenes:
        item = photo_item(root, scene)
        if item is not None:
            items.setdefault(item.asset_id, item)
    in_scene = lambda p: any(scene in p.parents for scene in scenes)  # noqa: E731
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES and not in_scene(p)):
        rel = path.relative_to(root).as_posix()
        extra = sidecars(path)
        try:
            asset_id = file_asset_id(path, extra)
        except OSError:
            # Unreadable bytes: still a row, keyed by path, failed by ingest.
            asset_id = canonical_hash({"unreadable": rel})[:ID_HEX]
            extra = []
        if asset_id in items:
            items[asset_id].duplicates.append(rel)
            continue
        size = sum(p.stat().st_size for p in [path, *extra] if p.exists())
        items[asset_id] = SourceItem(
            asset_id=asset_id,
            spec={
                "kind": "file",
                "root": str(root.resolve()),
                "path": rel,
                "sidecars": [p.relative_to(root).as_posix() for p in extra],
            },
            columns={"source_path": rel, "format": path.suffix.lower().lstrip("."), "file_bytes": size},
        )
    for item in items.values():
        item.columns["duplicate_paths"] = list(item.duplicates)
    return list(items.values())


PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg")
CAMERAS_FILE = "cameras.json"
PROMPT_FILE = "prompt.txt"


def _is_photo_scene(folder: Path) -> bool:
    """``images/`` with photos beside ``masks/``, ``cameras.json``, ``prompt.txt`` or ``mesh.<ext>``
    (a bare ``images/`` folder is a texture folder, not a scene)."""
    images = folder / "images"
    if not images.is_dir() or not any(p.suffix.lower() in PHOTO_SUFFIXES for p in images.iterdir()):
        return False
    if (folder / "masks").is_dir() or (folder / CAMERAS_FILE).is_file() or (folder / PROMPT_FILE).is_file():
        return True
    return any(p.is_file() and p.stem == "mesh" and p.suffix.lower() in MESH_SUFFIXES for p in folder.iterdir())


def photo_scenes(root: Path) -> list[Path]:
    """Folders holding real photos (see :func:`_is_photo_scene`)."""
    return sorted(p.parent for p in root.rglob("images") if p.is_dir() and _is_photo_scene(p.parent))


def photo_item(root: Path, scene: Path) -> SourceItem | None:
    """One asset of real multi-view photos (the food domain).

    A scene folder holds ``images/*``, optionally ``masks/*`` (same file
    stems; mask nonzero = object; images without one are segmented by the
    ``segment`` stage), optionally ``cameras.json`` (per image file name:
    ``K`` 9 floats and ``c2w`` 16 floats, OpenCV, the mesh's units; without
    it the ``sfm`` stage recovers the cameras), optionally ``prompt.txt``
    (the object's class, the segmenter's text prompt) and the ground truth as
    ``mesh.<obj|ply|stl|off|glb|gltf>``.
    """
    images = sorted(p for p in (scene / "images").iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
    mask_dir = scene / "masks"
    masks = {p.stem: p for p in mask_dir.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES} if mask_dir.is_dir() else {}
    pairs = [(i, masks.get(i.stem)) for i in images]
    meshes = sorted(p for p in scene.iterdir() if p.is_file() and p.stem == "mesh" and p.suffix.lower() in MESH_SUFFIXES)
    main = meshes[0] if meshes else scene / "mesh.obj"
    files = [x for pair in pairs for x in pair if x is not None]
    for extra in (CAMERAS_FILE, PROMPT_FILE):
        if (scene / extra).is_file():
            files.append(scene / extra)
    if meshes:
        files += sidecars(main)
    h = hashlib.sha256()
    for f in ([main] if meshes else []) + files:
        h.update(os.path.relpath(f, scene).encode() + b"\0")
        _hash_file(h, f)
    rel = scene.relative_to(root).as_posix()
    return SourceItem(
        asset_id=h.hexdigest()[:ID_HEX],
        spec={
            "kind": "photos",
            "root": str(root.resolve()),
            "path": main.relative_to(root).as_posix(),
            "has_mesh": bool(meshes),
            "sidecars": [f.relative_to(root).as_posix() for f in files],
            "photos": [[i.relative_to(scene).as_posix(), m.relative_to(scene).as_posix() if m else None]
                       for i, m in pairs],
        },
        columns={"source_path": rel, "format": "photos", "file_bytes": sum(f.stat().st_size for f in files),
                 "duplicate_paths": []},
    )


def generator_items(name: str, count: int, seed: int, weights: dict | None = None) -> list[SourceItem]:
    """``count`` assets of generator ``name`` under domain ``seed``."""
    from stages.generators import GENERATORS

    if name not in GENERATORS:
        raise SourceError(f"unknown generator {name!r}; known: {sorted(GENERATORS)}")
    gen = GENERATORS[name]
    items = []
    for i in range(count):
        params = gen.draw_params(seed, i, weights or None)
        ident = {"generator": name, "version": gen.GENERATOR_VERSION, "params": params, "seed": seed, "index": i}
        asset_id = canonical_hash(ident)[:ID_HEX]
        items.append(
            SourceItem(
                asset_id=asset_id,
                spec={"kind": "generator", "generator": name, "index": i, "params": params},
                columns={"source_path": f"{name}:{i}", "format": "generated", "file_bytes": None, "duplicate_paths": []},
            )
        )
    return items
