"""``card/index.html``: a static dataset browser written by ``volsurf card``.

No server and no network: the page opens from the file system (``file://``).
Browsers refuse ``fetch()`` of local files there, so every data file is a
script that hands its payload to the page (``VOLSURF_DATA(kind, key, data)``),
loaded on demand by inserting a ``<script>`` tag:

::

    card/index.html                 the page (plain JS and CSS from pipeline/card/browser_assets/)
    card/assets/app.js, style.css
    card/data/summary.js            counts per stage and reason, plots, columns, facets, QA marks
    card/data/rows-NNNN.js          the grid's rows, CHUNK_ROWS per file, in id order
    card/data/asset/<id>.js         one asset: every stage row, views with cameras, pictures
    card/thumbs/<id>.jpg            view 0 with its mask outline (lazy-loaded by the grid)
    card/points/<id>.png            the point cloud projected on three planes, coloured by confidence
    card/gallery/<id>.png           the source mesh, for assets the render stage never drew

Views and masks are not copied: the asset page links ``../artifacts/...``,
so the card folder must stay inside its domain folder (a packed render, which
a page cannot open, carries some of its views inline: ``pictures.inline_views``). Pictures are made
once per stage key (``.cache.json``), so a second ``volsurf card`` on a
large dataset redraws only what changed.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path

import numpy as np

from manifests import columns as colmod
from manifests import io as mio
from manifests import store, stream
from manifests.schemas import STATUS_FAILED, STATUS_OK, STATUS_REJECTED, table_schema
from pipeline.card.pictures import Pictures, _png, inline_views

ASSETS_SRC = Path(__file__).resolve().parent / "browser_assets"
#: Rows per data chunk; the first chunk alone draws the first grid page.
CHUNK_ROWS = 1000
#: Grid cells per page.
PAGE_SIZE = 48

#: The grid's columns: (key, title, kind); kind "num" sorts numerically.
GRID_COLUMNS = [
    ("id", "asset", "str"),
    ("label", "name", "str"),
    ("family", "family", "str"),
    ("domain", "domain", "str"),
    ("status", "status", "str"),
    ("stage", "stopped at", "str"),
    ("reason", "reason", "str"),
    ("volume", "volume", "num"),
    ("area", "area", "num"),
    ("xerr", "cross-check", "num"),
    ("tier", "tier", "str"),
    ("sheet", "sheets", "num"),
    ("views", "views", "num"),
    ("bad", "bad", "num"),
    ("saturated", "saturated", "num"),
    ("thumb", "thumbnail", "str"),
    ("stages", "stages", "list"),
]


def _jsonable(v):
    if isinstance(v, (dt.datetime, dt.date)):
        return v.isoformat()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (np.floating, np.integer)):
        return _jsonable(v.item())
    if isinstance(v, bytes):
        return f"<{len(v)} bytes>"
    return v


def data_script(kind: str, key, payload) -> str:
    """The text of a data file: a call handing ``payload`` to the page."""
    body = json.dumps(_jsonable(payload), separators=(",", ":"), ensure_ascii=True)
    # a "</script>" inside a string must not end an inline script (defensive: files are loaded by src)
    body = body.replace("</", "<\\/")
    return f"VOLSURF_DATA({json.dumps(kind)},{json.dumps(key)},{body});\n"


def read_data(path: Path) -> tuple:
    """(kind, key, payload) of a data file written by :func:`write_data`."""
    text = Path(path).read_text().rstrip()
    head = "VOLSURF_DATA("
    if not (text.startswith(head) and text.endswith(");")):
        raise ValueError(f"{path}: not a card data file")
    body = text[len(head) : -2]
    dec = json.JSONDecoder()
    kind, i = dec.raw_decode(body)
    key, j = dec.raw_decode(body, i + 1)
    payload, _ = dec.raw_decode(body, j + 1)
    return kind, key, payload


def write_data(folder: Path, rel: str, kind: str, key, payload) -> None:
    mio.atomic_write_text(folder / "data" / rel, data_script(kind, key, payload))


def _label(ing: dict | None, asset_id: str) -> str:
    if not ing:
        return asset_id[:8]
    src = ing.get("source_path")
    return ing.get("family") or ing.get("shape") or (Path(src).name if src else None) or asset_id[:8]


def overall(stage_rows: list[tuple[str, dict | None]]) -> tuple[str, str | None, str | None, str | None]:
    """(status, stage, reason, error): the first stage that is not ok, or ok.

    Stages without any row for the asset after its last ok stage make it
    ``pending`` there.
    """
    for name, row in stage_rows:
        if row is None:
            return "pending", name, None, None
        if row["status"] != STATUS_OK:
            return row["status"], name, row.get("reason"), row.get("error")
    return STATUS_OK, stage_rows[-1][0] if stage_rows else None, None, None


def _ok(row: dict | None) -> bool:
    return row is not None and row["status"] == STATUS_OK


#: Each stage's columns the grid and the pictures read (with ``asset_id``, ``status``, ``reason`` and ``key``):
#: the card holds only these of every asset at once; an asset's page reads its rows whole, a chunk at a time.
GRID_STAGE_COLUMNS = {
    "ingest": ("family", "shape", "source_path"),
    "metrics": ("volume", "area", "volume_rel_diff", "watertight_tier"),
    "watertight": ("tier", "sheet_area_share"),
    "render": ("views_bad", "views_saturated"),
    "reconstruct": ("artifacts",),
}
#: Assets whose stage rows and views are held (as pyarrow; an asset's as Python when its page is written),
#: and their pages written, at a time; each table is read once, in asset order (:mod:`manifests.stream`).
PAGE_CHUNK = 4096


def collect(ds) -> tuple[list[str], list[dict], dict[str, dict], dict]:
    """(stage names, grid rows in id order, stage rows by asset, the render keys) of a domain folder.

    The stage rows hold :data:`GRID_STAGE_COLUMNS` only (the rows a ``Stage.applies_to`` judges: whole); the
    grid's ``views`` (how many) and ``thumb`` are filled by :func:`write_browser`, a chunk of assets at a
    time. Stages with no manifest at all (never run) are left out.
    """
    judged = set().union(*(ds._judged(s.name) for s in ds.stages))
    rows = {
        st.name: ds.current_rows(
            st.name,
            None if st.name in judged else ("status", "reason", "key", *GRID_STAGE_COLUMNS.get(st.name, ())),
        )
        for st in ds.stages
    }
    stages = [s for s in rows if rows[s]]
    ids = sorted({a for s in stages for a in rows[s]})
    grid, by_asset = [], {}
    for a in ids:
        per = {s: rows[s].get(a) for s in stages}
        by_asset[a] = per
        status, stage, reason, _ = overall([(s, r) for s, r in per.items() if ds.applies_to(s, a, rows)])
        ing, m, w, r = per.get("ingest"), per.get("metrics"), per.get("watertight"), per.get("render")
        grid.append(
            {
                "id": a,
                "label": _label(ing, a),
                "family": (ing or {}).get("family") or (ing or {}).get("shape") or "",
                "domain": ds.domain.name,
                "status": status,
                "stage": stage,
                "reason": reason,
                "volume": m.get("volume") if _ok(m) else None,
                "area": m.get("area") if _ok(m) else None,
                "xerr": m.get("volume_rel_diff") if _ok(m) else None,
                "tier": (w or {}).get("tier") or (m or {}).get("watertight_tier"),
                "sheet": (w or {}).get("sheet_area_share"),
                "views": None,
                "bad": r.get("views_bad") if _ok(r) else None,
                "saturated": r.get("views_saturated") if _ok(r) else None,
                "thumb": None,
                "stages": [
                    [(per[s] or {}).get("status", "pending")[:1] if per[s] else "-", (per[s] or {}).get("reason")]
                    for s in stages
                ],
            }
        )
    keys = ds.current_keys("render") if rows.get("render") else {}
    return stages, grid, by_asset, keys


def views_by_asset(ds, assets: list[str], keys: dict, columns=None) -> dict[str, list[dict]]:
    """The current ``views`` rows of ``assets`` (``columns``: only those), by asset, sorted by view."""
    views = _views(ds, assets, keys, columns)
    return {a: vs for a in assets if (vs := _sorted_views(views, a))}


def view_rows(ds, keys: dict, columns=None) -> stream.AssetCursor | None:
    """The current ``views`` rows (``columns``: only those, and ``asset_id``) in asset order, read in one pass
    and handed out a run of assets at a time; None when no render row is ok."""
    if not keys:
        return None
    st = ds.by_name["render"]
    schema = table_schema(st.tables["views"])
    return stream.table_rows(ds.table_dir("views"), schema, keys, st.table_key("views"), columns)


def _by_asset(cursor: stream.AssetCursor | None, assets: list[str]) -> colmod.ByAsset:
    return colmod.ByAsset(None if cursor is None else cursor.take(assets))


def _views(ds, assets: list[str], keys: dict, columns=None) -> colmod.ByAsset:
    """The current ``views`` rows of ``assets`` as pyarrow, by asset (turned into Python one asset at a time)."""
    import pyarrow as pa

    if not keys or not assets:
        return colmod.ByAsset(None)
    return colmod.ByAsset(ds.current_table("render", "views", columns, pa.array(assets, pa.string()), keys))


def _sorted_views(views: colmod.ByAsset, asset_id: str) -> list[dict]:
    return sorted(views.rows(asset_id), key=lambda v: v["view"])


# ------------------------------------------------------------------ writing
def copy_assets(folder: Path) -> None:
    """The page and its static files (app.js, style.css) into ``folder``."""
    (folder / "assets").mkdir(parents=True, exist_ok=True)
    for src in ASSETS_SRC.iterdir():
        if src.name == "index.html":
            mio.atomic_write_bytes(folder / "index.html", src.read_bytes())
        elif src.is_file():
            mio.atomic_write_bytes(folder / "assets" / src.name, src.read_bytes())


def write_rows(folder: Path, grid: list[dict]) -> int:
    """Grid rows as compact arrays in CHUNK_ROWS chunks; returns the number of chunks."""
    keys = [c[0] for c in GRID_COLUMNS]
    chunks = max(1, math.ceil(len(grid) / CHUNK_ROWS))
    for i in range(chunks):
        part = [[r.get(k) for k in keys] for r in grid[i * CHUNK_ROWS : (i + 1) * CHUNK_ROWS]]
        write_data(folder, f"rows-{i:04d}.js", "rows", i, part)
    for old in (folder / "data").glob("rows-*.js"):
        if int(old.stem.split("-")[1]) >= chunks:
            old.unlink()
    return chunks


def write_summary(folder: Path, summary: dict) -> None:
    base = {
        "columns": [{"key": k, "title": t, "kind": kind} for k, t, kind in GRID_COLUMNS],
        "page_size": PAGE_SIZE,
        "chunk_rows": CHUNK_ROWS,
    }
    write_data(folder, "summary.js", "summary", None, base | summary)


def _rel(path: str | None) -> str | None:
    """A domain-relative artifact path as seen from the card folder (``card/`` sits in the domain folder)."""
    return None if not path else "../" + path


def asset_detail(asset_id: str, label: str, per: dict, views: list[dict], pictures: dict) -> dict:
    """One asset's page data: every stage row, its views with cameras and flags, its pictures."""
    status, stage, reason, error = overall(list(per.items()))
    vs = []
    for v in views:
        vs.append(
            {
                k: v.get(k)
                for k in (
                    "view",
                    "K",
                    "c2w",
                    "position",
                    "quaternion",
                    "distance",
                    "azimuth_deg",
                    "elevation_deg",
                    "fov_deg",
                    "width",
                    "height",
                    "shift_px",
                    "coverage",
                    "empty",
                    "clipped",
                    "black",
                    "saturated_share",
                    "black_share",
                    "saturated",
                    "exposure_scale",
                )
            }
            | {"image": _rel(v.get("image")), "mask": _rel(v.get("mask")), "depth": _rel(v.get("depth"))}
        )
    return {
        "id": asset_id,
        "label": label,
        "status": status,
        "stage": stage,
        "reason": reason,
        "error": error,
        "rows": {s: r for s, r in per.items()},
        "views": vs,
        **pictures,
    }


