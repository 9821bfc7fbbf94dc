"""Model checkpoints, offline: where a configured model is on disk, and its revision.

Shared by the model stages (reconstruct's model backends, features, segment).
A model is a local folder (the released layout, e.g. ``config.json`` +
``model.safetensors``) or a hub id already in the local hub cache; nothing is
downloaded at run time, and a miss is :class:`Unavailable` naming the fix at once
(never a network time-out).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from stages.base import Unavailable

#: Files whose bytes make a checkpoint's revision (when it is not a hub snapshot).
WEIGHT_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin", ".json")
#: Bytes read at a time when hashing a checkpoint.
HASH_CHUNK = 1 << 24
#: Hex digits of the sha256 kept in ``model_revision``.
REVISION_DIGITS = 16


def offline_checkpoint(model: str, field: str) -> Path:
    """The checkpoint folder ``model`` names (config ``field``): a local folder, or a
    hub id found in the local hub cache (``local_files_only``: never the network)."""
    path = Path(model).expanduser()
    if path.exists():
        if not path.is_dir():
            raise Unavailable(
                f"{field}={model!r} is a file: give the checkpoint folder (config.json + model.safetensors)"
            )
        return path
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(model, local_files_only=True))
    except ImportError as exc:
        raise Unavailable(
            f"{field}={model!r} is not a local folder, and huggingface_hub (to find a "
            f"cached hub id) is not installed: pip install huggingface_hub ({exc})"
        ) from exc
    except Exception as exc:  # huggingface_hub's LocalEntryNotFoundError, HFValidationError: not cached
        raise Unavailable(
            f"{field}={model!r} is neither a local folder nor in the local hub cache, and "
            "volsurf never downloads at run time: on a machine with network run "
            f"`hf download {model}` (then copy HF_HOME), or set {field} to the checkpoint "
            f"folder ({type(exc).__name__})"
        ) from exc


def checkpoint_revision(path: Path) -> str:
    """The checkpoint's revision: a hub snapshot's commit hash, else
    ``sha256:`` of the weight and config files (names and bytes, in name order)."""
    path = Path(path)
    if path.parent.name == "snapshots" and re.fullmatch(r"[0-9a-f]{40}", path.name):
        return path.name
    h = hashlib.sha256()
    for f in sorted(p for p in path.iterdir() if p.is_file() and p.suffix in WEIGHT_SUFFIXES):
        h.update(f.name.encode())
        with open(f, "rb") as fh:
            while chunk := fh.read(HASH_CHUNK):
                h.update(chunk)
    return "sha256:" + h.hexdigest()[:REVISION_DIGITS]
