"""The census of a source folder: what became of every entry under it (never a silent skip).

Each directory entry the walk meets lands in exactly one category:

* a row of its own: ``read`` (a mesh format ingest parses), ``converted`` (converted to GLB in the
  worker), ``unsupported`` (a row with reason ``unsupported_format``), ``refused`` (a row the scan
  already refuses: a symlink out of the root, a name it cannot list);
* part of another row: ``duplicate`` (same content as an earlier file: its row's ``duplicate_paths``),
  ``sidecar`` (an MTL, texture or buffer a mesh uses), ``photo_scene`` (a file of a photo scene);
* ``ignored:<rule>``, counted and not rowed, by the rule in :func:`ignored_rule` (docs/formats.md);
* ``skipped:<reason>``: an entry that is not a regular file or cannot be walked (``fifo``, ``socket``,
  ``device``, ``broken_symlink``, ``symlink_loop``, ``folder_symlink`` (a folder link not followed),
  ``too_deep``, ``path_too_long``, ``unreadable_folder``, ``output_folder`` (the dataset being written,
  when it lies inside the source)).

The ingest run writes it to ``census.json`` in the domain folder (:data:`CENSUS_FILE`); ``status`` and
the card read it from there.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

from stages.sources.items import escape_path

CENSUS_FILE = "census.json"
#: Examples kept per category (paths as stored in manifests).
EXAMPLES = 5
#: Categories whose files each have their own ingest row.
ROW_CATEGORIES = ("read", "converted", "unsupported", "refused")
#: Categories whose files are part of another row.
PART_CATEGORIES = ("duplicate", "sidecar", "photo_scene")

#: Files whose name (without suffix, lower case) starts with one of these are documentation or legal text.
DOC_STEMS = ("readme", "license", "licence", "copying", "notice", "authors", "credits", "changelog", "attribution")
#: Suffixes of documentation, text and metadata files (ignored by design).
DOC_SUFFIXES = (".txt", ".md", ".rst", ".pdf", ".html", ".htm", ".rtf", ".doc", ".docx", ".odt")
META_SUFFIXES = (".json", ".yaml", ".yml", ".toml", ".csv", ".tsv", ".xml", ".ini", ".cfg", ".url", ".log")
#: Image suffixes: a texture when a mesh names it, else a thumbnail or preview (ignored by design).
IMAGE_SUFFIXES = (
    ".png",
    ".jpg",
    ".jpeg",
    ".tga",
    ".bmp",
    ".tif",
    ".tiff",
    ".exr",
    ".hdr",
    ".webp",
    ".dds",
    ".gif",
    ".psd",
)
#: Sidecar suffixes of the formats read: used when a mesh names them, else ignored.
SIDECAR_SUFFIXES = (".mtl", ".bin")


def ignored_rule(name: str) -> str | None:
    """The ignored-by-design rule a file name falls under, or None (it gets a row).

    Applied only to files no mesh uses: ``hidden`` (name starts with ``.``), ``docs`` (README, licences,
    credits, text and documents), ``metadata`` (JSON, YAML, CSV, XML...), ``image`` (an image no mesh
    names: thumbnails, previews, spare textures), ``unused_sidecar`` (an MTL or .bin no mesh names).
    """
    low = name.lower()
    stem, dot, suffix = low.rpartition(".")
    if not dot:
        stem, suffix = low, ""
    else:
        suffix = "." + suffix
    if low.startswith("."):
        return "hidden"
    if suffix in DOC_SUFFIXES or (stem or low).startswith(DOC_STEMS):
        return "docs"
    if suffix in META_SUFFIXES:
        return "metadata"
    if suffix in IMAGE_SUFFIXES:
        return "image"
    if suffix in SIDECAR_SUFFIXES:
        return "unused_sidecar"
    return None


@dataclass
class Census:
    """Counts per category, and a few example paths per category."""

    counts: collections.Counter = field(default_factory=collections.Counter)
    examples: dict = field(default_factory=dict)

    def add(self, category: str, rel: str) -> None:
        self.counts[category] += 1
        ex = self.examples.setdefault(category, [])
        if len(ex) < EXAMPLES:
            ex.append(escape_path(rel))

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def to_dict(self) -> dict:
        return {
            "entries": self.total,
            "counts": dict(sorted(self.counts.items())),
            "examples": dict(sorted(self.examples.items())),
        }


def summary_line(census: dict) -> str:
    """One line for ``status`` and the card: rows, parts of rows, ignored and skipped entries."""
    counts = census.get("counts", {})

    def group(prefix: str) -> tuple[int, str]:
        sub = {k.split(":", 1)[1]: v for k, v in counts.items() if k.startswith(prefix)}
        return sum(sub.values()), ", ".join(f"{k} {v}" for k, v in sorted(sub.items()))

    rows = ", ".join(f"{counts[c]} {c}" for c in ROW_CATEGORIES if counts.get(c))
    parts = ", ".join(f"{counts[c]} {c.replace('_', ' ')}" for c in PART_CATEGORIES if counts.get(c))
    n_ign, ign = group("ignored:")
    n_skip, skip = group("skipped:")
    out = [f"{census.get('entries', 0)} entries", f"rows: {rows or 'none'}"]
    if parts:
        out.append(f"in rows: {parts}")
    out.append(f"ignored by design: {n_ign}" + (f" ({ign})" if ign else ""))
    out.append(f"skipped: {n_skip}" + (f" ({skip})" if skip else ""))
    return "; ".join(out)
