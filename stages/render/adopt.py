"""Photo scenes become views: a scene's images and masks are adopted, not rendered, with their cameras moved
into the frame the labels were measured in."""

from __future__ import annotations

import numpy as np

from stages import artifacts as art
from stages.base import Rejected, StageResult
from stages.geometry import cameras
from stages.photos import adopt_view, check_copy, has_cameras, view_masks
from stages.render.renderer import up_rotation
from stages.render.views import mask_qa, view_flags

#: Frames the cameras of the views live in (the ``render`` row's ``frame``).
FRAME_MESH = "mesh_normalized"
FRAME_SFM = "sfm_views"


def adopt_photos(inp, cfg) -> StageResult:
    """Real photos (the food domain) are not rendered: their images and masks
    (the user's, else the segment stage's) become the views. Cameras from
    ``cameras.json`` are moved into the ground-truth mesh's normalized frame
    (position (p - center) * scale; K unchanged); cameras the sfm stage
    recovered are already in the scene's views frame (``stages.sfm``).
    Images without a camera (not registered by SfM) are left out. The photos, masks and cameras are
    read from ingest's copy of the scene, checked first against its hashes (``source_copy_changed``)."""
    src = check_copy(inp)
    norm = inp.rows["normalize"]
    c, s = np.asarray(norm["center"], float), float(norm["scale"])
    R = up_rotation(inp.rows["ingest"])
    if has_cameras(src):
        cams, frame, camera_source = art.read_json(src / art.CAMERAS_FILE), FRAME_MESH, "user"
    elif "sfm" in inp.artifact_dirs and art.is_file(inp.path("sfm", art.CAMERAS_FILE)):
        cams, frame, camera_source = art.read_json(inp.path("sfm", art.CAMERAS_FILE)), FRAME_SFM, "sfm"
    else:
        cams, frame, camera_source = {}, None, None
    artifacts, rows, bad, unregistered, sources, turned = {}, [], 0, 0, set(), {"rotated": 0, "undistorted": 0}
    for i, (img_path, mask_path, mask_source, seg) in enumerate(view_masks(inp)):
        if mask_path is None:
            continue
        cam = cams.get(img_path.name) if isinstance(cams, dict) else None
        if frame == FRAME_SFM and cam is None:
            unregistered += 1
            continue
        img, mask, photo = adopt_view(img_path, mask_path, cam)  # upright (EXIF); undistorted to pinhole K
        turned["rotated"] += photo["orientation"] != 1
        turned["undistorted"] += photo["undistorted"]
        name = f"{i:03d}"
        artifacts[f"images/{name}.png"] = art.encoded(art.encode_png(img, cfg.png_compression))
        artifacts[f"masks/{name}.png"] = art.encoded(art.encode_mask(mask, cfg.png_compression))
        K = c2w = pos = quat = None
        if isinstance(cam, dict) and "K" in cam and "c2w" in cam:
            M = np.array(cam["c2w"], float).reshape(4, 4)
            if frame == FRAME_MESH:
                M[:3] = R @ M[:3]  # into the +z-up frame the mesh was measured in
                M[:3, 3] = (M[:3, 3] - c) * s
            K, c2w, pos = list(map(float, cam["K"])), M.ravel().tolist(), M[:3, 3].tolist()
            quat = cameras.quaternion(M[:3, :3]).tolist()
        flags = view_flags(img, mask, cfg.min_coverage, cfg.saturated_flag_share)
        border, qa = mask_qa(mask, cfg.min_coverage, cfg.max_mask_border_share)
        bad += flags["empty"] or flags["black"]
        sources.add(mask_source)
        rows.append(
            {
                "view": i,
                "image": f"images/{name}.png",
                "mask": f"masks/{name}.png",
                "depth": None,
                "K": K,
                "c2w": c2w,
                "position": pos,
                "quaternion": quat,
                "width": img.shape[1],
                "height": img.shape[0],
                "shift_px": [0, 0],
                **flags,
                "mask_source": mask_source,
                "mask_area": int(mask.sum()),
                "mask_border_share": border,
                "mask_qa": qa,
                "box_score": seg.get("box_score"),
            }
        )
    cols = {
        "preset": "photos",
        "views": len(rows),
        "views_bad": bad,
        "views_empty": sum(r["empty"] for r in rows),
        "views_clipped": sum(r["clipped"] for r in rows),
        "views_black": sum(r["black"] for r in rows),
        "views_saturated": sum(r["saturated"] for r in rows),
        "width": rows[0]["width"] if rows else None,
        "height": rows[0]["height"] if rows else None,
        "material": "photo",
        "backend": "photos",
        "mask_source": sources.pop() if len(sources) == 1 else "mixed",
        "camera_source": camera_source,
        "frame": frame,
        "views_unregistered": unregistered,
        "views_mask_qa": sum(r["mask_qa"] is not None for r in rows),
        "views_rotated": turned["rotated"],
        "views_undistorted": turned["undistorted"],
    }
    if not rows:
        raise Rejected("no_photos", "no image has both a mask (masks/ or a segment.model) and a camera", cols)
    if bad > cfg.max_bad_view_share * len(rows):
        raise Rejected("bad_views", f"{bad} of {len(rows)} photos have an empty mask or are black", cols)
    return StageResult(columns=cols, artifacts=artifacts, tables={"views": rows})
