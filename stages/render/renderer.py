"""The off-screen renderer: a source file's textured pieces drawn by PyVista/VTK with exact cameras, and the
start-up self-test that checks the OpenGL backend.

What the render stage and the card's gallery both draw with; knows nothing of stages or datasets. The
colour buffer and the z-buffer are read from the same frame (VTK's ``vtkWindowToImageFilter`` with
re-rendering off, and the window's z-buffer): the mask comes from the z-buffer (dark texels are not
background) and depth is the distance along the optical axis (0 = background).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from stages.base import Unavailable
from stages.geometry import cameras
from stages.sources import load_contained, texture_image

INSTALL_HINT = (
    "no working off-screen OpenGL for VTK. VTK's wheels render through EGL or OSMesa: install Mesa's EGL and "
    "software driver (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri; Fedora: dnf install mesa-libEGL "
    "mesa-dri-drivers) or OSMesa (apt-get install libosmesa6), or on a GPU box the NVIDIA driver with its EGL library"
)
NEUTRAL_COLOR = (0.7, 0.7, 0.7)


def _load_renamed(path: Path, folder: Path, names: dict):
    """``load_contained`` of the copy ``path`` in ``folder`` with every reference resolved through ``names``
    (source name -> kept name, ingest's ``source_names.json``): the parser sees the files under the names
    the source gave them, each read from the file kept for it, never looked up by the raw name."""
    folder = os.path.abspath(folder)
    kept = {os.path.normpath(os.path.join(folder, k)): os.path.join(folder, v) for k, v in names.items()}
    main = os.path.abspath(path)
    as_named = {v: k for k, v in kept.items()}.get(main, main)  # a converted GLB is kept under its own name
    kept.setdefault(as_named, main)

    def read(p) -> bytes:
        with open(kept[os.path.normpath(os.path.abspath(p))], "rb") as fh:
            return fh.read()

    return load_contained(Path(as_named), list(kept), reader=read)


def pieces_from_source(path: Path, folder: Path | None = None, names: dict | None = None):
    """(vertices, faces, material dict) per textured geometry of a source file.

    The parser reads only files inside ``folder`` (the asset's copy of its
    source; default: the file's own folder). ``names`` (source name -> name in ``folder``, ingest's
    ``source_names.json``) resolves every reference the files hold; without it, by the names in ``folder``.
    """
    folder = Path(path).parent if folder is None else Path(folder)
    import trimesh

    if names is None:
        scene, _ = load_contained(path, [p for p in folder.rglob("*") if p.is_file() and not p.is_symlink()])
    else:
        scene, _ = _load_renamed(Path(path), folder, names)
    out = []
    for g in scene.dump(concatenate=False):
        if not isinstance(g, trimesh.Trimesh) or len(g.faces) == 0:
            continue
        mat = {"kind": "neutral"}
        vis = g.visual
        if vis.kind == "texture" and vis.uv is not None and len(vis.uv) == len(g.vertices):
            m = vis.material
            img = texture_image(m)
            if img is not None:
                mat = {"kind": "image", "uv": np.asarray(vis.uv, float), "image": np.asarray(img.convert("RGB"))}
            else:
                color = getattr(m, "baseColorFactor", None)
                if color is None:
                    color = getattr(m, "diffuse", None)
                if color is not None:
                    c = np.asarray(color, float)[:3]
                    mat = {"kind": "color", "color": tuple((c / 255.0 if c.max() > 1 else c).tolist())}
        elif vis.kind == "vertex":
            mat = {"kind": "vertex_color", "colors": np.asarray(vis.vertex_colors)[:, :3]}
        elif vis.kind == "face":
            fc = np.asarray(vis.face_colors)[:, :3]
            if len(np.unique(fc, axis=0)) > 1:
                mat = {"kind": "face_color", "colors": fc}
        out.append((np.asarray(g.vertices, float), np.asarray(g.faces), mat, np.asarray(g.vertex_normals)))
    return out


def up_rotation(ingest_row: dict) -> np.ndarray:
    """R (3, 3) that ingest turned the source +z up with (its ``up_rotation``; identity when absent)."""
    r = ingest_row.get("up_rotation")
    return np.eye(3) if r is None else np.asarray(r, float).reshape(3, 3)


class Renderer:
    """One off-screen window reused for every view of an asset.

    Parameters
    ----------
    pieces : list
      (vertices (n, 3) in the normalized frame, faces, material, normals).
    lighting : dict
      From :func:`sample_lighting`.
    """

    def __init__(self, pieces, lighting: dict, width: int, height: int, opacity: float = 1.0):
        from stages.native import before_vtk

        before_vtk()  # triton (CUDA torch wheels) must load before VTK's Mesa, or a later model import crashes
        import pyvista as pv

        self.w, self.h = width, height
        self.pl = pv.Plotter(off_screen=True, window_size=(width, height), lighting="none")
        # no multisampling: a resolved multisample z-buffer takes its depth from a
        # sample off the pixel centre, which shifted masks by ~0.3 px against K
        self.pl.ren_win.SetMultiSamples(0)
        self.pl.set_background("black")
        self.kinds = set()
        for v, f, mat, normals in pieces:
            faces = np.hstack([np.full((len(f), 1), 3), f]).astype(np.int64).ravel()
            poly = pv.PolyData(np.ascontiguousarray(v), faces)
            poly.point_data["Normals"] = normals
            poly.point_data.active_normals = normals
            kw = dict(
                ambient=lighting["ambient"],
                diffuse=lighting["diffuse"],
                specular=lighting["specular"],
                specular_power=lighting["specular_power"],
                opacity=opacity,
                lighting=True,
            )
            kind = mat["kind"]
            if kind == "image":
                poly.active_texture_coordinates = mat["uv"]
                self.pl.add_mesh(poly, texture=pv.Texture(mat["image"]), **kw)
            elif kind in ("vertex_color", "face_color"):
                cols = np.asarray(mat["colors"], np.uint8)
                if kind == "vertex_color":
                    poly.point_data["rgb"] = cols
                else:
                    poly.cell_data["rgb"] = cols
                self.pl.add_mesh(poly, scalars="rgb", rgb=True, **kw)
            else:
                self.pl.add_mesh(poly, color=mat.get("color", NEUTRAL_COLOR), **kw)
            self.kinds.add(kind)
        for az, el, inten in zip(lighting["azimuth"], lighting["elevation"], lighting["intensity"], strict=False):
            d = cameras.direction(az, el)
            self.pl.add_light(
                pv.Light(position=tuple(d * 10.0), focal_point=(0, 0, 0), intensity=inten, light_type="scene light")
            )
        self.pl.render()
        self.backend = type(self.pl.ren_win).__name__
        # the VTK modules themselves: ``import vtk`` loads every VTK library (about 1.3 CPU s a process)
        from vtkmodules.vtkCommonCore import vtkFloatArray
        from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter

        self._w2i = vtkWindowToImageFilter()
        self._w2i.SetInput(self.pl.ren_win)
        self._w2i.SetInputBufferTypeToRGB()
        self._w2i.ReadFrontBufferOff()
        self._w2i.ShouldRerenderOff()
        self._z = vtkFloatArray()

    @property
    def material(self) -> str:
        for k in ("image", "vertex_color", "face_color", "color"):
            if k in self.kinds:
                return k
        return "neutral"

    def render(self, cam: dict, extent: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, mask (H, W) bool, depth (H, W) float32) of one view.

        ``extent``: the scene fits in a ball of this diameter around the focal
        point (1 in the normalized frame); it sets the clipping range.
        """
        from vtkmodules.util.numpy_support import vtk_to_numpy

        c = self.pl.camera
        c.position = tuple(cam["position"])
        c.focal_point = tuple(cam["focal"])
        c.up = tuple(-cam["c2w"][:3, 1])  # OpenCV y is down
        c.view_angle = cam["fov_deg"]
        near = max(cam["distance"] - extent, 1e-3 * extent)
        far = cam["distance"] + extent
        c.clipping_range = (near, far)
        self.pl.ren_win.Render()
        self._w2i.Modified()
        self._w2i.Update()
        rgb = vtk_to_numpy(self._w2i.GetOutput().GetPointData().GetScalars()).reshape(self.h, self.w, -1)[::-1, :, :3]
        self.pl.ren_win.GetZbufferData(0, 0, self.w - 1, self.h - 1, self._z)
        zb = vtk_to_numpy(self._z).reshape(self.h, self.w)[::-1]
        n, f = c.clipping_range
        mask = zb < 1.0
        zn = 2.0 * zb.astype(np.float64) - 1.0
        depth = np.where(mask, 2.0 * n * f / ((f + n) - zn * (f - n)), 0.0).astype(np.float32)
        rgb = np.ascontiguousarray(rgb)
        sx, sy = cam["shift"]
        if sx or sy:
            rgb, mask, depth = (_shift(a, sx, sy) for a in (rgb, mask, depth))
        return rgb, mask, depth

    def close(self) -> None:
        self.pl.close()


def _shift(a: np.ndarray, sx: int, sy: int) -> np.ndarray:
    """Translate an image by (sx right, sy down) pixels, padding with zeros."""
    out = np.zeros_like(a)
    h, w = a.shape[:2]
    ys, yd = (slice(0, h - sy), slice(sy, h)) if sy >= 0 else (slice(-sy, h), slice(0, h + sy))
    xs, xd = (slice(0, w - sx), slice(sx, w)) if sx >= 0 else (slice(-sx, w), slice(0, w + sx))
    out[yd, xd] = a[ys, xs]
    return out


def _selftest() -> dict:
    """Render a tiny sphere here; returns the backend, raises when nothing is drawn."""
    from stages.native import before_vtk

    before_vtk()  # see Renderer
    import pyvista as pv
    from vtkmodules.vtkCommonCore import vtkVersion

    sphere = pv.Sphere(radius=0.5)
    r = Renderer(
        [
            (
                np.asarray(sphere.points, float),
                sphere.faces.reshape(-1, 4)[:, 1:],
                {"kind": "neutral"},
                np.asarray(sphere.point_normals),
            )
        ],
        {
            "azimuth": [0.0],
            "elevation": [45.0],
            "intensity": [1.0],
            "ambient": 0.2,
            "diffuse": 0.8,
            "specular": 0.0,
            "specular_power": 1.0,
        },
        32,
        24,
    )
    pos = np.array([3.0, 0.0, 0.0])
    cam = dict(
        position=pos,
        focal=np.zeros(3),
        c2w=cameras.look_at(pos, np.zeros(3), np.array([0, 0, 1.0])),
        fov_deg=30.0,
        distance=3.0,
        shift=(0, 0),
    )
    rgb, mask, _ = r.render(cam)
    backend = r.backend
    r.close()
    if not mask.any() or rgb.max() == 0:
        raise RuntimeError(f"the self-test scene rendered empty with {backend}")
    return {"backend": backend, "vtk": vtkVersion.GetVTKVersion()}


#: Seconds the start-up self-test may take.
SELFTEST_TIMEOUT_S = 120


#: The environment variables that pick or configure the OpenGL backend a child process gets: a self-test
#: that passed is not repeated in this process while these (and the interpreter) are unchanged.
GL_ENV_PREFIXES = (
    "DISPLAY",
    "WAYLAND_",
    "VTK_",
    "PYOPENGL_",
    "EGL_",
    "__EGL_",
    "__GLX_",
    "MESA_",
    "LIBGL_",
    "GALLIUM_",
    "LD_LIBRARY_PATH",
    "LD_PRELOAD",
    "CUDA_VISIBLE_DEVICES",
    "NVIDIA_",
)
_passed: dict[tuple, dict] = {}


def preflight(cfg=None) -> dict:
    """Start-up self-test in a child process (a missing GL backend can crash
    VTK outright); fails with what to install when no backend works.

    A pass is remembered for this process and its GL environment (:data:`GL_ENV_PREFIXES`), so a
    process that runs the render stage many times (a notebook, the test suite) tests its backend once;
    a failure is never remembered.
    """
    import sys

    env = tuple(sorted((k, v) for k, v in os.environ.items() if k.startswith(GL_ENV_PREFIXES)))
    key = (sys.executable, env)
    if key not in _passed:
        _passed[key] = _selftest_in_child()
    return dict(_passed[key])


def _selftest_in_child() -> dict:
    import subprocess
    import sys

    code = (
        "import json; from stages.render.renderer import _selftest; "
        "print('VOLSURF_SELFTEST ' + json.dumps(_selftest()))"
    )
    root = str(Path(__file__).resolve().parents[2])  # the checkout, for the child process
    try:
        proc = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=SELFTEST_TIMEOUT_S, cwd=root
        )
    except subprocess.TimeoutExpired as exc:
        raise Unavailable(f"render self-test hung for {SELFTEST_TIMEOUT_S} s: {INSTALL_HINT}") from exc
    for line in proc.stdout.splitlines():
        if line.startswith("VOLSURF_SELFTEST "):
            return json.loads(line.split(" ", 1)[1])
    tail = "\n".join((proc.stderr or "").strip().splitlines()[-5:])
    raise Unavailable(f"render self-test failed (exit code {proc.returncode}): {INSTALL_HINT}\n{tail}")
