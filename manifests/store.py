"""Where artifact bytes live: one asset's files in a folder, or in one pack per asset and stage.

Every artifact read and write goes through this module (and :mod:`stages.artifacts` on top of it),
so the storage can change in one place (a file-system abstraction for object storage, later).

Two layouts of ``artifacts/<stage>/<asset_id>`` (``artifacts.layout``):

``files``
  a folder ``<asset_id>/`` holding each artifact as a file, plus ``.key``.
``packed``
  one uncompressed zip ``<asset_id>.zip`` (:data:`PACK_SUFFIX`) holding the same names as members,
  ``.key`` the last. Members are stored (``ZIP_STORED``: PNGs and arrays are compressed already),
  so a member is a byte range of the pack: a reader reads the zip's central directory (its own
  index, at the end of the file: names, offsets, sizes, CRC-32s) and then that one range, never
  the rest. Any zip reader opens a pack (``zipfile.ZipFile(pack).read("views/000.png")``).

Paths are the same in both layouts: the rows name ``artifacts/<stage>/<asset_id>/<name>``, and a
reader given such a path finds the file, or else the member ``<name>`` of the pack beside the
folder it would be in (:func:`locate`). An asset has one layout at a time: the runner moves the
old form aside before it renames the new one in.

A pack is written like any artifact: under a temporary name (:func:`manifests.io.tmp_name`, swept
by the next run's plan when its writer died), fsynced, renamed into place. A pack whose bytes were
cut or changed is an error naming the file (:class:`PackError`): the zip's end record and each
member's CRC-32 are checked on every read.
"""

from __future__ import annotations

import atexit
import collections
import io
import os
import shutil
import tempfile
import threading
import zipfile
from contextlib import contextmanager
from pathlib import Path

from manifests import packs, remote
from manifests.remote import as_path

#: The layouts of a stage's per-asset artifacts (``artifacts.layout``).
LAYOUTS = ("files", "packed")
#: File name suffix of a pack (``artifacts/<stage>/<asset_id>.zip``; on a bucket a unique name, :mod:`manifests.packs`).
PACK_SUFFIX = packs.PACK_SUFFIX
#: The member (or file) holding the key of the row that made the artifacts.
KEY_NAME = ".key"
#: Timestamp of every member: a pack's bytes depend on its contents only.
MEMBER_TIME = (1980, 1, 1, 0, 0, 0)
#: Open packs kept per process (their central directories parsed once: a sample's 30 views, one parse).
OPEN_PACKS = 16
#: The folder of a domain holding ``<stage>/<asset_id>`` (a pack's grandparent).
ARTIFACTS_DIR = packs.ARTIFACTS_DIR


class PackError(OSError):
    """A pack that is not a whole zip (cut short, overwritten) or whose member's bytes changed."""


def pack_path(folder) -> Path:
    """The pack of an asset folder ``artifacts/<stage>/<asset_id>``: ``<asset_id>.zip`` beside it; on a
    bucket, the unique name its current row names (:func:`manifests.packs.resolve`)."""
    folder = as_path(folder)
    if remote.is_remote(folder):
        return packs.resolve(folder)
    return folder.parent / (folder.name + PACK_SUFFIX)


def is_pack(pack) -> bool:
    """Whether the pack ``pack`` is there (on a bucket: from its folder's listing when listed, else a HEAD)."""
    return packs.exists(pack) if remote.is_remote(pack) else pack.is_file()


# ------------------------------------------------------------------ reading
_cache: collections.OrderedDict = collections.OrderedDict()
_cache_lock = threading.Lock()


