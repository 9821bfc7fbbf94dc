"""``make fixtures``: regenerate the tiny fixture dataset and compare it with goldens.

A few primitives and two corals, three views each, every stage but features,
then ``volsurf validate``, the ``webdataset`` export (read back with the
standard library's ``tarfile``) and a comparison with ``tests/golden/``:

* ``fixtures.json`` — per asset: normalized volume and area (relative
  tolerance ``VALUE_REL_TOL``), raw volume, views and point counts, the
  ``samples`` table (view count, view indices, points, status per sample)
  and the export (split, samples in the shards) (exact);
* ``thumbs/<asset>.png`` — view 0 at 64 x 48; the new render must match it
  within ``IMAGE_MAD_TOL`` mean absolute difference (0-255) and
  ``MASK_IOU_MIN`` silhouette IoU — never byte for byte.

``python tests/make_fixtures.py --out build/fixtures [--update]``: ``--update``
rewrites the goldens (review them as a diff). Exit code 1 lists every
difference.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tarfile
from pathlib import Path

import numpy as np
from PIL import Image

from manifests import io as mio
from pipeline.config import load_domain
from pipeline.export import export, export_as
from pipeline.registry import STAGES
from pipeline.report import validate
from pipeline.runner import Runner, RunOptions
from stages import artifacts as art

GOLDEN = Path(__file__).resolve().parent / "golden"
VALUE_REL_TOL = 1e-6
IMAGE_MAD_TOL = 6.0
MASK_IOU_MIN = 0.95
THUMB = (64, 48)
DOMAINS = {
    "primitives": ("ingest.count=5", "render.views=3", "reconstruct.backend=depth"),
    "corals": ("ingest.count=2", "render.views=3", "render.width=341", "render.height=256", "reconstruct.backend=hull"),
}


def generate(out: Path, workers: int = 0) -> list[Runner]:
    runners = []
    for domain, overrides in DOMAINS.items():
        r = Runner(load_domain(domain, STAGES, overrides), out, options=RunOptions(workers=workers, quiet=True))
        r.run([s.name for s in STAGES if s.name != "features"])
        runners.append(r)
    return runners


def _thumb(r: Runner, view: dict) -> np.ndarray:
    return np.asarray(Image.fromarray(art.read_image(r.root / view["image"])).resize(THUMB, Image.BILINEAR))


def exported(r: Runner) -> dict[str, dict]:
    """Per asset: its split and the samples the webdataset shards hold, read back with tarfile."""
    table, _ = export(r, r.domain.export)
    folder = Path(export_as(r, table, "webdataset", r.domain.export))
    split = {x["asset_id"]: x["split"] for x in table.to_pylist()}
    found: dict[str, set] = {}
    for tar in sorted(folder.glob("*.tar")):
        with tarfile.open(tar) as t:
            for name in t.getnames():
                key = name.split(".", 1)[0]
                found.setdefault(key.rsplit("_", 1)[0], set()).add(key)
    return {a: {"split": s, "samples": len(found.get(a, ()))} for a, s in split.items()}


def measure(runners: list[Runner]) -> tuple[dict, dict]:
    """(values by asset, thumbnails by asset)."""
    values, thumbs = {}, {}
    for r in runners:
        metrics = r.current_rows("metrics")
        recon = r.current_rows("reconstruct")
        views, samples = {}, {}
        for v in r.table_rows("render", "views"):
            views.setdefault(v["asset_id"], []).append(v)
        for x in r.table_rows("reconstruct", "samples"):
            samples.setdefault(x["asset_id"], []).append(x)
        exp = exported(r)
        for a, m in sorted(metrics.items()):
            vs = sorted(views.get(a, []), key=lambda v: v["view"])
            values[a] = {
                "domain": r.domain.name,
                "status": m["status"],
                "volume": m["volume"],
                "area": m["area"],
                "volume_raw": m["volume_raw"],
                "views": len(vs),
                "points": (recon.get(a) or {}).get("num_points"),
                "samples": [
                    [x["n_views"], x["views"], x["num_points"], x["status"]]
                    for x in sorted(samples.get(a, []), key=lambda x: x["sample"])
                ],
                "export": exp.get(a),
            }
            if vs:
                thumbs[a] = _thumb(r, vs[0])
    return values, thumbs


def compare(values: dict, thumbs: dict, golden: Path = GOLDEN) -> list[str]:
    """Differences against the goldens; empty when everything matches."""
    path = golden / "fixtures.json"
    if not path.exists():
        return [f"no goldens at {path}: run python tests/make_fixtures.py --update"]
    want = json.loads(path.read_text())
    problems = []
    for a in sorted(set(want) | set(values)):
        if a not in values:
            problems.append(f"{a}: in the goldens but not produced")
            continue
        if a not in want:
            problems.append(f"{a}: produced but not in the goldens")
            continue
        w, g = want[a], values[a]
        for k in ("domain", "status", "views", "points", "samples", "export"):
            if w.get(k) != g.get(k):
                problems.append(f"{a}: {k} {g.get(k)!r} != golden {w.get(k)!r}")
        for k in ("volume", "area", "volume_raw"):
            if w[k] is None or g[k] is None:
                if w[k] != g[k]:
                    problems.append(f"{a}: {k} {g[k]!r} != golden {w[k]!r}")
            elif abs(g[k] - w[k]) > VALUE_REL_TOL * abs(w[k]):
                problems.append(f"{a}: {k} {g[k]:.9g} != golden {w[k]:.9g} (rel tol {VALUE_REL_TOL})")
        tp = golden / "thumbs" / f"{a}.png"
        if a in thumbs and tp.exists():
            ref = np.asarray(Image.open(tp).convert("RGB"), np.float32)
            new = thumbs[a].astype(np.float32)
            mad = float(np.abs(ref - new).mean())
            mr, mn = ref.max(axis=2) > 8, new.max(axis=2) > 8
            iou = float((mr & mn).sum() / max((mr | mn).sum(), 1))
            if mad > IMAGE_MAD_TOL or iou < MASK_IOU_MIN:
                problems.append(
                    f"{a}: view 0 differs from its golden (mean abs diff {mad:.2f} > {IMAGE_MAD_TOL} or IoU "
                    f"{iou:.3f} < {MASK_IOU_MIN})"
                )
        elif a in thumbs:
            problems.append(f"{a}: no golden thumbnail {tp}")
    return problems


def update(values: dict, thumbs: dict, golden: Path = GOLDEN) -> None:
    (golden / "thumbs").mkdir(parents=True, exist_ok=True)
    for old in (golden / "thumbs").glob("*.png"):
        if old.stem not in thumbs:
            old.unlink()
    mio.atomic_write_text(golden / "fixtures.json", json.dumps(values, indent=1, sort_keys=True) + "\n")
    for a, t in thumbs.items():
        buf = io.BytesIO()
        Image.fromarray(t).save(buf, format="PNG")
        mio.atomic_write_bytes(golden / "thumbs" / f"{a}.png", buf.getvalue())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("build/fixtures"), help="where to build the fixture dataset")
    ap.add_argument("--update", action="store_true", help="rewrite the goldens from this run (review the diff)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes")
    args = ap.parse_args(argv)
    runners = generate(args.out, args.workers)
    problems = [p for r in runners for p in validate(r)]
    values, thumbs = measure(runners)
    if args.update:
        update(values, thumbs)
        print(f"goldens updated in {GOLDEN} ({len(values)} assets)")
    else:
        problems += compare(values, thumbs)
    for p in problems:
        print(f"fixture mismatch: {p}", file=sys.stderr)
    if not problems and not args.update:
        print(f"fixtures: {len(values)} assets match the goldens and validate")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
