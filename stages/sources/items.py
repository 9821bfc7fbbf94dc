"""What a source yields: :class:`SourceItem`, the id rules, lossless path names, the error type.

The leaf of ``stages.sources``: the folder walk, the photo scenes and the generators all build items here.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

from stages.base import canonical_hash

#: Mesh formats the ingest stage reads (lower-case suffixes).
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
ID_HEX = 20
#: Reason code of a mesh file that is a symlink leading out of the source root.
OUTSIDE_SOURCE = "outside_source"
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


def failed_item(rel: str, spec_extra: dict, fmt: str) -> SourceItem:
    """An item keyed by its path, that the ingest stage fails or rejects without reading."""
    return SourceItem(
        asset_id=canonical_hash({"unreadable": escape_path(rel)})[:ID_HEX],
        spec={"kind": "file", "path": rel, "sidecars": [], "warnings": [], **spec_extra},
        columns={"source_path": escape_path(rel), "format": fmt, "file_bytes": None},
    )


#: Significant digits a generator's drawn parameters keep. The asset id hashes them, and the last bits of a
#: float drawn through numpy can differ between numpy releases (seen: one primitive of seven changed its id
#: on a fresh install); rounded, the same seed names the same asset on every install, and the geometry is
#: built from the rounded values so the id and the shape agree.
PARAM_DIGITS = 12


def stable_params(value):
    """``value`` (a JSON-ready structure) with every float rounded to :data:`PARAM_DIGITS` significant digits."""
    if isinstance(value, float):
        return float(f"{value:.{PARAM_DIGITS}g}")
    if isinstance(value, dict):
        return {k: stable_params(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [stable_params(v) for v in value]
    return value


def generator_items(name: str, count: int, seed: int, weights: dict | None = None) -> list[SourceItem]:
    """``count`` assets of generator ``name`` under domain ``seed`` (parameters through :func:`stable_params`)."""
    from stages.generators import GENERATORS

    if name not in GENERATORS:
        raise SourceError(f"unknown generator {name!r}; known: {sorted(GENERATORS)}")
    gen = GENERATORS[name]
    items = []
    for i in range(count):
        params = stable_params(gen.draw_params(seed, i, weights or None))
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
