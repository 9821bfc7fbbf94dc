"""Where assets come from: a folder of mesh files or a named generator.

Each source yields :class:`SourceItem` objects whose ``asset_id`` is known
before any mesh is parsed, so the runner can tell what is already done:

* a file's id is the SHA-256 of its bytes and its sidecar files' names and
  bytes (MTL and textures of an OBJ, buffers and images of a GLTF), so
  identical files become one asset wherever they sit;
* a generated asset's id hashes the generator, its version, its
  parameters and the domain seed.

A source folder is hostile until resolved. Enumeration here only lists
files and finds the names they refer to by a flat, line- or token-level scan
(no JSON or MTL parser, no recursion); whatever interprets a file's structure
runs in the ingest stage, inside the per-asset isolation. Every referenced
name (``mtllib``, ``map_Kd``, a glTF ``uri``) and every symlink is resolved
with ``realpath`` and must lie inside the source root; a reference that does
not is dropped and recorded in the item's ``warnings``, never read. A mesh
file that is a symlink leading out of the root becomes a rejected row
(``outside_source``) unless ``ingest.follow_symlinks`` is set. A failure while
listing one file becomes that file's failed row, never a stopped run.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stages.base import Rejected, StageFailure, canonical_hash

#: Mesh formats the ingest stage reads (lower-case suffixes).
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
ID_HEX = 20
_CHUNK = 1 << 20
#: Longest line the reference scan of an OBJ or MTL looks at (bytes); longer lines are skipped.
SCAN_LINE_MAX = 1 << 16
#: MTL keywords whose last token names a texture file.
MTL_MAP_KEYS = ("bump", "disp", "decal", "norm", "refl")
#: Reason code of a mesh file that is a symlink leading out of the source root.
OUTSIDE_SOURCE = "outside_source"
_MTLLIB = re.compile(rb"(?m)^[ \t]*mtllib[ \t]+([^\r\n]+)")
_URI = re.compile(rb'"uri"\s*:\s*("[^"\\]*(?:\\.[^"\\]*)*")')
_ESCAPED = re.compile(r"\\\\|\\x([0-9a-f]{2})")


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


# ---------------------------------------------------------------- names
def escape_path(name: str) -> str:
    """A file name as stored in manifests: lossless and valid UTF-8.

    Names are OS strings (undecodable bytes are lone surrogates, Python's
    ``surrogateescape``). Each backslash is doubled and each byte that is not
    valid UTF-8 becomes ``\\xNN`` (two lower-case hex digits); every other
    character is kept. A valid UTF-8 name without a backslash is unchanged.
    :func:`unescape_path` inverts it.
    """
    out = []
    for ch in name:
        if ch == "\\":
            out.append("\\\\")
        elif "\udc80" <= ch <= "\udcff":
            out.append(f"\\x{ord(ch) - 0xDC00:02x}")
        else:
            out.append(ch)
    return "".join(out)


def unescape_path(text: str) -> bytes:
    """The original file name bytes of an :func:`escape_path` string."""
    out, pos = bytearray(), 0
    for m in _ESCAPED.finditer(text):
        out += text[pos : m.start()].encode("utf-8")
        out += b"\\" if m.group(1) is None else bytes([int(m.group(1), 16)])
        pos = m.end()
    out += text[pos:].encode("utf-8")
    return bytes(out)


def inside(path: str | os.PathLike, root: str) -> bool:
    """Whether ``path`` (already resolved) is ``root`` or lies below it."""
    path = os.fspath(path)
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)


def _hash_file(h, path: Path) -> None:
    with open(path, "rb") as fh:
        while chunk := fh.read(_CHUNK):
            h.update(chunk)


def _lines(path: Path):
    """Lines of a text file as bytes, each at most ``SCAN_LINE_MAX`` (longer ones skipped)."""
    with open(path, "rb") as fh:
        skipping = False
        while line := fh.readline(SCAN_LINE_MAX):
            long = not line.endswith(b"\n") and len(line) == SCAN_LINE_MAX
            if not skipping and not long:
                yield line
            skipping = long


class _Refs:
    """Resolves the names a file refers to against the source root.

    Parameters
    ----------
    root : str
      The source root, resolved (``realpath``).
    follow_symlinks : bool
      Allow a symlink inside the root to lead out of it (never a ``..`` or
      absolute name).
    """

    def __init__(self, root: str, follow_symlinks: bool):
        self.root, self.follow = root, follow_symlinks
        self.warnings: list[str] = []

    def resolve(self, base: Path, name: str, what: str) -> Path | None:
        """The file ``name`` (relative to ``base``) names, or None (recorded when refused)."""
        shown = escape_path(name)
        if "\0" in name or name.startswith("\\") or re.match(r"^[A-Za-z]:[\\/]", name):
            self.warnings.append(f"{what} {shown!r}: not a POSIX path, not read")
            return None
        # an absolute name counts like a relative one: it must resolve inside the root
        lexical = os.path.normpath(os.path.join(os.path.realpath(base), name))
        real = os.path.realpath(lexical)
        if not inside(real, self.root):
            if not inside(lexical, self.root):
                self.warnings.append(f"{what} {shown!r}: outside the source root, not read")
                return None
            if not self.follow:
                self.warnings.append(
                    f"{what} {shown!r}: symlink leading outside the source root, not read "
                    "(set ingest.follow_symlinks = true to allow)"
                )
                return None
        if not os.path.exists(real):
            self.warnings.append(f"{what} {shown!r}: not found")
            return None
        if not os.path.isfile(real):
            self.warnings.append(f"{what} {shown!r}: not a regular file")
            return None
        # keep the name as written (a symlink's own name) when it lies in the root
        return Path(lexical if inside(lexical, self.root) else real)


def _decode(raw: bytes) -> str:
    return raw.decode("utf-8", "surrogateescape")


def _obj_sidecars(path: Path, refs: _Refs) -> list[Path]:
    """MTL files an OBJ names and the texture files those MTLs name."""
    out: list[Path] = []
    with open(path, "rb") as fh:
        names = _MTLLIB.findall(fh.read())
    for raw in names:
        if len(raw) <= SCAN_LINE_MAX:
            mtl = refs.resolve(path.parent, _decode(raw.strip()), "mtllib")
            if mtl is None:
                continue
            out.append(mtl)
            for mline in _lines(mtl):
                t = mline.split()
                key = t[0].lower() if t else b""
                if len(t) >= 2 and (key.startswith(b"map_") or key.decode("latin-1") in MTL_MAP_KEYS):
                    tex = refs.resolve(mtl.parent, _decode(t[-1]), key.decode("latin-1"))
                    if tex is not None:
                        out.append(tex)
    return out


def _gltf_sidecars(path: Path, refs: _Refs) -> list[Path]:
    """Buffers and images a .gltf file names by relative URI (a token scan, not a JSON parse)."""
    out = []
    data = path.read_bytes()
    for m in _URI.finditer(data):
        try:
            uri = json.loads(m.group(1))
        except ValueError:
            continue
        if not isinstance(uri, str) or uri.startswith("data:") or "base64," in uri:
            continue
        found = refs.resolve(path.parent, uri, "uri")
        if found is None and "%" in uri:
            refs.warnings.pop()
            found = refs.resolve(path.parent, urllib.parse.unquote(uri), "uri")
        if found is not None:
            out.append(found)
    return out


def sidecars(path: Path, refs: _Refs | None = None) -> list[Path]:
    """Support files a mesh file needs, deduplicated, in a stable order.

    Every returned path lies inside the source root (or is a symlink the
    caller allowed); refused names are in ``refs.warnings``.
    """
    if refs is None:
        refs = _Refs(os.path.realpath(path.parent), False)
    suffix = path.suffix.lower()
    found = _obj_sidecars(path, refs) if suffix == ".obj" else _gltf_sidecars(path, refs) if suffix == ".gltf" else []
    seen, out = {os.path.realpath(path)}, []
    for p in found:
        r = os.path.realpath(p)
        if r not in seen:
            seen.add(r)
            out.append(p)
    return sorted(out, key=lambda p: os.path.relpath(p, path.parent))


def file_asset_id(path: Path, extra: list[Path]) -> str:
    """Content id of a mesh file and its sidecars (names relative to it)."""
    h = hashlib.sha256()
    _hash_file(h, path)
    for p in extra:
        h.update(b"\0" + os.fsencode(os.path.relpath(p, path.parent)) + b"\0")
        _hash_file(h, p)
    return h.hexdigest()[:ID_HEX]


def _walk(root: str, follow_symlinks: bool):
    """(relative path, refusal or None) of every mesh file below ``root``, sorted.

    Never descends into a directory symlink unless ``follow_symlinks``
    (then each real directory once, so a link loop ends).
    """
    seen = {root}
    stack = [""]
    found = []
    while stack:
        rel_dir = stack.pop()
        try:
            entries = sorted(os.scandir(os.path.join(root, rel_dir) if rel_dir else root), key=lambda e: e.name)
        except OSError:
            continue
        for e in entries:
            rel = f"{rel_dir}/{e.name}" if rel_dir else e.name
            try:
                link = e.is_symlink()
                descend = e.is_dir(follow_symlinks=False) or (link and follow_symlinks and os.path.isdir(e.path))
            except OSError:
                continue
            if descend:
                real = os.path.realpath(e.path)
                if real not in seen:
                    seen.add(real)
                    stack.append(rel)
                continue
            if os.path.splitext(e.name)[1].lower() not in MESH_SUFFIXES:
                continue
            refusal = None
            if link:
                real = os.path.realpath(e.path)
                if not inside(real, root) and not follow_symlinks:
                    refusal = "a symlink leading outside the source root (set ingest.follow_symlinks = true to read it)"
                elif not os.path.isfile(real):
                    continue
            elif not e.is_file(follow_symlinks=False):
                continue
            found.append((rel, refusal))
    return sorted(found, key=lambda f: f[0].split("/"))  # path order: folder by folder


def _failed_item(rel: str, spec_extra: dict, fmt: str) -> SourceItem:
    """An item keyed by its path, that the ingest stage fails or rejects without reading."""
    return SourceItem(
        asset_id=canonical_hash({"unreadable": escape_path(rel)})[:ID_HEX],
        spec={"kind": "file", "path": rel, "sidecars": [], "warnings": [], **spec_extra},
        columns={"source_path": escape_path(rel), "format": fmt, "file_bytes": None},
    )


def _file_item(root: str, rel: str, refs: _Refs) -> SourceItem:
    path = Path(root) / rel
    extra = sidecars(path, refs)
    asset_id = file_asset_id(path, extra)
    size = sum(os.stat(p).st_size for p in [path, *extra])
    return SourceItem(
        asset_id=asset_id,
        spec={
            "kind": "file",
            "path": rel,
            "sidecars": [os.path.relpath(p, root) for p in extra],
            "warnings": list(refs.warnings),
        },
        columns={"source_path": escape_path(rel), "format": path.suffix.lower().lstrip("."), "file_bytes": size},
    )


def scan_folder(root: Path, follow_symlinks: bool = False) -> list[SourceItem]:
    """Every mesh file under ``root`` (recursive), one item per content.

    Files are visited in sorted path order; a file whose content id was
    already seen is listed in the first item's ``duplicates``. One file that
    cannot be listed (unreadable bytes, a name that is not UTF-8, a symlink
    out of the root) still gets its item, which the ingest stage turns into
    a failed or rejected row with the reason.
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        raise SourceError(
            f"source folder not found: {escape_path(str(root))} (pass --source PATH to a folder of meshes)"
        )
    real_root = os.path.realpath(root)
    items: dict[str, SourceItem] = {}
    scenes = photo_scenes(Path(real_root))
    for scene in scenes:
        item = photo_item(Path(real_root), scene, follow_symlinks)
        items.setdefault(item.asset_id, item)
    scene_rels = [s.relative_to(real_root).as_posix() + "/" for s in scenes]
    for rel, refusal in _walk(real_root, follow_symlinks):
        if any(rel.startswith(s) for s in scene_rels):
            continue
        fmt = os.path.splitext(rel)[1].lower().lstrip(".")
        if refusal is not None:
            item = _failed_item(rel, {"refused": refusal}, fmt)
        else:
            try:
                item = _file_item(real_root, rel, _Refs(real_root, follow_symlinks))
            except Exception as exc:  # noqa: BLE001 - one file's problem is that file's row
                item = _failed_item(rel, {"error": f"{type(exc).__name__}: {exc}"}, fmt)
        if item.asset_id in items:
            items[item.asset_id].duplicates.append(escape_path(rel))
            continue
        item.spec["root"] = real_root
        items[item.asset_id] = item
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
    """Folders holding real photos (see :func:`_is_photo_scene`); symlinked ``images/`` are not followed."""
    out = []
    for dirpath, dirnames, _ in os.walk(root):
        d = Path(dirpath)
        if "images" in dirnames and not (d / "images").is_symlink() and _is_photo_scene(d):
            out.append(d)
    return sorted(out)