def _open_pack(pack: Path) -> zipfile.ZipFile:
    """The pack's parsed ZipFile, cached per process by (path, inode, size, mtime): a rewritten pack is
    parsed again; a forked process (a DataLoader worker) opens its own handle (no shared file offset)."""
    listed = packs.entry(pack) if remote.is_remote(pack) else None
    try:
        if listed is not None:  # the folder's listing stands for a HEAD
            etag, size, mtime = str(listed.get("ETag")), int(listed["size"]), int(remote.entry_time(listed) * 1e9)
        else:
            st = pack.stat() if remote.is_remote(pack) else os.stat(pack)
            etag, size, mtime = getattr(st, "etag", st.st_ino), st.st_size, st.st_mtime_ns
    except OSError as exc:
        raise FileNotFoundError(f"{pack}: {exc.strerror or exc}") from None
    key = (os.getpid(), str(pack), etag, size, mtime)
    with _cache_lock:
        zf = _cache.get(key)
        if zf is not None:
            _cache.move_to_end(key)
            return zf
    try:
        zf = zipfile.ZipFile(remote.open_pack(pack, listed) if remote.is_remote(pack) else pack)
    except (zipfile.BadZipFile, EOFError, ValueError) as exc:
        raise PackError(f"{pack}: not a whole pack ({exc}); rerun the stage with --force on this asset") from None
    with _cache_lock:
        _cache[key] = zf
        while len(_cache) > OPEN_PACKS:  # not closed here: a thread may still read it (closed when dropped)
            _cache.popitem(last=False)
    return zf


def locate(path) -> tuple[Path, str] | None:
    """(pack, member) holding ``path`` when it names something inside an asset folder
    ``.../artifacts/<stage>/<asset_id>/`` that is a pack; else None."""
    path = as_path(path)
    parts: list[str] = []
    anc = path
    while anc != anc.parent:  # no stat but at the asset folder's level
        if parts and anc.parent.parent.name == ARTIFACTS_DIR:
            pack = pack_path(anc)
            if is_pack(pack):
                return pack, "/".join(parts)
        parts.insert(0, anc.name)
        anc = anc.parent
    return None


def _member(path) -> tuple[zipfile.ZipFile, Path, str] | None:
    found = locate(path)
    if found is None:
        return None
    pack, name = found
    return _open_pack(pack), pack, name


def read_bytes(path) -> bytes:
    """The bytes of an artifact file, or of the pack member of that path (CRC-32 checked).

    Raises
    ------
    FileNotFoundError
      Neither a file nor a member.
    PackError
      The pack is cut short or the member's bytes changed.
    """
    path = as_path(path)
    if not remote.is_remote(path) and not os.path.isdir(path):  # on a bucket, artifacts are pack members only
        try:
            return path.read_bytes()
        except FileNotFoundError:
            pass
    found = _member(path)
    if found is None:
        raise FileNotFoundError(f"artifact missing: {path}")
    zf, pack, name = found
    try:
        return zf.read(name)
    except KeyError:
        raise FileNotFoundError(f"artifact missing: {name} is not in {pack}") from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
        raise PackError(f"{pack}: member {name} unreadable ({exc}); rerun the stage with --force") from None


def open_bytes(path):
    """A binary file object of an artifact (a real file, or its member's bytes, checked)."""
    path = as_path(path)
    if not remote.is_remote(path) and path.is_file():
        return open(path, "rb")
    return io.BytesIO(read_bytes(path))


def _in_pack(path: Path) -> tuple[dict, str] | None:
    """(the pack's members by name, ``path``'s member name) when ``path`` lies inside an asset's pack."""
    try:
        found = _member(path)
    except PackError:
        return None
    return None if found is None else (found[0].NameToInfo, found[2])


def exists(path) -> bool:
    """Whether ``path`` is an artifact file, a folder, or a member (or a folder of members) of a pack."""
    path = as_path(path)
    if (not remote.is_remote(path) and path.exists()) or is_pack(pack_path(path)):
        return True
    entry = _in_pack(path)
    return entry is not None and (entry[1] in entry[0] or any(n.startswith(entry[1] + "/") for n in entry[0]))


def is_dir(path) -> bool:
    """Whether ``path`` is a folder, an asset's pack, or a folder inside a pack."""
    path = as_path(path)
    if _local_dir(path) or is_pack(pack_path(path)):
        return True
    entry = _in_pack(path)
    return entry is not None and any(n.startswith(entry[1] + "/") for n in entry[0])


