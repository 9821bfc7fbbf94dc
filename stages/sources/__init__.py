"""Where assets come from: a folder of mesh files or a named generator.

Each source yields :class:`SourceItem` objects whose ``asset_id`` is known
before any mesh is parsed, so the runner can tell what is already done:

* a file's id is the SHA-256 of its bytes, the format it is parsed as (its
  suffix) and its sidecar files' names and bytes (MTL and textures of an OBJ,
  buffers and images of a GLTF), so identical files of one format become one
  asset wherever they sit, and the same bytes under two suffixes are two;
* a generated asset's id hashes the generator, its version, its
  parameters and the domain seed.

A source folder is hostile until resolved. Enumeration here only lists
files and finds the names they refer to by a flat, line- or token-level scan
(no JSON or MTL parser, no recursion); whatever interprets a file's structure
runs in the ingest stage, inside the per-asset isolation. Every referenced
name (``mtllib``, ``map_Kd``, a glTF ``uri``) and every symlink is resolved
with ``realpath`` and must lie inside the source root; a reference that does
not is dropped and recorded in the item's ``warnings``, never read. A mesh
file that is a symlink leading out of the root becomes a rejected row
(``outside_source``) unless ``ingest.follow_symlinks`` is set. A failure while
listing one file becomes that file's failed row, never a stopped run.

Enumeration opens files only through :func:`stages.sources.checked.open_regular` (non-blocking,
regular files only) and reads them in bounded pieces; the worker re-checks each file against what the
scan recorded before it reads it (``source_changed`` otherwise).

The package, by job: ``items`` (the item, ids, lossless names; the leaf), ``checked`` (opening a source
file safely, the scan's record of it, the worker's checked reads), ``sidecars`` (what a file refers
to, resolved inside the root), ``folder`` (the walk), ``scenes`` (photo scenes), ``contained`` (loading in
the worker with only the allowed sidecars).
"""

from stages.sources.contained import (
    PLACEHOLDER_TEXTURE_SIZE,
    ContainedResolver,
    check_gltf,
    load_contained,
    texture_image,
)
from stages.sources.folder import scan_folder
from stages.sources.items import (
    ID_HEX,
    MESH_SUFFIXES,
    OUTSIDE_SOURCE,
    SourceError,
    SourceItem,
    escape_path,
    generator_items,
    inside,
    unescape_path,
)
from stages.sources.scenes import CAMERAS_FILE, PHOTO_SUFFIXES, PROMPT_FILE, photo_item, photo_scenes
from stages.sources.sidecars import SCAN_LINE_MAX, file_asset_id, sidecars

__all__ = [
    "CAMERAS_FILE",
    "ID_HEX",
    "MESH_SUFFIXES",
    "OUTSIDE_SOURCE",
    "PHOTO_SUFFIXES",
    "PLACEHOLDER_TEXTURE_SIZE",
    "PROMPT_FILE",
    "SCAN_LINE_MAX",
    "ContainedResolver",
    "SourceError",
    "SourceItem",
    "check_gltf",
    "escape_path",
    "file_asset_id",
    "generator_items",
    "inside",
    "load_contained",
    "photo_item",
    "photo_scenes",
    "scan_folder",
    "sidecars",
    "texture_image",
    "unescape_path",
]
