"""The card's page in a real browser: headless Chromium (the distribution's package) driven by Playwright.

No browser is downloaded: Playwright launches the system's ``chromium``
(``.ci/run`` installs it with apt-get). Skips, saying why, when either is missing.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from card_data import GOOD, card_copy, cli_args
from PIL import Image
from typer.testing import CliRunner

from pipeline.card import browser
from pipeline.cli import app
from pipeline.export import QA_METADATA_KEY

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
sync_api = pytest.importorskip(
    "playwright.sync_api", reason="needs Playwright for Python: pip install 'volsurf[browser]'"
)
pytestmark = pytest.mark.skipif(
    CHROMIUM is None,
    reason="needs a system Chromium: apt-get install chromium (no browser download: .ci/run installs it)",
)
#: A screenshot whose pixels have a standard deviation below this is blank.
MIN_SCREENSHOT_STD = 10.0
#: Milliseconds the page may take for a step (generous: a loaded 2-core machine).
STEP_MS = 30_000
cli = CliRunner()
#: A page condition: every image matching a selector has loaded (a file that failed has naturalWidth 0).
ALL_LOADED = "[...document.querySelectorAll('%s')].every(i => i.complete && i.naturalWidth > 0)"


@pytest.fixture(scope="module")
def chromium():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture
def page(chromium):
    ctx = chromium.new_context(viewport={"width": 1400, "height": 900}, accept_downloads=True)
    pg = ctx.new_page()
    errors = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.errors = errors
    yield pg
    ctx.close()
    assert not errors, errors


def _open(page, folder, hash_=""):
    page.goto((folder / "index.html").as_uri() + hash_)
    page.wait_for_selector("body[data-grid=all]", timeout=STEP_MS)


def _count(page) -> int:
    return int(page.get_attribute("#count", "data-count"))


def _shown_ids(page) -> set[str]:
    return set(page.eval_on_selector_all("#grid tbody tr", "rows => rows.map(r => r.dataset.id)"))


def _nonblank_png(path) -> bool:
    a = np.asarray(Image.open(path).convert("RGB"), np.float32)
    return a.std() > MIN_SCREENSHOT_STD and len(np.unique(a.reshape(-1, 3)[::97], axis=0)) > 20


def test_grid_filter_and_asset_page(page, tiny_dataset, tiny_card, tmp_path):
    runner = tiny_dataset[0]
    ingest = runner.current_rows("ingest")
    _open(page, tiny_card)
    assert page.url.startswith("file://")
    assert _count(page) == len(ingest) and _shown_ids(page) == set(ingest)
    # a filter on a reject reason shows exactly the assets rejected for it
    for stage, reason in (("watertight", "flat"), ("ingest", "no_faces")):
        want = {a for a, r in runner.current_rows(stage).items() if r["reason"] == reason}
        page.select_option("#f-reason", f"{stage}: {reason}")
        assert _count(page) == len(want) == 1 and _shown_ids(page) == want
    page.select_option("#f-reason", "")
    page.select_option("#f-status", "ok")
    assert _count(page) == len(GOOD)
    page.check("#f-saturated")
    sat = {a for a, r in runner.current_rows("render").items() if r["status"] == "ok" and r["views_saturated"] > 0}
    assert _shown_ids(page) == sat
    page.uncheck("#f-saturated")
    page.select_option("#f-status", "")
    # sorting by volume puts the largest first when clicked twice
    page.click("#grid th[data-key=volume]")
    page.click("#grid th[data-key=volume]")
    vol = {a: r["volume"] for a, r in runner.current_rows("metrics").items() if r["status"] == "ok"}
    first = page.get_attribute("#grid tbody tr:first-child", "data-id")
    assert first == max(vol, key=vol.get)
    page.wait_for_function(ALL_LOADED % "#grid img.thumb", timeout=STEP_MS)
    shot = tmp_path / "grid.png"
    page.screenshot(path=str(shot), full_page=True)
    assert _nonblank_png(shot)
    # an asset page shows its views (images loaded), cameras and point cloud
    a = max(vol, key=vol.get)
    n_views = sum(1 for v in runner.table_rows("render", "views") if v["asset_id"] == a)
    page.click(f"#grid tbody tr[data-id='{a}'] a.asset-link")
    page.wait_for_selector("#asset-view .view", timeout=STEP_MS)
    assert page.locator("#asset-view .view").count() == n_views == 3
    page.wait_for_function(ALL_LOADED % "#asset-view img", timeout=STEP_MS)
    assert page.locator("#asset-view .view img.overlay").first.is_visible()
    page.uncheck("#overlay-toggle")
    assert not page.locator("#asset-view .view img.overlay").first.is_visible()
    page.check("#overlay-toggle")
    assert page.locator("#points").count() == 1 and "fx, fy" in page.inner_text("#asset-view")
    shot = tmp_path / "asset.png"
    page.screenshot(path=str(shot), full_page=True)
    assert _nonblank_png(shot)
    # a rejected asset: its reason, error text and a picture of its source mesh
    flat = next(x for x, r in runner.current_rows("watertight").items() if r["reason"] == "flat")
    page.goto((tiny_card / "index.html").as_uri() + f"#/asset/{flat}")
    page.wait_for_selector("#why #source-thumb", timeout=STEP_MS)
    page.wait_for_function("document.querySelector('#source-thumb').naturalWidth > 0", timeout=STEP_MS)
    why = page.inner_text("#why")
    assert "watertight: flat" in why and runner.current_rows("watertight")[flat]["error"][:30] in why


def test_marks_saved_as_qa_json_are_honoured_by_export(page, tiny_dataset, tmp_path):
    runner = card_copy(tiny_dataset, tmp_path)
    from pipeline.card import write_card
    from pipeline.report import status

    folder = write_card(runner, status(runner))
    ok = sorted(a for a, r in runner.current_rows("reconstruct").items() if r["status"] == "ok")
    _open(page, folder)
    marked = ok[:2]
    for a in marked:
        page.check(f"#grid tbody tr[data-id='{a}'] input.qa-exclude")
    page.fill(f"#grid tbody tr[data-id='{marked[0]}'] input.note", "mask misses the base")
    page.press(f"#grid tbody tr[data-id='{marked[0]}'] input.note", "Tab")
    assert page.get_attribute("#qa-count", "data-count") == "2"
    with page.expect_download(timeout=STEP_MS) as dl:
        page.click("#qa-download")
    saved = tmp_path / "qa.json"
    dl.value.save_as(saved)
    qa = json.loads(saved.read_text())
    assert qa["format"] == "volsurf-qa" and qa["domain"] == "generic"
    assert {a for a, m in qa["marks"].items() if m["exclude"]} == set(marked)
    res = cli.invoke(app, ["export", *cli_args(runner.root.parent, tiny_dataset[1]), "--qa", str(saved)])
    assert res.exit_code == 0, res.output
    t = pq.read_table(runner.root / "dataset.parquet")
    assert t.column("asset_id").to_pylist() == ok[2:]
    meta = json.loads(t.schema.metadata[QA_METADATA_KEY])
    assert {m["asset_id"]: m["note"] for m in meta["qa_excluded"]} == {marked[0]: "mask misses the base", marked[1]: ""}
    # marks persist in the browser: a reload shows them
    page.uncheck(f"#grid tbody tr[data-id='{marked[1]}'] input.qa-exclude")
    _open(page, folder)
    page.select_option("#f-qa", "excluded")
    assert _shown_ids(page) == {marked[0]}
    # the file in card/: volsurf card shows the marks, and the page takes them over older browser marks
    shutil.copy(saved, folder / "qa.json")
    write_card(runner, status(runner))
    _open(page, folder)
    page.select_option("#f-qa", "excluded")
    assert _shown_ids(page) == set(marked)
    assert "mask misses the base" in (folder / "card.md").read_text()


def test_many_assets_load_in_chunks(page, tmp_path):
    n = browser.CHUNK_ROWS * 2 + 7
    browser.write_synthetic(tmp_path, n)
    _open(page, tmp_path)
    assert _count(page) == n
    assert page.locator("#grid tbody tr").count() == browser.PAGE_SIZE
    pages = -(-n // browser.PAGE_SIZE)
    page.click("#next")
    assert page.inner_text("#page-info") == f"page 2 of {pages}"
    page.fill("#f-text", f"{n - 1:020x}")
    assert _count(page) == 1
