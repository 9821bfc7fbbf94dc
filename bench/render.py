"""Views per second of the render stage against a naive loop, same command.

682 x 512, 30 lights, RGB + mask + depth written to disk, for a ~20k-face
and a ~300k-face mesh. Ours: one window per asset, one render per view,
colour and z-buffer read from that frame. Naive: a new plotter per view,
``screenshot()`` for RGB and ``get_image_depth()`` (which renders again)
for depth, mask thresholded from depth.

    python bench/render.py [--views N] [--json PATH]
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from report import Figures, json_path  # noqa: E402

from stages import render  # noqa: E402

W, H, LIGHTS = 682, 512, 30


def meshes() -> dict[str, trimesh.Trimesh]:
    small = trimesh.creation.icosphere(subdivisions=5)  # 20,480 faces
    small.apply_transform(np.diag([0.5, 0.35, 0.3, 1.0]))
    big = trimesh.creation.torus(0.35, 0.12, major_sections=640, minor_sections=240)  # 307,200 faces
    return {"small (20k faces)": small, "large (307k faces)": big}


def config(views: int) -> render.RenderConfig:
    return render.RenderConfig(views=views, lights_range=(LIGHTS, LIGHTS))


def ours(mesh, cfg, out: Path) -> float:
    rng = np.random.default_rng(0)
    cams = render.sample_cameras(cfg, rng)
    light = render.sample_lighting(cfg, rng)
    t0 = time.perf_counter()
    r = render.Renderer([(mesh.vertices, mesh.faces, {"kind": "neutral"}, mesh.vertex_normals)], light, W, H)
    for cam in cams:
        rgb, mask, depth = r.render(cam)
        name = f"{cam['view']:03d}"
        (out / f"{name}.png").write_bytes(render._png(rgb, 1))
        (out / f"{name}_mask.png").write_bytes(render._png(mask.astype(np.uint8) * 255, 1))
        np.save(out / f"{name}_depth.npy", depth)
    r.close()
    return len(cams) / (time.perf_counter() - t0)


def coverage(folder: Path) -> float:
    """Mean mask coverage of the written views: a check that pixels were drawn."""
    from PIL import Image

    masks = sorted(folder.glob("*_mask.png"))
    return float(np.mean([np.asarray(Image.open(m)).mean() / 255 for m in masks]))


def naive(mesh, cfg, out: Path) -> float:
    import pyvista as pv

    rng = np.random.default_rng(0)
    cams = render.sample_cameras(cfg, rng)
    light = render.sample_lighting(cfg, rng)
    poly = pv.wrap(mesh)
    t0 = time.perf_counter()
    for cam in cams:
        pl = pv.Plotter(off_screen=True, window_size=(W, H), lighting="none")
        pl.set_background("black")
        pl.add_mesh(
            poly,
            color=render.NEUTRAL_COLOR,
            ambient=light["ambient"],
            diffuse=light["diffuse"],
            specular=light["specular"],
            specular_power=light["specular_power"],
        )
        for az, el, inten in zip(light["azimuth"], light["elevation"], light["intensity"], strict=False):
            d = render.cameras.direction(az, el)
            pl.add_light(
                pv.Light(position=tuple(d * 10), focal_point=(0, 0, 0), intensity=inten, light_type="scene light")
            )
        pl.camera.position, pl.camera.focal_point = tuple(cam["position"]), tuple(cam["focal"])
        pl.camera.up, pl.camera.view_angle = tuple(-cam["c2w"][:3, 1]), cam["fov_deg"]
        rgb = pl.screenshot(return_img=True)
        depth = pl.get_image_depth()
        mask = np.isfinite(depth)
        name = f"{cam['view']:03d}"
        (out / f"{name}.png").write_bytes(render._png(np.ascontiguousarray(rgb[:, :, :3]), 1))
        (out / f"{name}_mask.png").write_bytes(render._png(mask.astype(np.uint8) * 255, 1))
        np.save(out / f"{name}_depth.npy", np.nan_to_num(-depth).astype(np.float32))
        pl.close()
    return len(cams) / (time.perf_counter() - t0)


def main() -> None:
    views = int(sys.argv[sys.argv.index("--views") + 1]) if "--views" in sys.argv else 20
    out = json_path()
    figs = Figures("bench/render.py", "Rendering: views per second against the naive loop")
    backend = render.preflight(config(1))["backend"]
    print(f"{W}x{H}, {LIGHTS} lights, {views} views, RGB + mask + depth to disk; backend {backend}")
    figs.note(f"{W}x{H}, {LIGHTS} lights, {views} views, RGB + mask + depth to disk; backend {backend}.")
    for name, mesh in meshes().items():
        with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
            fast = ours(mesh, config(views), Path(a))
            slow = naive(mesh, config(max(4, views // 4)), Path(b))
            ca, cb = coverage(Path(a)), coverage(Path(b))
            if "--keep" in sys.argv:
                import shutil

                shutil.copytree(a, f"/tmp/bench-render-{name.split()[0]}", dirs_exist_ok=True)
        print(
            f"{name:20s} volsurf {fast:6.2f} views/s   naive loop {slow:6.2f} views/s   x{fast / slow:.1f}   "
            f"(mask coverage {ca:.3f} vs {cb:.3f})"
        )
        figs.add(f"{name}: volsurf", fast, "views/s")
        figs.add(f"{name}: naive loop (baseline)", slow, "views/s")
        figs.add(f"{name}: volsurf / naive", fast / slow, "x")
    figs.write(out)


if __name__ == "__main__":
    main()
