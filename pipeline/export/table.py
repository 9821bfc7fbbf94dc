"""The trainer table ``dataset.parquet``: what ``volsurf export`` writes first, in every format.

One row per sample (an asset and a set of its views, from the reconstruct
stage's ``samples`` table, with its own cloud) of every asset whose current
metrics, render and reconstruct rows are ok, joining ground truth,
cross-check figures and flags, the sample's views with their cameras, its
point cloud and (when the features stage ran) the rows of the DINOv3
features of its views, plus a deterministic split with exact counts
(:mod:`pipeline.splits`).
Written atomically into the domain folder; paths stay relative to it.
"""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import splits
from pipeline.config import ExportConfig
from pipeline.dataset import Dataset
from pipeline.registry import STAGES
from stages import artifacts as art
from stages.render import VIEW_FIELDS

EXPORT_FILE = "dataset.parquet"


#: The per-view columns the trainer needs, typed as in the ``views`` manifest.
VIEW_KEYS = ("view", "image", "mask", "depth", "depth_offset", "depth_step", "K", "c2w", "width", "height")
VIEW_TYPE = pa.struct([f for f in VIEW_FIELDS if f.name in VIEW_KEYS])

#: Columns taken from a stage's row, typed as that stage's schema declares them:
#: (stage, column in the stage's row, column in the trainer table).
FROM_STAGES = (
    ("ingest", "source_path", "source_path"),
    ("ingest", "format", "format"),
    ("ingest", "generator", "generator"),
    ("ingest", "shape", "shape"),
    ("ingest", "family", "family"),
    ("metrics", "volume", "volume"),
    ("metrics", "area", "area"),
    ("metrics", "volume_raw", "volume_raw"),
    ("metrics", "area_raw", "area_raw"),
    ("normalize", "scale", "scale"),
    ("normalize", "center", "center"),
    ("metrics", "volume_ray", "volume_ray"),
    ("metrics", "volume_rel_diff", "volume_rel_diff"),
    ("metrics", "ray_method", "ray_method"),
    ("metrics", "watertight_tier", "watertight_tier"),
    ("metrics", "bodies", "bodies"),
    ("metrics", "overlapping", "overlapping"),
    ("metrics", "thin_shell", "thin_shell"),
    ("metrics", "source_winding_consistent", "source_winding_consistent"),
    ("metrics", "sphericity", "sphericity"),
    ("metrics", "volume_uncertainty", "volume_uncertainty"),
    ("metrics", "area_uncertainty", "area_uncertainty"),
)
_FIELDS = {st.name: {f.name: f for f in st.fields} for st in STAGES}


def _from(stage: str, column: str, name: str | None = None) -> pa.Field:
    return _FIELDS[stage][column].with_name(name or column)


SCHEMA = pa.schema(
    [pa.field("asset_id", pa.string()), pa.field("sample", pa.int32()), pa.field("domain", pa.string())]
    + [_from(stage, col, name) for stage, col, name in FROM_STAGES]
    + [
        pa.field("camera_convention", pa.string()),
        _from("render", "frame", "camera_frame"),
        pa.field("views", pa.list_(VIEW_TYPE)),
        pa.field("num_views", pa.int32()),
        pa.field("points", pa.string()),
        _from("reconstruct", "num_points"),
        _from("reconstruct", "backend", "points_backend"),
        _from("reconstruct", "cloud_scale"),
        _from("reconstruct", "cloud_scale_factor"),
        _from("reconstruct", "conf_threshold"),
        pa.field("features", pa.string()),
        pa.field("features_shape", pa.list_(pa.int32())),
        pa.field("features_rows", pa.list_(pa.int32())),
        _from("features", "pooling", "features_pooling"),
        pa.field("has_features", pa.bool_()),
        pa.field("split", pa.string()),
    ]
)
_STAGE_OF = {name: stage for stage, _, name in FROM_STAGES}
_COLUMN_OF = {name: col for _, col, name in FROM_STAGES}


def _too_uncertain(metrics_row: dict, limit: float) -> bool:
    """A label whose stated uncertainty exceeds ``limit`` (rows without one pass only at the default 1)."""
    u = [metrics_row.get("volume_uncertainty"), metrics_row.get("area_uncertainty")]
    if any(x is None for x in u):
        return limit < 1.0
    return max(u) > limit


def assign_splits(rows: list[dict], cfg: ExportConfig) -> None:
    """Set every row's ``split`` (per asset, or per ``cfg.group_by`` value)."""
    if cfg.group_by and cfg.group_by not in SCHEMA.names:
        raise splits.SplitError(
            f"export.group_by = {cfg.group_by!r} is not a trainer-table column: {', '.join(SCHEMA.names)}"
        )
    groups: dict[str, str | None] = {}
    for r in rows:
        g = r.get(cfg.group_by) if cfg.group_by else None
        groups[r["asset_id"]] = None if g is None else str(g)
    split = splits.assign(groups, cfg.shares, cfg.split_seed)
    for r in rows:
        r["split"] = split[r["asset_id"]]


