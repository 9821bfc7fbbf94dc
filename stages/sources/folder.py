"""The folder walk: every mesh file under a source root becomes one item per content (photo scenes apart)."""

from __future__ import annotations

import errno
import os
from pathlib import Path

from stages.sources.items import MESH_SUFFIXES, SourceError, SourceItem, escape_path, failed_item, inside
from stages.sources.scenes import photo_item, photo_scenes
from stages.sources.sidecars import Refs, file_asset_id, sidecars

#: Longest absolute path (bytes) the walk opens; Linux's PATH_MAX is 4096 with the final NUL.
PATH_MAX = 4095
#: Reason code of a mesh file or folder whose path is too long to open.
PATH_TOO_LONG = "path_too_long"


def _too_long(rel: str) -> tuple[str, str]:
    return (
        PATH_TOO_LONG,
        f"a path longer than {PATH_MAX} bytes, which cannot be opened; move it closer to the source root",
    )


def _walk(root: str, follow_symlinks: bool, exclude=()):
    """(relative path, refusal or None) of every mesh file below ``root``, sorted.

    A refusal is ``(reason, message)``. Never descends into a directory symlink unless
    ``follow_symlinks`` (then each real directory once, so a link loop ends), nor into a folder in
    ``exclude`` (resolved paths: the output folder when it lies in the source). A folder or mesh whose
    path is too long to open gets a refusal, not silence. Iterative: the depth of the tree is the
    input's, not the interpreter stack's.
    """
    seen = {root, *exclude}
    stack = [("", root)]  # (relative path, real path): a real folder's real child is its path, no realpath
    found = []
    while stack:
        rel_dir, real_dir = stack.pop()
        folder = os.path.join(root, rel_dir) if rel_dir else root
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as exc:
            if exc.errno == errno.ENAMETOOLONG or len(os.fsencode(folder)) > PATH_MAX:
                found.append((rel_dir, _too_long(rel_dir)))
            continue
        for e in entries:
            rel = f"{rel_dir}/{e.name}" if rel_dir else e.name
            try:
                link = e.is_symlink()
                descend = e.is_dir(follow_symlinks=False) or (link and follow_symlinks and os.path.isdir(e.path))
            except OSError:
                continue
            if descend:
                # realpath costs a path walk per component: cubic in depth on a 1,100-deep tree
                real = os.path.realpath(e.path) if link else os.path.join(real_dir, e.name)
                if real not in seen:
                    seen.add(real)
                    stack.append((rel, real))
                continue
            if os.path.splitext(e.name)[1].lower() not in MESH_SUFFIXES:
                continue
            if len(os.fsencode(e.path)) > PATH_MAX:
                found.append((rel, _too_long(rel)))
                continue
            refusal = None
            if link:
                real = os.path.realpath(e.path)
                if not inside(real, root) and not follow_symlinks:
                    refusal = (
                        "outside_source",
                        "a symlink leading outside the source root (set ingest.follow_symlinks = true to read it)",
                    )
                elif not os.path.isfile(real):
                    continue
            elif not e.is_file(follow_symlinks=False):
                continue
            found.append((rel, refusal))
    return sorted(found, key=lambda f: f[0].split("/"))  # path order: folder by folder



def _file_item(root: str, rel: str, refs: Refs) -> SourceItem:
    path = Path(root) / rel
    extra = sidecars(path, refs)
    scanned: dict = {}
    asset_id = file_asset_id(path, extra, scanned)
    size = sum(ident[0] for ident in scanned.values())
    return SourceItem(
        asset_id=asset_id,
        spec={
            "kind": "file",
            "path": rel,
            "sidecars": [os.path.relpath(p, root) for p in extra],
            "warnings": list(refs.warnings),
            # what the worker checks each file against before it reads it (stages.sources.checked)
            "scanned": {os.path.relpath(p, root): ident for p, ident in scanned.items()},
        },
        columns={"source_path": escape_path(rel), "format": path.suffix.lower().lstrip("."), "file_bytes": size},
    )


def scan_folder(root: Path, follow_symlinks: bool = False, exclude=()) -> list[SourceItem]:
    """Every mesh file under ``root`` (recursive), one item per content.

    Folders in ``exclude`` (the dataset being written, when ``--out`` lies inside ``--source``) are
    never looked into.

    Files are visited in sorted path order; a file whose content id was
    already seen is listed in the first item's ``duplicates``. One file that
    cannot be listed (unreadable bytes, a name that is not UTF-8, a symlink
    out of the root) still gets its item, which the ingest stage turns into
    a failed or rejected row with the reason.
    """
    root = Path(root).expanduser()
    if not root.is_dir():
        raise SourceError(
            f"source folder not found: {escape_path(str(root))} (pass --source PATH to a folder of meshes)"
        )
    real_root = os.path.realpath(root)
    skip = {os.path.realpath(x) for x in exclude}
    skip = {x for x in skip if x != real_root and not inside(real_root, x)}  # never the whole source
    items: dict[str, SourceItem] = {}
    scenes = photo_scenes(Path(real_root), skip)
    for scene in scenes:
        item = photo_item(Path(real_root), scene, follow_symlinks)
        items.setdefault(item.asset_id, item)
    scene_rels = [s.relative_to(real_root).as_posix() + "/" for s in scenes]
    for rel, refusal in _walk(real_root, follow_symlinks, skip):
        if any(rel.startswith(s) for s in scene_rels):
            continue
        fmt = os.path.splitext(rel)[1].lower().lstrip(".")
        if refusal is not None:
            item = failed_item(rel, {"refused": refusal[1], "refused_reason": refusal[0]}, fmt)
        else:
            try:
                item = _file_item(real_root, rel, Refs(real_root, follow_symlinks))
            except Exception as exc:  # noqa: BLE001 - one file's problem is that file's row
                item = failed_item(rel, {"error": f"{type(exc).__name__}: {exc}"}, fmt)
        if item.asset_id in items:
            items[item.asset_id].duplicates.append(escape_path(rel))
            continue
        item.spec["root"] = real_root
        items[item.asset_id] = item
    for item in items.values():
        item.columns["duplicate_paths"] = list(item.duplicates)
    return list(items.values())

