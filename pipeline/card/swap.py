"""Replacing the card folder as one unit: the new card is written beside the old one, then swapped in.

A kill at any moment leaves the old card or the new one at ``card/``, never a mix: the new folder starts
as a hard-link clone of the old one (pictures and QA marks kept; every card file is written by a rename,
so the old card's files are never changed through a shared link), and the swap is one
``renameat2(RENAME_EXCHANGE)`` where the kernel has it, else two renames that :func:`recover` completes or
undoes on the next ``volsurf card``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import shutil
import uuid
from pathlib import Path

NEW_PREFIX, OLD_PREFIX = ".card-new-", ".card-old-"
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def recover(final: Path) -> None:
    """Undo what a killed swap left: put an old card back where none is, drop unfinished new ones."""
    parent = final.parent
    olds = sorted(parent.glob(OLD_PREFIX + "*"), key=lambda p: p.stat().st_mtime)
    if not final.exists() and olds:
        os.replace(olds.pop(), final)
    for p in olds + list(parent.glob(NEW_PREFIX + "*")):
        shutil.rmtree(p, ignore_errors=True)


def _clone(src: Path, dst: Path) -> None:
    """``dst`` as a tree of hard links to ``src``'s files (copies where links are not possible)."""
    dst.mkdir(parents=True)
    if not src.is_dir():
        return
    for dirpath, dirnames, filenames in os.walk(src):
        rel = os.path.relpath(dirpath, src)
        for d in dirnames:
            (dst / rel / d).mkdir()
        for f in filenames:
            a, b = os.path.join(dirpath, f), dst / rel / f
            if os.path.islink(a):
                continue
            try:
                os.link(a, b)
            except OSError:
                shutil.copy2(a, b)


def start(final: Path) -> Path:
    """A new folder beside ``final`` to write the next card into, holding the current card's files."""
    recover(final)
    work = final.parent / f"{NEW_PREFIX}{uuid.uuid4().hex[:8]}"
    _clone(final, work)
    return work


def _exchange(a: Path, b: Path) -> bool:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    return fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0


def finish(work: Path, final: Path) -> None:
    """Put ``work`` at ``final`` in one step and remove the old card."""
    if final.exists() and _exchange(work, final):
        shutil.rmtree(work, ignore_errors=True)  # holds the old card now
        return
    old = final.parent / f"{OLD_PREFIX}{uuid.uuid4().hex[:8]}"
    if final.exists():
        os.replace(final, old)
    os.replace(work, final)
    shutil.rmtree(old, ignore_errors=True)