def build(ds: Dataset, cfg: ExportConfig, require_features: bool = False) -> pa.Table:
    """The trainer table from a dataset's current manifests."""
    # the latest ok row of each stage, artifacts in place, whose parent_key is
    # the key of the latest ok row upstream: a chain made in one piece, whatever
    # --set flags made it (a stage re-run upstream without its downstream breaks
    # the chain, and the asset is left out until the downstream is re-run)
    cur = ds.chained_rows()
    views: dict[str, list] = {}
    for v in ds.table_rows("render", "views"):
        views.setdefault(v["asset_id"], []).append({k: v[k] for k in VIEW_TYPE.names})
    samples: dict[str, list] = {}
    for x in ds.table_rows("reconstruct", "samples"):
        if x["status"] == "ok":
            samples.setdefault(x["asset_id"], []).append(x)
    out = []
    for asset_id in sorted(cur["reconstruct"]):
        if not all(asset_id in cur[s] for s in ("metrics", "render")):
            continue
        i, m, n = cur["ingest"].get(asset_id, {}), cur["metrics"][asset_id], cur["normalize"][asset_id]
        rc = cur["reconstruct"][asset_id]
        f = cur.get("features", {}).get(asset_id)
        if require_features and f is None:
            continue
        if _too_uncertain(m, cfg.max_label_uncertainty):
            continue
        vs = sorted(views.get(asset_id, []), key=lambda x: x["view"])
        rows = {"ingest": i, "metrics": m, "normalize": n}
        rank = {v["view"]: k for k, v in enumerate(vs)}
        base = {
            "asset_id": asset_id,
            "domain": ds.domain.name,
            **{name: rows[_STAGE_OF[name]].get(_COLUMN_OF[name]) for name in _STAGE_OF},
            "camera_convention": "opencv_c2w",
            "camera_frame": cur["render"][asset_id].get("frame") or "mesh_normalized",
            "points_backend": rc["backend"],
            "cloud_scale": rc.get("cloud_scale"),
            "features": f["artifacts"][0] if f else None,
            "features_shape": [f["num_views"], f["dim"]] if f else None,
            "features_pooling": f["pooling"] if f else None,
            "has_features": f is not None,
        }
        for smp in sorted(samples.get(asset_id, []), key=lambda x: x["sample"]):
            sv = [vs[rank[v]] for v in smp["views"] if v in rank]
            out.append(
                {
                    **base,
                    "sample": smp["sample"],
                    "views": sv,
                    "num_views": len(sv),
                    "points": smp["points"],
                    "num_points": smp["num_points"],
                    "cloud_scale_factor": smp["cloud_scale_factor"],
                    "conf_threshold": smp["conf_threshold"],
                    "features_rows": [rank[v["view"]] for v in sv] if f else None,
                }
            )
    assign_splits(out, cfg)
    return pa.Table.from_pylist(out, schema=SCHEMA)


#: Key of the trainer table's Parquet metadata that records the QA exclusions.
QA_METADATA_KEY = b"volsurf.qa"


def apply_qa(table: pa.Table, qa) -> pa.Table:
    """Drop the assets ``qa`` (:class:`pipeline.card.qa.QaMarks`) excludes; the table's
    schema metadata ``volsurf.qa`` records the file, every excluded asset
    (``qa_excluded``, dropped or not in the table anyway) and its note."""
    import json

    import pyarrow.compute as pc

    excluded = qa.excluded()
    keep = pc.invert(pc.is_in(table.column("asset_id"), value_set=pa.array(sorted(excluded), pa.string())))
    dropped = sorted(set(table.column("asset_id").to_pylist()) & set(excluded))
    out = table.filter(keep)
    meta = {
        "qa_file": qa.path,
        "qa_excluded": [{"asset_id": a, "note": n} for a, n in excluded.items()],
        "qa_dropped": len(dropped),
    }
    return out.replace_schema_metadata({**(out.schema.metadata or {}), QA_METADATA_KEY: json.dumps(meta).encode()})


def export(ds: Dataset, cfg: ExportConfig, require_features: bool = False, qa=None) -> tuple[pa.Table, str]:
    """Write ``dataset.parquet`` atomically; returns the table and its path.

    ``qa``: QA marks (:func:`pipeline.card.qa.load_qa`); their excluded assets are dropped (:func:`apply_qa`).
    """
    table = build(ds, cfg, require_features)
    if qa is not None:
        table = apply_qa(table, qa)
        rows = table.to_pylist()
        assign_splits(rows, cfg)  # exact counts over the assets QA kept
        table = pa.Table.from_pylist(rows, schema=table.schema)
    path = ds.root / EXPORT_FILE
    buf = pa.BufferOutputStream()
    pq.write_table(table, buf)
    art.write_bytes(path, buf.getvalue().to_pybytes())
    return table, str(path)
