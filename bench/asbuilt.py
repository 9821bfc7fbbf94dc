"""Issue 19's acceptance, literally: read-only commands describe the dataset as built.

Runs ``volsurf run --set ingest.count=N --set render.views=6`` on the default
domain (corals) in a temporary folder, then a plain ``volsurf status`` (every
stage that ran: N ok, nothing stale) and ``volsurf status --set
render.views=12`` (says render would re-run). Exit code 1 when either reads
otherwise; ``--json PATH`` writes the seconds of each command and both checks.

    python bench/asbuilt.py [--count 8] [--workers 2] [--json PATH]
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from report import Figures, json_path  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from pipeline.cli import app  # noqa: E402

RAN = ("ingest", "watertight", "normalize", "metrics", "render", "reconstruct")


def timed(cli, args) -> tuple[str, float]:
    t0 = time.perf_counter()
    res = cli.invoke(app, args)
    if res.exit_code != 0:
        sys.exit(f"volsurf {' '.join(args)}: exit {res.exit_code}\n{res.output}")
    return res.output, time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--count", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", metavar="PATH", help="write the figures here (bench/report.py)")
    a = ap.parse_args()
    path = json_path()
    cli = CliRunner()
    with tempfile.TemporaryDirectory(prefix="volsurf-asbuilt-") as tmp:
        out = ["--out", tmp]
        sets = ["--set", f"ingest.count={a.count}", "--set", "render.views=6"]
        _, t_run = timed(cli, ["run", "--quiet", "--workers", str(a.workers), *out, *sets])
        plain, t_status = timed(cli, ["status", *out])
        layered, t_layered = timed(cli, ["status", *out, "--set", "render.views=12"])
    n = a.count
    bad = [s for s in RAN if not re.search(rf"{s}\s+│\s+{n}\s+│\s+0\s+│\s+0\s+│\s+0\s+│\s+0\s+│", plain)]
    rerun = re.search(r"would re-run under this config: render \d+ assets", layered) is not None
    print(plain + layered)
    figs = Figures("bench/asbuilt.py", f"Read-only commands on a folder as built ({n} corals, 6 views)")
    figs.add("volsurf run --set ingest.count=N --set render.views=6", round(t_run, 1), "s")
    figs.add("volsurf status (plain): every stage that ran N ok, nothing stale", "yes" if not bad else f"no: {bad}")
    figs.add("volsurf status --set render.views=12: says render would re-run", "yes" if rerun else "no")
    figs.add("volsurf status seconds (plain / with --set)", f"{t_status:.2f} / {t_layered:.2f}", "s")
    figs.write(path)
    if bad or not rerun:
        print(f"FAILED: not {n} ok / 0 stale at {bad}" if bad else "FAILED: no 'render would re-run'")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
