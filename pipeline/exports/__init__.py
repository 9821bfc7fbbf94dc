"""``volsurf export --format``: the trainer table in the layouts trainers load.

* ``parquet`` — ``dataset.parquet`` alone (:mod:`pipeline.export`): paths to
  the views, points and features; :mod:`manifests.torch_dataset` reads it.
* ``hf`` — ``export/hf/``: a Hugging Face dataset folder
  (:mod:`pipeline.exports.hf`), ``datasets.load_dataset(PATH)`` in one call.
* ``webdataset`` — ``export/webdataset/``: tar shards of bounded size
  (:mod:`pipeline.exports.wds`).

Every format writes ``dataset.parquet`` first; the others are built from it
and written into a temporary folder that replaces the old one by rename.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from manifests import io as mio

FORMATS = ("parquet", "hf", "webdataset")
EXPORT_DIR = "export"


def replace_dir(tmp: Path, final: Path) -> None:
    """Put a finished temporary folder in place of ``final`` (old one removed)."""
    old = None
    if final.exists():
        old = final.parent / mio.tmp_name(f"old-{final.name}")
        os.replace(final, old)
    os.replace(tmp, final)
    mio.fsync_dir(final.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def shard_bytes(shard_mb: float) -> int:
    return max(1, int(shard_mb * 2**20))