def _scene_files(folder: Path, root: str, follow: bool) -> list[Path]:
    """Regular photo files of a scene subfolder that resolve inside the root."""
    out = []
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file() and (follow or inside(os.path.realpath(p), root)):
            out.append(p)
    return out


def photo_item(root: Path, scene: Path, follow_symlinks: bool = False) -> SourceItem:
    """One asset of real multi-view photos (the food domain).

    A scene folder holds ``images/*``, optionally ``masks/*`` (same file
    stems; mask nonzero = object; images without one are segmented by the
    ``segment`` stage), optionally ``cameras.json`` (per image file name:
    ``K`` 9 floats and ``c2w`` 16 floats, OpenCV, the mesh's units; without
    it the ``sfm`` stage recovers the cameras), optionally ``prompt.txt``
    (the object's class, the segmenter's text prompt) and the ground truth as
    ``mesh.<obj|ply|stl|off|glb|gltf>``. Files that resolve outside the source
    root are left out.
    """
    real_root = os.path.realpath(root)
    refs = _Refs(real_root, follow_symlinks)
    rel = scene.relative_to(root).as_posix()
    try:
        images = _scene_files(scene / "images", real_root, follow_symlinks)
        mask_dir = scene / "masks"
        masks = (
            {p.stem: p for p in _scene_files(mask_dir, real_root, follow_symlinks)}
            if mask_dir.is_dir() and not mask_dir.is_symlink()
            else {}
        )
        pairs = [(i, masks.get(i.stem)) for i in images]
        meshes = sorted(
            p
            for p in scene.iterdir()
            if p.stem == "mesh"
            and p.suffix.lower() in MESH_SUFFIXES
            and p.is_file()
            and (follow_symlinks or inside(os.path.realpath(p), real_root))
        )
        main = meshes[0] if meshes else scene / "mesh.obj"
        files = [x for pair in pairs for x in pair if x is not None]
        for extra in (scene / CAMERAS_FILE, scene / PROMPT_FILE):
            if extra.is_file() and (follow_symlinks or inside(os.path.realpath(extra), real_root)):
                files.append(extra)
        if meshes:
            files += sidecars(main, refs)
        h = hashlib.sha256()
        for f in ([main] if meshes else []) + files:
            h.update(os.fsencode(os.path.relpath(f, scene)) + b"\0")
            _hash_file(h, f)
        size = sum(f.stat().st_size for f in files)
    except Exception as exc:  # noqa: BLE001 - one scene's problem is that scene's row
        item = _failed_item(rel, {"error": f"{type(exc).__name__}: {exc}"}, "photos")
        item.spec["root"] = real_root
        item.columns["duplicate_paths"] = []
        return item
    return SourceItem(
        asset_id=h.hexdigest()[:ID_HEX],
        spec={
            "kind": "photos",
            "root": real_root,
            "path": main.relative_to(root).as_posix(),
            "has_mesh": bool(meshes),
            "sidecars": [f.relative_to(root).as_posix() for f in files],
            "photos": [
                [i.relative_to(scene).as_posix(), m.relative_to(scene).as_posix() if m else None] for i, m in pairs
            ],
            "warnings": list(refs.warnings),
        },
        columns={"source_path": escape_path(rel), "format": "photos", "file_bytes": size, "duplicate_paths": []},
    )


