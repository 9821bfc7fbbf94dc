"""``volsurf view ASSET_ID``: one asset as a Rerun recording (``.rrd``).

Everything is in the normalized frame the cameras were made in
(``x' = (x - center) * scale``, min-sphere diameter 1, z up):

::

    world                         ViewCoordinates RIGHT_HAND_Z_UP
    world/mesh                    Mesh3D: the ground-truth (watertight) mesh
    world/cameras/NNN             Transform3D (camera to world, the c2w) + Pinhole (K, OpenCV axes: RDF)
    world/cameras/NNN/image       Image (RGB)
    world/cameras/NNN/mask        SegmentationImage (1 = object)
    world/cameras/NNN/depth       DepthImage (normalized units, 0 off the object)
    world/points                  Points3D: the point cloud, coloured by confidence (viridis)

Rerun (``rerun-sdk``) is the optional extra ``volsurf[view]``; without it
:func:`write_recording` raises :class:`ViewUnavailable` naming the install
command.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from manifests.schemas import STATUS_OK
from pipeline.errors import AssetNotFound, ViewUnavailable

INSTALL = "pip install 'volsurf[view]'   (or: pip install rerun-sdk)"
APPLICATION_ID = "volsurf"
#: Points drawn at most (a seeded, evenly spaced subsample above it).
MAX_POINTS = 200_000


def require_rerun():
    """The ``rerun`` module, or :class:`ViewUnavailable` with the install command."""
    from stages.base import Unavailable, require

    try:
        require("volsurf view (the Rerun SDK)", ("rerun",), INSTALL)
    except Unavailable as exc:
        raise ViewUnavailable(str(exc)) from None
    import rerun as rr

    return rr


def resolve_asset(ds, asset_id: str) -> str:
    """The full asset id for ``asset_id`` or a unique prefix of it."""
    ids = sorted(ds.current_rows(ds.stages[0].name))
    if asset_id in ids:
        return asset_id
    hits = [a for a in ids if a.startswith(asset_id)]
    if len(hits) == 1:
        return hits[0]
    if not hits:
        raise AssetNotFound(f"no asset {asset_id!r} in {ds.root} (volsurf card lists them: card/index.html)")
    raise AssetNotFound(f"{asset_id!r} matches {len(hits)} assets ({', '.join(hits[:4])}, …): give more of the id")


def _ok(rows: dict, asset_id: str) -> dict | None:
    r = rows.get(asset_id)
    return r if r is not None and r["status"] == STATUS_OK else None


def write_recording(ds, asset_id: str, path) -> dict:
    """Write the recording of one asset to ``path`` (a file, or an object on a bucket); returns what it holds.

    The dataset is read through its store (packs on a bucket too). An object on a bucket is written to this
    machine's temp folder first (:func:`manifests.publish.staging`), then uploaded as one object (seen whole
    or not at all); that local copy is kept (``local``: Rerun's viewer opens files and URLs, not ``s3://``).

    Returns
    -------
    info : dict
      ``asset_id``, ``path``, ``local`` (the local file: ``path`` itself, or the copy of an object),
      ``mesh`` (bool), ``cameras``, ``images``, ``points`` (counts).
    """
    rr = require_rerun()
    from manifests import publish, remote
    from stages import artifacts as art

    asset_id = resolve_asset(ds, asset_id)
    root = ds.root
    rows = {st.name: ds.current_rows(st.name) for st in ds.stages}
    dest = remote.as_path(path)
    path = publish.staging(root, "rerun") / dest.name if remote.is_remote(dest) else dest
    info = {"asset_id": asset_id, "path": str(dest), "local": str(path), "mesh": False, "cameras": 0}
    info.update(images=0, points=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=asset_id)
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    norm = _ok(rows.get("normalize", {}), asset_id)
    center = np.asarray(norm["center"], float) if norm else np.zeros(3)
    scale = float(norm["scale"]) if norm else 1.0
    wt = _ok(rows.get("watertight", {}), asset_id)
    if wt is not None:
        v, f = art.read_mesh(ds.asset_dir("watertight", asset_id) / art.WATERTIGHT_ARTIFACT)
        import trimesh

        vn = (v - center) * scale
        normals = np.asarray(trimesh.Trimesh(vn, f, process=False).vertex_normals)
        mesh = rr.Mesh3D(
            vertex_positions=vn.astype(np.float32),
            triangle_indices=f.astype(np.uint32),
            vertex_normals=normals.astype(np.float32),
            albedo_factor=[0.75, 0.75, 0.78, 1.0],
        )
        rec.log("world/mesh", mesh, static=True)
        info["mesh"] = True
    if _ok(rows.get("render", {}), asset_id) is not None:
        classes = [(0, "background", (0, 0, 0, 0)), (1, "object", (255, 64, 160, 110))]
        rec.log("world/cameras", rr.AnnotationContext(classes), static=True)
        views = sorted(
            (v for v in ds.table_rows("render", "views") if v["asset_id"] == asset_id), key=lambda v: v["view"]
        )
        for v in views:
            if v.get("K") is None or v.get("c2w") is None:
                continue
            ent = f"world/cameras/{v['view']:03d}"
            c2w = np.asarray(v["c2w"], float).reshape(4, 4)
            rec.log(ent, rr.Transform3D(translation=c2w[:3, 3], mat3x3=c2w[:3, :3]), static=True)
            rec.log(
                ent,
                rr.Pinhole(
                    image_from_camera=np.asarray(v["K"], float).reshape(3, 3),
                    width=v["width"],
                    height=v["height"],
                    camera_xyz=rr.ViewCoordinates.RDF,
                    image_plane_distance=0.3,
                ),
                static=True,
            )
            info["cameras"] += 1
            if v.get("image"):
                rec.log(f"{ent}/image", rr.Image(art.read_image(root / v["image"])), static=True)
                info["images"] += 1
            if v.get("mask"):
                mask = art.read_mask(root / v["mask"]).astype(np.uint8)
                rec.log(f"{ent}/mask", rr.SegmentationImage(mask), static=True)
            if v.get("depth"):
                rec.log(f"{ent}/depth", rr.DepthImage(art.read_depth(root / v["depth"]), meter=1.0), static=True)
    rc = _ok(rows.get("reconstruct", {}), asset_id)
    if rc is not None and rc.get("artifacts"):
        import matplotlib

        pts = art.read_npy(root / rc["artifacts"][0])
        if len(pts) > MAX_POINTS:
            pts = pts[np.linspace(0, len(pts) - 1, MAX_POINTS).astype(int)]
        xyz = pts[:, :3] + np.asarray(rc.get("centroid") or (0, 0, 0), np.float32)  # stored recentered
        conf = np.clip(pts[:, 3], 0, 1)
        colors = (matplotlib.colormaps["viridis"](conf)[:, :3] * 255).astype(np.uint8)
        rec.log("world/points", rr.Points3D(xyz, colors=colors, radii=0.003), static=True)
        info["points"] = len(pts)
    rec.flush()
    rec.disconnect()
    if remote.is_remote(dest):
        remote.upload(path, dest)
    return info


def spawn_viewer(path: Path) -> None:
    """Open the Rerun viewer on a recording (its own process)."""
    import subprocess
    import sys

    require_rerun()
    subprocess.Popen([sys.executable, "-m", "rerun", str(path)], start_new_session=True)
