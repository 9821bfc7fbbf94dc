"""The folder walk: every mesh file under a source root becomes one item per content (photo scenes apart)."""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from stages import convert
from stages.base import canonical_hash
from stages.convert.refs import image_refs
from stages.sources.census import Census, ignored_rule
from stages.sources.items import ID_HEX, MESH_SUFFIXES, SourceError, SourceItem, escape_path, failed_item, inside
from stages.sources.scenes import photo_item, photo_scenes
from stages.sources.sidecars import Refs, file_asset_id, sidecars

#: Deepest folder level the walk enters (deeper folders are counted ``skipped:too_deep``). Every level adds at
#: least two bytes to a path, so no openable path (``PATH_MAX``) goes deeper: the bound stops a pathological
#: tree, never a real one (a 1,100-deep tree is scanned, iteratively).
MAX_DEPTH = 2048
#: Longest absolute path (bytes) the walk opens; Linux's PATH_MAX is 4096 with the final NUL.
PATH_MAX = 4095
#: Reason code of a mesh file or folder whose path is too long to open.
PATH_TOO_LONG = "path_too_long"
#: Longest name of one path part (bytes) a local file system holds.
NAME_MAX = 255
#: Reason code of an object whose key has an empty, ``.`` or ``..`` part (a bucket holds such keys; no
#: folder can, and a download by that name would land outside its folder).
UNSAFE_KEY = "unsafe_key"


def _too_long(rel: str) -> tuple[str, str]:
    return (
        PATH_TOO_LONG,
        f"a path longer than {PATH_MAX} bytes, which cannot be opened; move it closer to the source root",
    )


def _special(mode: int) -> str | None:
    """Census reason of an entry that is not a regular file or folder."""
    if stat.S_ISFIFO(mode):
        return "fifo"
    if stat.S_ISSOCK(mode):
        return "socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device"
    return None if stat.S_ISREG(mode) or stat.S_ISDIR(mode) else "not_a_file"


def _walk(root: str, follow_symlinks: bool, census: Census | None = None, exclude=()):
    """(relative path, refusal or None) of every regular file below ``root``, sorted.

    A refusal is ``(reason, message)``. Never descends into a directory symlink unless
    ``follow_symlinks`` (then each real directory once, so a link loop ends), nor into a folder in
    ``exclude`` (resolved paths: the output folder when it lies in the source). A file or folder whose
    path is too long to open gets a refusal (a row), not silence. Every other entry that is not returned
    is counted in ``census`` with its reason (``skipped:*``). Iterative: the depth of the tree is the
    input's, not the interpreter stack's.
    """
    census = census if census is not None else Census()
    seen = {root, *exclude}
    stack = [("", root, 0)]  # (relative path, real path, depth): a real folder's real child is its path
    found = []
    while stack:
        rel_dir, real_dir, depth = stack.pop()
        folder = os.path.join(root, rel_dir) if rel_dir else root
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as exc:
            if exc.errno == errno.ENAMETOOLONG or len(os.fsencode(folder)) > PATH_MAX:
                found.append((rel_dir, _too_long(rel_dir)))
            else:
                census.add("skipped:unreadable_folder", rel_dir or ".")
            continue
        for e in entries:
            rel = f"{rel_dir}/{e.name}" if rel_dir else e.name
            try:
                link = e.is_symlink()
                lmode = e.stat(follow_symlinks=False).st_mode
                descend = stat.S_ISDIR(lmode) or (link and follow_symlinks and os.path.isdir(e.path))
            except OSError as exc:
                if exc.errno == errno.ENAMETOOLONG or len(os.fsencode(e.path)) > PATH_MAX:
                    found.append((rel, _too_long(rel)))
                else:
                    census.add("skipped:unreadable_folder", rel)
                continue
            if link and not descend and os.path.isdir(e.path):
                census.add("skipped:folder_symlink", rel)  # not followed (ingest.follow_symlinks)
                continue
            if descend:
                # realpath costs a path walk per component: cubic in depth on a 1,100-deep tree
                real = os.path.realpath(e.path) if link else os.path.join(real_dir, e.name)
                if real in seen:
                    census.add("skipped:output_folder" if real in exclude else "skipped:symlink_loop", rel)
                elif depth + 1 > MAX_DEPTH:
                    census.add("skipped:too_deep", rel)
                else:
                    seen.add(real)
                    stack.append((rel, real, depth + 1))
                continue
            if not link and _special(lmode):
                census.add(f"skipped:{_special(lmode)}", rel)
                continue
            if len(os.fsencode(e.path)) > PATH_MAX:
                found.append((rel, _too_long(rel)))
                continue
            refusal = None
            if link:
                try:
                    mode = os.stat(e.path).st_mode
                except OSError as exc:
                    census.add("skipped:symlink_loop" if exc.errno == errno.ELOOP else "skipped:broken_symlink", rel)
                    continue
                if _special(mode):
                    census.add(f"skipped:{_special(mode)}", rel)
                    continue
                real = os.path.realpath(e.path)
                if not inside(real, root) and not follow_symlinks:
                    refusal = (
                        "outside_source",
                        "a symlink leading outside the source root (set ingest.follow_symlinks = true to read it)",
                    )
            found.append((rel, refusal))
    return sorted(found, key=lambda f: f[0].split("/"))  # path order: folder by folder