# ------------------------------------------------------------ parsing (in the worker)
# What follows interprets a file's structure; only the ingest stage (inside the
# per-asset isolation) and render (on the asset's own copy) call it.
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')
#: A face line of an OBJ with an index 0 (vertex, texture or normal).
_OBJ_ZERO_INDEX = re.compile(rb"(?m)^[ \t]*f[ \t][^\n]*?(?<=[ \t/])0(?=[\s/]|$)")


class ContainedResolver:
    """A trimesh resolver that hands out only the files in ``allowed``.

    Names are looked up relative to ``parent`` (as trimesh's own resolver
    does, falling back to the bare file name); whatever resolves to a path
    not in ``allowed`` (``realpath``) is refused with FileNotFoundError and
    recorded in ``refused``.

    Parameters
    ----------
    parent : Path
      Folder names are relative to (the mesh file's).
    allowed : iterable of Path
      Files a parser may read.
    """

    def __init__(self, parent: Path, allowed):
        self.parent = str(parent)
        self.allowed = {os.path.realpath(p) for p in allowed}
        self.refused: list[str] = []

    def get(self, name: str) -> bytes:
        name = str(name)
        for cand in (name.strip(), os.path.basename(name.strip())):
            if not cand or "\0" in cand:
                continue
            real = os.path.realpath(os.path.join(self.parent, cand))
            if real in self.allowed:
                with open(real, "rb") as fh:
                    return fh.read()
        # an MTL in a subfolder names its textures relative to itself; trimesh asks relative to the
        # mesh: take the one allowed file of that name
        same = [p for p in self.allowed if os.path.basename(p) == os.path.basename(name.strip())]
        if len(same) == 1:
            with open(same[0], "rb") as fh:
                return fh.read()
        self.refused.append(escape_path(name))
        raise FileNotFoundError(f"{name!r} is not a sidecar inside the source root")

    def __getitem__(self, name: str) -> bytes:
        return self.get(name)

    def __contains__(self, name: str) -> bool:
        try:
            self.get(name)
        except FileNotFoundError:
            return False
        return True

    def get_base(self) -> bytes:
        raise FileNotFoundError("no base file")

    def keys(self):
        return iter(())

    def namespaced(self, namespace: str) -> ContainedResolver:
        r = ContainedResolver(Path(self.parent) / namespace, ())
        r.allowed, r.refused = self.allowed, self.refused
        return r

    def write(self, name, data):
        raise PermissionError("ingest never writes through a resolver")


