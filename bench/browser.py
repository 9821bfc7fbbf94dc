"""Time for the card's page to show its first grid page, in headless Chromium (the system's).

A synthetic card of N assets (rows and tiny thumbnails only, ``pipeline.card.browser.write_synthetic``)
is opened from ``file://``; the figure is the time from navigation start to the first grid page
drawn (the page's own ``performance.now()`` mark, and the wall clock around ``goto``), then to
every row loaded (filters see all of them). Baseline in the same run: the same rows in one data
file (no chunks). Target (issue 15): first grid page in <= 3 s for 5,000 assets.

    python bench/browser.py [--n 5000] [--repeat 3] [--json PATH]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.card import browser

TARGET_S = 3.0


def measure(pw, chromium: str, folder: Path, repeat: int) -> dict:
    b = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
    first, wall, done = [], [], []
    try:
        for _ in range(repeat):
            ctx = b.new_context(viewport={"width": 1400, "height": 900})
            page = ctx.new_page()
            t0 = time.perf_counter()
            page.goto((folder / "index.html").as_uri(), wait_until="commit")
            page.wait_for_selector("body[data-grid]", timeout=120_000)
            wall.append(time.perf_counter() - t0)
            first.append(page.evaluate("window.VOLSURF_FIRST_GRID_MS") / 1000)
            page.wait_for_selector("body[data-grid=all]", timeout=300_000)
            done.append(time.perf_counter() - t0)
            ctx.close()
    finally:
        b.close()
    return {"first": statistics.median(first), "wall": statistics.median(wall), "all": statistics.median(done)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5000, help="synthetic assets")
    ap.add_argument("--repeat", type=int, default=3, help="page loads per variant (median)")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file (bench/report.py)")
    args = ap.parse_args(argv)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        print("skipped: needs Playwright for Python (pip install 'volsurf[browser]')")
        return 0
    if chromium is None:
        print("skipped: needs a system Chromium (apt-get install chromium)")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        chunked, single = Path(tmp) / "chunked", Path(tmp) / "single"
        t = time.perf_counter()
        browser.write_synthetic(chunked, args.n)
        made = time.perf_counter() - t
        shutil.copytree(chunked, single)
        rows = browser.CHUNK_ROWS
        try:  # baseline: one data file holding every row
            browser.CHUNK_ROWS = args.n
            grid = [dict(zip([c[0] for c in browser.GRID_COLUMNS], r, strict=False)) for r in _rows(chunked)]
            browser.write_rows(single, grid)
            _, _, summary = _payload(single / "data" / "summary.js")
            own = {k: v for k, v in summary.items() if k not in ("columns", "page_size", "chunk_rows")}
            browser.write_summary(single, own | {"chunks": 1})
        finally:
            browser.CHUNK_ROWS = rows
        with sync_playwright() as pw:
            a = measure(pw, chromium, chunked, args.repeat)
            b = measure(pw, chromium, single, args.repeat)
    print(
        f"synthetic card: {args.n} assets written in {made:.1f} s ({browser.CHUNK_ROWS} rows per chunk, "
        f"{browser.PAGE_SIZE} per page), headless Chromium, median of {args.repeat}"
    )
    print(f"{'variant':<22}{'first page (page clock)':>26}{'first page (wall)':>20}{'all rows':>12}")
    for name, m in (("chunked (shipped)", a), ("one data file", b)):
        print(f"{name:<22}{m['first']:>25.2f}s{m['wall']:>19.2f}s{m['all']:>11.2f}s")
    met = "met" if a["first"] <= TARGET_S else "MISSED"
    print(
        f"first grid page: {a['first']:.2f} s (target <= {TARGET_S} s: {met}); "
        f"one-file baseline / chunked = x{b['first'] / max(a['first'], 1e-9):.1f}"
    )
    from report import Figures

    figs = Figures("bench/browser.py", "Card page in headless Chromium")
    for name, m in (("chunked (shipped)", a), ("one data file (baseline)", b)):
        figs.add(f"{args.n} assets, {name}: first grid page (page clock, target <= {TARGET_S} s)", m["first"], "s")
        figs.add(f"{args.n} assets, {name}: first grid page (wall)", m["wall"], "s")
        figs.add(f"{args.n} assets, {name}: every row loaded", m["all"], "s")
    figs.write(args.json)
    return 0


def _payload(path):
    return browser.read_data(path)


def _rows(folder: Path):
    for p in sorted((folder / "data").glob("rows-*.js")):
        yield from _payload(p)[2]


if __name__ == "__main__":
    sys.exit(main())
