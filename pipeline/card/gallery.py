"""Thumbnails of source meshes for assets the render stage never drew.

The card shows every asset with a picture, the rejected ones included (a
user should see what was thrown away). Assets without an ok render row get
one off-screen view of their ingest mesh (``mesh.npz``, vertex colours when
present) from a fixed camera, drawn by the render stage's :class:`Renderer`
in a **child process**: a mesh that crashes VTK costs its thumbnail, not the
card. The child reports each finished job; after a crash the parent skips
the job in flight and starts a new child for the rest.

``python -m pipeline.card.gallery JOBS.json`` is the child: a JSON list of
``{"mesh": path, "out": path}``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

#: Thumbnail size, pixels (width, height).
GALLERY_SIZE = (192, 144)
#: Fixed camera: azimuth, elevation (degrees), distance (multiples of the diagonal), vertical fov.
CAMERA = (35.0, 25.0, 2.4, 30.0)
#: Seconds the child may take per job before it is given up.
JOB_TIMEOUT_S = 60
DONE = "VOLSURF_GALLERY_DONE"


def _pieces(mesh_path: Path):
    import trimesh

    from stages import artifacts as art

    v, f = art.read_mesh(mesh_path)
    colors = art.read_mesh_colors(mesh_path)
    colors = colors[:, :3] if colors is not None else None
    if len(f) == 0:
        return []
    lo, hi = v.min(axis=0), v.max(axis=0)
    diag = float(np.linalg.norm(hi - lo)) or 1.0
    vn = (v - (lo + hi) / 2) / diag
    normals = np.asarray(trimesh.Trimesh(vn, f, process=False).vertex_normals)
    mat = {"kind": "vertex_color", "colors": colors} if colors is not None else {"kind": "neutral"}
    return [(vn, f, mat, normals)]


def render_one(mesh_path, out: Path) -> None:
    """Draw one mesh to a PNG at ``out`` (the render stage's renderer, fixed camera)."""
    from manifests import remote
    from stages import artifacts as art
    from stages.geometry import cameras
    from stages.render.renderer import Renderer

    pieces = _pieces(remote.as_root(str(mesh_path)))  # a local path, or a pack member on a bucket (s3://…)
    if not pieces:
        return
    w, h = GALLERY_SIZE
    light = {
        "azimuth": [0.0, 120.0, 240.0, 60.0],
        "elevation": [45.0, 30.0, 30.0, -40.0],
        "intensity": [0.5, 0.35, 0.35, 0.2],
        "ambient": 0.25,
        "diffuse": 0.8,
        "specular": 0.1,
        "specular_power": 5.0,
    }
    r = Renderer(pieces, light, w, h)
    try:
        az, el, dist, fov = CAMERA
        pos = dist * cameras.direction(az, el)
        focal = np.zeros(3)
        c2w = cameras.look_at(pos, focal, np.array([0.0, 0.0, 1.0]))
        cam = {"position": pos, "focal": focal, "c2w": c2w, "fov_deg": fov, "distance": dist, "shift": (0, 0)}
        rgb, mask, _ = r.render(cam, extent=1.0)
    finally:
        r.close()
    art.write_image(Path(out), np.where(mask[..., None], rgb, np.uint8(40)).astype(np.uint8))


def render_many(jobs: list[dict], root: Path) -> dict:
    """Run ``jobs`` ({"mesh", "out"}) in child processes; returns counts and the jobs given up."""
    todo = list(range(len(jobs)))
    done, given_up = set(), []
    code_root = str(Path(__file__).resolve().parent.parent)
    while todo:
        spec = root / ".gallery-jobs.json"
        spec.write_text(json.dumps([jobs[i] for i in todo]))
        finished = 0
        try:
            proc = subprocess.run(
                [sys.executable, "-m", "pipeline.card.gallery", str(spec)],
                check=False,
                capture_output=True,
                text=True,
                timeout=JOB_TIMEOUT_S * len(todo) + 30,
                cwd=code_root,
            )
            out = proc.stdout
        except subprocess.TimeoutExpired as exc:
            out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        for line in out.splitlines():
            if line.startswith(DONE):
                finished += 1
        done.update(todo[:finished])
        rest = todo[finished:]
        if rest:  # the job in flight crashed or hung the child: give it up, go on with the others
            given_up.append(jobs[rest[0]]["mesh"])
            rest = rest[1:]
        todo = rest
    (root / ".gallery-jobs.json").unlink(missing_ok=True)
    return {"rendered": len(done), "given_up": given_up}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    jobs = json.loads(Path(argv[0]).read_text())
    for job in jobs:
        try:
            render_one(job["mesh"], Path(job["out"]))
        except Exception as exc:  # noqa: BLE001 - a mesh that cannot be drawn has no thumbnail; the card says so
            print(f"gallery: {job['mesh']}: {type(exc).__name__}: {exc}", file=sys.stderr)
        print(DONE, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
