"""``--format webdataset``: tar shards of bounded size, ``export/webdataset/``.

::

    export/webdataset/<split>-NNNNNN.tar     at most export.shard_mb each (a larger sample gets its own)
    export/webdataset/index.json             shards and sample counts per split

One sample per key ``<asset_id>_<sample>`` (no dots, as webdataset splits
keys at the first dot):

* ``<key>.json`` — every label, flag and provenance column of the trainer
  table, plus ``view`` (indices), ``K`` (V x 9) and ``c2w`` (V x 16), OpenCV;
* ``<key>.viewNNN.png``, ``<key>.maskNNN.png`` — the views as stored;
* ``<key>.points.npy`` (N, 4) float32, ``<key>.features.npy`` (V, D) float32
  when the sample has features.

Written with the standard library's ``tarfile`` (deterministic: sorted
members, mtime 0); read with ``webdataset.WebDataset(urls).decode("pil")``.
"""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.export.common import finish, payload, scalar_fields, shard_bytes, split_rows, start

FOLDER = "webdataset"


def key_of(row: dict) -> str:
    return f"{row['asset_id']}_{int(row.get('sample') or 0):03d}"


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def members(root: Path, row: dict, names: list[str]) -> list[tuple[str, bytes]]:
    """(file name, bytes) of one sample, in tar order."""
    p = payload(root, row)
    key = key_of(row)
    meta = {k: row[k] for k in names}
    meta.update(view=p["view"].tolist(), K=[v["K"] for v in row["views"]], c2w=[v["c2w"] for v in row["views"]])
    out = [(f"{key}.json", json.dumps(meta, sort_keys=True, default=str).encode())]
    out.append((f"{key}.points.npy", _npy(p["points"])))
    if p["features"] is not None:
        out.append((f"{key}.features.npy", _npy(p["features"])))
    for i, (img, msk) in enumerate(zip(p["image_png"], p["mask_png"], strict=False)):
        out.append((f"{key}.view{i:03d}.png", img))
        out.append((f"{key}.mask{i:03d}.png", msk))
    return out


def _add(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime, info.mode = len(data), 0, 0o644
    tar.addfile(info, io.BytesIO(data))


def write(ds, table: pa.Table, cfg):
    """Write ``<domain>/export/webdataset``; returns the folder (on a bucket, the published version's prefix)."""
    root = ds.root
    names = [f.name for f in scalar_fields(table.schema)]
    tmp, final = start(ds, FOLDER)
    limit = shard_bytes(cfg.shard_mb)
    index: dict = {"splits": {}, "shard_mb": cfg.shard_mb}
    for split, rows in split_rows(table).items():
        shards: list[dict] = []
        tar, size = None, 0
        for r in rows:
            ms = members(root, r, names)
            n = sum(len(b) + 1024 for _, b in ms)  # a tar header and padding per member
            if tar is None or (size and size + n > limit):
                if tar is not None:
                    tar.close()
                name = f"{split}-{len(shards):06d}.tar"
                shards.append({"file": name, "samples": 0})
                tar, size = tarfile.open(tmp / name, "w", format=tarfile.USTAR_FORMAT), 0
            for m, data in ms:
                _add(tar, m, data)
            size += n
            shards[-1]["samples"] += 1
        if tar is not None:
            tar.close()
        index["splits"][split] = {"samples": len(rows), "shards": shards}
    (tmp / "index.json").write_text(json.dumps(index, indent=1) + "\n")
    return finish(tmp, final)
