"""``volsurf card``: a dataset card in ``<domain>/card/`` so a user sees the data.

* ``card.md`` — counts per stage and reason, ranges of the labels.
* ``histograms.png`` — normalized volume, normalized area, cross-check error.
* ``contact_sheet.png`` — a few views of a few assets (one per family first).

Drawn with Pillow (already a dependency) rather than matplotlib.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from manifests import io as mio
from pipeline.dataset import Dataset
from stages import artifacts as art

HIST_W, HIST_H, BINS = 360, 240, 24


def _histogram(values: list[float], title: str) -> Image.Image:
    img = Image.new("RGB", (HIST_W, HIST_H), (255, 255, 255))
    d = ImageDraw.Draw(img)
    d.text((8, 6), f"{title} (n={len(values)})", fill=(0, 0, 0))
    vals = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if len(vals) == 0:
        d.text((8, 30), "no data", fill=(120, 0, 0))
        return img
    lo, hi = float(vals.min()), float(vals.max())
    if hi <= lo:
        hi = lo + 1e-9
    counts, edges = np.histogram(vals, bins=BINS, range=(lo, hi))
    x0, y0, x1, y1 = 30, 26, HIST_W - 10, HIST_H - 30
    bw = (x1 - x0) / BINS
    top = max(counts.max(), 1)
    for i, c in enumerate(counts):
        h = (y1 - y0) * c / top
        d.rectangle([x0 + i * bw + 1, y1 - h, x0 + (i + 1) * bw - 1, y1], fill=(70, 120, 180))
    d.line([x0, y1, x1, y1], fill=(0, 0, 0))
    d.text((x0, y1 + 6), f"{lo:.4g}", fill=(0, 0, 0))
    d.text((x1 - 60, y1 + 6), f"{hi:.4g}", fill=(0, 0, 0))
    d.text((4, y0), str(int(top)), fill=(0, 0, 0))
    return img


def _contact_sheet(ds, assets: list[str], labels: dict, views_per: int = 4, thumb=(192, 144)) -> Image.Image:
    views = collections.defaultdict(list)
    for v in ds.table_rows("render", "views"):
        views[v["asset_id"]].append(v)
    rows = [a for a in assets if views.get(a)]
    sheet = Image.new("RGB", (thumb[0] * views_per, max(1, len(rows)) * thumb[1]), (0, 0, 0))
    d = ImageDraw.Draw(sheet)
    for r, a in enumerate(rows):
        vs = sorted(views[a], key=lambda v: v["view"])
        step = max(1, len(vs) // views_per)
        for c, v in enumerate(vs[::step][:views_per]):
            im = Image.fromarray(art.read_image(ds.root / v["image"])).resize(thumb)
            sheet.paste(im, (c * thumb[0], r * thumb[1]))
        d.text((4, r * thumb[1] + 4), labels.get(a, a[:8]), fill=(255, 255, 255))
    return sheet


def write_card(ds: Dataset, status_rows, max_assets: int = 10) -> Path:
    """Write the card of a dataset's domain folder; returns its folder."""
    folder = ds.root / "card"
    folder.mkdir(parents=True, exist_ok=True)
    metrics = [r for r in ds.current_rows("metrics").values() if r["status"] == "ok"] if "metrics" in ds.by_name else []
    ingest = ds.current_rows("ingest")
    label = {a: (r.get("family") or r.get("shape") or r.get("source_path") or a[:8]) for a, r in ingest.items()}
    hist = Image.new("RGB", (HIST_W * 3, HIST_H), (255, 255, 255))
    for i, (key, title) in enumerate((("volume", "normalized volume"), ("area", "normalized area"),
                                      ("volume_rel_diff", "cross-check |V_ray - V| / V"))):
        hist.paste(_histogram([m[key] for m in metrics], title), (i * HIST_W, 0))
    _save(hist, folder / "histograms.png")
    # one asset per label first (families), then the rest
    rendered = [a for a, r in ds.current_rows("render").items() if r["status"] == "ok"] if "render" in ds.by_name else []
    seen, first, rest = set(), [], []
    for a in sorted(rendered, key=lambda a: (label.get(a, ""), a)):
        (rest if label.get(a) in seen else first).append(a)
        seen.add(label.get(a))
    picked = (first + rest)[:max_assets]
    _save(_contact_sheet(ds, picked, label), folder / "contact_sheet.png")
    lines = [f"# Dataset card: {ds.domain.name}", "", f"Folder: `{ds.root}`", "",
             "| stage | ok | rejected | failed | pending | stale | top reasons |", "|---|---|---|---|---|---|---|"]
    for s in status_rows:
        reasons = ", ".join(f"{k} {v}" for k, v in s.reasons) or ""
        lines.append(f"| {s.stage} | {s.ok} | {s.rejected} | {s.failed} | {'?' if s.pending is None else s.pending} | {s.stale} | {reasons} |")
    if metrics:
        v = np.array([m["volume"] for m in metrics])
        a = np.array([m["area"] for m in metrics])
        e = np.array([m["volume_rel_diff"] for m in metrics])
        lines += ["", f"Normalized volume: {v.min():.4g} – {v.max():.4g} (median {np.median(v):.4g}); "
                  f"area: {a.min():.4g} – {a.max():.4g}; cross-check error: median {np.median(e):.3%}, max {e.max():.3%}."]
    fams = collections.Counter(label[a] for a in rendered if a in label)
    if fams:
        lines += ["", "Rendered assets by family/shape: " + ", ".join(f"{k} {n}" for k, n in sorted(fams.items()))]
    lines += ["", "![histograms](histograms.png)", "", "![contact sheet](contact_sheet.png)", ""]
    mio.atomic_write_text(folder / "card.md", "\n".join(lines))
    return folder


def _save(img: Image.Image, path: Path) -> None:
    import io

    buf = io.BytesIO()
    img.save(buf, format="PNG")
    mio.atomic_write_bytes(path, buf.getvalue())
