"""Structure from motion at 50, 100 and 200 photos: does a scene fit the per-asset time limit?

Renders a noise-textured object through a k1 = -0.15 lens (``tests/sfm_scenes.py``; 1280x960 photos by
default, walking around it at two heights) and runs the sfm stage's COLMAP (``stages.sfm.colmap``, the default
``SfmConfig``: 2 threads, 8192 SIFT features) on the first N photos, with the matching the stage picks (exhaustive
up to ``sfm.exhaustive_max``, retrieval above) or a forced one. Prints wall and CPU seconds per step, the
registered share, the reprojection error and the focal error, one JSON line per run and a table at the end.
CPU seconds do not depend on what else loads the machine; wall seconds do (say the load with the figures).

    python bench/sfm.py [--photos 50 100 200] [--size 1280x960] [--matching auto exhaustive retrieval]
        [--out rows.jsonl] [--json bench/results/sfm.json]

``--json`` writes the figures (``bench/report.py``) of every row of ``--out`` (earlier runs on the same
scene appended there too, each with its load) or, without ``--out``, of this run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import sfm_scenes  # noqa: E402
from report import Figures  # noqa: E402

from stages import sfm  # noqa: E402

#: Vertical field of view of the photos, degrees.
FOV = 40.0


def cpu_s() -> float:
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--photos", type=int, nargs="+", default=[50, 100, 200])
    ap.add_argument("--size", default="1280x960")
    ap.add_argument("--matching", nargs="+", default=["auto"], choices=("auto", "exhaustive", "retrieval"))
    ap.add_argument("--out", default=None, help="append the JSON lines here too")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here (bench/report.py)")
    ap.add_argument(
        "--scene", default=None, help="render the photos here once and reuse them (else a temporary folder)"
    )
    args = ap.parse_args()
    w, h = map(int, args.size.split("x"))
    rows = []
    with tempfile.TemporaryDirectory(prefix="volsurf-bench-sfm-") as tmp:
        folder = Path(args.scene or Path(tmp) / "scene")
        views = max(args.photos)
        f_true = (h / 2) / np.tan(np.radians(FOV) / 2)
        if not (folder / "images").is_dir() or len(list((folder / "images").iterdir())) < views:
            t0 = time.perf_counter()
            sfm_scenes.photograph(folder, views=views, size=(w, h), fov=FOV, k1=-0.15, distance=2.8)
            print(f"rendered {views} photos {w}x{h} in {time.perf_counter() - t0:.0f} s", flush=True)
        names = sorted(p.name for p in (folder / "images").iterdir())
        for n in args.photos:
            # every n-th of the walk, so each subset goes round the object once
            pick = [names[int(i)] for i in np.linspace(0, len(names), n, endpoint=False)]
            for mode in args.matching:
                # no budget here: the figures say how long a scene takes; the budget it would get is printed
                cfg = replace(sfm.SfmConfig(), budget_base_s=1e6)
                if mode == "exhaustive":
                    cfg = replace(cfg, exhaustive_max=10**6)
                elif mode == "retrieval":
                    cfg = replace(cfg, exhaustive_max=0)
                load = os.getloadavg()[0]
                c0, t0 = cpu_s(), time.perf_counter()
                res = sfm.colmap(folder / "images", pick, cfg, 1)
                wall, cpu = time.perf_counter() - t0, cpu_s() - c0
                f = np.mean([K[0, 0] for K, _, _ in res["cameras"].values()]) if res["cameras"] else float("nan")
                row = {
                    "photos": n,
                    "matching": res["matching"],
                    "registered": len(res["cameras"]),
                    "error_px": res["error"],
                    "focal_error": float(f / f_true - 1),
                    "wall_s": wall,
                    "cpu_s": cpu,
                    "budget_s": sfm.budget_s(sfm.SfmConfig(), n),
                    "load_1min": load,
                    "model": [t for t in res["trials"] if t["kept"]][-1]["model"] if res["trials"] else None,
                    **{k: round(v, 1) for k, v in res["timings"].items()},
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
                if args.out:
                    with open(args.out, "a") as fh:
                        fh.write(json.dumps(row) + "\n")
    if args.out and Path(args.out).exists():  # every run on this scene, this one included
        rows = [json.loads(line) for line in Path(args.out).read_text().splitlines() if line.strip()]
    print(
        "\n| photos | matching | registered | reprojection px | focal error | wall s | CPU s | budget s | "
        "extract / match / map / model s | load |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['photos']} | {r['matching']} | {r['registered']}/{r['photos']} | {r['error_px']:.3f} | "
            f"{r['focal_error']:+.2%} | {r['wall_s']:.0f} | {r['cpu_s']:.0f} | {r['budget_s']:.0f} | "
            f"{r.get('extract_s')} / {r.get('match_s')} / {r.get('map_s')} / {r.get('model_s')} | "
            f"{r['load_1min']:.1f} |"
        )
    figures(rows, args.size).write(args.json)


def figures(rows: list[dict], size: str) -> Figures:
    """The rows as figures: per photo count the registered share, errors, wall and CPU seconds, the budget."""
    figs = Figures("bench/sfm.py", "SfM on a rendered scene: 50, 100 and 200 photos")
    figs.note(
        f"A noise-textured object rendered through a k1 = -0.15 lens, {size} photos, default SfmConfig (2 threads, "
        "8192 SIFT features), the matching the stage picks; wall seconds with the 1-minute load average at the "
        "start of each scene (CPU seconds carry over between machines)"
    )
    for r in sorted(rows, key=lambda r: r["photos"]):
        n = r["photos"]
        figs.add(f"{n} photos ({r['matching']}): registered", f"{r['registered']}/{n}")
        figs.add(f"{n} photos: reprojection error", r["error_px"], "px")
        figs.add(f"{n} photos: focal error", 100 * r["focal_error"], "%")
        figs.add(
            f"{n} photos: wall seconds at load {r['load_1min']:.1f} (budget {r['budget_s']:.0f} s)", r["wall_s"], "s"
        )
        figs.add(f"{n} photos: CPU seconds", r["cpu_s"], "s")
        figs.add(
            f"{n} photos: wall seconds extract / match / map / lens model",
            " / ".join(f"{r.get(k, float('nan')):.0f}" for k in ("extract_s", "match_s", "map_s", "model_s")),
        )
    return figs


if __name__ == "__main__":
    main()