def names(folder) -> list[str]:
    """The artifact names (relative, ``/``) of an asset folder or its pack, ``.key`` left out."""
    folder = as_path(folder)
    if _local_dir(folder):
        out = []
        for dirpath, _, files in os.walk(folder):
            rel = os.path.relpath(dirpath, folder)
            out += [f if rel == "." else f"{rel}/{f}".replace(os.sep, "/") for f in files]
        return sorted(n for n in out if n != KEY_NAME)
    return sorted(n for n in _open_pack(pack_path(folder)).namelist() if n != KEY_NAME and not n.endswith("/"))


def read_key(folder) -> str | None:
    """The key recorded with an asset's artifacts (folder ``.key`` or pack member), or None when absent
    or unreadable (a cut pack)."""
    folder = as_path(folder)
    try:
        if _local_dir(folder):
            return (folder / KEY_NAME).read_text().strip()
        return read_bytes(folder / KEY_NAME).decode().strip()
    except (OSError, UnicodeDecodeError):
        return None


def check_pack(folder) -> str | None:
    """What is wrong with an asset's pack (not a whole zip), naming the file; None when it is whole or the
    asset has none. Reads the end record and central directory only (members are checked when read)."""
    pack = pack_path(folder)
    if not is_pack(pack):
        return None
    try:
        _open_pack(pack)
    except PackError as exc:
        return str(exc)
    return None


def missing(folder, names_: list[str]) -> list[str]:
    """The names (relative to an asset's folder or pack) it does not hold: a stat per name in the files
    layout, one look at the pack's index (its central directory) for all of them in the packed one.
    Everything is missing when the asset has neither, or its pack is not whole."""
    folder = as_path(folder)
    if _local_dir(folder):
        return [n for n in names_ if not (folder / n).exists()]
    try:
        have = _open_pack(pack_path(folder)).NameToInfo
    except (PackError, FileNotFoundError):
        return list(names_)
    return [n for n in names_ if n not in have]


def has_all(folder, names_: list[str]) -> bool:
    """Whether an asset's folder or pack holds every name (relative to it)."""
    return not missing(folder, names_)


def materialize(folder, dest: Path) -> Path:
    """A real folder holding what ``folder`` holds (an artifact folder, or a folder inside a pack): the folder
    itself when it is one, else the members under it extracted into ``dest`` (for readers that need files on
    disk: a textured source whose images a loader opens by name, a photo scene)."""
    folder = as_path(folder)
    if _local_dir(folder):
        return folder
    found = _member(folder / "_")
    if found is None:
        return folder  # absent: the caller's own checks say so
    zf, pack, name = found
    prefix = name[: -len("_")]
    dest = Path(dest)
    for info in zf.infolist():
        if not info.filename.startswith(prefix) or info.is_dir() or info.filename == KEY_NAME:
            continue
        rel = info.filename[len(prefix) :]
        target = dest / rel
        if ".." in Path(rel).parts:
            raise PackError(f"{pack}: member {info.filename} leaves its folder")
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            with zf.open(info) as src, open(target, "wb") as out:
                shutil.copyfileobj(src, out, 1 << 20)
        except (zipfile.BadZipFile, EOFError, ValueError) as exc:
            raise PackError(f"{pack}: member {info.filename} unreadable ({exc})") from None
    return dest


_task = threading.local()  # .scratch: this task's scratch folder; .unpacked: folder -> its extracted copy


def local_folder(folder) -> Path:
    """A folder on disk holding an artifact folder's files (``source/``, a photo scene): the folder itself
    in the files layout, its members extracted into this task's scratch folder (once per task) in the packed
    one (a loader that opens a texture by name needs files)."""
    folder = as_path(folder)
    if _local_dir(folder) or not exists(folder):
        return folder
    scratch()
    done = _task.unpacked
    if str(folder) not in done:  # a stage asks for a scene several times
        done[str(folder)] = materialize(folder, Path(tempfile.mkdtemp(prefix="unpacked-", dir=scratch())))
    return done[str(folder)]