def check_gltf(path: Path, max_depth: int) -> None:
    """Shape checks of a .gltf's JSON before any parser walks it.

    Raises
    ------
    StageFailure
      ``unreadable``: not JSON, nested deeper than ``max_depth``, not an
      object, or ``buffers`` / ``images`` that are not lists of objects with
      string ``uri`` values.
    """
    data = path.read_bytes()
    # a flat scan (json's own parser recurses once per nesting level): drop
    # strings, then the running sum of opening minus closing brackets
    skeleton = np.frombuffer(_JSON_STRING.sub(b"", data), np.uint8)
    steps = np.isin(skeleton, (0x5B, 0x7B)).astype(np.int64) - np.isin(skeleton, (0x5D, 0x7D))
    if len(steps) and int(np.cumsum(steps).max()) > max_depth:
        raise StageFailure("unreadable", f"JSON nested deeper than ingest.max_json_depth={max_depth}")
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError) as exc:
        raise StageFailure("unreadable", f"not JSON: {exc}") from exc
    if not isinstance(doc, dict):
        raise StageFailure("unreadable", f"a glTF is a JSON object, this is a {type(doc).__name__}")
    for key in ("buffers", "images", "bufferViews", "accessors", "meshes", "nodes", "scenes", "materials", "textures"):
        value = doc.get(key, [])
        if not isinstance(value, list) or not all(isinstance(e, dict) for e in value):
            raise StageFailure("unreadable", f"glTF {key!r} must be a list of objects, got {type(value).__name__}")
        for e in value if key in ("buffers", "images") else ():
            if "uri" in e and not isinstance(e["uri"], str):
                raise StageFailure("unreadable", f"glTF {key} uri must be a string, got {e['uri']!r}"[:200])


