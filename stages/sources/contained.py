"""Loading a mesh file inside the worker with only the sidecars the scan allowed (the contained resolver),
and the glTF checks that run before trimesh parses it."""

from __future__ import annotations

import io
import json
import os
import re
from pathlib import Path

import numpy as np

from stages.base import Rejected, StageFailure
from stages.sources.items import escape_path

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

    def __init__(self, parent: Path, allowed, reader=None):
        self.parent = str(parent)
        allowed = [os.fspath(p) for p in allowed]
        # by the name the scan recorded (a swap of it for a link is caught by the reader), then by real path
        self.lexical = {os.path.normpath(os.path.abspath(p)): p for p in allowed}
        self.allowed = {os.path.realpath(p): p for p in allowed}
        self.reader = reader
        self.refused: list[str] = []

    def _read(self, path: str) -> bytes:
        if self.reader is not None:
            return self.reader(path)
        with open(path, "rb") as fh:
            return fh.read()

    def get(self, name: str) -> bytes:
        name = str(name)
        for cand in (name.strip(), os.path.basename(name.strip())):
            if not cand or "\0" in cand:
                continue
            joined = os.path.join(self.parent, cand)
            lexical = os.path.normpath(joined)
            if lexical in self.lexical:
                return self._read(self.lexical[lexical])
            real = os.path.realpath(joined)
            if real in self.allowed:
                return self._read(self.allowed[real])
        # an MTL in a subfolder names its textures relative to itself; trimesh asks relative to the
        # mesh: take the one allowed file of that name
        same = [p for p in self.lexical.values() if os.path.basename(p) == os.path.basename(name.strip())]
        if len(same) == 1:
            return self._read(same[0])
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
        r = ContainedResolver(Path(self.parent) / namespace, (), self.reader)
        r.allowed, r.lexical, r.refused = self.allowed, self.lexical, self.refused
        return r

    def write(self, name, data):
        raise PermissionError("ingest never writes through a resolver")


#: Required glTF extensions the loader honours (trimesh reads them; draco needs a decoder, see below).
SUPPORTED_EXTENSIONS = ("KHR_materials_pbrSpecularGlossiness", "KHR_texture_transform", "KHR_materials_unlit")
DRACO = "KHR_draco_mesh_compression"
#: Reason code of a glTF that requires an extension nothing here decodes.
UNSUPPORTED_EXTENSION = "unsupported_extension"


def _draco_available() -> bool:
    try:
        import DracoPy  # noqa: F401  (trimesh's draco handler imports it)
    except ImportError:
        return False
    return True


def glb_json(data: bytes) -> bytes | None:
    """The JSON chunk of a GLB (its first chunk, by the header's length), or None when it has none."""
    if len(data) < 20 or data[:4] != b"glTF":
        return None
    length, kind = int.from_bytes(data[12:16], "little"), data[16:20]
    return data[20 : 20 + length] if kind == b"JSON" else None


def check_extensions(doc: dict) -> None:
    """Raise ``unsupported_extension`` for an ``extensionsRequired`` entry this install cannot decode.

    Raises
    ------
    Rejected
      ``unsupported_extension``, naming each one (draco: with the install line of its decoder).
    """
    required = doc.get("extensionsRequired") or []
    if not isinstance(required, list):
        raise StageFailure("unreadable", "glTF extensionsRequired must be a list of names")
    missing = []
    for ext in required:
        name = str(ext)[:100]
        if name == DRACO:
            if not _draco_available():
                missing.append(f"{DRACO} (no decoder here: pip install 'volsurf[draco]')")
        elif name not in SUPPORTED_EXTENSIONS:
            missing.append(name)
    if missing:
        raise Rejected(UNSUPPORTED_EXTENSION, f"the glTF requires {', '.join(missing)}"[:500])


def check_gltf(path: Path, max_depth: int, data: bytes | None = None) -> None:
    """Shape checks of a .gltf's JSON before any parser walks it.

    Raises
    ------
    StageFailure
      ``unreadable``: not JSON, nested deeper than ``max_depth``, not an
      object, or ``buffers`` / ``images`` that are not lists of objects with
      string ``uri`` values.
    Rejected
      ``unsupported_extension`` (:func:`check_extensions`).
    """
    data = path.read_bytes() if data is None else data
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
    check_extensions(doc)


def load_contained(path: Path, allowed, max_json_depth: int = 64, refused: list | None = None, reader=None):
    """``trimesh.load`` of ``path`` as a scene, reading only ``allowed`` sidecars.

    ``reader(path) -> bytes`` reads the mesh file and each sidecar (default: plain reads); the ingest
    stage passes one that checks each file is the one the scan saw (:class:`stages.sources.checked.CheckedFiles`).

    Returns
    -------
    scene : trimesh.Scene
    refused : list of str
      Names the parser asked for and was refused (``refused`` when given,
      filled even when loading fails).
    """
    import trimesh  # here, not at import: enumeration in the main process needs no parser

    if reader is None:
        data = path.read_bytes()
    else:
        data = reader(os.fspath(path))
    suffix = path.suffix.lower()
    if suffix == ".gltf":
        check_gltf(path, max_json_depth, data)
    elif suffix == ".glb" and (head := glb_json(data)) is not None:
        check_gltf(path, max_json_depth, head)
    resolver = ContainedResolver(path.parent, allowed, reader)
    if refused is not None:
        resolver.refused = refused
    if suffix == ".obj" and _OBJ_ZERO_INDEX.search(data):
        raise Rejected("bad_faces", "an OBJ face uses index 0 (OBJ indices start at 1)")
    try:
        stream = io.BytesIO(data)
        try:
            str(path).encode("utf-8")
            stream.name = os.fspath(path)  # trimesh names nodes after the file
        except UnicodeEncodeError:  # give it no name it cannot encode
            pass
        scene = trimesh.load(stream, file_type=suffix.lstrip("."), force="scene", process=False, resolver=resolver)
    except RecursionError as exc:
        raise StageFailure("unreadable", "RecursionError: the file nests too deep") from exc
    return scene, resolver.refused
