"""Bytes and write time per asset of the render outputs: the compact encoding against the old one.

Renders corals at the corals preset (1024x768, 40 views) once, then writes
every view both ways through the same atomic, fsynced write: old (RGB and
8-bit mask PNG at zlib level 1, float32 ``.npy`` depth) and new (RGB and 1-bit
mask PNG at ``render.png_compression``, 16-bit PNG depth). Reports MB per
asset, milliseconds of encode + write per view, and the depth error.

    python bench/sizes.py [--count N] [--json PATH]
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
from stages import artifacts as art  # noqa: E402
from stages import render  # noqa: E402


def old_files(rgb, mask, depth, level_rgb: int) -> dict[str, bytes]:
    return {
        "rgb.png": art.encode_png(rgb, 1),
        "mask.png": art.encode_png(mask.astype(np.uint8) * 255, 1),
        "depth.npy": art.npy_bytes(depth.astype(np.float32)),
    }


def new_files(rgb, mask, depth, level_rgb: int) -> dict[str, bytes]:
    return {
        "rgb.png": art.encode_png(rgb, level_rgb),
        "mask.png": art.encode_mask(mask, level_rgb),
        "depth.png": art.encode_depth(depth)[0],
    }


def main() -> None:
    count = int(sys.argv[sys.argv.index("--count") + 1]) if "--count" in sys.argv else 2
    out = json_path()
    figs = Figures("bench/sizes.py", "Render outputs: bytes and write time per asset")
    with tempfile.TemporaryDirectory() as tmp:
        r = Runner(
            load_domain("corals", STAGES, (f"ingest.count={count}",)),
            Path(tmp),
            options=RunOptions(workers=0, quiet=True),
        )
        r.run(["ingest", "watertight", "normalize", "metrics"])
        cfg = r.cfg("render")
        totals = {"old": [0, 0.0], "new": [0, 0.0]}
        err = 0.0
        views = 0
        for item in r.inputs("render"):
            rng = np.random.default_rng(item.seed)
            cams, light = render.sample_cameras(cfg, rng), render.sample_lighting(cfg, rng)
            rend = render.Renderer(render.normalized_pieces(item.inp), light, cfg.width, cfg.height, cfg.opacity)
            try:
                for cam in cams:
                    rgb, mask, depth = rend.render(cam)
                    views += 1
                    for name, enc in (("old", old_files), ("new", new_files)):
                        t = time.perf_counter()
                        for fname, data in enc(rgb, mask, depth, cfg.png_compression).items():
                            path = Path(tmp) / name / fname
                            path.parent.mkdir(exist_ok=True)
                            art.write_bytes(path, data)
                            totals[name][0] += len(data)
                        totals[name][1] += time.perf_counter() - t
                    d = art.read_depth(Path(tmp) / "new" / "depth.png")
                    err = max(err, float(np.abs(d - depth).max()))
            finally:
                rend.close()
        assets = len(r.inputs("render"))
        for name, (nbytes, secs) in totals.items():
            print(
                f"{name}: {nbytes / assets / 1e6:6.2f} MB per asset ({cfg.width}x{cfg.height}, {cfg.views} views), "
                f"{secs / views * 1e3:5.1f} ms encode + write per view"
            )
            figs.add(
                f"{name} encoding: MB per asset ({cfg.width}x{cfg.height}, {cfg.views} views)",
                nbytes / assets / 1e6,
                "MB",
            )
            figs.add(f"{name} encoding: encode + write per view", secs / views * 1e3, "ms")
        ratio_b, ratio_t = totals["new"][0] / totals["old"][0], totals["new"][1] / totals["old"][1]
        print(
            f"new / old bytes: {ratio_b:.3f}; time: {ratio_t:.2f}; "
            f"max depth error {err:.2e} normalized units (budget 1e-4)"
        )
        figs.add("new / old bytes", ratio_b, "x")
        figs.add("new / old encode + write time", ratio_t, "x")
        figs.add("max depth error (budget 1e-4)", err, "normalized units")
    figs.write(out)


if __name__ == "__main__":
    main()
