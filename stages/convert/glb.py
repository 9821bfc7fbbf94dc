"""Embed the external images a converter's GLB names, taking them only from the staging folder.

Assimp's GLB writer names a source file's external images by ``uri`` instead of embedding them. An
image is embedded when its name resolves (relative to the source file, else by base name) to a file of
the staging folder, which holds only the sidecars the scan allowed inside the source root; any other
``uri`` is left as it is, and the parse of the GLB (no sidecar allowed) refuses it.
"""

from __future__ import annotations

import json
import os
import struct
import urllib.parse
from pathlib import Path

_MAGIC, _JSON, _BIN = 0x46546C67, 0x4E4F534A, 0x004E4942
MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}


def _inside(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)


def _find(name: str, src: Path, stage: Path) -> Path | None:
    root = os.path.realpath(stage)
    posix = urllib.parse.unquote(name).replace("\\", "/")
    cands = [os.path.realpath(os.path.join(src.parent, posix))] if not posix.startswith("/") else []
    base = posix.rsplit("/", 1)[-1].lower()
    cands += [os.path.realpath(os.path.join(d, f)) for d, _, fs in os.walk(stage) for f in fs if f.lower() == base]
    for c in cands:
        if _inside(c, root) and os.path.isfile(c) and not os.path.islink(c):
            return Path(c)
    return None


def embed_images(glb: bytes, src: Path, stage: Path) -> tuple[bytes, int]:
    """``glb`` with every external image found in ``stage`` embedded; and how many were.

    ``glb`` that is not a binary glTF 2.0 is returned unchanged.
    """
    if len(glb) < 20 or struct.unpack_from("<III", glb)[0] != _MAGIC:
        return glb, 0
    n_json, kind = struct.unpack_from("<II", glb, 12)
    if kind != _JSON:
        return glb, 0
    doc = json.loads(glb[20 : 20 + n_json])
    pos, binary = 20 + n_json, b""
    if pos + 8 <= len(glb):
        n_bin, kind = struct.unpack_from("<II", glb, pos)
        if kind == _BIN:
            binary = glb[pos + 8 : pos + 8 + n_bin]
    images = doc.get("images") or []
    embedded, data = 0, bytearray(binary)
    for img in images:
        uri = img.get("uri")
        if not isinstance(uri, str) or uri.startswith("data:"):
            continue
        found = _find(uri, src, stage)
        if found is None or found.suffix.lower() not in MIME:
            continue
        while len(data) % 4:
            data.append(0)
        views = doc.setdefault("bufferViews", [])
        views.append({"buffer": 0, "byteOffset": len(data), "byteLength": found.stat().st_size})
        data += found.read_bytes()
        img.pop("uri")
        img["bufferView"], img["mimeType"] = len(views) - 1, MIME[found.suffix.lower()]
        embedded += 1
    if not embedded:
        return glb, 0
    while len(data) % 4:
        data.append(0)
    buffers = doc.setdefault("buffers", [])
    if not buffers or "uri" in buffers[0]:
        buffers.insert(0, {})  # the GLB's own binary chunk is buffer 0
        for v in doc["bufferViews"][:-embedded]:
            v["buffer"] = v.get("buffer", 0) + 1
    buffers[0]["byteLength"] = len(data)
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    body = struct.pack("<II", len(text), _JSON) + text + struct.pack("<II", len(data), _BIN) + bytes(data)
    return struct.pack("<III", _MAGIC, 2, 12 + len(body)) + body, embedded