def _stage_rows(ds, stage: str, cursor: stream.AssetCursor, assets: list[str]) -> dict[str, dict]:
    """:meth:`pipeline.dataset.Dataset.current_rows` of ``assets`` (every column), from the stage's cursor."""
    t = cursor.take(assets)
    if t is None:
        return {}
    ds._bind(stage, t)
    return {r["asset_id"]: r for r in t.to_pylist()}


def write_browser(ds, folder: Path, status_rows, qa, plots: list[str], extra: dict | None = None) -> dict:
    """Write ``index.html`` and its data into ``folder``; returns what it wrote (counts, gallery ids).

    Memory: the grid and :data:`GRID_STAGE_COLUMNS` of every asset; the views and the whole stage rows
    of :data:`PAGE_CHUNK` assets at a time, each table read in one pass in asset order
    (:mod:`manifests.stream`: its selection columns, then a batch and a window at a time).
    """
    stages, grid, by_asset, keys = collect(ds)
    pics = Pictures(ds, folder)
    gallery_ids = []
    cursor = view_rows(ds, keys, ("view", "image", "mask"))
    for lo in range(0, len(grid), PAGE_CHUNK):
        chunk = grid[lo : lo + PAGE_CHUNK]
        views = _by_asset(cursor, [g["id"] for g in chunk])
        for g in chunk:
            a, per = g["id"], by_asset[g["id"]]
            r = per.get("render")
            g["views"] = views.count(a) if _ok(r) else None
            if r is not None and r["status"] == STATUS_OK and views.count(a):
                g["thumb"] = pics.thumb(a, r, _sorted_views(views, a))
            else:
                g["thumb"] = pics.gallery(a, per.get("ingest"))
            if g["status"] in (STATUS_REJECTED, STATUS_FAILED):
                gallery_ids.append(a)
    gal = pics.render_gallery()
    for g in grid:
        if g["thumb"] and not (folder / g["thumb"]).exists():
            g["thumb"] = None
    cursor = view_rows(ds, keys)
    rows = {s: stream.stage_rows(ds.manifest_dir(s), ds.by_name[s].schema) for s in stages}
    for lo in range(0, len(grid), PAGE_CHUNK):
        chunk = grid[lo : lo + PAGE_CHUNK]
        ids = [g["id"] for g in chunk]
        whole = {s: _stage_rows(ds, s, rows[s], ids) for s in stages}
        views = _by_asset(cursor, ids)
        for g in chunk:
            a = g["id"]
            per = {s: whole[s].get(a) for s in stages}
            rc = per.get("reconstruct")
            pictures = {"thumb": g["thumb"], "gallery": None, "points": None}
            if g["thumb"] and g["thumb"].startswith("gallery/"):
                pictures["gallery"] = g["thumb"]
            if rc is not None and rc["status"] == STATUS_OK:
                pictures["points"] = pics.points(a, rc)
            detail = asset_detail(a, g["label"], per, _sorted_views(views, a), pictures)
            if store.is_pack(store.pack_path(ds.asset_dir("render", a))):
                inline_views(ds.root, detail["views"])
            write_data(folder, f"asset/{a}.js", "asset", a, detail)
        whole = views = None
    pics.save()
    thumbs = {g["id"]: g["thumb"] for g in grid}
    chunks = write_rows(folder, grid)
    reasons = {}
    for s in stages:
        for g in grid:
            if g["stage"] == s and g["status"] in (STATUS_REJECTED, STATUS_FAILED):
                k = f"{s}: {g['reason'] or g['status']}"  # the page's reason filter matches on this
                reasons[k] = reasons.get(k, 0) + 1
    now = dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds")
    summary = {
        "domain": ds.domain.name,
        "root": str(ds.root),
        "generated_at": now,
        "n_assets": len(grid),
        "chunks": chunks,
        "stages": stages,
        "status": [
            {
                "stage": s.stage,
                "ok": s.ok,
                "rejected": s.rejected,
                "failed": s.failed,
                "pending": s.pending,
                "stale": s.stale,
                "reasons": s.reasons,
            }
            for s in status_rows
        ],
        "reasons": sorted(reasons.items(), key=lambda kv: -kv[1]),
        "families": sorted({g["family"] for g in grid if g["family"]}),
        "statuses": sorted({g["status"] for g in grid}),
        "plots": plots,
        "gallery": [[a, thumbs[a]] for a in gallery_ids if thumbs[a]],
        "qa": qa.to_json() if qa is not None else None,
    } | (extra or {})
    write_summary(folder, summary)
    copy_assets(folder)
    return {
        "assets": len(grid),
        "chunks": chunks,
        "gallery": summary["gallery"],
        "gallery_given_up": gal["given_up"],
        "gallery_deferred": pics.gallery_deferred,
        "problems": pics.problems,
        "grid": grid,
    }