def load_contained(path: Path, allowed, max_json_depth: int = 64, refused: list | None = None):
    """``trimesh.load`` of ``path`` as a scene, reading only ``allowed`` sidecars.

    Returns
    -------
    scene : trimesh.Scene
    refused : list of str
      Names the parser asked for and was refused (``refused`` when given,
      filled even when loading fails).
    """
    import trimesh  # here, not at import: enumeration in the main process needs no parser

    if path.suffix.lower() == ".gltf":
        check_gltf(path, max_json_depth)
    resolver = ContainedResolver(path.parent, allowed)
    if refused is not None:
        resolver.refused = refused
    if path.suffix.lower() == ".obj":
        with open(path, "rb") as fh:
            if _OBJ_ZERO_INDEX.search(fh.read()):
                raise Rejected("bad_faces", "an OBJ face uses index 0 (OBJ indices start at 1)")
    try:
        with open(path, "rb") as fh:
            try:
                str(path).encode("utf-8")
                stream = fh
            except UnicodeEncodeError:  # trimesh names nodes after the file: give it no name to encode
                stream = io.BytesIO(fh.read())
            scene = trimesh.load(
                stream, file_type=path.suffix.lower().lstrip("."), force="scene", process=False, resolver=resolver
            )
    except RecursionError as exc:
        raise StageFailure("unreadable", "RecursionError: the file nests too deep") from exc
    return scene, resolver.refused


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
                columns={
                    "source_path": f"{name}:{i}",
                    "format": "generated",
                    "file_bytes": None,
                    "duplicate_paths": [],
                },
            )
        )
    return items