@contextmanager
def task_scratch():
    """A scratch folder for this block (one task; :func:`scratch`), removed when it ends."""
    outer = getattr(_task, "scratch", None), getattr(_task, "unpacked", None)
    _task.scratch = None
    try:
        yield
    finally:
        if _task.scratch is not None:
            shutil.rmtree(_task.scratch, ignore_errors=True)
        _task.scratch, _task.unpacked = outer


def scratch() -> Path:
    """This task's scratch folder (made on first use; outside :func:`task_scratch`, removed at exit)."""
    if getattr(_task, "scratch", None) is None:
        _task.scratch, _task.unpacked = Path(tempfile.mkdtemp(prefix="volsurf-scratch-")), {}
        atexit.register(shutil.rmtree, _task.scratch, True)
    return _task.scratch


def asset_bytes(folder) -> int:
    """Bytes on disk of an asset's artifacts: its folder's files, or its pack."""
    folder = as_path(folder)
    pack = pack_path(folder)
    if is_pack(pack):
        listed = packs.entry(pack) if remote.is_remote(pack) else None
        return int(listed["size"]) if listed is not None else pack.stat().st_size
    if remote.is_remote(folder):
        return 0
    total = 0
    for dirpath, _, files in os.walk(folder):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(dirpath, f))
            except OSError:
                pass
    return total


# ------------------------------------------------------------------ writing
class PackWriter:
    """Writes one pack at ``path`` (a temporary name; the caller renames it into place after :meth:`close`).

    Members are stored uncompressed with a fixed timestamp, in the order added; :meth:`close` writes the
    central directory and fsyncs the file."""

    def __init__(self, path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._zf = zipfile.ZipFile(self.path, "w", zipfile.ZIP_STORED, allowZip64=True)
        self.names: set[str] = set()

    def _info(self, name: str, size: int) -> zipfile.ZipInfo:
        if name in self.names:
            raise FileExistsError(f"{self.path}: member {name} written twice")
        self.names.add(name)
        info = zipfile.ZipInfo(name, MEMBER_TIME)
        info.compress_type = zipfile.ZIP_STORED
        info.external_attr = 0o644 << 16
        info.file_size = size
        return info

    def add(self, name: str, data: bytes) -> None:
        self._zf.writestr(self._info(name, len(data)), data)

    def add_file(self, name: str, src) -> None:
        """A member copied from the file ``src``, streamed."""
        size = os.path.getsize(src)
        with open(src, "rb") as fin, self._zf.open(self._info(name, size), "w", force_zip64=size >= 2**31) as out:
            shutil.copyfileobj(fin, out, 1 << 20)

    def close(self) -> None:
        self._zf.close()
        fd = os.open(self.path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def abort(self) -> None:
        try:
            self._zf.close()
        except Exception:  # noqa: BLE001 - the file is removed either way
            pass
        self.path.unlink(missing_ok=True)


def remove(path) -> None:
    """Remove an asset's temporary or old artifacts: a folder or a pack (absent: nothing)."""
    path = as_path(path)
    if _local_dir(path):
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _local_dir(path) -> bool:
    """Whether ``path`` is a local folder (on a bucket an asset is its pack: no folder is asked for)."""
    return not remote.is_remote(path) and path.is_dir()


def upload(tmp: Path, pack) -> None:
    """Publish a finished pack written locally (``tmp``) at ``pack`` on a bucket: one object under its
    unique name (:func:`manifests.packs.unique_pack`), created exclusively (never written over: a reader of
    an older row keeps reading the pack it names), then ``tmp`` removed.

    Raises
    ------
    FileExistsError
      Something is at ``pack`` already (a name that was not unique).
    """
    try:
        remote.upload(tmp, pack, exclusive=True)
        packs.forget(pack.parent)
    finally:
        remove(tmp)
