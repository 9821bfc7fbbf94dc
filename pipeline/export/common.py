"""What the export formats share: where they write, the folder swap (a rename here, a publication on a
bucket), which columns, and one sample's payload."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pyarrow as pa

from manifests import io as mio
from manifests import publish, remote, store, trainer
from manifests.trainer import load_sample

#: The folder under the domain folder that holds every non-parquet export (``export/<format>/``).
EXPORT_DIR = "export"


def start(ds, name: str) -> tuple[Path, object]:
    """A new local folder to write the export ``name`` into, and where it goes: ``<domain>/export/<name>``.

    On a local output the folder is a temporary one beside it (put in place by :func:`replace_dir`); on a
    bucket it is in this machine's temp folder (:func:`manifests.publish.staging`), published by
    :func:`finish`.
    """
    final = ds.root / EXPORT_DIR / name
    if remote.is_remote(final):
        parent = publish.staging(ds.root, EXPORT_DIR)
    else:
        final.parent.mkdir(parents=True, exist_ok=True)
        parent = final.parent
    tmp = parent / mio.tmp_name(name)
    tmp.mkdir(parents=True)
    return tmp, final


def finish(tmp: Path, final):
    """Put the finished folder ``tmp`` (from :func:`start`) at ``final``; returns where a reader finds it:
    ``final`` on a local output, the published version's prefix on a bucket (``final/CURRENT`` names it)."""
    if not remote.is_remote(final):
        replace_dir(tmp, final)
        return final
    try:
        return publish.publish(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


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


#: Trainer-table columns that hold paths or per-view lists; the exports carry
#: their contents (images, masks, arrays, cameras) instead.
PAYLOAD_COLUMNS = ("views", "points", "features", "features_rows", "features_shape", "split")


def scalar_fields(schema: pa.Schema) -> list[pa.Field]:
    """The trainer table's label, flag and provenance columns."""
    return [f for f in schema if f.name not in PAYLOAD_COLUMNS]


def payload(root: Path, row: dict) -> dict:
    """One sample: arrays from the table row plus the views' PNG bytes as stored."""
    root = remote.as_path(root)
    s = load_sample(root, row)
    s["image_png"] = [store.read_bytes(root / v["image"]) for v in row["views"]]
    s["mask_png"] = [store.read_bytes(root / v["mask"]) for v in row["views"]]
    return s


def payload_bytes(p: dict) -> int:
    """Approximate encoded size of a payload, for shard bounds."""
    n = sum(map(len, p["image_png"])) + sum(map(len, p["mask_png"])) + p["points"].nbytes
    if p["features"] is not None:
        n += p["features"].nbytes
    return n + p["K"].nbytes + p["c2w"].nbytes + 1024


#: Trainer rows turned into Python at a time by :func:`split_rows`'s sequences.
ROWS_BATCH = 256


class SplitRows:
    """The rows of one split, in table order: ``len()`` and iteration, :data:`ROWS_BATCH` rows turned into
    Python at a time (never the whole table)."""

    def __init__(self, table: pa.Table):
        self.table = table

    def __len__(self) -> int:
        return self.table.num_rows

    def __iter__(self):
        for start in range(0, self.table.num_rows, ROWS_BATCH):
            yield from self.table.slice(start, ROWS_BATCH).to_pylist()


def split_rows(table: pa.Table) -> dict[str, SplitRows]:
    """Rows by split, splits in first-seen order of train, val, test, then others."""
    import pyarrow.compute as pc

    col = table.column("split")
    out = {s: SplitRows(table.filter(pc.equal(col, s))) for s in pc.unique(col).to_pylist()}
    order = {k: i for i, k in enumerate(("train", "val", "test"))}
    return dict(sorted(out.items(), key=lambda kv: (order.get(kv[0], 99), kv[0])))


def feature_dim(root: Path, rows: list[dict]) -> int | None:
    """D of the features, from the first row that has them; None when none has."""
    for r in rows:
        if r.get("features"):
            return int(trainer.array_shape(remote.as_path(root) / r["features"])[1])
    return None
