"""The image files a converted format (FBX, .blend, Collada, 3DS, USD) names, found by a flat byte scan
in the main process and resolved inside the source root like an MTL's ``map_Kd``.

No parser runs here: a bounded, chunked scan for tokens ending in an image suffix. FBX files often
hold the artist's absolute (Windows) path next to a relative one; a name is tried as written (``\\``
read as ``/``) and then by its base name in the file's folder. Whatever is found becomes a sidecar the
conversion may read; a name that leads out of the root is recorded in the item's warnings and the
converter never sees it (it is not in the staging folder; see :mod:`stages.convert.blender_job`).
"""

from __future__ import annotations

import re
from pathlib import Path

from stages.sources.sidecars import Refs

#: Bytes of a converted file the scan reads at most (a texture table sits in the first megabytes).
SCAN_BYTES = 64 << 20
#: Image names kept per file at most (the rest are not looked at).
MAX_NAMES = 256
_CHUNK = 1 << 20
_OVERLAP = 512
_NAME = re.compile(
    rb"([A-Za-z0-9_./\\:~ ()\[\]+,@#$%&=-]{1,255}?\.(?:png|jpe?g|tga|bmp|tiff?|exr|hdr|webp|dds|gif))(?![A-Za-z0-9])",
    re.IGNORECASE,
)


def _names(path: Path) -> list[str]:
    found: dict[str, None] = {}
    with open(path, "rb") as fh:
        tail, read = b"", 0
        while read < SCAN_BYTES and len(found) < MAX_NAMES:
            chunk = fh.read(_CHUNK)
            if not chunk:
                break
            read += len(chunk)
            data = tail + chunk
            for m in _NAME.finditer(data):
                raw = m.group(1).strip(b" @")
                if raw.startswith(b"//"):  # Blender's "relative to the .blend"
                    raw = raw[2:]
                if raw:
                    found.setdefault(raw.decode("utf-8", "surrogateescape"), None)
            tail = data[-_OVERLAP:]
    return list(found)[:MAX_NAMES]


#: Formats whose images travel inside the file (a USDZ is a zip holding its textures).
SELF_CONTAINED = (".usdz",)


def image_refs(path: Path, refs: Refs) -> list[Path]:
    """Image files inside the root that ``path`` names (resolved), refusals in ``refs.warnings``."""
    out: list[Path] = []
    if path.suffix.lower() in SELF_CONTAINED:
        return out
    for name in _names(path):
        posix = name.replace("\\", "/")
        tries = []
        if not re.match(r"^[A-Za-z]:/", posix) and not posix.startswith("/"):
            tries.append(posix)
        base = posix.rsplit("/", 1)[-1]
        if base and base not in tries:
            tries.append(base)
        before = len(refs.warnings)
        hit = None
        for cand in tries:
            hit = refs.resolve(path.parent, cand, "texture")
            if hit is not None:
                break
        if hit is not None:
            del refs.warnings[before:]
            out.append(hit)
        elif posix.startswith("/") or "../" in posix:  # a name leading out: say so once
            del refs.warnings[before:]
            refs.warnings.append(f"texture {name[:200]!r}: outside the source root, not read")
        else:  # an artist's path that is not here, or a token that only looks like a name: the converter
            del refs.warnings[before:]  # says which images it could not find
    return out
