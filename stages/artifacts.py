"""Artifact I/O: the one place artifact files are encoded, written and read.

Every stage writes its artifacts with these functions (through
:func:`writer`, which defers a write until the executor hands over the
path), and export and the tests read them back with the matching readers.
Every write is atomic and durable: a temporary file in the same folder,
flushed and fsynced, renamed into place, the folder entry fsynced. Inside
:func:`batch_sync` (the executor wraps a task's writers in it) the fsyncs
are made in one pass when the block ends, which lets the kernel write the
files back together: measured here, 40 views' images, masks and depth take
0.1-0.3 s to make durable that way against 0.9-1.6 s one file at a time.
Inside :func:`packing` (``artifacts.layout = packed``) the same writes become
the members of one pack per asset and stage (:mod:`manifests.store`), and
every reader here reads a path in either layout: a file, or its pack's member.

Formats:

* images: RGB PNG, (H, W, 3) uint8 — :func:`write_image` / :func:`read_image`
* masks: 1-bit PNG (half the bytes of an 8-bit one), 1 = object —
  :func:`write_mask` / :func:`read_mask` (bool; 8-bit masks read too)
* depth: 16-bit PNG (:data:`DEPTH_SUFFIX`), 0 off the object, else
  ``depth = offset + (value - 1) * step`` in normalized units, ``offset`` and
  ``step`` in the PNG's ``volsurf-depth`` text chunk and in the views row;
  ``step`` is :data:`DEPTH_STEP` (error at most half of it) —
  :func:`encode_depth` / :func:`write_depth` / :func:`read_depth` ((H, W)
  float32; ``.npy`` depth of older datasets reads too)
* arrays: ``.npy`` — :func:`write_npy` / :func:`read_npy`; ``.npz`` —
  :func:`write_npz` / :func:`read_npz`
* meshes: ``.npz`` with ``vertices`` (V, 3) float64, ``faces`` (F, 3) int64 and
  optional ``colors`` — :func:`write_mesh` / :func:`read_mesh`
* JSON — :func:`write_json` / :func:`read_json`
* a source file kept as is — :func:`write_link` (a reflink or a copy, never a link)
"""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import threading
import zlib
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from manifests import store
from manifests.atomic import replace_with
from manifests.io import atomic_write_bytes, fsync_dir, tmp_name
from manifests.remote import as_path, is_remote

# ---------------------------------------------------------------- names
# Every artifact and scene file name a stage writes or another reads, defined once here, so a stage never
# imports another stage for a constant.
#: ingest: the parsed mesh (+z up, source units).
MESH_ARTIFACT = "mesh.npz"
#: ingest: the folder holding the asset's kept copy of its source file(s) (and a photo scene's files).
SOURCE_DIR = "source"
#: ingest: SHA-256 of each file of ``source/`` as ingest wrote it (JSON, name -> hex); render checks it.
#: (Sorts after ``source/...``: artifacts are written in name order, the digests of what came before.)
SOURCE_DIGESTS = "source_sha256.json"
#: ingest: each kept file's name in the source -> its name in ``source/`` (render resolves references through it).
SOURCE_NAMES = "source_names.json"
#: watertight: the closed mesh the labels are measured on.
WATERTIGHT_ARTIFACT = "watertight.npz"
#: sfm: the recovered cameras; also the name of a photo scene's own cameras file.
CAMERAS_FILE = "cameras.json"
#: a photo scene's text prompt (the segmenter's class name).
PROMPT_FILE = "prompt.txt"
#: segment: the per-photo boxes and mask sources.
SEGMENTS_FILE = "segments.json"
#: reconstruct: the per-sample point clouds.
POINTS_ARTIFACT = "points.npy"
#: features: the per-view DINO features.
FEATURES_ARTIFACT = "features.npy"

#: File suffix of a depth map written by :func:`write_depth`.
DEPTH_SUFFIX = ".png"
#: Depth quantization step, normalized units (the object's diameter is 1): the
#: stored depth is within DEPTH_STEP / 2 = 2e-5 of the rendered one, a fifth of
#: the 1e-4 budget. Measured on 1024x768 coral views (zlib level 4-6): 16-bit PNG
#: 95 kB at this step, 109 kB at 2e-5, 121 kB at range / 65534 (7e-6), vs
#: 3.1 MB as float32 .npy; float16 in a compressed .npz is 44 kB but its error
#: at depth 3 is 1e-3, ten times the budget.
DEPTH_STEP = 4e-5
#: zlib level of depth PNGs (with the "up" row filter, 1024x768: level 3 4.4 ms, 67 kB; 1: 4.1 ms, 69 kB).
DEPTH_PNG_LEVEL = 3
#: PNG text chunk holding a depth map's offset and step.
DEPTH_CHUNK = "volsurf-depth"
_Q_MAX = 65535


