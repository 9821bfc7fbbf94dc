"""Reading the trainer table: one row of ``dataset.parquet`` into arrays.

The contract with a trainer, without torch: :func:`read_rows` reads the
table (optionally one split), :func:`load_sample` turns a row into numpy
arrays. :mod:`manifests.torch_dataset` wraps both for PyTorch; the ``hf``
and ``webdataset`` exports are written from the same arrays. The paths in a
row read in either artifact layout (``artifacts.layout``): a file, or the
member of the asset's pack (:mod:`manifests.store`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from manifests import remote, store

TABLE_FILE = "dataset.parquet"
#: The regression targets in the table (normalized frame, diameter 1).
TARGETS = ("volume", "area")


def read_rows(root: Path, split: str | None = None, table: str = TABLE_FILE) -> list[dict]:
    """Rows of ``root/dataset.parquet`` (all, or one split), in table order."""
    rows = pq.read_table(Path(root) / table).to_pylist()
    return [r for r in rows if split is None or r["split"] == split]


def cameras(row: dict) -> tuple[np.ndarray, np.ndarray]:
    """(K (V, 3, 3), c2w (V, 4, 4)) float32, OpenCV; NaN where a view has no camera."""
    vs = row["views"]
    K = np.array([v["K"] if v["K"] is not None else [np.nan] * 9 for v in vs], np.float32).reshape(-1, 3, 3)
    c2w = np.array([v["c2w"] if v["c2w"] is not None else [np.nan] * 16 for v in vs], np.float32).reshape(-1, 4, 4)
    return K, c2w


def load_array(path: Path) -> np.ndarray:
    """A ``.npy`` artifact: a file, or the member of its asset's pack (:mod:`manifests.store`)."""
    with store.open_bytes(path) as fh:
        return np.load(fh)


def array_shape(path: Path) -> tuple:
    """The shape of a ``.npy`` artifact, from its header alone."""
    with store.open_bytes(path) as fh:
        fmt = np.lib.format
        version = fmt.read_magic(fh)
        header = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        return header(fh)[0]


def load_sample(root: Path, row: dict, images: bool = False, masks: bool = False) -> dict:
    """One sample's arrays.

    Returns
    -------
    dict
      ``points`` (N, 4) float32 (x, y, z, conf, in the cloud frame),
      ``features`` (V, D) float32 or None (the row's views, in ``views``
      order), ``K`` (V, 3, 3), ``c2w`` (V, 4, 4), ``target`` (2,) float32
      (volume, area), ``view`` (V,) int64 view indices, ``asset_id``,
      ``sample``; with ``images`` / ``masks``: (V, H, W, 3) uint8 /
      (V, H, W) bool (views of one asset share a size when rendered).
    """
    from PIL import Image

    root = remote.as_path(root)  # a folder, or a prefix on a bucket
    points = load_array(root / row["points"]).astype(np.float32)
    feats = None
    if row.get("features"):
        allf = load_array(root / row["features"])
        feats = allf[np.asarray(row["features_rows"], np.int64)].astype(np.float32)
    K, c2w = cameras(row)
    out = {
        "asset_id": row["asset_id"],
        "sample": int(row.get("sample") or 0),
        "points": points,
        "features": feats,
        "K": K,
        "c2w": c2w,
        "view": np.array([v["view"] for v in row["views"]], np.int64),
        "target": np.array([row[t] for t in TARGETS], np.float32),
    }
    if images:
        out["images"] = np.stack(
            [np.asarray(Image.open(store.open_bytes(root / v["image"])).convert("RGB")) for v in row["views"]]
        )
    if masks:
        out["masks"] = np.stack([np.asarray(Image.open(store.open_bytes(root / v["mask"]))) > 0 for v in row["views"]])
    return out
