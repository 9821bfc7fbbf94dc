"""Files per asset, bytes per asset, render and export throughput: ``artifacts.layout`` files against packed.

Builds the corals preset twice in one command (``--count`` corals, every stage the preset runs here),
once per layout, then times render (``--force``) and the exports (parquet, hf, webdataset) and the torch
Dataset's reads with images, alternating the layouts ``--repeat`` times (ABAB...: a load that drifts
during the run weighs on both), and reports the median of each and the ratio packed / files.

    python bench/packed.py [--count 8] [--repeat 3] [--workers 2] [--json PATH]
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from report import Figures, json_path  # noqa: E402

from pipeline.config import load_domain  # noqa: E402
from pipeline.export import export, export_as  # noqa: E402
from pipeline.registry import STAGES  # noqa: E402
from pipeline.runner import Runner, RunOptions  # noqa: E402

LAYOUTS = ("files", "packed")
WHAT = (
    ("render", "render"),
    ("export", "export parquet + hf + webdataset"),
    ("read", "torch Dataset, images and masks"),
)


def _arg(name: str, default: int) -> int:
    return int(sys.argv[sys.argv.index(name) + 1]) if name in sys.argv else default


def _runner(out: Path, layout: str, count: int, workers: int, force: bool = False) -> Runner:
    cfg = load_domain("corals", STAGES, (f"ingest.count={count}", f"artifacts.layout={layout}"))
    return Runner(cfg, out, options=RunOptions(workers=workers, quiet=True, force=force))


def files_and_bytes(folder: Path) -> tuple[int, int, int]:
    """(files, bytes, bytes allocated on disk) under ``folder``."""
    n = size = alloc = 0
    for dirpath, _, names in os.walk(folder):
        for f in names:
            st = os.stat(os.path.join(dirpath, f))
            n, size, alloc = n + 1, size + st.st_size, alloc + st.st_blocks * 512
    return n, size, alloc


def _export_all(ds) -> None:
    table, _ = export(ds, ds.domain.export)
    for fmt in ("hf", "webdataset"):
        export_as(ds, table, fmt, ds.domain.export)


def _read_all(root: Path) -> int:
    from manifests.torch_dataset import VolsurfDataset

    d = VolsurfDataset(root, images=True, masks=True)
    for i in range(len(d)):
        d[i]
    return len(d)


def main() -> None:
    count, repeat, workers = _arg("--count", 8), _arg("--repeat", 3), _arg("--workers", 2)
    figs = Figures("bench/packed.py", "Artifact layouts: files per asset, bytes, render and export, files vs packed")
    with tempfile.TemporaryDirectory(prefix="volsurf-packed-") as tmp:
        outs = {lay: Path(tmp) / lay for lay in LAYOUTS}
        ran: dict[str, list[str]] = {}
        for lay in LAYOUTS:
            r = _runner(outs[lay], lay, count, workers)
            res = r.run([s.name for s in r.stages])
            ran[lay] = [s for s, c in res.items() if c.counts.get("ok")]
            print(f"{lay}: stages with ok rows {ran[lay]}; skipped {r.skipped or '-'}", flush=True)
        assets = {lay: len(_runner(outs[lay], lay, count, 0).current_keys("ingest")) for lay in LAYOUTS}
        stats = {}
        for lay in LAYOUTS:
            dom = outs[lay] / "corals"
            stats[lay] = {
                "artifacts": files_and_bytes(dom / "artifacts"),
                "render": files_and_bytes(dom / "artifacts" / "render"),
                "domain": files_and_bytes(dom),
            }
        timings: dict[str, dict[str, list[float]]] = {lay: {"render": [], "export": [], "read": []} for lay in LAYOUTS}
        for k in range(repeat):
            order = LAYOUTS if k % 2 == 0 else LAYOUTS[::-1]
            for lay in order:
                r = _runner(outs[lay], lay, count, workers, force=True)
                r.run(["render"])
                timings[lay]["render"].append(r.results["render"].seconds)
            for lay in order:
                ds = _runner(outs[lay], lay, count, 0)
                t0 = time.perf_counter()
                _export_all(ds)
                timings[lay]["export"].append(time.perf_counter() - t0)
            for lay in order:
                t0 = time.perf_counter()
                _read_all(outs[lay] / "corals")
                timings[lay]["read"].append(time.perf_counter() - t0)
            print(f"round {k + 1}/{repeat}: {timings}", flush=True)
        # downstream of the re-rendered views: the rest of the chain again, so the folder is whole
        for lay in LAYOUTS:
            _runner(outs[lay], lay, count, workers).run([s.name for s in STAGES if s.name != "render"])

    n = assets["files"]
    figs.note(f"{n} corals, stages with rows: {', '.join(ran['files'])}; workers {workers}; {repeat} rounds")
    for lay in LAYOUTS:
        f, b, alloc = stats[lay]["artifacts"]
        figs.add(f"{lay}: artifact files per asset (all stages)", round(f / n, 1))
        figs.add(f"{lay}: render files per asset", round(stats[lay]["render"][0] / n, 1))
        figs.add(f"{lay}: artifact MB per asset (bytes / allocated)", f"{b / n / 1e6:.2f} / {alloc / n / 1e6:.2f}")
        figs.add(f"{lay}: files in the domain folder per asset (all)", round(stats[lay]["domain"][0] / n, 1))
    for what, label in WHAT:
        med = {lay: statistics.median(timings[lay][what]) for lay in LAYOUTS}
        figs.add(f"{label}: files s (median of {repeat})", round(med["files"], 2), "s")
        figs.add(f"{label}: packed s (median of {repeat})", round(med["packed"], 2), "s")
        figs.add(f"{label}: throughput packed / files", round(med["files"] / med["packed"], 3), "x")
    for fig in figs.figures:
        print(f"{fig['name']:<70} {fig['value']} {fig['unit']}")
    figs.write(json_path())


if __name__ == "__main__":
    main()
