"""The names a mesh file refers to (MTL, textures, glTF buffers), found by a flat token scan and resolved
inside the source root; and the content id that covers them."""

from __future__ import annotations

import hashlib
import json
import os
import re
import urllib.parse
from pathlib import Path

from stages.sources.checked import hash_path, open_regular
from stages.sources.items import ID_HEX, escape_path, inside

#: Longest line the reference scan of an OBJ or MTL looks at (bytes); longer lines are skipped.
SCAN_LINE_MAX = 1 << 16
#: Longest file name a warning quotes (characters); a longer one is cut and says how long it was.
WARNING_NAME_MAX = 200
#: Most warnings one item records; the rest are counted in a last one.
WARNINGS_MAX = 50
#: Bytes of a .gltf the main process reads at a time while looking for URIs.
_GLTF_WINDOW = 1 << 22
#: MTL keywords whose last token names a texture file.
MTL_MAP_KEYS = ("bump", "disp", "decal", "norm", "refl")
_MTLLIB = re.compile(rb"(?m)^[ \t]*mtllib[ \t]+([^\r\n]+)")
_URI = re.compile(rb'"uri"\s*:\s*("[^"\\]*(?:\\.[^"\\]*)*")')


def _lines(path: Path):
    """Lines of a text file as bytes, each at most ``SCAN_LINE_MAX`` (longer ones skipped)."""
    fd, _ = open_regular(os.path.realpath(path))  # never blocks on a FIFO, never follows a swapped link
    with open(fd, "rb") as fh:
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
        self.dropped = 0
        self._seen: dict = {}  # (base, name) -> result: a name written on 4,000 lines is resolved once

    def warn(self, text: str) -> None:
        """Record a warning, at most ``WARNINGS_MAX`` of them (the rest counted in the last one)."""
        if len(self.warnings) < WARNINGS_MAX:
            self.warnings.append(text)
            return
        self.dropped += 1
        self.warnings[-1] = f"... and {self.dropped} more warnings like the ones above"

    def resolve(self, base: Path, name: str, what: str) -> Path | None:
        """The file ``name`` (relative to ``base``) names, or None (recorded when refused, once)."""
        key = (os.fspath(base), name)
        if key not in self._seen:
            self._seen[key] = self._resolve(base, name, what)
        return self._seen[key]

    def prepare(self, lexical: str) -> None:
        """Called with a name that lies inside the root, before it is looked at: nothing here (a bucket's
        scan fetches the object it names into its mirror: :class:`stages.sources.bucket.BucketRefs`)."""

    def _resolve(self, base: Path, name: str, what: str) -> Path | None:
        shown = shown_name(name)
        if "\0" in name or name.startswith("\\") or re.match(r"^[A-Za-z]:[\\/]", name):
            self.warn(f"{what} {shown}: not a POSIX path, not read")
            return None
        # an absolute name counts like a relative one: it must resolve inside the root
        lexical = os.path.normpath(os.path.join(os.path.realpath(base), name))
        real = os.path.realpath(lexical)
        if not inside(real, self.root):
            if not inside(lexical, self.root):
                self.warn(f"{what} {shown}: outside the source root, not read")
                return None
            if not self.follow:
                self.warn(
                    f"{what} {shown}: symlink leading outside the source root, not read "
                    "(set ingest.follow_symlinks = true to allow)"
                )
                return None
        self.prepare(lexical)
        if not os.path.exists(real):
            self.warn(f"{what} {shown}: not found")
            return None
        if not os.path.isfile(real):
            self.warn(f"{what} {shown}: not a regular file")
            return None
        # keep the name as written (a symlink's own name) when it lies in the root
        return Path(lexical if inside(lexical, self.root) else real)


def shown_name(name: str) -> str:
    """``name`` quoted for a warning, escaped and cut to ``WARNING_NAME_MAX`` characters."""
    shown = repr(escape_path(name))
    if len(shown) > WARNING_NAME_MAX:
        shown = f"{shown[: WARNING_NAME_MAX - 1]}...' ({len(name)} characters)"
    return shown


def _decode(raw: bytes) -> str:
    return raw.decode("utf-8", "surrogateescape")


def _obj_sidecars(path: Path, refs: Refs) -> list[Path]:
    """MTL files an OBJ names and the texture files those MTLs name.

    One pass over the OBJ's lines and one over each distinct MTL (an OBJ naming the same MTL on
    thousands of lines reads it once): linear in the files' sizes, never a whole file in memory.
    """
    out: list[Path] = []
    done: set[str] = set()
    for line in _lines(path):
        m = _MTLLIB.match(line)
        if m is None:
            continue
        mtl = refs.resolve(path.parent, _decode(m.group(1).strip()), "mtllib")
        if mtl is None or os.path.realpath(mtl) in done:
            continue
        done.add(os.path.realpath(mtl))
        out.append(mtl)
        for mline in _lines(mtl):
            t = mline.split()
            key = t[0].lower() if t else b""
            if len(t) >= 2 and (key.startswith(b"map_") or key.decode("latin-1") in MTL_MAP_KEYS):
                tex = refs.resolve(mtl.parent, _decode(t[-1]), key.decode("latin-1"))
                if tex is not None:
                    out.append(tex)
    return out


def _uri_tokens(path: Path):
    """The raw ``"uri": "..."`` strings of a .gltf, read through one reused window (bounded memory
    whatever its size)."""
    fd, _ = open_regular(os.path.realpath(path))
    keep = SCAN_LINE_MAX + 64  # a match starting this close to a window's end is looked for in the next
    window = bytearray(keep + _GLTF_WINDOW)
    view = memoryview(window)
    have = 0
    with open(fd, "rb") as fh:
        while True:
            n = fh.readinto(view[have : have + _GLTF_WINDOW])
            total = have + n
            end = total if n == 0 else max(0, total - keep)
            for m in _URI.finditer(window, 0, total):
                if m.start() >= end:
                    break
                yield bytes(m.group(1))
            if n == 0:
                return
            have = total - end
            window[:have] = window[end:total]


def _gltf_sidecars(path: Path, refs: Refs) -> list[Path]:
    """Buffers and images a .gltf file names by relative URI (a token scan, not a JSON parse)."""
    out = []
    for raw in _uri_tokens(path):
        if len(raw) > SCAN_LINE_MAX:
            continue
        try:
            uri = json.loads(raw)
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


def file_asset_id(path: Path, extra: list[Path], scanned: dict | None = None) -> str:
    """Content id of a mesh file, the format it is parsed as and its sidecars (names relative to it).

    The same bytes under two suffixes are two assets (each parser may read them differently). With
    ``scanned``, each file's identity (:func:`stages.sources.checked.identity`) is recorded under its
    path, so the worker can check it reads the very file hashed.
    """
    h = hashlib.sha256()
    ident = hash_path(h, path)
    if scanned is not None:
        scanned[str(path)] = ident
    h.update(b"\0format:" + path.suffix.lower().encode("utf-8", "surrogateescape"))
    for p in extra:
        h.update(b"\0" + os.fsencode(os.path.relpath(p, path.parent)) + b"\0")
        ident = hash_path(h, p)
        if scanned is not None:
            scanned[str(p)] = ident
    return h.hexdigest()[:ID_HEX]