def _file_item(root: str, rel: str, refs: Refs) -> SourceItem:
    path = Path(root) / rel
    suffix = path.suffix.lower()
    conv = convert.converter_for(suffix) if suffix in convert.CONVERTED_SUFFIXES else None
    extra = sidecars(path, refs) if conv is None else image_refs(path, refs)
    scanned: dict = {}
    asset_id = file_asset_id(path, extra, scanned)
    size = sum(ident[0] for ident in scanned.values())
    spec = {
        "kind": "file",
        "path": rel,
        "sidecars": [os.path.relpath(p, root) for p in extra],
        "warnings": list(refs.warnings),
        # what the worker checks each file against before it reads it (stages.sources.checked)
        "scanned": {os.path.relpath(p, root): ident for p, ident in scanned.items()},
    }
    if conv is not None:  # the converter is part of what the asset is: a new one makes a new asset
        spec["convert"] = {"converter": conv[0].name, "version": conv[1]}
        asset_id = canonical_hash({"file": asset_id, "convert": spec["convert"]})[:ID_HEX]
    return SourceItem(
        asset_id=asset_id,
        spec=spec,
        columns={"source_path": escape_path(rel), "format": suffix.lstrip("."), "file_bytes": size},
    )


def _unsupported_item(rel: str, suffix: str) -> SourceItem:
    """A file whose format nothing here reads: its row says so (``unsupported_format``) without reading it."""
    item = failed_item(rel, {"unsupported": convert.unsupported_message(suffix)}, suffix.lstrip("."))
    item.asset_id = canonical_hash({"unsupported": escape_path(rel)})[:ID_HEX]
    return item


def scan_folder(
    root: Path, follow_symlinks: bool = False, census: Census | None = None, exclude=()
) -> list[SourceItem]:
    """Every file under ``root`` (recursive) that is a row: one item per content.

    Files are visited in sorted path order; a file whose content id was
    already seen is listed in the first item's ``duplicates``. One file that
    cannot be listed (unreadable bytes, a name that is not UTF-8, a symlink
    out of the root) still gets its item, which the ingest stage turns into
    a failed or rejected row with the reason. A file in a format nothing here
    reads gets an ``unsupported_format`` item, unless no mesh uses it and it is
    ignored by design (:func:`stages.sources.census.ignored_rule`). Every entry
    lands in ``census`` (see :mod:`stages.sources.census`). Folders in ``exclude`` (the dataset being
    written, when ``--out`` lies inside ``--source``) are never looked into.
    """
    census = census if census is not None else Census()
    root = Path(root).expanduser()
    if not root.is_dir():
        raise SourceError(
            f"source folder not found: {escape_path(str(root))} (pass --source PATH to a folder of meshes)"
        )
    real_root = os.path.realpath(root)
    skip = {os.path.realpath(x) for x in exclude if isinstance(x, (str, os.PathLike))}  # not a bucket's
    skip = {x for x in skip if x != real_root and not inside(real_root, x)}  # never the whole source
    items: dict[str, SourceItem] = {}
    scenes = photo_scenes(Path(real_root), skip)
    for scene in scenes:
        item = photo_item(Path(real_root), scene, follow_symlinks)
        items.setdefault(item.asset_id, item)
    scene_rels = [s.relative_to(real_root).as_posix() + "/" for s in scenes]
    found = _walk(real_root, follow_symlinks, census, skip)
    return collect(
        found,
        census,
        lambda rel: _file_item(real_root, rel, Refs(real_root, follow_symlinks)),
        real_root,
        items,
        scene_rels,
        lambda rel: os.path.realpath(os.path.join(real_root, rel)),
    )


def collect(found, census: Census, make, root: str, items=None, scene_rels=(), same=None) -> list[SourceItem]:
    """The items of the sorted ``(relative path, refusal or None)`` entries of a source (a folder's walk,
    a bucket's listing), every entry counted in ``census``.

    ``make(rel)`` builds the item of a mesh or converted file; ``root`` is what each item's spec records
    as its root; entries under ``scene_rels`` (``"folder/"`` prefixes) are part of a photo scene's item;
    ``same(rel)`` names a file the way sidecar names are compared (a folder: its real path).
    """
    items = {} if items is None else items
    same = same or (lambda rel: rel)
    rest = []
    for rel, refusal in found:
        if any(rel.startswith(s) for s in scene_rels):
            census.add("photo_scene", rel)
            continue
        suffix = os.path.splitext(rel)[1].lower()
        fmt = suffix.lstrip(".")
        always = refusal is not None and refusal[0] in (PATH_TOO_LONG, UNSAFE_KEY)  # a row whatever the file is
        if not always and suffix not in MESH_SUFFIXES and suffix not in convert.CONVERTED_SUFFIXES:
            rest.append((rel, refusal))
            continue
        category = "read" if suffix in MESH_SUFFIXES else "converted"
        if refusal is not None:
            item = failed_item(rel, {"refused": refusal[1], "refused_reason": refusal[0]}, fmt)
            category = "refused"
        elif category == "converted" and convert.converter_for(suffix) is None:
            item, category = _unsupported_item(rel, suffix), "unsupported"
        else:
            try:
                item = make(rel)
            except Exception as exc:  # noqa: BLE001 - one file's problem is that file's row
                item, category = failed_item(rel, {"error": f"{type(exc).__name__}: {exc}"}, fmt), "refused"
        if item.asset_id in items:
            items[item.asset_id].duplicates.append(escape_path(rel))
            census.add("duplicate", rel)
            continue
        census.add(category, rel)
        item.spec["root"] = root
        items[item.asset_id] = item
    used = {same(p) for it in items.values() for p in it.spec.get("sidecars") or ()}
    for rel, _refusal in rest:
        if same(rel) in used:
            census.add("sidecar", rel)
            continue
        rule = ignored_rule(os.path.basename(rel))
        if rule is not None:
            census.add(f"ignored:{rule}", rel)
            continue
        item = _unsupported_item(rel, os.path.splitext(rel)[1].lower())
        census.add("unsupported", rel)
        item.spec["root"] = root
        items.setdefault(item.asset_id, item)
    for item in items.values():
        item.columns["duplicate_paths"] = list(item.duplicates)
    return list(items.values())
