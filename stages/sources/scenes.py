"""Photo scenes: a folder of real photos (``images/`` beside masks, cameras, a prompt or a mesh) is one asset."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from stages import artifacts as art
from stages.sources.checked import hash_path
from stages.sources.items import ID_HEX, MESH_SUFFIXES, SourceItem, escape_path, failed_item, inside
from stages.sources.sidecars import Refs, sidecars

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg")
CAMERAS_FILE = art.CAMERAS_FILE
PROMPT_FILE = art.PROMPT_FILE


def _is_photo_scene(folder: Path) -> bool:
    """``images/`` with photos beside ``masks/``, ``cameras.json``, ``prompt.txt`` or ``mesh.<ext>``
    (a bare ``images/`` folder is a texture folder, not a scene)."""
    images = folder / "images"
    if not images.is_dir() or not any(p.suffix.lower() in PHOTO_SUFFIXES for p in images.iterdir()):
        return False
    if (folder / "masks").is_dir() or (folder / CAMERAS_FILE).is_file() or (folder / PROMPT_FILE).is_file():
        return True
    return any(p.is_file() and p.stem == "mesh" and p.suffix.lower() in MESH_SUFFIXES for p in folder.iterdir())


def photo_scenes(root: Path, exclude=()) -> list[Path]:
    """Folders holding real photos (see :func:`_is_photo_scene`); symlinked ``images/`` are not followed,
    nor folders in ``exclude`` (resolved paths).

    An explicit stack, not ``os.walk`` (which recurses once per level before Python 3.12: a tree
    1,100 folders deep raised RecursionError in the main process).
    """
    out = []
    skip = {os.fspath(x) for x in exclude}
    stack = [os.fspath(root)]
    while stack:
        folder = stack.pop()
        try:
            with os.scandir(folder) as it:
                subdirs = [e.name for e in it if e.is_dir(follow_symlinks=False)]
        except OSError:
            continue  # unreadable or too long a path: the mesh walk gives it its row
        d = Path(folder)
        if "images" in subdirs and _is_photo_scene(d):
            out.append(d)
        stack.extend(p for p in (os.path.join(folder, n) for n in subdirs) if p not in skip)
    return sorted(out)


def _scene_files(folder: Path, root: str, follow: bool) -> list[Path]:
    """Regular photo files of a scene subfolder that resolve inside the root."""
    out = []
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() in PHOTO_SUFFIXES and p.is_file() and (follow or inside(os.path.realpath(p), root)):
            out.append(p)
    return out


def photo_item(root: Path, scene: Path, follow_symlinks: bool = False, refs: Refs | None = None) -> SourceItem:
    """One asset of real multi-view photos (the food domain).

    A scene folder holds ``images/*``, optionally ``masks/*`` (same file
    stems; mask nonzero = object; images without one are segmented by the
    ``segment`` stage), optionally ``cameras.json`` (per image file name:
    ``K`` 9 floats and ``c2w`` 16 floats, OpenCV, the mesh's units; without
    it the ``sfm`` stage recovers the cameras), optionally ``prompt.txt``
    (the object's class, the segmenter's text prompt) and the ground truth as
    ``mesh.<obj|ply|stl|off|glb|gltf>``. Files that resolve outside the source
    root are left out. ``refs`` resolves the mesh's sidecars (default: in the folder ``root``).
    """
    real_root = os.path.realpath(root)
    refs = refs if refs is not None else Refs(real_root, follow_symlinks)
    rel = scene.relative_to(root).as_posix()
    try:
        images = _scene_files(scene / "images", real_root, follow_symlinks)
        mask_dir = scene / "masks"
        masks = (
            {p.stem: p for p in _scene_files(mask_dir, real_root, follow_symlinks)}
            if mask_dir.is_dir() and not mask_dir.is_symlink()
            else {}
        )
        pairs = [(i, masks.get(i.stem)) for i in images]
        meshes = sorted(
            p
            for p in scene.iterdir()
            if p.stem == "mesh"
            and p.suffix.lower() in MESH_SUFFIXES
            and p.is_file()
            and (follow_symlinks or inside(os.path.realpath(p), real_root))
        )
        main = meshes[0] if meshes else scene / "mesh.obj"
        files = [x for pair in pairs for x in pair if x is not None]
        for extra in (scene / CAMERAS_FILE, scene / PROMPT_FILE):
            if extra.is_file() and (follow_symlinks or inside(os.path.realpath(extra), real_root)):
                files.append(extra)
        if meshes:
            files += sidecars(main, refs)
        h = hashlib.sha256()
        scanned: dict = {}
        for f in ([main] if meshes else []) + files:
            h.update(os.fsencode(os.path.relpath(f, scene)) + b"\0")
            scanned[os.path.relpath(f, root)] = hash_path(h, f)
        size = sum(scanned[os.path.relpath(f, root)][0] for f in files)
    except Exception as exc:  # noqa: BLE001 - one scene's problem is that scene's row
        item = failed_item(rel, {"error": f"{type(exc).__name__}: {exc}"}, "photos")
        item.spec["root"] = real_root
        item.columns["duplicate_paths"] = []
        return item
    return SourceItem(
        asset_id=h.hexdigest()[:ID_HEX],
        spec={
            "kind": "photos",
            "root": real_root,
            "path": main.relative_to(root).as_posix(),
            "has_mesh": bool(meshes),
            "sidecars": [f.relative_to(root).as_posix() for f in files],
            "photos": [
                [i.relative_to(scene).as_posix(), m.relative_to(scene).as_posix() if m else None] for i, m in pairs
            ],
            "warnings": list(refs.warnings),
            "scanned": scanned,
        },
        columns={"source_path": escape_path(rel), "format": "photos", "file_bytes": size, "duplicate_paths": []},
    )


# ------------------------------------------------------------ parsing (in the worker)