_batch = threading.local()  # .paths: files written inside batch_sync, not yet fsynced; .pack: see packing()


@contextmanager
def batch_sync():
    """Defer the fsyncs of the writes made in this block (this thread) to its end, in one pass.

    When the block raises, nothing is synced (the files are about to be discarded)."""
    outer = getattr(_batch, "paths", None)
    _batch.paths = []
    try:
        yield
        _sync(_batch.paths)
    finally:
        _batch.paths = outer


def _sync(paths: list[Path]) -> None:
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    for folder in sorted({p.parent for p in paths}):
        fsync_dir(folder)


@contextmanager
def packing(pack_tmp: Path, base: Path):
    """Write this block's artifacts (this thread's, under the folder ``base``) as members of one pack at
    ``pack_tmp`` instead of files (:class:`manifests.store.PackWriter`; ``artifacts.layout = packed``).

    Yields the writer (its ``names``: the members so far). The pack is closed and fsynced when the block
    ends; when it raises, the pack is removed."""
    pw = store.PackWriter(pack_tmp)
    outer = getattr(_batch, "pack", None)
    _batch.pack = (pw, Path(base))
    try:
        yield pw
        pw.close()
    except BaseException:
        pw.abort()
        raise
    finally:
        _batch.pack = outer


def _member(path: Path) -> tuple[store.PackWriter, str] | None:
    """(pack writer, member name) when a pack is being written and ``path`` lies under its folder."""
    active = getattr(_batch, "pack", None)
    if active is None or is_remote(path):
        return None
    pw, base = active
    try:
        rel = Path(path).relative_to(base)
    except ValueError:
        return None
    return pw, rel.as_posix()


def _batched(path: Path) -> bool:
    paths = getattr(_batch, "paths", None)
    if paths is None:
        return False
    paths.append(Path(path))
    return True


# ------------------------------------------------------------------ writing
def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically and durably (temp file, fsync, rename, fsync of the folder);
    inside :func:`packing`, as the pack's member of that name."""
    path = as_path(path)
    member = _member(path)
    if member is not None:
        member[0].add(member[1], data)
        return
    if getattr(_batch, "paths", None) is None or is_remote(path):  # a bucket: one PUT, durable when it returns
        atomic_write_bytes(path, data)
        return
    replace_with(path, data, fsync=False)  # fsynced with the batch
    _batched(path)


def encoded(data: bytes) -> Callable[[Path], None]:
    """An artifact writer of bytes already encoded (a PNG made while rendering, say)."""
    return writer(write_bytes, data)


def writer(write: Callable, *args, **kwargs) -> Callable[[Path], None]:
    """An artifact writer for :class:`stages.base.StageResult`: ``write(path, *args, **kwargs)`` later."""

    def deferred(path: Path) -> None:
        write(path, *args, **kwargs)

    return deferred


#: PNG row filter of the views' RGB images (0, none) and depth maps (2, up), written by
#: :func:`png_bytes`: renders on a flat background compress as well unfiltered as with PIL's
#: adaptive filters, in less than half the time (1024x768: RGB 3.9 vs 9.1 ms, depth 4.4 vs 13.8 ms,
#: measured; depth maps 20% larger).
RGB_FILTER, DEPTH_FILTER = 0, 2


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bytes(
    rows: np.ndarray,
    width: int,
    bit_depth: int,
    color_type: int,
    level: int,
    row_filter: int = 0,
    text: dict | None = None,
) -> bytes:
    """A PNG from its packed scanlines ``rows`` ((H, row bytes) uint8, big-endian
    samples) with one filter for every row (0 none, 2 up) and zlib ``level``;
    ``text``: tEXt chunks (keyword -> Latin-1 text). Any PNG reader decodes it."""
    rows = np.ascontiguousarray(rows, np.uint8)
    if row_filter == 2 and len(rows) > 1:
        rows = np.concatenate([rows[:1], rows[1:] - rows[:-1]])  # uint8 wraps: PNG's "up", mod 256
    elif row_filter not in (0, 2):
        raise ValueError(f"row filter {row_filter}: 0 (none) or 2 (up)")
    data = np.concatenate([np.full((len(rows), 1), row_filter, np.uint8), rows], axis=1).tobytes()
    out = [
        b"\x89PNG\r\n\x1a\n",
        _chunk(b"IHDR", struct.pack(">IIBBBBB", width, len(rows), bit_depth, color_type, 0, 0, 0)),
    ]
    for key, value in (text or {}).items():
        out.append(_chunk(b"tEXt", key.encode("latin-1") + b"\0" + value.encode("latin-1")))
    out += [_chunk(b"IDAT", zlib.compress(data, level)), _chunk(b"IEND", b"")]
    return b"".join(out)


