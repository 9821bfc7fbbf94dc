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
import shutil
import signal
import threading
from pathlib import Path

from pipeline.errors import OutputUnwritable
from pipeline.executors.base import OUTPUT_FULL, OUTPUT_READ_ONLY


class Terminated(KeyboardInterrupt):
    """SIGTERM (what Slurm and Kubernetes send): stopped like Ctrl-C, then exit code 143."""

    exit_code = 128 + signal.SIGTERM


#: SIGTERM state of the running stage: ``filing`` while an asset's folder is placed and its row not yet
#: buffered (a signal then sets ``pending`` and is raised right after, so no placed asset loses its row).
SIGTERM_STATE: dict = {"filing": False}
#: errno of a write that fails because the output is full or read-only (the run stops; no asset is charged).
OUTPUT_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}
#: Outcome reasons of a worker's write that hit a full or read-only output, and their errno.
OUTPUT_REASONS = {OUTPUT_FULL: errno.ENOSPC, OUTPUT_READ_ONLY: errno.EROFS}
#: Spaces after the JSON of a run record, so it can be closed in place when the disk has no block left.
RUN_RECORD_RESERVE = 4096


def output_fault(exc: BaseException, folder: Path, hint: str = "") -> OutputUnwritable | None:
    """The plain error of a write that failed for lack of space or a read-only output, or None."""
    if not isinstance(exc, OSError) or exc.errno not in OUTPUT_ERRNOS:
        return None
    free = ""
    try:
        free = f"; {shutil.disk_usage(folder).free / 1e6:.1f} MB free there"
    except OSError:
        pass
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
