"""Photo scenes made here for the sfm tests and bench/sfm.py: a bumpy, noise-textured ellipsoid photographed
around by our renderer as a phone would: a radial lens distortion applied, some photos turned to portrait, some
stored sideways with an EXIF orientation. The true cameras come back with the scene."""

from __future__ import annotations

import numpy as np
from PIL import Image

from stages import render
from stages.geometry import cameras


def noise_texture(size: int = 512, seed: int = 0) -> np.ndarray:
    """Multi-octave value noise (SIFT needs texture at every scale)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((size, size, 3))
    for cells, w in ((16, 1.0), (64, 0.8), (256, 0.6)):
        a = (rng.uniform(0, 1, (cells, cells, 3)) * 255).astype(np.uint8)
        out += w * np.asarray(Image.fromarray(a).resize((size, size), Image.BICUBIC), float) / 255
    out = (out - out.min()) / (out.max() - out.min())
    return (out * 255).astype(np.uint8)


def textured_object(seed: int = 0, mesh_file=None) -> list:
    """Render pieces of a bumpy ellipsoid (diameter about 2) with a noise texture on spherical UVs; the mesh is
    also written to ``mesh_file`` when given (the scene's ground truth)."""
    import trimesh

    m = trimesh.creation.icosphere(5)
    d = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    bumps = sum(0.06 * np.sin(d @ rng.normal(size=3) * f + rng.uniform(0, 6)) for f in (3, 5, 7))
    v = d * (1 + bumps)[:, None] * np.array([1.0, 0.75, 0.6])
    uv = np.stack([np.arctan2(d[:, 1], d[:, 0]) / (2 * np.pi) + 0.5, np.arccos(np.clip(d[:, 2], -1, 1)) / np.pi], 1)
    mesh = trimesh.Trimesh(v, m.faces, process=False)
    if mesh_file is not None:
        mesh.export(mesh_file)
    return [(v, m.faces, {"kind": "image", "uv": uv, "image": noise_texture(1024, seed)}, mesh.vertex_normals)]


def distort_image(img: np.ndarray, mask: np.ndarray, K: np.ndarray, k1: float, pad: int):
    """A pinhole render ``pad`` pixels larger on each side than the photo, seen through a lens with radial ``k1``
    (COLMAP's SIMPLE_RADIAL / OpenCV k1): each photo pixel reads the render where its undistorted ray lands."""
    from scipy import ndimage

    h, w = img.shape[0] - 2 * pad, img.shape[1] - 2 * pad
    f, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    v, u = np.mgrid[0:h, 0:w].astype(float)
    xd, yd = (u - cx) / f, (v - cy) / f
    x, y = xd.copy(), yd.copy()
    for _ in range(20):  # invert x_d = x (1 + k1 r^2) by fixed point
        s = 1 + k1 * (x * x + y * y)
        x, y = xd / s, yd / s
    src = np.stack([f * y + cy + pad, f * x + cx + pad])
    out = np.stack([ndimage.map_coordinates(img[..., c].astype(np.float32), src, order=1) for c in range(3)], -1)
    m = ndimage.map_coordinates(mask.astype(np.float32), src, order=1) >= 0.5
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), m


def photograph(
    folder,
    views: int = 30,
    size: tuple[int, int] = (400, 300),
    fov: float = 40.0,
    distance: float = 2.6,
    k1: float = 0.0,
    portrait: tuple[int, ...] = (),
    exif_rotated: tuple[int, ...] = (),
    seed: int = 0,
    with_mesh: bool = False,
    shift: tuple[int, int] = (0, 0),
) -> dict:
    """Write ``images/`` and ``masks/`` of a scene into ``folder`` (and ``mesh.obj`` with ``with_mesh``); returns
    {name: {"K", "c2w", "size", "pinhole_mask"}}: the true cameras, and the mask a pinhole lens would give.

    ``size`` (width, height) of the landscape photos; the views in ``portrait`` are (height, width), and those in
    ``exif_rotated`` (portrait ones) are stored sideways as JPEG with EXIF orientation 6 (turn 90° clockwise to
    show), as phones do. ``fov`` is vertical for landscape photos (the portrait ones keep the same focal).
    ``shift`` (pixels, right and down) moves the principal point off the centre of every photo."""
    folder.mkdir(parents=True, exist_ok=True)
    pieces = textured_object(seed, folder / "mesh.obj" if with_mesh else None)
    light = render.sample_lighting(render.RenderConfig(), np.random.default_rng(0))
    w, h = size
    f = (h / 2) / np.tan(np.radians(fov) / 2)
    pad = int(np.ceil(0.25 * max(w, h))) if k1 else 0
    renderers = {}
    rng = np.random.default_rng(seed + 3)
    az = np.linspace(0, 360, views, endpoint=False) + rng.uniform(-4, 4, views)
    el = np.where(np.arange(views) % 2 == 0, 15.0, 40.0) + rng.uniform(-4, 4, views)
    (folder / "images").mkdir(parents=True)
    (folder / "masks").mkdir()
    true = {}
    try:
        for i in range(views):
            vw, vh = (h, w) if i in portrait else (w, h)
            key = (vw + 2 * pad, vh + 2 * pad)
            if key not in renderers:
                renderers[key] = render.Renderer(pieces, light, *key)
            pos = distance * cameras.direction(az[i], el[i])
            c2w = cameras.look_at(pos, np.zeros(3), np.array([0, 0, 1.0]))
            fov_big = 2 * np.degrees(np.arctan((key[1] / 2) / f))
            cam = dict(position=pos, focal=np.zeros(3), c2w=c2w, fov_deg=fov_big, distance=distance, shift=shift)
            rgb, mask, _ = renderers[key].render(cam, extent=2.5)
            K = np.array([[f, 0, (vw - 1) / 2 + shift[0]], [0, f, (vh - 1) / 2 + shift[1]], [0, 0, 1.0]])
            pinhole_mask = mask[pad : pad + vh, pad : pad + vw]
            if k1:
                rgb, mask = distort_image(rgb, mask, K, k1, pad)
            name = f"IMG_{i:03d}.jpg" if i in exif_rotated else f"IMG_{i:03d}.png"
            mask_img = Image.fromarray(mask.astype(np.uint8) * 255)
            if i in exif_rotated:  # stored sideways: the upright photo turned 90° counter-clockwise, EXIF 6
                stored = Image.fromarray(rgb).transpose(Image.Transpose.ROTATE_90)
                exif = Image.Exif()
                exif[0x0112] = 6
                stored.save(folder / "images" / name, quality=95, exif=exif)
            else:
                Image.fromarray(rgb).save(folder / "images" / name)
            mask_img.save(folder / "masks" / f"IMG_{i:03d}.png")
            true[name] = {"K": K, "c2w": c2w, "size": (vw, vh), "pinhole_mask": pinhole_mask}
    finally:
        for r in renderers.values():
            r.close()
    return true