def encode_png(array: np.ndarray, level: int = 1) -> bytes:
    """PNG bytes of an (H, W, 3) or (H, W) uint8 array (a bool (H, W) array: 1-bit);
    ``level`` is zlib's 0-9 (1: fast)."""
    a = np.ascontiguousarray(array)
    if a.dtype == bool and a.ndim == 2:
        return png_bytes(np.packbits(a, axis=1), a.shape[1], 1, 0, level)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] != 3):
        raise ValueError(f"encode_png: need (H, W) or (H, W, 3) uint8, got {a.shape} {a.dtype}")
    return png_bytes(a.reshape(a.shape[0], -1), a.shape[1], 8, 2 if a.ndim == 3 else 0, level, RGB_FILTER)


def mask_array(mask: np.ndarray) -> np.ndarray:
    """A boolean mask as an 8-bit image (255 = object), for display."""
    return np.asarray(mask, bool).astype(np.uint8) * 255


def encode_mask(mask: np.ndarray, level: int = 1) -> bytes:
    """The stored mask: a 1-bit PNG (1 = object), half the bytes of an 8-bit one."""
    return encode_png(np.ascontiguousarray(np.asarray(mask, bool)), level)


def encode_depth(depth: np.ndarray, level: int = DEPTH_PNG_LEVEL) -> tuple[bytes, float, float]:
    """(16-bit PNG bytes, offset, step) of an (H, W) depth map (0 = background).

    ``offset`` is the nearest depth; the step is :data:`DEPTH_STEP`, or coarser
    when the depth range would not fit 65534 steps (never for a unit-diameter
    object)."""
    d = np.asarray(depth, np.float32)  # float32 resolves 1e-6 at depth 5: far below the step
    on = d > 0
    offset = float(d[on].min()) if on.any() else 0.0
    span = float(d[on].max()) - offset if on.any() else 0.0
    step = max(DEPTH_STEP, span / (_Q_MAX - 2))
    q = np.rint((d - np.float32(offset)) * np.float32(1.0 / step)) + 1
    q = np.where(on, np.clip(q, 1, _Q_MAX), 0).astype(">u2")
    meta = json.dumps({"offset": offset, "step": step, "units": "normalized"})
    rows = q.view(np.uint8).reshape(q.shape[0], -1)
    return png_bytes(rows, q.shape[1], 16, 0, level, DEPTH_FILTER, {DEPTH_CHUNK: meta}), offset, step


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def write_image(path: Path, rgb: np.ndarray, level: int = 1) -> None:
    write_bytes(path, encode_png(rgb, level))


def write_mask(path: Path, mask: np.ndarray, level: int = 1) -> None:
    write_bytes(path, encode_mask(mask, level))


def write_depth(path: Path, depth: np.ndarray) -> None:
    write_bytes(path, encode_depth(depth)[0])


def write_npy(path: Path, array: np.ndarray) -> None:
    write_bytes(path, npy_bytes(array))


def write_npz(path: Path, **arrays) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_bytes(path, buf.getvalue())


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    arrays = {"vertices": vertices, "faces": faces}
    if colors is not None:
        arrays["colors"] = colors
    write_npz(path, **arrays)


def write_json(path: Path, obj) -> None:
    write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode("utf-8"))


#: ioctl that makes a reflink (a copy sharing blocks until either side is written) on Btrfs, XFS, ...
_FICLONE = 0x40049409


def _clone_or_copy(src: str, dst: Path) -> None:
    import fcntl

    with open(src, "rb") as fin, open(dst, "wb") as fout:
        try:
            fcntl.ioctl(fout.fileno(), _FICLONE, fin.fileno())
        except OSError:  # no reflinks here (another file system, tmpfs, ext4): a plain copy
            shutil.copyfileobj(fin, fout, 1 << 20)
    shutil.copystat(src, dst)