def write_synthetic(folder: Path, n: int, seed: int = 0) -> None:
    """A card of ``n`` made-up assets (rows and tiny thumbnails only), for the browser benchmark."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    fams = ["brain", "tube", "star", "table", "tree"]
    reasons = [None] * 8 + ["flat", "crosscheck_mismatch"]
    grid = []
    (folder / "thumbs").mkdir(parents=True, exist_ok=True)
    for i in range(n):
        a = f"{i:020x}"
        rel = f"thumbs/{a}.jpg"
        c = tuple(int(x) for x in rng.integers(0, 255, 3))
        (folder / rel).write_bytes(_png(Image.new("RGB", (32, 24), c), "JPEG", quality=60))
        reason = reasons[int(rng.integers(len(reasons)))]
        grid.append(
            {
                "id": a,
                "label": fams[i % 5],
                "family": fams[i % 5],
                "domain": "synthetic",
                "status": "rejected" if reason else "ok",
                "stage": "watertight" if reason else "reconstruct",
                "reason": reason,
                "volume": float(rng.uniform(0.01, 0.5)),
                "area": float(rng.uniform(0.5, 3)),
                "xerr": float(10 ** rng.uniform(-5, -1)),
                "tier": "closed",
                "sheet": 0.0,
                "views": 40,
                "bad": 0,
                "saturated": int(rng.integers(0, 3)),
                "thumb": rel,
                "stages": [["o", None]] * 6,
            }
        )
    chunks = write_rows(folder, grid)
    write_summary(
        folder,
        {
            "domain": "synthetic",
            "root": str(folder),
            "n_assets": n,
            "chunks": chunks,
            "stages": ["ingest", "watertight", "normalize", "metrics", "render", "reconstruct"],
            "status": [],
            "reasons": [],
            "families": fams,
            "statuses": ["ok", "rejected"],
            "plots": [],
            "gallery": [],
            "qa": None,
        },
    )
    copy_assets(folder)
