"""Seconds per file per converter on real FBX and Collada files, beside GLB ingest of the same assets.

The files are made here (tests/formats_kit.py: Blender exports FBX with its texture embedded and Collada
with the image beside it) from real GLBs: the glTF sample Duck (node transforms, a texture) and a few of
the CC0 game assets in ../shared/meshes/objaverse_like. Each converter turns each file back into a GLB
inside the same capped child process ingest uses (stages.convert.convert), then trimesh parses it; the
baseline is trimesh parsing the original GLB, in the same run. Fidelity per conversion: faces equal to the
GLB's, and the largest bounding-box corner difference (metres, after each side's scene transforms).

    python bench/convert.py [--assets 4] [--repeat 1] [--json PATH]

Candidates: Blender as a module (bpy 4.5 LTS), Assimp's command line (assimp-utils), trimesh's own
Collada loader (pycollada); a candidate that is not installed is reported as missing.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import numpy as np  # noqa: E402
import trimesh  # noqa: E402
from formats_kit import make  # noqa: E402
from report import Figures, json_path  # noqa: E402

from stages import convert  # noqa: E402

SHARED = Path(os.environ.get("VOLSURF_SHARED_MESHES", ROOT.parent / "shared" / "meshes"))
ASSETS = [
    "generic/tri_Duck.glb",
    "objaverse_like/quaternius-vehicles/Bus.glb",
    "objaverse_like/kenney-furniture/desk.glb",
    "objaverse_like/quaternius-medieval",  # its first file
    "objaverse_like/quaternius-nature",
]
TEMP_S, MEM_MB = 300.0, 4096


def _pick(rel: str) -> Path:
    p = SHARED / rel
    if p.is_dir():
        return sorted(p.glob("*.glb"))[0]
    return p


def _stats(path: Path) -> tuple[int, np.ndarray, bool]:
    scene = trimesh.load(path, force="scene", process=False)
    meshes = [g for g in scene.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
    verts = np.concatenate([m.vertices for m in meshes])
    tex = any(getattr(getattr(m.visual, "material", None), "baseColorTexture", None) is not None for m in meshes)
    return sum(len(m.faces) for m in meshes), np.array([verts.min(0), verts.max(0)]), tex


def _timed(fn, repeat: int):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _trimesh_dae(path: Path, out: Path) -> None:
    trimesh.load(path, force="scene", process=False).export(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--assets", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    figs = Figures("bench/convert.py", "Conversion to GLB: seconds per file per converter, beside GLB ingest")
    blender = next(c for c in convert.CONVERTERS if c.name == "blender")
    assimp = next(c for c in convert.CONVERTERS if c.name == "assimp")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "src"
        src.mkdir()
        for rel in ASSETS[: args.assets]:
            glb = _pick(rel)
            stem = glb.stem
            (src / f"{stem}.glb").write_bytes(glb.read_bytes())
            make(src / f"{stem}.glb", [src / f"{stem}.fbx", src / f"{stem}.dae"])
            base_s, (faces, box, tex) = _timed(lambda stem=stem: _stats(src / f"{stem}.glb"), args.repeat)
            rows.append((stem, "glb", "trimesh (baseline)", base_s, faces, 0.0, tex))
            for fmt in ("fbx", "dae"):
                cands = [(blender, None), (assimp, None)] + ([("trimesh", _trimesh_dae)] if fmt == "dae" else [])
                for conv, fn in cands:
                    name = conv if isinstance(conv, str) else conv.name
                    if not isinstance(conv, str) and conv.missing():
                        rows.append((stem, fmt, name, None, None, None, None))
                        continue
                    out = Path(tmp) / f"{stem}.{fmt}.{name}.glb"

                    def run(conv=conv, fn=fn, fmt=fmt, out=out, stem=stem):
                        if fn is not None:
                            fn(src / f"{stem}.{fmt}", out)
                        else:
                            files = [f"{stem}.{fmt}"] + (["Image_0.png"] if (src / "Image_0.png").exists() else [])
                            glb_bytes, _ = convert.convert(src, files, conv, TEMP_S, MEM_MB)
                            out.write_bytes(glb_bytes)
                        return _stats(out)

                    try:
                        secs, (f2, box2, tex2) = _timed(run, args.repeat)
                    except Exception as exc:  # noqa: BLE001 - a failed conversion is a figure too
                        print(f"{stem}.{fmt} {name}: failed: {str(exc)[:200]}")
                        rows.append((stem, fmt, name, None, None, None, None))
                        continue
                    rows.append((stem, fmt, name, secs, f2, float(np.abs(box2 - box).max()), tex2))
            for p in src.glob("Image_*.png"):
                p.unlink()
    print(f"{'asset':24} {'fmt':4} {'converter':20} {'s/file':>7} {'x glb':>7} {'faces':>7} {'bbox err':>9} tex")
    base = {r[0]: r[3] for r in rows if r[1] == "glb"}
    glb_faces = {r[0]: r[4] for r in rows if r[1] == "glb"}
    per: dict = {}
    for stem, fmt, name, secs, faces, err, tex in rows:
        if secs is None:
            print(f"{stem:24} {fmt:4} {name:20} {'-':>7}  missing or failed")
            per.setdefault((fmt, name), []).append(None)
            continue
        ratio = secs / base[stem] if base[stem] else float("nan")
        print(f"{stem:24} {fmt:4} {name:20} {secs:7.3f} {ratio:7.1f} {faces:7d} {err:9.2e} {tex}")
        per.setdefault((fmt, name), []).append((secs, ratio, faces == glb_faces[stem], err, tex))
    for (fmt, name), vals in per.items():
        ok = [v for v in vals if v is not None]
        if not ok:
            figs.add(f"{fmt} via {name}: converted", f"0 of {len(vals)}")
            continue
        label = f"{fmt} via {name}"
        figs.add(f"{label}: seconds per file (median)", statistics.median(v[0] for v in ok), "s")
        if fmt != "glb":
            figs.add(f"{label}: time against GLB ingest (median)", statistics.median(v[1] for v in ok), "x")
            faithful = sum(1 for v in ok if v[2] and v[3] < 1e-3)
            figs.add(f"{label}: same faces and bbox within 1 mm", f"{faithful} of {len(vals)}")
            figs.add(f"{label}: textured out of textured GLBs", f"{sum(1 for v in ok if v[4])} of {len(vals)}")
    figs.note(
        "Files made by tests/formats_kit.py (Blender) from the GLBs named in the script; one child process per "
        "conversion, as in ingest (Blender's start is most of its time)."
    )
    figs.write(args.json or json_path())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
