"""Exposure of every render preset on its natural inputs: saturated and black views per kit.

Renders, with each domain's own render config (``pipeline/domains/<domain>.toml``, so the preset and
its paper numbers), the inputs that preset is for:

* ``corals``: ``--corals`` corals of the default ``make dataset`` (domain seed 42, default family
  weights, so no ``fan``), taken round-robin over its families so each is present; one kit per family;
* ``generic``: the shared game assets (``gameassets/``) and each ``objaverse_like/`` kit;
* ``human``: the shared human scans (``human/``).

Each asset goes as the pipeline takes it (the ingest's up axis, the textured source's pieces, the
minimum-sphere normalization without the outlier pass), with the render stage's own cameras, lights,
renderer and per-view flags (``stages.render.views.view_flags``). Printed per kit: assets, views, the
share of views flagged saturated (more than ``render.saturated_flag_share`` of the object's pixels at
255 in every channel), the median saturated share of a view, the share of views with any pixel
saturated, the median black share (object pixels at 0 in every channel) and the 99th percentile of
object luminance (Rec. 709 weights, 0-1; its median over views), the median and smallest light
factor of ``render.exposure`` (1 for ``paper``), and the seconds of the ``auto`` probe over the seconds
of the renders, both timed in this process (a ratio, so machine load cancels).

    python bench/exposure.py [--corals 32] [--views 40] [--generic-views 8] [--human-views 40]
        [--set render.exposure=auto] [--only corals,generic,human] [--json PATH] [--sheet PNG]

``--sheet`` writes a contact sheet of view 0 of every coral (one row per family). Timings are not
the point here; the figures do not depend on machine load.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.config import load_domain  # noqa: E402
from pipeline.registry import STAGES  # noqa: E402
from stages import ingest, render  # noqa: E402
from stages.generators import corals  # noqa: E402
from stages.geometry.sphere import minimum_sphere  # noqa: E402
from stages.render import exposure as expo  # noqa: E402
from stages.render.views import view_flags  # noqa: E402

MESHES = Path("/work/shared/meshes")
#: Rec. 709 luma weights on the 8-bit values / 255 (the renderer writes linear sums, unencoded).
LUMA = np.array([0.2126, 0.7152, 0.0722])


def render_config(domain: str, views: int, overrides: tuple) -> render.RenderConfig:
    cfg = load_domain(domain, STAGES, (f"render.views={views}", *overrides))
    return cfg.stages["render"]


def normalized(pieces: list) -> list:
    pts = np.concatenate([v for v, *_ in pieces])
    c, r, _ = minimum_sphere(pts, 0)
    return [((v - c) / (2 * r), f, mat, n) for v, f, mat, n in pieces]


def file_pieces(path: Path, default_up: str) -> list:
    up = "y" if path.suffix.lower() in ingest.Y_UP_FORMATS else default_up
    R = ingest.UP_ROTATIONS[up]
    return [(v @ R.T, f, mat, n @ R.T) for v, f, mat, n in render.pieces_from_source(path, path.parent)]


#: The default ``make dataset``'s coral count (pipeline/domains/corals.toml).
DATASET_CORALS = 160


def coral_indices(n: int) -> list[int]:
    """``n`` corals of the default dataset, every family represented: its indices taken in order,
    round-robin over the families (the first corals alone can miss a rare family)."""
    by: dict[str, list[int]] = {}
    for i in range(DATASET_CORALS):
        by.setdefault(corals.draw_params(42, i)["family"], []).append(i)
    out, k = [], 0
    while len(out) < min(n, DATASET_CORALS):
        for fam in sorted(by):
            if k < len(by[fam]) and len(out) < n:
                out.append(by[fam][k])
        k += 1
    return sorted(out)


def coral_pieces(index: int) -> tuple[str, list]:
    p = corals.draw_params(42, index)
    m = corals.build(p)
    mat = {"kind": "vertex_color", "colors": np.asarray(m.visual.vertex_colors)[:, :3]}
    return p["family"], [(np.asarray(m.vertices), np.asarray(m.faces), mat, np.asarray(m.vertex_normals))]


def measure(pieces: list, cfg: render.RenderConfig, seed: int, keep_first: bool = False) -> dict:
    """Per-view flags of one asset under ``cfg`` (its rng from ``seed``)."""
    rng = np.random.default_rng(seed)
    cams = render.sample_cameras(cfg, rng)
    light = render.sample_lighting(cfg, rng)
    pieces = normalized(pieces)
    t0 = time.perf_counter()
    scale, _ = expo.choose(cfg.exposure, render.Renderer, pieces, light, cams, cfg)
    t_probe = time.perf_counter() - t0
    light = expo.scaled(light, scale)
    r = render.Renderer(pieces, light, cfg.width, cfg.height, cfg.opacity)
    out = {"sat": [], "blk": [], "flag": [], "black": [], "any": [], "p99": [], "first": None}
    try:
        for cam in cams:
            rgb, mask, _ = r.render(cam)
            f = view_flags(rgb, mask, cfg.min_coverage, cfg.saturated_flag_share)
            out["sat"].append(f["saturated_share"])
            out["blk"].append(f["black_share"])
            out["flag"].append(f["saturated"])
            out["black"].append(f["black"])
            obj = rgb[mask]
            out["any"].append(bool(len(obj)) and bool((obj == 255).all(1).any()))
            out["p99"].append(float(np.percentile(obj @ LUMA / 255.0, 99)) if len(obj) else 0.0)
            if keep_first and out["first"] is None:
                out["first"] = rgb
    finally:
        r.close()
    out["exposure"] = scale
    out["probe_s"], out["render_s"] = t_probe, time.perf_counter() - t0 - t_probe
    return out


def summary(per_asset: list[dict]) -> dict:
    sat = np.concatenate([a["sat"] for a in per_asset]) if per_asset else np.zeros(0)
    cat = lambda k: np.concatenate([np.asarray(a[k], float) for a in per_asset])  # noqa: E731
    return {
        "assets": len(per_asset),
        "views": int(sat.size),
        "saturated_view_share": float(cat("flag").mean()) if sat.size else 0.0,
        "median_saturated_share": float(np.median(sat)) if sat.size else 0.0,
        "any_saturated_view_share": float(cat("any").mean()) if sat.size else 0.0,
        "black_view_share": float(cat("black").mean()) if sat.size else 0.0,
        "median_black_share": float(np.median(cat("blk"))) if sat.size else 0.0,
        "median_p99_luminance": float(np.median(cat("p99"))) if sat.size else 0.0,
        "median_exposure": float(np.median([a["exposure"] for a in per_asset])) if per_asset else 1.0,
        "min_exposure": float(min(a["exposure"] for a in per_asset)) if per_asset else 1.0,
        "probe_time_ratio": sum(a["probe_s"] for a in per_asset) / max(sum(a["render_s"] for a in per_asset), 1e-9),
    }


def kits(args) -> list[tuple[str, str, list]]:
    """(preset domain, kit name, [(asset name, loader)]) for every kit asked for."""
    out = []
    only = set(args.only.split(","))
    if "corals" in only:
        loaders = [(f"coral {i}", (lambda i=i: coral_pieces(i))) for i in coral_indices(args.corals)]
        out.append(("corals", "corals", loaders))
    if "generic" in only:
        folders = [MESHES / "gameassets", *sorted(p for p in (MESHES / "objaverse_like").iterdir() if p.is_dir())]
        for folder in folders:
            files = sorted(folder.glob("*.glb"))
            loaders = [(f.name, (lambda f=f: (None, file_pieces(f, "y")))) for f in files]
            out.append(("generic", folder.name, loaders))
    if "human" in only:
        files = sorted((MESHES / "human").glob("*.obj"))
        out.append(("human", "human", [(f.name, (lambda f=f: (None, file_pieces(f, "y")))) for f in files]))
    return out


def contact_sheet(firsts: dict[str, list], path: Path, cell: int = 192) -> None:
    """View 0 of every coral, one row per family, cropped to the object."""
    from PIL import Image

    cols = max(len(v) for v in firsts.values())
    sheet = Image.new("RGB", (cell * cols + 110, cell * len(firsts)))
    from PIL import ImageDraw

    draw = ImageDraw.Draw(sheet)
    for row, (fam, imgs) in enumerate(sorted(firsts.items())):
        draw.text((4, row * cell + cell // 2), fam, fill=(255, 255, 255))
        for col, rgb in enumerate(imgs):
            ys, xs = np.nonzero(rgb.max(2))
            if len(ys):
                h = max(ys.max() - ys.min(), xs.max() - xs.min()) // 2 + 4
                cy, cx = (ys.max() + ys.min()) // 2, (xs.max() + xs.min()) // 2
                im = Image.fromarray(rgb).crop((cx - h, cy - h, cx + h, cy + h))
            else:
                im = Image.fromarray(rgb)
            sheet.paste(im.resize((cell, cell), Image.BILINEAR), (110 + col * cell, row * cell))
    sheet.save(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--corals", type=int, default=32, help="corals of the default dataset to render")
    ap.add_argument("--views", type=int, default=40, help="views per coral (the default dataset's 40)")
    ap.add_argument("--generic-views", type=int, default=8, help="views per generic asset")
    ap.add_argument("--human-views", type=int, default=40, help="views per human scan")
    ap.add_argument("--only", default="corals,generic,human", help="comma-separated presets to run")
    ap.add_argument(
        "--set", action="append", default=[], help="a render override for every preset, e.g. render.exposure=auto"
    )
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--sheet", type=Path, help="write a contact sheet of the corals' view 0 here")
    args = ap.parse_args()
    views = {"corals": args.views, "generic": args.generic_views, "human": args.human_views}
    results, firsts = [], {}
    t0 = time.perf_counter()
    head = (
        f"{'preset':8s} {'kit':22s} {'assets':>6s} {'views':>6s} {'sat views':>9s} {'med sat':>8s} "
        f"{'any sat':>8s} {'black v':>8s} {'med blk':>8s} {'p99 lum':>8s} {'exposure':>8s} {'min exp':>8s} "
        f"{'probe/render':>12s}"
    )
    print(f"render overrides: {args.set or 'none'}; backend {render.preflight()['backend']}")
    print(head)
    for domain, kit, loaders in kits(args):
        cfg = render_config(domain, views[domain], tuple(args.set))
        groups: dict[str, list] = {}
        for i, (_name, load) in enumerate(loaders):
            family, pieces = load()
            m = measure(pieces, cfg, seed=1000 + i, keep_first=bool(args.sheet) and family is not None)
            groups.setdefault(family or kit, []).append(m)
            if family is not None and m["first"] is not None:
                firsts.setdefault(family, []).append(m["first"])
        rows = [(k, v) for k, v in sorted(groups.items())]
        if domain == "corals":
            rows.append(("all corals", [m for v in groups.values() for m in v]))
        for name, per in rows:
            s = {"preset": domain, "kit": name, **summary(per)}
            results.append(s)
            print(
                f"{domain:8s} {name:22s} {s['assets']:6d} {s['views']:6d} {s['saturated_view_share']:9.1%} "
                f"{s['median_saturated_share']:8.1%} {s['any_saturated_view_share']:8.1%} "
                f"{s['black_view_share']:8.1%} {s['median_black_share']:8.1%} {s['median_p99_luminance']:8.3f} "
                f"{s['median_exposure']:8.3f} {s['min_exposure']:8.3f} {s['probe_time_ratio']:12.2f}",
                flush=True,
            )
    print(f"{time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"overrides": args.set, "kits": results}, indent=1))
    if args.sheet and firsts:
        contact_sheet(firsts, args.sheet)


if __name__ == "__main__":
    main()
