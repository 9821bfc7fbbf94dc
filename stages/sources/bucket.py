"""A source on object storage: ``--source s3://bucket/prefix`` (``gs://`` through gcsfs).

The scan (main process) lists the prefix once; each object is an entry of the same census as a folder's
(:func:`stages.sources.folder.collect`: the same suffix handling, ignore rules, duplicates and rows).
For each mesh object it downloads the object into a private mirror folder, finds the names it refers to
with the folder's own token scan, and fetches a referenced object only when the name lies inside the
mirror (the prefix) and the listing holds it (:class:`BucketRefs`); the mirror is removed once the
asset's id is hashed. A name that leads out of the prefix (``../``, absolute, another bucket, a URL) is
refused by the same test, with the same warning, as in a folder: nothing outside the prefix is ever
asked for.

Identity is the object's ``[size, ETag, version id]`` (:func:`object_identity`) in place of a file's
``[size, mtime, inode, device]``. The worker (:func:`local_copy`) downloads exactly the objects the
scan recorded into the task's scratch folder, refuses one whose identity changed (``source_changed``,
as a local file edited after the scan), and the ingest stage then reads that folder as any local source:
contained resolution, checked reads, texture budgets. Every range of a download is pinned to the
ETag it opened (s3fs ``If-Match``): an object replaced while it is read fails the read.

A scan given a :class:`~stages.sources.bucket_cache.ScanCache` (the domain folder's
``source_scan.parquet``) takes an item from it when every object the last scan of that item looked at
is unchanged in the new listing, and downloads nothing for it: a rerun over an unchanged prefix only
lists. A changed object (ETag, size, version) is downloaded and hashed again.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from manifests import remote
from stages.base import StageFailure
from stages.sources.bucket_cache import MESH, SCENE, ScanCache, listing_state
from stages.sources.census import Census
from stages.sources.checked import changed, stat_path
from stages.sources.folder import NAME_MAX, PATH_TOO_LONG, UNSAFE_KEY, _file_item, collect, scan_folder
from stages.sources.items import MESH_SUFFIXES, SourceError, SourceItem, escape_path, inside
from stages.sources.scenes import CAMERAS_FILE, PHOTO_SUFFIXES, PROMPT_FILE, photo_item
from stages.sources.sidecars import Refs

#: Bytes copied at a time from an object to its local file.
COPY_CHUNK = 1 << 20


def source_root(source: str) -> remote.ObjectPath:
    """The prefix a ``s3://`` / ``gs://`` source names, its file system checked (the install line if missing).

    Raises
    ------
    SourceError
      Not a usable URL, or the store's package is missing.
    """
    try:
        root = remote.ObjectPath(source)
        remote.filesystem(root.protocol, "source", "--source")
    except remote.StorageError as exc:
        raise SourceError(str(exc)) from None
    return root


def object_identity(info: dict) -> list:
    """What says an object is unchanged: ``[size, ETag, version id]`` (GCS: its md5 and generation)."""
    etag = info.get("ETag") or info.get("etag") or info.get("md5Hash") or ""
    version = info.get("VersionId") or info.get("generation") or ""
    return [int(info.get("size") or 0), str(etag), str(version)]


def download(fs, key: str, dest: Path) -> list:
    """Copy the object ``key`` to the local file ``dest`` in :data:`COPY_CHUNK` pieces; its identity.

    Raises
    ------
    FileNotFoundError
      No such object.
    OSError
      The object changed while it was read (s3fs's ``FileExpired``), or a short read.
    """
    dest.parent.mkdir(parents=True, exist_ok=True)
    with fs.open(key, "rb", block_size=remote.READ_BLOCK, cache_type="readahead") as src:
        ident = object_identity(src.details)
        with open(dest, "wb") as out:  # not an artifact: the source's bytes, in a scratch folder
            shutil.copyfileobj(src, out, COPY_CHUNK)
    if dest.stat().st_size != ident[0]:
        raise OSError(f"{key}: read {dest.stat().st_size} bytes of {ident[0]}")
    return ident


def listing(root: remote.ObjectPath) -> dict:
    """Every object under ``root``: relative key -> its listing entry."""
    try:
        found = root.fs.find(root.path, detail=True)
    except FileNotFoundError:
        found = {}
    except Exception as exc:  # noqa: BLE001 - botocore's ClientError, PermissionError...: say it, do not trace
        raise SourceError(f"source {root} cannot be listed: {type(exc).__name__}: {exc}") from None
    base = root.path + "/"
    return {k[len(base) :]: v for k, v in found.items() if k.startswith(base) and v.get("type") != "directory"}


def unsafe_key(rel: str) -> tuple[str, str] | None:
    """Why the relative key ``rel`` cannot be a local file name, as ``(reason, message)``, or None."""
    parts = rel.split("/")
    if any(p in ("", ".", "..") for p in parts):
        return UNSAFE_KEY, "an object key with an empty, '.' or '..' part, which no folder can hold; rename it"
    if any(len(p.encode("utf-8", "surrogateescape")) > NAME_MAX for p in parts):
        return PATH_TOO_LONG, f"a key part longer than {NAME_MAX} bytes, which no file system holds; rename it"
    return None


def _scenes(names: set[str]) -> list[str]:
    """``"folder/"`` prefixes of the listing that are photo scenes, by the rule of
    :mod:`stages.sources.scenes` (``images/`` with a photo, beside ``masks/``, cameras, a prompt or a mesh)."""
    children: dict[str, set[str]] = {}
    for rel in names:
        head, _, name = rel.rpartition("/")
        children.setdefault(head, set()).add(name)
        while head:  # every folder above, as a child of its parent
            head, _, name = head.rpartition("/")
            children.setdefault(head, set()).add(name + "/")
    out = []
    for folder, kids in sorted(children.items()):
        if "images/" not in kids:
            continue
        images = children.get(f"{folder}/images" if folder else "images", set())
        if not any(os.path.splitext(n)[1].lower() in PHOTO_SUFFIXES for n in images):
            continue
        if "masks/" in kids or {CAMERAS_FILE, PROMPT_FILE, *(f"mesh{s}" for s in MESH_SUFFIXES)} & kids:
            out.append(f"{folder}/" if folder else "")
    return out


def scan_source(
    source: str, follow_symlinks: bool = False, census: Census | None = None, exclude=(), cache: ScanCache | None = None
):
    """The items of a ``source`` setting that is not a generator: a folder, ``file://PATH`` (the folder)
    or a bucket prefix (:func:`scan_bucket`, with the scan ``cache`` when given)."""
    proto = remote.url_protocol(str(source))
    if proto is None:
        return scan_folder(Path(source), follow_symlinks, census, exclude)
    if proto == "file":
        return scan_folder(Path(str(source)[len("file://") :] or "/"), follow_symlinks, census, exclude)
    return scan_bucket(source, census, exclude, cache)


class BucketRefs(Refs):
    """:class:`~stages.sources.sidecars.Refs` over a scan's mirror folder of one asset: a name that lies
    inside the mirror (the prefix) is fetched from the bucket when the listing holds it, before the
    folder's own checks look at it. ``identities`` maps each fetched key (relative) to its identity;
    ``probes`` each name asked for to what the listing held there (the scan cache's validity), and
    ``cacheable`` is false once a download did not match its listing entry."""

    def __init__(self, mirror: str, fs, root: remote.ObjectPath, objects: dict, folders: set):
        super().__init__(mirror, False)
        self.fs, self.prefix, self.objects, self.folders = fs, root.path, objects, folders
        self.identities: dict[str, list] = {}
        self.probes: dict[str, list | str | None] = {}
        self.cacheable = True

    def fetch(self, rel: str) -> None:
        if rel in self.identities or unsafe_key(rel) is not None:
            return
        self.probes[rel] = listing_state(rel, self.objects, self.folders, object_identity)
        target = Path(self.root) / rel
        if rel in self.objects:
            try:
                self.identities[rel] = download(self.fs, f"{self.prefix}/{rel}", target)
            except OSError:  # gone or changed meanwhile, or a key that is also a folder: "not found"
                self.cacheable = False
                with contextlib.suppress(OSError):
                    target.unlink()
            else:  # replaced between the listing and the download: these bytes are not the listed object's
                self.cacheable &= self.identities[rel][:2] == self.probes[rel][:2]
        elif rel in self.folders:
            target.mkdir(parents=True, exist_ok=True)  # a prefix is a folder: "not a regular file"

    def prepare(self, lexical: str) -> None:
        if inside(lexical, self.root) and lexical != self.root:
            self.fetch(os.path.relpath(lexical, self.root))


def _item(fs, root: remote.ObjectPath, objects: dict, folders: set, rel: str, cache: ScanCache) -> SourceItem:
    """The item of the mesh object ``rel``: from ``cache`` when nothing its last scan looked at changed,
    else hashed from a mirror of it and what it names (then removed) and recorded in ``cache``."""
    hit = cache.lookup(MESH, rel, objects, folders, object_identity)
    if hit is not None:
        return hit
    mirror = os.path.realpath(tempfile.mkdtemp(prefix="volsurf-source-scan-"))
    try:
        refs = BucketRefs(mirror, fs, root, objects, folders)
        refs.fetch(rel)
        if rel not in refs.identities:
            raise OSError(f"{escape_path(rel)} could not be downloaded")
        item = _file_item(mirror, rel, refs)
        # what the worker checks each object against before it reads it (local_copy)
        item.spec["scanned"] = {r: refs.identities[r] for r in item.spec["scanned"]}
        if refs.cacheable:
            cache.record(MESH, rel, refs.probes, item)
        return item
    finally:
        shutil.rmtree(mirror, ignore_errors=True)


def _scene_item(fs, root: remote.ObjectPath, objects: dict, folders: set, scene: str, cache: ScanCache) -> SourceItem:
    """The item of the photo scene under the prefix ``scene`` (``"folder/"``): its own files (beside
    ``images/`` and in ``images/`` and ``masks/``) mirrored, then :func:`stages.sources.scenes.photo_item`
    on the mirror; the mesh's sidecars are fetched as any mesh's are. From ``cache`` when its own files
    are the same and nothing its last scan looked at changed."""
    folder = {scene.rstrip("/"), f"{scene}images", f"{scene}masks"}
    own = sorted(rel for rel in objects if rel.startswith(scene) and rel.rpartition("/")[0] in folder)
    hit = cache.lookup(SCENE, scene, objects, folders, object_identity, own)
    if hit is not None:
        return hit
    mirror = os.path.realpath(tempfile.mkdtemp(prefix="volsurf-source-scan-"))
    try:
        refs = BucketRefs(mirror, fs, root, objects, folders)
        for rel in own:
            refs.fetch(rel)
        local = os.path.join(mirror, scene) if scene else mirror
        item = photo_item(Path(mirror), Path(local.rstrip("/")), False, refs)
        if "scanned" in item.spec:
            item.spec["scanned"] = {r: refs.identities[r] for r in item.spec["scanned"]}
        item.spec["root"] = str(root)
        if refs.cacheable:
            cache.record(SCENE, scene, refs.probes, item, own)
        return item
    finally:
        shutil.rmtree(mirror, ignore_errors=True)


def scan_bucket(
    source: str, census: Census | None = None, exclude=(), cache: ScanCache | None = None
) -> list[SourceItem]:
    """Every object under the prefix ``source`` that is a row: one item per content, as
    :func:`stages.sources.folder.scan_folder` makes of a folder (``exclude``: output prefixes never listed
    as source). Symlinks do not exist on a bucket (``ingest.follow_symlinks`` changes nothing). Items
    whose objects are unchanged since the scan ``cache`` holds are taken from it (nothing downloaded);
    the others are recorded in it."""
    census = census if census is not None else Census()
    cache = cache if cache is not None else ScanCache(source)
    root = source_root(source)
    fs = root.fs
    objects = listing(root)
    if not objects:
        raise SourceError(f"source {root} holds no object (pass --source s3://bucket/prefix of meshes)")
    skip = sorted(  # the outermost first: the folder the walk of a local tree would meet first
        x.path[len(root.path) + 1 :]
        for x in exclude
        if isinstance(x, remote.ObjectPath) and x.protocol == root.protocol and x.path.startswith(root.path + "/")
    )
    found, names, counted = [], set(), set()
    for rel in sorted(objects, key=lambda r: r.split("/")):
        out = next((s for s in skip if rel.startswith(s + "/")), None)
        if out is not None:
            if out not in counted:
                counted.add(out)
                census.add("skipped:output_folder", out)
            continue
        refusal = unsafe_key(rel)
        found.append((rel, refusal))
        if refusal is None:
            names.add(rel)
    usable = {rel: objects[rel] for rel in names}
    folders = {rel[:i] for rel in names for i, ch in enumerate(rel) if ch == "/"}  # every prefix that is a folder
    items: dict[str, SourceItem] = {}
    scenes = _scenes(names)
    for scene in scenes:
        item = _scene_item(fs, root, usable, folders, scene, cache)
        items.setdefault(item.asset_id, item)
    return collect(found, census, lambda rel: _item(fs, root, usable, folders, rel, cache), str(root), items, scenes)


def local_copy(spec: dict, columns: dict | None = None) -> tuple[Path, dict]:
    """The root an item's files are read from, and its spec as the ingest stage reads it.

    A folder's item is returned as it is. A bucket's item (its ``root`` a URL, with ``scanned``
    identities) has exactly its scanned objects downloaded into this task's scratch folder, each checked
    against the scan's identity; the spec returned names that folder and the local identities of the
    copies, so everything after this is the local path.

    Raises
    ------
    StageFailure
      ``source_changed``: an object is gone, was replaced (another ETag, size or version) or changed
      while it was downloaded.
    """
    root = str(spec.get("root") or "")
    if not remote.is_url(root) or not spec.get("scanned"):
        return Path(root), spec
    try:
        return _download_item(spec, root)
    except StageFailure as exc:
        exc.columns = {**(columns or {}), **exc.columns}
        raise


def _download_item(spec: dict, root: str) -> tuple[Path, dict]:
    from manifests.store import scratch

    src = source_root(root)
    dest = os.path.realpath(tempfile.mkdtemp(prefix="source-", dir=scratch()))
    local = {}
    for rel, want in spec["scanned"].items():
        target = os.path.normpath(os.path.join(dest, rel))
        if unsafe_key(rel) is not None or not inside(target, dest):
            raise changed(rel, "is not a name the scan could have recorded")
        try:
            ident = download(src.fs, f"{src.path}/{rel}", Path(target))
        except FileNotFoundError as exc:
            raise changed(rel, "is no longer on the bucket") from exc
        except OSError as exc:
            raise changed(rel, f"was edited while being read ({type(exc).__name__})") from exc
        if ident != list(want):
            raise changed(rel, "was replaced or edited")
        local[rel] = stat_path(target)
    return Path(dest), {**spec, "root": dest, "scanned": local}