def write_link(path: Path, src: Path, root: str | None = None) -> None:
    """Keep ``src`` as ``path``: a reflink or a durable copy of the real file, never a hard link
    (an edit of the source in place would change the dataset's copy) nor a symlink.

    ``root`` is accepted for callers of the former linking version and not needed. Nothing existing at
    ``path`` is replaced (FileExistsError).
    """
    real = os.path.realpath(src)
    path = Path(path)
    member = _member(path)
    if member is not None:
        member[0].add_file(member[1], real)  # a pack holds a copy (no reflink into a zip)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    if os.path.lexists(path):
        raise FileExistsError(f"{path} exists; an artifact copy never overwrites")
    tmp = path.parent / tmp_name(path.name)
    _clone_or_copy(real, tmp)
    if getattr(_batch, "paths", None) is None:
        _sync([tmp])
    try:
        os.link(tmp, path)  # a rename that never replaces what is there
        os.unlink(tmp)
    except FileExistsError:
        os.unlink(tmp)
        raise
    except OSError:  # no hard links on this file system
        os.replace(tmp, path)
    if not _batched(path):
        fsync_dir(path.parent)


class CopyChanged(ValueError):
    """A file of an asset's ``source/`` copy is not the one ingest wrote (edited, replaced, missing)."""


def check_source_copy(folder: Path, digests: Path) -> None:
    """Check every file ``digests`` lists under ``folder`` (an asset's ``source/``) has its recorded SHA-256.

    Raises
    ------
    CopyChanged
      A file is missing or its bytes differ from what ingest wrote.
    """
    import hashlib

    for name, want in sorted(read_json(digests).items()):
        path = Path(folder) / name
        h = hashlib.sha256()
        try:
            with open(path, "rb") as fh:
                while chunk := fh.read(1 << 20):
                    h.update(chunk)
        except OSError as exc:
            raise CopyChanged(f"{SOURCE_DIR}/{name}: {exc.strerror or exc}; rerun ingest with --force") from exc
        if h.hexdigest() != want:
            raise CopyChanged(f"{SOURCE_DIR}/{name} was changed after ingest wrote it; rerun ingest with --force")


# ------------------------------------------------------------------ reading
# Every reader takes the artifact's path in either layout: a file, or a member of the asset's pack
# (manifests.store), and user files too (a photo, a source mesh).
def _src(path):
    """``path`` when it is a file, else a file object of its pack member's bytes (checked)."""
    return path if not is_remote(path) and os.path.isfile(path) else io.BytesIO(store.read_bytes(path))


def exists(path: Path) -> bool:
    """Whether an artifact (file, folder, or pack member) is there, in either layout."""
    return store.exists(path)


def is_file(path: Path) -> bool:
    """Whether ``path`` is an artifact file or a pack member (not a folder)."""
    return (not is_remote(path) and os.path.isfile(path)) or (store.exists(path) and not store.is_dir(path))


def read_artifact_bytes(path: Path) -> bytes:
    """The stored bytes of an artifact (a PNG as written, say), in either layout."""
    return store.read_bytes(path)


#: A folder on disk holding an artifact folder's files (``source/``, a photo scene), in either layout
#: (:func:`manifests.store.local_folder`); :func:`task_scratch` removes what it unpacked.
local_folder, task_scratch = store.local_folder, store.task_scratch


def read_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of any image file Pillow reads."""
    from PIL import Image

    with Image.open(_src(path)) as im:
        return np.asarray(im.convert("RGB"))


def read_mask(path: Path) -> np.ndarray:
    """(H, W) bool: pixels above 0 in a (grey-converted) mask image."""
    from PIL import Image

    with Image.open(_src(path)) as im:
        a = np.asarray(im if im.mode in ("L", "1", "I", "I;16") else im.convert("L"))
    return a > 0


def read_depth(path: Path) -> np.ndarray:
    """(H, W) float32 depth in normalized units (0 off the object) written by :func:`write_depth`."""
    from PIL import Image

    if as_path(path).suffix == ".npy":  # datasets written before depth was compressed
        return np.load(_src(path))
    with Image.open(_src(path)) as im:
        return _decode_depth(im)


def read_depth_bytes(data: bytes) -> np.ndarray:
    """:func:`read_depth` of the bytes :func:`encode_depth` made."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return _decode_depth(im)


def _decode_depth(im) -> np.ndarray:
    meta = json.loads(im.text[DEPTH_CHUNK])
    q = np.asarray(im).astype(np.float64)
    return np.where(q > 0, meta["offset"] + (q - 1) * meta["step"], 0.0).astype(np.float32)


def read_npy(path: Path) -> np.ndarray:
    return np.load(_src(path))


def read_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(_src(path)) as data:
        return {k: data[k] for k in data.files}


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a mesh written by :func:`write_mesh`."""
    with np.load(_src(path)) as data:
        return data["vertices"], data["faces"]


def read_mesh_colors(path: Path) -> np.ndarray | None:
    """The per-vertex colours of a mesh file, or None."""
    with np.load(_src(path)) as data:
        return data["colors"] if "colors" in data else None


def read_json(path: Path):
    return json.loads(store.read_bytes(path).decode("utf-8"))
