"""``volsurf export``: the trainer table ``dataset.parquet``.

One row per asset whose current metrics, render and reconstruct rows are ok,
joining ground truth, cross-check figures and flags, the views with their
cameras, the point cloud and (when the features stage ran) the DINOv3
features, plus a deterministic train/validation split by hashed asset id.
Written atomically into the domain folder; paths stay relative to it.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.parquet as pq

from manifests import io as mio
from manifests.schemas import STATUS_OK, vec3
from pipeline.dataset import Dataset
from stages.base import option
from stages.render import VIEW_FIELDS

EXPORT_FILE = "dataset.parquet"


@dataclass(frozen=True)
class ExportConfig:
    split_seed: int = option(42, "Seed of the train/validation split (the paper's 42).")
    train_share: float = option(0.8, "Share of assets in the train split (the paper's 80/20).")


#: The per-view columns the trainer needs, typed as in the ``views`` manifest.
VIEW_KEYS = ("view", "image", "mask", "depth", "K", "c2w", "width", "height")
VIEW_TYPE = pa.struct([f for f in VIEW_FIELDS if f.name in VIEW_KEYS])

SCHEMA = pa.schema([
    pa.field("asset_id", pa.string()),
    pa.field("domain", pa.string()),
    pa.field("source_path", pa.string()),
    pa.field("format", pa.string()),
    pa.field("generator", pa.string()),
    pa.field("shape", pa.string()),
    pa.field("volume", pa.float64()),
    pa.field("area", pa.float64()),
    pa.field("volume_raw", pa.float64()),
    pa.field("area_raw", pa.float64()),
    pa.field("scale", pa.float64()),
    pa.field("center", vec3()),
    pa.field("volume_ray", pa.float64()),
    pa.field("volume_rel_diff", pa.float64()),
    pa.field("ray_method", pa.string()),
    pa.field("watertight_tier", pa.string()),
    pa.field("bodies", pa.int32()),
    pa.field("overlapping", pa.bool_()),
    pa.field("thin_shell", pa.bool_()),
    pa.field("source_winding_consistent", pa.bool_()),
    pa.field("sphericity", pa.float64()),
    pa.field("camera_convention", pa.string()),
    pa.field("views", pa.list_(VIEW_TYPE)),
    pa.field("num_views", pa.int32()),
    pa.field("points", pa.string()),
    pa.field("num_points", pa.int64()),
    pa.field("points_backend", pa.string()),
    pa.field("features", pa.string()),
    pa.field("features_shape", pa.list_(pa.int32())),
    pa.field("features_pooling", pa.string()),
    pa.field("has_features", pa.bool_()),
    pa.field("split", pa.string()),
])


def split_of(asset_id: str, seed: int, train_share: float) -> str:
    """'train' or 'val', from a hash of (seed, asset id): stable, order-free."""
    u = int.from_bytes(hashlib.sha256(f"{seed}/{asset_id}".encode()).digest()[:8], "big") / 2**64
    return "train" if u < train_share else "val"


def build(ds: Dataset, cfg: ExportConfig, require_features: bool = False) -> pa.Table:
    """The trainer table from a dataset's current manifests."""
    # the latest ok row of each stage, artifacts in place, whose parent_key is
    # the key of the latest ok row upstream: a chain made in one piece, whatever
    # --set flags made it (a stage re-run upstream without its downstream breaks
    # the chain, and the asset is left out until the downstream is re-run)
    cur: dict[str, dict] = {}
    parent = None
    for st in ds.stages:
        rows = {a: r for a, r in ds.current_rows(st.name).items()
                if r["status"] == STATUS_OK and ds.row_done(st.name, r, r["key"])}
        if parent is not None:
            up = cur[parent]
            rows = {a: r for a, r in rows.items() if a in up and r.get("parent_key") == up[a]["key"]}
        cur[st.name] = rows
        parent = st.name
    views: dict[str, list] = {}
    for v in ds.table_rows("render", "views"):
        views.setdefault(v["asset_id"], []).append({k: v[k] for k in VIEW_TYPE.names})
    out = []
    for asset_id in sorted(cur["reconstruct"]):
        if not all(asset_id in cur[s] for s in ("metrics", "render")):
            continue
        i, m, n = cur["ingest"].get(asset_id, {}), cur["metrics"][asset_id], cur["normalize"][asset_id]
        rc = cur["reconstruct"][asset_id]
        f = cur.get("features", {}).get(asset_id)
        if require_features and f is None:
            continue
        vs = sorted(views.get(asset_id, []), key=lambda x: x["view"])
        out.append({
            "asset_id": asset_id, "domain": ds.domain.name, "source_path": i.get("source_path"), "format": i.get("format"),
            "generator": i.get("generator"), "shape": i.get("shape"),
            "volume": m["volume"], "area": m["area"], "volume_raw": m["volume_raw"], "area_raw": m["area_raw"],
            "scale": n["scale"], "center": n["center"], "volume_ray": m["volume_ray"], "volume_rel_diff": m["volume_rel_diff"],
            "ray_method": m["ray_method"], "watertight_tier": m["watertight_tier"], "bodies": m["bodies"],
            "overlapping": m["overlapping"], "thin_shell": m["thin_shell"],
            "source_winding_consistent": m["source_winding_consistent"], "sphericity": m["sphericity"],
            "camera_convention": "opencv_c2w", "views": vs, "num_views": len(vs),
            "points": rc["artifacts"][0], "num_points": rc["num_points"], "points_backend": rc["backend"],
            "features": f["artifacts"][0] if f else None, "features_shape": [f["num_views"], f["dim"]] if f else None,
            "features_pooling": f["pooling"] if f else None, "has_features": f is not None,
            "split": split_of(asset_id, cfg.split_seed, cfg.train_share),
        })
    return pa.Table.from_pylist(out, schema=SCHEMA)


def export(ds: Dataset, cfg: ExportConfig, require_features: bool = False) -> tuple[pa.Table, str]:
    """Write ``dataset.parquet`` atomically; returns the table and its path."""
    table = build(ds, cfg, require_features)
    path = ds.root / EXPORT_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / mio.tmp_name(path.name)
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    mio.fsync_dir(path.parent)
    return table, str(path)
