"""The names a mesh file refers to (MTL, textures, glTF buffers), found by a flat token scan and resolved
inside the source root; and the content id that covers them."""

from __future__ import annotations

import hashlib
import json
import os
import re
import urllib.parse
from pathlib import Path

from stages.sources.items import ID_HEX, escape_path, hash_file, inside

#: Longest line the reference scan of an OBJ or MTL looks at (bytes); longer lines are skipped.
SCAN_LINE_MAX = 1 << 16
#: MTL keywords whose last token names a texture file.
MTL_MAP_KEYS = ("bump", "disp", "decal", "norm", "refl")
_MTLLIB = re.compile(rb"(?m)^[ \t]*mtllib[ \t]+([^\r\n]+)")
_URI = re.compile(rb'"uri"\s*:\s*("[^"\\]*(?:\\.[^"\\]*)*")')


def _lines(path: Path):
    """Lines of a text file as bytes, each at most ``SCAN_LINE_MAX`` (longer ones skipped)."""
    with open(path, "rb") as fh:
        skipping = False
        while line := fh.readline(SCAN_LINE_MAX):
            long = not line.endswith(b"\n") and len(line) == SCAN_LINE_MAX
            if not skipping and not long:
                yield line
            skipping = long


class Refs:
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


def _obj_sidecars(path: Path, refs: Refs) -> list[Path]:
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


def _gltf_sidecars(path: Path, refs: Refs) -> list[Path]:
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


def sidecars(path: Path, refs: Refs | None = None) -> list[Path]:
    """Support files a mesh file needs, deduplicated, in a stable order.

    Every returned path lies inside the source root (or is a symlink the
    caller allowed); refused names are in ``refs.warnings``.
    """
    if refs is None:
        refs = Refs(os.path.realpath(path.parent), False)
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
    hash_file(h, path)
    for p in extra:
        h.update(b"\0" + os.fsencode(os.path.relpath(p, path.parent)) + b"\0")
        hash_file(h, p)
    return h.hexdigest()[:ID_HEX]

