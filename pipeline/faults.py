"""What the runner does when the machine faults: a full or read-only output, SIGTERM.

* :func:`output_fault` turns a write's ENOSPC / EDQUOT / EROFS into :class:`pipeline.errors.OutputUnwritable`
  (one plain message naming the folder and its free space); the runner stops on it and records no row
  for the asset that hit it, so no attempt is charged.
* :func:`catch_sigterm` makes SIGTERM (Slurm, Kubernetes) raise :class:`Terminated`, a KeyboardInterrupt:
  the runner stops as on Ctrl-C (rows of finished assets flushed, the run record closed ``interrupted``)
  and the CLI exits 143. While an asset is being put in place (``SIGTERM_STATE["filing"]``) the signal
  waits until its row is buffered.
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import threading
from pathlib import Path

from pipeline.errors import OutputUnwritable
from pipeline.executors.base import OUTPUT_DENIED, OUTPUT_FULL, OUTPUT_READ_ONLY


class Terminated(KeyboardInterrupt):
    """SIGTERM (what Slurm and Kubernetes send): stopped like Ctrl-C, then exit code 143."""

    exit_code = 128 + signal.SIGTERM


#: SIGTERM state of the running stage: ``filing`` while an asset's folder is placed and its row not yet
#: buffered (a signal then sets ``pending`` and is raised right after, so no placed asset loses its row).
SIGTERM_STATE: dict = {"filing": False}
#: errno of a write that fails because the output is full or read-only (the run stops; no asset is charged).
OUTPUT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}
#: errno of a write the output's permissions refuse (EACCES, EPERM): an output fault only for a file inside
#: the output folder (the same errno on a source file is that asset's own failure).
DENIED_ERRNOS = {errno.EACCES, errno.EPERM}
#: Outcome reasons of a worker's write that hit a full, read-only or unwritable output, and their errno.
OUTPUT_REASONS = {OUTPUT_FULL: errno.ENOSPC, OUTPUT_READ_ONLY: errno.EROFS, OUTPUT_DENIED: errno.EACCES}
#: Spaces after the JSON of a run record, so it can be closed in place when the disk has no block left.
RUN_RECORD_RESERVE = 4096


def is_output_fault(exc: BaseException, root: Path) -> bool:
    """Whether ``exc`` is a write the output refused: full, read-only, or denied on a file inside ``root``."""
    if not isinstance(exc, OSError):
        return False
    if exc.errno in DENIED_ERRNOS:
        name = exc.filename if isinstance(exc.filename, str) else None
        return name is not None and os.path.abspath(name).startswith(os.path.abspath(root) + os.sep)
    return exc.errno in OUTPUT_ERRNOS


def output_fault(exc: BaseException, folder: Path, hint: str = "", root: Path | None = None) -> OutputUnwritable | None:
    """The plain error of a write that failed for lack of space, a read-only output or the output's
    permissions (a file inside ``root``, default ``folder``), or None."""
    if not is_output_fault(exc, folder if root is None else root):
        return None
    free = ""
    try:
        free = f"; {shutil.disk_usage(folder).free / 1e6:.1f} MB free there"
    except OSError:
        pass
    if exc.errno in DENIED_ERRNOS:
        return OutputUnwritable(
            f"cannot write {folder}: permission denied ({exc.filename}). Make it writable by this user (or "
            "pass --out a folder you can write) and rerun: what is done is kept and no asset was charged an attempt"
        )
    if exc.errno == errno.EROFS:
        return OutputUnwritable(
            f"cannot write {folder}: the file system is read-only. Make it writable (or pass --out a writable "
            "folder) and rerun: what is done is kept, no asset was charged an attempt, and the rerun closes "
            "this run's record as failed"
        )
    what = "the disk quota is used up" if exc.errno == errno.EDQUOT else "the disk is full"
    return OutputUnwritable(
        f"cannot write {folder}: {what}{free}. {hint or 'Free some space'} and rerun: "
        "what is done is kept and no asset was charged an attempt"
    )


def catch_sigterm():
    """Make SIGTERM raise :class:`Terminated` in the main thread (like Ctrl-C's KeyboardInterrupt);
    the previous handler, or None where signals cannot be set (not the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def on_term(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: the flush and close run to the end
        if SIGTERM_STATE["filing"]:
            SIGTERM_STATE["pending"] = True  # raised once the asset being filed has its row
            return
        raise Terminated("terminated by SIGTERM")

    SIGTERM_STATE.update(filing=False)
    SIGTERM_STATE.pop("pending", None)

    return signal.signal(signal.SIGTERM, on_term)
