"""What a bucket source's scan learnt, kept for the next scan: ``source_scan.parquet`` in the domain folder.

A bucket scan (:mod:`stages.sources.bucket`) downloads each mesh object, and the objects it names, to hash
them into an asset id. The cache keeps each item the scan built, keyed by the object's key and the
identity its listing gives (``[size, ETag, version id]``), with what the scan *looked at* to build it:
every name it asked the listing for (the mesh itself, its MTL, textures, buffers, a scene's photos) and
what the listing held there then: an object's identity, ``"folder"`` (a prefix) or ``None`` (nothing).

The next scan lists the prefix as always and takes an item from the cache only when every one of those
names is in the same state in the new listing (for a photo scene, also the same set of its own files);
then it downloads nothing for that item. An object whose ETag, size or version changed, a sidecar that
appeared, went or changed, is a miss: that item is hashed again, from downloads, as on a first scan.
The source-boundary rules are unchanged: the cache only ever holds what a scan built under them.

An item is kept only when every object its scan downloaded came back with its listing's size and ETag (an
object replaced between the listing and its download is hashed again next time). The file is ignored
whole when it was written for another source URL or another :data:`CACHE_VERSION`, or cannot be read;
deleting it makes the next scan download everything again. Only ``volsurf run`` (the ingest stage's plan)
writes it; the read-only commands read it.
"""

from __future__ import annotations

import json
import logging
import os

import pyarrow as pa
import pyarrow.parquet as pq

from stages.sources.items import SourceItem

log = logging.getLogger(__name__)

#: The cache's file in the domain folder (beside ``census.json``).
SCAN_CACHE_FILE = "source_scan.parquet"
#: Bump when what a scan makes of the same objects changes (the id rules of ``stages.sources``): older
#: caches are then ignored.
CACHE_VERSION = 1
#: The file's schema metadata key: ``{"version", "source"}``.
META_KEY = b"volsurf.source_scan"
#: The kinds of entry: a mesh (or converted) object, a photo scene (a ``"folder/"`` prefix).
MESH, SCENE = "mesh", "scene"
FOLDER = "folder"
SCHEMA = pa.schema(
    [
        ("kind", pa.string()),
        ("key", pa.string()),  # relative to the source prefix
        ("size", pa.int64()),
        ("etag", pa.string()),
        ("version_id", pa.string()),
        ("probes", pa.string()),  # JSON: {relative key: identity | "folder" | null}
        ("own", pa.string()),  # JSON: a scene's own files (sorted); null for a mesh
        ("item", pa.string()),  # JSON: {"asset_id", "spec", "columns"}
    ]
)


def listing_state(rel: str, objects: dict, folders: set, identity) -> list | str | None:
    """What the listing holds at ``rel``: the object's identity (``identity(entry)``), :data:`FOLDER`, None."""
    if rel in objects:
        return identity(objects[rel])
    return FOLDER if rel in folders else None


class ScanCache:
    """The items of the last scan of ``source``, looked up by the next (:meth:`lookup`) and those of this
    scan recorded (:meth:`record`) for the file written after it (:meth:`to_bytes`).

    ``hits`` and ``misses`` count this scan's lookups.
    """

    def __init__(self, source: str, entries: dict | None = None):
        self.source = str(source)
        self.old: dict[tuple[str, str], dict] = entries or {}
        self.new: dict[tuple[str, str], dict] = {}
        self.hits = self.misses = 0
        self._converters: dict[str, object] = {}

    # ---------------------------------------------------------------- reading
    @classmethod
    def read(cls, path, source: str) -> ScanCache:
        """The cache at ``path`` (a local file or an object) if it was written for ``source`` by this
        :data:`CACHE_VERSION`; else an empty one."""
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return cls(source)
        except OSError as exc:
            log.warning("source scan cache %s not read (%s): every object is hashed again", path, exc)
            return cls(source)
        try:
            table = pq.read_table(pa.BufferReader(data))
            meta = json.loads((table.schema.metadata or {}).get(META_KEY, b"{}"))
        except (pa.ArrowException, ValueError) as exc:
            log.warning("source scan cache %s is damaged (%s): every object is hashed again", path, exc)
            return cls(source)
        if meta.get("version") != CACHE_VERSION or meta.get("source") != str(source):
            return cls(source)
        entries = {}
        for row in table.to_pylist():
            entries[(row["kind"], row["key"])] = row
        return cls(source, entries)

    def _converter_same(self, spec: dict) -> bool:
        """Whether the converter a cached item was converted with is the one this host would use now."""
        if "convert" not in spec:
            return True
        from stages import convert

        suffix = os.path.splitext(spec.get("path") or "")[1].lower()
        if suffix not in self._converters:
            conv = convert.converter_for(suffix)
            self._converters[suffix] = None if conv is None else {"converter": conv[0].name, "version": conv[1]}
        return self._converters[suffix] == spec["convert"]

    def lookup(self, kind: str, rel: str, objects: dict, folders: set, identity, own=None) -> SourceItem | None:
        """The cached item of ``rel`` when everything its scan looked at is as the listing (``objects``,
        ``folders``; ``identity`` of an entry) holds it now, and for a scene its ``own`` files are the same;
        the entry is then kept for the next file. None (a miss) otherwise."""
        row = self.old.get((kind, rel))
        if row is not None:
            probes = json.loads(row["probes"])
            same = all(_state(listing_state(r, objects, folders, identity)) == _state(s) for r, s in probes.items())
            if same and kind == SCENE:
                same = json.loads(row["own"] or "[]") == sorted(own or ())
            if same:
                stored = json.loads(row["item"])
                if self._converter_same(stored["spec"]):
                    self.hits += 1
                    self.new[(kind, rel)] = row
                    return SourceItem(stored["asset_id"], stored["spec"], stored["columns"])
        self.misses += 1
        return None

    # ---------------------------------------------------------------- writing
    def record(self, kind: str, rel: str, probes: dict, item: SourceItem, own=None) -> None:
        """Keep ``item`` (built now from downloads; copied as it is) for the next scan, with ``probes``:
        relative key -> its listing state when the scan looked (:func:`listing_state`)."""
        ident = probes.get(rel) if kind == MESH else None
        size, etag, version = (ident if isinstance(ident, list) else [None, "", ""])[:3]
        self.new[(kind, rel)] = {
            "kind": kind,
            "key": rel,
            "size": size,
            "etag": etag,
            "version_id": version,
            "probes": json.dumps(probes, sort_keys=True),
            "own": json.dumps(sorted(own)) if own is not None else None,
            "item": json.dumps({"asset_id": item.asset_id, "spec": item.spec, "columns": item.columns}),
        }

    @property
    def changed(self) -> bool:
        """Whether this scan's entries differ from the file's (a new item, or one gone): worth a write."""
        return self.new.keys() != self.old.keys() or self.misses > 0

    def to_bytes(self) -> bytes:
        """The entries of this scan as a Parquet file (zstd)."""
        rows = [self.new[k] for k in sorted(self.new)]
        meta = {META_KEY: json.dumps({"version": CACHE_VERSION, "source": self.source}).encode()}
        table = pa.Table.from_pylist(rows, schema=SCHEMA.with_metadata(meta))
        buf = pa.BufferOutputStream()
        pq.write_table(table, buf, compression="zstd")
        return buf.getvalue().to_pybytes()


def _state(value):
    """A listing state as compared (JSON turns tuples into lists)."""
    return list(value) if isinstance(value, (list, tuple)) else value
