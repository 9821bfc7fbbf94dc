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

from manifests import columns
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
    _check_group_by(cfg)
    groups: dict[str, str | None] = {}
    for r in rows:
        g = r.get(cfg.group_by) if cfg.group_by else None
        groups[r["asset_id"]] = None if g is None else str(g)
    split = splits.assign(groups, cfg.shares, cfg.split_seed)
    for r in rows:
        r["split"] = split[r["asset_id"]]


def _check_group_by(cfg: ExportConfig) -> None:
    if cfg.group_by and cfg.group_by not in SCHEMA.names:
        raise splits.SplitError(
            f"export.group_by = {cfg.group_by!r} is not a trainer-table column: {', '.join(SCHEMA.names)}"
        )


def with_splits(table: pa.Table, cfg: ExportConfig) -> pa.Table:
    """``table`` with its ``split`` column set as :func:`assign_splits` sets it on its rows, from the
    ``asset_id`` and ``cfg.group_by`` columns alone (the rows are never turned into Python)."""
    _check_group_by(cfg)
    ids = table.column("asset_id").to_pylist()
    values = table.column(cfg.group_by).to_pylist() if cfg.group_by else [None] * len(ids)
    groups = {a: None if g is None else str(g) for a, g in zip(ids, values, strict=True)}
    split = splits.assign(groups, cfg.shares, cfg.split_seed)
    col = pa.array([split[a] for a in ids], SCHEMA.field("split").type)
    return table.set_column(table.schema.get_field_index("split"), table.schema.field("split"), col)


#: Each stage's columns the trainer table takes (:meth:`Dataset.chained_rows` keeps these alone).
STAGE_COLUMNS = {
    **{stage: tuple(c for s, c, _ in FROM_STAGES if s == stage) for stage, _, _ in FROM_STAGES},
    "render": ("frame",),
    "reconstruct": ("backend", "cloud_scale"),
    "features": ("artifacts", "num_views", "dim", "pooling"),
}
#: The ``samples`` columns a trainer row takes.
SAMPLE_COLUMNS = ("sample", "views", "points", "num_points", "cloud_scale_factor", "conf_threshold", "status")
#: Assets whose rows are built as Python at a time (then a pyarrow table each).
BUILD_BATCH = 512
#: Assets whose ``views`` and ``samples`` rows are read at a time (each chunk reads those tables again).
TABLE_CHUNK = 8192


def build(ds: Dataset, cfg: ExportConfig, require_features: bool = False) -> pa.Table:
    """The trainer table from a dataset's current manifests.

    Memory: the stages' rows in :data:`STAGE_COLUMNS` only, the ``views`` and ``samples`` rows of
    :data:`TABLE_CHUNK` assets at a time as pyarrow, and the trainer rows of :data:`BUILD_BATCH` assets at a
    time as Python; then the table itself.
    """
    _check_group_by(cfg)
    # the latest ok row of each stage, artifacts in place, whose parent_key is
    # the key of the latest ok row upstream: a chain made in one piece, whatever
    # --set flags made it (a stage re-run upstream without its downstream breaks
    # the chain, and the asset is left out until the downstream is re-run)
    cur = ds.chained_rows(STAGE_COLUMNS)
    keys = {s: ds.current_keys(s) for s in ("render", "reconstruct")}
    chunks, out = [], []
    order = sorted(cur["reconstruct"])
    for k, asset_id in enumerate(order):
        if k % TABLE_CHUNK == 0:  # the views and samples of the next TABLE_CHUNK assets
            ids = pa.array(order[k : k + TABLE_CHUNK], pa.string())
            views = columns.ByAsset(ds.current_table("render", "views", VIEW_TYPE.names, ids, keys["render"]))
            samples = columns.ByAsset(
                ds.current_table("reconstruct", "samples", SAMPLE_COLUMNS, ids, keys["reconstruct"])
            )
        if not all(asset_id in cur[s] for s in ("metrics", "render")):
            continue
        i, m, n = cur["ingest"].get(asset_id, {}), cur["metrics"][asset_id], cur["normalize"][asset_id]
        rc = cur["reconstruct"][asset_id]
        f = cur.get("features", {}).get(asset_id)
        if require_features and f is None:
            continue
        if _too_uncertain(m, cfg.max_label_uncertainty):
            continue
        vs = sorted(({k: v[k] for k in VIEW_TYPE.names} for v in views.rows(asset_id)), key=lambda x: x["view"])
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
        ok = [x for x in samples.rows(asset_id) if x["status"] == "ok"]
        for smp in sorted(ok, key=lambda x: x["sample"]):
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
        if len(out) >= BUILD_BATCH:
            chunks.append(pa.Table.from_pylist(out, schema=SCHEMA))
            out = []
    chunks.append(pa.Table.from_pylist(out, schema=SCHEMA))
    views = samples = cur = out = keys = None
    return with_splits(pa.concat_tables(chunks).combine_chunks(), cfg)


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
        table = with_splits(table, cfg)  # exact counts over the assets QA kept
    path = ds.root / EXPORT_FILE
    buf = pa.BufferOutputStream()
    pq.write_table(table, buf)
    art.write_bytes(path, buf.getvalue().to_pybytes())
    return table, str(path)
