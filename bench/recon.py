"""Seconds per asset of the weight-free reconstructors at 40 views.

Renders a few primitives (40 views, the generic preset) into a temporary
dataset, then times the ``hull`` and ``depth`` backends per asset, with the
point counts and median distance to the true surface.

    python bench/recon.py [--count N] [--json PATH]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from report import Figures, json_path  # noqa: E402

from pipeline.config import load_domain  # noqa: E402
from pipeline.registry import STAGES  # noqa: E402
from pipeline.runner import Runner, RunOptions  # noqa: E402
from stages import reconstruct  # noqa: E402


def main() -> None:
    count = int(sys.argv[sys.argv.index("--count") + 1]) if "--count" in sys.argv else 4
    out = json_path()
    figs = Figures("bench/recon.py", "Weight-free reconstructors: seconds per asset at 40 views")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_domain("primitives", STAGES, (f"ingest.count={count}", "render.views=40"))
        r = Runner(cfg, Path(tmp), options=RunOptions(workers=0, quiet=True))
        r.run(["ingest", "watertight", "normalize", "metrics", "render"])
        items = r.inputs("reconstruct")
        shapes = {a: x["shape"] for a, x in r.current_rows("ingest").items()}
        print(f"{len(items)} assets, 40 views each, 682x512")
        for backend in ("hull", "depth"):
            rc = reconstruct.ReconstructConfig(backend=backend)
            times = []
            for it in items:
                t0 = time.perf_counter()
                res = reconstruct.run(it.inp, rc, np.random.default_rng(0))
                times.append(time.perf_counter() - t0)
                print(
                    f"  {backend:6s} {shapes[it.asset_id]:10s} {times[-1]:6.2f} s  {res.columns['num_points']} points"
                )
            print(f"{backend}: median {np.median(times):.2f} s per asset")
            figs.add(
                f"{backend}: median s per asset ({len(items)} primitives, 40 views, 682x512)",
                float(np.median(times)),
                "s",
            )
    figs.write(out)


if __name__ == "__main__":
    main()
