"""The dataset card: view quality flags, matplotlib figures, the page's data, the gallery, QA marks and export --qa."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from card_data import GOOD, card_copy, cli_args, data_payload
from PIL import Image
from typer.testing import CliRunner

from pipeline.card import browser, plots
from pipeline.card.qa import QA_FILE, QaError, load_qa
from pipeline.cli import app
from pipeline.export import QA_METADATA_KEY
from stages.render import SATURATED_VIEW_SHARE, view_flags

cli = CliRunner()


def test_view_flags_count_saturated_and_black_pixels_inside_the_mask():
    rgb = np.full((10, 10, 3), 128, np.uint8)
    mask = np.zeros((10, 10), bool)
    mask[:5] = True  # 50 pixels inside
    rgb[0, :4] = 255  # 4 white inside
    rgb[1, :2] = (255, 255, 254)  # not white in all channels
    rgb[2, :3] = 0  # 3 black inside
    rgb[9, :] = 255  # white outside the mask: not counted
    f = view_flags(rgb, mask, 0.002)
    assert f["saturated_share"] == pytest.approx(4 / 50) and f["black_share"] == pytest.approx(3 / 50)
    assert f["saturated"] == (4 / 50 > SATURATED_VIEW_SHARE)
    assert view_flags(rgb, mask, 0.002, saturated_flag_share=0.1)["saturated"] is False
    empty = view_flags(rgb, np.zeros((10, 10), bool), 0.002)
    assert empty["saturated_share"] == 0.0 and empty["black_share"] == 0.0 and not empty["saturated"]


def test_render_rows_carry_view_flags(tiny_dataset):
    runner = tiny_dataset[0]
    views = runner.table_rows("render", "views")
    assert views and all(0 <= v["saturated_share"] <= 1 and 0 <= v["black_share"] <= 1 for v in views)
    for a, r in runner.current_rows("render").items():
        mine = [v for v in views if v["asset_id"] == a]
        assert r["views_saturated"] == sum(v["saturated"] for v in mine)


def _nonblank(path, min_std=8.0):
    a = np.asarray(Image.open(path).convert("RGB"), np.float32)
    return a.std() > min_std


def test_plots_are_drawn_with_axes(tmp_path):
    rows = [
        {"family": f, "volume": v, "area": 3 * v ** (2 / 3) + 0.2, "volume_rel_diff": e}
        for f, v, e in zip("aabbc", (0.1, 0.2, 0.3, 0.4, 0.5), (0.0, 1e-5, 1e-4, 1e-3, 2e-2), strict=False)
    ]
    plots.histograms(rows, tmp_path / "h.png")
    plots.volume_area(rows, tmp_path / "va.png")
    plots.reasons([("watertight", "flat", 3), ("ingest", "no_faces", 1)], tmp_path / "r.png")
    plots.reasons([], tmp_path / "r0.png")
    plots.histograms([], tmp_path / "h0.png")
    for n in ("h", "va", "r", "r0", "h0"):
        img = Image.open(tmp_path / f"{n}.png")
        assert img.width >= 400 and _nonblank(tmp_path / f"{n}.png", 3.0), n
    fc = plots.family_colors(["b", "a", "b"])
    assert list(fc) == ["a", "b"] and fc == plots.family_colors(["a", "b"])


def test_card_writes_page_data_and_pictures(tiny_dataset, tiny_card):
    runner = tiny_dataset[0]
    folder = tiny_card
    for name in ("index.html", "assets/app.js", "assets/style.css", "card.md", "rejected.png", *plots.PLOT_FILES):
        assert (folder / name).exists(), name
    html = (folder / "index.html").read_text()
    assert "http://" not in html and "https://" not in html  # nothing from the network
    _, _, summary = data_payload(folder / "data" / "summary.js")
    ingest = runner.current_rows("ingest")
    assert summary["n_assets"] == len(ingest) == 6
    _, key, rows = data_payload(folder / "data" / "rows-0000.js")
    cols = [c["key"] for c in summary["columns"]]
    by = {r[cols.index("id")]: dict(zip(cols, r, strict=False)) for r in rows}
    assert key == 0 and set(by) == set(ingest)
    reasons = {(r["stage"], r["reason"]) for r in by.values() if r["status"] != "ok"}
    assert reasons == {("ingest", "no_faces"), ("ingest", "unreadable"), ("watertight", "flat")}
    ok = [a for a, r in by.items() if r["status"] == "ok"]
    assert len(ok) == len(GOOD)
    for a in ok:
        assert by[a]["thumb"] == f"thumbs/{a}.jpg" and _nonblank(folder / by[a]["thumb"])
        assert by[a]["views"] == 3 and by[a]["xerr"] is not None
        _, _, detail = data_payload(folder / "data" / "asset" / f"{a}.js")
        # a view's picture: a link into the files layout, or inline where the render is packed
        pictures = [v["image"].startswith("data:image/") or (folder / v["image"]).exists() for v in detail["views"]]
        assert len(detail["views"]) == 3 and all(pictures)
        assert detail["points"] and _nonblank(folder / detail["points"])
        assert set(detail["rows"]) == set(summary["stages"])
    flat = next(a for a, r in by.items() if r["reason"] == "flat")
    # the render stage never drew it: the card drew its source mesh
    assert by[flat]["thumb"] == f"gallery/{flat}.png"
    pic = np.asarray(Image.open(folder / by[flat]["thumb"]).convert("RGB"))
    assert (np.abs(pic.astype(int) - pic[0, 0]).sum(axis=2) > 30).mean() > 0.02  # something besides background
    _, _, detail = data_payload(folder / "data" / "asset" / f"{flat}.js")
    assert detail["reason"] == "flat" and detail["error"] and detail["gallery"] == by[flat]["thumb"]
    # one picture per rejected asset that has a mesh; the gallery lists them
    assert [g[0] for g in summary["gallery"]] == [flat]
    md = (folder / "card.md").read_text()
    assert "index.html" in md and "rejected.png" in md and "QA marks" not in md


def test_card_rebuild_reuses_pictures(tiny_dataset, tmp_path):
    from pipeline.card import write_card
    from pipeline.report import status

    runner = card_copy(tiny_dataset, tmp_path)
    folder = write_card(runner, status(runner))
    thumb = next((folder / "thumbs").glob("*.jpg"))
    before = thumb.stat().st_mtime_ns
    write_card(runner, status(runner))
    assert thumb.stat().st_mtime_ns == before  # same render key: not redrawn


def test_synthetic_card_chunks_rows(tmp_path):
    n = browser.CHUNK_ROWS * 2 + 5
    browser.write_synthetic(tmp_path, n)
    chunks = sorted((tmp_path / "data").glob("rows-*.js"))
    assert len(chunks) == 3
    assert sum(len(data_payload(c)[2]) for c in chunks) == n


def _qa(path, marks, domain="generic"):
    path.write_text(json.dumps({"format": "volsurf-qa", "version": 1, "domain": domain, "marks": marks}))
    return path


def test_export_qa_drops_excluded_and_records_notes(tiny_dataset, tmp_path):
    runner, src, out = tiny_dataset
    args = cli_args(out, src)
    res = cli.invoke(app, ["export", *args])
    assert res.exit_code == 0, res.output
    ids = pq.read_table(out / "generic" / "dataset.parquet").column("asset_id").to_pylist()
    assert len(ids) == len(GOOD)
    flat = next(a for a, r in runner.current_rows("watertight").items() if r["reason"] == "flat")
    marks = {
        ids[0]: {"exclude": True, "note": "mask off"},
        ids[1]: {"exclude": False, "note": "ok"},
        flat: {"exclude": True},
    }
    qa = _qa(tmp_path / "qa.json", marks)
    res = cli.invoke(app, ["export", *args, "--qa", str(qa)])
    assert res.exit_code == 0 and "2 excluded by QA marks" in res.output, res.output
    t = pq.read_table(out / "generic" / "dataset.parquet")
    assert sorted(t.column("asset_id").to_pylist()) == sorted(ids[1:])
    meta = json.loads(t.schema.metadata[QA_METADATA_KEY])
    assert meta["qa_excluded"] == sorted(
        [{"asset_id": ids[0], "note": "mask off"}, {"asset_id": flat, "note": ""}], key=lambda m: m["asset_id"]
    )
    assert meta["qa_dropped"] == 1 and meta["qa_file"] == str(qa)
    res = cli.invoke(app, ["export", *args])  # without --qa: everything again, no QA metadata
    t = pq.read_table(out / "generic" / "dataset.parquet")
    assert t.num_rows == len(GOOD) and QA_METADATA_KEY not in (t.schema.metadata or {})


@pytest.mark.parametrize(
    "text, why",
    [
        ("{", "not JSON"),
        ('{"marks": {}}', "not a volsurf QA file"),
        ('{"format": "volsurf-qa", "domain": "corals", "marks": {}}', "domain 'corals'"),
    ],
)
def test_bad_qa_file_is_an_input_error(tiny_dataset, tmp_path, text, why):
    _, src, out = tiny_dataset
    (tmp_path / "qa.json").write_text(text)
    with pytest.raises(QaError, match=why):
        load_qa(tmp_path / "qa.json", "generic")
    res = cli.invoke(app, ["export", *cli_args(out, src), "--qa", str(tmp_path / "qa.json")])
    assert res.exit_code == 2 and why in res.output, res.output


def test_card_shows_qa_marks_from_card_folder(tiny_dataset, tmp_path):
    runner = card_copy(tiny_dataset, tmp_path)
    a = min(runner.current_rows("ingest"))
    (runner.root / "card").mkdir(parents=True, exist_ok=True)
    _qa(runner.root / "card" / QA_FILE, {a: {"exclude": True, "note": "wrong scale"}})
    res = cli.invoke(app, ["card", *cli_args(runner.root.parent, tiny_dataset[1])])
    assert res.exit_code == 0, res.output
    md = (runner.root / "card" / "card.md").read_text()
    assert "## QA marks" in md and f"| {a} |" in md and "wrong scale" in md
    _, _, summary = data_payload(runner.root / "card" / "data" / "summary.js")
    assert summary["qa"]["marks"] == {a: {"exclude": True, "note": "wrong scale"}}


def test_gallery_renders_the_good_meshes_when_one_cannot_be_drawn(tiny_dataset, tmp_path):
    from pipeline.card.gallery import render_many

    ds = tiny_dataset[0]
    good = [
        ds.asset_dir("ingest", a) / "mesh.npz"
        for a, r in sorted(ds.current_rows("ingest").items())
        if r["status"] == "ok"
    ][:2]
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a mesh")
    jobs = [{"mesh": str(m), "out": str(tmp_path / f"{i}.png")} for i, m in enumerate([good[0], bad, good[1]])]
    res = render_many(jobs, tmp_path)
    assert (tmp_path / "0.png").exists() and (tmp_path / "2.png").exists() and not (tmp_path / "1.png").exists()
    assert res["rendered"] == 3 and res["given_up"] == []  # a drawing error costs its picture, not the child
    assert _nonblank(tmp_path / "0.png")


def test_card_states_the_saturated_share_per_family_or_kit(tiny_dataset, tiny_card):
    from pipeline.card.summary import group_of

    runner = tiny_dataset[0]
    views = [v for v in runner.table_rows("render", "views")]
    n_sat = sum(bool(v["saturated"]) for v in views)
    md = (tiny_card / "card.md").read_text()
    assert f"Saturated views (more than 5% of the object's pixels white): {n_sat} of {len(views)}" in md
    # the tiny dataset's files sit at the source root: one row, for the domain, with the paper's exposure
    row = next(line for line in md.splitlines() if line.startswith("| generic |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:4] == [str(len(GOOD)), str(len(views)), f"{n_sat} ({n_sat / len(views):.1%})"]
    assert cells[-1] == "paper"
    assert group_of({"family": "brain", "source_path": "corals:3", "format": "generated"}, "corals") == "brain"
    assert group_of({"source_path": "kenney-furniture/desk.glb", "format": "glb"}, "generic") == "kenney-furniture"
    assert group_of({"source_path": "box.obj", "format": "obj"}, "generic") == "generic"


def test_card_leaves_out_the_pictures_of_a_deleted_render_pack(tiny_dataset, tiny_card, tmp_path):
    """A folder whose render pack of one asset was deleted: the card is written (it crashed drawing the
    contact sheet), that asset's thumbnail and contact-sheet row are left out and card.md counts them
    (``volsurf validate`` names the row)."""
    from manifests import store
    from pipeline.card import write_card
    from pipeline.report import status

    ds = card_copy(tiny_dataset, tmp_path)
    ok = sorted(a for a, r in ds.current_rows("render", ("status",)).items() if r["status"] == "ok")
    gone = ok[0]
    store.pack_path(ds.asset_dir("render", gone)).unlink()
    (ds.root / "card" / "thumbs" / f"{gone}.jpg").unlink(missing_ok=True)  # none drawn before the pack went
    folder = write_card(ds, status(ds))
    md = (folder / "card.md").read_text()
    assert "## Pictures left out" in md
    assert "- no thumbnail: 1" in md and "- not in the contact sheet: 1" in md
    assert f"`{gone}: not in the contact sheet (artifact missing:" in md
    _, _, detail = data_payload(folder / "data" / "asset" / f"{gone}.js")
    assert detail["thumb"] is None
    for other in ok[1:]:  # the others keep their pictures
        assert data_payload(folder / "data" / "asset" / f"{other}.js")[2]["thumb"]
