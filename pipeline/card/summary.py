"""``card.md`` and its figures: counts per stage and reason, label ranges, the contact sheet and the
rejected gallery (the page itself is :mod:`pipeline.card.browser`)."""

from __future__ import annotations

import collections
import shutil
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from manifests import columns, remote
from manifests import io as mio
from manifests.trainer import load_array
from pipeline.dataset import Dataset
from stages import artifacts as art


def _contact_sheet(
    ds, assets: list[str], labels: dict, views_per: int = 4, thumb=(192, 144)
) -> tuple[Image.Image, list[str]]:
    """The sheet of ``assets``' views, and a problem line for each asset left out of it because a picture
    of it cannot be read (its render pack deleted or cut: ``volsurf validate`` names the row)."""
    from pipeline.card.browser import views_by_asset

    keys = ds.current_keys("render") if "render" in ds.by_name and assets else {}
    views = views_by_asset(ds, assets, keys, ("view", "image"))  # the picked assets' only
    pictures, problems = [], []
    for a in assets:
        vs = sorted(views.get(a) or [], key=lambda v: v["view"])
        if not vs:
            continue
        step = max(1, len(vs) // views_per)
        try:
            pictures.append(
                (a, [Image.fromarray(art.read_image(ds.root / v["image"])) for v in vs[::step][:views_per]])
            )
        except (OSError, ValueError) as exc:
            problems.append(f"{a}: not in the contact sheet ({exc})")
    sheet = Image.new("RGB", (thumb[0] * views_per, max(1, len(pictures)) * thumb[1]), (0, 0, 0))
    d = ImageDraw.Draw(sheet)
    for r, (a, images) in enumerate(pictures):
        for c, im in enumerate(images):
            sheet.paste(im.resize(thumb), (c * thumb[0], r * thumb[1]))
        d.text((4, r * thumb[1] + 4), labels.get(a, a[:8]), fill=(255, 255, 255))
    return sheet, problems


#: Pictures left out that card.md names one by one (the rest are counted).
LEFT_OUT_LISTED = 10


def left_out_lines(problems: list[str], domain: str) -> list[str]:
    """card.md's section on the pictures that could not be drawn (``asset: what (why)`` lines), counted by
    what was left out; none when every picture was drawn."""
    if not problems:
        return []
    counts = collections.Counter(p.split(": ", 1)[1].split(" (", 1)[0] for p in problems)
    return [
        "## Pictures left out",
        "",
        f"{len(problems)} pictures could not be drawn: their artifacts are missing or unreadable "
        f"(`volsurf validate --domain {domain}` lists the rows; rerunning their stage rebuilds them):",
        "",
        *(f"- {what}: {n}" for what, n in sorted(counts.items())),
        "",
        *(f"- `{p}`" for p in problems[:LEFT_OUT_LISTED]),
        *([f"- and {len(problems) - LEFT_OUT_LISTED} more"] if len(problems) > LEFT_OUT_LISTED else []),
        "",
    ]


#: Pictures in the rejected-assets sheet of card.md (the page shows them all).
REJECTED_SHEET_MAX = 24
REJECTED_THUMB = (192, 144)


def _rejected_sheet(folder: Path, grid: list[dict], gallery: list, cols: int = 6) -> Image.Image | None:
    """Pictures of rejected assets ([asset id, card-relative picture]) with their reasons."""
    by = {g["id"]: g for g in grid}
    ids = gallery[:REJECTED_SHEET_MAX]
    if not ids:
        return None
    w, h = REJECTED_THUMB
    rows = (len(ids) + cols - 1) // cols
    sheet = Image.new("RGB", (w * min(cols, len(ids)), rows * (h + 16)), (255, 255, 255))
    d = ImageDraw.Draw(sheet)
    for i, (a, rel) in enumerate(ids):
        x, y = (i % cols) * w, (i // cols) * (h + 16)
        im = Image.open(folder / rel).convert("RGB")
        im.thumbnail(REJECTED_THUMB)
        sheet.paste(im, (x, y))
        g = by[a]
        d.text((x + 3, y + h + 2), f"{g['label']}: {g['reason'] or g['status']}"[:34], fill=(0, 0, 0))
    return sheet


#: Confidence histogram: at most this many points per sample, from at most this many samples.
CONF_HIST_POINTS, CONF_HIST_SAMPLES = 2000, 500


#: The ``samples`` columns the card reads.
SAMPLE_COLUMNS = ("status", "points", "n_views", "dropped_low_conf", "points_raw", "surface_error_p90", "num_points")


def _samples(ds: Dataset) -> list[dict]:
    if "reconstruct" not in ds.by_name or "samples" not in ds.by_name["reconstruct"].tables:
        return []
    rows = ds.table_rows("reconstruct", "samples", SAMPLE_COLUMNS)
    return [x for x in rows if x["status"] == "ok" and x["points"]]


def _confidences(ds: Dataset, samples: list[dict]) -> np.ndarray:
    out = []
    for x in samples[:CONF_HIST_SAMPLES]:
        try:
            c = load_array(ds.root / x["points"])[:, 3]
        except (OSError, ValueError):
            continue
        out.append(np.asarray(c[:: max(1, len(c) // CONF_HIST_POINTS)], float))
    return np.concatenate(out) if out else np.zeros(0)


def _sample_lines(samples: list[dict]) -> list[str]:
    """The card's table of samples per view count: points, low-confidence share, surface error."""
    if not samples:
        return []
    lines = [
        "",
        "| views per sample | samples | points (median) | dropped low-conf (share) | surface error p90 (median) |",
        "|---|---|---|---|---|",
    ]
    for n in sorted({x["n_views"] for x in samples}, reverse=True):
        xs = [x for x in samples if x["n_views"] == n]
        drop = sum(x["dropped_low_conf"] for x in xs) / max(1, sum(x["points_raw"] for x in xs))
        errs = [x["surface_error_p90"] for x in xs if x["surface_error_p90"] is not None]
        err = f"{np.median(errs):.4f}" if errs else "-"
        lines.append(f"| {n} | {len(xs)} | {int(np.median([x['num_points'] for x in xs]))} | {drop:.1%} | {err} |")
    return lines


def group_of(ingest_row: dict, domain: str) -> str:
    """An asset's family (generated corals), else its kit (the source path's first folder), else the domain."""
    if ingest_row.get("family"):
        return ingest_row["family"]
    path = ingest_row.get("source_path") or ""
    return path.split("/", 1)[0] if "/" in path and ingest_row.get("format") != "generated" else domain


def _exposure_lines(ds: Dataset, ingest: dict) -> list[str]:
    """The card's table of saturated views per family/kit (``render.saturated_flag_share`` flags a view)."""
    if "render" not in ds.by_name:
        return []
    rows = ds.current_rows("render", ("status", "views", "exposure", "exposure_scale"))
    rows = {a: r for a, r in rows.items() if r["status"] == "ok" and r.get("views")}
    if not rows:
        return []
    by = _exposure_groups(ds, rows, ingest)
    if not by:
        return []
    total = sum(len(vs) for vs in by.values())
    sat = sum(vs.saturated for vs in by.values())
    lines = [
        "",
        f"Saturated views (more than {ds.domain.stages['render'].saturated_flag_share:.0%} of the object's pixels "
        f"white): {sat} of {total} ({sat / total:.1%}).",
        "",
        "| family / kit | assets | views | saturated views | median saturated share | black views | exposure |",
        "|---|---|---|---|---|---|---|",
    ]
    for g, vs in sorted(by.items()):
        assets = sorted(vs.assets)
        modes = sorted({rows[a].get("exposure") or "paper" for a in assets})
        scales = [rows[a]["exposure_scale"] for a in assets if rows[a].get("exposure_scale") is not None]
        expo = "/".join(modes) + (f" (median scale {np.median(scales):.2f})" if "auto" in modes and scales else "")
        n_sat = vs.saturated
        lines.append(
            f"| {g} | {len(assets)} | {len(vs)} | {n_sat} ({n_sat / len(vs):.1%}) | "
            f"{np.median(np.concatenate(vs.shares)):.1%} | {vs.black} | {expo} |"
        )
    return lines


class _ViewGroup:
    """The views of one family or kit that have a saturated share: their assets, shares and flag counts."""

    def __init__(self):
        self.assets: set[str] = set()
        self.shares: list[np.ndarray] = []
        self.saturated = self.black = self.n = 0

    def __len__(self) -> int:
        return self.n


def _exposure_groups(ds: Dataset, rows: dict, ingest: dict) -> dict[str, _ViewGroup]:
    """The views of the ``rows`` assets that have a saturated share, by family/kit, read in one pass in
    three columns and taken :data:`pipeline.card.browser.PAGE_CHUNK` assets at a time (never all as Python)."""
    import pyarrow.compute as pc

    from pipeline.card.browser import PAGE_CHUNK, view_rows

    cursor = view_rows(ds, ds.current_keys("render"), ("saturated_share", "saturated", "black"))
    ids = sorted(rows)
    by: dict[str, _ViewGroup] = collections.defaultdict(_ViewGroup)
    for lo in range(0, len(ids) if cursor is not None else 0, PAGE_CHUNK):
        t = cursor.take(ids[lo : lo + PAGE_CHUNK])
        if t is None:
            continue
        t = t.filter(pc.is_valid(t.column("saturated_share")))
        for asset, a, n in columns.runs(t.column("asset_id")):
            part = t.slice(a, n)
            g = by[group_of(ingest.get(asset, {}), ds.domain.name)]
            g.assets.add(asset)
            g.n += n
            g.shares.append(part.column("saturated_share").to_numpy())
            g.saturated += sum(bool(x) for x in part.column("saturated").to_pylist())
            g.black += sum(bool(x) for x in part.column("black").to_pylist())
    return by


def write_card(ds: Dataset, status_rows, max_assets: int = 10) -> Path:
    """Write the card of a dataset's domain folder; returns its folder.

    The card is replaced as one unit (:mod:`pipeline.card.swap`): a kill leaves the old card or the new.
    On a bucket the folder returned is the new version's prefix, which ``card/CURRENT`` names
    (:func:`_publish_card`).
    """
    from pipeline.card import swap

    if remote.is_remote(ds.root):  # a bucket has no rename: the card is published as a version
        return _publish_card(ds, status_rows, max_assets)
    final = ds.root / "card"
    work = swap.start(final)
    try:
        _write_into(ds, work, final, status_rows, max_assets)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    swap.finish(work, final)
    return final


def _publish_card(ds: Dataset, status_rows, max_assets: int):
    """The card of a dataset on a bucket: built in this machine's temp folder from the current version's
    files (its pictures and QA marks kept, as :func:`pipeline.card.swap.start` keeps them; a ``qa.json``
    uploaded to ``card/qa.json`` replaces the version's), then published as a new version
    (:func:`manifests.publish.publish`: ``card/CURRENT`` is the commit, written last)."""
    from manifests import publish
    from pipeline.card.qa import QA_FILE

    dest = ds.root / "card"
    work = publish.staging(ds.root, "card") / mio.tmp_name("card")
    work.mkdir()
    try:
        publish.download(dest, work)
        if (dest / QA_FILE).is_file():
            mio.atomic_write_bytes(work / QA_FILE, (dest / QA_FILE).read_bytes())
        _write_into(ds, work, dest, status_rows, max_assets)
        return publish.publish(work, dest)
    finally:
        shutil.rmtree(work, ignore_errors=True)


#: The metrics and ingest columns card.md and its figures read.
METRICS_COLUMNS = ("status", "volume", "area", "volume_rel_diff")
INGEST_COLUMNS = ("family", "shape", "source_path", "format")


def _write_into(ds: Dataset, folder: Path, final: Path, status_rows, max_assets: int) -> None:
    from pipeline.card import plots
    from pipeline.card.browser import write_browser
    from pipeline.card.qa import QA_FILE, load_qa

    qa = load_qa(folder / QA_FILE, ds.domain.name) if (folder / QA_FILE).exists() else None
    page = write_browser(ds, folder, status_rows, qa, list(plots.PLOT_FILES))
    grid = page["grid"]
    metrics = (
        [r for r in ds.current_rows("metrics", METRICS_COLUMNS).values() if r["status"] == "ok"]
        if "metrics" in ds.by_name
        else []
    )
    ingest = ds.current_rows("ingest", INGEST_COLUMNS)
    label = {a: (r.get("family") or r.get("shape") or r.get("source_path") or a[:8]) for a, r in ingest.items()}
    fam = {g["id"]: g["family"] or ds.domain.name for g in grid}  # per family, else per domain
    plots.histograms([{**m, "family": fam.get(m["asset_id"])} for m in metrics], folder / "histograms.png")
    plots.volume_area([{**m, "family": fam.get(m["asset_id"])} for m in metrics], folder / "volume_area.png")
    reasons = collections.Counter(
        (g["stage"], g["reason"] or g["status"]) for g in grid if g["status"] in ("rejected", "failed")
    )
    plots.reasons([(s, r, n) for (s, r), n in reasons.items()], folder / "reasons.png")
    samples = _samples(ds)
    backends = (
        sorted({r["backend"] for r in ds.current_rows("reconstruct", ("backend",)).values() if r.get("backend")})
        if "reconstruct" in ds.by_name
        else []
    )
    plots.confidence(_confidences(ds, samples), ", ".join(backends) or "-", folder / "confidence.png")
    # one asset per label first (families), then the rest
    rendered = (
        [a for a, r in ds.current_rows("render", ("status",)).items() if r["status"] == "ok"]
        if "render" in ds.by_name
        else []
    )
    seen, first, rest = set(), [], []
    for a in sorted(rendered, key=lambda a: (label.get(a, ""), a)):
        (rest if label.get(a) in seen else first).append(a)
        seen.add(label.get(a))
    picked = (first + rest)[:max_assets]
    sheet, left_out = _contact_sheet(ds, picked, label)
    _save(sheet, folder / "contact_sheet.png")
    lines = [
        f"# Dataset card: {ds.domain.name}",
        "",
        f"Folder: `{ds.root}`",
        "",
        "| stage | ok | rejected | failed | pending | stale | top reasons |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in status_rows:
        reasons = ", ".join(f"{k} {v}" for k, v in s.reasons) or ""
        lines.append(
            f"| {s.stage} | {s.ok} | {s.rejected} | {s.failed} | {'?' if s.pending is None else s.pending} | "
            f"{s.stale} | {reasons} |"
        )
    from pipeline.report import census_line

    if census_line(ds):
        lines += ["", f"Source census: {census_line(ds)}."]
    if metrics:
        v = np.array([m["volume"] for m in metrics])
        a = np.array([m["area"] for m in metrics])
        e = np.array([m["volume_rel_diff"] for m in metrics])
        lines += [
            "",
            (
                f"Normalized volume: {v.min():.4g} – {v.max():.4g} (median {np.median(v):.4g}); "
                f"area: {a.min():.4g} – {a.max():.4g}; cross-check error: median {np.median(e):.3%}, "
                f"max {e.max():.3%}."
            ),
        ]
    fams = collections.Counter(label[a] for a in rendered if a in label)
    if fams:
        lines += ["", "Rendered assets by family/shape: " + ", ".join(f"{k} {n}" for k, n in sorted(fams.items()))]
    sizes = {k: v for k, v in artifact_bytes(ds).items() if v[1]}
    if sizes:
        lines += [
            "",
            "Bytes on disk per asset: "
            + ", ".join(f"{k} {t / n / 1e6:.2f} MB" for k, (t, n) in sizes.items())
            + f"; all stages {sum(t / n for t, n in sizes.values()) / 1e6:.2f} MB",
        ]
    lines += _exposure_lines(ds, ingest)
    lines += _sample_lines(samples)
    lines += warning_lines(ds)
    lines += [
        "",
        "Browse every asset: open `index.html` in this folder (a static page, no server).",
        "",
        "![histograms](histograms.png)",
        "",
        "![volume against area](volume_area.png)",
        "",
        "![point confidence](confidence.png)",
        "",
        "![reject reasons](reasons.png)",
        "",
        "![contact sheet](contact_sheet.png)",
        "",
    ]
    sheet = _rejected_sheet(folder, grid, page["gallery"])
    if sheet is not None:
        _save(sheet, folder / "rejected.png")
        n = len(page["gallery"])
        more = f"; the first {REJECTED_SHEET_MAX} here, all on the page" if n > REJECTED_SHEET_MAX else ""
        if page["gallery_deferred"]:
            more += f"; {page['gallery_deferred']} more are drawn by the next `volsurf card`"
        if page["gallery_given_up"]:
            more += f"; {len(page['gallery_given_up'])} source meshes crashed or hung the renderer and have none"
        lines += [
            "## Rejected and failed assets",
            "",
            f"{n} with a picture (the source mesh where the render stage never ran){more}:",
            "",
            "![rejected assets](rejected.png)",
            "",
        ]
    else:
        (folder / "rejected.png").unlink(missing_ok=True)
    lines += left_out_lines(page["problems"] + left_out, ds.domain.name)
    if qa is not None:
        ex = qa.excluded()
        lines += [
            "## QA marks",
            "",
            (
                f"`qa.json`: {len(ex)} excluded of {len(qa.marks)} marked "
                f"(`volsurf export --qa {final / 'qa.json'}` drops them)."
            ),
            "",
        ]
        if ex:
            lines += ["| asset | name | note |", "|---|---|---|"]
            lines += [f"| {a} | {label.get(a, '')} | {n.replace('|', '/')} |" for a, n in ex.items()]
            lines.append("")
    mio.atomic_write_text(folder / "card.md", "\n".join(lines))


def _save(img: Image.Image, path: Path) -> None:
    import io

    buf = io.BytesIO()
    img.save(buf, format="PNG")
    mio.atomic_write_bytes(path, buf.getvalue())


#: Rows whose warnings the card quotes (the first line of each), the rest counted.
WARNINGS_QUOTED = 10


def warning_lines(ds: Dataset) -> list[str]:
    """The card's ``## Warnings`` section: rows with ``warnings`` per stage and status, the first few quoted."""
    counts: collections.Counter = collections.Counter()
    quoted = []
    for st in ds.stages:
        for a, r in sorted(ds.current_rows(st.name, ("status", "warnings")).items()):
            if r.get("warnings"):
                counts[(st.name, r["status"])] += 1
                if len(quoted) < WARNINGS_QUOTED:
                    first = r["warnings"][0].splitlines()[0][:160].replace("|", "/")
                    quoted.append(f"| {st.name} | {a[:12]} | {r['status']} | {first} |")
    if not counts:
        return []
    return [
        "",
        "## Warnings",
        "",
        "Rows with warnings (the `warnings` column): "
        + ", ".join(f"{s} {status} {n}" for (s, status), n in sorted(counts.items())),
        "",
        "| stage | asset | status | first warning |",
        "|---|---|---|---|",
        *quoted,
        "",
    ]


def artifact_bytes(ds: Dataset) -> dict[str, tuple[int, int]]:
    """Per stage: (bytes on disk of the current ok rows' artifact folders, number of those assets); the
    manifests read in three columns, the artifact lists never turned into Python."""
    import pyarrow.compute as pc

    from manifests import store
    from manifests.schemas import STATUS_OK

    out = {}
    for st in ds.stages:
        total, n = 0, 0
        table = mio.read_stage(ds.manifest_dir(st.name), st.schema, ("status", "artifacts"))
        if table is not None:
            listed = pc.fill_null(pc.greater(pc.list_value_length(table.column("artifacts")), 0), False)
            ok = pc.and_(pc.fill_null(pc.equal(table.column("status"), STATUS_OK), False), listed)
            for asset_id in table.filter(ok).column("asset_id").to_pylist():
                total += store.asset_bytes(ds.asset_dir(st.name, asset_id))
                n += 1
        out[st.name] = (total, n)
    return out
