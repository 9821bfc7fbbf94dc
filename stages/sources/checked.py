"""Opening a source file at the moment of use: never through a final symlink, never anything but a regular
file, never blocking, and (in the worker) only the very file the scan saw.

The scan (main process) and the ingest stage (worker) both open source files through :func:`open_regular`:
the real path is opened with ``O_NOFOLLOW | O_NONBLOCK``, so a FIFO, a socket or a device made while the
scan runs is refused without blocking, and a component swapped for a symlink after the path was resolved
fails with ``ELOOP``. The scan records each file's identity (:func:`identity`: size, mtime, inode, device);
the worker's :class:`CheckedFiles` re-resolves every name inside the source root, re-opens it, and reads it
only when the open file is the one scanned, else the asset fails with reason ``source_changed``. What the
worker parses is the bytes it read, and the dataset keeps those same bytes (a copy, never a link).
"""

from __future__ import annotations

import os
import stat

from stages.base import StageFailure
from stages.sources.items import escape_path, inside

#: Reason code of an asset whose file changed, moved or became a link between the scan and its use.
SOURCE_CHANGED = "source_changed"
_FLAGS = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
_CHUNK = 1 << 20


class NotRegular(OSError):
    """The path is not a regular file (FIFO, socket, device, folder)."""


def open_regular(path: str) -> tuple[int, os.stat_result]:
    """An fd of the regular file at ``path`` (its last component not a symlink) and its ``fstat``.

    Raises
    ------
    NotRegular
      The path names a FIFO, socket, device or folder (opened without blocking, then closed).
    OSError
      It cannot be opened (``ELOOP`` when the last component is a symlink).
    """
    fd = os.open(path, _FLAGS)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise NotRegular(f"{escape_path(os.fspath(path))} is not a regular file")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd, st


def identity(st: os.stat_result) -> list[int]:
    """What says a file is unchanged: [size, mtime (ns), inode, device]."""
    return [int(st.st_size), int(st.st_mtime_ns), int(st.st_ino), int(st.st_dev)]


def hash_fd(h, fd: int) -> None:
    """Feed a file's bytes to ``h`` through one reused buffer (the main process never holds a whole file)."""
    buf = bytearray(_CHUNK)
    view = memoryview(buf)
    while n := os.readv(fd, [buf]):
        h.update(view[:n])


def hash_path(h, path: str) -> list[int]:
    """Hash the regular file at ``path`` (its real path: a symlink in the tree is resolved first); its identity."""
    fd, st = open_regular(os.path.realpath(path))
    try:
        hash_fd(h, fd)
        return identity(st)
    finally:
        os.close(fd)


def stat_path(path: str) -> list[int]:
    """The identity of the regular file at ``path`` (resolved), opened without blocking."""
    fd, st = open_regular(os.path.realpath(path))
    os.close(fd)
    return identity(st)


def changed(rel: str, why: str) -> StageFailure:
    """The ``source_changed`` failure of the source file ``rel``."""
    return StageFailure(SOURCE_CHANGED, f"{escape_path(rel)} {why} since the scan; rerun to pick up the change")


class CheckedFiles:
    """A worker's reads of an item's source files, each re-validated against the scan.

    Parameters
    ----------
    root : str
      The source root (resolved).
    scanned : dict
      Relative name -> identity as the scan recorded it (:func:`identity`).
    follow_symlinks : bool
      Whether a name may resolve outside the root (``ingest.follow_symlinks``).
    """

    def __init__(self, root: str, scanned: dict, follow_symlinks: bool = False):
        self.root, self.scanned, self.follow = root, dict(scanned), follow_symlinks

    def _changed(self, rel: str, why: str) -> StageFailure:
        return changed(rel, why)

    def read(self, rel: str) -> bytes:
        """The bytes of ``rel``, read from the file the scan saw.

        Raises
        ------
        StageFailure
          ``source_changed``: the name no longer resolves inside the root, is not a regular file, or its
          size, mtime, inode or device differ from the scan's (also after the read).
        """
        want = self.scanned.get(rel)
        if want is None:
            raise self._changed(rel, "was not scanned")
        real = os.path.realpath(os.path.join(self.root, rel))
        if not self.follow and not inside(real, self.root):
            raise self._changed(rel, "now resolves outside the source root")
        try:
            fd, st = open_regular(real)
        except NotRegular as exc:
            raise self._changed(rel, "is no longer a regular file") from exc
        except OSError as exc:
            raise self._changed(rel, f"cannot be opened ({exc.strerror or exc})") from exc
        try:
            if identity(st) != list(want):
                raise self._changed(rel, "was replaced or edited")
            parts, left = [], st.st_size
            while left > 0 and (chunk := os.read(fd, min(left, 64 * _CHUNK))):
                parts.append(chunk)
                left -= len(chunk)
            if os.read(fd, 1) or identity(os.fstat(fd)) != list(want):
                raise self._changed(rel, "was edited while being read")
        finally:
            os.close(fd)
        return b"".join(parts)
